from __future__ import annotations

import re
from pathlib import Path

import pytest

from tasks.params import ParamsError, load_params

ROOT = Path(__file__).resolve().parents[2]


def test_project_params_yaml_is_valid() -> None:
    p = load_params(ROOT / "params.yaml")
    assert p.propagate.rho == "auto"
    assert p.compile.factors == {"precision": 2, "casual": 4}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("propagate:\n  rhoo: 0.1\n", r"propagate\.rhoo: Extra inputs are not permitted"),
        ("propagate:\n  rho: fast\n", r"propagate\.rho"),
        ("propagate:\n  rho: 3.0\n", r"rho must be in \(0, 1\]"),
        ("compile:\n  factors: {precision: 0, casual: 4}\n", r"compile\.factors: .*factors must be >= 1"),
        ("unknown_stage: {}\n", r"unknown_stage: Extra inputs"),
        ("- a list\n", "expected a mapping"),
    ],
)
def test_bad_params_name_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "params.yaml"
    path.write_text(text)
    with pytest.raises(ParamsError, match=message):
        load_params(path)


def test_paper_settings_are_expressible(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text("compile:\n  factors: {precision: 1, casual: 3}\npropagate:\n  rho: auto\n")
    p = load_params(path)
    assert p.compile.factors["casual"] == 3 and p.propagate.rho == "auto"


def test_an_override_of_a_mapping_merges_into_it(tmp_path: Path) -> None:
    """The README's own `--compile.factors.casual=3` failed: the override replaced the whole mapping."""
    assert load_params(None, ["--compile.factors.casual=3"]).compile.factors == {"precision": 2, "casual": 3}
    path = tmp_path / "params.yaml"
    path.write_text("compile:\n  factors: {precision: 1, casual: 6}\n")
    assert load_params(path, ["--compile.factors.casual=3"]).compile.factors == {"precision": 1, "casual": 3}
    assert load_params(path, ["--compile.factors={casual: 5, precision: 2}"]).compile.factors == {
        "casual": 5,
        "precision": 2,
    }
    with pytest.raises(ParamsError, match="a factor for 'precision' is required"):
        load_params(path, ["--compile.factors={casual: 5}"])  # a whole mapping given is the whole mapping


def test_yaml_aliases_are_limited_in_every_reader(tmp_path: Path) -> None:
    """A 300-byte alias bomb took 9 s and printed a 28 MB error; a few aliases stay fine."""
    from tasks.params import MAX_YAML_NODES
    from tasks.tracks.keyframes import load_keyframes

    levels = "a: &a [x,x,x,x,x,x,x,x,x]\n" + "".join(
        f"{n}: &{n} [{','.join([f'*{p}'] * 9)}]\n" for p, n in zip("abcdefgh", "bcdefghi", strict=True)
    )
    assert len(levels) < 350 and MAX_YAML_NODES < 9**9
    path = tmp_path / "params.yaml"
    path.write_text(levels + "propagate: {rho: *i}\n")
    with pytest.raises(ParamsError, match="alias bomb") as err:
        load_params(path)
    assert len(str(err.value)) < 500
    keyframes = tmp_path / "keyframes.yaml"
    keyframes.write_text(levels + "keyframes: *i\n")
    with pytest.raises(ValueError, match="alias bomb"):
        load_keyframes(keyframes, ["cube"])
    path.write_text("defaults: &d {rho: 0.2}\npropagate: *d\n")  # ordinary aliases still work
    with pytest.raises(ParamsError, match="defaults: Extra inputs"):
        load_params(path)


@pytest.mark.parametrize(
    "override",
    [
        "propagate.snap_window=10000000000000000000000000000000000000000",
        "propagate.vote_window_s=1.0e+40",
        "propagate.event_window_s=1.0e+300",
        "propagate.min_segment_s=86400.0",
        "gripper.max_event_s=1.0e+40",
        "gripper.pad=1000000",
        "compile.contact_window=1000000",
        "tracks.depth.window=1000000",
    ],
)
def test_a_huge_window_or_duration_is_refused_naming_the_key(override: str) -> None:
    key = override.split("=")[0]
    with pytest.raises(ParamsError, match=rf"{re.escape(key)}: Input should be less than or equal to"):
        load_params(None, [override])


def test_the_bounds_leave_room_for_real_settings() -> None:
    p = load_params(None, ["propagate.snap_window=5000", "propagate.vote_window_s=600.0"])
    assert p.propagate.snap_window == 5000 and p.propagate.vote_window_s == 600.0
