"""The dashboard's web server: Starlette on uvicorn, out of the control loop's way.

Live mode serves a run through its :class:`~ekstretch.dashboard.hub.LiveHub`; by default the
server runs in **its own process** (``mode="process"``: a fresh interpreter, at a lower CPU
priority, that inherits the listening socket and two pipes): it has its own interpreter
lock, so no request, however many, can hold up the run's threads. The hub sends it updates
over a pipe (at most a few per second) and it sends controls back, which the hub hands to
the engine. ``mode="thread"`` runs the same server in a thread of this process with its own
event loop (``ekstretch view``, tests); measured under a 200-client flood, a thread still
starves the loop (docs/dashboard.md), a process does not.

Every request is answered from a cached, already encoded snapshot
(:class:`~ekstretch.dashboard.live.LiveStore`); nothing a request does touches the run.

Endpoints (all JSON unless noted)::

    GET  /                      the page (static/index.html; app.js, style.css under /static/)
    GET  /api/info              mode, whether the token is needed (and the title, if allowed)
    live:
    GET  /api/state             scalars, the trace kept, events and molecules so far
    GET  /api/stream            Server-Sent Events: one full message, then one increment per
                                update of the hub; an "end" event when the run ends
    GET  /api/image.png         the newest ROI image (PNG); overlay in header X-Image-Meta
    POST /api/control           {"action": "pause"|"resume"|"stop"|"gain"|"voltage",
                                 "value": number}; 400 with {"error": …} when refused
    view:
    GET  /api/run               run.json (settings left out) and summary.json
    GET  /api/molecules         molecules.parquet rows
    GET  /api/molecule?id=N     that molecule's trajectory columns and row
    GET  /api/frame.png?id=N&k=K   frame K of its video (PNG), centroid in X-Image-Meta

Protection (docs/dashboard.md, "Security" and "The page never slows the loop"):

* a real listen backlog (:data:`BACKLOG`); per connection a deadline for a complete request
  (:data:`REQUEST_TIMEOUT_S`, against slow senders), an idle keep-alive timeout, a body read
  timeout and a write timeout (a client that stops reading is dropped); at most
  :data:`MAX_CONNECTIONS` connections and :data:`MAX_STREAMS` streams;
* requests are rate limited per client address (a token bucket, :data:`RATE_PER_S`,
  :data:`BURST`): a client over its rate is not answered with an error it could retry at
  once, its request is simply left waiting until its turn comes; when the queue of waiting
  requests would exceed :data:`MAX_WAIT_S` the request is parked and asks again after that
  long (a client that gives up meanwhile is noticed at once and costs nothing);
* bound to a loopback address by default; bound to any other address, every ``/api/`` read
  and every control needs the token printed at start (header ``X-Ekstretch-Token`` or query
  ``token=``; the page takes it from the URL fragment ``#token=…``). Always: POSTs must be
  ``application/json`` (no CORS is ever granted), an ``Origin`` must match the ``Host``, the
  ``Host`` must be this server's when bound to loopback (DNS rebinding), bodies ≤ 4 KiB,
  a strict Content-Security-Policy on every response.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import itertools
import json
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import h11
import uvicorn
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route
from starlette.types import Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

from ekstretch.dashboard.hub import ControlError, LiveHub
from ekstretch.dashboard.live import LiveStore, dumps
from ekstretch.dashboard.png import encode_png, render_frame

STATIC_FILES = {"index.html": "text/html; charset=utf-8",
                "app.js": "text/javascript; charset=utf-8",
                "style.css": "text/css; charset=utf-8"}
MAX_BODY = 4096
"""Largest control body accepted, bytes."""
MAX_STREAMS = 8
"""Server-Sent-Event streams open at once."""
MAX_CONNECTIONS = 256
"""Connections (and requests in progress) at once; beyond, uvicorn answers 503."""
BACKLOG = 512
"""Listen backlog (connections the kernel queues before they are accepted)."""
REQUEST_TIMEOUT_S = 5.0
"""A connection must deliver a complete request head within this long (after connecting, or
after its previous response)."""
KEEPALIVE_S = 5.0
"""An idle keep-alive connection is closed after this long."""
BODY_TIMEOUT_S = 5.0
"""A control body must arrive within this long."""
RATE_PER_S = 30.0
"""Requests per second per client address, sustained."""
BURST = 60.0
"""Requests a client address may send at once before the rate applies."""
MAX_WAIT_S = 2.0
"""Longest queue of rate-limited requests per client address, s; beyond, a connection is
parked (not read) for this long and asks again."""
STARTUP_S = 30.0
"""Longest wait for the server process to start serving."""
MAX_PENDING = 64 * 1024
"""Bytes a throttled connection may send ahead before it is dropped."""
SNDBUF = 256 * 1024
"""Kernel send buffer per connection, bytes (bounded, so a stalled reader is noticed)."""
CSP = ("default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; "
       "style-src 'self'; script-src 'self'; frame-ancestors 'none'")
SECURITY_HEADERS = [(b"cache-control", b"no-store"), (b"x-content-type-options", b"nosniff"),
                    (b"content-security-policy", CSP.encode())]

log = logging.getLogger(__name__)


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _static(name: str) -> bytes:
    return resources.files("ekstretch.dashboard").joinpath("static", name).read_bytes()


def _quiet_uvicorn() -> None:
    """uvicorn's loggers print nothing (the run's terminal is for the run)."""
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers[:] = [logging.NullHandler()]
        lg.propagate = False


# ====================================================================== rate limiting
class RateLimiter:
    """Token buckets per client address: ``rate_per_s`` sustained, ``burst`` at once.

    :meth:`reserve` takes a token and returns how long to wait for it (0: now), or None
    when the wait would exceed ``max_wait_s`` (nothing taken).
    """

    def __init__(self, rate_per_s: float = RATE_PER_S, burst: float = BURST,
                 max_wait_s: float = MAX_WAIT_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst, self.max_wait_s = rate_per_s, burst, max_wait_s
        self._clock = clock
        self._buckets: dict[str, list[float]] = {}  # key → [tokens, t_last]
        self.delayed = 0
        self.refused = 0

    def reserve(self, key: str) -> float | None:
        """A token for ``key``: seconds to wait for it, or None (over ``max_wait_s``)."""
        now = self._clock()
        b = self._buckets.get(key)
        if b is None:
            if len(self._buckets) > 4096:
                self._prune(now)
            b = self._buckets[key] = [self.burst, now]
        b[0] = min(self.burst, b[0] + (now - b[1]) * self.rate)
        b[1] = now
        wait = (1.0 - b[0]) / self.rate if b[0] < 1.0 else 0.0
        if wait > self.max_wait_s:
            self.refused += 1
            return None
        b[0] -= 1.0
        if wait > 0:
            self.delayed += 1
        return wait

    def refund(self, key: str) -> None:
        """Give back a token whose request never came (its connection closed while waiting)."""
        b = self._buckets.get(key)
        if b is not None:
            b[0] = min(self.burst, b[0] + 1.0)

    def _prune(self, now: float) -> None:
        full = [k for k, (tok, t) in self._buckets.items()
                if tok + (now - t) * self.rate >= self.burst]
        for k in full:
            del self._buckets[k]


class _GuardedH11(H11Protocol):
    """uvicorn's HTTP/1.1 protocol with a request-head deadline and per-client throttling
    (a throttled connection's request is not parsed until its token is due)."""

    limiter: RateLimiter
    request_timeout_s: float = REQUEST_TIMEOUT_S
    stats: dict[str, int]

    def connection_made(self, transport: Any) -> None:  # noqa: D102
        super().connection_made(transport)
        self._throttled = False
        self._token = False
        self._deadline: asyncio.TimerHandle | None = None
        self._wake: asyncio.TimerHandle | None = None
        self._key = self.client[0] if self.client else "?"
        sock = transport.get_extra_info("socket")
        if sock is not None:  # a client that stops reading fills this and the write times out
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF)
        self._arm()

    def _arm(self) -> None:
        self._disarm()
        self._deadline = self.loop.call_later(self.request_timeout_s, self._too_slow)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _idle(self) -> bool:
        return (self.cycle is None or self.cycle.response_complete) \
            and self.conn.their_state is h11.IDLE

    def _too_slow(self) -> None:
        self._deadline = None
        if self._idle() and not self._throttled and not self.transport.is_closing():
            self.stats["timed_out"] = self.stats.get("timed_out", 0) + 1
            self.transport.abort()

    def timeout_keep_alive_handler(self) -> None:  # noqa: D102
        super().timeout_keep_alive_handler()
        if self.transport.get_write_buffer_size() > 0:  # it never read its last response
            self.transport.abort()

    def handle_events(self) -> None:  # noqa: D102
        if self._throttled:
            return
        if not self._token and self._idle() and self.conn.trailing_data[0]:
            wait = self.limiter.reserve(self._key)
            if wait is None:  # the queue is full: park it unread, ask again later
                self._throttle(self.limiter.max_wait_s)
                return
            self._token = True
            if wait > 0:
                self._throttle(wait)
                return
        super().handle_events()
        if self.cycle is not None and not self.cycle.response_complete:
            self._token = False  # consumed by this request
            self._disarm()
            self.cycle.scope["ekstretch.abort"] = self.transport.abort  # type: ignore[typeddict-unknown-key]

    def _throttle(self, wait_s: float) -> None:
        """Leave this connection's request unanswered for ``wait_s`` (its client waits,
        spending nothing). It is still read, so a client that gives up is noticed at once."""
        self._throttled = True
        self._disarm()
        self._wake = self.loop.call_later(wait_s, self._unthrottle)

    def _unthrottle(self) -> None:
        self._wake = None
        self._throttled = False
        if self.transport.is_closing():
            return
        self._arm()
        self.handle_events()

    def data_received(self, data: bytes) -> None:  # noqa: D102
        super().data_received(data)  # (buffered only, while throttled: see handle_events)
        if self._throttled and len(self.conn.trailing_data[0]) > MAX_PENDING:
            self.transport.abort()  # piling up requests while it waits: not a browser

    def on_response_complete(self) -> None:  # noqa: D102
        if not self.transport.is_closing():
            self._arm()
        super().on_response_complete()

    def connection_lost(self, exc: Exception | None) -> None:  # noqa: D102
        self._disarm()
        if self._wake is not None:
            self._wake.cancel()
            self._wake = None
        if self._token:
            self.limiter.refund(self._key)
            self._token = False
        super().connection_lost(exc)


