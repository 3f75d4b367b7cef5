"""Bad input, as a user would make it, through the CLI: one clear line naming the file, key or episode;
no traceback; not one byte of the inputs (or of an earlier good output) changed; nothing published.

Each case copies the real G1 subset (v2.1), breaks one thing, and runs `espada stage propagate` (or the
command the case is about). An internal error, by contrast, always shows its traceback.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from flows.cli import app

HAND_LABELS = Path(__file__).resolve().parents[2] / "benchmarks" / "data" / "g1_hand_labels.csv"
EP3 = "data/chunk-000/episode_000003.parquet"


def digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _inputs(tmp: Path, g1_root: Path) -> tuple[Path, Path]:
    ds = tmp / "g1"
    shutil.copytree(g1_root / "meta", ds / "meta")
    shutil.copytree(g1_root / "data", ds / "data")
    seed = tmp / "seed.csv"
    pl.read_csv(HAND_LABELS).filter(pl.col("episode_index") == 1).write_csv(seed)
    return ds, seed


@pytest.fixture
def case(tmp_path: Path, g1_root: Path) -> dict[str, Path]:
    ds, seed = _inputs(tmp_path, g1_root)
    return {"ds": ds, "seed": seed, "out": tmp_path / "labels", "tmp": tmp_path}


def propagate(
    case: dict[str, Path], *flags: str, out: Path | None = None
) -> tuple[int, str, BaseException | None]:
    """``espada stage propagate`` on the case's dataset and seed into its ``--out`` (or ``out``)."""
    where = case["out"] if out is None else out
    return run(
        "stage", "propagate", "--dataset", str(case["ds"]), "--seed-labels", str(case["seed"]), "--out", str(where),
        *flags,
    )  # fmt: skip


@pytest.fixture(scope="module")
def good_labels(tmp_path_factory: pytest.TempPathFactory, g1_root: Path) -> Path:
    """A good propagate output of the unbroken dataset (made once; each case gets a copy)."""
    tmp = tmp_path_factory.mktemp("good")
    ds, seed = _inputs(tmp, g1_root)
    code, output, _ = run(
        "stage", "propagate", "--dataset", str(ds), "--seed-labels", str(seed), "--out", str(tmp / "labels")
    )
    assert code == 0, output
    return tmp / "labels"


@pytest.fixture
def earlier(case: dict[str, Path], good_labels: Path) -> dict[str, str]:
    """An earlier good output in the case's ``--out``; returns its digest to compare afterwards."""
    shutil.copytree(good_labels, case["out"])
    return digest(case["out"])


def _info(ds: Path, change: Callable[[dict], None]) -> None:
    path = ds / "meta" / "info.json"
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def _table(ds: Path, change: Callable[[pa.Table], pa.Table]) -> None:
    path = ds / EP3
    pq.write_table(change(pq.read_table(path)), path)


