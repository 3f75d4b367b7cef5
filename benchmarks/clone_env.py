"""What the clone benchmarks (``noop_run.py``, ``teammate.py``) share: the environment a project clone
runs ``espada`` in, and a timed subprocess.

A clone's own ``flows/`` and ``tasks/`` come first on ``PYTHONPATH`` (ahead of the editable install),
its Prefect home is its own, and no ``PREFECT_API_*`` of the caller leaks in, so each version runs as a
user's fresh checkout would.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent


def env_for(project: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_API")}
    return env | {
        "PYTHONPATH": str(project),  # this version's flows/ and tasks/ ahead of the editable install
        "PREFECT_HOME": str(project / ".prefect"),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "DVC_NO_ANALYTICS": "1",
        "HF_HUB_OFFLINE": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
    }


def timed(cmd: list[str], cwd: Path, project: Path | None = None) -> tuple[float, str]:
    """Wall seconds of ``cmd`` run in ``cwd`` with ``project``'s environment (default ``cwd``), and its
    stdout; a non-zero exit raises with the end of its stderr."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, env=env_for(project or cwd), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} in {cwd} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return wall, proc.stdout
