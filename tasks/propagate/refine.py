"""Post-transfer label refinement: a minimum segment length and event-aware boundaries.

    codes = absorb_short_runs(codes, forced, min_len)        # no run shorter than min_len frames
    events = signal_events(gripper, speed, fps, kinds)       # {kind: sorted event frames}
    moved = refine_boundaries(seed_b, mapped_b, seed_events, target_events, window)

Pure functions on arrays; :mod:`tasks.propagate.stage` applies them to target episodes only (a person's
seed labels are never changed).

**Minimum segment length.** A 2-frame casual span between two gripper-forced precision spans is a
sliver: RBD over it at factor 4 keeps at most one frame and says nothing. :func:`absorb_short_runs`
repeatedly takes the shortest run shorter than ``min_len``: an unforced run takes its neighbours'
label (it is absorbed); a run holding forced precision frames keeps its label and grows into its
casual neighbours until it is ``min_len`` long (forced precision wins over casual). Each step either
removes a run or makes a forced run long enough, so it terminates, and on return every run but an
episode shorter than ``min_len`` (one run) is at least ``min_len`` frames.

**Event-aware boundaries.** A person puts a boundary where something happens: the gripper starts to
close, the arm comes to rest. :func:`signal_events` finds such events in one episode, by kind:

* ``gripper``: onsets and ends of gripper command motions (the first and last candidate frame of each
  DBSCAN cluster of :func:`tasks.gripper.gripper_event_frames`);
* ``speed``: minima of the joint speed ``||Δq||`` smoothed over 0.1 s, with a prominence of at least
  a tenth of the episode's 95th-percentile speed;
* ``relation``: the frames where a gripper–object distance ``r_t`` (the relations stage's output,
  smoothed over 0.1 s, gaps interpolated) crosses a threshold, one kind per pair, threshold and
  direction (``relation left|cube <0.14``: coming closer than 0.14; ``>0.14``: moving away), so a seed
  boundary next to an approach snaps only to the same pair's approach in the target.

:func:`refine_boundaries` keeps, for every seed boundary ``b`` with an event ``e`` of a kind within
``window`` frames, the offset ``b - e``; in the target, the event of the same kind nearest to where
the mapping predicts it (``b' - (b - e)``), within ``window``, moves the boundary to ``e' + (b - e)``.
Boundaries without such a pair stay where the mapping put them. ``windows`` gives a kind its own
window (``propagate.event_windows_s``: a gripper onset, a joint-speed minimum and a relation crossing
need not be equally far from a person's boundary); a kind it does not name uses ``window``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from tasks.segments import CASUAL, PRECISION

EVENT_KINDS = ("gripper", "speed", "relation")
SPEED_SMOOTH_S = 0.1
SPEED_PROMINENCE = 0.1


def _runs(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    change = np.flatnonzero(np.diff(codes)) + 1
    return np.concatenate([[0], change]), np.concatenate([change, [codes.size]])


def absorb_short_runs(codes: np.ndarray, forced: np.ndarray, min_len: int) -> np.ndarray:
    """Codes with no run shorter than ``min_len`` frames (module docstring); ``forced`` frames stay precision."""
    out = np.array(codes, dtype=np.int8, copy=True)
    forced = np.asarray(forced, dtype=bool)
    if min_len <= 1 or out.size <= min_len:
        return out
    while True:
        starts, ends = _runs(out)
        lengths = ends - starts
        short = np.flatnonzero(lengths < min_len)
        if short.size == 0:
            return out
        r = int(short[np.argmin(lengths[short])])
        a, b = int(starts[r]), int(ends[r])
        if not forced[a:b].any():
            # Absorbed: both neighbours carry the other label (two labels), so flipping joins them.
            out[a:b] = CASUAL if out[a] == PRECISION else PRECISION
            continue
        # Forced precision too short: grow it into its casual neighbours, both sides alike.
        need = min_len - (b - a)
        left_room, right_room = a, out.size - b
        take_left = min(left_room, (need + 1) // 2)
        take_right = min(right_room, need - take_left)
        take_left = min(left_room, need - take_right)
        out[a - take_left : b + take_right] = PRECISION


# -- events -----------------------------------------------------------------------------------------
def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1 or x.size < n:
        return x
    k = np.ones(n) / n
    pad = n // 2
    return np.convolve(np.pad(x, (pad, n - 1 - pad), mode="edge"), k, mode="valid")


def speed_minima(state: np.ndarray, fps: float) -> np.ndarray:
    """Frames where the smoothed joint speed ``||Δq||`` has a prominent local minimum (module docstring)."""
    from scipy.signal import find_peaks

    q = np.asarray(state, dtype=np.float64)
    if q.shape[0] < 3:
        return np.zeros(0, dtype=np.int64)
    speed = np.r_[0.0, np.linalg.norm(np.diff(q, axis=0), axis=1)]
    s = _smooth(speed, max(1, round(SPEED_SMOOTH_S * fps)))
    scale = float(np.percentile(s, 95))
    if scale <= 0:
        return np.zeros(0, dtype=np.int64)
    peaks, _ = find_peaks(-s, prominence=SPEED_PROMINENCE * scale)
    return peaks.astype(np.int64)


def _fill_gaps(x: np.ndarray) -> np.ndarray | None:
    """``x`` with NaN runs linearly interpolated (held at the ends); ``None`` when nothing is finite."""
    ok = np.isfinite(x)
    if not ok.any():
        return None
    if ok.all():
        return x
    idx = np.arange(x.size)
    return np.interp(idx, idx[ok], x[ok])


def relation_crossings(
    distances: Mapping[str, np.ndarray], thresholds: Sequence[float], fps: float
) -> dict[str, np.ndarray]:
    """Threshold crossings of each pair's ``r_t``, by ``relation PAIR <T`` (closer) / ``>T`` (away)."""
    out: dict[str, np.ndarray] = {}
    n = max(1, round(SPEED_SMOOTH_S * fps))
    for pair, r in sorted(distances.items()):
        x = _fill_gaps(np.asarray(r, dtype=np.float64))
        if x is None or x.size < 2:
            continue
        s = _smooth(x, n)
        for thr in thresholds:
            below = s < thr
            f = np.flatnonzero(np.diff(below.astype(np.int8))) + 1
            out[f"relation {pair} <{thr:g}"] = f[below[f]].astype(np.int64)
            out[f"relation {pair} >{thr:g}"] = f[~below[f]].astype(np.int64)
    return out


