"""Scripted bimanual ALOHA policies: the ACT authors' waypoint schedules, with human-like tempo jitter.

The schedules follow ``scripted_policy.py`` of the ACT code release (Zhao et al., 2023):
``PickAndTransferPolicy`` and ``InsertionPolicy``. Each arm follows end-effector waypoints
``(t, xyz, quat, gripper)`` that are linearly interpolated between times; the waypoints are placed
relative to the objects' initial poses and to the arms' initial mocap poses.

Both arms' waypoint times are merged into one named timeline of *key times* (``TRANSFER_KEYS``,
``INSERTION_KEYS``) so the two arms stay coordinated when the tempo changes: :func:`jitter_key_times`
scales every interval of that timeline by its own factor in ``[1 - j, 1 + j]`` and lets the final
rest/hold absorb the difference, so episodes keep ``T`` frames. The ground-truth phases
(:func:`phases`) are spans between key times, so their boundaries are exactly the jittered waypoint
times.

    rng = episode_rngs(seed=0, attempt=3)
    times = jitter_key_times("transfer_cube", rng.timing, jitter=0.3)
    schedule = make_schedule("transfer_cube", times, init_left, init_right, env_state, rng.pose, 0.006)
    policy = ScriptedPolicy(schedule)
    action = policy(t)   # 16-d end-effector action for BimanualViperXEndEffectorTask
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import Literal

import numpy as np

Task = Literal["transfer_cube", "insertion"]
EPISODE_LEN = 400
"""Frames per episode (8 s at 50 Hz), as in ACT's simulated tasks."""

TRANSFER_KEYS: dict[str, int] = {
    "start": 0,
    "right_above_cube": 90,  # right arm reaches 8 cm above the cube
    "left_near_meet": 100,  # left arm waits 12 cm left of the meeting point
    "right_at_cube": 130,  # right arm has descended around the cube
    "right_closed": 170,  # right gripper closed
    "right_near_meet": 200,  # cube lifted and carried 5 cm short of the meeting point
    "right_at_meet": 220,  # right arm at the meeting point
    "left_at_meet": 260,  # left fingers around the cube
    "handed_over": 310,  # left closed, right open
    "retreated": 360,  # both arms moved apart
    "end": EPISODE_LEN,
}
"""Nominal key times of ACT's ``PickAndTransferPolicy`` (union of both arms' waypoint times)."""

INSERTION_KEYS: dict[str, int] = {
    "start": 0,
    "above": 120,  # both arms 8 cm above peg / socket
    "at_objects": 170,  # descended
    "closed": 220,  # grippers closed
    "near_meet": 285,  # lifted and carried 10 cm either side of the meeting point
    "inserted": 340,  # peg pushed into the socket
    "end": EPISODE_LEN,
}
"""Nominal key times of ACT's ``InsertionPolicy`` (both arms share them)."""

KEYS: dict[str, dict[str, int]] = {"transfer_cube": TRANSFER_KEYS, "insertion": INSERTION_KEYS}

# (phase name, first key, end key, label); phases tile [0, T) in this order.
PHASES: dict[str, tuple[tuple[str, str, str, str], ...]] = {
    "transfer_cube": (
        ("approach", "start", "right_above_cube", "casual"),
        ("descend", "right_above_cube", "right_at_cube", "precision"),
        ("grasp", "right_at_cube", "right_closed", "precision"),
        ("lift_carry", "right_closed", "right_near_meet", "casual"),
        ("meet", "right_near_meet", "left_at_meet", "precision"),
        ("handover", "left_at_meet", "handed_over", "precision"),
        ("retreat", "handed_over", "retreated", "casual"),
        ("rest", "retreated", "end", "casual"),
    ),
    "insertion": (
        ("approach", "start", "above", "casual"),
        ("descend", "above", "at_objects", "precision"),
        ("grasp", "at_objects", "closed", "precision"),
        ("lift_carry", "closed", "near_meet", "casual"),
        ("insert", "near_meet", "inserted", "precision"),
        ("hold", "inserted", "end", "precision"),
    ),
}

MIN_FINAL_FRACTION = 0.25
"""The final rest/hold keeps at least this fraction of its nominal length when jitter stretches the rest."""

INSERT_DEPTH = 0.045
"""Each arm stops this far (m) from the meeting point in x. ACT uses 0.05; under MuJoCo 3 the replayed peg
then stops about 1 mm short of the pin, while 0.045 reaches it."""


@dataclass(frozen=True)
class Phase:
    name: str
    label: Literal["casual", "precision"]
    start: int
    end: int
    """Exclusive."""


@dataclass(frozen=True)
class Waypoint:
    t: int
    xyz: np.ndarray
    quat: np.ndarray
    """(w, x, y, z)"""
    gripper: float
    """Normalised gripper command, 0 closed, 1 open."""


