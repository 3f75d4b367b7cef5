"""``espada sample aloha``: scripted bimanual ALOHA demonstrations in simulation (the default data set).

The recipe is the ACT authors' (``record_sim_episodes.py``): a scripted policy (:mod:`tasks.sample.policies`)
drives the end-effector (mocap) model of gym-aloha, the joint trajectory it produces is recorded, and
that trajectory is replayed in the joint-space model, which is what the data set holds. Only episodes
whose replay ends in success (reward 4 at the last frame) are kept; attempts continue until the requested
number succeeded and the kept episodes are numbered ``0..N-1``.

:func:`generate_aloha` writes, into a temporary folder beside ``out_dir`` that is renamed into place only
when everything succeeded:

* a LeRobot v3.0 data set (through lerobot's own ``LeRobotDataset.create / add_frame / save_episode /
  finalize``) at 50 fps: ``observation.state`` and ``action`` (14 joints, ALOHA names),
  ``observation.environment_state`` (object poses) and, with ``render="top"``, the ``top`` camera as
  ``observation.images.top`` video (``params.image_height`` x ``params.image_width``, 480x640 by default);
* ``sim/phases.parquet``: ground-truth casual/precision segments from the jittered waypoint times;
* ``sim/oracle.parquet``: per frame, world positions of the grippers' tool points and of the objects and,
  with rendering, mask centroid / bbox / area / median depth per camera from MuJoCo's segmentation and
  depth renders;
* ``sim/cameras.json``: intrinsics and world-to-camera extrinsics (OpenCV convention, see
  :mod:`tasks.sample.camera`); ``sim/episodes.json``: per kept episode its attempt number, object poses,
  key times and rewards;
* ``manifest.json`` (written last, in the final folder).

    from tasks.params import SampleParams
    manifest = generate_aloha(Path("data/sample"), SampleParams(task="insertion", episodes=20))
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import cache
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pyarrow as pa
from dm_control import mujoco as dm_mujoco
from dm_control.rl import control
from dm_control.suite import base
from gym_aloha.constants import (
    ASSETS_DIR,
    DT,
    FPS,
    normalize_puppet_gripper_position,
)
from gym_aloha.tasks import sim
from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask
from gym_aloha.tasks.sim_end_effector import InsertionEndEffectorTask, TransferCubeEndEffectorTask
from gym_aloha.utils import sample_box_pose, sample_insertion_pose

from tasks.dataset.writer import EpisodeWriter
from tasks.manifest import StageManifest, code_sha256, write_manifest
from tasks.params import SampleParams
from tasks.sample import camera as camera_mod
from tasks.sample import policies
from tasks.sample.camera import MASK_FIELDS, CameraModel, SceneCamera, camera_model, entity_mask_stats
from tasks.sample.policies import (
    EPISODE_LEN,
    ScriptedPolicy,
    Task,
    episode_rngs,
    jitter_key_times,
    make_schedule,
)
from tasks.schemas import WORLD_CAMERA, TableWriter, write_table

log = logging.getLogger(__name__)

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


class SampleError(ValueError):
    """Bad input to the sample stage (existing output folder, impossible request)."""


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
def _attempts(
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
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"))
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


# -- tables ---------------------------------------------------------------------------------------
def _segment_rows(rec: EpisodeRecord, episode_index: int, task: Task) -> dict[str, list[Any]]:
    ph = policies.phases(task, rec.key_times)
    return {
        "episode_index": [episode_index] * len(ph),
        "start": [p.start for p in ph],
        "end": [p.end for p in ph],
        "label": [p.label for p in ph],
        "source": ["truth"] * len(ph),
        "note": [p.name for p in ph],
    }


def _oracle_table(rec: EpisodeRecord, episode_index: int, task: Task) -> pa.Table:
    assert rec.world is not None
    names = entities(task)
    T, E, _ = rec.world.shape
    frame = np.repeat(np.arange(T), E)
    ent = np.tile(np.array(names, dtype=object), T)
    cols: dict[str, Any] = {
        "episode_index": np.full(T * E, episode_index),
        "frame_index": frame,
        "camera": [WORLD_CAMERA] * (T * E),
        "entity": ent.tolist(),
        "x": rec.world[:, :, 0].ravel(),
        "y": rec.world[:, :, 1].ravel(),
        "z": rec.world[:, :, 2].ravel(),
    }
    table = pa.table(cols)
    if rec.masks is None:
        return table
    cam: dict[str, Any] = {
        "episode_index": np.full(T * E, episode_index),
        "frame_index": frame,
        "camera": [CAMERA_KEY] * (T * E),
        "entity": ent.tolist(),
    }
    for f in MASK_FIELDS:
        v = rec.masks[f].ravel().astype(np.float32)
        cam[f] = pa.array(v, mask=np.isnan(v))
    cam_table = pa.table(cam)
    # Same columns in both parts: fill the other part's columns with nulls before concatenating.
    full = [c for c in (*cols, *MASK_FIELDS)]

    def pad(t: pa.Table) -> pa.Table:
        for c in full:
            if c not in t.column_names:
                typ = pa.float64() if c in ("x", "y", "z") else pa.float32()
                t = t.append_column(c, pa.nulls(t.num_rows, typ))
        return t.select(full)

    return pa.concat_tables([pad(table), pad(cam_table)])


def _features(task: Task, params: SampleParams) -> dict[str, dict[str, Any]]:
    joints = {"dtype": "float32", "shape": (14,), "names": list(JOINT_NAMES)}
    names = env_state_names(task)
    features: dict[str, dict[str, Any]] = {
        "observation.state": dict(joints),
        "action": dict(joints),
        "observation.environment_state": {"dtype": "float32", "shape": (len(names),), "names": names},
    }
    if params.render == "top":
        features[CAMERA_KEY] = {
            "dtype": "video",
            "shape": (params.image_height, params.image_width, 3),
            "names": ["height", "width", "channels"],
        }
    return features


def _cameras(task: Task, params: SampleParams) -> dict[str, Any]:
    env = _environment(task, "joint")
    physics = env.physics
    mujoco.mj_forward(physics.model.ptr, physics.data.ptr)
    cam: CameraModel = camera_model(
        physics.model.ptr, physics.data.ptr, CAMERA, params.image_height, params.image_width, name=CAMERA_KEY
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


# -- the stage ------------------------------------------------------------------------------------
def _prepare_out(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())) and not overwrite:
        raise SampleError(
            f"{out_dir}: already exists and is not empty; remove it, pass --overwrite, "
            "or choose another --out"
        )
    out_dir.parent.mkdir(parents=True, exist_ok=True)


def _publish(root: Path, out_dir: Path, tmp: Path) -> None:
    """Move the finished data set onto ``out_dir`` (replacing what was there only now)."""
    if out_dir.exists():
        old = tmp / "previous"
        os.replace(out_dir, old)
    os.replace(root, out_dir)


def generate_aloha(
    out_dir: Path, params: SampleParams, progress: bool = True, overwrite: bool = False
) -> StageManifest:
    """Generate ``params.episodes`` successful scripted episodes of ``params.task`` into ``out_dir``.

    Raises :class:`SampleError` when ``out_dir`` exists and is not empty (unless ``overwrite``) and
    ``RuntimeError`` when too many attempts fail. Nothing is published at ``out_dir`` unless the whole run
    succeeded: everything is written into a temporary folder beside it, renamed into place at the end.
    """
    started = time.time()
    out_dir = Path(out_dir)
    _prepare_out(out_dir, overwrite)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))
    try:
        with _QuietDatasets():
            run = _record(tmp / "dataset", params, progress)
        _publish(tmp / "dataset", out_dir, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    files = [out_dir / "meta" / "info.json", out_dir / "meta", out_dir / "data"]
    if (out_dir / "videos").exists():
        files.append(out_dir / "videos")
    files += [
        out_dir / "sim" / f for f in ("phases.parquet", "oracle.parquet", "cameras.json", "episodes.json")
    ]
    attempts = run["attempts"]
    import gym_aloha
    import lerobot

    return write_manifest(
        out_dir,
        "sample",
        files=files,
        params=params,
        code=code_sha256(policies, camera_mod, Path(__file__)),
        backend={
            "simulator": f"mujoco {mujoco.__version__}",
            "gym_aloha": getattr(gym_aloha, "__version__", "0.1.5"),
            "lerobot": lerobot.__version__,
            "workers": run["workers"],
        },
        metrics={
            "episodes": len(run["kept"]),
            "attempts": len(attempts),
            "success_rate": len(run["kept"]) / len(attempts),
            "ee_success_rate": sum(a["ee_reward"] == 4 for a in attempts) / len(attempts),
            "seconds": {k: round(v, 2) for k, v in run["seconds"].items()},
            "wall_seconds": round(time.time() - started, 2),
        },
        started=started,
    )


def _record(root: Path, params: SampleParams, progress: bool) -> dict[str, Any]:
    """Simulate attempts until ``params.episodes`` succeed, writing the data set and sim/ tables at ``root``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # heavy import (torch), needed here only

    task: Task = params.task
    render = params.render == "top"
    n = params.episodes
    workers = max(1, min(params.workers, n, os.cpu_count() or 1))

    def make_job(attempt: int) -> EpisodeJob:
        return EpisodeJob(
            task,
            params.seed,
            attempt,
            params.jitter,
            params.pose_noise,
            render,
            params.image_height,
            params.image_width,
        )

    if render:
        ds = LeRobotDataset.create(
            repo_id=REPO_ID[task],
            fps=FPS,
            features=_features(task, params),
            root=root,
            robot_type="aloha",
            use_videos=True,
            video_backend="pyav",
            image_writer_threads=4,
        )
        writer: EpisodeWriter | None = None
    else:  # state only: whole episodes through save_episode(episode_data=...), ~3x faster than add_frame
        writer = EpisodeWriter(root, REPO_ID[task], FPS, _features(task, params), robot_type="aloha")
        ds = writer.dataset
    sim_dir = root / "sim"
    sim_dir.mkdir()
    attempts: list[dict[str, Any]] = []
    kept: list[dict[str, Any]] = []
    segments: dict[str, list[Any]] = {}
    seconds = {"ee": 0.0, "replay": 0.0, "render": 0.0, "write": 0.0}
    with (
        TableWriter(sim_dir / "oracle.parquet", "oracle") as oracle,
        _Progress(progress, n, task) as bar,
        writer if writer is not None else contextlib.nullcontext(),
    ):
        for rec in _attempts(make_job, workers, MAX_ATTEMPTS(n)):
            for k, v in rec.seconds.items():
                seconds[k] += v
            attempts.append(
                {
                    "attempt": rec.attempt,
                    "ee_reward": rec.ee_reward,
                    "reward": rec.reward,
                    "max_reward": rec.max_reward,
                    "success": rec.success,
                }
            )
            if rec.success:
                w0 = time.perf_counter()
                ep = len(kept)  # kept episodes are renumbered 0..N-1
                _write_episode(ds, writer, rec, task)
                oracle.write(_oracle_table(rec, ep, task))
                for column, values in _segment_rows(rec, ep, task).items():
                    segments.setdefault(column, []).extend(values)
                kept.append(
                    {
                        "episode_index": ep,
                        "attempt": rec.attempt,
                        "object_pose": rec.object_pose.tolist(),
                        "key_times": rec.key_times,
                        "reward": rec.reward,
                        "ee_reward": rec.ee_reward,
                    }
                )
                seconds["write"] += time.perf_counter() - w0
            bar(len(kept), len(attempts))
            if len(kept) == n:
                break
        if writer is None:
            ds.finalize()  # the EpisodeWriter finalizes when its block ends
        if len(kept) < n:
            raise RuntimeError(
                f"only {len(kept)} of {len(attempts)} scripted {task} attempts succeeded; {n} were requested "
                f"(seed {params.seed}, jitter {params.jitter}). Lower --jitter or request fewer episodes."
            )
    write_table(segments, sim_dir / "phases.parquet", "segments")
    (sim_dir / "cameras.json").write_text(json.dumps(_cameras(task, params), indent=2))
    (sim_dir / "episodes.json").write_text(
        json.dumps(
            {
                "task": task,
                "seed": params.seed,
                "jitter": params.jitter,
                "episode_length": EPISODE_LEN,
                "entities": list(entities(task)),
                "tool_point_in_gripper_link": TOOL_POINT.tolist(),
                "episodes": kept,
                "attempts": attempts,
            },
            indent=1,
        )
    )
    return {"kept": kept, "attempts": attempts, "seconds": seconds, "workers": workers}


