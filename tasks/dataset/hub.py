"""Datasets named the way lerobot users name them: a folder, or a hub repo id (``user/name``).

:func:`resolve_dataset` follows ``LeRobotDataset(repo_id)``: a path that exists is used as it is;
otherwise a repo id is looked up at ``$HF_LEROBOT_HOME/<repo_id>`` (lerobot's default
``~/.cache/huggingface/lerobot``), then in the Hugging Face hub cache through ``huggingface_hub``
(``local_files_only`` when ``HF_HUB_OFFLINE=1``; downloading otherwise). The repo id and the revision
it resolved to are returned as the dataset's *origin*, which manifests record for the lineage.

    root, origin = resolve_dataset("lerobot/aloha_sim_insertion_human", revision=None)
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from tasks.errors import MissingInputError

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
    if (local / "meta" / "info.json").is_file() and revision is None:
        return local.resolve(), {"repo_id": text}
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    try:
        root = Path(
            snapshot_download(text, repo_type="dataset", revision=revision, local_files_only=offline())
        )
    except (LocalEntryNotFoundError, FileNotFoundError) as exc:
        where = f"{local} (HF_LEROBOT_HOME) and the hub cache ({_hub_cache()})"
        how = "HF_HUB_OFFLINE=1, so nothing was downloaded" if offline() else f"download failed: {exc}"
        raise MissingInputError(
            f"dataset {text}{'@' + revision if revision else ''}: not found in {where}; {how}"
        ) from None
    except HfHubHTTPError as exc:
        raise MissingInputError(f"dataset {text}: the hub answered {exc}") from None
    if not (root / "meta" / "info.json").is_file():
        raise MissingInputError(
            f"{root}: the hub snapshot of {text} has no meta/info.json; not a LeRobot dataset"
        )
    return root.resolve(), {"repo_id": text, "revision": root.name}


def _hub_cache() -> Path:
    from huggingface_hub import constants

    return Path(constants.HF_HUB_CACHE)
