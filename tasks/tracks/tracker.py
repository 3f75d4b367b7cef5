"""Multi-entity tracking logic of the ``grounded_sam2`` backend, independent of the models (paper §A).

    tracker = MultiTracker(entities, segmenter, detector, params.grounded_sam2, keyframes_by_frame)
    for t, image in frames:
        for obs in tracker.process(t, image):   # one Observation per entity, in entity order
            ...

The detector (Grounding DINO) and the segmenter (SAM2 video propagation) are behind two small
protocols (:class:`Detector`, :class:`Segmenter`), so the rules below are tested on synthetic masks.
At each frame, in this order:

1. **Keyframes** (user boxes or point groups) override the tracker for their entity. A keyframe is
   associated with the live track it overlaps best (box IoU with the track's last box; for points, the
   fraction of positive points inside its last mask), if that reaches ``iou_match``:

   * the entity's own track → *refine*: the prompt is added as extra conditioning, the id is kept;
   * another entity's track → *relabel*: that track was following this entity's object under the wrong
     label; its id and memory move to this entity, and the other entity becomes pending (to be found
     again by detection) — IoU association propagates the user's label to the tracker's id;
   * no track → *init*: a fresh track (new id, empty memory) from the prompt.

2. **Detection** runs on the first frame and then every ``redetect_every`` frames while some entity is
   pending (never found) or lost. Boxes are assigned to entities one-to-one (Hungarian, on the
   per-entity phrase scores, kept from ``box_threshold``). A pending or lost entity is (re)initialised
   from its box unless the box overlaps another entity's live track by ``iou_match`` (the detector is
   then seeing that object, and a second track on it would duplicate it). Live tracks are never
   replaced by a detection; agreement is only counted.

3. **Propagation** of every live track to the frame (one segmenter step each).

4. **Keep-alive.** A track without a mask (area below ``min_area``) is in *outage*: for up to
   ``keep_alive`` frames it keeps its id, and its last geometry is held (``source = keep_alive``);
   after that it is *lost* (null geometry) until it reappears or re-detection recovers it.

Track ids are unique within an episode and camera; an entity with no track has id ``-1``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from scipy.optimize import linear_sum_assignment

from tasks.params import GroundedSam2Params
from tasks.tracks.keyframes import Keyframe
from tasks.tracks.masks import MaskGeometry, box_iou, geometry, points_inside

Status = Literal["pending", "active", "outage", "lost"]
NO_TRACK = -1


@dataclass(frozen=True)
class Prompt:
    """A segmenter prompt: a box (xyxy) or a point group with labels (1 foreground, 0 background)."""

    box: tuple[float, float, float, float] | None = None
    points: tuple[tuple[float, float], ...] | None = None
    labels: tuple[int, ...] | None = None

    @classmethod
    def of(cls, kf: Keyframe) -> Prompt:
        if kf.box is not None:
            return cls(box=kf.box)
        return cls(points=kf.points, labels=kf.point_labels)


@dataclass(frozen=True)
class Detections:
    boxes: np.ndarray
    """``(N, 4)`` xyxy boxes in pixels of the original frame."""
    scores: np.ndarray
    """``(N, E)`` score of each box for each entity (in the tracker's entity order), in [0, 1]."""


class Detector(Protocol):
    def detect(self, image: np.ndarray) -> Detections: ...


class Segmenter(Protocol):
    def start_frame(self, frame_index: int, image: np.ndarray) -> None:
        """Make ``image`` the current frame (called once per frame before any other call)."""

    def open(self, frame_index: int, prompt: Prompt) -> Any:
        """A new track with empty memory, conditioned on ``prompt`` at this frame; returns its handle."""

    def refine(self, handle: Any, frame_index: int, prompt: Prompt) -> None:
        """Add ``prompt`` as conditioning of an existing track at this frame."""

    def step(self, handles: Sequence[Any], frame_index: int) -> list[tuple[np.ndarray, float]]:
        """Each track's ``(mask (H, W) bool, score)`` at the current frame."""

    def close(self, handle: Any) -> None:
        """Drop a track and its memory."""


@dataclass
class TrackState:
    entity: str
    track_id: int = NO_TRACK
    handle: Any = None
    last: MaskGeometry | None = None
    last_mask: np.ndarray | None = None
    outage: int = 0

    def status(self, keep_alive: int) -> Status:
        if self.handle is None:
            return "pending"
        if self.outage == 0:
            return "active"
        return "outage" if self.outage <= keep_alive else "lost"

    @property
    def box(self) -> np.ndarray | None:
        return None if self.last is None else np.asarray(self.last.bbox, float)


@dataclass(frozen=True)
class Action:
    kind: Literal["init", "refine", "relabel"]
    entity: str
    prompt: Prompt
    origin: Literal["detection", "keyframe"]
    reason: str
    from_entity: str | None = None
    """``relabel``: the entity whose track this keyframe takes over."""


@dataclass(frozen=True)
class Observation:
    entity: str
    track_id: int
    status: Status
    source: Literal["grounded_sam2", "keyframe", "keep_alive"]
    geometry: MaskGeometry | None
    mask: np.ndarray | None
    """The mask at this frame (``None`` when held or lost)."""
    score: float | None


# -- association -------------------------------------------------------------------------------------
def assign_entities(det: Detections, threshold: float) -> dict[int, tuple[np.ndarray, float]]:
    """One box per entity and one entity per box, maximising the total score; ``{entity_index: (box, score)}``.

    Pairs scoring below ``threshold`` are dropped (an entity may get no box).
    """
    scores = np.asarray(det.scores, float)
    if scores.size == 0:
        return {}
    s = np.where(scores >= threshold, scores, 0.0)  # (N, E)
    rows, cols = linear_sum_assignment(-s)
    return {
        int(e): (np.asarray(det.boxes[n], float), float(scores[n, e]))
        for n, e in zip(rows, cols, strict=True)
        if s[n, e] > 0
    }


def prompt_overlap(prompt: Prompt, state: TrackState) -> float:
    """How well a prompt matches a track's last mask: box IoU, or fraction of positive points inside."""
    if state.last is None:
        return 0.0
    if prompt.box is not None:
        return float(box_iou(np.asarray(prompt.box), np.asarray(state.last.bbox))[0, 0])
    if state.last_mask is None or prompt.points is None:
        return 0.0
    return points_inside(np.asarray(prompt.points), np.asarray(prompt.labels), state.last_mask)


def plan_keyframe(
    states: Mapping[str, TrackState], kf: Keyframe, iou_match: float, keep_alive: int
) -> Action:
    """What a keyframe does (module docstring, step 1)."""
    prompt = Prompt.of(kf)
    best, best_score = None, 0.0
    for s in states.values():
        if s.status(keep_alive) in ("active", "outage"):
            score = prompt_overlap(prompt, s)
            if score > best_score:
                best, best_score = s, score
    if best is None or best_score < iou_match:
        return Action("init", kf.entity, prompt, "keyframe", "keyframe: no live track matches")
    if best.entity == kf.entity:
        return Action("refine", kf.entity, prompt, "keyframe", f"keyframe refines track {best.track_id}")
    return Action(
        "relabel",
        kf.entity,
        prompt,
        "keyframe",
        f"keyframe: track {best.track_id} labelled {best.entity!r} follows {kf.entity!r}",
        from_entity=best.entity,
    )


def plan_redetection(
    states: Mapping[str, TrackState],
    entities: Sequence[str],
    assigned: Mapping[int, tuple[np.ndarray, float]],
    iou_match: float,
    keep_alive: int,
    skip: set[str] = frozenset(),  # type: ignore[assignment]
) -> tuple[list[Action], dict[str, int]]:
    """Actions from one detection pass (module docstring, step 2) and counts of what happened."""
    actions: list[Action] = []
    counts = {"confirmed": 0, "disagreed": 0, "ambiguous": 0}
    for e_idx, (box, score) in sorted(assigned.items()):
        entity = entities[e_idx]
        if entity in skip:
            continue
        s = states[entity]
        status = s.status(keep_alive)
        if status in ("active", "outage"):
            if s.box is not None and box_iou(box, s.box)[0, 0] >= iou_match:
                counts["confirmed"] += 1
            else:
                counts["disagreed"] += 1
            continue
        others = [
            o.box
            for o in states.values()
            if o is not s and o.status(keep_alive) in ("active", "outage") and o.box is not None
        ]
        if any(box_iou(box, b)[0, 0] >= iou_match for b in others):
            counts["ambiguous"] += 1
            continue
        reason = (
            f"first detection (score {score:.2f})"
            if status == "pending" and s.track_id == NO_TRACK
            else f"re-detection after {s.outage}-frame outage (score {score:.2f})"
        )
        actions.append(
            Action("init", entity, Prompt(box=tuple(float(x) for x in box)), "detection", reason)  # type: ignore[arg-type]
        )
    return actions, counts


# -- the tracker ---------------------------------------------------------------------------------------
@dataclass
class TrackerStats:
    detections_run: int = 0
    inits: int = 0
    reinits: int = 0
    keyframe_inits: int = 0
    keyframe_refines: int = 0
    keyframe_relabels: int = 0
    confirmed: int = 0
    disagreed: int = 0
    ambiguous: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    """Label-to-track-id events: ``{frame, entity, track_id, event, reason}``."""

    def as_dict(self, history: bool = False) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "history"}
        if history:
            d["history"] = list(self.history)
        return d


