"""``.ci/structure.py``: each measure finds a violation planted in a small tree, and the project's own
tree has none (so ``make lint`` fails when a change adds an import cycle, a long file or a copied block)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / ".ci" / "structure.py"


@pytest.fixture(scope="module")
def structure() -> ModuleType:
    spec = importlib.util.spec_from_file_location("ci_structure", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


def block(tag: str, n: int = 11) -> str:
    return "".join(f"    value_{i} = compute({i}, {tag!r})\n" for i in range(n))


def test_a_function_level_import_cycle_is_found(structure: ModuleType, tmp_path: Path) -> None:
    root = write(
        tmp_path,
        {
            "tasks/__init__.py": "",
            "tasks/a.py": "from tasks.b import g\n\ndef f():\n    return g()\n",
            "tasks/b.py": "def g():\n    from . import a  # inside a function, relative\n    return a\n",
            "tasks/c.py": "import tasks.a\n",
        },
    )
    graph = structure.import_graph(structure.modules(root))
    assert graph["tasks.b"] == {"tasks.a"} and graph["tasks.c"] == {"tasks.a"}  # its own package is no edge
    assert structure.cycles(graph) == [["tasks.a", "tasks.b"]]
    assert any("import cycle: tasks.a -> tasks.b -> tasks.a" in v for v in structure.violations(root, {}))


def test_a_package_importing_its_own_modules_is_no_cycle(structure: ModuleType, tmp_path: Path) -> None:
    """``tasks/params/__init__.py`` re-exports its modules, which import each other by full name."""
    root = write(
        tmp_path,
        {
            "tasks/__init__.py": "",
            "tasks/p/__init__.py": "from tasks.p.x import X\nfrom tasks.p.y import Y\n",
            "tasks/p/x.py": "X = 1\n",
            "tasks/p/y.py": "from tasks.p.x import X\nY = X\n",
            "flows/__init__.py": "",
            "flows/use.py": "from tasks.p import Y\n",
        },
    )
    graph = structure.import_graph(structure.modules(root))
    assert graph["tasks.p.y"] == {"tasks.p.x"} and "tasks.p" in graph["flows.use"]
    assert structure.cycles(graph) == []


def test_a_long_file_outside_tests_is_found(structure: ModuleType, tmp_path: Path) -> None:
    root = write(
        tmp_path,
        {
            "tasks/__init__.py": "",
            "tasks/big.py": "x = 1\n" * 601,
            "tasks/fits.py": "x = 1\n" * 600,
            "tests/test_big.py": "x = 1\n" * 900,
        },
    )
    assert structure.long_files(root) == {"tasks/big.py": 601}
    assert "tasks/big.py: 601 lines, over 600: split it along its seams" in structure.violations(root, {})
    stale = structure.violations(root, {"tasks/fits.py": "being split elsewhere"})
    assert any("tasks/fits.py: waived" in v and "remove its waiver" in v for v in stale)


def test_a_copied_block_of_eleven_lines_is_found_not_one_of_ten(
    structure: ModuleType, tmp_path: Path
) -> None:
    root = write(
        tmp_path,
        {
            "tasks/one.py": "def f():\n" + block("same"),
            "tests/two.py": "def g():\n        # indented and commented differently\n"
            + block("same").replace("    ", "\t\t"),
            "tasks/ten.py": "def h():\n" + block("same", 10),
            "tasks/other.py": "def k():\n" + block("other"),
        },
    )
    found = structure.duplicates(root)
    assert [str(c) for c in found] == ["tasks/one.py:2-12 ~ tests/two.py:3-13 (11 identical lines)"]


def test_the_project_tree_has_no_violation(structure: ModuleType) -> None:
    assert structure.violations() == []
    proc = subprocess.run(
        [sys.executable, str(SCRIPT)], capture_output=True, text=True, timeout=300, check=False
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
