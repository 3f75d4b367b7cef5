"""Child processes that die with their parent, so a SIGKILLed run leaves nothing running.

A killed parent cannot clean up after itself; on Linux the kernel can: ``prctl(PR_SET_PDEATHSIG)`` in
the child asks for a signal when the thread that created it exits. Used as ``preexec_fn`` of
subprocesses (the temporary Prefect server, ``dvc``) and as the initializer of worker pools.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGKILL) -> None:
    """In the calling (child) process: receive ``sig`` when the parent dies (no-op off Linux)."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    # The parent may have died between fork and prctl: then we were re-parented already.
    if os.getppid() == 1:
        os.kill(os.getpid(), sig)
