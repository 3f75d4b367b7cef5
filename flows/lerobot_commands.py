"""The commands espada prints for LeRobot's own tools, built in one place and run verbatim by the tests.

``espada run``, ``espada stage compile``, ``espada report`` and the dataset card of ``espada push`` all
print what :func:`train_commands` and :func:`eval_command` return for a compile output, so the text a
person copies is the text the tests run (stock ``lerobot-train`` / ``lerobot-eval`` 0.4.4):

* ``--policy.push_to_hub=false``: lerobot-train's default pushes the trained policy and then requires
  ``--policy.repo_id``; a first training run should not publish anything.
* policy inputs: where the dataset has a camera, the simulator-only ``observation.environment_state``
  (object poses that no real robot and no lerobot env provides) is left out through an explicit
  ``--policy.input_features=...``, so the policy evaluates in ``lerobot-eval --env.type=aloha``. A
  state-only dataset keeps it: ACT and Diffusion Policy both need an image or an environment state.
  To feed it to an image policy anyway, drop the ``--policy.input_features`` flag (lerobot then takes
  every observation feature of the dataset).
* pretrained backbone (image ACT): lerobot's default is torchvision's ImageNet ResNet-18, downloaded
  from download.pytorch.org on first use. Where ``HF_HUB_OFFLINE=1`` and those weights are not in the
  torch hub cache, the command says ``--policy.pretrained_backbone_weights=null`` (a backbone trained
  from scratch) instead of failing on the download; online, or with the weights cached, it keeps the
  default. Diffusion Policy's default is already no pretrained backbone.
* Diffusion Policy: ``n_obs_steps=2`` (each sample reads frame t-1 too: a delta query that lerobot
  pads at replica boundaries, every replica being its own episode) and a horizon scaled from its
  default 16 by K'/K, the same geometric-consistency ratio as ACT's chunk (a multiple of 8, the U-Net's
  downsampling factor).
"""

from __future__ import annotations

import json
import os
import shlex
from pathlib import Path
from typing import Any

ENV_STATE = "observation.environment_state"
RESNET18_FILE = "resnet18-f37072fd.pth"
"""torchvision's file name of ``ResNet18_Weights.IMAGENET1K_V1`` in the torch hub cache."""
ALOHA_TASKS = {"transfer_cube": "AlohaTransferCube-v0", "insertion": "AlohaInsertion-v0"}
"""gym-aloha task ids of the simulated sample's tasks."""
NO_POLICY = (
    "no stock lerobot policy: the dataset has no camera and no observation.environment_state, and ACT and "
    "Diffusion Policy need one of them besides observation.state"
)
DP_HORIZON, DP_ACTION_STEPS, DP_OBS_STEPS, DP_DOWNSAMPLING = 16, 8, 2, 8


def policy_input_features(features: dict[str, Any], keep_env_state: bool) -> dict[str, dict[str, Any]]:
    """The policy inputs lerobot derives from dataset ``features`` (``dataset_to_policy_features``), as
    the JSON ``--policy.input_features`` takes, optionally without the environment state."""
    out: dict[str, dict[str, Any]] = {}
    for key, ft in features.items():
        shape = list(ft["shape"])
        if ft["dtype"] in ("image", "video"):
            names = ft.get("names") or []
            if len(shape) == 3 and len(names) == 3 and names[2] in ("channel", "channels"):
                shape = [shape[2], shape[0], shape[1]]
            kind = "VISUAL"
        elif key == ENV_STATE:
            if not keep_env_state:
                continue
            kind = "ENV"
        elif key.startswith("observation"):
            kind = "STATE"
        else:
            continue
        out[key] = {"type": kind, "shape": shape}
    return out


def torch_hub_dir() -> Path:
    """``torch.hub.get_dir()`` without importing torch."""
    if os.getenv("TORCH_HOME"):
        return Path(os.environ["TORCH_HOME"]).expanduser() / "hub"
    cache = os.getenv("XDG_CACHE_HOME") or "~/.cache"
    return Path(cache).expanduser() / "torch" / "hub"


def pretrained_backbone_available() -> bool:
    """Whether torchvision can get the ImageNet ResNet-18 here: cached, or online."""
    from tasks.dataset.hub import offline

    return (torch_hub_dir() / "checkpoints" / RESNET18_FILE).is_file() or not offline()