# ====================================================================== the app
class _Context:
    """What the app serves and how it checks requests (lives on the server's loop)."""

    def __init__(self, *, mode: str, title: str, host: str, port: int, token: str,
                 token_required: bool, store: LiveStore | None, viewer: Any,
                 control: Callable[[str, Any], Awaitable[dict[str, Any]]] | None,
                 write_timeout_s: float, request_timeout_s: float = REQUEST_TIMEOUT_S) -> None:
        self.mode, self.title, self.host, self.port = mode, title, host, port
        self.request_timeout_s = request_timeout_s
        self.token, self.token_required = token, token_required
        self.store, self.viewer, self.control = store, viewer, control
        self.write_timeout_s = write_timeout_s
        self.stats: dict[str, int] = {"streams_open": 0, "streams_dropped": 0, "requests": 0,
                                      "timed_out": 0}
        self.closing = asyncio.Event()

    def allowed_hosts(self) -> set[str] | None:
        """Host header values accepted (None: any, when bound to a non-loopback address)."""
        if not is_loopback(self.host):
            return None
        p = self.port
        return {f"127.0.0.1:{p}", f"localhost:{p}", f"[::1]:{p}", f"{self.host}:{p}",
                f"[{self.host}]:{p}"}

    def authorized(self, request: Request) -> bool:
        """Whether the request carries the token (or none is needed)."""
        if not self.token_required:
            return True
        given = request.headers.get("x-ekstretch-token") \
            or request.query_params.get("token", "")
        return hmac.compare_digest(given.encode(), self.token.encode())


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status)