def gripper_onsets(gripper: np.ndarray, lookahead: int, threshold: float, eps: float) -> np.ndarray:
    """First and last candidate frame of every gripper-motion cluster (:mod:`tasks.gripper`)."""
    from tasks.gripper import gripper_event_frames, gripper_event_windows

    frames = gripper_event_frames(gripper, lookahead, threshold)
    windows = gripper_event_windows(frames, int(np.asarray(gripper).shape[0]), eps, 1, 0)
    return np.unique(np.asarray([f for a, b in windows for f in (a, b - 1)], dtype=np.int64))


def signal_events(
    kinds: Sequence[str],
    fps: float,
    gripper: np.ndarray | None = None,
    state: np.ndarray | None = None,
    lookahead: int = 4,
    threshold: float = 0.03,
    eps: float = 3.0,
    distances: Mapping[str, np.ndarray] | None = None,
    relation_thresholds: Sequence[float] = (0.14,),
) -> dict[str, np.ndarray]:
    """Sorted event frames of one episode for each asked-for kind (module docstring); ``relation``
    gives one key per pair, threshold and direction (:func:`relation_crossings`)."""
    out: dict[str, np.ndarray] = {}
    for kind in kinds:
        if kind == "gripper" and gripper is not None and np.asarray(gripper).size:
            out[kind] = gripper_onsets(gripper, lookahead, threshold, eps)
        elif kind == "speed" and state is not None:
            out[kind] = speed_minima(state, fps)
        elif kind == "relation" and distances:
            out.update(relation_crossings(distances, relation_thresholds, fps))
        elif kind not in EVENT_KINDS:
            raise ValueError(f"unknown boundary event kind {kind!r}; choose from {list(EVENT_KINDS)}")
    return out


def _nearest(events: np.ndarray, x: float, window: int) -> int | None:
    if events.size == 0:
        return None
    i = int(np.argmin(np.abs(events - x)))
    return int(events[i]) if abs(int(events[i]) - x) <= window else None


def event_kind(key: str) -> str:
    """The kind of an event key: ``relation left|cube <0.14`` is a ``relation`` event."""
    return key.split(" ", 1)[0]


def refine_boundary(
    seed_b: int,
    mapped_b: int,
    seed_events: Mapping[str, np.ndarray],
    target_events: Mapping[str, np.ndarray],
    window: int,
    tk: int,
    windows: Mapping[str, int] | None = None,
) -> int:
    """``mapped_b`` moved to the target event matching the seed boundary's nearest event (module
    docstring); ``windows``: a window per event kind, ``window`` for the kinds it does not name."""
    best: tuple[int, str, int, int] | None = None
    for kind, ev in seed_events.items():
        w = window if windows is None else windows.get(event_kind(kind), window)
        e = _nearest(ev, seed_b, w)
        if e is not None and kind in target_events and (best is None or abs(seed_b - e) < best[0]):
            best = (abs(seed_b - e), kind, e, w)
    if best is None:
        return mapped_b
    _, kind, e, w = best
    offset = seed_b - e
    e_t = _nearest(target_events[kind], mapped_b - offset, w)
    if e_t is None:
        return mapped_b
    return int(np.clip(e_t + offset, 1, tk - 1))
