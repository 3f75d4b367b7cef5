"""The measures a reviewer takes of the code's structure, as a check ``make lint`` runs.

    python .ci/structure.py            # exit 1 naming every violation
    python .ci/structure.py --verbose  # also the counts it measured

1. **No import cycle** among the project's modules (``tasks``, ``flows``, ``benchmarks``), counting every
   ``import``/``from`` anywhere in a file (inside functions too), read by the project's one import walk
   (:func:`tasks.code.import_statements`: relative imports resolved). Importing ``a.b.c`` runs
   ``a/__init__.py`` and ``a/b/__init__.py`` as well, so those count as imported too, except the packages
   that contain the importing module (they are already being imported when it runs).
2. **No ``.py`` file over** :data:`MAX_LINES` **lines** outside ``tests/``.
3. **No copied block**: no run of more than :data:`DUPLICATE_LINES` lines that is the same, line for line
   after stripping whitespace (blank and comment lines left out), in two places of the tree (``tests/``
   included). This is the simple detector CI can run; the ``duplicates`` command, where it is installed
   (``duplicates --min-lines 11 --most 40``), is the stronger local tool: it also pairs blocks of the same
   shape with other names, strings and numbers.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tasks.code import import_statements  # noqa: E402 (the source root first)

PACKAGES = ("tasks", "flows", "benchmarks")
"""Top-level folders whose modules import each other (``benchmarks`` is scripts, named ``benchmarks.x``)."""
MAX_LINES = 600
DUPLICATE_LINES = 10
"""A copied block is a run of more than this many identical (normalised) lines."""
SKIP_DIRS = frozenset({".git", ".venv", "data", "site", "__pycache__", ".dvc", "node_modules"})
WAIVED: dict[str, str] = {}
"""Files over :data:`MAX_LINES` that another change splits; a waiver of a file within the limit (or gone)
is itself a violation, so each is removed as soon as its split lands."""


@dataclass(frozen=True)
class Module:
    name: str
    path: Path


def python_files(root: Path) -> Iterator[Path]:
    """Every ``.py`` file below ``root`` (relative), outside virtual envs, data and caches, sorted."""
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if not SKIP_DIRS & set(rel.parts[:-1]):
            yield rel


def modules(root: Path, packages: tuple[str, ...] = PACKAGES) -> dict[str, Module]:
    """The project's modules by dotted name (``tasks/params/__init__.py`` is ``tasks.params``)."""
    out: dict[str, Module] = {}
    for rel in python_files(root):
        if rel.parts[0] not in packages:
            continue
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = Module(".".join(parts), root / rel)
    return out


