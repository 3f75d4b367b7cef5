"""VLM episode summary: a few frames of the seed episode with their 3D cues -> strict-JSON chronology (paper §A).

    summary, info = summarise_episode(reader, episode, ev, camera, task, params, log)   # EpisodeSummary

``vlm.frames`` (4-10, default 10) frames are sampled evenly over the episode from one camera's video
(``vlm.camera``, else the camera the relations selected most often), downscaled to ``vlm.image_size``
(OpenCV area resampling, :mod:`tasks.dataset.frames`), and each is shown with its cues: time, ``r_t`` of
every gripper-object pair and ``center_3d`` of every entity at that frame (from the relations stage). The model must answer one JSON object matching
:class:`EpisodeSummary` (its JSON schema is in the prompt); the answer is validated by pydantic (steps
chronological, frames inside the episode), and an invalid one is sent back with the validation error
(``vlm.max_attempts`` requests). The summary is stored in ``OUT/vlm_summary.json`` and attached to the
LLM prompt as the task descriptor.

Backends: ``internvl`` runs ``InternVLForConditionalGeneration`` from a local folder (``vlm.model`` or
``ESPADA_VLM``; greedy decoding); ``openai`` sends the frames as JPEG data URLs to an OpenAI-compatible
vision endpoint. Both log every exchange in the stage's ``llm_exchanges.jsonl`` (``kind: vlm``) and
replay from a cache by prompt hash.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from tasks.dataset.frames import jpeg_data_url, resize_longest
from tasks.dataset.reader import DatasetReader
from tasks.errors import InputError
from tasks.params import SeedLabelsParams, VlmParams
from tasks.seed_labels.chat import (
    ChatClient,
    ExchangeLog,
    LlmError,
    ask_until_valid,
    resolve_endpoint,
    sha256_json,
)
from tasks.seed_labels.llm import _json_body, compact_json, frame_record
from tasks.seed_labels.rules import EpisodeEvidence
from tasks.video import evenly_spaced, sample_frames

SUMMARY_FILE = "vlm_summary.json"


class SummaryStep(BaseModel):
    model_config = ConfigDict(extra="forbid")

    start_frame: int = Field(ge=0)
    end_frame: int = Field(ge=0)
    description: str = Field(min_length=1, max_length=400)
    interaction: Literal["none", "approach", "contact", "manipulation", "retreat"]
    """What the gripper does with the object in this step."""

    @model_validator(mode="after")
    def _ordered(self) -> SummaryStep:
        if self.end_frame < self.start_frame:
            raise InputError(f"end_frame {self.end_frame} is before start_frame {self.start_frame}")
        return self


class EpisodeSummary(BaseModel):
    """The VLM's chronological summary of one episode."""

    model_config = ConfigDict(extra="forbid")

    task: str = Field(min_length=1, max_length=400)
    objects: list[str] = Field(min_length=1, max_length=20)
    steps: list[SummaryStep] = Field(min_length=1, max_length=20)

    @field_validator("steps")
    @classmethod
    def _chronological(cls, steps: list[SummaryStep], info: ValidationInfo) -> list[SummaryStep]:
        length = (info.context or {}).get("length")
        for i in range(1, len(steps)):
            if steps[i].start_frame < steps[i - 1].start_frame:
                raise InputError(
                    f"steps are not chronological: step {i} starts at frame {steps[i].start_frame}, "
                    f"before step {i - 1} ({steps[i - 1].start_frame})"
                )
        if length is not None:
            for i, s in enumerate(steps):
                if s.end_frame >= length:
                    raise InputError(
                        f"step {i} ends at frame {s.end_frame}; the episode has frames 0..{length - 1}"
                    )
        return steps


def parse_summary(text: str, length: int) -> EpisodeSummary:
    """Validate a VLM answer; ``ValueError`` with a message the model can act on."""
    try:
        obj = json.loads(_json_body(text))
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    try:
        return EpisodeSummary.model_validate(obj, context={"length": length})
    except ValidationError as exc:
        msgs = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'summary'}: {e['msg']}" for e in exc.errors())
        raise InputError(msgs) from None


