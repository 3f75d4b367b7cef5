from __future__ import annotations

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
