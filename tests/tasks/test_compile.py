"""compile stage: RBD invariants, stride-end actions, Eq. 4 horizons, bad input, and end to end.

The end-to-end tests compile tiny LeRobot v3.0 datasets, load the result with stock lerobot and run one
ACT training step on it.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from tasks.compile import LabelsError
from tasks.compile.rbd import (
    action_frames,
    chunk_horizons,
    label_runs,
    plan_replicas,
    recommend_horizon,
    replica_count,
)
from tasks.compile.stage import COMPILE_JSON, REPLICAS_FILE, LeftOutWarning, MissingCameraWarning
from tasks.contract import OutputError
from tasks.dataset.reader import DatasetError, DatasetReader
from tasks.manifest import StageManifest
from tasks.params import CompileParams, parse_params
from tasks.schemas import LABELS, read_table, write_table
from tests.factories import espada_stage, frame_labels, make_v3_dataset, params_with, run


def compile_dataset(
    dataset: Path, labels: Path, out: Path, cp: CompileParams, episodes: list[int] | None = None
) -> StageManifest:
    """The compile stage through the contract, as every entry point runs it."""
    return run("compile", out, params_with(compile=cp), episodes, dataset=dataset, labels=labels)


CASUAL, PRECISION = LABELS.index("casual"), LABELS.index("precision")


# -- RBD: property tests -------------------------------------------------------------------------------
@st.composite
def labelled_episodes(draw: st.DrawFn) -> tuple[np.ndarray, dict[int, int]]:
    """Per-frame label codes built from random runs, and a random factor per label."""
    runs = draw(
        st.lists(st.tuples(st.sampled_from([CASUAL, PRECISION]), st.integers(1, 40)), min_size=1, max_size=8)
    )
    codes = np.concatenate([np.full(n, c, dtype=np.int8) for c, n in runs])
    factors = {CASUAL: draw(st.integers(1, 7)), PRECISION: draw(st.integers(1, 7))}
    return codes, factors


@settings(max_examples=300, deadline=None)
@given(labelled_episodes())
def test_rbd_replicas_partition_each_segment_and_cover_the_episode(
    case: tuple[np.ndarray, dict[int, int]],
) -> None:
    codes, factors = case
    reps = plan_replicas(codes, factors)
    assert 1 <= len(reps) <= replica_count(codes, factors)
    union = np.zeros(codes.size, dtype=int)
    for rep in reps:
        assert rep.frames.size > 0
        assert np.all(np.diff(rep.frames) > 0), "frames must be sorted and distinct"
        assert np.array_equal(rep.factors, np.asarray([factors[int(c)] for c in codes[rep.frames]]))
        union[rep.frames] += 1
    assert np.all(union >= 1), "the union over replicas is every original frame"
    assert len({rep.frames.tobytes() for rep in reps}) == len(reps), "no two replicas are identical"
    for lr in label_runs(codes):
        n = factors[lr.code]
        for rep in reps:
            inside = rep.frames[(rep.frames >= lr.start) & (rep.frames < lr.end)]
            # Replica m keeps exactly the frames with (t - s) mod N == m mod N in this segment.
            assert np.array_equal(inside, np.arange(lr.start + rep.m % n, lr.end, n))
        # Offsets with different residues keep disjoint frames of the segment.
        by_residue: dict[int, set[int]] = {}
        for rep in reps:
            frames = {int(t) for t in rep.frames if lr.start <= t < lr.end}
            by_residue.setdefault(rep.m % n, set()).update(frames)
        residues = list(by_residue.values())
        for i in range(len(residues)):
            for j in range(i + 1, len(residues)):
                assert not residues[i] & residues[j]


def test_replicas_per_episode_use_the_largest_factor_present() -> None:
    codes = np.array([CASUAL] * 12 + [PRECISION] * 10, dtype=np.int8)
    reps = plan_replicas(codes, {CASUAL: 4, PRECISION: 2})
    assert [r.m for r in reps] == [0, 1, 2, 3]
    assert reps[2].frames.tolist() == [2, 6, 10, 12, 14, 16, 18, 20]  # casual offset 2, precision offset 0
    # A precision-only episode needs only its own factor's replicas.
    assert [r.m for r in plan_replicas(np.full(9, PRECISION, np.int8), {CASUAL: 4, PRECISION: 2})] == [0, 1]


def test_identical_replicas_are_deduplicated() -> None:
    # The casual segment is 1 frame long with factor 4: offsets 1, 2 and 3 keep nothing of it, so
    # replica 3 keeps the same precision frames (offset 3 mod 2 = 1) as replica 1 and is dropped.
    codes = np.array([CASUAL] * 1 + [PRECISION] * 6, dtype=np.int8)
    reps = plan_replicas(codes, {CASUAL: 4, PRECISION: 2})
    assert [r.m for r in reps] == [0, 1, 2]
    assert [r.frames.tolist() for r in reps] == [[0, 1, 3, 5], [2, 4, 6], [1, 3, 5]]
    assert replica_count(codes, {CASUAL: 4, PRECISION: 2}) == 4


@settings(max_examples=50, deadline=None)
@given(st.lists(st.sampled_from([CASUAL, PRECISION]), min_size=1, max_size=120))
def test_factor_one_everywhere_reproduces_the_episode(labels: list[int]) -> None:
    codes = np.asarray(labels, dtype=np.int8)
    reps = plan_replicas(codes, {CASUAL: 1, PRECISION: 1})
    assert len(reps) == 1
    assert np.array_equal(reps[0].frames, np.arange(codes.size))
    assert np.array_equal(action_frames(reps[0].frames, codes.size), np.arange(codes.size))


def test_factors_below_one_are_rejected() -> None:
    with pytest.raises(ValidationError, match="factors must be >= 1"):
        CompileParams(factors={"casual": 0, "precision": 2})
    with pytest.raises(ValueError, match="factors must be >= 1"):
        plan_replicas(np.zeros(5, np.int8), {CASUAL: 0, PRECISION: 1})
    # The paper's other settings are expressible.
    for prec, cas in ((1, 3), (4, 6)):
        params = parse_params({"compile": {"factors": {"precision": prec, "casual": cas}}})
        assert params.compile.factors == {"precision": prec, "casual": cas}


# -- actions and Eq. 4 -----------------------------------------------------------------------------------
def test_action_is_the_one_that_reaches_the_next_kept_state() -> None:
    # Kept 0, 4, 8, 10, 12 of 15 frames: a_{t'-1} for each stride, the last original action at the end.
    assert action_frames(np.array([0, 4, 8, 10, 12]), 15).tolist() == [3, 7, 9, 11, 14]
    assert action_frames(np.array([3]), 4).tolist() == [3]
    with pytest.raises(ValueError, match="outside an episode"):
        action_frames(np.array([0, 9]), 9)


def test_chunk_horizon_constant_velocity() -> None:
    t_len, k = 1000, 100
    x = np.outer(np.arange(t_len), [0.01, -0.02, 0.005])  # constant velocity in 3 joints
    codes = np.full(t_len, CASUAL, np.int8)
    for factor in (4, 2, 1):
        (rep, *_) = plan_replicas(codes, {CASUAL: factor, PRECISION: 1})
        kh = chunk_horizons(x, rep.frames, k)
        inside = rep.frames + k <= t_len - 1  # the original horizon fits in the episode
        assert np.all(kh[inside] == k // factor)
        hist = np.bincount(kh[kh > 0], minlength=k + 1)
        assert recommend_horizon(hist, k) == k // factor


def test_chunk_horizon_hand_computed() -> None:
    # 1-D path 0,1,2,3 then a pause (3,3,3) then 4,5. K = 4, keep every second frame from 0.
    x = np.array([0, 1, 2, 3, 3, 3, 4, 5], dtype=float)[:, None]
    kept = np.array([0, 2, 4, 6])
    # t=0: D = |0->4 frames| = 3; compiled steps 2, 1, 1 -> C(1)=2, C(2)=3 -> K'=2.
    # t=2: D over frames 2..6 = 1+0+0+1 = 2; steps 1, 1, 1 -> K'=2.
    # t=4: D over 4..7 (clipped) = 0+1+1 = 2; steps 1, 1 (6 -> last state 7) -> K'=2.
    # t=6: D = 1; step 6 -> 7 is 1 -> K'=1.
    assert chunk_horizons(x, kept, 4).tolist() == [2, 2, 2, 1]
    # No motion over the horizon: K' is undefined (-1).
    assert chunk_horizons(np.zeros((6, 2)), np.array([0, 2, 4]), 3).tolist() == [-1, -1, -1]


def test_recommend_horizon_is_the_rounded_median() -> None:
    assert recommend_horizon(np.bincount([10, 10, 30], minlength=51), 50) == 10
    assert recommend_horizon(np.bincount([10, 20, 30, 41], minlength=51), 50) == 25  # (20 + 30) / 2
    assert recommend_horizon(np.zeros(51, int), 50) is None


# -- fixtures ------------------------------------------------------------------------------------------
LENGTHS = [60, 75, 50]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 3-episode state-only dataset and a propagate-like labels folder for it."""
    root = tmp_path_factory.mktemp("compile")
    ds = make_v3_dataset(root / "raw", lengths=LENGTHS, dim=4, env_state=True)
    write_table(frame_labels(LENGTHS), root / "labels" / "frame_labels.parquet", "frame_labels")
    return ds, root / "labels"