def import_graph(mods: dict[str, Module]) -> dict[str, set[str]]:
    """Module -> the project modules its source imports (see the module doc for what counts)."""
    graph: dict[str, set[str]] = {}
    for name, mod in mods.items():
        own_packages = {name.rsplit(".", i)[0] for i in range(1, name.count(".") + 1)}
        if mod.path.name == "__init__.py":
            own_packages.add(name)
        found: set[str] = set()
        for source, names in import_statements(name, mod.path):
            targets = [source] + [f"{source}.{n}" for n in names or () if n != "*"]
            for target in targets:
                parts = target.split(".")
                for i in range(1, len(parts) + 1):
                    prefix = ".".join(parts[:i])
                    if prefix in mods and prefix not in own_packages:
                        found.add(prefix)
        found.discard(name)
        graph[name] = found
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles: strongly connected components of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0

    def visit(start: str) -> None:  # iterative: a deep import chain must not hit the recursion limit
        nonlocal counter
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, edges = work[-1]
            nxt = next(edges, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    out.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(out)


def cycle_path(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """One import chain around ``component`` (``a -> b -> a``), for the message."""
    members = set(component)
    start = component[0]
    path, seen = [start], {start}
    node = start
    while True:
        nxt = sorted(graph[node] & members)
        back = start in nxt and len(path) > 1
        if back:
            return [*path, start]
        step = next((n for n in nxt if n not in seen), None)
        if step is None:
            return [*path, start]
        path.append(step)
        seen.add(step)
        node = step


def long_files(root: Path, limit: int = MAX_LINES) -> dict[str, int]:
    """``.py`` files outside ``tests/`` with more than ``limit`` lines, by relative path."""
    out = {}
    for rel in python_files(root):
        if rel.parts[0] == "tests":
            continue
        n = len((root / rel).read_text(encoding="utf-8").splitlines())
        if n > limit:
            out[rel.as_posix()] = n
    return out


def _normalised(path: Path) -> list[tuple[int, str]]:
    """(line number, stripped text) of a file's lines that carry code (blank and comment lines left out)."""
    out = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        text = line.strip()
        if text and not text.startswith("#"):
            out.append((number, text))
    return out


@dataclass(frozen=True)
class Copy:
    a: str
    b: str
    lines: int

    def __str__(self) -> str:
        return f"{self.a} ~ {self.b} ({self.lines} identical lines)"


def duplicates(root: Path, over: int = DUPLICATE_LINES) -> list[Copy]:
    """Blocks of more than ``over`` identical normalised lines found in two places, merged into maximal
    runs (``file:first-last ~ file:first-last``)."""
    size = over + 1
    files = {rel.as_posix(): _normalised(root / rel) for rel in python_files(root)}
    where: dict[bytes, list[tuple[str, int]]] = defaultdict(list)
    for rel, lines in files.items():
        for i in range(len(lines) - size + 1):
            key = hashlib.blake2b("\n".join(t for _, t in lines[i : i + size]).encode(), digest_size=16)
            where[key.digest()].append((rel, i))
    pairs: set[tuple[str, int, str, int]] = set()
    for places in where.values():
        for x in range(len(places)):
            for y in range(x + 1, len(places)):
                (fa, ia), (fb, ib) = places[x], places[y]
                if fa == fb and abs(ia - ib) < size:
                    continue  # a repeated line inside one block (``)`` runs), not a copy
                pairs.add((fa, ia, fb, ib))
    out = []
    for fa, ia, fb, ib in sorted(pairs):
        if (fa, ia - 1, fb, ib - 1) in pairs:
            continue  # inside a longer run already reported from its start
        n = size
        while (fa, ia + n - size + 1, fb, ib + n - size + 1) in pairs:
            n += 1
        la, lb = files[fa], files[fb]
        out.append(
            Copy(
                f"{fa}:{la[ia][0]}-{la[ia + n - 1][0]}",
                f"{fb}:{lb[ib][0]}-{lb[ib + n - 1][0]}",
                n,
            )
        )
    return out


def violations(root: Path = ROOT, waived: dict[str, str] | None = None) -> list[str]:
    """Every violation of the three measures in the tree at ``root``, one line each."""
    waived = WAIVED if waived is None else waived
    problems: list[str] = []
    graph = import_graph(modules(root))
    for component in cycles(graph):
        problems.append("import cycle: " + " -> ".join(cycle_path(graph, component)))
    too_long = long_files(root)
    for rel, n in sorted(too_long.items()):
        if rel not in waived:
            problems.append(f"{rel}: {n} lines, over {MAX_LINES}: split it along its seams")
    for rel, why in sorted(waived.items()):
        if rel not in too_long:
            problems.append(
                f"{rel}: waived ({why}) but within {MAX_LINES} lines or gone: remove its waiver"
                " from .ci/structure.py"
            )
    problems.extend(f"copied block: {c}" for c in duplicates(root))
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--verbose", action="store_true", help="also print what was measured")
    args = parser.parse_args(argv)
    problems = violations()
    if args.verbose:
        graph = import_graph(modules(ROOT))
        edges = sum(len(v) for v in graph.values())
        print(f"{len(graph)} modules, {edges} imports; waived long files: {sorted(WAIVED)}")
    for line in problems:
        print(line)
    if problems:
        print(f"{len(problems)} structure violation(s)", file=sys.stderr)
        return 1
    print("structure: no import cycle, no file over 600 lines, no copied block")
    return 0


if __name__ == "__main__":
    sys.exit(main())
