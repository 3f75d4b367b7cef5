"""Prefect's temporary API server, started so that it dies with the process that started it.

Prefect starts a temporary server (``uvicorn`` in a subprocess) for a flow run when no
``PREFECT_API_URL`` is set, and stops it at interpreter exit; a SIGKILLed parent never gets there and
the server keeps listening on loopback. :class:`OrphanSafeServer` is Prefect's own
``SubprocessASGIServer`` whose subprocess asks the kernel for SIGKILL when its parent dies
(:func:`tasks.process.die_with_parent`).

Prefect builds that command itself (its arguments and environment change between releases), and takes
no ``preexec_fn``. So while it starts the server, the name ``subprocess`` *in Prefect's server module
only* stands for :data:`DYING_WITH_PARENT`: the ``subprocess`` module with a ``Popen`` that adds the
``preexec_fn``. ``subprocess.Popen`` itself is never replaced, so no other caller, in any thread, is
affected.
"""

from __future__ import annotations

import subprocess
from types import ModuleType
from typing import Any
from unittest import mock

import prefect.server.api.server as prefect_server
from prefect.server.api.server import SubprocessASGIServer

from tasks.process import die_with_parent


class _DyingWithParent:
    """The ``subprocess`` module as Prefect's server module sees it while it starts the server."""

    def __init__(self, module: ModuleType) -> None:
        self._module = module

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)

    def Popen(self, *args: Any, **kwargs: Any) -> subprocess.Popen[Any]:
        kwargs.setdefault("preexec_fn", die_with_parent)
        return self._module.Popen(*args, **kwargs)


DYING_WITH_PARENT = _DyingWithParent(subprocess)


class OrphanSafeServer(SubprocessASGIServer):
    def _run_uvicorn_command(self) -> subprocess.Popen[Any]:
        with mock.patch.object(prefect_server, "subprocess", DYING_WITH_PARENT):
            return super()._run_uvicorn_command()