@pytest.fixture(scope="module")
def compiled(tiny: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    ds, labels = tiny
    out = tmp_path_factory.mktemp("compiled") / "out"
    compile_dataset(ds, labels, out, CompileParams(chunk_size=20))
    return out


def _load(root: Path, **kwargs):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"espada/{root.name}", root=root, video_backend="pyav", **kwargs)


# -- end to end ----------------------------------------------------------------------------------------
def test_compiled_dataset_maps_every_frame_to_its_source(tiny: tuple[Path, Path], compiled: Path) -> None:
    ds, _ = tiny
    summary = json.loads((compiled / COMPILE_JSON).read_text())
    rep = read_table(compiled / REPLICAS_FILE, "replicas").to_pandas()
    # Precision [20, 40) with factor 2, casual factor 4: 4 replicas per episode; precision frames appear
    # in 2 of them, casual frames in 1.
    assert summary["replicas"] == 4 * len(LENGTHS) and summary["source_episodes"] == len(LENGTHS)
    assert summary["frames_in"] == sum(LENGTHS)
    assert summary["frames_out"] == len(rep) == sum(n - 20 for n in LENGTHS) + 2 * 20 * len(LENGTHS)
    assert summary["frames_uncovered"] == 0
    lengths = rep.groupby("replica_episode").size()
    assert summary["mean_speedup"] == pytest.approx(
        np.mean(
            [LENGTHS[rep[rep.replica_episode == r].source_episode.iloc[0]] / n for r, n in lengths.items()]
        ),
        abs=1e-4,
    )
    # Every source frame is kept by some replica of its episode.
    for e, n in enumerate(LENGTHS):
        assert set(rep[rep.source_episode == e].source_frame) == set(range(n))

    loaded = _load(compiled)
    assert loaded.num_episodes == summary["replicas"] and loaded.num_frames == len(rep)
    assert loaded.fps == 50
    source = DatasetReader(ds)
    episodes = {e: source.read_episode(e) for e in range(len(LENGTHS))}
    state = np.stack([loaded.hf_dataset[i]["observation.state"] for i in range(len(rep))])
    action = np.stack([loaded.hf_dataset[i]["action"] for i in range(len(rep))])
    env = np.stack([loaded.hf_dataset[i]["observation.environment_state"] for i in range(len(rep))])
    for i, r in enumerate(rep.itertuples()):
        src = episodes[r.source_episode]
        np.testing.assert_array_equal(state[i], src.state[r.source_frame])
        np.testing.assert_array_equal(action[i], src.action[r.action_frame])
        assert src.env_state is not None
        np.testing.assert_array_equal(env[i], src.env_state[r.source_frame])
    # Stride-end actions: within a replica, action_frame is the next kept frame minus one.
    for _, g in rep.groupby("replica_episode"):
        nxt = g.source_frame.to_numpy()[1:] - 1
        assert np.array_equal(g.action_frame.to_numpy()[:-1], nxt)
        assert g.action_frame.iloc[-1] == LENGTHS[g.source_episode.iloc[0]] - 1
        assert np.array_equal(g.replica_frame.to_numpy(), np.arange(len(g)))

    kh = summary["chunk_horizon"]["recommended"]
    assert 1 <= kh <= 20
    assert summary["lerobot_train"]["flags"][-2:] == [
        f"--policy.chunk_size={kh}",
        f"--policy.n_action_steps={kh}",
    ]
    man = json.loads((compiled / "manifest.json").read_text())
    assert man["stage"] == "compile" and man["metrics"]["chunk_horizon"] == kh
    assert {o["path"] for o in man["outputs"]} >= {REPLICAS_FILE, COMPILE_JSON, "meta", "data"}


