"""Task runners: propagate fanned out on a local Dask cluster equals the thread-pool run."""

from __future__ import annotations

from pathlib import Path

import pytest
from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

from flows.pipeline import STAGE_FLOWS
from flows.runners import RunnerUnavailable, make_task_runner
from tasks.manifest import read_manifest
from tasks.params import load_params
from tests.factories import seed_stage
from tests.flows.conftest import TINY_PARAMS, write_params


def test_runner_choices() -> None:
    assert isinstance(make_task_runner("threads", workers=3), ThreadPoolTaskRunner)
    assert isinstance(make_task_runner("processes", workers=2), ProcessPoolTaskRunner)
    from prefect_dask import DaskTaskRunner

    assert isinstance(make_task_runner("dask", dask_address="tcp://127.0.0.1:8786"), DaskTaskRunner)
    try:
        import prefect_ray  # noqa: F401
    except ImportError:
        with pytest.raises(RunnerUnavailable, match="pip install prefect-ray"):
            make_task_runner("ray")
    with pytest.raises(ValueError, match="threads, processes, dask, ray"):
        make_task_runner("slurm")


@pytest.mark.slow
def test_propagate_on_a_local_dask_cluster_equals_threads(
    prefect_server: str, user_dataset: Path, tmp_path: Path
) -> None:

    write_params(tmp_path / "params.yaml", TINY_PARAMS)
    params = load_params(tmp_path / "params.yaml")
    seeds = tmp_path / "seed_labels"
    seed_stage(user_dataset, None, seeds, params.seed_labels, params.gripper)
    outputs = {}
    for kind in ("threads", "dask"):
        out = tmp_path / kind / "05_propagate"
        flow = STAGE_FLOWS["propagate"].with_options(task_runner=make_task_runner(kind, workers=2))
        result = flow(
            out=str(out),
            inputs={"dataset": str(user_dataset), "seed_labels": str(seeds)},
            params=str(tmp_path / "params.yaml"),
            project=str(tmp_path),
            shards=2,
        )
        assert result["state"] == "Completed"
        assert [t["name"] for t in result["tasks"]] == [
            "propagate-shard[0]",
            "propagate-shard[1]",
            "propagate-merge",
        ]
        outputs[kind] = {o.path: o.sha256 for o in read_manifest(out).outputs}
    assert outputs["dask"] == outputs["threads"]
    assert set(outputs["dask"]) == {"segments.parquet", "frame_labels.parquet"}