def _write_episode(ds: Any, writer: EpisodeWriter | None, rec: EpisodeRecord, task: Task) -> None:
    assert rec.state is not None and rec.action is not None and rec.env_state is not None
    text = TASK_TEXT[task]
    if writer is not None and rec.images is None:
        writer.write_episode(
            text,
            {
                "observation.state": rec.state.astype(np.float32),
                "action": rec.action.astype(np.float32),
                "observation.environment_state": rec.env_state.astype(np.float32),
            },
        )
        return
    for t in range(rec.state.shape[0]):
        frame: dict[str, Any] = {
            "observation.state": rec.state[t],
            "action": rec.action[t],
            "observation.environment_state": rec.env_state[t],
            "task": text,
        }
        if rec.images is not None:
            frame[CAMERA_KEY] = rec.images[t]
        ds.add_frame(frame)
    ds.save_episode()


class _QuietDatasets:
    """Silence Hugging Face ``datasets``' per-episode "Map" progress bars while we show our own."""

    def __enter__(self) -> None:
        import datasets

        self._was = datasets.is_progress_bar_enabled()
        datasets.disable_progress_bars()

    def __exit__(self, *exc: Any) -> None:
        import datasets

        if getattr(self, "_was", False):
            datasets.enable_progress_bars()


class _Progress:
    """A rich progress bar over kept episodes (or nothing); call it with (kept, attempts)."""

    def __init__(self, enabled: bool, total: int, task: str) -> None:
        self.enabled, self.total, self.task = enabled, total, task
        self._bar: Any = None

    def __enter__(self) -> Callable[[int, int], None]:
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                console=Console(stderr=True),
            )
            self._bar.start()
            self._id = self._bar.add_task(f"sample {self.task}", total=self.total)
        return self._update

    def _update(self, kept: int, attempts: int) -> None:
        if self._bar is not None:
            self._bar.update(
                self._id,
                completed=kept,
                description=f"sample {self.task} (attempts {attempts}, ok {kept / attempts:.0%})",
            )

    def __exit__(self, *exc: Any) -> None:
        if self._bar is not None:
            self._bar.stop()
