"""Datasets named the way lerobot users name them: a folder, or a hub repo id (``user/name``).

:func:`resolve_dataset` follows ``LeRobotDataset(repo_id)``: a path that exists is used as it is;
otherwise a repo id is looked up at ``$HF_LEROBOT_HOME/<repo_id>`` (lerobot's default
``~/.cache/huggingface/lerobot``); online, a repo id not there (or at another ``--revision``) is
downloaded there, as ``LeRobotDataset(repo_id)`` does; offline (``HF_HUB_OFFLINE=1``) the Hugging Face
hub cache is searched as well. The repo id and the revision
it resolved to are returned as the dataset's *origin*, which manifests record for the lineage.

    root, origin = resolve_dataset("lerobot/aloha_sim_insertion_human", revision=None)
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from tasks.errors import EspadaError, MissingInputError

REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


def lerobot_home() -> Path:
    """``$HF_LEROBOT_HOME`` as lerobot reads it (without importing lerobot)."""
    default = Path(os.getenv("HF_HOME", "~/.cache/huggingface")).expanduser() / "lerobot"
    return Path(os.getenv("HF_LEROBOT_HOME", str(default))).expanduser()


def offline() -> bool:
    return os.getenv("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")


def resolve_dataset(spec: str | Path, revision: str | None = None) -> tuple[Path, dict[str, str]]:
    """The dataset root for a path or a repo id, and its origin (``{}`` for a plain path)."""
    path = Path(spec).expanduser()
    if path.exists():
        if revision is not None:
            raise MissingInputError(
                f"--revision {revision}: only a hub repo id has revisions, not the folder {path}"
            )
        return path.resolve(), {}
    text = str(spec)
    if not REPO_ID.match(text):
        raise MissingInputError(
            f"{spec}: no such dataset folder (and not a hub repo id of the form user/name)"
        )
    local = lerobot_home() / text
    have = (local / "meta" / "info.json").is_file()
    recorded = downloaded_revision(local) if have else None
    if have and (revision is None or (recorded is not None and recorded.startswith(revision))):
        return local.resolve(), {"repo_id": text, **({"revision": recorded} if recorded else {})}
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    if not offline():
        # LeRobotDataset(repo_id) downloads into $HF_LEROBOT_HOME/<repo_id> (snapshot_download with
        # local_dir); the commit it resolved to stays in huggingface_hub's metadata beside the files.
        try:
            snapshot_download(text, repo_type="dataset", revision=revision, local_dir=local)
        except HfHubHTTPError as exc:
            raise MissingInputError(
                f"dataset {text}{'@' + revision if revision else ''}: the hub answered {' '.join(str(exc).split())}"
            ) from None
        except (OSError, LocalEntryNotFoundError) as exc:
            raise MissingInputError(
                f"dataset {text}: download into {local} failed ({type(exc).__name__}: {' '.join(str(exc).split())})"
            ) from None
        require_info(local, f"the hub repo {text}")
        commit = downloaded_revision(local)
        return local.resolve(), {"repo_id": text, **({"revision": commit} if commit else {})}
    try:
        root = Path(snapshot_download(text, repo_type="dataset", revision=revision, local_files_only=True))
    except (LocalEntryNotFoundError, FileNotFoundError):
        where = f"{local} (HF_LEROBOT_HOME) and the hub cache ({_hub_cache()})"
        at = "@" + revision if revision else ""
        hint = f" (HF_LEROBOT_HOME holds revision {recorded})" if have and recorded else ""
        raise MissingInputError(
            f"dataset {text}{at}: not found in {where}{hint}; HF_HUB_OFFLINE=1, so nothing was downloaded"
        ) from None
    require_info(root, f"the hub snapshot of {text}")
    return root.resolve(), {"repo_id": text, "revision": root.name}


def require_info(root: Path, what: str = "the folder", error: type[EspadaError] = MissingInputError) -> Path:
    """``root`` when it holds ``meta/info.json``; else ``error`` naming it: ``ROOT: WHAT has no
    meta/info.json; not a LeRobot dataset``. The one check that a resolved folder is a dataset."""
    if not (root / "meta" / "info.json").is_file():
        raise error(f"{root}: {what} has no meta/info.json; not a LeRobot dataset")
    return root


def downloaded_revision(local: Path) -> str | None:
    """The commit ``meta/info.json`` was downloaded at into ``local`` (huggingface_hub's local-dir
    metadata), or ``None`` for a folder that was not downloaded that way."""
    # huggingface_hub keeps it at <local>/.cache/huggingface/download/<file>.metadata; asking it for a
    # folder that has none would import it (most of a second) and create that .cache/ in the dataset.
    if not (Path(local) / ".cache" / "huggingface" / "download" / "meta" / "info.json.metadata").is_file():
        return None
    from huggingface_hub._local_folder import read_download_metadata

    meta = read_download_metadata(Path(local), "meta/info.json")
    return meta.commit_hash if meta is not None else None


def _hub_cache() -> Path:
    from huggingface_hub import constants

    return Path(constants.HF_HUB_CACHE)
