"""A stage's code version, derived from its module's import closure inside the project.

The closure is found statically: every ``import tasks.x`` / ``from tasks.x import y`` / relative import
anywhere in a module (lazy imports inside functions included) is followed, restricted to the project's
own packages (``tasks``, ``flows``). The stage's code hash is over those files' paths and contents, so
editing any module a stage can run changes its cache key, its manifest's ``code.sha256`` and its
``dvc.yaml`` deps alike (they are all generated from this list).

    closure_files("tasks.propagate.stage")  # [Path('tasks/__init__.py'), Path('tasks/propagate/stage.py'), ...]
"""

from __future__ import annotations

import ast
import hashlib
from collections.abc import Iterator
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
"""The source root holding the ``tasks`` and ``flows`` packages."""

PACKAGES = ("tasks", "flows")


def module_file(name: str) -> Path | None:
    """The source file of a project module (``tasks.x.y`` -> ``tasks/x/y.py`` or ``.../__init__.py``)."""
    if name.split(".")[0] not in PACKAGES:
        return None
    base = ROOT.joinpath(*name.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _package_of(name: str, path: Path) -> str:
    return name if path.name == "__init__.py" else name.rpartition(".")[0]


def import_statements(name: str, path: Path) -> Iterator[tuple[str, tuple[str, ...] | None]]:
    """Every import anywhere in module ``name``'s source (``path``), at top level or inside functions, as
    ``(module, names)``: ``import a.b`` is ``("a.b", None)``, ``from .x import y, z`` (in package ``p``)
    ``("p.x", ("y", "z"))``. Relative imports are resolved against the module's package. The one import
    walk of the project: the code closure (:func:`imported_modules`), a stage's slice of ``tasks.params``
    (:mod:`tasks.identity`) and the import-cycle check (``.ci/structure.py``) all read imports here."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = _package_of(name, path)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1])
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            yield mod, tuple(a.name for a in node.names)


def imported_modules(name: str, path: Path) -> set[str]:
    """Project modules a module's source imports (at top level or inside functions)."""
    found: set[str] = set()
    for mod, names in import_statements(name, path):
        found.add(mod)
        # ``from tasks.propagate import dtw``: dtw may be a module of its own.
        found.update(f"{mod}.{n}" for n in names or () if n != "*")
    out = set()
    for mod in found:
        if mod.split(".")[0] not in PACKAGES:
            continue
        parts = mod.split(".")
        # Importing ``a.b.c`` runs ``a/__init__``, ``a/b/__init__`` and ``a/b/c``.
        for i in range(1, len(parts) + 1):
            prefix = ".".join(parts[:i])
            if module_file(prefix) is not None:
                out.add(prefix)
    return out


@cache
def closure(module: str) -> tuple[str, ...]:
    """Every project module reachable from ``module`` by imports, ``module`` included, sorted."""
    seen: set[str] = set()
    todo = [module]
    parts = module.split(".")
    todo += [".".join(parts[:i]) for i in range(1, len(parts))]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = module_file(name)
        if path is None:
            continue
        seen.add(name)
        todo.extend(imported_modules(name, path) - seen)
    return tuple(sorted(seen))


def closure_files(*modules: str) -> tuple[Path, ...]:
    """Source files (relative to :data:`ROOT`) of the union of the modules' closures, sorted."""
    names = {n for m in modules for n in closure(m)}
    files = {p.relative_to(ROOT) for n in names if (p := module_file(n)) is not None}
    return tuple(sorted(files, key=lambda p: p.as_posix()))


def files_sha256(files: tuple[Path, ...]) -> str:
    """Hash of source files by relative path and content (machine- and clone-independent)."""
    h = hashlib.sha256()
    for rel in files:
        h.update(rel.as_posix().encode())
        h.update(b"\0")
        h.update(hashlib.sha256((ROOT / rel).read_bytes()).hexdigest().encode())
    return h.hexdigest()
