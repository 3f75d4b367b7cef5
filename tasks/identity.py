"""A stage's code identity: the code it runs, and nothing it does not.

A stage's code hash (its cache key's, its manifest's ``code``) is over two parts:

* its **files**: the source files of its import closure (:mod:`tasks.code`) except the shared
  declarations, the ``tasks/params/`` package (one module per section) and ``tasks/stages.py``. These
  are ``dvc.yaml``'s code deps;
* its **interface** (:func:`interface`), what it depends on inside those shared declarations:

  - from ``tasks/params/``: the canonical JSON schema of the params sections it reads (titles and
    descriptions stripped; types, constraints and defaults kept), and the normalised source of the
    definitions it can run there (the package's modules read as one namespace: a name is defined
    once in it): its section classes, the names its closure imports from ``tasks.params`` (or one
    of its modules), the ``Params`` class cut down to its own sections, and every definition those
    reference (docstrings, attribute docstrings and ``description=``/``title=`` text removed);
  - from ``tasks/stages.py``: its own declaration without its help text (``Stage.help``, ``Input.help``);
  - :data:`CONTRACT_VERSION`.

So adding an ``evaluate`` option, adding a section, or rewording any help text or docstring changes no
stage's hash, while a new default or validator in ``PropagateParams`` changes propagate's (and, through
its output, what reads it).

DVC agrees: a whole file is all a ``dvc.yaml`` dep can be, so ``dvc.yaml`` does not list the shared
declaration files; each stage lists its key of the generated ``stage_code.yaml`` among its ``params`` instead
(its interface hash, written by ``espada dvc-yaml`` and kept current by ``espada run``), and DVC re-runs
exactly the stages whose key changed (``dvc params diff`` names them).
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
from collections.abc import Iterable
from functools import cache
from pathlib import Path
from typing import Any, Protocol

from tasks.code import ROOT, closure, import_statements, module_file


class Stage(Protocol):
    """What identity reads of a :class:`tasks.stages.Stage` (a protocol, so this module, which
    ``tasks.stages`` imports, imports nothing of it back). The declaration itself is hashed whole
    (a dataclass, help text left out, by :func:`_plain`)."""

    @property
    def code_modules(self) -> tuple[str, ...]: ...

    @property
    def params(self) -> tuple[str, ...]: ...


CONTRACT_VERSION = 1
"""Bump when what a manifest means changes without a change to a hashed file (e.g. how
``tasks/params/`` loads values, or the contract code in ``tasks/stages.py``): every stage then runs
again, everywhere."""

PARAMS_MODULE = "tasks.params"
PARAMS_DIR = Path("tasks/params")
PARAMS_FILES = tuple(sorted(p.relative_to(ROOT) for p in (ROOT / PARAMS_DIR).glob("*.py")))
"""The modules of the ``tasks.params`` package (one per section, the whole model, the loader)."""
SHARED_FILES = (*PARAMS_FILES, Path("tasks/stages.py"))
"""Declaration modules every stage imports; a stage's identity covers only its part of them."""
HELP_FIELDS = frozenset({"help"})
"""Declaration fields that are text for people (``Stage.help``, ``Input.help``)."""
TEXT_KEYWORDS = frozenset({"description", "title"})
"""Keyword arguments (``Field(description=...)``) that are text for people, when given a string."""


# -- source slicing --------------------------------------------------------------------------------------
def _is_text(node: ast.stmt) -> bool:
    return (
        isinstance(node, ast.Expr)
        and isinstance(node.value, ast.Constant)
        and isinstance(node.value.value, str)
    )


class _StripText(ast.NodeTransformer):
    """Remove docstrings, attribute docstrings and ``description=``/``title=`` strings."""

    def generic_visit(self, node: ast.AST) -> ast.AST:
        super().generic_visit(node)
        for attr in ("body", "orelse", "finalbody"):
            body = getattr(node, attr, None)
            if isinstance(body, list) and body and isinstance(body[0], ast.stmt):
                kept = [n for n in body if not _is_text(n)]
                setattr(node, attr, kept or [ast.Pass()])
        return node

    def visit_Call(self, node: ast.Call) -> ast.AST:
        self.generic_visit(node)
        node.keywords = [
            k
            for k in node.keywords
            if not (
                k.arg in TEXT_KEYWORDS
                and isinstance(k.value, ast.Constant)
                and isinstance(k.value.value, str)
            )
        ]
        return node


def _defined_names(node: ast.stmt) -> list[str]:
    if isinstance(node, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
        return [node.name]
    if isinstance(node, ast.Assign):
        return [t.id for t in node.targets if isinstance(t, ast.Name)]
    if isinstance(node, ast.AnnAssign | ast.AugAssign) and isinstance(node.target, ast.Name):
        return [node.target.id]
    return []


@cache
def _definitions(path: Path) -> dict[str, ast.stmt]:
    """Top-level definitions of a module's source by name (imports left out)."""
    tree = ast.parse((ROOT / path).read_text(), filename=str(path))
    out: dict[str, ast.stmt] = {}
    for node in tree.body:
        for name in _defined_names(node):
            out[name] = node
    return out


@cache
def params_definitions() -> dict[str, ast.stmt]:
    """Top-level definitions of every module of ``tasks/params/``, as one namespace."""
    out: dict[str, ast.stmt] = {}
    where: dict[str, Path] = {}
    for path in PARAMS_FILES:
        for name, node in _definitions(path).items():
            if name in out:
                raise RuntimeError(f"{path} and {where[name]} both define {name!r}: a name is defined once")
            out[name], where[name] = node, path
    return out


def _references(node: ast.AST) -> set[str]:
    """Names a definition refers to (string forward references included)."""
    found: set[str] = set()
    for n in ast.walk(node):
        if isinstance(n, ast.Name):
            found.add(n.id)
        elif isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value.isidentifier():
            found.add(n.value)
    return found


def _only_fields(cls: ast.ClassDef, fields: Iterable[str]) -> ast.ClassDef:
    """``cls`` (a copy) keeping, of its annotated fields, only ``fields`` (its methods stay)."""
    keep = set(fields)
    body = [
        n
        for n in cls.body
        if not (isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name) and n.target.id not in keep)
    ]
    cls.body = body or [ast.Pass()]
    return cls