BREAKS: dict[str, tuple[Callable[[Path], object], str]] = {
    "fps zero": (
        lambda ds: _info(ds, lambda d: d.update(fps=0)),
        r"meta/info.json: key 'fps' is 0; expected a positive",
    ),
    "fps text": (
        lambda ds: _info(ds, lambda d: d.update(fps="30")),
        r"key 'fps' is '30'; expected a positive finite",
    ),
    "fps bool": (lambda ds: _info(ds, lambda d: d.update(fps=True)), r"key 'fps' is True"),
    "fps infinite": (lambda ds: _info(ds, lambda d: d.update(fps=float("inf"))), r"key 'fps' is inf"),
    "fps disagrees with timestamps": (
        lambda ds: _info(ds, lambda d: d.update(fps=50)),
        r"episode_000000.parquet: episode 0, column 'timestamp' advances by 0.0333.* s per frame \(30 fps\) but "
        r"meta/info.json says fps 50",
    ),
    "shape of strings": (
        lambda ds: _info(ds, lambda d: d["features"]["action"].update(shape=["26"])),
        r"feature 'action' has shape \['26'\]; expected a list of positive integers",
    ),
    "shape not a list": (
        lambda ds: _info(ds, lambda d: d["features"]["observation.state"].update(shape=26)),
        r"feature 'observation.state' has shape 26",
    ),
    "zero-byte data file": (
        lambda ds: (ds / EP3).write_bytes(b""),
        r"episode_000003.parquet: not a readable Parquet file \(0 bytes",
    ),
    "truncated data file": (
        lambda ds: (ds / EP3).write_bytes((ds / EP3).read_bytes()[:5000]),
        r"episode_000003.parquet: not a readable Parquet file \(5000 bytes",
    ),
    "rows of another episode": (
        lambda ds: shutil.copy(ds / "data/chunk-000/episode_000004.parquet", ds / EP3),
        r"episode_000003.parquet: column 'episode_index' holds episode\(s\) \[4\]; this file is episode 3's",
    ),
    "duplicate frame_index": (
        lambda ds: _table(ds, lambda t: pa.concat_tables([t, t.slice(10, 1)])),
        r"episode_000003.parquet: episode 3, column 'frame_index': frame\(s\) 10 appear more than once",
    ),
    "missing frame_index": (
        lambda ds: _table(ds, lambda t: pa.concat_tables([t.slice(0, 10), t.slice(12)])),
        r"episode_000003.parquet: episode 3, column 'frame_index': \d+ rows \(frame\(s\) 10-11 missing\)",
    ),
    "non-finite action": (
        lambda ds: _table(
            ds,
            lambda t: t.set_column(
                t.schema.get_field_index("action"),
                "action",
                pa.array(
                    [[float("nan")] * 26, *t.column("action").to_pylist()[1:]], t.schema.field("action").type
                ),
            ),
        ),
        r"episode 3, column 'action' has non-finite values \(first at frame 0, dim 0\)",
    ),
    "info.json not JSON": (
        lambda ds: (ds / "meta" / "info.json").write_text("{fps: 30"),
        r"meta/info.json: not valid JSON",
    ),
    # the hostile probe's cases (issue 29)
    "info.json binary": (
        lambda ds: (ds / "meta" / "info.json").write_bytes(b"\x00\x01\x89PNG\r\n\x1a\n"),
        r"meta/info.json: not valid JSON \(not UTF-8 text: byte 2",
    ),
    "info.json a list": (
        lambda ds: (ds / "meta" / "info.json").write_text("[30, 26]"),
        r"meta/info.json: expected a JSON object with codebase_version, fps and features, got list",
    ),
    "no episodes listed": (  # was blamed on the seed file
        lambda ds: (ds / "meta" / "episodes.jsonl").write_text(""),
        r"meta/episodes.jsonl: lists no episodes \(meta/info.json says total_episodes 10\)",
    ),
}


def run(*args: str) -> tuple[int, str, BaseException | None]:
    res = CliRunner().invoke(app, list(args))
    return res.exit_code, " ".join(res.output.split()), res.exception


@pytest.mark.parametrize("name", list(BREAKS))
def test_a_broken_dataset_is_one_clear_line_and_changes_nothing(
    case: dict[str, Path], earlier: dict[str, str], name: str
) -> None:
    brk, message = BREAKS[name]
    ds, seed, out = case["ds"], case["seed"], case["out"]
    brk(ds)
    before = digest(ds)
    code, output, exc = run(
        "stage", "propagate", "--dataset", str(ds), "--seed-labels", str(seed), "--out", str(out)
    )
    assert code == 2 and isinstance(exc, SystemExit), output
    import re

    assert re.search(message, output), output
    assert "Traceback" not in output and output.count("error:") == 1
    assert digest(ds) == before, "the input dataset was changed"
    assert digest(out) == earlier, "the earlier good output was changed"
    assert not list(case["tmp"].glob(".labels.*")), "nothing is left behind on a failure"


def test_a_broken_dataset_publishes_nothing_where_there_was_no_output(case: dict[str, Path]) -> None:
    brk, message = BREAKS["truncated data file"]
    brk(case["ds"])
    code, output, _ = propagate(case)
    assert code == 2 and re.search(message, output) and "Traceback" not in output, output
    assert not case["out"].exists() and not list(case["tmp"].glob(".labels.*"))


