"""The stages' code identities, memoised on the source tree's file stats, so a command that only needs
the hashes (``espada run`` with every stage cached, ``espada stage`` checking ``--code-sha256``) does not
re-parse the whole import closure of every stage.

A stage's code identity (:attr:`tasks.stages.Stage.code_files`, ``interface_sha256``, ``code_sha256``,
:mod:`tasks.identity`) is a pure function of the source files under ``tasks/`` and ``flows/``, the
Python version and pydantic's (the params' JSON schema). :func:`prime` computes a signature over those
(each ``.py`` file's relative path and content: reading and hashing the tree takes milliseconds, parsing
every stage's import closure takes seconds), and either fills the stages' cached properties from the
memo written for that signature or computes them and writes the memo. Any edit to a source file changes
the signature, hence a fresh computation: the memo never answers for other code.

The memo lives in the user's cache (``$ESPADA_CODE_MEMO``, else ``$XDG_CACHE_HOME/espada`` or
``~/.cache/espada``): one file, the last :data:`KEEP` source trees; ``ESPADA_CODE_MEMO=off`` disables it. It sits outside
every stage's import closure on purpose: how the hashes are memoised is not code a stage runs.

    from flows.code_memo import prime
    prime()            # then STAGES[name].code_sha256 costs nothing
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

from tasks.atomic import write_text
from tasks.code import PACKAGES, ROOT

log = logging.getLogger(__name__)

MEMO_ENV = "ESPADA_CODE_MEMO"
VERSION = 1
"""Bump when what the memo holds changes."""
FIELDS = ("code_files", "interface_sha256", "code_sha256")
"""The cached properties of :class:`tasks.stages.Stage` the memo fills."""


def memo_dir() -> Path | None:
    """Where memo files go; ``None`` when disabled (``ESPADA_CODE_MEMO=off``)."""
    named = os.environ.get(MEMO_ENV)
    if named is not None:
        return None if named.strip().lower() in {"", "off", "0", "none"} else Path(named).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "espada"


def source_signature(root: Path = ROOT) -> str:
    """Hash of what a code identity is computed from: every ``.py`` file's relative path and content
    under the project's packages, Python's version and pydantic's (about 15 ms for the whole tree)."""
    import pydantic

    h = hashlib.sha256(f"v{VERSION}\0{sys.version}\0{pydantic.VERSION}\n".encode())
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            h.update(f"{path.relative_to(root).as_posix()}\0".encode())
            h.update(hashlib.sha256(path.read_bytes()).digest())
    return h.hexdigest()


def memo_file() -> Path | None:
    where = memo_dir()
    return None if where is None else where / "code-identity.json"


KEEP = 32
"""Source trees remembered (several checkouts and branches on one machine)."""


def _load(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) and doc.get("version") == VERSION else {}


def prime() -> str:
    """Fill every stage's code identity from the memo, or compute and memoise it: ``"memo"``,
    ``"computed"`` or ``"off"`` (memo disabled: nothing is filled, the properties compute on use)."""
    from tasks.stages import STAGES

    path = memo_file()
    if path is None:
        return "off"
    signature = source_signature()  # before computing: an edit during the computation misses next time
    known = _load(path)
    stored = known.get("trees")
    trees: dict[str, Any] = stored if isinstance(stored, dict) else {}
    found = trees.get(signature)
    if isinstance(found, dict) and set(found) == set(STAGES):
        for name, stage in STAGES.items():
            entry = found[name]
            values = vars(stage)  # a frozen dataclass's cached properties live in its __dict__
            values.setdefault("code_files", tuple(Path(p) for p in entry["code_files"]))
            values.setdefault("interface_sha256", str(entry["interface_sha256"]))
            values.setdefault("code_sha256", str(entry["code_sha256"]))
        return "memo"
    trees = {k: v for k, v in trees.items() if k != signature}
    trees = dict(list(trees.items())[-(KEEP - 1) :])  # the oldest go first
    trees[signature] = {
        name: {
            "code_files": [p.as_posix() for p in stage.code_files],
            "interface_sha256": stage.interface_sha256,
            "code_sha256": stage.code_sha256,
        }
        for name, stage in STAGES.items()
    }
    try:
        write_text(path, json.dumps({"version": VERSION, "trees": trees}, indent=1) + "\n")
    except OSError as exc:  # a read-only cache only costs the next command the same computation
        log.debug("could not write the code memo %s: %s", path, exc)
    return "computed"
