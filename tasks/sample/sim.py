"""Scripted bimanual ALOHA demonstrations in MuJoCo: environments, one simulated attempt, the attempt pool.

The recipe is the ACT authors' (``record_sim_episodes.py``): a scripted policy (:mod:`tasks.sample.policies`)
drives the end-effector (mocap) model of gym-aloha, the joint trajectory it produces is recorded, and
that trajectory is replayed in the joint-space model, which is what the data set holds. An attempt
succeeds when its replay ends in success (reward 4 at the last frame and after its action).

    rec = simulate_episode(EpisodeJob("transfer_cube", seed=0, attempt=3, jitter=0.3, pose_noise=0.02))
    for rec in attempts(make_job, workers=2, max_attempts=40): ...

:mod:`tasks.sample.tables` turns records into the ``sim/`` tables, :mod:`tasks.sample.stage` writes them.
"""

from __future__ import annotations

import atexit
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import cache
from multiprocessing import get_context
from typing import Any

import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.rl import control
from dm_control.suite import base
from gym_aloha.constants import (
    ASSETS_DIR,
    DT,
    normalize_puppet_gripper_position,
)
from gym_aloha.tasks import sim
from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask
from gym_aloha.tasks.sim_end_effector import InsertionEndEffectorTask, TransferCubeEndEffectorTask
from gym_aloha.utils import sample_box_pose, sample_insertion_pose

from tasks.process import die_with_parent
from tasks.sample.camera import MASK_FIELDS, CameraModel, SceneCamera, camera_model, entity_mask_stats
from tasks.sample.policies import (
    EPISODE_LEN,
    ScriptedPolicy,
    Task,
    episode_rngs,
    jitter_key_times,
    make_schedule,
)

ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
JOINT_NAMES = tuple(f"{side}_{j}" for side in ("left", "right") for j in ARM_JOINTS)
"""Names of the 14 state / action dimensions (grippers normalised: 0 closed, 1 open)."""

TASK_TEXT = {
    "transfer_cube": "Pick up the red cube with the right arm and hand it over to the left arm.",
    "insertion": "Pick up the peg and the socket and insert the peg into the socket.",
}
OBJECTS: dict[str, tuple[str, ...]] = {"transfer_cube": ("cube",), "insertion": ("peg", "socket")}
OBJECT_BODY = {"cube": "box", "peg": "peg", "socket": "socket"}
OBJECT_GEOMS = {
    "cube": ("red_box",),
    "peg": ("red_peg",),
    "socket": ("socket-1", "socket-2", "socket-3", "socket-4", "pin"),
}
GRIPPERS = ("left_gripper", "right_gripper")
GRIPPER_GEOMS = {
    g: (
        f"vx300s_{g.split('_')[0]}/10_left_gripper_finger",
        f"vx300s_{g.split('_')[0]}/10_right_gripper_finger",
    )
    for g in GRIPPERS
}
"""A gripper's camera mask is its two fingers (what is near the object), not the wrist."""

TOOL_POINT = np.array([0.134706, 0.0, -0.00205])
"""Gripper tool point in the ``gripper_link`` frame: between the finger pads, 2 cm behind the fingertips
(which reach 0.154 m). It is the point the end-effector model's mocap weld holds (its ``relpose``), so the
scripted waypoints place exactly this point."""

WELD_TORQUESCALE = 5.0
"""Under MuJoCo 3 the shipped weld (torquescale 1) tracks orientation poorly (about 4 cm tool-point error);
5 makes the scripted transfers succeed."""

CAMERA = "top"
CAMERA_KEY = "observation.images.top"
REPO_ID = {t: f"espada/aloha_sim_{t}_scripted" for t in TASK_TEXT}
MAX_ATTEMPTS = lambda n: 3 * n + 20  # noqa: E731


def entities(task: Task) -> tuple[str, ...]:
    return GRIPPERS + OBJECTS[task]


def env_state_names(task: Task) -> list[str]:
    return [f"{o}_{c}" for o in OBJECTS[task] for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]


