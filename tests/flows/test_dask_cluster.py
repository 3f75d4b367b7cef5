"""`espada run --runner dask` against a real Dask cluster of separate processes on 127.0.0.1.

Each test starts ``dask scheduler`` on a free port and two ``dask worker ... --nthreads 1`` processes
(the venv's ``dask`` CLI, each in its own process group), all reporting to the session's Prefect
server, and tears them down whatever happens. The data are on the shared file system. Propagate and
compile run in 2 shards each on the workers; every stage's manifest hash (its whole output folder,
manifest included) must equal the threads runner's on the same inputs, laid out the same way (sibling
projects, so recorded relative paths agree). One test SIGKILLs the worker running compile's second
shard (held there by ``ESPADA_FAULT_SHARD_DELAY``): the run must complete with the same outputs, or
fail naming the problem with nothing half published, and then a re-run completes.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.flows.conftest import (
    ESPADA,
    TINY_PARAMS,
    VENV_BIN,
    free_port,
    make_project,
    project_env,
    stop_group,
)

pytestmark = pytest.mark.slow

DASK = str(VENV_BIN / "dask")


@dataclass
class Cluster:
    address: str
    scheduler: subprocess.Popen[bytes]
    workers: list[subprocess.Popen[bytes]]
    logs: Path

    def log_tail(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in sorted(self.logs.glob("*.log")))


@contextlib.contextmanager
def dask_cluster(tmp: Path, env: dict[str, str] | None = None, workers: int = 2) -> Iterator[Cluster]:
    """``dask scheduler`` + ``workers`` x ``dask worker --nthreads 1`` on 127.0.0.1; killed on exit."""
    logs = tmp / "dask-logs"
    logs.mkdir(parents=True, exist_ok=True)
    full_env = project_env(tmp, {"DASK_DISTRIBUTED__WORKER__DAEMON": "False", **(env or {})})
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []

    def start(name: str, *args: str) -> subprocess.Popen[bytes]:
        out = open(logs / f"{name}.log", "wb")  # noqa: SIM115 (the child holds it; closed with the test dir)
        proc = subprocess.Popen(
            [DASK, *args], env=full_env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
        procs.append(proc)
        return proc

    try:
        scheduler = start(
            "scheduler", "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"
        )
        started = [
            start(f"worker{i}", "worker", address, "--nthreads", "1", "--name", f"w{i}", "--no-dashboard")
            for i in range(workers)
        ]
        cluster = Cluster(address, scheduler, started, logs)
        _wait_for_workers(cluster, workers)
        yield cluster
    finally:
        for proc in reversed(procs):
            stop_group(proc, timeout=10)


def _wait_for_workers(cluster: Cluster, n: int, timeout: float = 240) -> None:
    from distributed import Client

    deadline = time.monotonic() + timeout
    while True:
        try:
            with Client(cluster.address, timeout=10) as client:
                client.wait_for_workers(n, timeout=max(1.0, deadline - time.monotonic()))
                return
        except OSError:
            if time.monotonic() > deadline or cluster.scheduler.poll() is not None:
                pytest.fail(f"the Dask cluster did not start at {cluster.address}:\n{cluster.log_tail()}")
            time.sleep(1)


def espada_run(dataset: Path, *extra: str) -> list[str]:
    return [ESPADA, "run", "--dataset", str(dataset), "--no-dvc", "--json", "--shards", "2", *extra]


def run_record(project: Path, args: list[str], timeout: float = 900) -> dict[str, Any]:
    proc = subprocess.run(
        args,
        cwd=project,
        env=project_env(project),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    assert proc.returncode == 0, f"{' '.join(args)} exited {proc.returncode}\n{proc.stderr[-6000:]}"
    return dict(json.loads(proc.stdout))


def stage_hashes(record: dict[str, Any]) -> dict[str, str | None]:
    return {s["stage"]: s["sha256"] for s in record["stages"] if s["state"] != "Skipped"}


def task_names(record: dict[str, Any], stage: str) -> list[str]:
    return [t["name"] for t in next(s for s in record["stages"] if s["stage"] == stage)["tasks"]]


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory, g1_root: Path, prefect_server: str) -> Path:
    """The inputs on the shared file system: the G1 subset and benchmarks/fleet.py's synthetic set
    (8 episodes x 120 frames, four cameras by reference) with its seed labels."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from benchmarks.fleet import write_fleet_dataset
    from benchmarks.scale import write_seed_labels

    root = tmp_path_factory.mktemp("dask")
    for part in ("meta", "data", "videos"):
        shutil.copytree(g1_root / part, root / "g1" / part)
    bounds = write_fleet_dataset(root / "fleet", 8, 120)
    write_seed_labels(root / "fleet_seed.parquet", bounds[0])
    return root


