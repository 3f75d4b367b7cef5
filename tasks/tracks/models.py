"""The perception models behind the tracker's protocols: Grounding DINO, SAM2 video, Depth Anything V2.

    detector = GroundingDinoDetector.load(path, prompts, device)           # tracker.Detector
    segmenter = Sam2Segmenter.load(path, device, dtype, mask_threshold)    # tracker.Segmenter
    depth = DepthAnythingEstimator.load(path, device, dtype)
    depth.at_masks(frames, masks)                                          # median depth per mask

Everything loads from a local folder with ``local_files_only=True`` (transformers 4.57 classes
``GroundingDinoForObjectDetection``, ``Sam2VideoModel`` + ``Sam2VideoProcessor``,
``DepthAnythingForDepthEstimation``). The ``from_parts`` constructors take already-built objects
(the tests build tiny randomly initialised models from configs).

SAM2 tracks are one ``Sam2VideoInferenceSession`` each, all sharing one vision-feature cache and one
current-frame slot: the image encoder runs once per frame whatever the number of tracks, a track is
dropped or restarted with fresh memory by discarding its session (the library's multi-object session
cannot remove an object), and only the frames the memory bank can still reach are kept, so memory
does not grow with the episode.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tasks.errors import InputError
from tasks.tracks.masks import mask_depth
from tasks.tracks.tracker import Detections, Prompt


def _phrase(prompt: str) -> str:
    return " ".join(prompt.lower().replace(".", " ").split())


class GroundingDinoDetector:
    """Open-vocabulary boxes for every entity prompt in one pass; per-entity scores from the phrase tokens.

    The prompts are joined as Grounding DINO expects (``"left robot hand. yellow bottle."``); a box's score
    for an entity is the highest sigmoid logit over that entity's phrase tokens, so entities whose
    prompts share words ("left robot hand", "right robot hand") are scored on their own phrase.
    """

    def __init__(self, model: Any, processor: Any, prompts: Sequence[str], device: str = "cpu") -> None:
        self.model = model.to(device).eval()
        self.processor = processor
        self.device = device
        phrases = [_phrase(p) for p in prompts]
        if any(not p for p in phrases):
            raise InputError(f"entity prompts must not be empty: {list(prompts)}")
        self.text = " . ".join(phrases) + " ."
        tok = processor.tokenizer
        ids = tok(self.text)["input_ids"]
        dot = tok.convert_tokens_to_ids(".")
        special = set(tok.all_special_ids)
        spans: list[list[int]] = [[]]
        for pos, i in enumerate(ids):
            if i == dot:
                spans.append([])
            elif i not in special:
                spans[-1].append(pos)
        spans = [s for s in spans if s]
        if len(spans) != len(phrases):
            raise InputError(
                f"Grounding DINO prompt {self.text!r} tokenises into {len(spans)} phrase(s), expected {len(phrases)}"
            )
        max_len = int(getattr(model.config, "max_text_len", 256))
        if max(max(s) for s in spans) >= max_len:
            raise InputError(
                f"Grounding DINO prompt {self.text!r} is longer than the model's {max_len} tokens"
            )
        self.spans = spans

    @classmethod
    def load(cls, path: Path, prompts: Sequence[str], device: str) -> GroundingDinoDetector:
        from transformers import AutoProcessor, GroundingDinoForObjectDetection

        processor = AutoProcessor.from_pretrained(str(path), local_files_only=True)
        model = GroundingDinoForObjectDetection.from_pretrained(str(path), local_files_only=True)
        return cls(model, processor, prompts, device)

    @torch.inference_mode()
    def detect(self, image: np.ndarray) -> Detections:
        h, w = image.shape[:2]
        inputs = self.processor(images=image, text=self.text, return_tensors="pt").to(self.device)
        out = self.model(**inputs)
        probs = out.logits[0].float().sigmoid()  # (Q, max_text_len)
        scores = torch.stack([probs[:, s].max(dim=1).values for s in self.spans], dim=1)  # (Q, E)
        cx, cy, bw, bh = out.pred_boxes[0].float().unbind(-1)
        boxes = torch.stack(
            [(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h], dim=-1
        )
        boxes[:, 0::2] = boxes[:, 0::2].clamp(0, w)
        boxes[:, 1::2] = boxes[:, 1::2].clamp(0, h)
        return Detections(boxes.cpu().numpy(), scores.cpu().numpy())


class Sam2Segmenter:
    """SAM2 video propagation, streamed frame by frame (see the module docstring)."""

    OBJ_ID = 1

    def __init__(
        self,
        model: Any,
        processor: Any,
        device: str = "cpu",
        dtype: Any = torch.float32,
        mask_threshold: float = 0.0,
    ) -> None:
        from transformers.models.sam2_video.modeling_sam2_video import Sam2VideoInferenceCache

        self.model = model.to(device=device, dtype=dtype).eval()
        self.processor = processor
        self.device = device
        self.dtype = dtype
        self.mask_threshold = mask_threshold
        self.cache = Sam2VideoInferenceCache(
            inference_device=device, inference_state_device=device, max_vision_features_cache_size=1
        )
        self.frames: dict[int, torch.Tensor] = {}
        self.size: tuple[int, int] | None = None
        self.pixels: torch.Tensor | None = None
        cfg = model.config
        # The memory bank reads the last num_maskmem - 1 frames and up to max_object_pointers frames back.
        self.horizon = max(int(cfg.num_maskmem), int(cfg.max_object_pointers_in_encoder)) + 1

    @classmethod
    def load(cls, path: Path, device: str, dtype: Any, mask_threshold: float = 0.0) -> Sam2Segmenter:
        from transformers import Sam2VideoModel, Sam2VideoProcessor

        processor = Sam2VideoProcessor.from_pretrained(str(path), local_files_only=True)
        model = Sam2VideoModel.from_pretrained(str(path), local_files_only=True)
        return cls(model, processor, device, dtype, mask_threshold)

    def start_frame(self, frame_index: int, image: np.ndarray) -> None:
        inputs = self.processor(images=image, device=self.device, return_tensors="pt")
        self.pixels = inputs.pixel_values[0].to(self.device, dtype=self.dtype)
        self.size = (int(inputs.original_sizes[0][0]), int(inputs.original_sizes[0][1]))
        self.frames.clear()
        self.frames[frame_index] = self.pixels

    def _session(self) -> Any:
        s = self.processor.init_video_session(inference_device=self.device, dtype=self.dtype)
        s.cache = self.cache
        s.processed_frames = self.frames
        return s

    def _prompt(self, session: Any, frame_index: int, prompt: Prompt) -> None:
        kwargs: dict[str, Any] = {}
        if prompt.box is not None:
            kwargs["input_boxes"] = [[[float(x) for x in prompt.box]]]
        else:
            assert prompt.points is not None and prompt.labels is not None
            kwargs["input_points"] = [[[[float(u), float(v)] for u, v in prompt.points]]]
            kwargs["input_labels"] = [[[int(x) for x in prompt.labels]]]
        self.processor.add_inputs_to_inference_session(
            inference_session=session,
            frame_idx=frame_index,
            obj_ids=[self.OBJ_ID],
            original_size=self.size,
            **kwargs,
        )

    def open(self, frame_index: int, prompt: Prompt) -> Any:
        session = self._session()
        self._prompt(session, frame_index, prompt)
        return session

    def refine(self, handle: Any, frame_index: int, prompt: Prompt) -> None:
        self._prompt(handle, frame_index, prompt)

    def close(self, handle: Any) -> None:
        handle.output_dict_per_obj.clear()

    @torch.inference_mode()
    def step(self, handles: Sequence[Any], frame_index: int) -> list[tuple[np.ndarray, float]]:
        assert self.pixels is not None and self.size is not None, "start_frame() first"
        out: list[tuple[np.ndarray, float]] = []
        for s in handles:
            res = self.model(inference_session=s, frame=self.pixels, frame_idx=frame_index)
            logits = self.processor.post_process_masks(
                [res.pred_masks.float()], original_sizes=[list(self.size)], binarize=False
            )[0][0, 0]
            mask = (logits > self.mask_threshold).cpu().numpy()
            outputs = s.output_dict_per_obj[0]
            cur = outputs["cond_frame_outputs"].get(frame_index) or outputs["non_cond_frame_outputs"].get(
                frame_index
            )
            score = float(torch.sigmoid(cur["object_score_logits"].float()).max()) if cur else float("nan")
            out.append((mask, score))
            old = [k for k in outputs["non_cond_frame_outputs"] if k < frame_index - self.horizon]
            for k in old:
                del outputs["non_cond_frame_outputs"][k]
            tracked = s.frames_tracked_per_obj[0]
            for k in [k for k in tracked if k < frame_index - self.horizon]:
                del tracked[k]
        return out


class DepthAnythingEstimator:
    """Depth Anything V2 per frame, sampled at masks (median inside each); maps never leave this object.

    Relative checkpoints predict affine-invariant inverse depth: the sample is ``1 / median(disparity)``,
    depth-like (larger is farther) up to scale; metric checkpoints give metres directly.
    """

    def __init__(
        self, model: Any, processor: Any, device: str = "cpu", dtype: Any = torch.float32, batch_size: int = 8
    ) -> None:
        self.model = model.to(device=device, dtype=dtype).eval()
        self.processor = processor
        self.device = device
        self.dtype = dtype
        self.batch_size = batch_size
        self.kind = str(getattr(model.config, "depth_estimation_type", "relative"))

    @classmethod
    def load(cls, path: Path, device: str, dtype: Any, batch_size: int = 8) -> DepthAnythingEstimator:
        from transformers import AutoImageProcessor, DepthAnythingForDepthEstimation

        processor = AutoImageProcessor.from_pretrained(str(path), local_files_only=True)
        model = DepthAnythingForDepthEstimation.from_pretrained(str(path), local_files_only=True)
        return cls(model, processor, device, dtype, batch_size)

    @property
    def units(self) -> str:
        return "metres" if self.kind == "metric" else "relative (1 / disparity)"

    @torch.inference_mode()
    def at_masks(self, frames: np.ndarray, masks: Sequence[Sequence[np.ndarray]]) -> list[list[float]]:
        """``frames`` ``(n, H, W, 3)``; ``masks[i]``: the masks of frame ``i``; median depth of each mask."""
        out: list[list[float]] = [[] for _ in range(len(frames))]
        todo = [i for i in range(len(frames)) if masks[i]]
        for a in range(0, len(todo), self.batch_size):
            idx = todo[a : a + self.batch_size]
            inputs = self.processor(images=[frames[i] for i in idx], return_tensors="pt")
            pred = self.model(
                pixel_values=inputs["pixel_values"].to(self.device, dtype=self.dtype)
            ).predicted_depth
            h, w = frames.shape[1:3]
            full = (
                torch.nn.functional.interpolate(
                    pred.float()[:, None], size=(h, w), mode="bilinear", align_corners=False
                )[:, 0]
                .cpu()
                .numpy()
            )
            for j, i in enumerate(idx):
                for m in masks[i]:
                    d = mask_depth(full[j], m)
                    if self.kind != "metric":
                        d = 1.0 / d if np.isfinite(d) and d > 0 else float("nan")
                    out[i].append(d)
        return out


def stream_depth_at_masks(
    depth_frames: np.ndarray, masks: Sequence[Sequence[np.ndarray]], scale: float
) -> list[list[float]]:
    """Median of a dataset depth stream's values inside each mask, times ``scale`` (zeros are invalid)."""
    return [
        [mask_depth(depth_frames[i].astype(np.float64) * scale, m) for m in masks[i]]
        for i in range(len(masks))
    ]