# -- environments ---------------------------------------------------------------------------------
def _object_pose(task: Task, rng: np.random.Generator) -> np.ndarray:
    """Initial object poses from gym-aloha's own samplers (the classic ACT ranges), seeded by ``rng``."""
    seed = int(rng.integers(0, 2**32 - 1))
    if task == "transfer_cube":
        return np.asarray(sample_box_pose(seed), float)
    peg, socket = sample_insertion_pose(seed)
    return np.concatenate([peg, socket]).astype(float)


def _light_observation(task: base.Task, physics: Any) -> dict[str, Any]:
    # gym-aloha's get_observation renders three 480x640 cameras every step; the physics state is enough.
    obs: dict[str, Any] = {"qpos": task.get_qpos(physics), "env_state": task.get_env_state(physics)}
    if physics.model.nmocap:
        obs["mocap_pose_left"] = np.concatenate([physics.data.mocap_pos[0], physics.data.mocap_quat[0]])
        obs["mocap_pose_right"] = np.concatenate([physics.data.mocap_pos[1], physics.data.mocap_quat[1]])
        obs["gripper_ctrl"] = physics.data.ctrl.copy()
    return obs


def _align_mocap(physics: Any) -> None:
    """Put each mocap body where its weld already holds the gripper, so the arms do not jump at t=0."""
    m, d = physics.model.ptr, physics.data.ptr
    mujoco.mj_kinematics(m, d)
    for i, side in enumerate(("left", "right")):
        body = m.body(f"vx300s_{side}/gripper_link").id
        rel_pos, rel_quat = m.eq_data[i, 3:6], m.eq_data[i, 6:10]
        # gripper = mocap * rel  =>  mocap = gripper * rel^-1
        inv = np.zeros(4)
        mujoco.mju_negQuat(inv, rel_quat)
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, d.xquat[body], inv)
        offset = np.zeros(3)
        mujoco.mju_rotVecQuat(offset, rel_pos, quat)
        d.mocap_pos[i] = d.xpos[body] - offset
        d.mocap_quat[i] = quat


class _EETransferCube(TransferCubeEndEffectorTask):
    object_pose: np.ndarray

    def initialize_episode(self, physics: Any) -> None:
        self.initialize_robots(physics)
        _align_mocap(physics)
        start = physics.model.name2id("red_box_joint", "joint")
        np.copyto(physics.data.qpos[start : start + 7], self.object_pose)
        base.Task.initialize_episode(self, physics)

    def get_observation(self, physics: Any) -> dict[str, Any]:
        return _light_observation(self, physics)


class _EEInsertion(InsertionEndEffectorTask):
    object_pose: np.ndarray

    def initialize_episode(self, physics: Any) -> None:
        self.initialize_robots(physics)
        _align_mocap(physics)
        # gym-aloha's own indexing: the peg's free joint, then the socket's, after 16 robot qpos.
        np.copyto(physics.data.qpos[16:30], self.object_pose)
        base.Task.initialize_episode(self, physics)

    def get_observation(self, physics: Any) -> dict[str, Any]:
        return _light_observation(self, physics)


class _JointTransferCube(TransferCubeTask):
    object_pose: np.ndarray

    def initialize_episode(self, physics: Any) -> None:
        sim.BOX_POSE[0] = self.object_pose  # gym-aloha reads the object pose from this module global
        super().initialize_episode(physics)

    def get_observation(self, physics: Any) -> dict[str, Any]:
        return _light_observation(self, physics)


class _JointInsertion(InsertionTask):
    object_pose: np.ndarray

    def initialize_episode(self, physics: Any) -> None:
        sim.BOX_POSE[0] = self.object_pose
        super().initialize_episode(physics)

    def get_observation(self, physics: Any) -> dict[str, Any]:
        return _light_observation(self, physics)


_TASK_CLASSES: dict[tuple[str, str], type[base.Task]] = {
    ("transfer_cube", "ee"): _EETransferCube,
    ("insertion", "ee"): _EEInsertion,
    ("transfer_cube", "joint"): _JointTransferCube,
    ("insertion", "joint"): _JointInsertion,
}