def _json(body: bytes | str, status: int = 200) -> Response:
    return Response(body, status, media_type="application/json")


class _Guard:
    """Pure ASGI wrapper: security headers, the Host check, the token for /api/ reads, and a
    write timeout on every send (a client that stops reading is dropped)."""

    def __init__(self, app: Any, ctx: _Context) -> None:
        self.app, self.ctx = app, ctx

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            if scope["type"] == "lifespan":
                await self.app(scope, receive, send)
            return
        ctx = self.ctx
        ctx.stats["requests"] += 1
        timeout = ctx.write_timeout_s

        async def guarded_send(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = list(message.get("headers", [])) + SECURITY_HEADERS
            try:
                await asyncio.wait_for(send(message), timeout)
            except TimeoutError:  # it stopped reading: drop it, buffered data and all
                abort = scope.get("ekstretch.abort")
                if abort is not None:
                    abort()
                raise

        headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
        allowed = ctx.allowed_hosts()
        host = headers.get("host", "")
        if allowed is not None and host not in allowed:
            await _error(403, f"unexpected Host header {host!r}")(scope, receive, guarded_send)
            return
        path = scope["path"]
        if ctx.token_required and path.startswith("/api/") and path != "/api/info" \
                and scope["method"] != "POST":
            given = headers.get("x-ekstretch-token") or \
                parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [""])[0]
            if not hmac.compare_digest(given.encode(), ctx.token.encode()):
                await _error(401, "reads need the token printed at start (X-Ekstretch-Token)")(
                    scope, receive, guarded_send)
                return
        await self.app(scope, receive, guarded_send)


