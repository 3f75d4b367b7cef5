"""The ``llm`` seed-labels backend: an LLM reads the episode's 3D relations and returns labelled ranges (paper §A).

    messages, info = build_messages(ev, episode, task, summary, params)      # pure
    seg, info = llm_segment(ev, episode, task, summary, params, client)      # one episode

The prompt holds (i) the VLM episode summary (:mod:`tasks.seed_labels.vlm`) as the task descriptor,
(ii) few-shot exemplars of the canonical ``r_t`` patterns — a near-contact plateau is precision, a
monotone approach or retreat is casual — built from formulas (:func:`exemplars`), (iii) the ``rules``
backend's policy hints with their numbers (intent criteria, stability, parsimony), and (iv) frame-wise
``center_3d`` and ``relations_3d`` of the selected camera.

**Token-budgeted sampling.** The frame-wise data is the largest set of evenly spaced frames (first and
last included) whose compact JSON fits ``llm.char_budget`` characters; compact means floats rounded to
``llm.decimals`` and no whitespace. The prompt info reports the reduction against the same frames
serialised by ``json.dumps`` defaults at full precision (the paper saw 30-40%), against them indented,
and against all frames.

**Answer.** JSON ``{"segments": [{"start", "end", "label"}, ...]}``: half-open ``[start, end)`` frame
ranges, chronological and non-overlapping, labelled ``precision`` or ``casual``, checked against a JSON
schema (:func:`answer_schema`) and then for order and overlap. An invalid answer is sent back with the
validation error, up to ``llm.max_attempts`` requests; a transport failure (timeout, connection, HTTP
error) is retried the same way. Ranges need not cover the episode: uncovered frames are filled by the
``rules`` backend's deterministic gap filling (:func:`tasks.seed_labels.rules.fill_gaps`, voting with
the local ``r_t`` trend). No valid answer raises :class:`tasks.seed_labels.chat.LlmError`; the stage
then fails or falls back to ``rules`` (``seed_labels.llm_fallback``).
"""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np
from jsonschema import Draft202012Validator

from tasks.params import RulesParams, SeedLabelsParams
from tasks.seed_labels.chat import ChatClient, LlmError, ask_until_valid
from tasks.seed_labels.rules import (
    UNKNOWN,
    EpisodeEvidence,
    Segmentation,
    _gap_votes,
    fill_gaps,
    relation_evidence,
)
from tasks.segments import CASUAL, PRECISION, Segment, codes_to_segments
from tasks.video import evenly_spaced

LABEL_CODES = {"casual": CASUAL, "precision": PRECISION}

SYSTEM = (
    "You segment one robot manipulation demonstration into chronological phases labelled 'precision' "
    "(contact-rich, fine, slow: the policy must not be accelerated there) or 'casual' (transit, reaching, "
    "retreating: safe to accelerate). You reason from 3D gripper-object distances r_t(g, o) and entity "
    "centres center_3d per frame, and from a summary of the episode. Answer with one JSON object only."
)

RETRY = (
    "Your answer is invalid: {error}. Reply again with only the corrected JSON object "
    '{{"segments": [{{"start": int, "end": int, "label": "precision" | "casual"}}, ...]}}.'
)


class AnswerError(ValueError):
    """An LLM answer that does not satisfy the answer schema, the order or the overlap rules."""


# -- the answer --------------------------------------------------------------------------------------------
def answer_schema(length: int) -> dict[str, Any]:
    """JSON schema of a valid answer for an episode of ``length`` frames (half-open ranges)."""
    return {
        "type": "object",
        "additionalProperties": False,
        "required": ["segments"],
        "properties": {
            "segments": {
                "type": "array",
                "minItems": 1,
                "items": {
                    "type": "object",
                    "additionalProperties": False,
                    "required": ["start", "end", "label"],
                    "properties": {
                        "start": {"type": "integer", "minimum": 0, "maximum": length - 1},
                        "end": {"type": "integer", "minimum": 1, "maximum": length},
                        "label": {"enum": ["precision", "casual"]},
                        "reason": {"type": "string"},
                    },
                },
            }
        },
    }


def _json_body(text: str) -> str:
    """The JSON object in an answer: code fences and text around the outermost braces are dropped."""
    fenced = re.search(r"```(?:json)?\s*(.*?)```", text, re.S)
    body = fenced.group(1) if fenced else text
    a, b = body.find("{"), body.rfind("}")
    return body[a : b + 1] if a >= 0 and b > a else body.strip()


