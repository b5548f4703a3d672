"""The dashboard's HTTP server (stdlib ``http.server``, one thread per connection).

Live mode serves a :class:`~ekstretch.dashboard.hub.LiveHub`; view mode a
:class:`~ekstretch.dashboard.viewer.DatasetViewer`. Both share the same static page.

Endpoints (all JSON unless noted)::

    GET  /                      the page (static/index.html; app.js, style.css under /static/)
    GET  /api/info              mode, title, whether controls need a token
    live:
    GET  /api/state             scalars, the whole trace ring, events and molecules so far
    GET  /api/stream            Server-Sent Events: one full message, then increments
                                every ``stream_period_s``; an "end" event when the run ends
    GET  /api/image.png         the newest ROI image (PNG); overlay in header X-Image-Meta
    POST /api/control           {"action": "pause"|"resume"|"stop"|"gain"|"voltage",
                                 "value": number}; 400 with {"error": …} when refused
    view:
    GET  /api/run               run.json (settings left out) and summary.json
    GET  /api/molecules         molecules.parquet rows
    GET  /api/molecule?id=N     that molecule's trajectory columns and row
    GET  /api/frame.png?id=N&k=K   frame K of its video (PNG), centroid in X-Image-Meta

Security: bound to a loopback address by default. Bound to any other address, every control
(POST) needs the token printed at start (header ``X-Ekstretch-Token``; the page takes it from
the URL fragment ``#token=…``); reads stay open. Always: POSTs must be ``application/json``
(a cross-site form cannot send that without a CORS preflight, which this server never
grants), an ``Origin`` header must match the ``Host``, the ``Host`` must be one this server
answers to when it is bound to loopback (against DNS rebinding), bodies are capped at 4 KiB
and every value is validated by the hub.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import math
import secrets
import socket
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from ekstretch.dashboard.hub import ControlError, LiveHub
from ekstretch.dashboard.png import encode_png, render_frame

STATIC_FILES = {"index.html": "text/html; charset=utf-8",
                "app.js": "text/javascript; charset=utf-8",
                "style.css": "text/css; charset=utf-8"}
MAX_BODY = 4096
MAX_STREAMS = 8
STREAM_SNDBUF = 64 * 1024
CSP = ("default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; "
       "style-src 'self'; script-src 'self'; frame-ancestors 'none'")


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _json_bytes(data: Any) -> bytes:
    return json.dumps(data, allow_nan=False, default=_jsonable).encode()


def _jsonable(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            v = o.item()
            return None if isinstance(v, float) and not math.isfinite(v) else v
    except ImportError:  # pragma: no cover
        pass
    return str(o)


def _static(name: str) -> bytes:
    return resources.files("ekstretch.dashboard").joinpath("static", name).read_bytes()


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    dashboard: DashboardServer


class _Server6(_Server):
    address_family = socket.AF_INET6


class DashboardServer:
    """Serve a live hub or a dataset viewer on ``host:port`` (port 0: a free one).

    Args:
        hub: the live run's hub (live mode), or None.
        viewer: a dataset viewer (view mode), or None.
        host, port: where to listen.
        stream_period_s: interval between stream messages (5 Hz by default).
        write_timeout_s: a stream client that accepts no data for this long is dropped.
        token: the control token (default: a fresh random one).
        require_token: whether controls need the token (default: only off loopback).
    """

    def __init__(self, hub: LiveHub | None = None, viewer: Any = None, host: str = "127.0.0.1",
                 port: int = 0, stream_period_s: float = 0.2, write_timeout_s: float = 5.0,
                 token: str | None = None, require_token: bool | None = None) -> None:
        if (hub is None) == (viewer is None):
            raise ValueError("give exactly one of hub (live) or viewer (view)")
        self.hub = hub
        self.viewer = viewer
        self.host = host
        self.stream_period_s = stream_period_s
        self.write_timeout_s = write_timeout_s
        self.token = token or secrets.token_urlsafe(16)
        self.token_required = (not is_loopback(host)) if require_token is None \
            else bool(require_token)
        self.streams_open = 0
        self.streams_dropped = 0
        self._stats_lock = threading.Lock()
        self._closing = threading.Event()
        self._png_lock = threading.Lock()
        self._png: tuple[Any, bytes] | None = None
        cls = _Server6 if ":" in host else _Server
        try:
            self._httpd = cls((host, port), _Handler)
        except OSError as exc:
            raise OSError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self._httpd.dashboard = self
        self.port = int(self._httpd.server_address[1])
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """The page's address (with the token in the fragment when controls need it)."""
        h = f"[{self.host}]" if ":" in self.host else self.host
        base = f"http://{h}:{self.port}/"
        return base + (f"#token={self.token}" if self.token_required else "")

    def allowed_hosts(self) -> set[str] | None:
        """Host header values accepted (None: any, when bound to a non-loopback address)."""
        if not is_loopback(self.host):
            return None
        p = self.port
        return {f"127.0.0.1:{p}", f"localhost:{p}", f"[::1]:{p}", f"{self.host}:{p}",
                f"[{self.host}]:{p}"}

    def png_of(self, snap: Any) -> bytes:
        """The PNG of an image snapshot, encoded once (the newest one is cached)."""
        with self._png_lock:
            if self._png is not None and self._png[0] is snap:
                return self._png[1]
        png = encode_png(render_frame(snap.image, snap.bbox_px, snap.threshold))
        with self._png_lock:
            self._png = (snap, png)
        return png

    def start(self) -> DashboardServer:
        """Serve in a background (daemon) thread."""
        self._thread = threading.Thread(target=self._httpd.serve_forever,
                                        kwargs={"poll_interval": 0.1},
                                        name="ekstretch-dashboard", daemon=True)
        self._thread.start()
        return self

    def close(self, linger_s: float = 0.0) -> None:
        """Stop serving: open streams get their final message (waiting up to ``linger_s`` for
        them to finish), then the listening socket closes."""
        self._closing.set()
        deadline = time.monotonic() + linger_s
        while self.streams_open > 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self) -> DashboardServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"
    server_version = "ekstretch-dashboard"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - stdlib name
        """Quiet: the run's terminal is for the run."""

    @property
    def dash(self) -> DashboardServer:
        return self.server.dashboard

    # ------------------------------------------------------------------ responses
    def _headers(self, status: int, ctype: str, length: int | None,
                 extra: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        if length is not None:
            self.send_header("Content-Length", str(length))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Content-Security-Policy", CSP)
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()

    def _send(self, status: int, body: bytes, ctype: str,
              extra: dict[str, str] | None = None) -> None:
        self._headers(status, ctype, len(body), extra)
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, data: Any, status: int = 200) -> None:
        self._send(status, _json_bytes(data), "application/json")

    def _error(self, status: int, message: str) -> None:
        self._json({"error": message}, status)

    def _host_ok(self) -> bool:
        allowed = self.dash.allowed_hosts()
        if allowed is None:
            return True
        host = self.headers.get("Host", "")
        if host in allowed:
            return True
        self._error(HTTPStatus.FORBIDDEN, f"unexpected Host header {host!r}")
        return False

    # ------------------------------------------------------------------ GET
    def do_GET(self) -> None:  # noqa: N802 - stdlib name
        try:
            self._get()
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            self.close_connection = True

    def _get(self) -> None:
        if not self._host_ok():
            return
        parts = urlsplit(self.path)
        path, q = parts.path, parse_qs(parts.query)
        d = self.dash
        if path in ("/", "/index.html"):
            self._send(200, _static("index.html"), STATIC_FILES["index.html"])
        elif path.startswith("/static/"):
            name = path[len("/static/"):]
            if name not in STATIC_FILES:
                self._error(404, "not found")
            else:
                self._send(200, _static(name), STATIC_FILES[name])
        elif path == "/api/info":
            self._json({"mode": "live" if d.hub else "view",
                        "title": d.hub.title if d.hub else d.viewer.title,
                        "token_required": d.token_required})
        elif d.hub is not None:
            self._get_live(path, q, d.hub)
        else:
            self._get_view(path, q, d.viewer)

    def _get_live(self, path: str, q: dict[str, list[str]], hub: LiveHub) -> None:
        if path == "/api/state":
            _, trace = hub.trace_since(0)
            self._json({**hub.snapshot(), "trace": trace, "events": hub.events_since(0),
                        "molecule_rows": hub.molecules_since(0)})
        elif path == "/api/stream":
            self._stream(hub)
        elif path == "/api/image.png":
            snap = hub.image()
            if snap is None:
                self._error(404, "no image yet")
                return
            png = self.dash.png_of(snap)
            meta = {"seq": snap.seq, "frame": snap.frame, "t_s": snap.t_s, "roi": snap.roi,
                    "width": int(snap.image.shape[1]), "height": int(snap.image.shape[0]),
                    "centroid_px": snap.centroid_px, "bbox_px": snap.bbox_px,
                    "stagnation_px": snap.stagnation_px}
            self._send(200, png, "image/png", {"X-Image-Meta": _json_bytes(meta).decode()})
        else:
            self._error(404, "not found")

    def _stream(self, hub: LiveHub) -> None:
        d = self.dash
        with d._stats_lock:
            if d.streams_open >= MAX_STREAMS:
                busy = True
            else:
                busy = False
                d.streams_open += 1
        if busy:
            self._error(HTTPStatus.SERVICE_UNAVAILABLE, "too many open streams")
            return
        self.close_connection = True
        # a bounded send buffer (no autotuning to megabytes) and a write timeout: a client
        # that stops reading is noticed within seconds and dropped
        self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, STREAM_SNDBUF)
        self.connection.settimeout(d.write_timeout_s)
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("Connection", "close")
            self.end_headers()
            n_trace, n_ev, n_mol = 0, 0, 0
            while True:
                n_trace, trace = hub.trace_since(n_trace)
                msg = {**hub.snapshot(), "trace": trace, "events": hub.events_since(n_ev),
                       "molecule_rows": hub.molecules_since(n_mol)}
                n_ev += len(msg["events"])
                n_mol += len(msg["molecule_rows"])
                done = hub.finished or d._closing.is_set()
                kind = "end" if done else "state"
                self.wfile.write(f"event: {kind}\ndata: ".encode() + _json_bytes(msg)
                                 + b"\n\n")
                if done:
                    return
                d._closing.wait(d.stream_period_s)
        except (OSError, ValueError):  # timeout (a client that stopped reading), gone
            with d._stats_lock:
                d.streams_dropped += 1
        finally:
            with d._stats_lock:
                d.streams_open -= 1

    def _get_view(self, path: str, q: dict[str, list[str]], viewer: Any) -> None:
        from ekstretch.dashboard.viewer import ViewerError

        try:
            if path == "/api/run":
                self._json(viewer.run_info())
            elif path == "/api/molecules":
                self._json({"molecules": viewer.molecules()})
            elif path == "/api/molecule":
                self._json(viewer.molecule(_int_param(q, "id")))
            elif path == "/api/frame.png":
                img, meta = viewer.frame(_int_param(q, "id"), _int_param(q, "k"))
                self._send(200, encode_png(render_frame(img)), "image/png",
                           {"X-Image-Meta": _json_bytes(meta).decode()})
            else:
                self._error(404, "not found")
        except ViewerError as exc:
            self._error(exc.status, str(exc))

    # ------------------------------------------------------------------ POST
    def do_POST(self) -> None:  # noqa: N802 - stdlib name
        try:
            self._post()
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            self.close_connection = True

    def _post(self) -> None:
        if not self._host_ok():
            return
        d = self.dash
        if urlsplit(self.path).path != "/api/control":
            self._error(404, "not found")
            return
        origin = self.headers.get("Origin")
        if origin is not None and origin != f"http://{self.headers.get('Host', '')}":
            self._error(HTTPStatus.FORBIDDEN, f"cross-origin request from {origin!r} refused")
            return
        if d.token_required:
            given = self.headers.get("X-Ekstretch-Token", "")
            if not hmac.compare_digest(given.encode(), d.token.encode()):
                self._error(HTTPStatus.UNAUTHORIZED,
                            "controls need the token printed at start (X-Ekstretch-Token)")
                return
        ctype = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            self._error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send application/json")
            return
        try:
            length = int(self.headers.get("Content-Length", ""))
        except ValueError:
            self._error(HTTPStatus.LENGTH_REQUIRED, "Content-Length required")
            return
        if not 0 < length <= MAX_BODY:
            self._error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                        f"body must be 1…{MAX_BODY} bytes")
            return
        try:
            body = json.loads(self.rfile.read(length))
        except (json.JSONDecodeError, UnicodeDecodeError):
            self._error(400, "body is not valid JSON")
            return
        if not isinstance(body, dict) or set(body) - {"action", "value"} \
                or not isinstance(body.get("action"), str):
            self._error(400, 'expected {"action": "...", "value": number}')
            return
        if d.hub is None:
            self._error(HTTPStatus.CONFLICT, "this is a recorded dataset: nothing to control")
            return
        try:
            self._json(d.hub.request(body["action"], body.get("value")))
        except ControlError as exc:
            self._error(400 if d.hub.running else HTTPStatus.CONFLICT, str(exc))


def _int_param(q: dict[str, list[str]], name: str) -> int:
    from ekstretch.dashboard.viewer import ViewerError

    try:
        return int(q[name][0])
    except (KeyError, IndexError, ValueError):
        raise ViewerError(f"query parameter {name} must be an integer", 400) from None
