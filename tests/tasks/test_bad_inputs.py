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
from collections.abc import Callable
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
    code, output, _ = run(
        "stage", "propagate", "--dataset", str(case["ds"]), "--seed-labels", str(case["seed"]),
        "--out", str(case["out"]),
    )  # fmt: skip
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
    ],
)
def test_bad_episode_lists_are_errors_not_empty_outputs(
    case: dict[str, Path], earlier: dict[str, str], episodes: str, message: str
) -> None:
    code, output, _ = run(
        "stage", "propagate", "--dataset", str(case["ds"]), "--seed-labels", str(case["seed"]),
        "--out", str(case["out"]), "--episodes", episodes,
    )  # fmt: skip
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
}


@pytest.mark.parametrize("name", list(PARAMS))
def test_a_bad_params_file_is_rejected_at_load(
    case: dict[str, Path], earlier: dict[str, str], name: str
) -> None:
    text, message = PARAMS[name]
    params = case["tmp"] / "params.yaml"
    params.write_bytes(text)
    code, output, _ = run(
        "stage", "propagate", "--dataset", str(case["ds"]), "--seed-labels", str(case["seed"]),
        "--out", str(case["out"]), "--params", str(params),
    )  # fmt: skip
    import re

    assert code == 2 and re.search(message, output), output
    assert "Traceback" not in output and digest(case["out"]) == earlier
    assert params.read_bytes() == text


def test_bad_overrides_are_rejected_like_the_file(case: dict[str, Path], earlier: dict[str, str]) -> None:
    for flag, message in (
        ("--propagate.rho=true", "propagate.rho"),
        ("--compile.vcodec=divx", "compile.vcodec"),
        ("--propagate", "unexpected argument '--propagate'"),
        ("--nosuch.key=1", "nosuch: Extra inputs are not permitted"),
    ):
        code, output, _ = run(
            "stage", "propagate", "--dataset", str(case["ds"]), "--seed-labels", str(case["seed"]),
            "--out", str(case["out"]), flag,
        )  # fmt: skip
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
