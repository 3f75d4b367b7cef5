"""The deterministic ``rules`` segmenter: the paper's policy hints (§A), applied literally.

    segment_episode(EpisodeEvidence(...), RulesParams()) -> Segmentation   # pure, no I/O

1. **Frame evidence** (:func:`relation_evidence`, intent criteria). Per frame, from each gripper–object
   distance ``r_t(g, o)`` (moving average over ``smoothing`` frames), its rate ``dr/dt`` and the
   gripper's speed ``s``:

   * precision — a *fine approach*: some ``r < near_zone`` closing at ``plateau_speed < -dr/dt <
     transit_speed`` (faster closing is transit);
   * else casual — a *retreat*: some ``dr/dt > separate_speed`` with the gripper itself moving away
     from the object at least that fast (an object shifting in an opening gripper is no retreat); or
     *transit*: some gripper with ``s >= slow_speed``;
   * else precision — *micro-adjustments on a near-contact plateau*: some pair with ``r < near_contact``
     and ``|dr/dt| < plateau_speed`` whose gripper moves slowly and steadily (``static_speed <= s <
     slow_speed``, ``|ds/dt| < steady_accel``) while another relation still closes (``-dr/dt >
     plateau_speed``: the held object is being brought to its target);
   * else casual — *persistent far separation*: every valid ``r >= near_zone``;
   * else neutral — nothing moves enough to tell (a static hold, a grasp, a rest);
   * unknown where no distance is valid (missing detections).

   Speeds come from the entities' ``center_3d`` (``positions``); without positions only the
   ``r_t``-based rules apply.

2. **Stability.** :func:`apply_hysteresis` (a label switches only after ``hysteresis`` consecutive
   frames of the other label), :func:`merge_short_gaps` (same-label segments across neutral/unknown
   gaps shorter than ``g_min`` are joined), :func:`fill_gaps` (see 4), :func:`absorb_short_runs` with
   ``l_micro`` (micro-oscillations) and then with ``l_min`` (minimum segment length).

3. **Parsimony** (:func:`enforce_parsimony`). While there are more than ``max_segments`` segments, the
   segment with the least own-label evidence is merged into its neighbours, unless every remaining
   segment has at least ``strong_evidence`` frames of own-label evidence (strong evidence wins).

4. **Gap filling** (:func:`fill_gaps`, the paper's deterministic post-processing). A neutral or unknown
   gap between two segments is given to its neighbours with a single split point, chosen to agree best
   with the local ``r_t`` trend: frames with evidence vote for the neighbour of their label, unknown
   frames vote by the evidence of ``r_t`` interpolated linearly across the gap, and neutral (flat,
   static) frames vote for the *preceding* segment — a plateau continues the intent that led into it.
   Ties extend the preceding segment. A gap at either end of the episode extends its only neighbour.

Proprioception only (:func:`proprio_evidence`, when there are no relations): the gripper events stand
in for contact. Precision inside a gripper-event window (paper §C; ``gripper.max_event_s`` drops slow
continuous drifts) and where the arm is slow (joint speed below ``proprio_slow`` x the episode's 90th
percentile) within ``event_context`` frames of one; casual farther than ``event_context`` from every
event (reaching, carrying, resting: no interaction); neutral otherwise (fast motion next to an event).
The same stability, parsimony and gap rules follow.

An episode shorter than ``l_min`` frames is one precision segment (the conservative label: precision
spans are accelerated least), with a note saying why.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tasks.errors import InputError
from tasks.gripper import gripper_forcing_windows
from tasks.params import GripperParams, RulesParams
from tasks.segments import CASUAL, PRECISION, Segment, codes_to_segments

NEUTRAL = -2
"""Evidence code: the frame is known but says neither casual nor precision."""
UNKNOWN = -1
"""Evidence code: no valid relation at the frame."""


@dataclass(frozen=True)
class EpisodeEvidence:
    """What the segmenter sees of one episode (arrays are per frame, ``T`` rows).

    ``distances`` is ``(T, P)`` for the pairs ``pairs`` (``(gripper, object)``), NaN where invalid;
    ``positions`` is ``(T, E, 3)`` ``center_3d`` of ``entities`` (NaN where unseen), used for speeds and
    for telling who moves. Both come from the selected camera at each frame. ``joint_speed`` (``(T,)``)
    and ``gripper_command`` (``(T, k)``, normalised) are proprioception, for the fallback.
    """

    length: int
    fps: float
    pairs: tuple[tuple[str, str], ...] = ()
    distances: np.ndarray | None = None
    entities: tuple[str, ...] = ()
    positions: np.ndarray | None = None
    joint_speed: np.ndarray | None = None
    gripper_command: np.ndarray | None = None
    camera_switch: np.ndarray | None = None
    """``(T,)`` bool, true where the selected camera differs from the previous frame's (rates not valid)."""

    @property
    def has_relations(self) -> bool:
        return self.distances is not None and bool(np.isfinite(self.distances).any())


