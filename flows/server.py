"""Prefect's temporary API server, started so that it dies with the process that started it.

Prefect starts a temporary server (``uvicorn`` in a subprocess) for a flow run when no
``PREFECT_API_URL`` is set, and stops it at interpreter exit; a SIGKILLed parent never gets there and
the server keeps listening on loopback. :class:`OrphanSafeServer` is Prefect's own
``SubprocessASGIServer`` whose subprocess asks the kernel for SIGKILL when its parent dies
(:func:`tasks.process.die_with_parent`).
"""

from __future__ import annotations

import subprocess
from typing import Any

from prefect.server.api.server import SubprocessASGIServer

from tasks.process import die_with_parent


class OrphanSafeServer(SubprocessASGIServer):
    def _run_uvicorn_command(self) -> subprocess.Popen[Any]:
        original = subprocess.Popen

        def popen(*args: Any, **kwargs: Any) -> subprocess.Popen[Any]:
            kwargs.setdefault("preexec_fn", die_with_parent)
            return original(*args, **kwargs)

        subprocess.Popen = popen  # type: ignore[misc,assignment]  # only while Prefect builds its command
        try:
            return super()._run_uvicorn_command()
        finally:
            subprocess.Popen = original  # type: ignore[misc]