@pytest.mark.parametrize(
    ("episodes", "message"),
    [
        ("", r"--episodes '': '' is not an episode index"),
        ("5-3", r"range '5-3' is reversed; write 3-5"),
        ("1,2,1", r"episode\(s\) \[1\] listed more than once"),
        ("1,x", r"'x' is not an episode index"),
        ("0-3,2", r"episode\(s\) \[2\] listed more than once"),
        ("42", r"episode 42 does not exist; the dataset has episodes 0-9"),
        ("0-100000000000", r"lists 100,000,000,001 episodes; at most 1,000,000"),  # was a MemoryError
    ],
)
def test_bad_episode_lists_are_errors_not_empty_outputs(
    case: dict[str, Path], earlier: dict[str, str], episodes: str, message: str
) -> None:
    code, output, _ = propagate(case, "--episodes", episodes)
    import re

    assert code == 2 and re.search(message, output), output
    assert "Traceback" not in output and digest(case["out"]) == earlier


PARAMS: dict[str, tuple[bytes, str]] = {
    "not UTF-8": ("propagate:\n  rho: 0.1 # caf\xe9\n".encode("latin-1"), r"params.yaml: not UTF-8 text"),
    "binary": (b"\x00\x01\x02PK\x03\x04", r"params.yaml: a binary file, not YAML text"),
    "duplicate key": (b"propagate:\n  rho: 0.1\n  rho: 0.2\n", r"duplicate key 'rho'"),
    "bool for a number": (b"propagate:\n  rho: true\n", r"propagate.rho"),
    "string for an int": (
        b"propagate:\n  snap_window: '12'\n",
        r"propagate.snap_window: Input should be a valid integer",
    ),
    "unknown key": (b"propagate:\n  rhoo: 0.1\n", r"propagate.rhoo: Extra inputs are not permitted"),
    "invalid vcodec": (b"compile:\n  vcodec: divx\n", r"compile.vcodec: Input should be 'libsvtav1'"),
    "moved key": (
        b"propagate:\n  gripper: {lookahead: 4}\n",
        r"propagate.gripper moved to the top-level section 'gripper'",
    ),
    "not a mapping": (b"- 1\n- 2\n", r"expected a mapping of stage sections, got list"),
    "repo_id a path": (
        b"compile:\n  repo_id: ../../../x\n",
        r"compile.repo_id: Value error, '../../../x' is not a hub repo id",
    ),
    "alias bomb": (  # 9 levels of 9 aliases: 9**9 strings; took 9 s and printed a 28 MB error
        b"a: &a [x,x,x,x,x,x,x,x,x]\n"
        + b"".join(
            f"{n}: &{n} [{','.join([f'*{p}'] * 9)}]\n".encode()
            for p, n in zip("abcdefgh", "bcdefghi", strict=True)
        )
        + b"propagate: {rho: *i}\n",
        r"its aliases expand it beyond 100,000 nodes \(an alias bomb\?\)",
    ),
}


@pytest.mark.parametrize("name", list(PARAMS))
def test_a_bad_params_file_is_rejected_at_load(
    case: dict[str, Path], earlier: dict[str, str], name: str
) -> None:
    text, message = PARAMS[name]
    params = case["tmp"] / "params.yaml"
    params.write_bytes(text)
    code, output, _ = propagate(case, "--params", str(params))
    import re

    assert code == 2 and re.search(message, output), output
    assert "Traceback" not in output and digest(case["out"]) == earlier
    assert params.read_bytes() == text
    assert len(output) < 1000, "one short line, not the expanded document"


