"""The stages' code identities memoised on the source tree's content (``flows/code_memo.py``): a fresh
interpreter reads them from the memo when the tree is the one they were computed for, and computes them
again after any edit. Each probe runs in its own interpreter (the properties are cached per process)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from flows.code_memo import memo_file, source_signature
from tasks.stages import STAGES

ROOT = Path(__file__).resolve().parents[2]
PROBE = (
    "import json; from flows.code_memo import prime; from tasks.stages import STAGES; how = prime(); "
    "print(json.dumps({'how': how, 'code': {n: s.code_sha256 for n, s in STAGES.items()}, "
    "'files': {n: [p.as_posix() for p in s.code_files] for n, s in STAGES.items()}}))"
)


def probe(src: Path, memo: Path | str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src), ESPADA_CODE_MEMO=str(memo))
    proc = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=src, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def source_copy(dest: Path) -> Path:
    for pkg in ("tasks", "flows"):
        shutil.copytree(ROOT / pkg, dest / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return dest


def test_the_memo_answers_for_the_same_tree_only(tmp_path: Path) -> None:
    memo = tmp_path / "memo"
    first = probe(ROOT, memo)
    assert first["how"] == "computed"
    assert first["code"] == {n: s.code_sha256 for n, s in STAGES.items()}, "the memo computes the same hashes"
    assert probe(ROOT, "off")["how"] == "off"

    # the memo is what a second interpreter uses: a doctored entry for this tree's signature is read back
    path = Path(str(memo)) / "code-identity.json"
    doc = json.loads(path.read_text())
    sig = next(iter(doc["trees"]))
    doc["trees"][sig]["propagate"]["code_sha256"] = "f" * 64
    path.write_text(json.dumps(doc))
    second = probe(ROOT, memo)
    assert second["how"] == "memo" and second["code"]["propagate"] == "f" * 64
    assert second["files"] == first["files"]

    # an edit anywhere in the tree is another signature: computed again, never the doctored value
    src = source_copy(tmp_path / "src")
    assert source_signature(src) == sig, "the signature is the content, not where the tree lies"
    target = src / "tasks" / "propagate" / "stage.py"
    target.write_text(target.read_text() + "\n# an edit\n")
    assert source_signature(src) != sig
    edited = probe(src, memo)
    assert edited["how"] == "computed" and edited["code"]["propagate"] not in (
        "f" * 64,
        first["code"]["propagate"],
    )
    assert edited["code"]["compile"] == first["code"]["compile"], "only the stage that runs the file changed"


def test_the_memo_lives_where_the_environment_says(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ESPADA_CODE_MEMO", str(tmp_path / "m"))
    assert memo_file() == tmp_path / "m" / "code-identity.json"
    monkeypatch.setenv("ESPADA_CODE_MEMO", "off")
    assert memo_file() is None
    monkeypatch.delenv("ESPADA_CODE_MEMO")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert memo_file() == tmp_path / "xdg" / "espada" / "code-identity.json"
