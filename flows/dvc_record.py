"""Recording a flow run in DVC: after ``espada run``, ``dvc commit`` the stages it ran (``dvc.lock``), so
``dvc status`` is clean; a run that ran nothing decides from ``dvc.lock`` itself, without starting dvc,
whether the workspace is already recorded (:func:`lock_records_workspace`), and falls back to
``dvc status`` where it cannot decide.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from flows.dvc import code_in_project, dvc_stage_names, missing_param_sections, refresh_stage_code, run_dvc
from tasks.atomic import write_text
from tasks.hashing import file_sha256

if TYPE_CHECKING:
    from flows.plan import RunConfig


MARKER = Path(".espada-cache") / "dvc-recorded.json"


def dvc_fingerprint(project: Path) -> dict[str, str | None]:
    """Hashes of the files a recorded state depends on: ``dvc.yaml``, ``dvc.lock``, ``params.yaml``."""
    out: dict[str, str | None] = {}
    for name in ("dvc.yaml", "dvc.lock", "params.yaml"):
        p = Path(project) / name
        out[name] = file_sha256(p) if p.is_file() else None
    return out


def already_recorded(project: Path, stage_hashes: Mapping[str, str | None]) -> bool:
    """True when the last record by a flow was of exactly these outputs and nothing moved since."""
    marker = Path(project) / MARKER
    if not marker.is_file():
        return False
    try:
        doc = json.loads(marker.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return bool(
        doc.get("fingerprint") == dvc_fingerprint(project) and doc.get("stages") == dict(stage_hashes)
    )


def remember_recorded(project: Path, stage_hashes: Mapping[str, str | None]) -> None:
    marker = Path(project) / MARKER
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(
        json.dumps({"fingerprint": dvc_fingerprint(project), "stages": dict(stage_hashes)}, indent=1)
    )


EXTRA_STAGES = ("source", "metrics")
"""``dvc.yaml`` stages that are not pipeline stages: a project dataset's identity, and the metrics."""


def lock_is_current(project: Path, stages: Sequence[str]) -> bool:
    """``dvc status`` finds nothing changed for ``stages`` (e.g. right after ``git clone && dvc pull``);
    an ``always changed`` stage (the ``source`` stage of a ``dvc.yaml`` from an older espada) does not
    count, its output does."""
    out = run_dvc(project, ["status", "--json", *stages])
    try:
        found = json.loads(out or "{}")
    except json.JSONDecodeError:
        return False
    return all(v == ["always changed"] for v in found.values())


# -- whether dvc.lock records the workspace, decided without starting dvc -----------------------------------
_VAR = re.compile(r"\$\{\s*([A-Za-z0-9_.]+)\s*\}")


def _lookup(doc: Any, dotted: str) -> Any:
    for key in dotted.split("."):
        if not isinstance(doc, dict) or key not in doc:
            raise KeyError(dotted)
        doc = doc[key]
    return doc


def _interpolate(text: str, params: Mapping[str, Any]) -> str:
    """``${a.b}`` replaced by params.yaml's value, as DVC writes it into dvc.lock (strings and numbers)."""

    def value(m: re.Match[str]) -> str:
        v = _lookup(params, m.group(1))
        if isinstance(v, bool) or not isinstance(v, str | int | float):
            raise KeyError(m.group(1))  # DVC's own formatting of other values is not reproduced here
        return str(v)

    return _VAR.sub(value, text)


class _Md5:
    """MD5 of workspace files (DVC 3's ``hash: md5``), memoised on (size, mtime_ns, inode) in a JSON file
    of the project's cache, the way DVC's state database does."""

    def __init__(self, memo: Path) -> None:
        self.memo = memo
        try:
            self.known: dict[str, list[Any]] = json.loads(memo.read_text()) if memo.is_file() else {}
        except (OSError, ValueError):
            self.known = {}
        self.changed = False

    def __call__(self, path: Path) -> str:
        import hashlib

        st = path.stat()
        key, stamp = str(path.resolve()), [st.st_size, st.st_mtime_ns, st.st_ino]
        hit = self.known.get(key)
        if isinstance(hit, list) and hit[:3] == stamp:
            return str(hit[3])
        h = hashlib.md5()
        with open(path, "rb") as f:
            while block := f.read(1 << 20):
                h.update(block)
        self.known[key] = [*stamp, h.hexdigest()]
        self.changed = True
        return h.hexdigest()

    def save(self) -> None:
        if self.changed:
            write_text(self.memo, json.dumps(self.known))


def _matches(root: Path, entry: Mapping[str, Any], md5: _Md5, cache: Path) -> bool:
    """Whether the workspace path of a dvc.lock ``deps``/``outs`` entry hashes to what it records. A folder
    is compared file by file with the listing DVC keeps in its cache (``<md5>.dir``)."""
    if entry.get("hash") != "md5" or not isinstance(entry.get("md5"), str):
        return False  # another hash (DVC 2's md5-dos2unix, a cloud etag): dvc status decides
    path = Path(root) / str(entry["path"])
    recorded = str(entry["md5"])
    if not recorded.endswith(".dir"):
        return path.is_file() and md5(path) == recorded
    listing_file = cache / recorded[:2] / recorded[2:]
    if not path.is_dir() or not listing_file.is_file():
        return False
    try:
        listing = {str(e["relpath"]): str(e["md5"]) for e in json.loads(listing_file.read_text())}
    except (OSError, ValueError, KeyError, TypeError):
        return False
    present = {f.relative_to(path).as_posix(): f for f in path.rglob("*") if f.is_file()}
    if set(present) != set(listing):
        return False
    return all(md5(present[rel]) == want for rel, want in listing.items())