def sliced_source(
    defs: dict[str, ast.stmt], roots: Iterable[str], narrow: dict[str, tuple[str, ...]]
) -> dict[str, str]:
    """Normalised source of the top-level definitions ``defs`` (by name) reachable from ``roots``.

    ``narrow``: classes to cut down to some of their annotated fields (``Params`` to a stage's sections):
    what the other fields refer to is then not reached. Text for people is removed (see :class:`_StripText`),
    and each definition is unparsed, so comments and formatting do not count either.
    """
    todo = [r for r in roots if r in defs]
    seen: dict[str, str] = {}
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        node = _copy(defs[name])
        if isinstance(node, ast.ClassDef) and name in narrow:
            node = _only_fields(node, narrow[name])
        node = ast.fix_missing_locations(_StripText().visit(node))
        seen[name] = ast.unparse(node)
        todo.extend(r for r in _references(node) if r in defs and r not in seen)
    return dict(sorted(seen.items()))


def _copy(node: ast.stmt) -> ast.stmt:
    return ast.parse(ast.unparse(node)).body[0]


# -- what a stage reads of tasks.params -----------------------------------------------------------------
def imported_names(modules: Iterable[str], target: str) -> set[str] | None:
    """Names ``modules`` import from package ``target`` or one of its modules (``from target import a, b``,
    ``from target.x import c``); ``None`` when one of them imports a module of it whole (``import target``,
    ``from package import target``, ``from target import x`` for its module ``x``): all of it. The
    package's own modules are not counted (what they refer to is followed by name)."""
    names: set[str] = set()
    parent, _, leaf = target.rpartition(".")

    def inside(mod: str) -> bool:
        return mod == target or mod.startswith(target + ".")

    for mod in modules:
        path = module_file(mod)
        if path is None or inside(mod):
            continue
        for source, imported in import_statements(mod, path):
            if imported is None:
                if inside(source):
                    return None
            elif inside(source):
                if any(n == "*" or module_file(f"{source}.{n}") is not None for n in imported):
                    return None
                names.update(imported)
            elif source == parent and leaf in imported:
                return None
    return names


def _plain(value: Any) -> Any:
    """A declaration value as JSON (dataclasses by field, help text left out; functions by name)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: _plain(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if f.name not in HELP_FIELDS
        }
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if value is None or isinstance(value, str | int | float | bool):
        return value
    if callable(value) and hasattr(value, "__qualname__"):
        return f"{getattr(value, '__module__', '')}:{value.__qualname__}"
    return repr(value)


def _strip_schema(doc: Any) -> Any:
    """A JSON schema without its text for people (``title``/``description`` strings)."""
    if isinstance(doc, dict):
        return {
            k: _strip_schema(v) for k, v in doc.items() if not (k in TEXT_KEYWORDS and isinstance(v, str))
        }
    if isinstance(doc, list):
        return [_strip_schema(v) for v in doc]
    return doc


def params_schema(sections: tuple[str, ...]) -> dict[str, Any]:
    """The canonical JSON schema of each of ``sections`` (types, constraints, defaults; no text)."""
    from tasks.params import Params

    out: dict[str, Any] = {}
    for key in sections:
        model = Params.model_fields[key].annotation
        out[key] = _strip_schema(model.model_json_schema(mode="validation"))  # type: ignore[union-attr]
    return out


def section_classes(sections: tuple[str, ...]) -> list[str]:
    """The class names annotating ``sections`` in ``Params`` (``propagate`` -> ``PropagateParams``)."""
    params = params_definitions().get("Params")
    if not isinstance(params, ast.ClassDef):
        raise RuntimeError("tasks/params/ defines no class Params")
    found = {
        n.target.id: _references(n.annotation)
        for n in params.body
        if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)
    }
    return sorted({c for s in sections for c in found.get(s, set())})


def interface(stage: Stage) -> dict[str, Any]:
    """What ``stage`` depends on in ``tasks/params/`` and ``tasks/stages.py`` (see the module doc)."""
    modules = sorted({m for mod in stage.code_modules for m in closure(mod)})
    imported = imported_names(modules, PARAMS_MODULE)
    defs = params_definitions()
    roots = set(defs) if imported is None else {*imported, *section_classes(stage.params)}
    code = sliced_source(defs, sorted(roots), {"Params": stage.params})
    return {
        "contract": CONTRACT_VERSION,
        "declaration": _plain(stage),
        "params": {"schema": params_schema(stage.params), "code": code},
    }


def interface_sha256(stage: Stage) -> str:
    doc = json.dumps(interface(stage), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(doc.encode()).hexdigest()


def code_sha256(files_sha: str, interface_sha: str) -> str:
    """A stage's code hash from its files' hash and its interface hash."""
    return hashlib.sha256(f"files:{files_sha}\ninterface:{interface_sha}\n".encode()).hexdigest()
