"""The studio's HTTP side: a Starlette app over :class:`flows.studio.model.Studio`, on 127.0.0.1 only.

Routes (JSON unless noted)::

    GET  /                                   the page (static/index.html); ?token=T sets the cookie
    GET  /static/NAME                        assets shipped in this package
    GET  /api/overview                       every episode: timelines, cost percentile, speed-up, fractions
    GET  /api/episode/EP                     signals (gripper, joint speed, r_t), label tables, cameras
    GET  /api/frame/EP/CAM/I.jpg             frame I of camera CAM (index into the episode's cameras), JPEG
    POST /api/labels/EP {mode, segments}     mode: seed | add_seed | reviewed | remove_seed
    POST /api/propagate                      queue the propagate flow; returns the job
    POST /api/coverage                       queue the coverage scoring; returns the job
    GET  /api/jobs/ID                        a job's state and progress
    GET  /api/suggest?video=1                the next seed to label (or the job computing it)
    GET  /api/keyframes?episode=EP           keyframes of an episode, the entities and the file
    POST /api/keyframes {episode, frame, entity, camera, box}   add or replace one box
    POST /api/keyframes/delete {episode, frame, entity, camera} remove one

Access works the way Jupyter's does. The studio makes a random token when it starts and prints the
page's address with it (``/?token=T``); opening that address exchanges the token for an HttpOnly,
SameSite=Strict cookie (named after the port, so two studios do not clash) and redirects to ``/``.
Every ``/api/`` route, reads included, answers 401 without the cookie or an
``Authorization: token T`` header, so another account on the machine cannot read or change the labels.
Requests whose ``Host`` is not the loopback address are refused (DNS rebinding); a POST from a page
of another origin is refused (403), its CORS preflight gets no permission, and a POST body must be
``application/json`` (415). Only the project's :class:`~tasks.errors.EspadaError` (bad input) becomes
a 4xx; anything else is a bug: 500, with the traceback in the log.
"""

from __future__ import annotations

import hmac
import json
import logging
import mimetypes
import traceback
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import JSONResponse, RedirectResponse, Response
from starlette.routing import Route
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from flows.studio.bodies import (
    MAX_BODY_BYTES,
    B,
    EmptyBody,
    KeyframeBody,
    KeyframeKey,
    LabelsBody,
    StudioRequestError,
    read_body,
)
from flows.studio.model import Studio
from tasks.errors import EspadaError

log = logging.getLogger(__name__)

STATIC = Path(__file__).parent / "static"
LOOPBACK = ("127.0.0.1", "localhost", "::1")
UNSAFE = ("POST", "PUT", "PATCH", "DELETE")


class Json(JSONResponse):
    def render(self, content: Any) -> bytes:
        return json.dumps(content, default=str).encode()


def _error(status: int, message: str, headers: dict[str, str] | None = None) -> Response:
    return Json({"error": message}, status_code=status, headers=headers)


def cookie_name(port: int) -> str:
    return f"espada-studio-{port}"


class Guard:
    """ASGI middleware: loopback ``Host``, the token, same-origin state changes, preflights, and the
    mapping of errors to statuses (``EspadaError`` → its ``status`` or 400; anything else → 500, logged)."""

    def __init__(self, app: ASGIApp, token: str | None) -> None:
        self.app = app
        self.token = token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        refusal = self._refusal(request)
        if refusal is not None:
            await refusal(scope, receive, send)
            return
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception as exc:  # Starlette re-raises what its 500 handler answered: logged there
            if not started:
                await server_error(request, exc)(scope, receive, send)

    def _origin_ok(self, request: Request) -> bool:
        origin = request.headers.get("origin")
        return origin is None or origin == f"http://{request.headers.get('host', '')}"

    def authorised(self, request: Request) -> bool:
        if self.token is None:
            return True
        sent = request.cookies.get(cookie_name(request.url.port or 80), "")
        scheme, _, value = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() in ("token", "bearer"):
            sent = sent or value.strip()
        return bool(sent) and hmac.compare_digest(sent.encode(), self.token.encode())

    def _refusal(self, request: Request) -> Response | None:
        host = (request.headers.get("host") or "").rsplit(":", 1)[0].strip("[]")
        if host not in LOOPBACK:
            return _error(403, "the studio answers only on 127.0.0.1")
        if request.method == "OPTIONS":
            # a preflight: a cross-origin page gets no permission; the studio's own page never sends one
            if not self._origin_ok(request) or request.headers.get("origin") is None:
                return _error(403, "cross-origin requests are refused")
            return Response(
                status_code=204,
                headers={
                    "Access-Control-Allow-Origin": request.headers["origin"],
                    "Access-Control-Allow-Methods": "GET, POST",
                    "Access-Control-Allow-Headers": "Content-Type",
                    "Access-Control-Max-Age": "600",
                    "Vary": "Origin",
                },
            )
        if request.method in UNSAFE and not self._origin_ok(request):
            return _error(403, f"a request from {request.headers.get('origin')} may not change the studio")
        if request.url.path.startswith("/api/") and not self.authorised(request):
            return _error(
                401,
                "not signed in: open the address the studio printed (it carries the access token) "
                "or send 'Authorization: token T'",
                {"WWW-Authenticate": "token"},
            )
        return None