@cache
def _environment(task: Task, kind: str) -> control.Environment:
    """One dm_control environment per task and model kind per process (XML parsing is the slow part)."""
    prefix = "bimanual_viperx_end_effector_" if kind == "ee" else "bimanual_viperx_"
    physics = dm_mujoco.Physics.from_xml_path(str(ASSETS_DIR / f"{prefix}{task}.xml"))
    if kind == "ee":
        welds = physics.model.eq_type == mujoco.mjtEq.mjEQ_WELD
        physics.model.eq_data[welds, 10] = WELD_TORQUESCALE  # [anchor 3, relpose 7, torquescale 1]
    return control.Environment(
        physics,
        _TASK_CLASSES[(task, kind)](),
        time_limit=float("inf"),
        control_timestep=DT,
        n_sub_steps=None,
        flat_observation=False,
    )


# -- one episode ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeJob:
    task: Task
    seed: int
    attempt: int
    jitter: float
    pose_noise: float
    render: bool = False
    height: int = 480
    width: int = 640


@dataclass
class EpisodeRecord:
    """One simulated attempt; the arrays are filled only when the end-effector rollout succeeded."""

    attempt: int
    success: bool
    ee_reward: int
    reward: int
    max_reward: int
    key_times: dict[str, int]
    object_pose: np.ndarray
    state: np.ndarray | None = None
    action: np.ndarray | None = None
    env_state: np.ndarray | None = None
    world: np.ndarray | None = None
    """(T, entities, 3) world positions."""
    images: np.ndarray | None = None
    masks: dict[str, np.ndarray] | None = None
    """Per mask field, (T, entities) float arrays (NaN where not visible)."""
    seconds: dict[str, float] = field(default_factory=dict)


def joint_environment(task: Task) -> control.Environment:
    """The joint-space environment the sample replays its demonstrations in (one per task and process);
    set ``env.task.object_pose`` before ``env.reset()`` (``espada evaluate replay`` uses it)."""
    return _environment(task, "joint")


def entity_positions(physics: Any, task: Task) -> np.ndarray:
    """(entities, 3) world positions: the grippers' tool points, then the objects (``sim/oracle.parquet``)."""
    return _entity_positions(physics, task)


def _entity_positions(physics: Any, task: Task) -> np.ndarray:
    out = []
    for g in GRIPPERS:
        body = f"vx300s_{g.split('_')[0]}/gripper_link"
        R = physics.named.data.xmat[body].reshape(3, 3)
        out.append(physics.named.data.xpos[body] + R @ TOOL_POINT)
    for o in OBJECTS[task]:
        out.append(physics.named.data.xpos[OBJECT_BODY[o]].copy())
    return np.array(out)


def _geom_ids(physics: Any, task: Task) -> list[list[int]]:
    names = [GRIPPER_GEOMS[g] for g in GRIPPERS] + [OBJECT_GEOMS[o] for o in OBJECTS[task]]
    return [[physics.model.name2id(n, "geom") for n in group] for group in names]


@cache
def _camera(task: Task, height: int, width: int) -> SceneCamera:
    env = _environment(task, "joint")
    cam = SceneCamera(env.physics.model.ptr, CAMERA, height, width)
    atexit.register(cam.close)  # free the GL context before interpreter shutdown tears EGL down
    return cam


