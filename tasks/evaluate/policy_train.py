"""Training lerobot policies on a (raw or compiled) LeRobot dataset, in memory, for ``evaluate policy``.

    data = load_training_data(Path("data/compiled"), cameras=())
    trained = train_policy(data, spec, EvaluateParams(), log_every=100)
    action = trained.act(obs)          # one un-normalised action, at the dataset's control rate

The policies are lerobot's own (``ACTPolicy``, ``DiffusionPolicy``); the loop is ours so that a whole
data set sits in memory as numpy arrays (a 50-episode state-only sample is about 2 MB) instead of going
through ``LeRobotDataset``'s per-item decoding, which dominates a small policy's step on two cores.

The loop is as fast as two shared CPU cores allow (``benchmarks/policy_cost.py`` measures each change):
dropout masks come from 16-bit slices of 64-bit random words (:func:`fast_dropout`; torch's CPU
``bernoulli_`` draws one 32-bit number per element and was a third of an ACT step), AdamW is the fused
kernel, and ``precision="bf16"`` runs the forward pass under bf16 autocast (AMX on recent Xeons; the
weights, gradients and optimizer stay float32). A step costs in proportion to the chunk horizon: ACT's
CVAE encoder runs 4 layers over ``K + 2`` tokens and its decoder over ``K`` queries, which is why the
``original`` policy (``K = 50``) trains about 2.3x slower per step than one with ``K' = 21``.

Normalisation is done here, not by lerobot's processor pipeline: ACT inputs and actions are z-scored with
the training set's mean and standard deviation (lerobot's ``MEAN_STD`` for ACT); Diffusion Policy's state
and action are scaled to ``[-1, 1]`` by min/max (its ``MIN_MAX``, which its sample clipping assumes), its
images z-scored per channel. The same statistics un-normalise the predicted actions at rollout time.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections import deque
from collections.abc import Iterator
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
Precision = Literal["fp32", "bf16"]
PHASES = ("sample", "forward", "backward", "optimizer")
"""Where a training step's time goes (:attr:`TrainedPolicy.timing`)."""


# -- fast dropout -----------------------------------------------------------------------------------
_DROPOUT_RESOLUTION = 1 << 16


def dropout_keep_mask(shape: torch.Size | tuple[int, ...], p: float, device: Any = "cpu") -> Tensor:
    """Boolean keep mask, each element kept with probability ``1 - t / 65536``, ``t = round(p * 65536)``.

    Each 64-bit word from torch's generator (seeded by ``torch.manual_seed``) gives four independent
    16-bit uniforms: a quarter of the generator calls ``bernoulli_`` makes, which is what made dropout a
    third of a CPU training step. ``p`` is resolved to 1/65536 (0.1 -> 0.100006).
    """
    n = 1
    for d in shape:
        n *= int(d)
    words = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_(-(2**63), 2**63 - 1)
    u = words.view(torch.int16)[:n].view(tuple(shape))
    threshold = round(p * _DROPOUT_RESOLUTION)
    return u >= threshold - _DROPOUT_RESOLUTION // 2


def fast_dropout(input: Tensor, p: float = 0.5, training: bool = True, inplace: bool = False) -> Tensor:
    """``torch.nn.functional.dropout`` with :func:`dropout_keep_mask`: same expectation, same gradient."""
    if p < 0.0 or p > 1.0:
        raise ValueError(f"dropout probability has to be between 0 and 1, but got {p}")
    if not training or p == 0.0:
        return input
    threshold = round(p * _DROPOUT_RESOLUTION)
    if threshold >= _DROPOUT_RESOLUTION:
        return input.mul_(0.0) if inplace else input * 0.0
    scale = _DROPOUT_RESOLUTION / (_DROPOUT_RESOLUTION - threshold)
    mask = dropout_keep_mask(input.shape, p, input.device).to(input.dtype).mul_(scale)
    return input.mul_(mask) if inplace else input * mask


@contextlib.contextmanager
def fast_dropout_patch(enabled: bool = True) -> Iterator[None]:
    """Route ``torch.nn.functional.dropout`` (``nn.Dropout`` and ``nn.MultiheadAttention``'s attention
    dropout both call it) through :func:`fast_dropout` while training on the CPU; restored on exit."""
    import torch.nn.functional as F

    if not enabled:
        yield
        return
    original = F.dropout
    F.dropout = fast_dropout
    try:
        yield
    finally:
        F.dropout = original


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
    timing: dict[str, float] = field(default_factory=dict)
    """Mean seconds per step in each of :data:`PHASES` (empty for a policy loaded from disk)."""

    _queue: deque[np.ndarray] = field(default_factory=deque, init=False, repr=False)

    def reset(self) -> None:
        self.policy.reset()
        self._queue.clear()

    def _batch(self, obs: dict[str, np.ndarray]) -> dict[str, Tensor]:
        batch = {STATE: torch.from_numpy(self.norm(STATE, obs["state"].astype(np.float32)))[None]}
        if self.spec.image:
            batch[TOP] = torch.from_numpy(self.norm(TOP, obs["top"]))[None]
        else:
            batch[ENV_STATE] = torch.from_numpy(self.norm(ENV_STATE, obs["env_state"].astype(np.float32)))[
                None
            ]
        return {k: v.to(DEVICE) for k, v in batch.items()}

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """One action for an observation ``{state, env_state[, top]}`` (un-normalised, float64).

        ACT without temporal ensembling predicts a chunk and executes its first ``n_action_steps``, as
        lerobot's ``select_action`` does; the chunk is un-normalised once and queued here, so the steps
        in between cost nothing (``select_action`` re-runs ``eval()`` and the observation's
        normalisation on every step). Other policies go through ``select_action``.
        """
        cfg = self.policy.config
        if self.spec.kind == "act" and cfg.temporal_ensemble_coeff is None:
            if not self._queue:
                chunk = self.policy.predict_action_chunk(self._batch(obs))[0, : cfg.n_action_steps]
                self._queue.extend(self.norm.unnormalize_action(chunk.cpu().numpy()).astype(np.float64))
            return self._queue.popleft()
        a = self.policy.select_action(self._batch(obs))[0].cpu().numpy()
        return self.norm.unnormalize_action(a).astype(np.float64)


