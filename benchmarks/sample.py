"""Time the simulated sample generator against gym-aloha's own environment loop.

    .venv/bin/python benchmarks/sample.py [--episodes 50] [--render-episodes 2]

- ours: `generate_aloha` for N transfer-cube episodes without rendering (scripted end-effector rollout
  + joint-space replay + LeRobot v3.0 write), and a few episodes with `--render top`;
- reference: gym-aloha's `AlohaTransferCube-v0` gym environment, which renders the top camera at
  every step (its only observation types are pixel based), stepped with a constant action; its
  per-step cost is measured on a few hundred steps and extrapolated to the same number of frames.
Prints seconds, frames/s and the ratio, measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def time_generator(episodes: int, render: str) -> float:
    from tasks.contract import run_stage
    from tasks.params import Params, SampleParams

    tmp = Path(tempfile.mkdtemp(prefix="espada-bench-sample-"))
    try:
        t = time.perf_counter()
        sp = SampleParams(episodes=episodes, seed=0, jitter=0.3, render=render)  # type: ignore[arg-type]
        run_stage("sample", {}, Params(sample=sp), tmp / "ds")
        return time.perf_counter() - t
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def time_gym_step(steps: int) -> float:
    import gym_aloha  # noqa: F401  (registers the environments)
    import gymnasium as gym
    import numpy as np

    env = gym.make("gym_aloha/AlohaTransferCube-v0")
    env.reset(seed=0)
    action = np.zeros(14)
    t = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    dt = (time.perf_counter() - t) / steps
    env.close()
    return dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--render-episodes", type=int, default=2)
    ap.add_argument("--gym-steps", type=int, default=200)
    args = ap.parse_args()
    frames = args.episodes * 400
    ours = time_generator(args.episodes, "none")
    ours_r = time_generator(args.render_episodes, "top") if args.render_episodes else None
    per_step = time_gym_step(args.gym_steps)
    ref = per_step * frames
    print(
        f"\nsimulated transfer-cube demonstrations, 400 frames each (load average {os.getloadavg()[0]:.1f})"
    )
    print(f"{'what':<60} {'seconds':>9} {'frames/s':>9}")
    print(
        f"{'espada sample aloha, ' + str(args.episodes) + ' episodes, no render':<60} {ours:9.1f} {frames / ours:9.0f}"
    )
    if ours_r is not None:
        fr = args.render_episodes * 400
        print(
            f"{'espada sample aloha, ' + str(args.render_episodes) + ' episodes, --render top':<60} {ours_r:9.1f} {fr / ours_r:9.0f}"
        )
    print(f"{'gym-aloha env loop (renders every step), extrapolated':<60} {ref:9.1f} {1 / per_step:9.0f}")
    print(
        f"state-only generation is {ref / ours:.1f}x faster than stepping gym-aloha's environment for the same frames"
    )


if __name__ == "__main__":
    main()