def simulate_episode(job: EpisodeJob) -> EpisodeRecord:
    """Roll out one scripted attempt in the end-effector model and replay it in the joint-space model."""
    T = EPISODE_LEN
    rngs = episode_rngs(job.seed, job.attempt)
    pose = _object_pose(job.task, rngs.objects)
    key_times = jitter_key_times(job.task, rngs.timing, job.jitter)
    t0 = time.perf_counter()

    ee = _environment(job.task, "ee")
    ee.task.object_pose = pose
    ts = ee.reset()
    obs = ts.observation
    schedule = make_schedule(
        job.task,
        key_times,
        obs["mocap_pose_left"],
        obs["mocap_pose_right"],
        obs["env_state"],
        rngs.pose,
        job.pose_noise * job.jitter,
    )
    policy = ScriptedPolicy(schedule)
    joint_traj = np.empty((T + 1, 14))

    def record_joint(o: dict[str, Any], t: int) -> None:
        q = o["qpos"].copy()
        # ACT records the gripper *command* as the action, not the finger position.
        q[6] = normalize_puppet_gripper_position(o["gripper_ctrl"][0])
        q[13] = normalize_puppet_gripper_position(o["gripper_ctrl"][2])
        joint_traj[t] = q

    record_joint(obs, 0)
    for t in range(T):
        ts = ee.step(policy(t))
        record_joint(ts.observation, t + 1)
    ee_reward = int(ts.reward)
    t1 = time.perf_counter()
    rec = EpisodeRecord(job.attempt, False, ee_reward, 0, 0, key_times, pose, seconds={"ee": t1 - t0})
    if ee_reward != 4:
        return rec

    env = _environment(job.task, "joint")
    env.task.object_pose = pose
    physics = env.physics
    cam = _camera(job.task, job.height, job.width) if job.render else None
    geoms = _geom_ids(physics, job.task) if job.render else []
    n_ent = len(entities(job.task))
    state = np.empty((T, 14), np.float32)
    env_state = np.empty((T, pose.size), np.float32)
    world = np.empty((T, n_ent, 3))
    images = np.empty((T, job.height, job.width, 3), np.uint8) if job.render else None
    masks = {f: np.full((T, n_ent), np.nan) for f in MASK_FIELDS} if job.render else None
    rewards = np.zeros(T + 1, int)
    render_s = 0.0
    ts = env.reset()
    for t in range(T):
        state[t] = ts.observation["qpos"]
        env_state[t] = ts.observation["env_state"]
        world[t] = _entity_positions(physics, job.task)
        if cam is not None and images is not None and masks is not None:
            r0 = time.perf_counter()
            rgb, depth, seg = cam.render(physics.data.ptr)
            images[t] = rgb
            for e, stats in enumerate(entity_mask_stats(seg, depth, geoms)):
                for f, v in stats.items():
                    if v is not None:
                        masks[f][t, e] = v
            render_s += time.perf_counter() - r0
        ts = env.step(joint_traj[t])
        rewards[t + 1] = ts.reward or 0
    # rewards[t] is the reward of frame t's state; the last frame and the state after its action must succeed.
    reward = int(rewards[T - 1])
    rec.reward, rec.max_reward = reward, int(rewards.max())
    rec.success = bool(reward == 4 and rewards[T] == 4)
    rec.state, rec.action, rec.env_state = state, joint_traj[:T].astype(np.float32), env_state
    rec.world, rec.images, rec.masks = world, images, masks
    rec.seconds.update(replay=time.perf_counter() - t1 - render_s, render=render_s)
    return rec


# -- attempts, in order, optionally in worker processes --------------------------------------------
def attempts(
    make_job: Callable[[int], EpisodeJob], workers: int, max_attempts: int
) -> Iterator[EpisodeRecord]:
    """Simulate attempts 0, 1, ... and yield them in order; at most ``workers`` results wait in memory.

    Each attempt draws from its own seeded streams (:func:`policies.episode_rngs`), so the results do not
    depend on the number of workers.
    """
    if workers <= 1:
        for a in range(max_attempts):
            yield simulate_episode(make_job(a))
        return
    # spawn: a fresh interpreter per worker, no GL or MuJoCo state inherited from the parent.
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=die_with_parent)
    pending: dict[int, Future[EpisodeRecord]] = {}
    submitted = 0
    try:
        for a in range(max_attempts):
            while submitted < max_attempts and len(pending) < workers:
                pending[submitted] = pool.submit(simulate_episode, make_job(submitted))
                submitted += 1
            yield pending.pop(a).result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def cameras_json(task: Task, height: int, width: int) -> dict[str, Any]:
    env = _environment(task, "joint")
    physics = env.physics
    mujoco.mj_forward(physics.model.ptr, physics.data.ptr)
    cam: CameraModel = camera_model(
        physics.model.ptr, physics.data.ptr, CAMERA, height, width, name=CAMERA_KEY
    )
    return {
        "convention": (
            "OpenCV camera frame: x right, y down, z forward (optical axis). Pixel (u, v) = (column, row) "
            "with pixel centres at integer coordinates. Depth is the distance along the optical axis in "
            "metres, so p_cam = depth * inv(K) @ [u, v, 1] and p_world = R.T @ (p_cam - t), where "
            "world_to_camera = [[R, t], [0, 1]]."
        ),
        "cameras": {CAMERA_KEY: {"mujoco_camera": CAMERA, **cam.to_json()}},
    }