def test_bad_overrides_are_rejected_like_the_file(case: dict[str, Path], earlier: dict[str, str]) -> None:
    for flag, message in (
        ("--propagate.rho=true", "propagate.rho"),
        ("--compile.vcodec=divx", "compile.vcodec"),
        ("--propagate", "unexpected argument '--propagate'"),
        ("--nosuch.key=1", "nosuch: Extra inputs are not permitted"),
        ("--compile.repo_id=../../../x", "'../../../x' is not a hub repo id"),
        (
            "--propagate.rho=[&a [1,1,1,1,1,1,1,1,1,1], &b [*a,*a,*a,*a,*a,*a,*a,*a,*a,*a], "
            "&c [*b,*b,*b,*b,*b,*b,*b,*b,*b,*b], &d [*c,*c,*c,*c,*c,*c,*c,*c,*c,*c], [*d,*d,*d,*d,*d,*d,*d,*d,*d,*d]]",
            "an alias bomb",
        ),
    ):
        code, output, _ = propagate(case, flag)
        assert code == 2 and message in output, (flag, output)
        assert "Traceback" not in output and digest(case["out"]) == earlier, flag


def test_a_corrupt_input_manifest_is_an_error(case: dict[str, Path], earlier: dict[str, str]) -> None:
    seed_dir = case["tmp"] / "seed_dir"
    seed_dir.mkdir()
    pl.read_csv(case["seed"]).with_columns(pl.lit("manual").alias("source")).write_parquet(
        seed_dir / "segments.parquet"
    )
    (seed_dir / "manifest.json").write_text('{"stage": "seed_labels", "fing')
    code, output, _ = run(
        "stage",
        "propagate",
        "--dataset",
        str(case["ds"]),
        "--seed-labels",
        str(seed_dir),
        "--out",
        str(case["out"]),
    )
    assert code == 2 and "seed_dir/manifest.json: corrupt stage manifest" in output, output
    assert "Traceback" not in output and digest(case["out"]) == earlier


def test_an_output_over_an_input_or_a_foreign_folder_is_refused(case: dict[str, Path]) -> None:
    ds = case["ds"]
    before = digest(ds)
    base = ["stage", "propagate", "--dataset", str(ds), "--seed-labels", str(case["seed"]), "--out"]
    for out, message in (
        (ds, "is the dataset input"),
        (ds / "data", "lies inside the dataset input"),
        (ds / "meta", "lies inside the dataset input"),
        (case["tmp"], "contains the dataset input"),
    ):
        code, output, _ = run(*base, str(out))
        assert code == 2 and message in output, output
    assert digest(ds) == before
    mine = case["tmp"] / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    code, output, _ = run(*base, str(mine))
    assert code == 2 and "not an espada stage output" in output
    assert (mine / "notes.txt").read_text() == "mine"
    # an earlier good output stays byte for byte as it was when a later run fails
    assert run(*base, str(case["out"]))[0] == 0
    good = digest(case["out"])
    pl.DataFrame({"episode_index": [1], "start": [0], "end": [5], "label": ["casual"]}).write_csv(
        case["seed"]
    )
    code, output, _ = run(*base, str(case["out"]))
    assert code == 2 and "episode 1: gap" in output
    assert digest(case["out"]) == good


