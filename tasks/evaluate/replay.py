"""``espada evaluate replay``: replay compiled replicas open loop in the simulator that made the sample.

    espada evaluate replay --dataset data/sample_insertion --out benchmarks/results/replay/insertion
    rows = replay_sample(Path("data/sample_insertion"), configs, params)

For a simulated sample (``espada sample aloha``) every episode's initial state is known: the joint-space
model resets the arms to gym-aloha's start pose and the objects to the episode's ``object_pose``
(``sim/episodes.json``), and MuJoCo is deterministic, so replaying the source actions reproduces the
recorded states up to the float32 rounding of the stored actions (:func:`check_reproduces` verifies it
before anything is measured). Each
configuration (:class:`ReplayConfig`: labels, RBD factors, action target) is compiled in memory with the
compile stage's own planner (:func:`tasks.compile.stage.plan_episode`, :func:`tasks.compile.targets.
compiled_actions`) and every replica's actions are executed from that initial state, one per control
step, with no policy in the loop. What it separates: a replica that fails here fails because the arm
cannot follow those targets at that speed (the controller), not because a policy failed to learn them.

Per replica it measures

* ``success``: the reward reaches its maximum (4) at some step, the policy matrix's criterion, and
  ``success_end``: the reward is 4 at the last step (the sample's criterion);
* ``track``: tracking error, mean ``|command - reached|`` over the arm joints (rad, grippers excluded:
  their state is the finger opening) between compiled step ``j``'s command and the state after it;
* ``path``: mean distance (mm) of the two grippers' tool points after step ``j`` from where the
  demonstration's tool points were at the source frame that step stands for (the next kept frame);

both split by the label of the compiled step. :func:`summarise` aggregates per configuration.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from tasks.compile.contact import CONTACT, contact_codes
from tasks.compile.targets import TARGETS, compiled_actions, lag_errors
from tasks.errors import EspadaError, InputError, MissingInputError
from tasks.params import CompileParams

log = logging.getLogger(__name__)

MAX_REWARD = 4
LABEL_NAMES = ("casual", "precision", "contact")
ARM = np.array([i for i in range(14) if i not in (6, 13)])
GRIPPERS = (6, 13)


class ReplayError(EspadaError, ValueError):
    """The dataset cannot be replayed (not a simulated sample, or its replay does not reproduce it)."""


@dataclass(frozen=True)
class ReplayConfig:
    """One compiled condition to replay: labels, factors per label, action target."""

    name: str
    labels: str
    """``none`` (uniform: every frame labelled casual), ``truth`` (the simulator's phases) or ``espada``."""
    precision: int
    casual: int
    target: str = "command"
    lag: int = 1
    """``compile.reached_lag`` (used with ``target == "reached"``)."""
    contact: int | None = None
    """Factor of ``contact`` frames (:mod:`tasks.compile.contact`); ``None``: no contact refinement."""
    contact_distance: float = 0.04
    contact_window: int = 5
    contact_source: str = "oracle"
    """Tool points of the contact refinement: ``oracle`` (the simulator's) or ``relations`` (the relations
    stage's gripper centers, ``--relations``; :func:`tasks.compile.contact.relations_tool_points`)."""

    def factors(self) -> dict[int, int]:
        return {0: self.casual, 1: self.precision, CONTACT: self.contact or self.precision}


@dataclass
class Episode:
    index: int
    pose: np.ndarray
    action: np.ndarray
    state: np.ndarray
    tools: np.ndarray
    """(T, 2, 3) the grippers' tool points in the world (sim/oracle.parquet)."""
    env_state: np.ndarray
    """(T, 7 per object) the recorded object poses (``observation.environment_state``)."""
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    relation_tools: np.ndarray | None = None
    """(T, G, 3) the relations stage's gripper centers on one camera, NaN where unknown (``--relations``)."""


@dataclass(frozen=True)
class Trace:
    states: np.ndarray
    """(n + 1, 14) joint state before the first step and after each step."""
    tools: np.ndarray
    """(n + 1, 2, 3) tool points, same steps."""
    rewards: np.ndarray
    """(n,) reward after each step."""
    env_state: np.ndarray
    """(n + 1, 7 per object) object poses, same steps as ``states``."""


# -- simulation -------------------------------------------------------------------------------------
def replay_actions(task: str, pose: np.ndarray, actions: np.ndarray) -> Trace:
    """Execute ``actions`` open loop in the joint-space model from the episode with object pose ``pose``."""
    from tasks.sample.sim import entity_positions, joint_environment

    env = joint_environment(task)  # type: ignore[arg-type]
    env.task.object_pose = np.asarray(pose, float)
    physics = env.physics
    ts = env.reset()
    n = actions.shape[0]
    states = np.empty((n + 1, 14))
    tools = np.empty((n + 1, 2, 3))
    rewards = np.zeros(n, dtype=np.int64)
    env_state = np.empty((n + 1, np.asarray(ts.observation["env_state"]).size))
    states[0] = ts.observation["qpos"]
    env_state[0] = ts.observation["env_state"]
    tools[0] = entity_positions(physics, task)[:2]  # type: ignore[arg-type]
    for j in range(n):
        ts = env.step(actions[j])
        states[j + 1] = ts.observation["qpos"]
        env_state[j + 1] = ts.observation["env_state"]
        tools[j + 1] = entity_positions(physics, task)[:2]  # type: ignore[arg-type]
        rewards[j] = ts.reward or 0
    return Trace(states, tools, rewards, env_state)


def check_reproduces(task: str, ep: Episode, atol: float = 0.05) -> float:
    """Replay the episode's own actions and return the largest difference of the joint state and the
    object poses from the recorded ones; raise if above ``atol``.

    The data set stores float32 actions and the sample replayed float64 ones, so the replay is exact only up
    to that rounding, which contacts can amplify to a few mrad; ``atol`` (rad) catches a wrong initial state
    (objects elsewhere, another start pose), not rounding."""
    tr = replay_actions(task, ep.pose, ep.action)
    n = ep.state.shape[0]
    err = max(
        float(np.abs(tr.states[:n] - ep.state).max()), float(np.abs(tr.env_state[:n] - ep.env_state).max())
    )
    if err > atol:
        raise ReplayError(
            f"episode {ep.index}: replaying its actions from its initial state does not reproduce its "
            f"observation.state / environment_state (max difference {err:.2e} > {atol}); the sample cannot be "
            "replayed"
        )
    return err


# -- one episode, every configuration ----------------------------------------------------------------
def _codes(ep: Episode, cfg: ReplayConfig, source: str | None = None) -> np.ndarray:
    if cfg.labels == "none":
        codes = np.zeros(ep.action.shape[0], dtype=np.int8)
    else:
        codes = ep.labels[cfg.labels].astype(np.int8)
    if cfg.contact is not None:
        tools = ep.tools if (source or cfg.contact_source) == "oracle" else ep.relation_tools
        if tools is None:
            raise InputError(f"replay config {cfg.name}: contact_source relations needs --relations")
        codes = contact_codes(
            codes, tools, ep.action[:, list(GRIPPERS)], cfg.contact_distance, cfg.contact_window
        )
    return codes


def contact_agreement(ep: Episode, cfg: ReplayConfig) -> dict[str, int]:
    """Frame counts comparing a relations-source config's contact frames with the oracle's (same labels,
    distance and window): frames, contact by both, by the oracle only, by the relations only."""
    rel = _codes(ep, cfg) == CONTACT
    ora = _codes(ep, cfg, "oracle") == CONTACT
    return {
        "frames": int(rel.size),
        "both": int((rel & ora).sum()),
        "oracle_only": int((ora & ~rel).sum()),
        "relations_only": int((rel & ~ora).sum()),
    }


def replay_episode(task: str, ep: Episode, configs: Sequence[ReplayConfig]) -> list[dict[str, Any]]:
    """One row per (configuration, replica) of episode ``ep``."""
    from tasks.compile.stage import plan_episode

    rows: list[dict[str, Any]] = []
    T = ep.action.shape[0]
    for cfg in configs:
        codes = _codes(ep, cfg)
        cp = CompileParams(factors={"precision": cfg.precision, "casual": cfg.casual}, chunk_size=50)
        compiled, _, _ = plan_episode(codes, ep.state, cfg.factors(), cp)
        for cr in compiled:
            acts = compiled_actions(ep.action, ep.state, cr.action_frames, cfg.target, cfg.lag, GRIPPERS)
            tr = replay_actions(task, ep.pose, acts)
            kept = cr.replica.frames
            goal = np.concatenate([kept[1:], [T - 1]])  # the source frame each step stands for
            track = np.abs(acts[:, ARM] - tr.states[1:, ARM]).mean(axis=1)
            path = np.linalg.norm(tr.tools[1:] - ep.tools[goal], axis=2).mean(axis=1) * 1000.0
            row: dict[str, Any] = {
                "config": cfg.name,
                "episode": ep.index,
                "replica": int(cr.replica.m),
                "steps": int(kept.size),
                "success": bool((tr.rewards >= MAX_REWARD).any()),
                "success_end": bool(tr.rewards[-1] >= MAX_REWARD),
                "max_reward": int(tr.rewards.max()),
                "first_success": int(np.argmax(tr.rewards >= MAX_REWARD)) + 1
                if (tr.rewards >= MAX_REWARD).any()
                else None,
            }
            for code, lab in enumerate(LABEL_NAMES):
                mine = cr.codes == code
                row[f"frames_{lab}"] = int(mine.sum())
                row[f"track_{lab}"] = float(track[mine].mean()) if mine.any() else None
                row[f"path_{lab}"] = float(path[mine].mean()) if mine.any() else None
            row["track"] = float(track.mean())
            row["path"] = float(path.mean())
            if cfg.contact is not None and cfg.contact_source == "relations" and cr.replica.m == 0:
                row |= {f"agree_{k}": v for k, v in contact_agreement(ep, cfg).items()}
            rows.append(row)
    return rows


def _work(args: tuple[str, Episode, list[ReplayConfig]]) -> list[dict[str, Any]]:
    task, ep, configs = args
    return replay_episode(task, ep, configs)


# -- loading a sample ---------------------------------------------------------------------------------
def load_sample(
    dataset: Path, espada_labels: Path | None = None, relations: Path | None = None, limit: int | None = None
) -> tuple[str, list[Episode]]:
    """The task and (the first ``limit``) episodes of a simulated sample, with truth (and espada) label codes
    per episode, and the relations stage's gripper centers when ``relations`` is given."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from tasks.compile.labels import load_frame_codes
    from tasks.dataset.reader import DatasetReader
    from tasks.schemas import ORACLE_FILE, WORLD_CAMERA

    dataset = Path(dataset)
    meta = dataset / "sim" / "episodes.json"
    if not meta.is_file():
        raise MissingInputError(
            f"{meta}: not found; replay needs a simulated sample (espada sample aloha), whose sim/episodes.json "
            "gives each episode's initial object pose"
        )
    doc = json.loads(meta.read_text())
    task = str(doc["task"])
    poses = {int(e["episode_index"]): np.asarray(e["object_pose"], float) for e in doc["episodes"]}
    reader = DatasetReader(dataset)
    lengths = {i: m.length for i, m in reader.episodes.items()}
    missing = sorted(set(lengths) - set(poses))
    if missing:
        raise ReplayError(f"{meta}: episode(s) {missing[:10]} of the dataset have no object_pose")
    truth, _, _ = load_frame_codes(dataset / "sim" / "phases.parquet", lengths)
    esp = load_frame_codes(espada_labels, lengths)[0] if espada_labels is not None else {}
    rel = None
    if relations is not None:
        from tasks.compile.contact import relations_tool_points

        first = sorted(lengths)[:limit]
        rel = relations_tool_points(relations, {e: lengths[e] for e in first}).tools
    oracle = pq.read_table(
        dataset / ORACLE_FILE, columns=["episode_index", "frame_index", "camera", "entity", "x", "y", "z"]
    )
    oracle = oracle.filter(pc.equal(oracle["camera"], WORLD_CAMERA))
    out: list[Episode] = []
    for ep in reader.iter_episodes(sorted(lengths)[:limit]):
        sel = oracle.filter(pc.equal(oracle["episode_index"], ep.index))
        tools = np.zeros((len(ep), 2, 3))
        ent = np.asarray(sel["entity"].to_pylist(), dtype=object)
        fr = sel["frame_index"].to_numpy()
        xyz = np.stack([sel[c].to_numpy() for c in ("x", "y", "z")], axis=1)
        for g, name in enumerate(("left_gripper", "right_gripper")):
            m = ent == name
            if m.sum() != len(ep):
                raise ReplayError(
                    f"{dataset / ORACLE_FILE}: episode {ep.index}: {int(m.sum())} world rows for {name}, "
                    f"expected one per frame ({len(ep)})"
                )
            tools[fr[m], g] = xyz[m]
        labels = {"truth": truth[ep.index]}
        if ep.index in esp:
            labels["espada"] = esp[ep.index]
        out.append(
            Episode(
                ep.index,
                poses[ep.index],
                ep.action.astype(np.float64),
                ep.state.astype(np.float64),
                tools,
                np.asarray(ep.env_state, dtype=np.float64),
                labels,
                None if rel is None else rel[ep.index],
            )
        )
    return task, out


# -- the run ------------------------------------------------------------------------------------------
def replay_sample(
    dataset: Path,
    configs: Sequence[ReplayConfig],
    *,
    espada_labels: Path | None = None,
    relations: Path | None = None,
    workers: int = 1,
    episodes: int | None = None,
    on_episode: Callable[[], None] | None = None,
) -> tuple[str, list[dict[str, Any]], dict[str, Any]]:
    """Replay every configuration's replicas of (the first ``episodes``) episodes; returns
    ``(task, rows, facts)`` where ``facts`` holds the reproduction check and the measured lag."""
    for cfg in configs:
        if cfg.target not in TARGETS:
            raise InputError(f"replay config {cfg.name}: target {cfg.target!r}: expected one of {TARGETS}")
        if cfg.labels == "espada" and espada_labels is None:
            raise InputError(f"replay config {cfg.name}: needs espada labels (--labels)")
        if cfg.contact is not None and cfg.contact_source == "relations" and relations is None:
            raise InputError(f"replay config {cfg.name}: needs the relations stage's output (--relations)")
    task, eps = load_sample(dataset, espada_labels, relations, episodes)
    if episodes is not None:
        eps = eps[:episodes]
    t0 = time.perf_counter()
    repro = max(check_reproduces(task, ep) for ep in eps[: min(3, len(eps))])
    errs = np.nanmean([lag_errors(ep.action, ep.state, GRIPPERS) for ep in eps], axis=0)
    facts: dict[str, Any] = {
        "task": task,
        "episodes": len(eps),
        "reproduction_max_abs_error": repro,
        "lag_error_rad": [round(float(e), 5) for e in errs],
        "measured_lag": int(np.nanargmin(errs)),
        "configs": [asdict(c) for c in configs],
    }
    rows: list[dict[str, Any]] = []
    jobs = [(task, ep, list(configs)) for ep in eps]
    results: Iterator[list[dict[str, Any]]]
    if workers > 1:
        pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"))
        results = pool.map(_work, jobs)
    else:
        pool = None
        results = map(_work, jobs)
    try:
        for r in results:
            rows.extend(r)
            if on_episode is not None:
                on_episode()
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    facts["seconds"] = round(time.perf_counter() - t0, 1)
    return task, rows, facts


def _mean(xs: Sequence[Any]) -> float | None:
    v = [float(x) for x in xs if x is not None]
    return float(np.mean(v)) if v else None


def summarise(
    task: str, rows: Sequence[dict[str, Any]], configs: Sequence[ReplayConfig], length: int = 400
) -> list[dict[str, Any]]:
    """One row per configuration: success over replicas (Wilson 95 % CI), speed-up, tracking and path error."""
    from tasks.evaluate.policy_stats import wilson

    out = []
    for cfg in configs:
        mine = [r for r in rows if r["config"] == cfg.name]
        if not mine:
            continue
        k, n = sum(r["success"] for r in mine), len(mine)
        lo, hi = wilson(k, n)
        fails = [r for r in mine if not r["success"]]
        row: dict[str, Any] = {
            "task": task,
            "config": cfg.name,
            "labels": cfg.labels,
            "precision": cfg.precision,
            "casual": cfg.casual,
            "contact": cfg.contact,
            "target": cfg.target,
            "lag": cfg.lag if cfg.target != "command" else None,
            "episodes": len({r["episode"] for r in mine}),
            "replicas": n,
            "success": k / n,
            "success_lo": lo,
            "success_hi": hi,
            "success_end": sum(r["success_end"] for r in mine) / n,
            "fail_reward3": sum(r["max_reward"] == 3 for r in fails) / n,
            "speedup": float(np.mean([length / r["steps"] for r in mine])),
            "track": _mean([r["track"] for r in mine]),
            "path": _mean([r["path"] for r in mine]),
        }
        for lab in LABEL_NAMES:
            row[f"track_{lab}"] = _mean([r[f"track_{lab}"] for r in mine])
            row[f"path_{lab}"] = _mean([r[f"path_{lab}"] for r in mine])
        row["contact_source"] = cfg.contact_source if cfg.contact is not None else None
        row |= _agreement([r for r in mine if "agree_frames" in r])
        out.append(row)
    return out


def _agreement(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Contact frames from the relations against the oracle's, summed over episodes: the share of frames
    on which both agree (contact or not), the overlap (both / either), and the oracle's contact frames the
    relations find (recall) and the relations' contact frames the oracle has (precision)."""
    if not rows:
        return {}
    n, both, o, r = (
        sum(int(x[f"agree_{k}"]) for x in rows) for k in ("frames", "both", "oracle_only", "relations_only")
    )
    return {
        "contact_frames_oracle": both + o,
        "contact_frames_relations": both + r,
        "contact_frame_agreement": (n - o - r) / n if n else None,
        "contact_overlap": both / (both + o + r) if both + o + r else None,
        "contact_recall": both / (both + o) if both + o else None,
        "contact_precision": both / (both + r) if both + r else None,
    }
