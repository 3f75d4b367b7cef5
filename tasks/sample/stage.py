"""The sample stage: simulated scripted ALOHA demonstrations as a LeRobot v3.0 dataset with ground truth.

    espada stage sample --out data/01_sample                # params.yaml's sample section
    espada sample aloha --task insertion --episodes 20 --out data/sample_insertion

Attempts are simulated (:mod:`tasks.sample.sim`, in ``--workers`` processes; each attempt is seeded on
its own, so the result does not depend on the worker count) until ``params.sample.episodes`` succeeded;
kept episodes are numbered ``0..N-1``. The staging folder receives:

* the LeRobot v3.0 dataset (lerobot's own ``create / add_frame / save_episode / finalize``, through
  :class:`tasks.dataset.writer.EpisodeWriter` for state-only data) at 50 fps: ``observation.state`` and
  ``action`` (14 joints), ``observation.environment_state`` (object poses) and, with ``render: top``, the
  ``top`` camera as ``observation.images.top`` video;
* ``sim/phases.parquet``, ``sim/oracle.parquet`` (:mod:`tasks.sample.tables`), ``sim/cameras.json``
  (intrinsics and extrinsics, OpenCV convention) and ``sim/episodes.json`` (per kept episode its attempt,
  object pose, key times and rewards).
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from gym_aloha.constants import FPS

from tasks.contract import StageInputs, StageResult
from tasks.dataset.writer import EpisodeWriter, canonical_stats, quiet_datasets
from tasks.errors import EspadaError
from tasks.execution import current
from tasks.params import Params, SampleParams
from tasks.progress import progress_bar
from tasks.sample.policies import EPISODE_LEN
from tasks.sample.sim import (
    CAMERA_KEY,
    MAX_ATTEMPTS,
    REPO_ID,
    TASK_TEXT,
    TOOL_POINT,
    EpisodeJob,
    EpisodeRecord,
    attempts,
    cameras_json,
    entities,
)
from tasks.sample.tables import dataset_features, oracle_table, segment_rows
from tasks.schemas import TableWriter, write_table


class SampleError(EspadaError, ValueError):
    """The sample cannot be generated as asked (too many failed attempts)."""


def generate_sample(inputs: StageInputs, params: Params, out_dir: Path) -> StageResult:
    """Simulate ``params.sample.episodes`` successful episodes into ``out_dir`` (see the module docstring)."""
    sp = params.sample
    out_dir.rmdir()  # LeRobotDataset.create makes its root itself
    with quiet_datasets():
        run = _record(out_dir, sp)
    outputs = ["meta", "data", "sim"]
    if (out_dir / "videos").exists():
        outputs.append("videos")
    tried = run["attempts"]
    import gym_aloha
    import lerobot
    import mujoco

    return StageResult(
        outputs=outputs,
        backend={
            "simulator": f"mujoco {mujoco.__version__}",
            "gym_aloha": getattr(gym_aloha, "__version__", "0.1.5"),
            "lerobot": lerobot.__version__,
        },
        metrics={
            "episodes": len(run["kept"]),
            "attempts": len(tried),
            "success_rate": len(run["kept"]) / len(tried),
            "ee_success_rate": sum(a["ee_reward"] == 4 for a in tried) / len(tried),
        },
        timings={"seconds": {k: round(v, 2) for k, v in run["seconds"].items()}, "workers": run["workers"]},
    )


def _record(root: Path, params: SampleParams) -> dict[str, Any]:
    """Simulate attempts until ``params.episodes`` succeed, writing the data set and sim/ tables at ``root``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # heavy import (torch), needed here only

    task = params.task
    render = params.render == "top"
    n = params.episodes
    workers = max(1, min(current().workers, n))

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

    features = dataset_features(task, params)
    if render:
        ds = LeRobotDataset.create(
            repo_id=REPO_ID[task],
            fps=FPS,
            features=features,
            root=root,
            robot_type="aloha",
            use_videos=True,
            video_backend="pyav",
            image_writer_threads=4,
        )
        writer: EpisodeWriter | None = None
    else:  # state only: whole episodes through save_episode(episode_data=...), ~3x faster than add_frame
        writer = EpisodeWriter(root, REPO_ID[task], FPS, features, robot_type="aloha")
        ds = writer.dataset
    sim_dir = root / "sim"
    sim_dir.mkdir()
    tried: list[dict[str, Any]] = []
    kept: list[dict[str, Any]] = []
    segments: dict[str, list[Any]] = {}
    seconds = {"ee": 0.0, "replay": 0.0, "render": 0.0, "write": 0.0}
    with (
        TableWriter(sim_dir / "oracle.parquet", "oracle") as oracle,
        progress_bar(f"sample {task}", n) as bar,
        writer if writer is not None else contextlib.nullcontext(),
    ):
        for rec in attempts(make_job, workers, MAX_ATTEMPTS(n)):
            for k, v in rec.seconds.items():
                seconds[k] += v
            tried.append(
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
                oracle.write(oracle_table(rec, ep, task))
                for column, values in segment_rows(rec, ep, task).items():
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
                bar.advance()
            bar.describe(f"sample {task} (attempts {len(tried)}, ok {len(kept) / len(tried):.0%})")
            if len(kept) == n:
                break
        if writer is None:
            ds.finalize()  # the EpisodeWriter finalizes when its block ends
            canonical_stats(root)
        if len(kept) < n:
            raise SampleError(
                f"only {len(kept)} of {len(tried)} scripted {task} attempts succeeded; {n} were requested "
                f"(seed {params.seed}, jitter {params.jitter}). Lower the jitter or request fewer episodes."
            )
    write_table(segments, sim_dir / "phases.parquet", "segments")
    cams = cameras_json(task, params.image_height, params.image_width)
    (sim_dir / "cameras.json").write_text(json.dumps(cams, indent=2) + "\n")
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
                "attempts": tried,
            },
            indent=1,
        )
        + "\n"
    )
    return {"kept": kept, "attempts": tried, "seconds": seconds, "workers": workers}


def _write_episode(ds: Any, writer: EpisodeWriter | None, rec: EpisodeRecord, task: str) -> None:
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