@dataclass(frozen=True)
class Schedule:
    task: Task
    key_times: dict[str, int]
    left: tuple[Waypoint, ...]
    right: tuple[Waypoint, ...]

    @property
    def length(self) -> int:
        return self.key_times["end"]

    @property
    def phases(self) -> list[Phase]:
        return phases(self.task, self.key_times)


@dataclass(frozen=True)
class EpisodeRngs:
    """Independent random streams of one episode attempt, so that changing ``jitter`` never moves the objects."""

    objects: np.random.Generator
    timing: np.random.Generator
    pose: np.random.Generator


def episode_rngs(seed: int, attempt: int) -> EpisodeRngs:
    """The random streams of attempt ``attempt`` of a run seeded with ``seed`` (independent of parallelism)."""
    children = np.random.SeedSequence([seed, attempt]).spawn(3)
    return EpisodeRngs(*(np.random.default_rng(c) for c in children))


def jitter_key_times(task: Task, rng: np.random.Generator | None, jitter: float) -> dict[str, int]:
    """Key times of one episode: every interval scaled by ``U[1 - jitter, 1 + jitter]``, total length kept.

    The final interval (rest or hold) is what is left of ``T``; if the scaled motion would leave it shorter
    than ``MIN_FINAL_FRACTION`` of its nominal length, all motion intervals are compressed by one common
    factor. ``jitter == 0`` (or ``rng is None``) returns the nominal ACT schedule.
    """
    if not 0.0 <= jitter < 1.0:
        raise ValueError(f"jitter must be in [0, 1), got {jitter}")
    nominal = KEYS[task]
    names = sorted(nominal, key=nominal.__getitem__)
    t = np.array([nominal[n] for n in names], dtype=float)
    total = t[-1]
    gaps = np.diff(t)
    moving = gaps[:-1]
    if jitter > 0 and rng is not None:
        moving = moving * rng.uniform(1.0 - jitter, 1.0 + jitter, size=moving.size)
    budget = total - np.ceil(MIN_FINAL_FRACTION * gaps[-1])
    if moving.sum() > budget:
        moving = moving * (budget / moving.sum())
    times = np.concatenate([[0.0], np.cumsum(moving)])
    out = np.round(times).astype(int)
    for i in range(1, out.size):  # every interval keeps at least one frame
        out[i] = max(out[i], out[i - 1] + 1)
    result = {n: int(v) for n, v in zip(names[:-1], out, strict=True)}
    result[names[-1]] = int(total)
    return result


def phases(task: Task, key_times: Mapping[str, int]) -> list[Phase]:
    """Ground-truth phases of one episode from its key times; they tile ``[0, T)`` exactly."""
    return [Phase(name, label, key_times[a], key_times[b]) for name, a, b, label in PHASES[task]]  # type: ignore[arg-type]


# -- quaternions (w, x, y, z) ------------------------------------------------------------------------
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_axis_angle(axis: Sequence[float], degrees: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * a / np.linalg.norm(a)])


# -- schedules ---------------------------------------------------------------------------------------
def _v(*xyz: float) -> np.ndarray:
    return np.array(xyz, dtype=float)


def _noise(rng: np.random.Generator | None, amp: float, dims: int = 3) -> np.ndarray:
    out = np.zeros(3)
    if rng is not None and amp > 0:
        out[:dims] = rng.uniform(-amp, amp, size=dims)
    return out


