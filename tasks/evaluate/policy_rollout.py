"""Rollouts of a trained policy in gym-aloha's joint-space environments, with fixed seeds.

    env = make_env("transfer_cube", max_steps=400)
    result = rollout(env, trained.act, trained.reset, seed=100_000)

The environment is gym-aloha's own (``gym.make("gym_aloha/AlohaTransferCube-v0" | "AlohaInsertion-v0")``,
``obs_type="pixels_agent_pos"``: ``agent_pos`` is the 14 joint positions the demonstrations record as
``observation.state``). Two changes, both on the instance and both because of how gym-aloha 0.1.5 is built:

* its observation has no environment state (``obs_type="state"`` raises ``NotImplementedError``), so the
  state-only policy reads the object poses from the physics state, ``task.get_env_state(physics)``
  (``qpos[16:]``), exactly what the sample stage records as ``observation.environment_state``;
* its task renders three 480x640 cameras on every step (about 4 steps/s here); the state profile renders
  nothing, the image profile renders only ``top`` at the policy's image size.

Success is gym-aloha's: the episode terminates the first time the reward reaches its maximum (4: cube
held by the left gripper and off the table; peg touching the pin). The episode length is the number of
control steps (at the dataset's 50 Hz) until then; a rollout that does not succeed within ``max_steps``
is a failure. ``reset(seed)`` samples the object pose with gym-aloha's own sampler from that seed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

ENV_IDS = {"transfer_cube": "gym_aloha/AlohaTransferCube-v0", "insertion": "gym_aloha/AlohaInsertion-v0"}
MAX_REWARD = 4


@dataclass(frozen=True)
class RolloutResult:
    seed: int
    success: bool
    length: int
    """Steps until success, or the steps run (``max_steps``) when it failed."""
    max_reward: int
    seconds: float
    policy_seconds: float = 0.0
    """Of ``seconds``, the time inside ``act`` (policy inference, normalisation); the rest is the
    environment (MuJoCo physics at 10 substeps per control step, reward, observation)."""


def make_env(task: str, max_steps: int, image_size: tuple[int, int] | None = None) -> Any:
    """gym-aloha joint-space env returning ``{state, env_state[, top]}`` observations (see module doc)."""
    import gym_aloha  # noqa: F401  (registers the environments)
    import gymnasium as gym

    if task not in ENV_IDS:
        raise ValueError(f"task {task!r}: expected one of {sorted(ENV_IDS)}")
    h, w = image_size or (480, 640)
    env = gym.make(
        ENV_IDS[task],
        obs_type="pixels_agent_pos",
        max_episode_steps=max_steps,
        observation_height=h,
        observation_width=w,
        disable_env_checker=True,
    )
    inner: Any = env.unwrapped
    dm_task = inner._env.task

    def get_observation(physics: Any) -> dict[str, Any]:
        obs: dict[str, Any] = {"qpos": dm_task.get_qpos(physics), "env_state": dm_task.get_env_state(physics)}
        if image_size is not None:
            obs["images"] = {"top": physics.render(height=h, width=w, camera_id="top")}
        return obs

    def format_obs(raw: dict[str, Any]) -> dict[str, Any]:
        out = {
            "state": np.asarray(raw["qpos"], np.float64),
            "env_state": np.asarray(raw["env_state"], np.float64),
        }
        if image_size is not None:
            out["top"] = raw["images"]["top"].copy()
        return out

    dm_task.get_observation = get_observation
    inner._format_raw_obs = format_obs
    return env


def rollout(
    env: Any, act: Callable[[dict[str, np.ndarray]], np.ndarray], reset: Callable[[], None], seed: int
) -> RolloutResult:
    """Run one episode from ``env.reset(seed=seed)`` until success or the env's step limit."""
    t0 = time.perf_counter()
    reset()
    obs, _ = env.reset(seed=seed)
    steps, best, in_policy = 0, 0, 0.0
    while True:
        ta = time.perf_counter()
        action = act(obs)
        in_policy += time.perf_counter() - ta
        obs, reward, terminated, truncated, _ = env.step(action)
        steps += 1
        best = max(best, int(reward))
        if terminated or truncated:
            break
    success = bool(terminated and best >= MAX_REWARD)
    return RolloutResult(seed, success, steps, best, time.perf_counter() - t0, in_policy)