def _routes(ctx: _Context) -> list[Route]:
    async def page(request: Request) -> Response:
        return Response(_static("index.html"), media_type=STATIC_FILES["index.html"])

    async def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in STATIC_FILES:
            return _error(404, "not found")
        return Response(_static(name), media_type=STATIC_FILES[name])

    async def info(request: Request) -> Response:
        out: dict[str, Any] = {"mode": ctx.mode, "token_required": ctx.token_required}
        if ctx.authorized(request):
            out["title"] = ctx.store.scalars.get("title", ctx.title) if ctx.store else ctx.title
        return JSONResponse(out)

    async def state(request: Request) -> Response:
        if ctx.store is None:
            return _error(404, "not found")
        return _json(ctx.store.state_bytes)

    async def image(request: Request) -> Response:
        if ctx.store is None:
            return _error(404, "not found")
        got = ctx.store.png()
        if got is None:
            return _error(404, "no image yet")
        png, meta = got
        return Response(png, media_type="image/png",
                        headers={"X-Image-Meta": meta.decode()})

    async def control(request: Request) -> Response:
        origin = request.headers.get("origin")
        if origin is not None and origin != f"http://{request.headers.get('host', '')}":
            return _error(403, f"cross-origin request from {origin!r} refused")
        if ctx.token_required and not ctx.authorized(request):
            return _error(401, "controls need the token printed at start (X-Ekstretch-Token)")
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            return _error(415, "send application/json")
        try:
            length = int(request.headers.get("content-length", ""))
        except ValueError:
            return _error(411, "Content-Length required")
        if not 0 < length <= MAX_BODY:
            return _error(413, f"body must be 1…{MAX_BODY} bytes")
        try:
            raw = await asyncio.wait_for(_read_body(request, length), BODY_TIMEOUT_S)
        except TimeoutError:
            return _error(408, "the body did not arrive in time")
        except ValueError as exc:
            return _error(413, str(exc))
        try:
            body = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError):
            return _error(400, "body is not valid JSON")
        if not isinstance(body, dict) or set(body) - {"action", "value"} \
                or not isinstance(body.get("action"), str):
            return _error(400, 'expected {"action": "...", "value": number}')
        if ctx.control is None:
            return _error(409, "this is a recorded dataset: nothing to control")
        try:
            return JSONResponse(await ctx.control(body["action"], body.get("value")))
        except ControlError as exc:
            return _error(exc.status, str(exc))

    async def stream(request: Request) -> Response:
        return _StreamResponse(ctx)

    routes = [Route("/", page), Route("/index.html", page), Route("/static/{name}", static),
              Route("/api/info", info), Route("/api/control", control, methods=["POST"])]
    if ctx.store is not None:
        routes += [Route("/api/state", state), Route("/api/stream", stream),
                   Route("/api/image.png", image)]
    if ctx.viewer is not None:
        routes += _view_routes(ctx.viewer)
    return routes


async def _read_body(request: Request, length: int) -> bytes:
    data = bytearray()
    async for chunk in request.stream():
        data += chunk
        if len(data) > length or len(data) > MAX_BODY:
            raise ValueError(f"body must be 1…{MAX_BODY} bytes")
    return bytes(data)