def test_an_internal_error_shows_its_traceback(
    case: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    import tasks.propagate.stage as stage

    def broken(*_: object, **__: object) -> None:
        raise ValueError("a bug in the stage, not bad input")

    monkeypatch.setattr(stage, "propagate_labels", broken)
    res = CliRunner().invoke(
        app,
        [
            "stage",
            "propagate",
            "--dataset",
            str(case["ds"]),
            "--seed-labels",
            str(case["seed"]),
            "--out",
            str(case["out"]),
        ],
    )
    assert res.exit_code == 1 and isinstance(res.exception, ValueError)
    assert "a bug in the stage" in str(res.exception)


def test_evaluate_plot_and_report_never_write_into_an_input(case: dict[str, Path]) -> None:
    """The commands that are not stages refuse the same overlaps, before any work, and leave the
    inputs and a person's folder byte for byte as they were."""
    ds, tmp = case["ds"], case["tmp"]
    assert (
        run(
            "stage",
            "propagate",
            "--dataset",
            str(ds),
            "--seed-labels",
            str(case["seed"]),
            "--out",
            str(case["out"]),
        )[0]
        == 0
    )
    before, labels = digest(ds), digest(case["out"])
    for out in (ds, ds / "results"):
        code, output, _ = run(
            "evaluate", "policy", "--dataset", str(ds), "--conditions", "original", "--out", str(out)
        )
        assert code == 2 and "the dataset input" in output and "Traceback" not in output, output
    mine = tmp / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    code, output, _ = run(
        "evaluate", "policy", "--dataset", str(ds), "--conditions", "original", "--out", str(mine)
    )
    assert code == 2 and "notes.txt, which espada evaluate policy did not write" in output, output
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    from tasks.evaluate.policy import check_evaluation_out

    earlier = tmp / "eval"  # an earlier (or interrupted) evaluation's folder is its own to rewrite
    (earlier / "sample").mkdir(parents=True)
    (earlier / "results.md").write_text("| act |")
    check_evaluation_out(earlier, ds)
    for out in (case["out"] / "timeline.png", case["out"] / "segments.parquet", ds / "timeline.png"):
        code, output, _ = run(
            "plot", "segments", "--segments", str(case["out"]), "--truth", str(ds), "--out", str(out)
        )
        assert code == 2 and "refusing to write there" in output, output
    assert digest(ds) == before and digest(case["out"]) == labels
    assert run("plot", "segments", "--segments", str(case["out"]), "--out", str(tmp / "t.png"))[0] == 0

    from flows.report import render_report
    from tasks.contract import OutputError

    record = tmp / "run.json"
    record.write_text(
        json.dumps({"dataset": str(ds), "stages": [{"stage": "propagate", "out_dir": str(case["out"])}]})
    )
    for out in (case["out"] / "report.html", ds / "report.html"):
        with pytest.raises(OutputError, match="refusing to write there"):
            render_report(record, out)
    assert digest(ds) == before and digest(case["out"]) == labels


# -- the hostile probe's cases (issue 29) beyond the tables above --------------------------------------
SEEDS: dict[str, tuple[str, str]] = {
    "header only": ("episode_index,start,end,label\n", r"seed.csv: no segments \(the file has no rows\)"),
    "integer beyond 64 bits": (
        "episode_index,start,end,label\n1,0,100000000000000000000000000000000,casual\n",
        r"seed.csv: column 'end' holds 100000000000000000000000000000000, beyond a 64-bit integer",
    ),
}


@pytest.mark.parametrize("name", list(SEEDS))
def test_a_bad_seed_file_names_the_real_cause(
    case: dict[str, Path], earlier: dict[str, str], name: str
) -> None:
    """Was "type large_string" (header only) and "'_pli128'" (a huge integer)."""
    text, message = SEEDS[name]
    case["seed"].write_text(text)
    code, output, _ = propagate(case)
    assert code == 2 and re.search(message, output), output
    assert "Traceback" not in output and digest(case["out"]) == earlier


def test_an_empty_dataset_is_an_error_for_info_and_seed_labels(case: dict[str, Path]) -> None:
    """`info` said "episodes: 0" and `seed_labels` wrote 0 segments with exit 0."""
    ds = case["ds"]
    (ds / "meta" / "episodes.jsonl").write_text("")
    before = digest(ds)
    for args in (
        ["info", str(ds)],
        ["stage", "seed_labels", "--dataset", str(ds), "--out", str(case["out"])],
    ):
        code, output, _ = run(*args)
        assert code == 2 and "lists no episodes (meta/info.json says total_episodes 10)" in output, output
        assert "Traceback" not in output and output.count("error:") == 1
    assert digest(ds) == before and not case["out"].exists()


def test_info_flags_metadata_that_disagrees_with_its_totals(case: dict[str, Path]) -> None:
    """An episode length cut in meta/episodes.jsonl was not flagged."""
    path = case["ds"] / "meta" / "episodes.jsonl"
    lines = path.read_text().splitlines()
    rec = json.loads(lines[3])
    rec["length"] -= 50
    lines[3] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")
    code, output, _ = run("info", str(case["ds"]))
    assert code == 0, output
    assert (
        "warning:" in output
        and "lengths sum to 4186 frames but meta/info.json says total_frames 4236" in output
    )
    code, output, _ = run("info", str(case["ds"]), "--json")
    assert json.loads(output)["problems"], output


def test_binary_info_json_is_one_line_for_info_and_run(
    case: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    (case["ds"] / "meta" / "info.json").write_bytes(b"\x00\x01\x89PNG")
    monkeypatch.setenv("PREFECT_HOME", str(case["tmp"] / ".prefect"))
    data = case["tmp"] / "data"
    for args in (
        ["info", str(case["ds"])],
        ["run", "--dataset", str(case["ds"]), "--data", str(data), "--project", str(case["tmp"]), "--no-dvc"],
    ):
        code, output, _ = run(*args)
        assert code == 2 and "meta/info.json: not valid JSON (not UTF-8 text" in output, output
        assert "Traceback" not in output
    assert not data.exists()


def test_run_on_an_empty_v3_dataset_is_one_line_before_anything_starts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Was a ZeroDivisionError."""
    from tests.factories import make_v3_dataset

    ds = make_v3_dataset(tmp_path / "v3", lengths=[20, 30], dim=4)
    for f in (ds / "meta" / "episodes").rglob("*.parquet"):
        pq.write_table(pq.read_table(f).slice(0, 0), f)
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / ".prefect"))
    data = tmp_path / "data"
    code, output, _ = run(
        "run", "--dataset", str(ds), "--data", str(data), "--project", str(tmp_path), "--no-dvc"
    )
    assert (
        code == 2 and "meta/episodes: lists no episodes (meta/info.json says total_episodes 2)" in output
    ), output
    assert "Traceback" not in output and not data.exists()


def test_run_refuses_a_data_folder_in_the_dataset_before_writing_anything(
    case: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """`run --dataset D --data D` refused, but first wrote D/.espada.lock."""
    ds = case["ds"]
    before = sorted(p.relative_to(ds) for p in ds.rglob("*"))
    monkeypatch.setenv("PREFECT_HOME", str(case["tmp"] / ".prefect"))
    for data, how in ((ds, "is the dataset"), (ds / "sub", "lies inside the dataset")):
        code, output, _ = run("run", "--dataset", str(ds), "--data", str(data), "--project", str(case["tmp"]))
        assert code == 2 and f"--data {data} {how}" in output and "Traceback" not in output, output
    assert sorted(p.relative_to(ds) for p in ds.rglob("*")) == before, "nothing written into the dataset"


@pytest.fixture
def protect() -> Iterator[Callable[[Path], None]]:
    """Make a folder unwritable the way this user can: ``chmod a-w`` (root ignores modes: ``chattr +i``)."""
    import os
    import subprocess

    done: list[Path] = []

    def apply(folder: Path) -> None:
        if os.geteuid() == 0:
            if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode:
                pytest.skip("running as root without chattr +i: a folder cannot be made unwritable")
        else:
            folder.chmod(0o555)
        done.append(folder)

    yield apply
    for folder in done:
        if os.geteuid() == 0:
            subprocess.run(["chattr", "-i", str(folder)], capture_output=True)
        else:
            folder.chmod(0o755)


def test_a_read_only_output_folder_is_refused_not_replaced(
    case: dict[str, Path], earlier: dict[str, str], protect: Callable[[Path], None]
) -> None:
    """It was replaced without a word, leaving `.labels.old-*` (as root: a PermissionError traceback)."""
    protect(case["out"])
    code, output, _ = propagate(case, "--propagate.rho=0.2")
    assert code == 2 and "the folder is read-only (someone protected it); refusing to replace it" in output, (
        output
    )
    assert "Traceback" not in output and digest(case["out"]) == earlier
    assert not list(case["tmp"].glob(".labels.*"))


def test_a_read_only_output_parent_is_one_line(
    case: dict[str, Path], protect: Callable[[Path], None]
) -> None:
    """It was a PermissionError traceback on `.runs`."""
    parent = case["tmp"] / "ro"
    parent.mkdir()
    protect(parent)
    code, output, _ = propagate(case, out=parent / "labels")
    assert code == 2 and f"{parent} is not writable" in output and "Traceback" not in output, output
    assert list(parent.iterdir()) == []