@pytest.mark.slow
def test_one_act_training_step_on_the_compiled_dataset(compiled: Path) -> None:
    chunk = json.loads((compiled / COMPILE_JSON).read_text())["chunk_horizon"]["recommended"]
    loss, change = _train_one_step(compiled, chunk)
    assert np.isfinite(loss)
    assert change > 0, "an optimizer step must change the parameters"


def _train_one_step(root: Path, chunk: int) -> tuple[float, float]:
    """One ACT step (tiny model, state-only inputs) on a compiled dataset; returns (loss, param change)."""
    import torch
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.act.processor_act import make_act_pre_post_processors

    torch.manual_seed(0)
    ds = _load(root, delta_timestamps={"action": [i / 50 for i in range(chunk)]})
    features = dataset_to_policy_features(ds.meta.features)
    cfg = ACTConfig(
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        chunk_size=chunk,
        n_action_steps=chunk,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=8,
        pretrained_backbone_weights=None,
        device="cpu",
    )
    policy = ACTPolicy(cfg)
    pre, _ = make_act_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, num_workers=0)
    batch = pre(next(iter(loader)))
    assert batch["action"].shape[1:] == (chunk, 4)
    before = [p.detach().clone() for p in policy.parameters()]
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    policy.train()
    loss, _ = policy.forward(batch)
    opt.zero_grad()
    loss.backward()
    opt.step()
    change = sum(
        float((p.detach() - b).abs().sum()) for p, b in zip(policy.parameters(), before, strict=True)
    )
    return loss.item(), change