class Trainer:
    """AdamW training of one policy, run in blocks of steps (:func:`train_policy` runs one block).

    ``precision="bf16"`` autocasts the forward pass to bfloat16; ``fast=False`` restores torch's own
    dropout and the per-parameter AdamW (the reference ``benchmarks/policy_cost.py`` compares against,
    alternating short blocks of each variant so they share the machine's load).
    """

    def __init__(
        self,
        data: TrainingData,
        spec: PolicySpec,
        params: EvaluateParams,
        precision: Precision = "fp32",
        fast: bool = True,
        seed: int | None = None,
        name: str = "",
    ) -> None:
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision {precision!r}: expected fp32 or bf16")
        seed = params.seed if seed is None else seed
        self.spec, self.params, self.precision, self.fast, self.name = spec, params, precision, fast, name
        torch.manual_seed(seed)
        self.policy = build_policy(data, spec, params).to(DEVICE)
        self.norm = Normalizer.fit(data, "mean_std" if spec.kind == "act" else "min_max")
        n_obs = self.policy.config.n_obs_steps if spec.kind == "diffusion" else None
        self.sampler = BatchSampler(data, self.norm, spec.chunk_size, n_obs, spec.image, seed)
        fused = True if fast else None  # fused AdamW (one kernel over all parameters) or torch's default
        cfg = self.policy.config
        if spec.kind == "act":
            self.opt = torch.optim.AdamW(
                self.policy.get_optim_params(),
                lr=params.lr,
                weight_decay=cfg.optimizer_weight_decay,
                fused=fused,
            )
        else:
            self.opt = torch.optim.AdamW(
                self.policy.parameters(),
                lr=params.lr,
                betas=cfg.optimizer_betas,
                weight_decay=cfg.optimizer_weight_decay,
                fused=fused,
            )
        self.cuda = DEVICE == "cuda"
        # On the GPU, timing a phase needs a synchronisation: do it on one step in 20 only.
        self.time_every = 20 if self.cuda else 1
        self.spent = dict.fromkeys(PHASES, 0.0)
        self.timed = 0
        self.losses: list[float] = []
        self.seconds = 0.0

    def _mark(self) -> float:
        if self.cuda:
            torch.cuda.synchronize()
        return time.perf_counter()

    def run(self, steps: int, log_every: int = 0, total: int | None = None) -> Trainer:
        """``steps`` more training steps."""
        policy, opt, params = self.policy, self.opt, self.params
        policy.train()
        t0 = time.perf_counter()
        with fast_dropout_patch(self.fast and not self.cuda):
            for _ in range(steps):
                step = len(self.losses)
                timing = step % self.time_every == 0
                ta = self._mark() if timing else 0.0
                batch = {
                    k: v.to(DEVICE, non_blocking=True) for k, v in self.sampler(params.batch_size).items()
                }
                tb = self._mark() if timing else 0.0
                with torch.autocast(DEVICE, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
                    loss, _ = policy.forward(batch)
                tc = self._mark() if timing else 0.0
                opt.zero_grad(set_to_none=True)
                loss.backward()
                td = self._mark() if timing else 0.0
                torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0, foreach=True if self.fast else None)
                opt.step()
                self.losses.append(float(loss.item()))
                if timing:
                    te = time.perf_counter()
                    for k, v in zip(PHASES, (tb - ta, tc - tb, td - tc, te - td), strict=True):
                        self.spent[k] += v
                    self.timed += 1
                if log_every and (step + 1) % log_every == 0:
                    el = self.seconds + time.perf_counter() - t0
                    log.info(
                        "train %s: step %d/%d loss %.4f (%.3f s/step)",
                        self.name,
                        step + 1,
                        total or steps,
                        float(np.mean(self.losses[-log_every:])),
                        el / (step + 1),
                    )
        self.seconds += time.perf_counter() - t0
        policy.eval()
        return self

    def finish(self) -> TrainedPolicy:
        timing = {k: v / self.timed for k, v in self.spent.items()} if self.timed else {}
        return TrainedPolicy(
            self.policy, self.norm, self.spec, self.losses, self.seconds, len(self.losses), timing
        )


def train_policy(
    data: TrainingData,
    spec: PolicySpec,
    params: EvaluateParams,
    steps: int | None = None,
    log_every: int = 200,
    name: str = "",
    precision: Precision = "fp32",
    fast: bool = True,
    seed: int | None = None,
) -> TrainedPolicy:
    """Train ``spec`` on ``data`` for ``steps`` (default ``params.steps``) AdamW steps from ``seed``
    (default ``params.seed``); see :class:`Trainer` for ``precision`` and ``fast``."""
    steps = params.steps if steps is None else steps
    trainer = Trainer(data, spec, params, precision, fast, seed, name)
    return trainer.run(steps, log_every, steps).finish()
