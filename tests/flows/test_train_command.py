"""The printed ``lerobot-train`` command: the video backend decided the way torchcodec decides it."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from flows.stage_cli import train_command
from flows.video_backend import video_backend_here


@pytest.mark.slow
def test_video_backend_agrees_with_importing_torchcodec() -> None:
    """Without importing torch, the same answer as torchcodec's own loader on this machine."""
    loads = (
        subprocess.run(
            [sys.executable, "-c", "import torchcodec.decoders"], capture_output=True, timeout=300
        ).returncode
        == 0
    )
    assert video_backend_here() == (None if loads else "pyav")
    probe = subprocess.run(
        [sys.executable, "-c", "import sys; from flows.video_backend import video_backend_here as v; v(); "
         "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'torchcodec')))"],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    assert probe.stdout.strip() == "[]"


def test_train_command_is_shell_quoted_and_names_the_backend(tmp_path: Path) -> None:
    out = tmp_path / "a folder with spaces"
    cmd = train_command(out, ["--policy.type=act", "--dataset.repo_id=me/x y"], "pyav")
    args = shlex.split(cmd)
    assert args[0] == "lerobot-train" and args[1] == f"--dataset.root={out.resolve()}"
    assert args[-2:] == ["--dataset.repo_id=me/x y", "--dataset.video_backend=pyav"]
    assert "--dataset.video_backend" not in train_command(out, [], None)