def test_bulk_writer_loads_identically_to_lerobots_add_frame_loop(
    tiny: tuple[Path, Path], tmp_path: Path
) -> None:
    ds, labels = tiny
    for writer in ("bulk", "add_frame"):
        compile_dataset(ds, labels, tmp_path / writer, CompileParams(chunk_size=20, writer=writer))
    a, b = _load(tmp_path / "bulk"), _load(tmp_path / "add_frame")
    assert a.num_frames == b.num_frames and a.num_episodes == b.num_episodes
    for i in range(a.num_frames):
        x, y = a[i], b[i]
        assert x.keys() == y.keys()
        for key in x:
            if hasattr(x[key], "shape"):
                assert np.array_equal(np.asarray(x[key]), np.asarray(y[key])), (i, key)
            else:
                assert x[key] == y[key], (i, key)
    for key in a.meta.stats:
        for stat in a.meta.stats[key]:
            np.testing.assert_array_equal(a.meta.stats[key][stat], b.meta.stats[key][stat])
    for col in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
        assert a.meta.episodes[col] == b.meta.episodes[col]
    assert (tmp_path / "bulk" / REPLICAS_FILE).read_bytes() == (
        tmp_path / "add_frame" / REPLICAS_FILE
    ).read_bytes()


def test_replicas_only_mode_writes_no_dataset(
    tiny: tuple[Path, Path], compiled: Path, tmp_path: Path
) -> None:
    ds, labels = tiny
    out = tmp_path / "scale"
    man = compile_dataset(ds, labels, out, CompileParams(chunk_size=20, write_dataset=False))
    assert sorted(p.name for p in out.iterdir()) == [COMPILE_JSON, "manifest.json", REPLICAS_FILE]
    assert read_table(out / REPLICAS_FILE, "replicas").equals(
        read_table(compiled / REPLICAS_FILE, "replicas")
    )
    assert pq.ParquetFile(out / REPLICAS_FILE).num_row_groups == len(LENGTHS)  # one per source episode
    summary = json.loads((out / COMPILE_JSON).read_text())
    assert summary["dataset_written"] is False and man.metrics["replicas"] == 4 * len(LENGTHS)