def parse_answer(text: str, length: int) -> list[Segment]:
    """The answer's segments, or :class:`AnswerError` with a message the model can act on."""
    try:
        obj = json.loads(_json_body(text))
    except json.JSONDecodeError as exc:
        raise AnswerError(f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    errors = sorted(Draft202012Validator(answer_schema(length)).iter_errors(obj), key=lambda e: list(e.path))
    if errors:
        msgs = []
        for e in errors[:3]:
            where = (
                "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in e.path).lstrip(".")
                or "the answer"
            )
            msgs.append(f"{where}: {e.message}")
        more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
        raise AnswerError(
            "; ".join(msgs) + more + f" (episode frames are 0..{length - 1}; ranges are [start, end))"
        )
    segs = [Segment(int(s["start"]), int(s["end"]), str(s["label"])) for s in obj["segments"]]
    for i, s in enumerate(segs):
        if s.start >= s.end:
            raise AnswerError(f"segments[{i}] is empty or reversed: start {s.start} >= end {s.end}")
    for i in range(1, len(segs)):
        a, b = segs[i - 1], segs[i]
        if b.start < a.start:
            raise AnswerError(
                f"segments[{i}] starts at {b.start}, before segments[{i - 1}] ({a.start}): not chronological"
            )
        if b.start < a.end:
            raise AnswerError(
                f"segments[{i - 1}] [{a.start}, {a.end}) and segments[{i}] [{b.start}, {b.end}) overlap"
            )
    return segs


def segments_from_answer(
    ev: EpisodeEvidence, segs: list[Segment], rules: RulesParams
) -> tuple[list[Segment], np.ndarray, int]:
    """Answer ranges -> a full cover: uncovered frames go through the rules backend's gap filling."""
    codes = np.full(ev.length, UNKNOWN, np.int8)
    for s in segs:
        codes[s.start : s.end] = LABEL_CODES[s.label]
    uncovered = int((codes == UNKNOWN).sum())
    evidence = relation_evidence(ev, rules) if ev.has_relations else np.full(ev.length, UNKNOWN, np.int8)
    votes = _gap_votes(ev, evidence, rules)
    filled = fill_gaps(codes, votes)
    return codes_to_segments(filled), evidence, uncovered


# -- the prompt --------------------------------------------------------------------------------------------
def _round(x: Any, decimals: int) -> Any:
    if isinstance(x, float):
        return round(x, decimals)
    if isinstance(x, dict):
        return {k: _round(v, decimals) for k, v in x.items()}
    if isinstance(x, list):
        return [_round(v, decimals) for v in x]
    return x


def compact_json(obj: Any, decimals: int) -> str:
    return json.dumps(_round(obj, decimals), separators=(",", ":"), ensure_ascii=False)


def verbose_json(obj: Any, indent: int | None = None) -> str:
    """The uncompacted baseline: ``json.dumps`` defaults (``", "``/``": "`` separators, full float precision)."""
    return json.dumps(obj, indent=indent, ensure_ascii=False)


def frame_record(ev: EpisodeEvidence, t: int) -> dict[str, Any]:
    """``{"t", "center_3d": {entity: [x, y, z] | null}, "relations_3d": {"g|o": r | null}}`` of frame ``t``."""

    def num(v: float) -> float | None:
        return float(v) if np.isfinite(v) else None

    centers: dict[str, Any] = {}
    if ev.positions is not None:
        for e, name in enumerate(ev.entities):
            p = ev.positions[t, e]
            centers[name] = [float(v) for v in p] if np.isfinite(p).all() else None
    rel = {}
    if ev.distances is not None:
        rel = {f"{g}|{o}": num(ev.distances[t, j]) for j, (g, o) in enumerate(ev.pairs)}
    return {"t": int(t), "center_3d": centers, "relations_3d": rel}


def budgeted_frames(ev: EpisodeEvidence, budget: int, decimals: int) -> tuple[list[int], str, dict[str, Any]]:
    """The most evenly spaced frames whose compact JSON fits ``budget`` characters (at least 2)."""
    records: dict[int, dict[str, Any]] = {}

    def rec(t: int) -> dict[str, Any]:
        if t not in records:
            records[t] = frame_record(ev, t)
        return records[t]

    def text(n: int) -> tuple[list[int], str]:
        frames = evenly_spaced(ev.length, n)
        return frames, compact_json([rec(t) for t in frames], decimals)

    floor = min(2, ev.length)  # first and last frame are always sent, even over the budget
    lo, hi = floor, ev.length
    best = text(lo)
    while lo <= hi:  # len(text(n)) grows with n: binary search on n
        mid = (lo + hi) // 2
        frames, s = text(mid)
        if len(s) <= budget or mid == floor:
            best = (frames, s)
            lo = mid + 1
        else:
            hi = mid - 1
    frames, compact = best
    sent = [rec(t) for t in frames]
    verbose = verbose_json(sent)
    indented = verbose_json(sent, indent=2)
    verbose_all = verbose_json([rec(t) for t in range(ev.length)])
    stats = {
        "frames_total": ev.length,
        "frames_sent": len(frames),
        "char_budget": budget,
        "decimals": decimals,
        "data_chars": len(compact),
        "data_chars_verbose": len(verbose),
        "data_chars_indented": len(indented),
        "data_chars_verbose_all_frames": len(verbose_all),
        # rounding + whitespace removal on the same frames (the paper's 30-40%), against json.dumps defaults
        "compaction_reduction": 1 - len(compact) / len(verbose) if verbose else 0.0,
        "compaction_reduction_vs_indented": 1 - len(compact) / len(indented) if indented else 0.0,
        # ... and with the frame sampling, against every frame
        "total_reduction": 1 - len(compact) / len(verbose_all) if verbose_all else 0.0,
    }
    return frames, compact, stats


def _exemplar_ev(r: np.ndarray, fps: float) -> EpisodeEvidence:
    """A one-pair episode with distance ``r`` (the gripper moving along x, the object still at the origin)."""
    T = r.size
    pos = np.zeros((T, 2, 3))
    pos[:, 0, 0] = r
    pos[:, 0, 2] = 0.5
    pos[:, 1, 2] = 0.5
    return EpisodeEvidence(T, fps, (("gripper", "object"),), r[:, None], ("gripper", "object"), pos)


def exemplars(decimals: int, fps: float = 30.0) -> list[dict[str, Any]]:
    """Few-shot exemplars of the canonical r_t patterns, generated from formulas with known labels."""
    out = []
    # approach (monotone closing, casual), near-contact plateau with micro-adjustments (precision),
    # retreat (monotone opening, casual)
    t = np.arange(60)
    r = np.where(
        t < 20, 0.45 - 0.42 * t / 20, np.where(t < 40, 0.03 + 0.004 * np.sin(t), 0.03 + 0.42 * (t - 40) / 19)
    )
    out.append(
        (
            "approach, near-contact plateau, retreat",
            r,
            [(0, 20, "casual"), (20, 40, "precision"), (40, 60, "casual")],
        )
    )
    # persistent far separation: casual throughout
    r2 = 0.6 + 0.05 * np.cos(np.arange(30) / 5)
    out.append(("persistent far separation", r2, [(0, 30, "casual")]))
    # fast transit, then a slow fine approach inside the near zone and a grasp plateau (precision)
    t3 = np.arange(50)
    r3 = np.where(t3 < 15, 0.5 - 0.36 * t3 / 15, np.where(t3 < 35, 0.14 - 0.11 * (t3 - 15) / 20, 0.03))
    out.append(("transit, fine approach, grasp", r3, [(0, 15, "casual"), (15, 50, "precision")]))
    shots = []
    for name, rr, labels in out:
        ev = _exemplar_ev(np.asarray(rr, float), fps)
        frames = list(range(0, ev.length, 5))
        shots.append(
            {
                "pattern": name,
                "frames": [frame_record(ev, f) for f in frames],
                "answer": {"segments": [{"start": a, "end": b, "label": lab} for a, b, lab in labels]},
            }
        )
    return _round(shots, decimals)


def policy_hints(rules: RulesParams) -> str:
    """The paper's policy hints, with the numbers the rules backend uses."""
    return (
        "Intent criteria: sustained near-contact plateaus (r_t below "
        f"{rules.near_contact:g} and flat, |dr/dt| below {rules.plateau_speed:g} per second) and low-variance "
        f"micro-adjustments, and fine approaches (r_t below {rules.near_zone:g} closing slowly) => precision; "
        "long approach or retreat (r_t changing monotonically) or persistent far separation (every r_t above "
        f"{rules.near_zone:g}) => casual. Stability: minimum segment length L_min={rules.l_min} frames; merge "
        f"same-label segments across gaps shorter than G_min={rules.g_min} frames; a label switch needs at least "
        f"{rules.hysteresis} consecutive frames (hysteresis); ignore micro-oscillations shorter than "
        f"L_micro={rules.l_micro} frames. Parsimony: prefer 3-{rules.max_segments} segments unless strong "
        "evidence suggests otherwise. Distances are in the data's units (metres for metric depth)."
    )


def build_messages(
    ev: EpisodeEvidence,
    episode: int,
    task: str | None,
    summary: dict[str, Any] | None,
    params: SeedLabelsParams,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The chat messages for one episode and what went into them (sizes, frames sent)."""
    llm = params.llm
    frames, data, stats = budgeted_frames(ev, llm.char_budget, llm.decimals)
    header = {
        "episode": episode,
        "frames": ev.length,
        "fps": ev.fps,
        "pairs": [f"{g}|{o}" for g, o in ev.pairs],
        "frames_sent": len(frames),
    }
    parts = [
        f"TASK: {task or 'unknown'}",
        "EPISODE: " + compact_json(header, llm.decimals),
        "VLM SUMMARY (chronological, from sampled frames): "
        + (compact_json(summary, llm.decimals) if summary else "none"),
        "POLICY HINTS: " + policy_hints(params.rules),
        "EXAMPLES (r_t patterns and their labels): "
        + compact_json(exemplars(llm.decimals, ev.fps), llm.decimals),
        "DATA (evenly sampled frames; t is the frame index; null = not observed): " + data,
        (
            'ANSWER: one JSON object {"segments": [{"start": int, "end": int, "label": "precision" | '
            f'"casual"}}, ...]}} with half-open frame ranges [start, end) over frames 0..{ev.length - 1} '
            f"(end at most {ev.length}), chronological and non-overlapping; every frame should be covered. "
            "JSON schema: " + json.dumps(answer_schema(ev.length), separators=(",", ":"))
        ),
    ]
    messages = [{"role": "system", "content": SYSTEM}, {"role": "user", "content": "\n\n".join(parts)}]
    stats["prompt_chars"] = sum(len(m["content"]) for m in messages)
    return messages, stats


# -- one episode ---------------------------------------------------------------------------------------------
def llm_segment(
    ev: EpisodeEvidence,
    episode: int,
    task: str | None,
    summary: dict[str, Any] | None,
    params: SeedLabelsParams,
    client: ChatClient,
) -> tuple[Segmentation, dict[str, Any]]:
    """Segment one episode with the LLM (module docstring); :class:`LlmError` when no answer is valid."""
    if not ev.has_relations:
        raise LlmError(f"episode {episode}: no valid gripper-object relation to show the LLM")
    messages, prompt = build_messages(ev, episode, task, summary, params)
    first_hash = client.prompt_sha256(messages)
    answer = ask_until_valid(
        messages,
        lambda ms, attempt: client.complete(ms, "llm", episode, attempt),
        lambda text: parse_answer(text, ev.length),
        AnswerError,
        params.llm.max_attempts,
        "answer",
        lambda text, exc: [
            {"role": "assistant", "content": text},
            {"role": "user", "content": RETRY.format(error=exc)},
        ],
    )
    segs, rec, attempt, errors = answer.value, answer.record, answer.attempt, answer.errors
    if segs is None:
        raise LlmError(
            f"episode {episode}: no valid answer from {client.endpoint.model} at {client.endpoint.base_url} after "
            f"{params.llm.max_attempts} attempt(s): " + "; ".join(errors)
        )
    segments, evidence, uncovered = segments_from_answer(ev, segs, params.rules)
    info = {
        "model": client.endpoint.model,
        "base_url": client.endpoint.base_url,
        "prompt_sha256": first_hash,
        "answer_prompt_sha256": rec["prompt_sha256"],
        "answer_sha256": rec.get("answer_sha256"),
        "cached": bool(rec.get("cached")),
        "attempts": attempt,
        "errors": errors,
        "answer_segments": len(segs),
        "gap_frames_filled": uncovered,
        "prompt": prompt,
    }
    note = (
        f"llm {client.endpoint.model} (prompt {first_hash[:12]}, attempt {attempt}); "
        f"{uncovered} uncovered frame(s) gap-filled by the rules post-processing"
    )
    seg = Segmentation(segments, evidence, "relations", note, {"llm": len(segs), "fill_gaps": len(segments)})
    return seg, info