@dataclass
class Segmentation:
    segments: list[Segment]
    evidence: np.ndarray
    """Per-frame evidence codes (0 casual, 1 precision, -2 neutral, -1 unknown)."""
    source: str
    """``relations`` or ``proprioception``."""
    note: str
    steps: dict[str, int] = field(default_factory=dict)
    """Number of segments after each rule (for provenance)."""


# -- signals ------------------------------------------------------------------------------------------------
def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Centred NaN-aware moving average along axis 0; NaN stays NaN (unknown is never invented)."""
    x = np.asarray(x, dtype=float)
    if window <= 1 or x.shape[0] == 0:
        return x.copy()
    half = window // 2
    ok = np.isfinite(x)
    vals = np.where(ok, x, 0.0)
    pad = [(half, half)] + [(0, 0)] * (x.ndim - 1)
    cs = np.cumsum(np.pad(vals, pad), axis=0)
    cn = np.cumsum(np.pad(ok.astype(float), pad), axis=0)
    zero = np.zeros((1, *x.shape[1:]))
    cs, cn = np.concatenate([zero, cs]), np.concatenate([zero, cn])
    w = 2 * half + 1
    s = cs[w:] - cs[:-w]
    n = cn[w:] - cn[:-w]
    out = np.where(n > 0, s / np.maximum(n, 1), np.nan)
    out[~ok] = np.nan
    return out


def rate(x: np.ndarray, fps: float, half: int, breaks: np.ndarray | None = None) -> np.ndarray:
    """Central difference ``(x[t+h] - x[t-h]) / (2h) * fps`` along axis 0 (one-sided at the ends).

    NaN where either end is NaN, or where a camera switch (``breaks``) lies inside the window.
    """
    x = np.asarray(x, dtype=float)
    T = x.shape[0]
    h = max(1, half)
    idx = np.arange(T)
    lo, hi = np.clip(idx - h, 0, T - 1), np.clip(idx + h, 0, T - 1)
    span = np.maximum(hi - lo, 1).reshape((-1,) + (1,) * (x.ndim - 1))
    out = (x[hi] - x[lo]) / span * fps
    if T < 2:
        out[:] = np.nan
    if breaks is not None and breaks.any():
        c = np.cumsum(np.asarray(breaks, bool))
        crossed = c[hi] != c[lo]
        out[crossed] = np.nan
    return out


# -- evidence -----------------------------------------------------------------------------------------------
def relation_evidence(ev: EpisodeEvidence, rules: RulesParams) -> np.ndarray:
    """Per-frame evidence codes from gripper–object relations (module docstring, step 1)."""
    assert ev.distances is not None
    T, P = ev.distances.shape
    w, h = rules.smoothing, rules.smoothing // 2
    r = moving_average(ev.distances, w)  # (T, P)
    dr = rate(r, ev.fps, h, ev.camera_switch)
    nan = np.full((T, P), np.nan)
    speed = accel = away = nan
    grippers = sorted({g for g, _ in ev.pairs})
    if ev.positions is not None and all(g in ev.entities for g in grippers):
        pos = moving_average(ev.positions.reshape(T, -1), w).reshape(ev.positions.shape)
        vel = rate(pos, ev.fps, h, ev.camera_switch)  # (T, E, 3)
        ent_speed = np.linalg.norm(vel, axis=-1)
        ent_accel = np.abs(rate(moving_average(ent_speed, w), ev.fps, h, ev.camera_switch))
        gi = [ev.entities.index(g) for g, _ in ev.pairs]
        speed, accel = ent_speed[:, gi], ent_accel[:, gi]
        if all(o in ev.entities for _, o in ev.pairs):
            oi = [ev.entities.index(o) for _, o in ev.pairs]
            diff = pos[:, gi] - pos[:, oi]
            unit = diff / np.linalg.norm(diff, axis=-1, keepdims=True)
            away = np.einsum("tpk,tpk->tp", vel[:, gi], unit)  # the gripper's own speed away from the object
        transit = (ent_speed[:, [ev.entities.index(g) for g in grippers]] >= rules.slow_speed).any(axis=1)
    else:
        transit = np.zeros(T, bool)
    with np.errstate(invalid="ignore"):
        closing = -dr
        fine_approach = (
            (r < rules.near_zone) & (closing > rules.plateau_speed) & (closing < rules.transit_speed)
        )
        plateau = (r < rules.near_contact) & (np.abs(dr) < rules.plateau_speed)
        steady = (speed >= rules.static_speed) & (speed < rules.slow_speed) & (accel < rules.steady_accel)
        # Micro-adjustments: holding (a flat near-contact r_t), moving slowly and steadily, while another
        # relation still closes (the held object is being brought to its target). A hold that only settles
        # after a retreat closes nothing.
        micro = (plateau & steady).any(axis=1) & (closing > rules.plateau_speed).any(axis=1)
        # A retreat is the gripper itself moving away (an object shifting in an opening gripper is not).
        leaving = np.where(np.isfinite(away), away > rules.separate_speed, True)
        retreat = (dr > rules.separate_speed) & leaving
        valid = np.isfinite(r)
        far = valid.any(axis=1) & np.where(valid, r >= rules.near_zone, True).all(axis=1)
    # Precedence: fine approach > retreat / transit > micro-adjustment > far separation > neutral.
    codes = np.full(T, NEUTRAL, dtype=np.int8)
    codes[far] = CASUAL
    codes[micro] = PRECISION
    codes[retreat.any(axis=1) | transit] = CASUAL
    codes[fine_approach.any(axis=1)] = PRECISION
    codes[~valid.any(axis=1)] = UNKNOWN
    return codes


def proprio_evidence(ev: EpisodeEvidence, rules: RulesParams, gripper: GripperParams) -> np.ndarray:
    """Per-frame evidence from joint speed and gripper events only (the no-perception fallback)."""
    T = ev.length
    codes = np.full(T, NEUTRAL, dtype=np.int8)
    near_event = np.zeros(T, bool)
    in_event = np.zeros(T, bool)
    if ev.gripper_command is not None:
        for a, b in gripper_forcing_windows(ev.gripper_command, gripper, ev.fps):
            in_event[a:b] = True
            near_event[max(0, a - rules.event_context) : min(T, b + rules.event_context)] = True
    codes[~near_event] = CASUAL
    if ev.joint_speed is not None and np.isfinite(ev.joint_speed).any():
        s = moving_average(ev.joint_speed, rules.smoothing)
        ref = np.nanpercentile(s, 90)
        slow = s < rules.proprio_slow * ref if ref > 0 else np.ones(T, bool)
        codes[slow & near_event] = PRECISION
    codes[in_event] = PRECISION
    return codes


# -- stability rules -------------------------------------------------------------------------------------
def runs(codes: np.ndarray) -> list[tuple[int, int, int]]:
    """Maximal runs ``(start, end, code)`` of equal codes (gaps included)."""
    codes = np.asarray(codes)
    if codes.size == 0:
        return []
    change = np.flatnonzero(np.diff(codes)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [codes.size]])
    return [(int(a), int(b), int(codes[a])) for a, b in zip(starts, ends, strict=True)]


def apply_hysteresis(codes: np.ndarray, k: int) -> np.ndarray:
    """A label switches only after ``k`` consecutive frames of the other label; shorter runs take the current one.

    Neutral/unknown frames (codes < 0) are left as they are and interrupt a run. The initial label is
    that of the first labelled run at least ``k`` long (else of the first labelled run).
    """
    out = np.array(codes, dtype=np.int8, copy=True)
    labelled = [r for r in runs(out) if r[2] >= 0]
    if not labelled:
        return out
    state = next((c for a, b, c in labelled if b - a >= k), labelled[0][2])
    for a, b, c in labelled:
        if c == state:
            continue
        if b - a >= k:
            state = c
        else:
            out[a:b] = state
    return out


def merge_short_gaps(codes: np.ndarray, g_min: int) -> np.ndarray:
    """Join same-label segments across neutral/unknown gaps shorter than ``g_min`` frames."""
    out = np.array(codes, dtype=np.int8, copy=True)
    for a, b, gap in runs((out < 0).astype(np.int8)):  # neutral and unknown frames form one gap together
        if gap and a > 0 and b < out.size and b - a < g_min and out[a - 1] == out[b]:
            out[a:b] = out[a - 1]
    return out


def fill_gaps(codes: np.ndarray, gap_votes: np.ndarray | None = None) -> np.ndarray:
    """Give every neutral/unknown gap to its neighbours with one split point (module docstring, step 4).

    ``gap_votes`` holds, per frame, the label a frame votes for (0/1) or ``NEUTRAL`` (votes for the
    preceding segment); when omitted, ``codes`` itself is used (gap frames then all vote neutral).
    A sequence with no label at all becomes precision.
    """
    out = np.array(codes, dtype=np.int8, copy=True)
    votes = np.asarray(gap_votes if gap_votes is not None else codes)
    if not (out >= 0).any():
        out[:] = PRECISION
        return out
    gap_runs = runs((out < 0).astype(np.int8))  # neutral and unknown frames form one gap together
    for a, b, c in gap_runs:
        if not c:
            continue
        left = int(out[a - 1]) if a > 0 else None
        right = int(out[b]) if b < out.size else None
        if left is None or right is None or left == right:
            out[a:b] = left if left is not None else right  # type: ignore[assignment]
            continue
        v = votes[a:b]
        # cost(k): frames [a, a+k) go left, [a+k, b) go right.
        to_left_cost = np.concatenate([[0], np.cumsum(v == right)])  # right-voters sent left
        wrong_right = (v == left) | (v < 0)  # left-voters and neutral frames sent right
        to_right_cost = np.concatenate([np.cumsum(wrong_right[::-1])[::-1], [0]])
        cost = to_left_cost + to_right_cost
        k = int(np.flatnonzero(cost == cost.min())[-1])  # ties extend the preceding segment
        out[a : a + k] = left
        out[a + k : b] = right
    return out


def absorb_short_runs(codes: np.ndarray, min_len: int) -> np.ndarray:
    """Relabel runs shorter than ``min_len`` to their neighbours' label, shortest first (earliest on ties).

    Expects a full labelling (no gaps). Used for micro-oscillations (``l_micro``) and for the minimum
    segment length (``l_min``). A single run is always kept, whatever its length.
    """
    out = np.array(codes, dtype=np.int8, copy=True)
    while True:
        rs = runs(out)
        if len(rs) <= 1:
            return out
        short = [(b - a, a, i) for i, (a, b, _) in enumerate(rs) if b - a < min_len]
        if not short:
            return out
        _, _, i = min(short)
        a, b, _ = rs[i]
        neighbour = rs[i - 1][2] if i > 0 else rs[i + 1][2]
        out[a:b] = neighbour


def own_evidence(codes: np.ndarray, evidence: np.ndarray) -> list[int]:
    """Per run of ``codes``: the number of its frames whose evidence equals its label."""
    return [int((evidence[a:b] == c).sum()) for a, b, c in runs(codes)]


def enforce_parsimony(codes: np.ndarray, evidence: np.ndarray, max_segments: int, strong: int) -> np.ndarray:
    """Merge the weakest segments away while there are more than ``max_segments`` and a weak one exists."""
    out = np.array(codes, dtype=np.int8, copy=True)
    while True:
        rs = runs(out)
        if len(rs) <= max_segments:
            return out
        support = own_evidence(out, evidence)
        weak = [(support[i], b - a, a, i) for i, (a, b, _) in enumerate(rs) if support[i] < strong]
        if not weak:
            return out
        *_, i = min(weak)
        a, b, _ = rs[i]
        out[a:b] = rs[i - 1][2] if i > 0 else rs[i + 1][2]


# -- the segmenter --------------------------------------------------------------------------------------
def _gap_votes(ev: EpisodeEvidence, evidence: np.ndarray, rules: RulesParams) -> np.ndarray:
    """Votes for gap filling: evidence where known; for unknown frames, evidence of interpolated r_t."""
    votes = evidence.copy()
    unknown = evidence == UNKNOWN
    if not unknown.any() or ev.distances is None:
        return votes
    t = np.arange(ev.length)
    filled = np.array(ev.distances, dtype=float, copy=True)
    for j in range(filled.shape[1]):
        ok = np.isfinite(filled[:, j])
        if ok.sum() >= 2:
            filled[~ok, j] = np.interp(t[~ok], t[ok], filled[ok, j])
    interp = relation_evidence(
        EpisodeEvidence(ev.length, ev.fps, ev.pairs, filled, camera_switch=ev.camera_switch), rules
    )
    votes[unknown] = interp[unknown]
    votes[votes == UNKNOWN] = NEUTRAL
    return votes


def segment_codes(
    evidence: np.ndarray, rules: RulesParams, gap_votes: np.ndarray | None = None
) -> tuple[np.ndarray, dict[str, int]]:
    """Apply the stability, gap-filling and parsimony rules to per-frame evidence; a full labelling."""
    steps: dict[str, int] = {}

    def count(name: str, c: np.ndarray) -> None:
        steps[name] = sum(1 for r in runs(c) if r[2] >= 0)

    codes = apply_hysteresis(evidence, rules.hysteresis)
    count("hysteresis", codes)
    codes = merge_short_gaps(codes, rules.g_min)
    count("merge_gaps", codes)
    codes = fill_gaps(codes, gap_votes if gap_votes is not None else evidence)
    count("fill_gaps", codes)
    codes = absorb_short_runs(codes, rules.l_micro)
    count("micro", codes)
    codes = absorb_short_runs(codes, rules.l_min)
    count("min_length", codes)
    codes = enforce_parsimony(codes, evidence, rules.max_segments, rules.strong_evidence)
    count("parsimony", codes)
    return codes, steps


def segment_episode(
    ev: EpisodeEvidence, rules: RulesParams, gripper: GripperParams | None = None
) -> Segmentation:
    """Segment one episode (pure): relations when it has any valid one, else proprioception."""
    n = ev.length
    if n <= 0:
        raise InputError(f"segment_episode: episode length {n}; expected at least one frame")
    if n < rules.l_min:
        note = f"episode of {n} frames is shorter than l_min={rules.l_min}: one precision segment"
        src = "relations" if ev.has_relations else "proprioception"
        return Segmentation([Segment(0, n, "precision")], np.full(n, NEUTRAL, np.int8), src, note)
    if ev.has_relations:
        evidence = relation_evidence(ev, rules)
        votes = _gap_votes(ev, evidence, rules)
        source, note = "relations", "rules on gripper-object relations r_t"
    else:
        if ev.joint_speed is None and ev.gripper_command is None:
            raise InputError("segment_episode: no valid relation and no proprioception to segment from")
        evidence = proprio_evidence(ev, rules, gripper or GripperParams())
        votes = evidence
        source, note = (
            "proprioception",
            "rules on proprioception only (gripper events, speed profile); no relations",
        )
    codes, steps = segment_codes(evidence, rules, votes)
    segments = codes_to_segments(codes)
    return Segmentation(segments, evidence, source, note, steps)