def test_segments_labels_compile_like_frame_labels(
    tiny: tuple[Path, Path], compiled: Path, tmp_path: Path
) -> None:
    ds, _ = tiny
    # Ground-truth style segments (like DIR/sim/phases.parquet); two adjacent casual rows form one run.
    segs: dict[str, list] = {
        "episode_index": [],
        "start": [],
        "end": [],
        "label": [],
        "source": [],
        "note": [],
    }
    for e, n in enumerate(LENGTHS):
        for a, b, lab in ((0, 10, "casual"), (10, 20, "casual"), (20, 40, "precision"), (40, n, "casual")):
            for key, v in zip(segs, (e, a, b, lab, "truth", "phase"), strict=True):
                segs[key].append(v)
    write_table(segs, tmp_path / "phases.parquet", "segments")
    out = tmp_path / "out"
    compile_dataset(ds, tmp_path / "phases.parquet", out, CompileParams(chunk_size=20, write_dataset=False))
    assert read_table(out / REPLICAS_FILE, "replicas").equals(
        read_table(compiled / REPLICAS_FILE, "replicas")
    )
    assert json.loads((out / COMPILE_JSON).read_text())["labels_schema"] == "segments"


# -- bad input -----------------------------------------------------------------------------------------
def _segments(rows: list[tuple[int, int, int, str]]) -> dict[str, list]:
    return {
        "episode_index": [r[0] for r in rows],
        "start": [r[1] for r in rows],
        "end": [r[2] for r in rows],
        "label": [r[3] for r in rows],
        "source": ["manual"] * len(rows),
    }


def _full_cover(skip: int | None = None) -> list[tuple[int, int, int, str]]:
    return [(e, 0, n, "casual") for e, n in enumerate(LENGTHS) if e != skip]


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        (
            [*_full_cover(skip=1), (1, 0, 30, "casual"), (1, 35, 75, "precision")],
            r"episode 1: frame\(s\) 30-34 are not covered",
        ),
        (
            [*_full_cover(skip=2), (2, 0, 30, "casual"), (2, 25, 50, "precision")],
            r"episode 2: segments overlap on frame\(s\) 25-29",
        ),
        ([*_full_cover(skip=0), (0, 0, 61, "casual")], r"episode 0: segment \[0, 61\) is outside"),
        ([*_full_cover(), (7, 0, 10, "casual")], r"episode\(s\) \[7\] that the dataset does not have"),
    ],
)
def test_bad_segments_are_rejected_naming_episode_and_frames(
    tiny: tuple[Path, Path], tmp_path: Path, rows: list, message: str
) -> None:
    ds, _ = tiny
    write_table(_segments(rows), tmp_path / "labels" / "segments.parquet", "segments")
    out = tmp_path / "out"
    with pytest.raises(LabelsError, match=message):
        compile_dataset(ds, tmp_path / "labels", out, CompileParams())
    assert not out.exists()
    assert not list(tmp_path.glob(".out.*")), "no temporary folder is left behind"


