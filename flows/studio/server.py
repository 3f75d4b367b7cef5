"""Serving the studio: the Starlette app (:mod:`flows.studio.app`) under uvicorn, on 127.0.0.1 only.

The socket is bound here, before uvicorn starts, so a port in use is one clear error
(:class:`PortInUseError`), and port 0 picks a free one whose address is known at once.

    server = make_server(StudioPaths.make(dataset), port=8765)   # token: a fresh random one
    print(server.page_url)        # http://127.0.0.1:8765/?token=...
    server.serve_forever()        # until Ctrl+C; or start() / shutdown() from a test
"""

from __future__ import annotations

import errno
import logging
import secrets
import socket
import threading
import time

import uvicorn

from flows.studio.app import create_app
from flows.studio.model import Studio
from flows.studio.sources import StudioPaths
from tasks.errors import EspadaError

log = logging.getLogger(__name__)
HOST = "127.0.0.1"


class PortInUseError(EspadaError, OSError):
    """The port asked for is taken."""


def new_token() -> str:
    """A random access token, as Jupyter makes one (48 hex digits)."""
    return secrets.token_hex(24)


def bind(port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((HOST, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise PortInUseError(
                f"port {port} on {HOST}: address in use (another studio or program listens there); "
                "pick another --port, or --port 0 for any free one"
            ) from None
        raise
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


class StudioServer:
    """One studio served by uvicorn on an already-bound loopback socket."""

    def __init__(self, studio: Studio, sock: socket.socket, token: str | None = "") -> None:
        """``sock``: bound by :func:`bind`; ``token``: ``""`` makes a random one, ``None`` turns the
        check off (``--no-token``)."""
        self.studio = studio
        self.token = new_token() if token == "" else token
        self.sock = sock
        self.server_address = self.sock.getsockname()[:2]
        config = uvicorn.Config(
            create_app(studio, self.token),
            log_level="warning",
            access_log=False,
            lifespan="off",
            timeout_graceful_shutdown=5,
            timeout_keep_alive=5,
        )
        self.server = uvicorn.Server(config)
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """The base address (API routes are ``url + "api/..."``)."""
        return f"http://{HOST}:{self.server_address[1]}/"

    def page_url(self, fragment: str = "") -> str:
        """The address to open: it carries the token, which the page exchanges for its cookie."""
        return self.url + (f"?token={self.token}" if self.token else "") + fragment

    def auth_headers(self) -> dict[str, str]:
        """What a script sends instead of the cookie."""
        return {"Authorization": f"token {self.token}"} if self.token else {}

    def serve_forever(self) -> None:
        """Serve until Ctrl+C (uvicorn handles SIGINT/SIGTERM in the main thread) or :meth:`shutdown`."""
        self.server.run(sockets=[self.sock])

    def start(self, timeout: float = 30.0) -> StudioServer:
        """Serve from a thread; return once uvicorn accepts connections."""
        self._thread = threading.Thread(target=self.serve_forever, name="studio-http", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the studio's HTTP server did not start")
            time.sleep(0.02)
        return self

    def shutdown(self) -> None:
        """Stop serving: open connections finish their request and are closed (keep-alive ones too)."""
        self.server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=20)

    def server_close(self) -> None:
        self.sock.close()
        self.studio.frames.close()


def make_server(paths: StudioPaths, port: int = 0, shards: int = 4, token: str | None = "") -> StudioServer:
    """A studio server bound to 127.0.0.1 (``port`` 0 picks a free one); call ``serve_forever``.

    The port is taken first, so a port in use is refused before the dataset is read."""
    sock = bind(port)
    try:
        return StudioServer(Studio(paths, shards=shards), sock, token)
    except BaseException:
        sock.close()
        raise