class _StreamResponse(Response):
    """Server-Sent Events of a live store: the whole history, then one increment per update,
    an "end" event when the run has ended. Each send has the guard's write timeout."""

    def __init__(self, ctx: _Context) -> None:
        super().__init__(None)
        self.ctx = ctx

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        ctx, store = self.ctx, self.ctx.store
        assert store is not None
        if ctx.stats["streams_open"] >= MAX_STREAMS:
            await _error(503, "too many open streams")(scope, receive, send)
            return
        ctx.stats["streams_open"] += 1
        disconnected = asyncio.Event()

        async def watch() -> None:
            while (await receive())["type"] != "http.disconnect":
                pass
            disconnected.set()

        watcher = asyncio.ensure_future(watch())
        try:
            await send({"type": "http.response.start", "status": 200, "headers": [
                (b"content-type", b"text/event-stream"), (b"connection", b"close")]})
            cursor = (0, 0, 0)
            while not disconnected.is_set():
                body, cursor = store.message(*cursor)
                done = store.finished or ctx.closing.is_set()
                kind = b"end" if done else b"state"
                await send({"type": "http.response.body", "more_body": not done,
                            "body": b"event: " + kind + b"\ndata: " + body + b"\n\n"})
                if done:
                    return
                await store.wait_change(1.0)
            ctx.stats["streams_dropped"] += 1  # vanished
        except (TimeoutError, OSError, RuntimeError):  # stopped reading, or gone
            ctx.stats["streams_dropped"] += 1
            raise
        finally:
            watcher.cancel()
            ctx.stats["streams_open"] -= 1


def _view_routes(viewer: Any) -> list[Route]:
    from ekstretch.dashboard.viewer import ViewerError

    def guarded(fn: Callable[[Request], Response]) -> Callable[[Request], Awaitable[Response]]:
        async def endpoint(request: Request) -> Response:
            try:
                return await run_in_threadpool(fn, request)
            except ViewerError as exc:
                return _error(exc.status, str(exc))
        return endpoint

    def run(request: Request) -> Response:
        return _json(dumps(viewer.run_info()))

    def molecules(request: Request) -> Response:
        return _json(dumps({"molecules": viewer.molecules()}))

    def molecule(request: Request) -> Response:
        return _json(dumps(viewer.molecule(_int_param(request, "id"))))

    def frame(request: Request) -> Response:
        img, meta = viewer.frame(_int_param(request, "id"), _int_param(request, "k"))
        return Response(encode_png(render_frame(img)), media_type="image/png",
                        headers={"X-Image-Meta": dumps(meta)})

    return [Route("/api/run", guarded(run)), Route("/api/molecules", guarded(molecules)),
            Route("/api/molecule", guarded(molecule)), Route("/api/frame.png", guarded(frame))]


def _int_param(request: Request, name: str) -> int:
    from ekstretch.dashboard.viewer import ViewerError

    try:
        return int(request.query_params[name])
    except (KeyError, ValueError):
        raise ViewerError(f"query parameter {name} must be an integer", 400) from None


class _Server(uvicorn.Server):
    """uvicorn without its signal handlers (the run owns the signals)."""

    @contextlib.contextmanager
    def capture_signals(self) -> Any:  # noqa: D102
        yield


def _uvicorn(ctx: _Context, sock: socket.socket, limiter: RateLimiter) -> _Server:
    protocol = type("GuardedH11", (_GuardedH11,), {"limiter": limiter, "stats": ctx.stats,
                                                   "request_timeout_s": ctx.request_timeout_s})
    app = _Guard(Starlette(routes=_routes(ctx)), ctx)
    config = uvicorn.Config(app, http=protocol, lifespan="off", log_config=None,
                            access_log=False, log_level="warning", backlog=BACKLOG,
                            timeout_keep_alive=int(KEEPALIVE_S), limit_concurrency=MAX_CONNECTIONS,
                            timeout_graceful_shutdown=1, ws="none", interface="asgi3")
    return _Server(config)


async def _serve(ctx: _Context, sock: socket.socket, limiter: RateLimiter,
                 started: Callable[[asyncio.AbstractEventLoop, _Server], None],
                 linger: Callable[[], Awaitable[None]]) -> None:
    _quiet_uvicorn()
    server = _uvicorn(ctx, sock, limiter)
    started(asyncio.get_running_loop(), server)
    serving = asyncio.ensure_future(server.serve(sockets=[sock]))
    while not server.should_exit and not serving.done():
        await asyncio.sleep(0.05)
    await linger()
    server.should_exit = True
    await serving


async def _linger_streams(ctx: _Context, linger_s: float) -> None:
    """Closing: open streams get their last message (up to ``linger_s``)."""
    ctx.closing.set()
    if ctx.store is not None:
        ctx.store.apply({})  # wakes the streams
    deadline = time.monotonic() + linger_s
    while ctx.stats["streams_open"] > 0 and time.monotonic() < deadline:
        await asyncio.sleep(0.02)