def _summary(folder: Path) -> dict[str, Any]:
    return json.loads((Path(folder) / "compile.json").read_text())


def _features(folder: Path) -> dict[str, Any]:
    return dict(json.loads((Path(folder) / "meta" / "info.json").read_text())["features"])


def train_flags(folder: Path, repo_id: str | None = None, here: bool = True) -> dict[str, list[str]]:
    """``lerobot-train`` flags per policy (``act``, and ``diffusion`` where the dataset has a camera)
    for the compile output ``folder``, without the dataset root.

    ``repo_id`` replaces the compiled repo id (the card names the repo it is pushed to); ``here`` decides
    the pretrained backbone for this machine (the card assumes a reader who is online).
    """
    summary = _summary(folder)
    features = _features(folder)
    base = list(summary["lerobot_train"]["flags"])
    if repo_id is not None:
        base = [f"--dataset.repo_id={repo_id}" if f.startswith("--dataset.repo_id=") else f for f in base]
    images = any(ft["dtype"] in ("image", "video") for ft in features.values())
    if not images and ENV_STATE not in features:
        return {}  # ACT and Diffusion Policy refuse observation.state alone (validate_features)
    extra = ["--policy.push_to_hub=false"]
    if images and ENV_STATE in features:
        inputs = policy_input_features(features, keep_env_state=False)
        extra.append(f"--policy.input_features={json.dumps(inputs, separators=(',', ':'))}")
    act = [*base, *extra]
    if images and here and not pretrained_backbone_available():
        act.append("--policy.pretrained_backbone_weights=null")
    out = {"act": act}
    if images:
        k, k0 = summary["chunk_horizon"]["recommended"], summary["chunk_size"]
        ratio = (k / k0) if k and k0 else 1.0
        horizon = max(DP_DOWNSAMPLING, DP_DOWNSAMPLING * round(DP_HORIZON * ratio / DP_DOWNSAMPLING))
        steps = max(1, min(round(DP_ACTION_STEPS * ratio), horizon - DP_OBS_STEPS + 1))
        dp = [
            f
            for f in base
            if not f.startswith(("--policy.type=", "--policy.chunk_size=", "--policy.n_action"))
        ]
        out["diffusion"] = [
            *dp,
            "--policy.type=diffusion",
            f"--policy.n_obs_steps={DP_OBS_STEPS}",
            f"--policy.horizon={horizon}",
            f"--policy.n_action_steps={steps}",
            f"--policy.drop_n_last_frames={horizon - steps - DP_OBS_STEPS + 1}",
            *extra,
        ]
    return out


def train_output_dir(folder: Path, policy: str) -> Path:
    """Where the printed command trains ``policy`` on the compile output ``folder``: beside it, never
    inside (a stage output is not written to after it is published)."""
    folder = Path(folder).resolve()
    return folder.parent / "train" / f"{folder.name}-{policy}"


def train_commands(folder: Path, video_backend: str | None) -> dict[str, str]:
    """The ``lerobot-train`` command per policy for the compile output ``folder``, as it runs on this
    machine (shell-quoted): dataset root, output folder and, where torchcodec cannot load, pyav."""
    folder = Path(folder).resolve()
    out = {}
    for policy, flags in train_flags(folder).items():
        args = ["lerobot-train", f"--dataset.root={folder}", *flags]
        if video_backend:
            args.append(f"--dataset.video_backend={video_backend}")
        args.append(f"--output_dir={train_output_dir(folder, policy)}")
        out[policy] = shlex.join(args)
    return out


def card_train_command(folder: Path, repo_id: str) -> str:
    """The ``lerobot-train`` command of the dataset card: the pushed repo id, no machine-specific path."""
    flags = train_flags(folder, repo_id=repo_id, here=False)
    return shlex.join(["lerobot-train", *flags["act"]]) if flags else NO_POLICY


def sample_task(folder: Path) -> str | None:
    """The gym-aloha task id when the compile output's source is espada's simulated sample, else ``None``."""
    from tasks.contract import project_root, resolve_recorded
    from tasks.errors import EspadaError
    from tasks.manifest import read_manifest

    try:  # the compile output's raw dataset is the sample stage's folder (no need to walk the whole chain)
        refs = {r.name: r for r in read_manifest(Path(folder)).inputs}
        if "dataset" not in refs:
            return None
        source = resolve_recorded(refs["dataset"].path, project_root(Path(folder).resolve().parent))
        upstream = read_manifest(source)
    except (EspadaError, OSError, ValueError):
        return None
    if upstream.stage != "sample":
        return None
    section = upstream.params.get("sample", upstream.params)
    return ALOHA_TASKS.get(str(section.get("task", "")))


