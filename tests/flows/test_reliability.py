"""A killed run leaves no process behind and no partial output; two runs on one data folder do not mix.

The kill tests SIGKILL only the `espada run` process itself (not its process group), as a crash or an
out-of-memory kill would, and then check by pid that every process it had started is gone.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import psutil
import pytest

from flows.lineage import lineage, verify
from tasks.contract import leftovers
from tasks.locks import Busy, data_lock
from tasks.manifest import read_manifest
from tests.flows.conftest import (
    ESPADA,
    TINY_PARAMS,
    project_env,
    run_cli,
    stop_group,
    write_params,
)


def wait_for(
    condition: Callable[[], bool], what: str, timeout: float = 240, proc: subprocess.Popen | None = None
) -> None:
    """A bounded wait on a condition (the run's own progress), failing with what was awaited."""
    deadline = time.monotonic() + timeout
    while not condition():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the run exited ({proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


def test_lock_refuses_names_the_holder_and_dies_with_it(tmp_path: Path) -> None:
    data = tmp_path / "data"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from tasks.locks import data_lock\n"
            "with data_lock(Path(sys.argv[1])):\n    print('held', flush=True); time.sleep(60)",
            str(data),
        ],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(Busy, match=rf"pid {holder.pid}"), data_lock(data):
            pass
        t0 = time.monotonic()
        with pytest.raises(Busy, match=r"after waiting 0\.5 s"), data_lock(data, wait=0.5):
            pass
        assert time.monotonic() - t0 >= 0.5
        os.killpg(holder.pid, signal.SIGKILL)  # a SIGKILLed holder leaves no stale lock
        holder.wait(timeout=10)
        with data_lock(data, wait=5), data_lock(data):  # re-entrant within a process
            pass
    finally:
        stop_group(holder)


# -- SIGKILL at start-up, mid-stage and mid-publish --------------------------------------------------------
@pytest.fixture
def project_k(project_a_copy: tuple[Path, dict]) -> Path:
    """A copy of its own of project A after its clean run (each kill test changes its params)."""
    return project_a_copy[0]


def start_run(root: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [ESPADA, "run"],
        cwd=root,
        env=project_env(root, {"PREFECT_API_URL": "", **(env or {})}),  # its own temporary server
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def kill_and_check_nothing_survives(run: subprocess.Popen[bytes]) -> None:
    family = [run.pid, *(c.pid for c in psutil.Process(run.pid).children(recursive=True))]
    os.kill(run.pid, signal.SIGKILL)
    run.wait(timeout=30)
    deadline = time.monotonic() + 20
    alive = [p for p in family if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
    while alive and time.monotonic() < deadline:
        time.sleep(0.1)
        alive = [
            p for p in alive if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
        ]
    assert not alive, (
        f"processes of the killed run still alive: {[psutil.Process(p).cmdline() for p in alive]}"
    )


def kill_once_the_server_is_up(run: subprocess.Popen[bytes]) -> None:
    """SIGKILL ``run`` as soon as its temporary Prefect server (a ``uvicorn`` child) is up, and check that
    none of its processes survives."""

    def cmdline(p: psutil.Process) -> str:
        try:
            return " ".join(p.cmdline())
        except psutil.Error:  # a child that exited (a zombie not yet reaped) or went away meanwhile
            return ""

    def server_started() -> bool:
        kids = psutil.Process(run.pid).children(recursive=True)
        return any("uvicorn" in cmdline(k) for k in kids)

    try:
        wait_for(server_started, "the temporary Prefect server to start", proc=run)
        kill_and_check_nothing_survives(run)
    finally:
        stop_group(run)


def states(record: dict) -> dict[str, str]:
    return {s["stage"]: s["state"] for s in record["stages"]}


def whole(data: Path) -> dict[str, str]:
    """Every published stage folder is complete and verifies; returns their content hashes."""
    out = {}
    for d in sorted(data.glob("0*")):
        assert not verify(lineage(d)), f"{d.name}: partial or drifted output"
        out[d.name] = read_manifest(d).sha256
    return out


@pytest.mark.slow
def test_sigkill_at_startup_leaves_no_server_behind(project_k: Path) -> None:
    before = whole(project_k / "data")
    write_params(project_k / "params.yaml", {**TINY_PARAMS, "propagate": {"snap_window": 10}})
    kill_once_the_server_is_up(start_run(project_k))
    assert whole(project_k / "data") == before, "nothing had run yet: the outputs are the old ones"
    record = json.loads(run_cli("run", "--json", cwd=project_k).stdout)
    assert states(record)["propagate"] == "Completed" and states(record)["sample"] == "Cached"


@pytest.mark.slow
def test_sigkill_mid_stage_keeps_the_old_outputs_and_the_rerun_sweeps(project_k: Path) -> None:
    data = project_k / "data"
    before = whole(data)
    write_params(project_k / "params.yaml", {**TINY_PARAMS, "propagate": {"rho": 0.1}})
    run = start_run(project_k)
    try:
        building = lambda: bool(leftovers(data / "05_propagate")) or (data / ".05_propagate.parts").exists()  # noqa: E731
        wait_for(building, "propagate to start writing", proc=run)
        kill_and_check_nothing_survives(run)
    finally:
        stop_group(run)
    assert whole(data) == before, "every published folder is still the old, complete one"
    record = json.loads(run_cli("run", "--json", cwd=project_k).stdout)
    assert states(record) == {
        "sample": "Cached",
        "tracks": "Skipped",
        "relations": "Cached",
        "seed_labels": "Cached",
        "propagate": "Completed",
        "compile": "Completed",
    }
    assert not any(leftovers(d) for d in data.glob("0*")) and not (data / ".05_propagate.parts").exists()
    assert read_manifest(data / "05_propagate").params["propagate"]["rho"] == 0.1
    whole(data)


@pytest.mark.slow
def test_sigkill_mid_publish_leaves_the_new_output_whole(project_k: Path) -> None:
    data = project_k / "data"
    write_params(
        project_k / "params.yaml", {**TINY_PARAMS, "propagate": {"rho": 0.1}, "compile": {"chunk_size": 80}}
    )
    run = start_run(project_k, {"ESPADA_FAULT_PUBLISH_DELAY": "06_compile:60"})
    try:
        aside = lambda: any(".old-" in p.name for p in leftovers(data / "06_compile"))  # noqa: E731
        wait_for(aside, "compile to publish", proc=run)
        kill_and_check_nothing_survives(run)
    finally:
        stop_group(run)
    assert read_manifest(data / "06_compile").params["compile"]["chunk_size"] == 80, (
        "the new output is in place"
    )
    whole(data)
    record = json.loads(run_cli("run", "--json", cwd=project_k).stdout)
    assert set(states(record).values()) <= {"Cached", "Skipped"}
    assert not leftovers(data / "06_compile"), "the set-aside old output was swept"


@pytest.mark.slow
def test_a_killed_evaluation_matrix_leaves_no_server_behind(tmp_path: Path) -> None:
    """`espada evaluate matrix` SIGKILLed once its temporary Prefect server is up: the server (and any
    worker) dies with it, as for `espada run`."""
    from tests.factories import TINY_EVALUATE

    write_params(tmp_path / "params.yaml", {"evaluate": TINY_EVALUATE})
    args = ["evaluate", "matrix", "--out", str(tmp_path / "m"), "--tasks", "transfer_cube", "--seeds", "0"]
    args += ["--conditions", "original", "--frontier-task", "none", "--episodes", "2", "--rollouts", "2"]
    run = subprocess.Popen(
        [ESPADA, *args, "--params", str(tmp_path / "params.yaml"), "--project", str(tmp_path)],
        cwd=tmp_path,
        env=project_env(tmp_path, {"PREFECT_API_URL": "", "PREFECT_HOME": str(tmp_path / ".prefect")}),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    kill_once_the_server_is_up(run)