class MultiTracker:
    """Label-to-track-id mapping with IoU association, keep-alive and periodic re-detection."""

    def __init__(
        self,
        entities: Sequence[str],
        segmenter: Segmenter,
        detector: Detector | None,
        params: GroundedSam2Params,
        keyframes: Mapping[int, list[Keyframe]] | None = None,
    ) -> None:
        if len(set(entities)) != len(entities):
            raise ValueError(f"entity names must be unique, got {list(entities)}")
        self.entities = list(entities)
        self.segmenter = segmenter
        self.detector = detector
        self.params = params
        self.keyframes = dict(keyframes or {})
        self.states = {e: TrackState(e) for e in self.entities}
        self.stats = TrackerStats()
        self._next_id = 0
        self._first: int | None = None

    # -- bookkeeping -------------------------------------------------------------------------------
    def _status(self, s: TrackState) -> Status:
        return s.status(self.params.keep_alive)

    def _event(self, frame: int, entity: str, track_id: int, event: str, reason: str) -> None:
        self.stats.history.append(
            {"frame": frame, "entity": entity, "track_id": track_id, "event": event, "reason": reason}
        )

    def _open(self, t: int, s: TrackState, prompt: Prompt) -> None:
        if s.handle is not None:
            self.segmenter.close(s.handle)
        s.handle = self.segmenter.open(t, prompt)
        s.track_id = self._next_id
        self._next_id += 1
        s.outage = 0

    def _apply(self, t: int, a: Action) -> None:
        s = self.states[a.entity]
        if a.kind == "init":
            was = s.track_id
            self._open(t, s, a.prompt)
            if a.origin == "keyframe":
                self.stats.keyframe_inits += 1
            elif was == NO_TRACK:
                self.stats.inits += 1
            else:
                self.stats.reinits += 1
            self._event(t, a.entity, s.track_id, "init", a.reason)
        elif a.kind == "refine":
            self.segmenter.refine(s.handle, t, a.prompt)
            self.stats.keyframe_refines += 1
            self._event(t, a.entity, s.track_id, "refine", a.reason)
        else:
            assert a.from_entity is not None
            donor = self.states[a.from_entity]
            if s.handle is not None:
                self.segmenter.close(s.handle)
            s.handle, s.track_id, s.last, s.last_mask, s.outage = (
                donor.handle,
                donor.track_id,
                donor.last,
                donor.last_mask,
                donor.outage,
            )
            self.states[a.from_entity] = TrackState(a.from_entity)
            self.segmenter.refine(s.handle, t, a.prompt)
            self.stats.keyframe_relabels += 1
            self._event(t, a.entity, s.track_id, "relabel", a.reason)
            self._event(t, a.from_entity, NO_TRACK, "released", a.reason)

    def _should_detect(self, t: int) -> bool:
        if self.detector is None:
            return False
        assert self._first is not None
        if t == self._first:
            return True
        if (t - self._first) % self.params.redetect_every:
            return False
        return any(self._status(s) in ("pending", "lost") for s in self.states.values())

    # -- one frame ---------------------------------------------------------------------------------
    def process(self, t: int, image: np.ndarray) -> list[Observation]:
        if self._first is None:
            self._first = t
        self.segmenter.start_frame(t, image)
        prompted: set[str] = set()
        for kf in self.keyframes.get(t, []):
            a = plan_keyframe(self.states, kf, self.params.iou_match, self.params.keep_alive)
            self._apply(t, a)
            prompted.add(kf.entity)
        if self._should_detect(t):
            assert self.detector is not None
            det = self.detector.detect(image)
            self.stats.detections_run += 1
            assigned = assign_entities(det, self.params.box_threshold)
            actions, counts = plan_redetection(
                self.states, self.entities, assigned, self.params.iou_match, self.params.keep_alive, prompted
            )
            for k, v in counts.items():
                setattr(self.stats, k, getattr(self.stats, k) + v)
            for a in actions:
                self._apply(t, a)
        live = [s for s in self.states.values() if s.handle is not None]
        results = self.segmenter.step([s.handle for s in live], t) if live else []
        out_by_entity: dict[str, Observation] = {}
        for s, (mask, score) in zip(live, results, strict=True):
            geom = geometry(mask) if int(mask.sum()) >= self.params.min_area else None
            if geom is not None:
                s.outage, s.last, s.last_mask = 0, geom, mask
                source: Literal["keyframe", "grounded_sam2"] = (
                    "keyframe" if s.entity in prompted else "grounded_sam2"
                )
                out_by_entity[s.entity] = Observation(
                    s.entity,
                    s.track_id,
                    "active",
                    source,
                    geom,
                    mask,
                    float(score),
                )
                continue
            s.outage += 1
            status = self._status(s)
            if status == "outage" and s.last is not None:
                out_by_entity[s.entity] = Observation(
                    s.entity, s.track_id, status, "keep_alive", s.last, None, None
                )
            else:
                out_by_entity[s.entity] = Observation(
                    s.entity, s.track_id, status, "grounded_sam2", None, None, None
                )
        for e in self.entities:
            if e not in out_by_entity:
                s = self.states[e]
                out_by_entity[e] = Observation(
                    e, s.track_id, self._status(s), "grounded_sam2", None, None, None
                )
        return [out_by_entity[e] for e in self.entities]

    def close(self) -> None:
        for s in self.states.values():
            if s.handle is not None:
                self.segmenter.close(s.handle)
                s.handle = None