def test_unlabelled_episodes_are_named_and_left_out_or_refused(
    tiny: tuple[Path, Path], tmp_path: Path
) -> None:
    ds, _ = tiny
    write_table(_segments(_full_cover(skip=1)), tmp_path / "labels" / "segments.parquet", "segments")
    with pytest.raises(
        LabelsError, match=r"1 of 3 episodes of .* are not compiled \(1\): compile.require_all"
    ):
        compile_dataset(ds, tmp_path / "labels", tmp_path / "strict", CompileParams(require_all=True))
    assert not (tmp_path / "strict").exists()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        compile_dataset(ds, tmp_path / "labels", tmp_path / "out", CompileParams(write_dataset=False))
    left = [w for w in caught if issubclass(w.category, LeftOutWarning)]
    assert len(left) == 1 and "(1): no labels" in str(left[0].message)
    summary = json.loads((tmp_path / "out" / COMPILE_JSON).read_text())
    assert summary["episodes"] == [0, 2] and summary["source_episodes"] == 2
    # --episodes: a labelled subset compiles; an unlabelled episode in it is an error naming it
    compile_dataset(ds, tmp_path / "labels", tmp_path / "sub", CompileParams(write_dataset=False), [2])
    assert json.loads((tmp_path / "sub" / COMPILE_JSON).read_text())["episodes"] == [2]
    with pytest.raises(LabelsError, match=r"--episodes \[1\] have no labels"):
        compile_dataset(ds, tmp_path / "labels", tmp_path / "sub2", CompileParams(), [1, 2])


def test_bad_frame_labels_are_rejected(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    ds, _ = tiny
    rows = frame_labels(LENGTHS)
    drop = [
        i
        for i, (e, t) in enumerate(zip(rows["episode_index"], rows["frame_index"], strict=True))
        if e == 2 and 5 <= t < 9
    ]
    missing = {k: [v for i, v in enumerate(vals) if i not in set(drop)] for k, vals in rows.items()}
    write_table(missing, tmp_path / "missing" / "frame_labels.parquet", "frame_labels")
    with pytest.raises(LabelsError, match=r"episode 2: frame\(s\) 5-8 have no label"):
        compile_dataset(ds, tmp_path / "missing", tmp_path / "out", CompileParams())
    dup = {k: [*vals, vals[3]] for k, vals in rows.items()}
    write_table(dup, tmp_path / "dup.parquet", "frame_labels")
    with pytest.raises(LabelsError, match=r"episode 0: frame\(s\) 3 are labelled more than once"):
        compile_dataset(ds, tmp_path / "dup.parquet", tmp_path / "out", CompileParams())
    extra = frame_labels([*LENGTHS, 5])
    write_table(extra, tmp_path / "extra.parquet", "frame_labels")
    with pytest.raises(LabelsError, match=r"episode\(s\) \[3\] that the dataset does not have"):
        compile_dataset(ds, tmp_path / "extra.parquet", tmp_path / "out", CompileParams())
    (tmp_path / "empty").mkdir()
    with pytest.raises(LabelsError, match=r"expected frame_labels\.parquet or segments\.parquet"):
        compile_dataset(ds, tmp_path / "empty", tmp_path / "out", CompileParams())
    with pytest.raises(OutputError, match="is the dataset input"):
        compile_dataset(ds, tmp_path / "dup.parquet", ds, CompileParams())
    assert not (tmp_path / "out").exists()


def test_frame_labels_in_any_row_order_give_each_frames_code(tmp_path: Path) -> None:
    """load_frame_codes maps each row's label to its code by episode and frame, whether the rows come
    in propagate's (episode, frame) order or shuffled (then sorted), and still finds a duplicate."""
    from tasks.compile.labels import load_frame_codes

    lengths = [7, 12, 5]
    rows = frame_labels(lengths, precision=(2, 6))
    want = {e: np.array([1 if 2 <= t < 6 else 0 for t in range(n)], np.int8) for e, n in enumerate(lengths)}
    shuffled = np.random.default_rng(0).permutation(len(rows["label"]))
    for name, order in (("ordered", np.arange(len(shuffled))), ("shuffled", shuffled)):
        table = {k: [v[i] for i in order] for k, v in rows.items()}
        write_table(table, tmp_path / f"{name}.parquet", "frame_labels")
        codes, _, schema = load_frame_codes(tmp_path / f"{name}.parquet", dict(enumerate(lengths)))
        assert schema == "frame_labels" and sorted(codes) == [0, 1, 2], name
        for e, c in codes.items():
            assert c.dtype == np.int8 and c.tolist() == want[e].tolist(), (name, e)
    dup = {k: [*(v[i] for i in shuffled), v[8]] for k, v in rows.items()}  # episode 1, frame 1 twice
    write_table(dup, tmp_path / "dup.parquet", "frame_labels")
    with pytest.raises(LabelsError, match=r"episode 1: frame\(s\) 1 are labelled more than once"):
        load_frame_codes(tmp_path / "dup.parquet", dict(enumerate(lengths)))


def test_earlier_output_is_replaced_whole_and_a_foreign_folder_is_refused(
    tiny: tuple[Path, Path], tmp_path: Path
) -> None:
    ds, labels = tiny
    out = tmp_path / "out"
    compile_dataset(ds, labels, out, CompileParams(chunk_size=20, write_dataset=False))
    (out / "stale.txt").write_text("a file in an earlier compile output")
    compile_dataset(ds, labels, out, CompileParams(chunk_size=10, write_dataset=False))
    assert not (out / "stale.txt").exists() and (out / REPLICAS_FILE).is_file()
    assert not list(tmp_path.glob(".out.*"))
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("a person's file")
    with pytest.raises(OutputError, match="not an espada stage output"):
        compile_dataset(ds, labels, mine, CompileParams(write_dataset=False))
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


def test_cli_compile(tiny: tuple[Path, Path], tmp_path: Path) -> None:

    ds, labels = tiny
    (tmp_path / "empty").mkdir()
    params = tmp_path / "params.yaml"
    params.write_text(
        "compile:\n  factors: {precision: 1, casual: 3}\n  chunk_size: 30\n  write_dataset: false\n"
    )
    res = espada_stage(
        "compile", dataset=str(ds), labels=str(labels), out=str(tmp_path / "out"), params=str(params)
    )
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "out" / COMPILE_JSON).read_text())
    assert summary["factors"] == {"precision": 1, "casual": 3} and summary["replicas"] == 3 * len(LENGTHS)
    res = espada_stage("compile", dataset=str(ds), labels=str(tmp_path / "empty"), out=str(tmp_path / "out2"))
    assert res.exit_code == 2 and "frame_labels.parquet" in res.output