def user_error(request: Request, exc: Exception) -> Response:
    """Bad input (an ``EspadaError``): its ``status`` (400 unless the error says otherwise), one line."""
    status = int(getattr(exc, "status", 400))
    log.info("%s %s: %d %s", request.method, request.url.path, status, exc)
    return _error(status, str(exc))


def server_error(request: Request, exc: Exception) -> Response:
    """Anything else is a bug: 500, and the traceback goes to the log."""
    log.error(
        "%s %s failed:\n%s",
        request.method,
        request.url.path,
        "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
    )
    return _error(500, f"internal error ({type(exc).__name__}: {exc}); the traceback is in the studio's log")


def _blocking(fn: Callable[..., Any], *args: Any) -> Awaitable[Any]:
    return run_in_threadpool(fn, *args)


async def _body(request: Request, model: type[B]) -> B:
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > MAX_BODY_BYTES:
        raise StudioRequestError(
            f"{request.method} {request.url.path}: the body is over {MAX_BODY_BYTES} bytes", 413
        )
    raw = b""
    async for chunk in request.stream():
        raw += chunk
        if len(raw) > MAX_BODY_BYTES:
            break
    where = f"{request.method} {request.url.path}"
    return read_body(model, raw, request.headers.get("content-type"), where)


def create_app(studio: Studio, token: str | None) -> ASGIApp:
    """The studio's ASGI app; ``token`` ``None`` turns the token check off (``--no-token``)."""

    async def page(request: Request) -> Response:
        given = request.query_params.get("token")
        if given is not None and token is not None:
            if not hmac.compare_digest(given.encode(), token.encode()):
                return _error(401, "wrong token: open the address the studio printed")
            response: Response = RedirectResponse("/", status_code=303)
            response.set_cookie(
                cookie_name(request.url.port or 80), token, httponly=True, samesite="strict", path="/"
            )
            return response
        return _static_file("index.html")

    async def static(request: Request) -> Response:
        return _static_file(request.path_params["name"])

    async def overview(request: Request) -> Response:
        return Response(await _blocking(studio.overview_json), media_type="application/json")

    async def episode(request: Request) -> Response:
        return Json(await _blocking(studio.episode, request.path_params["ep"]))

    async def frame(request: Request) -> Response:
        p = request.path_params
        jpg = await _blocking(studio.frame, p["ep"], p["cam"], p["i"])
        return Response(jpg, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=3600"})

    async def job(request: Request) -> Response:
        return Json(studio.job(request.path_params["job"]))

    async def suggest(request: Request) -> Response:
        video = request.query_params.get("video", "0") in ("1", "true")
        return Json(await _blocking(studio.suggest, video))

    async def keyframes(request: Request) -> Response:
        raw = request.query_params.get("episode")
        if raw is not None and not raw.isdigit():
            raise StudioRequestError(f"GET /api/keyframes: episode {raw[:40]!r} is not an episode index")
        return Json(await _blocking(studio.keyframes, int(raw) if raw is not None else None))

    async def save_labels(request: Request) -> Response:
        body = await _body(request, LabelsBody)
        return Json(await _blocking(studio.save_labels, request.path_params["ep"], body))

    async def propagate(request: Request) -> Response:
        await _body(request, EmptyBody)
        return Json(studio.job((await _blocking(studio.start_propagate)).id))

    async def coverage(request: Request) -> Response:
        await _body(request, EmptyBody)
        return Json(studio.job((await _blocking(studio.start_coverage)).id))

    async def save_keyframe(request: Request) -> Response:
        return Json(await _blocking(studio.save_keyframe, await _body(request, KeyframeBody)))

    async def delete_keyframe(request: Request) -> Response:
        return Json(await _blocking(studio.delete_keyframe, await _body(request, KeyframeKey)))

    async def not_found(request: Request) -> Response:
        return _error(404, f"no route {request.method} {request.url.path}")

    routes = [
        Route("/", page, methods=["GET"]),
        Route("/index.html", page, methods=["GET"]),
        Route("/static/{name:path}", static, methods=["GET"]),
        Route("/api/overview", overview, methods=["GET"]),
        Route("/api/episode/{ep:int}", episode, methods=["GET"]),
        Route("/api/frame/{ep:int}/{cam:int}/{i:int}.jpg", frame, methods=["GET"]),
        Route("/api/jobs/{job:int}", job, methods=["GET"]),
        Route("/api/suggest", suggest, methods=["GET"]),
        Route("/api/keyframes", keyframes, methods=["GET"]),
        Route("/api/labels/{ep:int}", save_labels, methods=["POST"]),
        Route("/api/propagate", propagate, methods=["POST"]),
        Route("/api/coverage", coverage, methods=["POST"]),
        Route("/api/keyframes", save_keyframe, methods=["POST"]),
        Route("/api/keyframes/delete", delete_keyframe, methods=["POST"]),
        Route("/{rest:path}", not_found, methods=["GET", "POST"]),
    ]
    app = Starlette(routes=routes, exception_handlers={EspadaError: user_error, Exception: server_error})
    return Guard(app, token)


def _static_file(name: str) -> Response:
    target = (STATIC / name).resolve()
    if STATIC.resolve() not in target.parents or not target.is_file():
        return _error(404, f"no static file {name}")
    ctype = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
    if ctype.startswith("text/") or ctype.endswith("javascript"):
        ctype += "; charset=utf-8"
    return Response(
        target.read_bytes(),
        media_type=ctype,
        headers={"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff"},
    )
