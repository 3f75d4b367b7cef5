"""The temporary Prefect server dies with its parent, without replacing ``subprocess.Popen`` for anyone."""

from __future__ import annotations

import subprocess
import sys
import threading
from typing import Any

import prefect.server.api.server as prefect_server
import pytest

from flows.server import OrphanSafeServer

# The child reports the signal it gets when its parent dies (prctl PR_GET_PDEATHSIG).
PDEATHSIG = (
    "import ctypes, ctypes.util; libc = ctypes.CDLL(ctypes.util.find_library('c'), use_errno=True); "
    "v = ctypes.c_int(); libc.prctl(2, ctypes.byref(v), 0, 0, 0); print(v.value)"
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_the_server_process_dies_with_its_parent_and_popen_stays_prefects(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    original = subprocess.Popen
    seen: dict[str, Any] = {}

    def prefects_start(self: Any) -> subprocess.Popen[Any]:
        # what Prefect's own method does: subprocess.Popen through its module's name `subprocess`
        seen["global_popen"] = subprocess.Popen
        other: list[Any] = []
        t = threading.Thread(
            target=lambda: other.append(
                subprocess.run([sys.executable, "-c", PDEATHSIG], capture_output=True, text=True)
            )
        )
        t.start()
        t.join()
        seen["other_thread"] = other[0].stdout.strip()
        return prefect_server.subprocess.Popen(
            [sys.executable, "-c", PDEATHSIG], stdout=subprocess.PIPE, text=True
        )

    monkeypatch.setattr(prefect_server.SubprocessASGIServer, "_run_uvicorn_command", prefects_start)
    proc = OrphanSafeServer._run_uvicorn_command(object.__new__(OrphanSafeServer))
    out, _ = proc.communicate(timeout=60)
    assert out.strip() == "9", "the server's process does not get SIGKILL when its parent dies"
    assert seen["global_popen"] is original, "subprocess.Popen was replaced for every caller"
    assert seen["other_thread"] == "0", "a subprocess started elsewhere meanwhile got the server's preexec_fn"
    assert prefect_server.subprocess is subprocess, "Prefect's module keeps its own subprocess afterwards"
