"""``espada push DIR --repo-id ID``: publish a compiled dataset through lerobot's own ``push_to_hub``.

The dataset card (lerobot's template) carries what a reader of the hub page needs to trust it: the
source dataset (its repo id and revision when it came from the hub, else its folder name) and content
hash, the labels, the RBD factors, the recommended chunk horizon ``K'`` with the training flags, and
the compile manifest's hashes (output folder and fingerprint) for ``espada lineage`` audits.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tasks.errors import InputError
from tasks.manifest import read_manifest


def card_description(folder: Path) -> str:
    """The Markdown of the card's description, from the compile manifest and ``compile.json``."""
    man = read_manifest(folder)
    summary = json.loads((Path(folder) / "compile.json").read_text())
    refs = {r.name: r for r in man.inputs}
    src = refs.get("dataset")
    if src is not None and src.origin.get("repo_id"):
        rev = src.origin.get("revision")
        source = f"[{src.origin['repo_id']}](https://huggingface.co/datasets/{src.origin['repo_id']})" + (
            f" at revision `{rev}`" if rev else ""
        )
    else:
        source = f"`{Path(src.path).name}` (a local dataset)" if src else "unknown"
    k = summary["chunk_horizon"]["recommended"]
    lines = [
        "This dataset was compiled by the [ESPADA pipeline](https://arxiv.org/abs/2512.07371) "
        "(semantic and geometry-aware demonstration acceleration): every frame was labelled casual or "
        "precision, and replicate-before-downsample (RBD) sped casual spans up more than precision spans.",
        "",
        f"- **Source dataset:** {source}; content sha256 `{src.sha256 if src else '?'}`",
        f"- **Labels:** sha256 `{refs['labels'].sha256 if 'labels' in refs else '?'}` ({summary.get('labels_schema')})",
        f"- **Factors:** precision {summary['factors']['precision']}, casual {summary['factors']['casual']}; "
        f"{summary['source_episodes']} source episodes -> {summary['replicas']} replicas, mean speed-up "
        f"{summary['mean_speedup']:.2f}x",
        f"- **Chunk horizon:** K' = {k} (geometric consistency, Eq. 4, from K = {summary['chunk_size']}); train "
        f"with `{' '.join(summary['lerobot_train']['flags'])}`",
        "- **Provenance per frame:** `source_episode_index`, `source_frame_index`, `espada_label` "
        "(0 casual, 1 precision); `meta/info.json` splits keep all replicas of a source episode on one side.",
        f"- **Lineage:** compile output sha256 `{man.sha256}`, fingerprint `{man.fingerprint}`",
    ]
    return "\n".join(lines)


def push_compiled(
    folder: Path, repo_id: str, private: bool = False, branch: str | None = None, license: str | None = None
) -> str:
    """Push ``folder`` (a compile output) to the hub dataset ``repo_id``; return its URL."""
    folder = Path(folder).resolve()
    man = read_manifest(folder)
    if man.stage != "compile":
        raise InputError(
            f"{folder}: holds the output of stage {man.stage!r}; espada push takes a compile output"
        )
    if not (folder / "meta" / "info.json").is_file():
        raise InputError(
            f"{folder}: no LeRobot dataset in this compile output (compile.write_dataset was false)"
        )
    from huggingface_hub.errors import HfHubHTTPError, OfflineModeIsEnabled
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds: Any = LeRobotDataset(repo_id, root=folder, video_backend="pyav")
    try:
        ds.push_to_hub(
            branch=branch,
            tags=["espada", "accelerated"],
            license=license or "apache-2.0",
            private=private,
            dataset_description=card_description(folder),
        )
    except OfflineModeIsEnabled as exc:
        raise InputError(f"espada push {repo_id}: {exc}") from None
    except HfHubHTTPError as exc:
        raise InputError(f"espada push {repo_id}: the hub refused: {' '.join(str(exc).split())}") from None
    return f"https://huggingface.co/datasets/{repo_id}"
