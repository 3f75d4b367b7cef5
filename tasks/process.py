"""Child processes that die with their parent, so a SIGKILLed run leaves nothing running.

A killed parent cannot clean up after itself; on Linux the kernel can: ``prctl(PR_SET_PDEATHSIG)`` in
the child asks for a signal when the thread that created it exits. Used as ``preexec_fn`` of
subprocesses (the temporary Prefect server, ``dvc``) and as the initializer of worker pools. The C
library is loaded here, in the parent: a ``preexec_fn`` runs between fork and exec, where looking a
library up (which may start ``ldconfig``) is not safe.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys

PR_SET_PDEATHSIG = 1
_LIBC = (
    ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if sys.platform.startswith("linux")
    else None
)


def die_with_parent(sig: int = signal.SIGKILL) -> None:
    """In the calling (child) process: receive ``sig`` when the parent dies (no-op off Linux)."""
    if _LIBC is None:
        return
    if _LIBC.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    # The parent may have died between fork and prctl: then we were re-parented already.
    if os.getppid() == 1:
        os.kill(os.getpid(), sig)
