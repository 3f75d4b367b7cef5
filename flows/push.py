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


def card_description(folder: Path, repo_id: str) -> str:
    """The Markdown of the card's description, from the compile manifest and ``compile.json``."""
    from flows.lerobot_commands import card_train_command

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
        f"with `{card_train_command(folder, repo_id)}` (offline, without the ImageNet ResNet-18 weights in "
        "the torch hub cache, add `--policy.pretrained_backbone_weights=null`)",
        "- **Provenance per frame:** `source_episode_index`, `source_frame_index`, `espada_label` "
        "(0 casual, 1 precision); `meta/info.json` splits keep all replicas of a source episode on one side.",
        f"- **Lineage:** compile output sha256 `{man.sha256}`, fingerprint `{man.fingerprint}`",
    ]
    return "\n".join(lines)


LICENCES = (
    ("mit license", "mit"),
    ("apache license", "apache-2.0"),
    ("bsd 3-clause", "bsd-3-clause"),
    ("bsd 2-clause", "bsd-2-clause"),
    ("creative commons attribution 4.0", "cc-by-4.0"),
    ("attribution 4.0 international", "cc-by-4.0"),
    ("gnu general public license", "gpl-3.0"),
)
"""The first words of common LICENSE files -> the hub's licence id."""


def source_folder(folder: Path) -> Path | None:
    """The raw dataset a compile output was compiled from, where it is still on this machine."""
    from tasks.contract import project_root, resolve_recorded

    refs = {r.name: r for r in read_manifest(folder).inputs}
    if "dataset" not in refs:
        return None
    path = resolve_recorded(refs["dataset"].path, project_root(Path(folder).parent))
    return path if path.is_dir() else None


def source_license(source: Path | None) -> tuple[str | None, str]:
    """The source dataset's licence (hub id) and where it was read: the card's YAML ``license:``, else
    the first lines of its LICENSE file; ``(None, why)`` when neither says."""
    if source is None:
        return None, "the source dataset is not on this machine"
    card = source / "README.md"
    if card.is_file():
        import yaml

        text = card.read_text(errors="replace")
        if text.startswith("---"):
            head = text.split("---", 2)[1] if text.count("---") >= 2 else ""
            try:
                meta = yaml.safe_load(head) or {}
            except yaml.YAMLError:
                meta = {}
            if isinstance(meta, dict) and isinstance(meta.get("license"), str):
                return meta["license"], f"{card} (license:)"
    for name in ("LICENSE", "LICENSE.md", "LICENSE.txt", "LICENCE"):
        lic = source / name
        if lic.is_file():
            first = " ".join(lic.read_text(errors="replace")[:400].lower().split())
            for words, hub_id in LICENCES:
                if words in first:
                    return hub_id, str(lic)
            return None, f"{lic} is not a licence espada recognises"
    return None, f"{source} has no README.md licence and no LICENSE file"


def _check_compiled(folder: Path) -> None:
    man = read_manifest(folder)
    if man.stage != "compile":
        raise InputError(
            f"{folder}: holds the output of stage {man.stage!r}; espada push takes a compile output"
        )
    if not (folder / "meta" / "info.json").is_file():
        raise InputError(
            f"{folder}: no LeRobot dataset in this compile output (compile.write_dataset was false)"
        )


def default_repo_id(folder: Path) -> str:
    """The compiled dataset's repo id (the source's namespace kept); an error where it has none."""
    repo_id = json.loads((Path(folder) / "compile.json").read_text()).get("repo_id") or ""
    if "/" not in repo_id:
        raise InputError(
            f"{folder}: the compiled repo id {repo_id!r} has no namespace (the source was a local folder); "
            "give --repo-id NAMESPACE/NAME"
        )
    return repo_id


def _check_repo_id(repo_id: str) -> None:
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(repo_id)
    except HFValidationError as exc:
        raise InputError(f"--repo-id {repo_id!r}: not a hub repo id ({' '.join(str(exc).split())})") from None
    if "/" not in repo_id:
        raise InputError(
            f"--repo-id {repo_id!r}: give NAMESPACE/NAME (your user or organisation, then a name)"
        )


def upload_files(folder: Path) -> list[str]:
    """The files ``push_to_hub`` uploads from ``folder``: its ignore patterns plus huggingface_hub's own."""
    from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS, filter_repo_objects

    rel = sorted(p.relative_to(folder).as_posix() for p in Path(folder).rglob("*") if p.is_file())
    return list(filter_repo_objects(rel, ignore_patterns=["images/", *DEFAULT_IGNORE_PATTERNS]))


def plan_push(folder: Path, repo_id: str | None, license: str | None) -> dict[str, Any]:
    """What ``espada push`` would upload: repo id, licence (and where it came from), files, card."""
    folder = Path(folder).resolve()
    _check_compiled(folder)
    repo = repo_id or default_repo_id(folder)
    _check_repo_id(repo)
    found, why = (license, "--license") if license else source_license(source_folder(folder))
    lic = found or "other"
    if found is None:
        why = f"no licence found ({why}); give --license"
    from lerobot.datasets.utils import create_lerobot_dataset_card

    info = json.loads((folder / "meta" / "info.json").read_text())
    card = create_lerobot_dataset_card(
        tags=["espada", "accelerated"],
        dataset_info=info,
        license=lic,
        repo_id=repo,
        dataset_description=card_description(folder, repo),
    )
    return {
        "repo_id": repo,
        "license": lic,
        "license_from": why,
        "files": upload_files(folder),
        "card": str(card),
    }


def push_compiled(
    folder: Path,
    repo_id: str | None,
    private: bool = False,
    branch: str | None = None,
    license: str | None = None,
) -> str:
    """Push ``folder`` (a compile output) to the hub dataset ``repo_id``; return its URL."""
    folder = Path(folder).resolve()
    plan = plan_push(folder, repo_id, license)
    repo = plan["repo_id"]
    import requests
    from huggingface_hub.errors import HfHubHTTPError, OfflineModeIsEnabled
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds: Any = LeRobotDataset(repo, root=folder, video_backend="pyav")
    try:
        ds.push_to_hub(
            branch=branch,
            tags=["espada", "accelerated"],
            license=plan["license"],
            private=private,
            dataset_description=card_description(folder, repo),
        )
    except OfflineModeIsEnabled as exc:
        raise InputError(f"espada push {repo}: {exc}") from None
    except HfHubHTTPError as exc:
        raise InputError(f"espada push {repo}: the hub refused: {' '.join(str(exc).split())}") from None
    except (requests.ConnectionError, requests.Timeout) as exc:
        from huggingface_hub import constants

        raise InputError(
            f"espada push {repo}: cannot reach the hub at {constants.ENDPOINT} ({type(exc).__name__}); "
            "check the network or HF_ENDPOINT"
        ) from None
    return f"https://huggingface.co/datasets/{repo}"