def make_schedule(
    task: Task,
    key_times: Mapping[str, int],
    init_left: np.ndarray,
    init_right: np.ndarray,
    env_state: np.ndarray,
    rng: np.random.Generator | None = None,
    pose_noise: float = 0.0,
) -> Schedule:
    """Both arms' waypoints for one episode.

    ``init_left`` / ``init_right`` are the initial mocap poses (xyz + quat) and ``env_state`` the objects'
    initial poses (cube 7, or peg 7 + socket 7). Pose noise (uniform, at most ``pose_noise`` metres per axis)
    moves free-space waypoints independently; the meeting point gets one offset shared by both arms (so
    the hand-over / insertion geometry is kept) and each grasp point one horizontal offset of half the
    amplitude shared by its descend and close waypoints.
    """
    k = dict(key_times)
    n = lambda amp=pose_noise, dims=3: _noise(rng, amp, dims)  # noqa: E731
    L0, R0 = np.asarray(init_left, float), np.asarray(init_right, float)
    left: tuple[Waypoint, ...]
    right: tuple[Waypoint, ...]
    if task == "transfer_cube":
        cube = np.asarray(env_state[:3], float)
        pick_quat = quat_mul(R0[3:], quat_axis_angle([0, 1, 0], -60))
        meet_left_quat = quat_axis_angle([1, 0, 0], 90)
        meet = np.array([0.0, 0.5, 0.25]) + n()
        grasp = cube + n(pose_noise / 2, 2)
        left_wait = meet + _v(-0.1, 0, -0.02) + n()
        left_retreat = meet + _v(-0.1, 0, -0.02) + n()
        right_retreat = meet + _v(0.1, 0, 0) + n()
        ident = np.array([1.0, 0, 0, 0])
        left = (
            Waypoint(k["start"], L0[:3], L0[3:], 0),
            Waypoint(k["left_near_meet"], left_wait, meet_left_quat, 1),
            Waypoint(k["left_at_meet"], meet + _v(0.02, 0, -0.02), meet_left_quat, 1),
            Waypoint(k["handed_over"], meet + _v(0.02, 0, -0.02), meet_left_quat, 0),
            Waypoint(k["retreated"], left_retreat, ident, 0),
            Waypoint(k["end"], left_retreat, ident, 0),
        )
        right = (
            Waypoint(k["start"], R0[:3], R0[3:], 0),
            Waypoint(k["right_above_cube"], cube + _v(0, 0, 0.08) + n(), pick_quat, 1),
            Waypoint(k["right_at_cube"], grasp + _v(0, 0, -0.015), pick_quat, 1),
            Waypoint(k["right_closed"], grasp + _v(0, 0, -0.015), pick_quat, 0),
            Waypoint(k["right_near_meet"], meet + _v(0.05, 0, 0) + n(), pick_quat, 0),
            Waypoint(k["right_at_meet"], meet, pick_quat, 0),
            Waypoint(k["handed_over"], meet, pick_quat, 1),
            Waypoint(k["retreated"], right_retreat, pick_quat, 1),
            Waypoint(k["end"], right_retreat, pick_quat, 1),
        )
    elif task == "insertion":
        peg = np.asarray(env_state[:3], float)
        socket = np.asarray(env_state[7:10], float)
        # ACT derives both pick orientations from the right arm's initial quaternion.
        quat_right = quat_mul(R0[3:], quat_axis_angle([0, 1, 0], -60))
        quat_left = quat_mul(R0[3:], quat_axis_angle([0, 1, 0], 60))
        meet = np.array([0.0, 0.5, 0.15]) + n()
        lift_right = 0.00715
        peg_grasp = peg + n(pose_noise / 2, 2)
        socket_grasp = socket + n(pose_noise / 2, 2)
        left = (
            Waypoint(k["start"], L0[:3], L0[3:], 0),
            Waypoint(k["above"], socket + _v(0, 0, 0.08) + n(), quat_left, 1),
            Waypoint(k["at_objects"], socket_grasp + _v(0, 0, -0.03), quat_left, 1),
            Waypoint(k["closed"], socket_grasp + _v(0, 0, -0.03), quat_left, 0),
            Waypoint(k["near_meet"], meet + _v(-0.1, 0, 0) + n(), quat_left, 0),
            Waypoint(k["inserted"], meet + _v(-INSERT_DEPTH, 0, 0), quat_left, 0),
            Waypoint(k["end"], meet + _v(-INSERT_DEPTH, 0, 0), quat_left, 0),
        )
        right = (
            Waypoint(k["start"], R0[:3], R0[3:], 0),
            Waypoint(k["above"], peg + _v(0, 0, 0.08) + n(), quat_right, 1),
            Waypoint(k["at_objects"], peg_grasp + _v(0, 0, -0.03), quat_right, 1),
            Waypoint(k["closed"], peg_grasp + _v(0, 0, -0.03), quat_right, 0),
            Waypoint(k["near_meet"], meet + _v(0.1, 0, lift_right) + n(), quat_right, 0),
            Waypoint(k["inserted"], meet + _v(INSERT_DEPTH, 0, lift_right), quat_right, 0),
            Waypoint(k["end"], meet + _v(INSERT_DEPTH, 0, lift_right), quat_right, 0),
        )
    else:
        raise ValueError(f"unknown task {task!r}; expected one of {sorted(KEYS)}")
    return Schedule(task, k, tuple(left), tuple(right))


def _interpolate(waypoints: Sequence[Waypoint], t: int) -> np.ndarray:
    """Pose and gripper at step ``t``: linear in xyz, quaternion (normalised) and gripper, as in ACT."""
    for a, b in pairwise(waypoints):
        if a.t <= t < b.t:
            f = (t - a.t) / (b.t - a.t)
            break
    else:
        a = b = waypoints[-1]
        f = 0.0
    xyz = a.xyz + (b.xyz - a.xyz) * f
    quat = a.quat + (b.quat - a.quat) * f
    quat = quat / np.linalg.norm(quat)
    grip = a.gripper + (b.gripper - a.gripper) * f
    return np.concatenate([xyz, quat, [grip]])


class ScriptedPolicy:
    """Open-loop end-effector policy: ``policy(t)`` is the 16-d action of step ``t``."""

    def __init__(self, schedule: Schedule) -> None:
        self.schedule = schedule

    def __call__(self, t: int) -> np.ndarray:
        return np.concatenate([_interpolate(self.schedule.left, t), _interpolate(self.schedule.right, t)])