# -- videos --------------------------------------------------------------------------------------------
VIDEO_LENGTHS = [24, 18]
CAM = "observation.images.top"


def _brightness(t: int) -> int:
    return (t * 9) % 240 + 8


@pytest.fixture(scope="module")
def video_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two episodes with a 32x48 camera whose frame t is a flat image of brightness _brightness(t)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("video")
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
        CAM: {"dtype": "video", "shape": (32, 48, 3), "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create("test/video", fps=50, features=features, root=root / "raw", use_videos=True)
    for n in VIDEO_LENGTHS:
        for t in range(n):
            ds.add_frame(
                {
                    "observation.state": np.array([t, 0], np.float32),
                    "action": np.array([t + 1, 0], np.float32),
                    CAM: np.full((32, 48, 3), _brightness(t), np.uint8),
                    "task": "video task",
                }
            )
        ds.save_episode()
    ds.finalize()
    write_table(frame_labels(VIDEO_LENGTHS, precision=(6, 12)), root / "labels.parquet", "frame_labels")
    return root / "raw", root / "labels.parquet"


def test_cameras_are_reencoded_with_the_kept_frames(video_dataset: tuple[Path, Path], tmp_path: Path) -> None:
    ds, labels = video_dataset
    out = tmp_path / "out"
    compile_dataset(ds, labels, out, CompileParams(chunk_size=10, video="reencode"))
    rep = read_table(out / REPLICAS_FILE, "replicas").to_pandas()
    loaded = _load(out)
    assert loaded.meta.video_keys == [CAM] and loaded.num_frames == len(rep)
    for i, r in enumerate(rep.itertuples()):
        item = loaded[i]
        assert int(item["observation.state"][0]) == r.source_frame
        assert int(item["action"][0]) == r.action_frame + 1
        assert float(item[CAM].mean()) * 255 == pytest.approx(_brightness(r.source_frame), abs=3)
    assert json.loads((out / COMPILE_JSON).read_text())["cameras"] == [CAM]


def test_missing_videos_skip_the_camera_or_fail(video_dataset: tuple[Path, Path], tmp_path: Path) -> None:
    import shutil

    ds, labels = video_dataset
    broken = tmp_path / "broken"
    shutil.copytree(ds, broken)
    for mp4 in (broken / "videos").rglob("*.mp4"):
        mp4.unlink()
    with pytest.raises(DatasetError, match=r"camera 'observation.images.top': source video missing"):
        compile_dataset(broken, labels, tmp_path / "strict", CompileParams(missing_video="fail"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        compile_dataset(broken, labels, tmp_path / "out", CompileParams(chunk_size=10))
    assert any(issubclass(w.category, MissingCameraWarning) and CAM in str(w.message) for w in caught)
    summary = json.loads((tmp_path / "out" / COMPILE_JSON).read_text())
    assert summary["cameras"] == [] and CAM in summary["cameras_skipped"]
    assert _load(tmp_path / "out").meta.video_keys == []


@pytest.mark.slow
def test_simulated_sample_with_ground_truth_phases(tmp_path: Path) -> None:
    """The simulator's own output: 2 ALOHA episodes (state only) and its ``sim/phases.parquet``."""
    from tasks.params import SampleParams

    raw = tmp_path / "raw"
    run("sample", raw, params_with(sample=SampleParams(episodes=2)))
    out = tmp_path / "compiled"
    compile_dataset(raw, raw / "sim" / "phases.parquet", out, CompileParams())
    summary = json.loads((out / COMPILE_JSON).read_text())
    assert summary["frames_in"] == DatasetReader(raw).summary()["frames"]
    assert summary["frames_uncovered"] == 0 and summary["mean_speedup"] > 1.5
    assert summary["label_frames_in"]["precision"] > 0 and summary["label_frames_in"]["casual"] > 0
    chunk = summary["chunk_horizon"]["recommended"]
    assert 1 <= chunk <= 100
    loaded = _load(out, delta_timestamps={"action": [i / 50 for i in range(chunk)]})
    assert loaded.num_frames == summary["frames_out"] and loaded[0]["action"].shape == (chunk, 14)


def test_splits_keep_every_replica_of_a_source_on_one_side(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    ds, labels = tiny
    out = tmp_path / "split"
    compile_dataset(ds, labels, out, CompileParams(chunk_size=20, val_fraction=0.3))
    info = json.loads((out / "meta" / "info.json").read_text())
    rep = read_table(out / REPLICAS_FILE, "replicas").to_pandas()
    n = int(rep.replica_episode.max()) + 1
    first_val = int(rep[rep.source_episode == 2].replica_episode.min())
    assert info["splits"] == {"train": f"0:{first_val}", "val": f"{first_val}:{n}"}
    train = set(rep[rep.replica_episode < first_val].source_episode)
    val = set(rep[rep.replica_episode >= first_val].source_episode)
    assert train == {0, 1} and val == {2} and not train & val
    summary = json.loads((out / COMPILE_JSON).read_text())
    assert summary["val_source_episodes"] == [2]
    assert (
        f"--dataset.episodes=[{','.join(str(e) for e in range(first_val))}]"
        in summary["lerobot_train"]["flags"]
    )
    loaded = _load(out)
    assert loaded.meta.info["splits"] == info["splits"]
    default = tmp_path / "all_train"
    compile_dataset(ds, labels, default, CompileParams(chunk_size=20))
    assert json.loads((default / "meta" / "info.json").read_text())["splits"] == {"train": f"0:{n}"}