# ====================================================================== the child process
def _child_main(sock: socket.socket, updates: Any, controls: Any, options: dict[str, Any]) \
        -> None:
    """The server process: serve until the updates pipe closes (the run's process ended or
    closed the dashboard)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the run's; the pipe ends us
    with contextlib.suppress(OSError):
        os.nice(options.get("nice", 10))
    pending: dict[int, asyncio.Future] = {}
    ids = itertools.count(1)
    box: dict[str, Any] = {}

    async def control(action: str, value: Any) -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        rid = next(ids)
        fut = loop.create_future()
        pending[rid] = fut
        controls.send(("control", rid, action, value))
        try:
            ok, payload, status = await asyncio.wait_for(fut, 10.0)
        except TimeoutError:
            raise ControlError("the run did not answer", 503) from None
        finally:
            pending.pop(rid, None)
        if not ok:
            raise ControlError(payload, status)
        return payload

    async def main() -> None:
        store = LiveStore(options["title"])
        ctx = _Context(mode="live", title=options["title"], host=options["host"],
                       port=options["port"], token=options["token"],
                       token_required=options["token_required"], store=store, viewer=None,
                       control=control, write_timeout_s=options["write_timeout_s"],
                       request_timeout_s=options["request_timeout_s"])
        limiter = RateLimiter(*options["rate"])
        loop = asyncio.get_running_loop()
        ended = asyncio.Event()

        def read_updates() -> None:
            try:
                while True:
                    msg = updates.recv()
                    loop.call_soon_threadsafe(store.apply, msg)
            except (EOFError, OSError):
                pass
            loop.call_soon_threadsafe(ended.set)

        def read_controls() -> None:
            try:
                while True:
                    msg = controls.recv()
                    if msg[0] == "reply":
                        loop.call_soon_threadsafe(_resolve, msg[1], msg[2:])
                    elif msg[0] == "stats":
                        loop.call_soon_threadsafe(_send_stats, msg[1])
            except (EOFError, OSError):
                loop.call_soon_threadsafe(ended.set)

        def _resolve(rid: int, payload: tuple) -> None:
            fut = pending.get(rid)
            if fut is not None and not fut.done():
                fut.set_result(payload)

        def _send_stats(rid: int) -> None:
            with contextlib.suppress(OSError):
                controls.send(("stats", rid, {**ctx.stats, "delayed": limiter.delayed,
                                              "refused": limiter.refused,
                                              "updates": store.updates}))

        threading.Thread(target=read_updates, daemon=True).start()
        threading.Thread(target=read_controls, daemon=True).start()

        def started(loop: asyncio.AbstractEventLoop, server: _Server) -> None:
            async def stop_on_end() -> None:
                await ended.wait()
                server.should_exit = True
            box["stopper"] = asyncio.ensure_future(stop_on_end())
            with contextlib.suppress(OSError):
                controls.send(("ready",))

        await _serve(ctx, sock, limiter, started,
                     lambda: _linger_streams(ctx, options["linger_s"]))

    asyncio.run(main())


def child_entry() -> None:
    """Entry point of the server process (``DashboardServer(mode="process")`` starts it with
    the listening socket and the two pipes as inherited file descriptors)."""
    from multiprocessing.connection import Connection

    sock_fd, up_fd, ctl_fd = json.loads(sys.argv[1])
    controls = Connection(ctl_fd)
    options = controls.recv()  # over the pipe, not argv: the token is no one else's to read
    sock = socket.socket(fileno=sock_fd)
    _child_main(sock, Connection(up_fd, writable=False), controls, options)


# ====================================================================== the front
class DashboardServer:
    """Serve a live hub or a dataset viewer on ``host:port`` (port 0: a free one).

    Args:
        hub: the live run's hub (live mode), or None.
        viewer: a dataset viewer (view mode), or None.
        host, port: where to listen (the socket is bound here, so errors are immediate).
        mode: ``"process"`` (live default: the server in its own process) or ``"thread"``
            (view default).
        write_timeout_s: a client that accepts no data for this long is dropped.
        token: the access token (default: a fresh random one).
        require_token: whether ``/api/`` reads and controls need it (default: off loopback).
        rate: (requests/s, burst, longest wait s) per client address.
        request_timeout_s: a connection must deliver a complete request head this soon.
        nice: CPU priority decrease of the server process (``mode="process"``).
    """

    def __init__(self, hub: LiveHub | None = None, viewer: Any = None, host: str = "127.0.0.1",
                 port: int = 0, mode: str | None = None, write_timeout_s: float = 5.0,
                 token: str | None = None, require_token: bool | None = None,
                 rate: tuple[float, float, float] = (RATE_PER_S, BURST, MAX_WAIT_S),
                 request_timeout_s: float = REQUEST_TIMEOUT_S, nice: int = 10) -> None:
        if (hub is None) == (viewer is None):
            raise ValueError("give exactly one of hub (live) or viewer (view)")
        mode = mode or ("process" if hub is not None else "thread")
        if mode not in ("process", "thread") or (viewer is not None and mode != "thread"):
            raise ValueError(f"mode must be 'process' (live only) or 'thread', got {mode!r}")
        self.hub, self.viewer, self.host, self.mode = hub, viewer, host, mode
        self.write_timeout_s = write_timeout_s
        self.token = token or secrets.token_urlsafe(16)
        self.token_required = (not is_loopback(host)) if require_token is None \
            else bool(require_token)
        self.rate, self.nice, self.request_timeout_s = rate, nice, request_timeout_s
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((host, port))
            sock.listen(BACKLOG)
        except OSError as exc:
            sock.close()
            raise OSError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self._sock = sock
        self.port = int(sock.getsockname()[1])
        self._thread: threading.Thread | None = None
        self._proc: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._uv: _Server | None = None
        self._ctx: _Context | None = None
        self._ready = threading.Event()
        self._send_lock = threading.Lock()  # the updates pipe
        self._ctl_lock = threading.Lock()  # the controls pipe
        self._updates: Any = None
        self._controls: Any = None
        self._bridge: threading.Thread | None = None
        self._stats_waiters: dict[int, tuple[threading.Event, dict]] = {}
        self._ids = itertools.count(1)
        self._closed = False
        self.linger_s = 1.0

    @property
    def url(self) -> str:
        """The page's address (with the token in the fragment when it is needed)."""
        h = f"[{self.host}]" if ":" in self.host else self.host
        base = f"http://{h}:{self.port}/"
        return base + (f"#token={self.token}" if self.token_required else "")

    @property
    def title(self) -> str:
        """The page title."""
        return self.hub.title if self.hub is not None else self.viewer.title

    def _options(self) -> dict[str, Any]:
        return {"title": self.title, "host": self.host, "port": self.port, "token": self.token,
                "token_required": self.token_required, "write_timeout_s": self.write_timeout_s,
                "rate": self.rate, "nice": self.nice, "linger_s": self.linger_s,
                "request_timeout_s": self.request_timeout_s}

    # ------------------------------------------------------------------ start
    def start(self) -> DashboardServer:
        """Serve in the background (a process or a daemon thread); returns self."""
        if self.mode == "process":
            self._start_process()
        else:
            self._start_thread()
        return self

    def _start_thread(self) -> None:
        hub = self.hub

        async def control(action: str, value: Any) -> dict[str, Any]:
            assert hub is not None
            return await run_in_threadpool(hub.control, action, value)

        def run() -> None:
            async def main() -> None:
                store = LiveStore(self.title) if hub is not None else None
                ctx = _Context(mode="live" if hub is not None else "view", title=self.title,
                               host=self.host, port=self.port, token=self.token,
                               token_required=self.token_required, store=store,
                               viewer=self.viewer, control=control if hub else None,
                               write_timeout_s=self.write_timeout_s,
                               request_timeout_s=self.request_timeout_s)
                self._ctx = ctx
                limiter = RateLimiter(*self.rate)
                self._limiter = limiter

                def started(loop: asyncio.AbstractEventLoop, server: _Server) -> None:
                    self._loop, self._uv = loop, server
                    if hub is not None and store is not None:
                        hub.set_publisher(lambda u: loop.call_soon_threadsafe(store.apply, u))
                    self._ready.set()

                await _serve(ctx, self._sock, limiter, started,
                             lambda: _linger_streams(ctx, self.linger_s))

            try:
                asyncio.run(main())
            finally:
                self._ready.set()

        self._thread = threading.Thread(target=run, name="ekstretch-dashboard", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)

    def _start_process(self) -> None:
        from multiprocessing.connection import Connection

        up_r, up_w = os.pipe()
        ctl_parent, ctl_child = socket.socketpair()
        fds = (self._sock.fileno(), up_r, ctl_child.fileno())
        pkg_root = str(Path(__file__).resolve().parents[2])  # the folder holding ekstretch/
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [pkg_root, *filter(None, [os.environ.get("PYTHONPATH")])])}
        code = "from ekstretch.dashboard.server import child_entry; child_entry()"
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", code, json.dumps(fds)],
                pass_fds=fds, env=env, stdin=subprocess.DEVNULL)
        finally:
            os.close(up_r)
            ctl_child.close()
        self._updates = Connection(up_w, readable=False)
        self._controls = Connection(ctl_parent.detach())
        # wait until it serves: a server that cannot start is an error now, not a dead URL
        deadline = time.monotonic() + STARTUP_S
        ready = False
        try:
            self._controls.send(self._options())
        except OSError:  # it is gone already
            deadline = 0.0
        while not ready and time.monotonic() < deadline and self._proc.poll() is None:
            try:
                ready = self._controls.poll(0.1) and self._controls.recv() == ("ready",)
            except (EOFError, OSError):
                break
        if not ready:
            self._closed = True
            self._updates.close()
            self._controls.close()
            if self._proc.poll() is None:
                self._proc.kill()
            self._proc.wait()
            self._sock.close()
            raise OSError(f"the dashboard's server process did not start within {STARTUP_S:g} s "
                          f"(exit code {self._proc.returncode})")
        hub = self.hub
        assert hub is not None
        up_send = self._updates

        def publish(update: dict[str, Any]) -> None:
            with self._send_lock:
                up_send.send(update)

        hub.set_publisher(publish)
        self._bridge = threading.Thread(target=self._bridge_loop, name="ekstretch-dashboard-ctl",
                                        daemon=True)
        self._bridge.start()

    def _bridge_loop(self) -> None:
        """Controls from the server process → the hub → the engine; replies back."""
        conn, hub = self._controls, self.hub
        assert hub is not None
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return
            if msg[0] == "control":
                _, rid, action, value = msg
                try:
                    reply: tuple = ("reply", rid, True, hub.control(action, value), 200)
                except ControlError as exc:
                    reply = ("reply", rid, False, str(exc), exc.status)
                except Exception as exc:  # noqa: BLE001 - the page gets the message
                    reply = ("reply", rid, False, f"{type(exc).__name__}: {exc}", 500)
                with self._ctl_lock, contextlib.suppress(OSError):
                    conn.send(reply)
            elif msg[0] == "stats":
                waiter = self._stats_waiters.get(msg[1])
                if waiter is not None:
                    waiter[1].update(msg[2])
                    waiter[0].set()

    # ------------------------------------------------------------------ stats, close
    def stats(self, timeout_s: float = 5.0) -> dict[str, int]:
        """The server's counters: requests, streams_open, streams_dropped, timed_out (idle or
        too slow connections closed), delayed and refused (rate limit), updates."""
        if self.mode == "thread":
            ctx = self._ctx
            base = dict(ctx.stats) if ctx is not None else {}
            lim = getattr(self, "_limiter", None)
            if lim is not None:
                base.update(delayed=lim.delayed, refused=lim.refused)
            if ctx is not None and ctx.store is not None:
                base["updates"] = ctx.store.updates
            return base
        rid = next(self._ids)
        ev, out = threading.Event(), dict[str, Any]()
        self._stats_waiters[rid] = (ev, out)
        try:
            with self._ctl_lock:
                self._controls.send(("stats", rid))
            ev.wait(timeout_s)
        finally:
            self._stats_waiters.pop(rid, None)
        return out

    def close(self, linger_s: float = 0.0) -> None:
        """Stop serving: open streams get their last message (waiting up to ``linger_s``),
        then the server stops and the socket closes."""
        if self._closed:
            return
        self._closed = True
        if self.mode == "process":
            if self.hub is not None:
                self.hub.set_publisher(None)
            with self._send_lock:
                self._updates.close()  # the server process sees the end of the pipe
            try:
                self._proc.wait(linger_s + 3.0)
            except subprocess.TimeoutExpired:
                self._proc.terminate()
                try:
                    self._proc.wait(2.0)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait()
            self._controls.close()
        else:
            self.linger_s = linger_s
            if self.hub is not None:
                self.hub.set_publisher(None)
            if self._loop is not None and self._uv is not None:
                uv = self._uv
                self._loop.call_soon_threadsafe(setattr, uv, "should_exit", True)
            if self._thread is not None:
                self._thread.join(linger_s + 5.0)
        self._sock.close()

    def __enter__(self) -> DashboardServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()
