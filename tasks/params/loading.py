"""Reading ``params.yaml``: a strict YAML loader, ``--section.key=value`` overrides, :func:`load_params`."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from tasks.params.model import Params, ParamsError, parse_params

MAX_YAML_NODES = 100_000
"""The most nodes a YAML document may expand to through its aliases (``*a``): a 300-byte alias bomb
expands to billions, which took 9 s and printed a 28 MB error before this limit."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a mapping that repeats a key (YAML itself keeps the last one) and a
    document whose aliases expand it beyond :data:`MAX_YAML_NODES` nodes (an alias bomb)."""

    def compose_document(self) -> Any:
        node = super().compose_document()
        sizes: dict[int, int] = {}

        def expanded(n: yaml.Node, depth: int) -> int:
            if id(n) in sizes:
                return sizes[id(n)]
            if depth > 200:
                raise yaml.composer.ComposerError(None, None, "nested deeper than 200 levels", n.start_mark)
            sizes[id(n)] = MAX_YAML_NODES + 1  # a recursive alias counts as too big
            total = 1
            if isinstance(n, yaml.MappingNode):
                for k, v in n.value:
                    total += expanded(k, depth + 1) + expanded(v, depth + 1)
            elif isinstance(n, yaml.SequenceNode):
                for c in n.value:
                    total += expanded(c, depth + 1)
            sizes[id(n)] = total
            if total > MAX_YAML_NODES:
                raise yaml.composer.ComposerError(
                    None,
                    None,
                    f"its aliases expand it beyond {MAX_YAML_NODES:,} nodes (an alias bomb?)",
                    n.start_mark,
                )
            return total

        if node is not None:
            expanded(node, 0)
        return node


def _mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None,
                None,
                f"duplicate key {key!r} (first on line {seen[key] + 1})",
                key_node.start_mark,
            )
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping)
YamlLoader = _UniqueKeyLoader
"""The loader every YAML reader of the project uses (params, overrides, keyframe files)."""


def read_yaml(path: Path) -> Any:
    """A YAML file as plain data; non-UTF-8 text, binary files and duplicate keys are :class:`ParamsError`."""
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: params file not found")
    raw = path.read_bytes()
    if b"\0" in raw:
        raise ParamsError(f"{path}: a binary file, not YAML text")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ParamsError(
            f"{path}: not UTF-8 text (byte {exc.start}: {raw[exc.start : exc.start + 1]!r})"
        ) from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as exc:
        raise ParamsError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from None


def _default_mapping(path: Sequence[str]) -> dict[str, Any]:
    """The default value at ``path`` (``["compile", "factors"]``) when it is a mapping, else ``{}``: an
    override ``--compile.factors.casual=3`` changes one factor and keeps the others."""
    node: Any = Params().model_dump(mode="json")
    for part in path:
        node = node.get(part) if isinstance(node, dict) else None
    return dict(node) if isinstance(node, dict) else {}


def apply_overrides(data: dict[str, Any], overrides: Sequence[str], where: str = "--") -> dict[str, Any]:
    """``["propagate.rho=0.1", "compile.factors.casual=3"]`` merged into a params document.

    Values are read as YAML scalars or flow collections (``0.1``, ``auto``, ``[1, 2]``, ``null``), the
    same way a value in ``params.yaml`` is, then validated with the rest.
    """
    out = json.loads(json.dumps(data or {}))
    for item in overrides:
        text = item[2:] if item.startswith("--") else item
        key, sep, value = text.partition("=")
        parts = key.split(".")
        if not sep or not key or any(not p for p in parts) or len(parts) < 2:
            raise ParamsError(
                f"{where}{text}: expected --SECTION.KEY=VALUE, e.g. --propagate.rho=0.1 or "
                "--compile.factors.casual=3"
            )
        try:
            parsed = yaml.load(value, Loader=_UniqueKeyLoader) if value.strip() else None
        except yaml.YAMLError as exc:
            raise ParamsError(
                f"{where}{text}: the value is not valid YAML ({' '.join(str(exc).split())})"
            ) from None
        node = out
        for depth, part in enumerate(parts[:-1]):
            if depth and part not in node:  # a mapping key (compile.factors): merge into its default
                node[part] = _default_mapping(parts[: depth + 1])
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ParamsError(f"{where}{text}: {part} is a value, not a section")
            node = child
        node[parts[-1]] = parsed
    return out


def load_params(path: Path | None, overrides: Sequence[str] = ()) -> Params:
    """Parse ``params.yaml`` (or the defaults when ``path`` is None), then ``--section.key=value`` overrides."""
    data: Any = {}
    where = "defaults" if path is None else str(path)
    if path is not None:
        data = read_yaml(Path(path))
        if data is not None and not isinstance(data, dict):
            raise ParamsError(f"{path}: expected a mapping of stage sections, got {type(data).__name__}")
    if overrides:
        data = apply_overrides(data or {}, overrides)
        where = f"{where} with {' '.join(overrides)}"
    return parse_params(data, where)
