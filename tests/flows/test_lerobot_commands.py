"""The commands espada prints for lerobot's own tools run verbatim in stock ``lerobot-train`` 0.4.4.

Each training test takes the exact text ``espada stage compile`` prints (or the dataset card of
``espada push --dry-run``) and runs it, appending only ``--steps`` and ``--batch_size``. The report's
"Train with:" line is checked to be that same text.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from flows.cli import app
from flows.lerobot_commands import (
    ENV_STATE,
    NO_POLICY,
    RESNET18_FILE,
    policy_input_features,
    pretrained_backbone_available,
    train_commands,
)
from flows.report import compile_section
from tasks.schemas import write_table
from tests.factories import frame_labels, make_v3_dataset

CAM = "observation.images.top"
LENGTHS = [40, 36]
STEPS = ("--steps=2", "--batch_size=2")


def _env(tmp: Path, **extra: str) -> dict[str, str]:
    bin_dir = str(Path(sys.executable).parent)
    return dict(
        os.environ,
        PATH=f"{bin_dir}:{os.environ.get('PATH', '')}",
        HF_HUB_OFFLINE="1",
        HF_LEROBOT_HOME=str(tmp / "lerobot_home"),
        TORCH_HOME=str(tmp / "torch_home"),
        **extra,
    )


def _video_dataset(root: Path) -> Path:
    """A v3.0 dataset with a top camera and the simulator-only environment state, like the rendered sample."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "gripper"]},
        "action": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "gripper"]},
        ENV_STATE: {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        CAM: {"dtype": "video", "shape": (32, 48, 3), "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create("test/video", fps=50, features=features, root=root, use_videos=True)
    rng = np.random.default_rng(0)
    for n in LENGTHS:
        for t in range(n):
            ds.add_frame(
                {
                    "observation.state": np.array([t, 0, 1], np.float32),
                    "action": np.array([t + 1, 0, 1], np.float32),
                    ENV_STATE: np.array([0.1 * t, 0], np.float32),
                    CAM: rng.integers(0, 256, (32, 48, 3), dtype=np.uint8),
                    "task": "video task",
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


def _compile(raw: Path, lengths: list[int], out: Path) -> list[str]:
    """``espada stage compile`` as a person runs it; the lines it printed."""
    labels = out.parent / f"{out.name}-labels"
    write_table(frame_labels(lengths, (6, 14)), labels / "frame_labels.parquet", "frame_labels")
    res = CliRunner().invoke(
        app,
        ["stage", "compile", "--dataset", str(raw), "--labels", str(labels), "--out", str(out),
         "--compile.chunk_size=10"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    return res.output.splitlines()


def _printed(lines: list[str], prefix: str) -> str:
    (line,) = [ln for ln in lines if ln.startswith(prefix)]
    return line[len(prefix) :]


def _train(cmd: str, env: dict[str, str], *extra: str) -> str:
    args = [*shlex.split(cmd), *STEPS, *extra]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=900, env=env, check=False)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    return out


def test_policy_inputs_are_lerobots_own_features(tmp_path: Path) -> None:
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.utils import dataset_to_policy_features

    features = {
        "observation.state": {"dtype": "float32", "shape": [3], "names": None},
        ENV_STATE: {"dtype": "float32", "shape": [2], "names": None},
        CAM: {"dtype": "video", "shape": [32, 48, 3], "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": [3], "names": None},
        "espada_label": {"dtype": "int64", "shape": [1], "names": None},
    }
    theirs = {
        k: {"type": f.type.name, "shape": list(f.shape)}
        for k, f in dataset_to_policy_features(features).items()
        if f.type is not FeatureType.ACTION
    }
    assert policy_input_features(features, keep_env_state=True) == theirs
    assert ENV_STATE not in policy_input_features(features, keep_env_state=False)
    assert policy_input_features(features, keep_env_state=False)[CAM]["shape"] == [3, 32, 48]


def test_pretrained_backbone_follows_offline_mode_and_the_torch_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert not pretrained_backbone_available()
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    assert pretrained_backbone_available()
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    (tmp_path / "hub" / "checkpoints" / RESNET18_FILE).write_bytes(b"")
    assert pretrained_backbone_available()


def test_no_camera_and_no_environment_state_prints_why_there_is_no_command(tmp_path: Path) -> None:
    raw = make_v3_dataset(tmp_path / "raw", lengths=LENGTHS, env_state=False)
    lines = _compile(raw, LENGTHS, tmp_path / "compiled")
    assert _printed(lines, "train with: ") == NO_POLICY
    assert compile_section(tmp_path / "compiled")["command"] == NO_POLICY  # type: ignore[index]


@pytest.mark.slow
def test_printed_state_act_trains_in_stock_lerobot_train(tmp_path: Path) -> None:
    raw = make_v3_dataset(tmp_path / "raw", lengths=LENGTHS)
    lines = _compile(raw, LENGTHS, tmp_path / "compiled")
    cmd = _printed(lines, "train with: ")
    assert (
        "--policy.push_to_hub=false" in cmd and "input_features" not in cmd
    )  # state ACT needs the env state
    assert not any(ln.startswith("or Diffusion Policy") or ln.startswith("evaluate with") for ln in lines)
    section = compile_section(tmp_path / "compiled")
    assert section is not None and section["command"] == cmd  # the report's "Train with:" line
    _train(cmd, _env(tmp_path))
    model = tmp_path / "train" / "compiled-act" / "checkpoints" / "last" / "pretrained_model"
    assert (model / "config.json").is_file()


@pytest.fixture(scope="module")
def compiled_video(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    tmp = tmp_path_factory.mktemp("video")
    raw = _video_dataset(tmp / "raw")
    out = tmp / "compiled"
    return out, _compile(raw, LENGTHS, out)


@pytest.mark.slow
def test_printed_image_act_and_diffusion_policy_train_without_the_environment_state(
    compiled_video: tuple[Path, list[str]], tmp_path: Path
) -> None:
    out, lines = compiled_video
    act, dp = _printed(lines, "train with: "), _printed(lines, "or Diffusion Policy: ")
    assert train_commands(out, None)["act"].split(" --output_dir")[0] in act
    for cmd in (act, dp):
        inputs = [a for a in shlex.split(cmd) if a.startswith("--policy.input_features=")]
        (flag,) = inputs
        assert set(json.loads(flag.split("=", 1)[1])) == {"observation.state", CAM}
    # offline, no ImageNet weights cached (an empty TORCH_HOME): ACT's backbone trains from scratch
    assert "--policy.pretrained_backbone_weights=null" in act and any("from scratch" in ln for ln in lines)
    assert "--policy.n_obs_steps=2" in dp and "--policy.type=diffusion" in dp
    env = _env(tmp_path)
    _train(act, env, f"--output_dir={tmp_path / 'act'}")
    _train(dp, env, f"--output_dir={tmp_path / 'dp'}")
    for name in ("act", "dp"):
        config = json.loads(
            (tmp_path / name / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text()
        )
        assert set(config["input_features"]) == {"observation.state", CAM}
    assert (
        json.loads(
            (tmp_path / "dp" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text()
        )["n_obs_steps"]
        == 2
    )


@pytest.mark.slow
def test_the_cards_command_trains_from_lerobot_home_with_the_pretrained_backbone(
    compiled_video: tuple[Path, list[str]], tmp_path: Path
) -> None:
    """The card's command as the hub page shows it: the pushed repo id, read from HF_LEROBOT_HOME (where
    a download puts it), with the default ImageNet backbone (here a cached file standing in for it)."""
    import torch
    import torchvision

    out, _ = compiled_video
    res = CliRunner().invoke(app, ["push", str(out), "--repo-id", "my-lab/video_espada", "--dry-run"])
    assert res.exit_code == 0, res.output
    (line,) = [ln for ln in res.stdout.splitlines() if "**Chunk horizon:**" in ln]
    cmd = line.split("train with `", 1)[1].split("`", 1)[0]
    assert cmd.startswith("lerobot-train --dataset.repo_id=my-lab/video_espada ")
    assert "--dataset.root" not in cmd and "pretrained_backbone_weights" not in cmd
    env = _env(tmp_path)
    shutil.copytree(out, Path(env["HF_LEROBOT_HOME"]) / "my-lab" / "video_espada")
    cache = Path(env["TORCH_HOME"]) / "hub" / "checkpoints"
    cache.mkdir(parents=True)
    torch.save(torchvision.models.resnet18().state_dict(), cache / RESNET18_FILE)
    _train(cmd, env, f"--output_dir={tmp_path / 'card'}")
    config = json.loads(
        (tmp_path / "card" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text()
    )
    assert config["pretrained_backbone_weights"] == "ResNet18_Weights.IMAGENET1K_V1"


def test_the_reports_train_line_is_filled_for_a_user_dataset(tmp_path: Path) -> None:
    """A run that compiled a user dataset (no sample, no propagate folder): "Train with:" is the printed command."""
    import html
    import time

    from flows.report import render_report

    raw = make_v3_dataset(tmp_path / "raw", lengths=LENGTHS)
    lines = _compile(raw, LENGTHS, tmp_path / "data" / "06_compile")
    now = time.time()
    record = {
        "run_id": "0123456789abcdef",
        "started": now - 5,
        "finished": now,
        "dataset": str(raw),
        "final": str(tmp_path / "data" / "06_compile"),
        "stages": [{"stage": "compile", "state": "Completed", "out_dir": str(tmp_path / "data" / "06_compile"),
                    "seconds": 1.0}],
    }  # fmt: skip
    (tmp_path / "record.json").write_text(json.dumps(record))
    page = render_report(tmp_path / "record.json", tmp_path / "reports" / "run.html").read_text()
    cmd = _printed(lines, "train with: ")
    assert f"Train with: <code>{html.escape(cmd)}</code>" in page