def summary_camera(reader: DatasetReader, selected: list[str], params: VlmParams) -> str:
    """``vlm.camera``, else the most often selected camera that has videos, else the first video camera."""
    videos = list(reader.info.video_cameras)
    if params.camera is not None:
        from tasks.dataset.cameras import camera_matches

        match = [c for c in videos if camera_matches(c, params.camera)]
        if not match:
            raise InputError(
                f"seed_labels.vlm.camera {params.camera!r} is not a video camera; videos: {videos}"
            )
        return match[0]
    for cam in selected:
        if cam in videos:
            return cam
    if not videos:
        raise LlmError(f"{reader.root}: the dataset has no video camera to show the VLM")
    return videos[0]


INSTRUCTIONS = (
    "These are {n} frames, in order, of one robot demonstration{task}. Each comes with its 3D cues: r_t is "
    "the gripper-object distance per pair and center_3d the entity centres (camera frame; null = not "
    "observed). Describe the episode chronologically. Answer with one JSON object only, matching this JSON "
    "schema (frame numbers are the frame indices given; the episode has frames 0..{last}): {schema}"
)


class _InternVL:
    """A local InternVL (loaded once per process and folder)."""

    _cache: ClassVar[dict[str, _InternVL]] = {}

    def __init__(self, path: Path, device: str, dtype: Any) -> None:
        from transformers import AutoProcessor, InternVLForConditionalGeneration

        self.processor = AutoProcessor.from_pretrained(str(path), local_files_only=True)
        self.model = (
            InternVLForConditionalGeneration.from_pretrained(str(path), local_files_only=True, dtype=dtype)
            .to(device)
            .eval()
        )
        self.device = device
        self.dtype = dtype

    @classmethod
    def get(cls, path: Path, device: str, dtype: Any) -> _InternVL:
        key = f"{path}:{device}:{dtype}"
        if key not in cls._cache:
            cls._cache[key] = cls(path, device, dtype)
        return cls._cache[key]

    def generate(self, messages: list[dict[str, Any]], max_new_tokens: int) -> str:
        import torch

        inputs = self.processor.apply_chat_template(
            messages, add_generation_prompt=True, tokenize=True, return_dict=True, return_tensors="pt"
        ).to(self.device)
        inputs.pop("token_type_ids", None)  # some tokenizers return them; the language model takes none
        if "pixel_values" in inputs:
            inputs["pixel_values"] = inputs["pixel_values"].to(self.dtype)
        with torch.inference_mode():
            out = self.model.generate(**inputs, max_new_tokens=max_new_tokens, do_sample=False)
        return str(self.processor.decode(out[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True))


def _local_complete(
    model: _InternVL,
    identity: dict[str, Any],
    messages: list[dict[str, Any]],
    images: list[str],
    params: VlmParams,
    log: ExchangeLog,
    episode: int,
    attempt: int,
) -> tuple[str | None, dict[str, Any]]:
    """One InternVL generation, logged like an endpoint exchange (images by hash)."""

    def strip(ms: list[dict[str, Any]]) -> list[dict[str, Any]]:
        out = []
        k = 0
        for m in ms:
            if isinstance(m["content"], list):
                parts = []
                for p in m["content"]:
                    if p["type"] == "image":
                        parts.append({"type": "image", "image": "sha256:" + images[k]})
                        k += 1
                    else:
                        parts.append(p)
                out.append({**m, "content": parts})
            else:
                out.append(m)
        return out

    request = {
        "messages": strip(messages),
        "options": {"max_new_tokens": params.max_new_tokens, "do_sample": False},
    }
    digest = sha256_json({"model": identity["sha256"], **request})
    rec: dict[str, Any] = {
        "kind": "vlm",
        "episode": episode,
        "attempt": attempt,
        "model": identity["path"],
        "base_url": None,
        "prompt_sha256": digest,
        "request": request,
        "time": time.time(),
    }
    hit = log.lookup(digest)
    if hit is not None:
        rec.update(
            answer=hit["answer"],
            answer_sha256=hit.get("answer_sha256"),
            cached=True,
            error=None,
            latency_s=0.0,
        )
        return hit["answer"], log.add(rec)
    if log.offline:
        rec.update(answer=None, cached=False, error=f"not in the replay cache {log.source} (offline)")
        return None, log.add(rec)
    started = time.perf_counter()
    try:
        text: str | None = model.generate(messages, params.max_new_tokens)
        rec.update(answer=text, answer_sha256=hashlib.sha256(text.encode()).hexdigest(), error=None)  # type: ignore[union-attr]
    except RuntimeError as exc:
        text = None
        rec.update(answer=None, error=f"{type(exc).__name__}: {exc}")
    rec.update(cached=False, latency_s=time.perf_counter() - started)
    return text, log.add(rec)


def _text(text: str, backend: str) -> Any:
    """Message content: local processors' chat templates take a list of parts, endpoints a string."""
    return [{"type": "text", "text": text}] if backend == "internvl" else text


def summarise_episode(
    reader: DatasetReader,
    episode: int,
    ev: EpisodeEvidence,
    camera: str,
    task: str | None,
    params: SeedLabelsParams,
    log: ExchangeLog,
) -> tuple[EpisodeSummary, dict[str, Any]]:
    """The VLM summary of one episode (module docstring); :class:`LlmError` when no answer is valid."""
    vp = params.vlm
    frames = evenly_spaced(ev.length, vp.frames)
    images = sample_frames(reader.video(episode, camera), reader.info.fps, ev.length, frames)
    pics = [resize_longest(images[t], vp.image_size) for t in frames]
    cues = []
    for t in frames:
        rec = frame_record(ev, t)
        cues.append(
            compact_json(
                {"frame": t, "time_s": t / ev.fps, "r_t": rec["relations_3d"], "center_3d": rec["center_3d"]},
                params.llm.decimals,
            )
        )
    schema = json.dumps(EpisodeSummary.model_json_schema(), separators=(",", ":"))
    intro = INSTRUCTIONS.format(
        n=len(frames), task=f" (task: {task})" if task else "", last=ev.length - 1, schema=schema
    )
    info: dict[str, Any] = {"backend": vp.backend, "camera": camera, "frames": frames}
    if vp.backend == "internvl":
        from tasks.tracks.weights import model_identity, pick_device, resolve_weights, torch_dtype

        path = resolve_weights("vlm", vp.model)
        identity = model_identity(path)
        model = _InternVL.get(path, pick_device(vp.device), torch_dtype(vp.dtype))
        content: list[dict[str, Any]] = [{"type": "text", "text": intro}]
        hashes = []
        from PIL import Image

        for pic, cue in zip(pics, cues, strict=True):
            content += [
                {"type": "text", "text": f"\nFrame cues: {cue}\n"},
                {"type": "image", "image": Image.fromarray(pic)},  # the processor's chat template loads PIL
            ]
            hashes.append(hashlib.sha256(np.ascontiguousarray(pic).tobytes()).hexdigest())
        messages: list[dict[str, Any]] = [{"role": "user", "content": content}]
        info["model"] = identity

        def complete(ms: list[dict[str, Any]], attempt: int) -> tuple[str | None, dict[str, Any]]:
            return _local_complete(model, identity, ms, hashes, vp, log, episode, attempt)
    else:
        endpoint = resolve_endpoint(params.llm, vp.base_url, vp.model, "ESPADA_VLM_MODEL", "seed_labels.vlm")
        client = ChatClient(endpoint, log, {"max_tokens": vp.max_new_tokens})
        content = [{"type": "text", "text": intro}]
        for pic, cue in zip(pics, cues, strict=True):
            content += [
                {"type": "text", "text": f"Frame cues: {cue}"},
                {"type": "image_url", "image_url": {"url": jpeg_data_url(pic, quality=90)}},
            ]
        messages = [{"role": "user", "content": content}]
        info["model"] = {"name": endpoint.model, "base_url": endpoint.base_url}

        def complete(ms: list[dict[str, Any]], attempt: int) -> tuple[str | None, dict[str, Any]]:
            return client.complete(ms, "vlm", episode, attempt)

    def retry(text: str, exc: Exception) -> list[dict[str, Any]]:
        again = f"Your answer is invalid: {exc}. Reply again with only the corrected JSON object."
        return [
            {"role": "assistant", "content": _text(text, vp.backend)},
            {"role": "user", "content": _text(again, vp.backend)},
        ]

    answer = ask_until_valid(
        messages,
        complete,
        lambda text: parse_summary(text, ev.length),
        ValueError,
        vp.max_attempts,
        "summary",
        retry,
    )
    errors = answer.errors
    if answer.value is not None:
        info["prompt_sha256"] = answer.first["prompt_sha256"]
        info.update(attempts=answer.attempt, errors=errors, answer_sha256=answer.record.get("answer_sha256"))
        return answer.value, info
    raise LlmError(
        f"episode {episode}: no valid VLM summary after {vp.max_attempts} attempt(s): " + "; ".join(errors)
    )
