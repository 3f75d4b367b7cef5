"""``seed_labels``: the rules, LLM and VLM segmenters of the seed episodes."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from tasks.params.base import MAX_FRAMES, MAX_SECONDS, _Section


class RulesParams(_Section):
    """Thresholds of the deterministic ``rules`` segmenter: the paper's policy hints, as numbers.

    Distances are in scene units (metres for the simulator and for metric depth; relative depth needs
    ``relations.z_scale``); speeds are in scene units per second. See :mod:`tasks.seed_labels.rules`.
    """

    near_contact: float = Field(0.05, gt=0.0)
    """r_t below this: the gripper touches or holds the object (a near-contact plateau when r_t is flat)."""
    near_zone: float = Field(0.14, gt=0.0)
    """r_t below this and closing: a fine approach (precision)."""
    plateau_speed: float = Field(0.02, gt=0.0)
    """|dr/dt| below this: r_t is flat (a plateau); above: the pair is closing or separating."""
    transit_speed: float = Field(0.20, gt=0.0)
    """Closing faster than this is transit, not a fine approach."""
    separate_speed: float = Field(0.05, gt=0.0)
    """r_t growing faster than this, the gripper itself moving away at least as fast: a retreat (casual)."""
    static_speed: float = Field(0.01, ge=0.0)
    """Gripper speed below this: static, no evidence either way (the previous intent continues)."""
    slow_speed: float = Field(0.08, gt=0.0)
    """Gripper speed below this (and above ``static_speed``): a micro-adjustment; above: transit."""
    steady_accel: float = Field(0.2, gt=0.0)
    """|d speed/dt| below this: steady, low-variance motion (a micro-adjustment, not a speed-up or slow-down)."""
    smoothing: int = Field(5, ge=1)
    """Window (frames) of the moving average applied to r_t and positions before differentiating."""
    l_min: int = Field(8, ge=1)
    g_min: int = Field(5, ge=0)
    hysteresis: int = Field(3, ge=1)
    l_micro: int = Field(6, ge=0)
    max_segments: int = Field(4, ge=1)
    """Parsimony: segments beyond this many are merged away unless their evidence is strong."""
    strong_evidence: int = Field(15, ge=0)
    """Frames of a segment's own-label evidence that make it 'strong' (kept against parsimony)."""
    proprio_slow: float = Field(0.35, gt=0.0, le=1.0)
    """Proprioception fallback: joint speed below this fraction of the episode's 90th percentile is slow."""
    event_context: int = Field(15, ge=0, le=MAX_FRAMES)
    """Proprioception fallback: frames around a gripper-event window where slow motion means precision;
    farther from every event is casual."""


class LlmParams(_Section):
    """``seed_labels.backend: llm``: segmentation by an OpenAI-compatible chat endpoint (paper §A)."""

    model: str | None = None
    """Model name sent to the endpoint; else ``ESPADA_LLM_MODEL``."""
    base_url: str | None = None
    """Endpoint, e.g. ``http://127.0.0.1:8000/v1``; else ``ESPADA_LLM_BASE_URL``, else ``OPENAI_BASE_URL``."""
    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable holding the API key (never written to params or manifests); unset: ``EMPTY``."""
    char_budget: int = Field(16_000, ge=500)
    """Characters of frame-wise data in the prompt: the most evenly spaced frames that fit are sent."""
    decimals: int = Field(3, ge=0, le=8)
    """Float rounding of the compact prompt data."""
    max_attempts: int = Field(3, ge=1, le=10)
    """Requests per episode; an invalid answer is sent back with the validation error."""
    timeout_s: float = Field(120.0, gt=0.0, le=MAX_SECONDS)
    temperature: float | None = None
    """Sent only when set (some reasoning models accept only their default)."""
    max_tokens: int | None = Field(None, ge=1)
    json_mode: bool = True
    """Ask for ``response_format: json_object``."""
    replay: str | None = None
    """An earlier ``llm_exchanges.jsonl`` (or its seed_labels folder): requests whose prompt hash is there
    reuse the recorded answer instead of calling the endpoint."""
    offline: bool = False
    """With ``replay``: never call the endpoint; a request missing from the cache is a failure."""


class VlmParams(_Section):
    """The VLM episode summary attached to the LLM prompt (paper §A): ~10 frames plus their 3D cues."""

    backend: Literal["internvl", "openai", "none"] = "openai"
    """``internvl``: local ``InternVLForConditionalGeneration``; ``openai``: an OpenAI-compatible vision
    endpoint (``seed_labels.llm``'s unless ``base_url``/``model`` are set here); ``none``: no summary."""
    model: str | None = None
    """``internvl``: local folder, else ``ESPADA_VLM``; ``openai``: model name, else ``ESPADA_VLM_MODEL``, else
    the llm model."""
    base_url: str | None = None
    frames: int = Field(10, ge=4, le=10)
    """Evenly sampled frames of the seed episode (the paper uses 4 to 10)."""
    camera: str | None = None
    """Camera whose frames are shown; ``None``: the camera selected most often in the relations."""
    image_size: int = Field(448, ge=28, le=2048)
    """Frames are downscaled so that their longer side is at most this many pixels."""
    max_new_tokens: int = Field(768, ge=16)
    max_attempts: int = Field(2, ge=1, le=10)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    dtype: Literal["float32", "bfloat16", "float16"] = "bfloat16"


class SeedLabelsParams(_Section):
    """seed_labels stage: segment one episode into casual / precision spans."""

    backend: Literal["rules", "llm"] = "rules"
    seed_episode: int | None = Field(None, ge=0)
    """The episode to segment; ``None``: the dataset's first episode (of ``--episodes`` when given)."""
    rules: RulesParams = RulesParams()
    llm_fallback: Literal["fail", "rules"] = "rules"
    """When the ``llm`` backend cannot give a valid answer (endpoint down, timeouts, invalid answers after
    ``llm.max_attempts``, no relations): fail, or segment with ``rules`` and record which happened."""
    llm: LlmParams = LlmParams()
    vlm: VlmParams = VlmParams()
    force_gripper: bool = False
    """Apply gripper-event precision forcing (paper §C) to the seed labels themselves. Off by default:
    forcing goes on top of the final labels downstream, and ALOHA's gripper opens during the approach."""
