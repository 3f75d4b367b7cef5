"""A killed run publishes nothing partial; two runs on one data folder do not interleave."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from flows.publish import DataFolderBusy, data_lock, publish, staging, sweep

from tests.flows.conftest import stop_group


def test_staging_publishes_whole_or_not_at_all(tmp_path: Path) -> None:
    out = tmp_path / "data" / "05_propagate"
    with staging(out) as tmp:
        (tmp / "a.parquet").write_text("old a")
        (tmp / "b.parquet").write_text("old b")
    with pytest.raises(RuntimeError), staging(out) as tmp:
        (tmp / "a.parquet").write_text("new a")
        raise RuntimeError("killed between the two tables")
    assert (out / "a.parquet").read_text() == "old a" and (out / "b.parquet").read_text() == "old b"
    new = tmp_path / "data" / ".tmp" / "05_propagate" / "staging-by-hand"
    new.mkdir(parents=True)
    (new / "a.parquet").write_text("new a")
    publish(new, out)
    assert sorted(p.name for p in out.iterdir()) == ["a.parquet"]
    leftover = tmp_path / "data" / ".tmp" / "05_propagate" / "staging-123-dead"
    leftover.mkdir()
    (tmp_path / "data" / ".05_propagate.x1.tmp").mkdir()
    assert sweep(tmp_path / "data", ["05_propagate"]) == 2
    assert not leftover.exists() and out.is_dir()


def test_lock_refuses_names_the_holder_and_dies_with_it(tmp_path: Path) -> None:
    data = tmp_path / "data"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from flows.publish import data_lock\n"
            "with data_lock(Path(sys.argv[1])):\n    print('held', flush=True); time.sleep(60)",
            str(data),
        ],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(DataFolderBusy, match=rf"pid {holder.pid}"), data_lock(data):
            pass
        t0 = time.monotonic()
        with pytest.raises(DataFolderBusy, match=r"after waiting 0\.5 s"), data_lock(data, wait=0.5):
            pass
        assert time.monotonic() - t0 >= 0.5
        os.killpg(holder.pid, signal.SIGKILL)  # a SIGKILLed holder leaves no stale lock
        holder.wait(timeout=10)
        with data_lock(data, wait=5):
            pass
    finally:
        stop_group(holder)
