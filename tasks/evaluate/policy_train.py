"""Training lerobot policies on a (raw or compiled) LeRobot dataset, in memory, for ``evaluate policy``.

    data = load_training_data(Path("data/compiled"), cameras=())
    trained = train_policy(data, spec, EvaluateParams(), log_every=100)
    action = trained.act(obs)          # one un-normalised action, at the dataset's control rate

The policies are lerobot's own (``ACTPolicy``, ``DiffusionPolicy``); the loop is ours so that a whole
data set sits in memory as numpy arrays (a 50-episode state-only sample is about 2 MB) instead of going
through ``LeRobotDataset``'s per-item decoding, which dominates a small policy's step on two cores.

Normalisation is done here, not by lerobot's processor pipeline: ACT inputs and actions are z-scored with
the training set's mean and standard deviation (lerobot's ``MEAN_STD`` for ACT); Diffusion Policy's state
and action are scaled to ``[-1, 1]`` by min/max (its ``MIN_MAX``, which its sample clipping assumes), its
images z-scored per channel. The same statistics un-normalise the predicted actions at rollout time.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from tasks.dataset.reader import DatasetReader
from tasks.params import EvaluateParams

log = logging.getLogger(__name__)

STATE, ENV_STATE, ACTION = "observation.state", "observation.environment_state", "action"
TOP = "observation.images.top"
PolicyKind = Literal["act", "diffusion"]
DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
"""Where policies train and run: the GPU when there is one (the ``gpu`` profile's setting), else the CPU."""


@dataclass
class TrainingData:
    """Episodes of one data set as arrays: state (T, 14), env state (T, E), action (T, 14), images."""

    root: Path
    fps: float
    state: list[np.ndarray]
    env_state: list[np.ndarray]
    action: list[np.ndarray]
    images: list[np.ndarray] = field(default_factory=list)
    """Per episode (T, H, W, 3) uint8 top-camera frames (``gpu`` profile only)."""

    @property
    def frames(self) -> int:
        return sum(len(a) for a in self.action)


def load_training_data(
    root: Path, cameras: tuple[str, ...] = (), image_size: tuple[int, int] | None = None
) -> TrainingData:
    """Read every episode of a LeRobot data set (v2.1 or v3.0) into memory."""
    reader = DatasetReader(Path(root))
    if ENV_STATE not in reader.info.features:
        raise ValueError(f"{root}: feature {ENV_STATE!r} is missing; the state policy needs object poses")
    data = TrainingData(Path(root), float(reader.info.fps), [], [], [])
    for ep in reader.iter_episodes():
        if ep.env_state is None:
            raise ValueError(f"{root}: episode {ep.index} has no {ENV_STATE!r} column")
        data.state.append(ep.state.astype(np.float32))
        data.env_state.append(ep.env_state.astype(np.float32))
        data.action.append(ep.action.astype(np.float32))
        for cam in cameras:
            from tasks.video import decode_episode_frames

            frames = decode_episode_frames(reader.video(ep.index, cam), data.fps, len(ep))
            data.images.append(resize_frames(frames, image_size) if image_size else frames)
    return data


def resize_frames(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, h, w, 3) uint8 by area interpolation (no-op when already that size)."""
    if frames.shape[1:3] == tuple(size):
        return frames
    t = torch.from_numpy(frames).permute(0, 3, 1, 2).float()
    out = torch.nn.functional.interpolate(t, size=size, mode="area")
    return out.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()


# -- normalisation --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Normalizer:
    """Per-feature affine maps ``(x - shift) / scale``; ``unnormalize_action`` inverts the action's."""

    shift: dict[str, np.ndarray]
    scale: dict[str, np.ndarray]

    @classmethod
    def fit(cls, data: TrainingData, mode: Literal["mean_std", "min_max"]) -> Normalizer:
        shift, scale = {}, {}
        for key, arrays in ((STATE, data.state), (ENV_STATE, data.env_state), (ACTION, data.action)):
            x = np.concatenate(arrays).astype(np.float64)
            if mode == "mean_std":
                shift[key], scale[key] = x.mean(0), np.maximum(x.std(0), 1e-2)
            else:  # to [-1, 1]
                lo, hi = x.min(0), x.max(0)
                shift[key], scale[key] = (hi + lo) / 2, np.maximum((hi - lo) / 2, 1e-2)
        if data.images:
            px = np.concatenate([im[:: max(1, len(im) // 20)] for im in data.images]).astype(np.float64) / 255
            shift[TOP] = px.mean((0, 1, 2)).reshape(3, 1, 1)
            scale[TOP] = np.maximum(px.std((0, 1, 2)), 1e-2).reshape(3, 1, 1)
        return cls(
            {k: v.astype(np.float32) for k, v in shift.items()},
            {k: v.astype(np.float32) for k, v in scale.items()},
        )

    def __call__(self, key: str, x: np.ndarray) -> np.ndarray:
        if key == TOP:  # (..., H, W, 3) uint8 -> (..., 3, H, W) float
            x = np.moveaxis(x.astype(np.float32) / 255.0, -1, -3)
        return (x - self.shift[key]) / self.scale[key]

    def unnormalize_action(self, a: np.ndarray) -> np.ndarray:
        return a * self.scale[ACTION] + self.shift[ACTION]


# -- policies -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PolicySpec:
    """What to train for one condition: the policy, its chunk horizon and how many steps it executes."""

    kind: PolicyKind
    chunk_size: int
    n_action_steps: int
    image: bool = False


def _features(data: TrainingData, image: bool, image_size: tuple[int, int] | None) -> tuple[dict, dict]:
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {
        STATE: PolicyFeature(type=FeatureType.STATE, shape=(data.state[0].shape[1],)),
    }
    if image:
        h, w = data.images[0].shape[1:3] if data.images else image_size or (240, 320)
        inputs[TOP] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w))
    else:
        inputs[ENV_STATE] = PolicyFeature(type=FeatureType.ENV, shape=(data.env_state[0].shape[1],))
    outputs = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(data.action[0].shape[1],))}
    return inputs, outputs


def build_policy(data: TrainingData, spec: PolicySpec, params: EvaluateParams) -> Any:
    """lerobot ``ACTPolicy`` or ``DiffusionPolicy`` with the profile's sizes (see ``EvaluateParams``)."""
    inputs, outputs = _features(data, spec.image, params.image_size)
    weights = "ResNet18_Weights.IMAGENET1K_V1" if params.pretrained_backbone else None
    if spec.kind == "act":
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy

        cfg = ACTConfig(
            input_features=inputs,
            output_features=outputs,
            device=DEVICE,
            chunk_size=spec.chunk_size,
            n_action_steps=spec.n_action_steps,
            dim_model=params.dim_model,
            n_heads=params.n_heads,
            dim_feedforward=params.dim_feedforward,
            n_encoder_layers=params.n_encoder_layers,
            n_decoder_layers=params.n_decoder_layers,
            pretrained_backbone_weights=weights if spec.image else None,
            optimizer_lr=params.lr,
        )
        return ACTPolicy(cfg)
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    cfg = DiffusionConfig(
        input_features=inputs,
        output_features=outputs,
        device=DEVICE,
        horizon=spec.chunk_size,
        n_action_steps=spec.n_action_steps,
        pretrained_backbone_weights=weights,
        use_group_norm=weights is None,
        crop_shape=None,
        optimizer_lr=params.lr,
        down_dims=(params.dim_model, 2 * params.dim_model, 4 * params.dim_model),
    )
    return DiffusionPolicy(cfg)


class BatchSampler:
    """Random training batches: an observation at frame ``t`` and the action chunk ``a_t .. a_{t+H-1}``.

    Steps past an episode's end repeat its last action and are marked ``action_is_pad`` (lerobot's own
    convention for chunk targets). Diffusion Policy also gets ``n_obs_steps`` observations ending at
    ``t`` (clamped at the episode start, as lerobot's ``delta_timestamps`` padding does).
    """

    def __init__(
        self,
        data: TrainingData,
        norm: Normalizer,
        horizon: int,
        n_obs_steps: int | None,
        image: bool,
        seed: int,
    ) -> None:
        self.data, self.norm, self.horizon, self.n_obs, self.image = data, norm, horizon, n_obs_steps, image
        lengths = np.array([len(a) for a in data.action])
        self.episode = np.repeat(np.arange(lengths.size), lengths)
        self.frame = np.concatenate([np.arange(n) for n in lengths])
        self.rng = np.random.default_rng(seed)
        self.cache = {
            STATE: [norm(STATE, s) for s in data.state],
            ENV_STATE: [norm(ENV_STATE, e) for e in data.env_state],
            ACTION: [norm(ACTION, a) for a in data.action],
        }

    def __call__(self, batch_size: int) -> dict[str, Tensor]:
        pick = self.rng.integers(0, self.frame.size, batch_size)
        eps, ts = self.episode[pick], self.frame[pick]
        out: dict[str, list[np.ndarray]] = {STATE: [], ENV_STATE: [], ACTION: [], "action_is_pad": []}
        if self.image:
            out[TOP] = []
        for e, t in zip(eps, ts, strict=True):
            a = self.cache[ACTION][e]
            idx = t + np.arange(self.horizon)
            out[ACTION].append(a[np.minimum(idx, len(a) - 1)])
            out["action_is_pad"].append(idx >= len(a))
            obs_idx = np.array([t]) if self.n_obs is None else np.maximum(t - np.arange(self.n_obs)[::-1], 0)
            for key in (STATE, ENV_STATE):
                x = self.cache[key][e][obs_idx]
                out[key].append(x[0] if self.n_obs is None else x)
            if self.image:
                im = self.norm(TOP, self.data.images[e][obs_idx])
                out[TOP].append(im[0] if self.n_obs is None else im)
        return {k: torch.from_numpy(np.stack(v)) for k, v in out.items()}


@dataclass
class TrainedPolicy:
    """A trained policy with its normaliser; ``act`` runs it step by step in an environment."""

    policy: Any
    norm: Normalizer
    spec: PolicySpec
    losses: list[float]
    seconds: float
    steps: int

    def reset(self) -> None:
        self.policy.reset()

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """One action for an observation ``{state, env_state[, top]}`` (un-normalised, float64)."""
        batch = {STATE: torch.from_numpy(self.norm(STATE, obs["state"].astype(np.float32)))[None]}
        if self.spec.image:
            batch[TOP] = torch.from_numpy(self.norm(TOP, obs["top"]))[None]
        else:
            batch[ENV_STATE] = torch.from_numpy(self.norm(ENV_STATE, obs["env_state"].astype(np.float32)))[
                None
            ]
        batch = {k: v.to(DEVICE) for k, v in batch.items()}
        a = self.policy.select_action(batch)[0].cpu().numpy()
        return self.norm.unnormalize_action(a).astype(np.float64)


def train_policy(
    data: TrainingData,
    spec: PolicySpec,
    params: EvaluateParams,
    steps: int | None = None,
    log_every: int = 200,
    name: str = "",
) -> TrainedPolicy:
    """Train ``spec`` on ``data`` for ``steps`` (default ``params.steps``) AdamW steps from ``params.seed``."""
    steps = params.steps if steps is None else steps
    torch.manual_seed(params.seed)
    policy = build_policy(data, spec, params).to(DEVICE)
    norm = Normalizer.fit(data, "mean_std" if spec.kind == "act" else "min_max")
    n_obs = policy.config.n_obs_steps if spec.kind == "diffusion" else None
    sampler = BatchSampler(data, norm, spec.chunk_size, n_obs, spec.image, params.seed)
    if spec.kind == "act":
        opt = torch.optim.AdamW(
            policy.get_optim_params(), lr=params.lr, weight_decay=policy.config.optimizer_weight_decay
        )
    else:
        opt = torch.optim.AdamW(
            policy.parameters(),
            lr=params.lr,
            betas=policy.config.optimizer_betas,
            weight_decay=policy.config.optimizer_weight_decay,
        )
    policy.train()
    losses: list[float] = []
    t0 = time.perf_counter()
    for step in range(steps):
        batch = {k: v.to(DEVICE, non_blocking=True) for k, v in sampler(params.batch_size).items()}
        loss, _ = policy.forward(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        opt.step()
        losses.append(float(loss.item()))
        if log_every and (step + 1) % log_every == 0:
            el = time.perf_counter() - t0
            log.info(
                "train %s: step %d/%d loss %.4f (%.3f s/step)",
                name,
                step + 1,
                steps,
                float(np.mean(losses[-log_every:])),
                el / (step + 1),
            )
    policy.eval()
    return TrainedPolicy(policy, norm, spec, losses, time.perf_counter() - t0, steps)
