"""``evaluate``: the policy trained and rolled out per condition (not a pipeline stage)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from tasks.params.base import _Section


class EvaluateParams(_Section):
    """``espada evaluate policy``: train one policy per condition and roll it out in gym-aloha."""

    profile: Literal["cpu", "gpu"] = "cpu"
    """``cpu``: reduced-width ACT on state (joints + object poses); ``gpu``: the paper's image ACT and DP."""
    rollouts: int = Field(50, ge=1)
    steps: int = Field(3000, ge=1)
    """Training steps per condition (the same for every condition)."""
    batch_size: int = Field(32, ge=1)
    lr: float = Field(1e-4, gt=0.0)
    chunk_size: int = Field(50, ge=2)
    """Original chunk horizon K of the evaluated policy (accelerated conditions use K' from it)."""
    dim_model: int = Field(128, ge=8)
    n_encoder_layers: int = Field(2, ge=1)
    n_decoder_layers: int = Field(1, ge=1)
    dim_feedforward: int = Field(512, ge=8)
    n_heads: int = Field(8, ge=1)
    max_steps: int = Field(400, ge=1)
    """Rollout step limit at the dataset's control rate (the demonstrations' length)."""
    seed: int = 0
    eval_seed: int = 100_000
    """Rollout ``i`` resets the environment with seed ``eval_seed + i`` (the same for every condition)."""
    entropy_samples: int = Field(10, ge=2)
    """DemoSpeedup: action chunks sampled from ACT's CVAE prior per frame."""
    entropy_pool: int = Field(5, ge=1)
    """Chunks starting at ``t - pool + 1 .. t`` are pooled for frame ``t`` (``pool * samples`` actions)."""
    entropy_bandwidth: float = Field(1.0, gt=0.0)
    min_cluster_size: int = Field(5, ge=2)
    image_size: tuple[int, int] = (240, 320)
    """``gpu`` profile: top-camera frames are resized to (height, width) before the backbone."""
    pretrained_backbone: bool = True
    """``gpu`` profile: ImageNet ResNet-18 weights (the paper's setting; needs them cached or a network)."""
    temporal_ensemble_coeff: float | None = None
    """ACT's temporal ensembling at rollout (a chunk every step, ACT's coefficient 0.01); ``None``: off
    (:mod:`tasks.evaluate.execution_options`)."""
    precision_action_steps: int | None = Field(None, ge=1)
    """At most this many actions of a chunk run open loop while the observation is in a precision span
    (read from the training data's ``espada_label``); ``None``: the whole ``n_action_steps``."""
