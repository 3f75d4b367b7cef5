"""Planning a run without Prefect: which stages apply, their inputs and episodes, what is up to date."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from flows.pipeline import shard_episodes
from flows.plan import RunConfig, plan_run, stage_episodes
from tasks.params import Params, SeedLabelsParams
from tasks.stages import plan_stages
from tests.factories import make_v3_dataset


def test_plan_skips_what_cannot_run(tmp_path: Path) -> None:
    default = plan_stages(Params(), True, (True, False))
    assert default["sample"] is None and default["relations"] is None
    assert "world" in (default["tracks"] or "")
    camera = Params.model_validate({"relations": {"source": "camera"}})
    assert "render: top" in (plan_stages(camera, True, (True, False))["tracks"] or "")
    rendered = Params.model_validate({"relations": {"source": "camera"}, "sample": {"render": "top"}})
    plan = plan_stages(rendered, True, (True, True))
    assert plan["tracks"] is None and plan["relations"] is None
    plan = plan_stages(Params(), False, (False, False))
    assert plan["sample"] and plan["tracks"] and plan["relations"]
    assert plan["seed_labels"] is None and plan["propagate"] is None and plan["compile"] is None


def test_a_fresh_user_dataset_plans_to_run_and_a_finished_one_is_up_to_date(tmp_path: Path) -> None:
    ds = make_v3_dataset(tmp_path / "mine", lengths=[40, 45], dim=4)
    (tmp_path / ".git").mkdir()
    cfg = RunConfig.make(tmp_path, params=None, dataset=ds)
    plan = plan_run(cfg, Params())
    assert [s.state for s in plan.stages] == [
        "Skipped",
        "Skipped",
        "Skipped",
        "Pending",
        "Pending",
        "Pending",
    ]
    assert plan.stages[4].prepared is None, "propagate's input does not exist yet: not prepared"
    assert not plan.up_to_date
    from tasks.contract import run_stage

    for s in ("seed_labels", "propagate", "compile"):
        from flows.plan import stage_inputs

        run_stage(s, stage_inputs(cfg, Params(), s, ["seed_labels", "propagate"]), Params(), cfg.out(s))
    again = plan_run(cfg, Params())
    assert again.up_to_date and [s.state for s in again.stages][3:] == ["Cached"] * 3
    assert cfg.data == tmp_path / "data" / "mine"


def test_episode_subsets_reach_each_stage(tmp_path: Path) -> None:
    cfg = RunConfig.make(tmp_path, params=None, episodes=[1, 2, 4, 5])
    assert stage_episodes(cfg, Params(), "propagate") == [1, 2, 4, 5]
    assert stage_episodes(cfg, Params(), "seed_labels") == [1], "the subset's first episode seeds"
    seeded = Params(seed_labels=SeedLabelsParams(seed_episode=4))
    assert stage_episodes(cfg, seeded, "seed_labels") == [4]
    with pytest.raises(ValueError, match=r"seed_labels.seed_episode 0 is not among --episodes"):
        stage_episodes(cfg, Params(seed_labels=SeedLabelsParams(seed_episode=0)), "seed_labels")
    assert stage_episodes(cfg, Params(), "sample") is None
    assert not cfg.is_dvc_pipeline


def test_oracle_rows_decide_relations_for_a_dataset_with_sim_truth(tmp_path: Path) -> None:
    from tasks.stages import oracle_rows

    user = tmp_path / "user"
    (user / "sim").mkdir(parents=True)
    assert oracle_rows(user, Params()) == (False, False)
    pq.write_table(pa.table({"camera": ["world", "world"]}), user / "sim" / "oracle.parquet")
    assert oracle_rows(user, Params()) == (True, False)


def test_shards_are_contiguous_and_cover_every_episode() -> None:
    assert shard_episodes([4, 0, 1, 2, 3], 2) == [[0, 1, 2], [3, 4]]
    assert shard_episodes([7], 4) == [[7]]
    assert [e for s in shard_episodes(list(range(11)), 3) for e in s] == list(range(11))


def test_a_persons_seed_and_drawn_keyframes_are_the_runs_inputs(tmp_path: Path) -> None:
    """What `espada studio` saves in the data folder reaches `espada run` and `dvc.yaml` alike: the seed
    as seed_labels' ``manual`` input, the keyframes as tracks' input unless ``tracks.keyframes`` names a
    file."""
    from flows.dvc import dvc_yaml
    from flows.plan import PERSON_KEYFRAMES, PERSON_SEED, stage_inputs
    from tasks.stages import ORDER

    cfg = RunConfig.make(tmp_path, params=None)
    p = Params.model_validate({"relations": {"source": "camera"}, "sample": {"render": "top"}})
    assert stage_inputs(cfg, p, "tracks", list(ORDER))["keyframes"] is None
    assert stage_inputs(cfg, p, "seed_labels", list(ORDER))["manual"] is None
    drawn = cfg.data / PERSON_KEYFRAMES
    drawn.parent.mkdir(parents=True)
    drawn.write_text("keyframes: []\n")
    (cfg.data / PERSON_SEED).mkdir(parents=True)
    (cfg.data / PERSON_SEED / "segments.parquet").write_bytes(b"")
    assert stage_inputs(cfg, p, "tracks", list(ORDER))["keyframes"] == drawn
    assert stage_inputs(cfg, p, "seed_labels", list(ORDER))["manual"] == cfg.data / PERSON_SEED
    named = p.model_copy(update={"tracks": p.tracks.model_copy(update={"keyframes": "boxes.yaml"})})
    assert stage_inputs(cfg, named, "tracks", list(ORDER))["keyframes"] == tmp_path / "boxes.yaml"

    stages = dvc_yaml(p, person_seed=True, person_keyframes=True)["stages"]
    assert "--keyframes data/labels/keyframes.yaml" in stages["tracks"]["cmd"]
    assert "data/labels/keyframes.yaml" in stages["tracks"]["deps"]
    assert "data/labels/seed" in stages["seed_labels"]["deps"]
    assert "data/labels/keyframes.yaml" not in str(dvc_yaml(p)["stages"]["tracks"])
    assert "boxes.yaml" in dvc_yaml(named, person_keyframes=True)["stages"]["tracks"]["cmd"]