def lock_records_workspace(project: Path, stages: Sequence[str]) -> bool:
    """True only when ``dvc.lock`` records, for each of ``stages``, exactly the command, params, deps and
    outputs of the workspace, checked here without starting dvc (a second or more); ``False`` whenever
    that cannot be decided this way (then ``dvc status`` decides): an ``always_changed`` stage, a value
    DVC formats itself, another hash kind, a cache elsewhere than ``.dvc/cache``."""
    root = Path(project)
    try:
        lock = yaml.safe_load((root / "dvc.lock").read_text()) or {}
        doc = yaml.safe_load((root / "dvc.yaml").read_text()) or {}
        params = yaml.safe_load((root / "params.yaml").read_text()) or {}
    except (OSError, yaml.YAMLError):
        return False
    cache = root / ".dvc" / "cache" / "files" / "md5"
    import configparser

    config = configparser.ConfigParser()
    try:
        config.read([root / ".dvc" / "config", root / ".dvc" / "config.local"])
    except configparser.Error:
        return False
    if config.has_option("cache", "dir"):
        return False  # the cache lies elsewhere: dvc status knows where
    md5 = _Md5(root / ".espada-cache" / "dvc-md5.json")
    files: dict[str, Any] = {"params.yaml": params}
    try:
        for name in stages:
            want, got = (doc.get("stages") or {}).get(name), (lock.get("stages") or {}).get(name)
            if not isinstance(want, dict) or not isinstance(got, dict) or want.get("always_changed"):
                return False
            if _interpolate(str(want["cmd"]), params) != got.get("cmd"):
                return False
            expected: dict[str, dict[str, Any]] = {}
            for item in want.get("params") or []:
                file, keys = ("params.yaml", [item]) if isinstance(item, str) else next(iter(item.items()))
                if file not in files:
                    files[file] = yaml.safe_load((root / file).read_text()) or {}
                for key in keys:
                    expected.setdefault(file, {})[key] = _lookup(files[file], key)
            if expected != (got.get("params") or {}):
                return False
            deps = [_interpolate(str(d), params) for d in want.get("deps") or []]
            got_deps = got.get("deps") or []
            if sorted(deps) != sorted(str(d.get("path")) for d in got_deps):
                return False
            outs = [str(o) for o in want.get("outs") or []]
            for kind in ("metrics", "plots"):
                outs += [next(iter(o)) if isinstance(o, dict) else str(o) for o in want.get(kind) or []]
            got_outs = got.get("outs") or []
            if sorted(outs) != sorted(str(o.get("path")) for o in got_outs):
                return False
            if not all(_matches(root, e, md5, cache) for e in [*got_deps, *got_outs]):
                return False
    except (OSError, KeyError, TypeError, AttributeError, StopIteration, yaml.YAMLError):
        return False
    md5.save()
    return True


def record_outputs(cfg: RunConfig, runs: Sequence[Any]) -> dict[str, Any]:
    """Record the outputs of a run of the project's pipeline in ``dvc.lock`` (``dvc commit``), unless
    ``dvc.lock`` already records exactly these outputs."""
    import time

    applied = [r.stage for r in runs if r.state != "Skipped"]
    if not cfg.record_dvc:
        return {"recorded": False, "reason": "disabled (--no-dvc)"}
    if not cfg.is_dvc_pipeline:
        return {
            "recorded": False,
            "reason": "not the project's dvc.yaml pipeline (user dataset, data folder, params or overrides)",
        }
    declared = dvc_stage_names(cfg.project / "dvc.yaml")
    missing = [s for s in applied if s not in declared]
    if missing:
        return {
            "recorded": False,
            "reason": f"dvc.yaml has no stage(s) {missing}; regenerate it with 'espada dvc-yaml'",
        }
    lacking = missing_param_sections(cfg.project, [*applied, *(s for s in EXTRA_STAGES if s in declared)])
    if lacking:
        sections = sorted({s for v in lacking.values() for s in v})
        return {
            "recorded": False,
            "reason": (
                f"params.yaml has no section(s) {sections}, which dvc.yaml's stages "
                f"{sorted(lacking)} depend on, so DVC cannot record them; write the sections out "
                "(an empty mapping such as 'relations: {}' takes the defaults)"
            ),
        }
    # The stages just ran (or were found current) with this tree's code: dvc.lock must record its identity.
    code_refreshed = code_in_project(cfg.project) and refresh_stage_code(cfg.project) == "updated"
    applied += [s for s in EXTRA_STAGES if s in declared]  # the dataset's identity, the metrics
    hashes = {r.stage: r.sha256 for r in runs if r.state != "Skipped"}
    nothing_ran = all(r.state in ("Cached", "Skipped") for r in runs) and not code_refreshed
    if nothing_ran and already_recorded(cfg.project, hashes):
        return {
            "recorded": True,
            "stages": applied,
            "seconds": 0.0,
            "note": "unchanged since the last dvc commit",
        }
    t0 = time.perf_counter()
    if nothing_ran and lock_records_workspace(cfg.project, applied):
        remember_recorded(cfg.project, hashes)
        return {
            "recorded": True,
            "stages": applied,
            "seconds": round(time.perf_counter() - t0, 3),
            "note": "dvc.lock already records these outputs (checked without dvc)",
        }
    if nothing_ran and lock_is_current(cfg.project, applied):
        remember_recorded(cfg.project, hashes)
        return {
            "recorded": True,
            "stages": applied,
            "seconds": round(time.perf_counter() - t0, 3),
            "note": "dvc.lock already records these outputs",
        }
    run_dvc(cfg.project, ["commit", "--force", *applied])
    remember_recorded(cfg.project, hashes)
    return {"recorded": True, "stages": applied, "seconds": round(time.perf_counter() - t0, 3)}