def project(base: Path, name: str) -> Path:
    """A project beside the inputs (so every run records the same relative input paths), with the
    fleet set's seed labels where `espada run` finds a person's seed."""
    root = make_project(base / name, TINY_PARAMS)
    seed = root / "data" / "fleet" / "labels" / "seed" / "segments.parquet"
    seed.parent.mkdir(parents=True)
    shutil.copyfile(base / "fleet_seed.parquet", seed)
    return root


@pytest.fixture(scope="module")
def threads(base: Path) -> dict[str, dict[str, str | None]]:
    """The threads runner's stage hashes on both inputs."""
    root = project(base, "threads")
    return {name: stage_hashes(run_record(root, espada_run(base / name))) for name in ("g1", "fleet")}


def test_g1_and_fleet_on_a_two_worker_cluster_equal_threads(
    base: Path, threads: dict[str, dict[str, str | None]]
) -> None:
    root = project(base, "dask")
    with dask_cluster(base / "dask-cluster", project_env(root)) as cluster:
        for name in ("g1", "fleet"):
            record = run_record(
                root, espada_run(base / name, "--runner", "dask", "--dask-address", cluster.address)
            )
            assert stage_hashes(record) == threads[name], name
            for stage in ("propagate", "compile"):
                assert task_names(record, stage) == [
                    f"{stage}-shard[0]",
                    f"{stage}-shard[1]",
                    f"{stage}-merge",
                ]
        assert all(w.poll() is None for w in cluster.workers)
    assert {"propagate", "compile", "seed_labels"} <= set(threads["fleet"])
    compiled = root / "data" / "fleet" / "06_compile"
    info = json.loads((compiled / "meta" / "info.json").read_text())
    assert info["total_episodes"] > 8 and sum("images" in k for k in info["features"]) == 4
    assert not list(compiled.parent.glob(".06_compile.*")), "shard parts or staging left behind"


def test_a_worker_killed_during_a_compile_shard(
    base: Path, threads: dict[str, dict[str, str | None]]
) -> None:
    root = project(base, "killed")
    data = root / "data" / "fleet"
    env = project_env(root, {"ESPADA_FAULT_SHARD_DELAY": "compile:1:120"})
    with dask_cluster(base / "killed-cluster", env) as cluster:
        args = espada_run(base / "fleet", "--runner", "dask", "--dask-address", cluster.address)
        proc = subprocess.Popen(
            args, cwd=root, env=project_env(root), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            pid = _shard_pid(data, proc, timeout=600)
            victim = next(w for w in cluster.workers if os.getpgid(pid) == w.pid)
            os.killpg(victim.pid, signal.SIGKILL)  # the worker (and its nanny), mid-shard
            victim.wait(timeout=30)
            out, err = proc.communicate(timeout=900)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if proc.returncode == 0:
            assert stage_hashes(json.loads(out)) == threads["fleet"]
        else:  # a clean failure: a message, nothing half published, and a re-run completes
            assert re.search(r"(?i)worker|killed|lost", err), err[-4000:]
            compiled = data / "06_compile"
            assert not compiled.exists() or (compiled / "manifest.json").is_file()
            record = run_record(root, args)
            assert stage_hashes(record) == threads["fleet"]
        assert [w.poll() is None for w in cluster.workers].count(True) == 1
    assert not list(data.glob(".06_compile.*")), "a staging folder or shard part was left behind"


def _shard_pid(data: Path, proc: subprocess.Popen[str], timeout: float) -> int:
    """The pid of the worker process running compile's shard 1 (its staging folder is named with it)."""
    deadline = time.monotonic() + timeout
    pattern = re.compile(r"^\.[0-9a-f]{16}-001\.(\d+)-[0-9a-f]{6}$")
    while time.monotonic() < deadline:
        for p in (data / ".06_compile.parts").glob(".*-001.*"):
            m = pattern.match(p.name)
            if m:
                return int(m.group(1))
        if proc.poll() is not None:
            pytest.fail(
                f"espada run ended before compile's shard 1 started:\n{proc.stderr.read()[-4000:] if proc.stderr else ''}"
            )
        time.sleep(0.5)
    pytest.fail("compile's shard 1 did not start")
