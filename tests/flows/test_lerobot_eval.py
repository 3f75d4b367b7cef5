"""Stock ``lerobot-eval --env.type=aloha`` evaluates a policy trained on the compiled rendered sample with
the command ``espada stage compile`` printed: the sample's features are what lerobot's aloha env gives
(``observation.state`` 14, ``observation.images.top``), and the simulator-only environment state is not
a policy input; ``espada evaluate checkpoint`` agrees with it on the same seeds. The training command runs as printed plus ``--steps`` and ``--batch_size``; the
evaluation command as printed plus ``--eval.n_episodes=1 --env.episode_length=10`` (CPU time)."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flows.cli import app
from tests.flows.test_lerobot_commands import STEPS, _env, _printed


@pytest.mark.slow
def test_a_policy_trained_as_printed_evaluates_in_stock_lerobot_eval(tmp_path: Path) -> None:
    from lerobot.envs.configs import AlohaEnv

    sample, compiled = tmp_path / "sample", tmp_path / "compiled"
    res = CliRunner().invoke(
        app,
        ["sample", "aloha", "--out", str(sample), "--episodes", "2", "--render", "top",
         "--sample.image_height=48", "--sample.image_width=64"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    info = json.loads((sample / "meta" / "info.json").read_text())["features"]
    env = AlohaEnv(task="AlohaTransferCube-v0")
    assert info["observation.state"]["shape"] == list(env.features["agent_pos"].shape)
    assert env.features_map["pixels/top"] == "observation.images.top" and "observation.images.top" in info
    res = CliRunner().invoke(
        app,
        ["stage", "compile", "--dataset", str(sample), "--labels", str(sample / "sim" / "phases.parquet"),
         "--out", str(compiled)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    train, evaluate = _printed(lines, "train with: "), _printed(lines, "evaluate with: ")
    assert "observation.environment_state" not in train
    run_env = _env(tmp_path, MUJOCO_GL="egl")
    bin_dir = Path(sys.executable).parent
    proc = subprocess.run(
        [str(bin_dir / "lerobot-train"), *shlex.split(train)[1:], *STEPS],
        capture_output=True, text=True, timeout=900, env=run_env, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    args = shlex.split(evaluate)
    assert args[0] == "lerobot-eval" and "--env.type=aloha" in args
    proc = subprocess.run(
        # one episode, cut to 10 steps: a full 400-step one renders 480x640 at ~2.5 s a step on 2 CPU cores
        [str(bin_dir / "lerobot-eval"), *args[1:], "--eval.n_episodes=1", "--env.episode_length=10"],
        capture_output=True, text=True, timeout=900, env=run_env, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    out_dir = Path(next(a for a in args if a.startswith("--output_dir=")).split("=", 1)[1])
    result = json.loads((out_dir / "eval_info.json").read_text())
    overall = result["overall"]
    assert overall["n_episodes"] == 1 and 0.0 <= overall["pc_success"] <= 100.0
    # espada evaluate on the same checkpoint, on lerobot-eval's seeds (its default --seed 1000, +i per episode)
    ours_cmd = shlex.split(_printed(lines, "or with espada, on the same seeds: "))
    policy_path = next(a for a in args if a.startswith("--policy.path=")).split("=", 1)[1]
    assert ours_cmd[:4] == ["espada", "evaluate", "checkpoint", policy_path]
    res = CliRunner().invoke(app, [*ours_cmd[1:], "--episodes", "1", "--max-steps", "10", "--json"])
    assert res.exit_code == 0, res.output
    ours = json.loads(res.stdout)
    metrics = result["per_task"][0]["metrics"]
    assert [e["success"] for e in ours["episodes"]] == metrics["successes"]
    assert [float(e["max_reward"]) for e in ours["episodes"]] == [float(v) for v in metrics["max_rewards"]]
    assert ours["pc_success"] == overall["pc_success"]
