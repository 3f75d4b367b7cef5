"""A policy checkpoint that stock ``lerobot-train`` wrote, rolled out in espada's gym-aloha environment.

    results = evaluate_checkpoint(Path("train/06_compile-act/checkpoints/last/pretrained_model"),
                                  "transfer_cube", seeds=[1000, 1001], max_steps=400)

The policy, its pre- and post-processors and the observation conversion are lerobot's own
(``get_policy_class(...).from_pretrained``, ``make_pre_post_processors``, ``preprocess_observation``), fed
what ``lerobot-eval --env.type=aloha`` feeds it (``agent_pos`` and the 480x640 ``top`` camera). Seeds
follow ``lerobot-eval``: episode ``i`` resets with ``--seed`` + ``i`` (its default seed is 1000). Success
is espada's rollout rule (:mod:`tasks.evaluate.policy_rollout`: reward 4 reached), which is gym-aloha's
``is_success``, the flag ``lerobot-eval`` counts. So both tools must report the same success on the same
seeds, and a test checks that they do.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Any

import numpy as np

from tasks.errors import InputError, MissingInputError
from tasks.evaluate.policy_rollout import ENV_IDS, RolloutResult, make_env, rollout

LEROBOT_EVAL_SEED = 1000
"""``lerobot-eval``'s default ``--seed``: its episode ``i`` resets the env with this + ``i``."""


def load_checkpoint(path: Path) -> tuple[Any, Any, Any]:
    """``(policy, preprocessor, postprocessor)`` of a ``pretrained_model`` folder, on the CPU."""
    path = Path(path)
    if not (path / "config.json").is_file():
        raise MissingInputError(
            f"{path}: no config.json; give a lerobot-train checkpoint folder "
            "(OUTPUT_DIR/checkpoints/last/pretrained_model)"
        )
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(str(path))
    cfg.device = "cpu"
    cfg.pretrained_path = str(path)
    # lerobot prints "Loading weights from local directory" on stdout: keep stdout for --json output
    with contextlib.redirect_stdout(sys.stderr):
        policy = get_policy_class(cfg.type).from_pretrained(str(path), config=cfg)
    policy.eval()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": "cpu"}}
    )
    return policy, pre, post


def evaluate_checkpoint(path: Path, task: str, seeds: list[int], max_steps: int) -> list[RolloutResult]:
    """Roll the checkpoint at ``path`` out once per seed in gym-aloha's ``task``."""
    if task not in ENV_IDS:
        raise InputError(f"--task {task!r}: expected one of {sorted(ENV_IDS)}")
    import torch
    from lerobot.envs.utils import preprocess_observation

    policy, pre, post = load_checkpoint(path)
    env = make_env(task, max_steps, image_size=(480, 640))

    def act(obs: dict[str, np.ndarray]) -> np.ndarray:
        raw = {"pixels": {"top": obs["top"][None]}, "agent_pos": obs["state"][None].astype(np.float32)}
        batch = pre(preprocess_observation(raw))
        with torch.inference_mode():
            action = post(policy.select_action(batch))
        return np.asarray(action.to("cpu").numpy()[0], dtype=np.float64)

    try:
        return [rollout(env, act, policy.reset, seed=s) for s in seeds]
    finally:
        env.close()