def eval_command(folder: Path, policy: str = "act") -> str | None:
    """``lerobot-eval`` of the policy the printed command trains, in gym-aloha, where that is possible:
    the source is the simulated sample and the policy sees its camera (lerobot's aloha env gives
    ``observation.images.top`` and ``observation.state``, nothing else)."""
    task = sample_task(folder)
    features = _features(folder)
    if task is None or "observation.images.top" not in features:
        return None
    model = train_output_dir(folder, policy) / "checkpoints" / "last" / "pretrained_model"
    args = [
        "lerobot-eval",
        f"--policy.path={model}",
        "--env.type=aloha",
        f"--env.task={task}",
        "--eval.n_episodes=50",
        "--eval.batch_size=1",
        f"--output_dir={train_output_dir(folder, policy)}-eval",
    ]
    return shlex.join(args)


def espada_eval_command(folder: Path, policy: str = "act") -> str:
    """``espada evaluate checkpoint`` of the same checkpoint, on ``lerobot-eval``'s seeds."""
    task = sample_task(folder)
    name = next((k for k, v in ALOHA_TASKS.items() if v == task), "transfer_cube")
    model = train_output_dir(folder, policy) / "checkpoints" / "last" / "pretrained_model"
    return shlex.join(["espada", "evaluate", "checkpoint", str(model), "--task", name, "--episodes", "50"])


def viz_command(folder: Path, episode: int = 0) -> str:
    """``espada viz`` of one compiled episode, saved beside the compile output (``rerun FILE`` opens it)."""
    folder = Path(folder).resolve()
    rrd = folder.parent / "viz" / f"{folder.name}-episode_{episode}.rrd"
    return shlex.join(["espada", "viz", str(folder), "--episode", str(episode), "--save", str(rrd)])


def lerobot_viz_command(folder: Path, episode: int = 0) -> str:
    """``lerobot-dataset-viz`` of one compiled episode, saved as ``.rrd`` beside the compile output (it
    shows cameras, state and action, not espada's label columns: ``espada viz`` does)."""
    folder = Path(folder).resolve()
    repo_id = _summary(folder).get("repo_id") or f"{folder.name}_espada"
    return shlex.join(
        ["lerobot-dataset-viz", f"--repo-id={repo_id}", f"--root={folder}", f"--episode-index={episode}",
         "--save=1", f"--output-dir={folder.parent / 'viz'}"]
    )  # fmt: skip


def print_commands(folder: Path | None, console: Any) -> None:
    """Print the training, evaluation and viewing commands of a compile output that wrote a dataset."""
    from flows.video_backend import video_backend_here

    if folder is None or not (Path(folder) / "compile.json").is_file():
        return
    if not _summary(Path(folder)).get("dataset_written"):
        return
    backend = video_backend_here()
    cmds = train_commands(Path(folder), backend)
    say: dict[str, Any] = {"soft_wrap": True, "highlight": False, "markup": False}
    console.print(f"train with: {cmds.get('act', NO_POLICY)}", **say)
    if "diffusion" in cmds:
        console.print(f"or Diffusion Policy: {cmds['diffusion']}", **say)
    if any("pretrained_backbone_weights=null" in c for c in cmds.values()):
        console.print(
            "(HF_HUB_OFFLINE=1 and no ImageNet ResNet-18 in the torch hub cache: the image backbone trains "
            "from scratch; online, drop --policy.pretrained_backbone_weights=null to use the pretrained one)",
            **say,
        )
    ev = eval_command(Path(folder))
    if ev:
        console.print(f"evaluate with: {ev}", **say)
        console.print(f"or with espada, on the same seeds: {espada_eval_command(Path(folder))}", **say)
    console.print(f"see the labels in rerun: {viz_command(Path(folder))}", **say)
    if backend is None:  # lerobot-dataset-viz decodes with torchcodec only
        console.print(f"or lerobot's own viewer: {lerobot_viz_command(Path(folder))}", **say)
