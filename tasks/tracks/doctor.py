"""``espada doctor``: which perception and segmentation backends can run on this machine, and why not.

    for check in diagnose(params, dataset=None):
        check.backend, check.ready, check.selected, check.details

Checks, without loading any model: weight folders (params or env, see :mod:`tasks.tracks.weights`),
the GPU torch sees, the dataset's inputs when a dataset is given (oracle file, videos, depth streams),
and, for the chat backends, whether the endpoint answers ``GET /models`` within a few seconds and lists
the configured model.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasks.params import Params
from tasks.tracks.weights import MODELS, configured_path, weights_status


@dataclass
class Check:
    backend: str
    ready: bool
    selected: bool
    """Whether params.yaml asks for this backend."""
    details: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "backend": self.backend,
            "ready": self.ready,
            "selected": self.selected,
            "details": self.details,
        }


def gpu_status() -> tuple[bool, str]:
    import torch

    if not torch.cuda.is_available():
        return False, "no CUDA device visible to torch (models run on CPU: correct but slow)"
    names = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    free, total = torch.cuda.mem_get_info(0)
    return True, f"GPU: {', '.join(names)} ({free / 2**30:.1f} of {total / 2**30:.1f} GiB free on cuda:0)"


def endpoint_status(
    base_url: str | None, model: str | None, api_key_env: str, timeout_s: float = 3.0
) -> tuple[bool, str]:
    """Whether an OpenAI-compatible endpoint answers ``GET /models`` (and lists ``model``)."""
    if not base_url:
        return False, "no endpoint configured (seed_labels.llm.base_url or ESPADA_LLM_BASE_URL)"
    if not model:
        return False, f"{base_url}: no model name configured (seed_labels.llm.model or ESPADA_LLM_MODEL)"
    from openai import OpenAI

    client = OpenAI(
        base_url=base_url, api_key=os.environ.get(api_key_env) or "EMPTY", timeout=timeout_s, max_retries=0
    )
    try:
        ids = [m.id for m in client.models.list().data]
    except Exception as exc:  # any transport or HTTP failure means: not usable now
        return False, f"{base_url}: not reachable ({type(exc).__name__}: {exc})"
    if ids and model not in ids:
        return False, f"{base_url}: reachable, but model {model!r} is not listed (models: {ids[:8]})"
    return True, f"{base_url}: reachable, model {model!r}" + (
        "" if ids else " (the endpoint lists no models)"
    )


def _weights(name: str, configured: str | None) -> tuple[bool, str]:
    ok, why = weights_status(name, configured)
    raw, origin = configured_path(name, configured)
    if ok:
        return True, f"{name} weights: {why} (from {origin})"
    if raw is None:
        spec = MODELS[name]
        return False, f"{name} weights: not configured ({spec.param} or ${spec.env})"
    return False, why


def diagnose(params: Params, dataset: Path | None = None, probe_timeout_s: float = 3.0) -> list[Check]:
    """One :class:`Check` per backend (see the module docstring)."""
    checks: list[Check] = []
    gpu_ok, gpu_line = gpu_status()

    # tracks.oracle
    oracle = Check(
        "tracks.oracle",
        True,
        params.tracks.backend == "oracle",
        ["simulator masks from DATASET/sim/oracle.parquet (espada sample aloha --render top)"],
    )
    if dataset is not None:
        present = (Path(dataset) / "sim" / "oracle.parquet").is_file()
        oracle.ready = present
        oracle.details.append(f"{dataset}/sim/oracle.parquet {'present' if present else 'absent'}")
    checks.append(oracle)

    # tracks.grounded_sam2 (+ its depth)
    t = params.tracks
    gs = Check("tracks.grounded_sam2", True, t.backend == "grounded_sam2")
    needed = [("grounding_dino", t.grounded_sam2.detector), ("sam2", t.grounded_sam2.segmenter)]
    if t.depth.source == "depth_anything":
        needed.append(("depth", t.depth.model))
    for name, configured in needed:
        ok, line = _weights(name, configured)
        gs.ready &= ok
        gs.details.append(line)
    if t.depth.source != "depth_anything":
        gs.details.append(
            f"depth: {t.depth.source}"
            + (" (the dataset's depth video)" if t.depth.source == "dataset" else "")
        )
    if t.grounded_sam2.device == "cuda" and not gpu_ok:
        gs.ready = False
    gs.details.append(gpu_line)
    if dataset is not None:
        from tasks.dataset.reader import DatasetReader

        try:
            reader = DatasetReader(Path(dataset))
            missing = reader.missing_videos()
            n = len(reader.episodes)
            gs.details.append(
                f"{dataset}: cameras {list(reader.info.video_cameras)}; {n - len(missing)} of {n} episodes have their videos"
            )
            if len(missing) == n:
                gs.ready = False
        except ValueError as exc:
            gs.ready = False
            gs.details.append(str(exc))
    checks.append(gs)

    # seed_labels.rules
    s = params.seed_labels
    checks.append(Check("seed_labels.rules", True, s.backend == "rules", ["deterministic, always available"]))

    # seed_labels.llm
    base = s.llm.base_url or os.environ.get("ESPADA_LLM_BASE_URL") or os.environ.get("OPENAI_BASE_URL")
    model = s.llm.model or os.environ.get("ESPADA_LLM_MODEL")
    llm = Check("seed_labels.llm", False, s.backend == "llm")
    if s.llm.replay and s.llm.offline:
        path = Path(s.llm.replay)
        path = path / "llm_exchanges.jsonl" if path.is_dir() else path
        llm.ready = path.is_file()
        llm.details.append(f"offline replay from {path} ({'present' if llm.ready else 'absent'})")
    else:
        llm.ready, line = endpoint_status(base, model, s.llm.api_key_env, probe_timeout_s)
        llm.details.append(line)
    llm.details.append(f"on failure: {s.llm_fallback}")
    checks.append(llm)

    # seed_labels.vlm (part of the llm backend)
    v = s.vlm
    vlm = Check(f"seed_labels.vlm.{v.backend}", True, s.backend == "llm" and v.backend != "none")
    if v.backend == "internvl":
        vlm.ready, line = _weights("vlm", v.model)
        vlm.details += [line, gpu_line]
        if v.device == "cuda" and not gpu_ok:
            vlm.ready = False
    elif v.backend == "openai":
        vbase = v.base_url or base
        vmodel = v.model or os.environ.get("ESPADA_VLM_MODEL") or model
        vlm.ready, line = endpoint_status(vbase, vmodel, s.llm.api_key_env, probe_timeout_s)
        vlm.details.append(line + " (the model must accept images)")
    else:
        vlm.details.append("no VLM summary (seed_labels.vlm.backend: none)")
    checks.append(vlm)
    return checks


__all__ = ["MODELS", "Check", "diagnose", "endpoint_status", "gpu_status"]
