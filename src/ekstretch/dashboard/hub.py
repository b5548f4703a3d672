"""The dashboard's side of a run: a document sink, and a control client of the engine.

:class:`LiveHub` is a run-engine sink (``name = "dashboard"``, not critical). The engine hands
it every document on the hub's own thread (never on the control path) and, when the hub falls
behind, drops frame documents for it (counted by the engine) but never the others. The hub
turns documents into *updates* — the new trace rows, events, molecules, controls and current
scalars, plus the newest ROI image at most ``image_hz`` times per second — and publishes one
update at most ``publish_hz`` times per second to the web server (a pipe to the server's
process, or a call into the server's thread). The hub never encodes JSON or PNG and never
waits for the server: everything a web request needs is built on the server's side from these
updates, so no request touches the run's state or takes a lock the run needs.

Controls travel the other way: :meth:`LiveHub.control` checks the request's shape (a known
action; for gain and voltage a finite number) and hands it to the engine
(``engine.request(action, value)`` → a :class:`concurrent.futures.Future` the engine resolves
in the loop thread, after the protocol's ``apply_control`` accepted or refused it). The pause
semantics are the engine's (docs/dashboard.md).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

TRACE_FIELDS = ("t_s", "x_um", "y_um", "extension_um", "V1_V", "V2_V", "processing_us")
"""Trace columns, in order (the frame documents' names)."""

HIST_EDGES_US = tuple(10 ** (1 + k / 10) for k in range(41))
"""Processing-time histogram bin edges, µs (10 µs … 100 ms, 10 bins per decade)."""

ACTIONS = ("pause", "resume", "stop", "gain", "voltage")
"""Controls the dashboard can send."""

MAX_GAIN_V_PER_UM = 100.0
"""Upper end of the gain range shown on the page, V/µm (the protocol's ``apply_control`` has
the last word); further capped at ``v_max / pixel`` (one pixel of error saturates)."""


class ControlError(ValueError):
    """A control request that was refused (the message says why); ``status`` is the HTTP
    status the server answers with."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class Limits:
    """What the page offers: 0 ≤ voltage ≤ v_max_V, 0 ≤ gain ≤ gain_max_V_per_um (shown
    beside the inputs; the protocol validates)."""

    v_max_V: float
    gain_max_V_per_um: float
    has_gain: bool
    voltage_name: str

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"v_max_V": self.v_max_V, "gain_max_V_per_um": self.gain_max_V_per_um,
                "has_gain": self.has_gain, "voltage_name": self.voltage_name}


@dataclass(frozen=True)
class ImageSnapshot:
    """The newest ROI image kept for the page, with its overlay (all in image pixels)."""

    seq: int
    frame: int
    t_s: float
    image: np.ndarray
    roi: tuple[int, int, int, int]
    centroid_px: tuple[float, float] | None
    bbox_px: tuple[int, int, int, int] | None
    threshold: float
    stagnation_px: tuple[float, float] | None


def num(v: Any) -> float | None:
    """A finite float, else None (JSON null)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def jsonable(v: Any) -> Any:
    """A JSON-ready copy: numpy scalars → Python, NaN/inf → None, tuples → lists."""
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return [jsonable(x) for x in v.tolist()]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if v is None or isinstance(v, bool | int | float | str):
        return v
    return str(v)


def limits_from_start(start: dict[str, Any]) -> Limits | None:
    """The page's limits from a run's start document (settings and calibration)."""
    settings = start.get("settings") or {}
    try:
        v_max = float(settings["device"]["electronics"]["v_max_V"])
    except (KeyError, TypeError, ValueError):
        return None
    cal = start.get("calibration") or {}
    pixel_um = num(cal.get("pixel_um")) or num((settings.get("device") or {})
                                               .get("optics", {}).get("pixel_um"))
    gain_max = MAX_GAIN_V_PER_UM if not pixel_um else min(MAX_GAIN_V_PER_UM, v_max / pixel_um)
    controller = (start.get("plan") or {}).get("controller") \
        or (settings.get("control") or {}).get("controller", "proportional")
    kind = start.get("run_kind", "")
    return Limits(v_max_V=v_max, gain_max_V_per_um=gain_max,
                  has_gain=controller != "predictive",
                  voltage_name="stretch_V" if kind in ("stretch", "sort") else "Vs")


def _initial_settings(start: dict[str, Any]) -> tuple[float | None, float | None]:
    """(gain V/µm, voltage V) the run starts with: the plan's, else the settings'.

    The voltage is the stretching voltage for stretch and sort, Vs otherwise."""
    plan = start.get("plan") or {}
    control = (start.get("settings") or {}).get("control") or {}
    gain = plan["gain_V_per_um"] if "gain_V_per_um" in plan else control.get("gain_V_per_um")
    key = "stretch_V" if start.get("run_kind") in ("stretch", "sort") else "voltage_V"
    volt = plan[key] if key in plan else control.get("stretch_voltage_V")
    return num(gain), num(volt)


def check_control(action: Any, value: Any) -> float | None:
    """The request's shape: a known action; gain and voltage need a finite number.

    Returns the value (None for pause, resume, stop). Raises :class:`ControlError`.
    """
    if not isinstance(action, str) or action not in ACTIONS:
        raise ControlError(f"unknown action {action!r}; use pause, resume, stop, gain or "
                           "voltage")
    if action not in ("gain", "voltage"):
        return None
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise ControlError(f"{action} must be a number, got {value!r}")
    try:
        v = float(value)
    except ValueError:
        raise ControlError(f"{action} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ControlError(f"{action} must be finite, got {value!r}")
    return v


class _Request(Protocol):
    """The engine's ``request`` (:meth:`ekstretch.engine.engine.RunEngine.request`)."""

    def __call__(self, action: str, value: Any = None, source: str = "request") -> Future:
        ...


class LiveHub:
    """A run's dashboard sink and control client (see the module doc).

    Args:
        title: shown on the page (e.g. ``"trap bead190"``).
        image_hz: at most this many ROI images per second go to the server.
        publish_hz: at most this many updates per second go to the server.
        clock: wall clock for the decimation (``time.monotonic``).
    """

    name = "dashboard"
    critical = False

    def __init__(self, title: str = "ekstretch", image_hz: float = 8.0, publish_hz: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.title = title
        self.image_period_s = 1.0 / image_hz
        self.publish_period_s = 1.0 / publish_hz
        self._wall = clock
        self._publish: Callable[[dict[str, Any]], object] | None = None
        self._request: _Request | None = None
        self._engine: Any = None
        self._limits_from_machine = False
        self._rows: list[tuple[float, ...]] = []
        self._events: list[dict[str, Any]] = []
        self._molecules: list[dict[str, Any]] = []
        self._new_actions: list[dict[str, Any]] = []
        self._image: ImageSnapshot | None = None
        self._image_seq = 0
        self._next_image = 0.0
        self._next_publish = 0.0
        self._hist = np.zeros(len(HIST_EDGES_US) - 1, np.int64)
        self.actions: list[dict[str, Any]] = []
        """Accepted controls (t_s, action, value), in order."""
        self.limits: Limits | None = None
        self.stagnation_px: tuple[float, float] | None = None
        self.state = "starting"
        self.state_reason = ""
        self.state_since_s: float | None = None
        self.running = False
        self.finished = False
        self.stop_reason: str | None = None
        self.paused = False
        self.paused_s = 0.0
        self._t_pause: float | None = None
        self.frames = 0
        self.dropped_frames = 0
        self.documents = 0
        self.t_s: float | None = None
        self.t0_s: float | None = None
        self.gain_V_per_um: float | None = None
        self.voltage_V: float | None = None
        self.molecules_stretched = 0
        self.publish_errors = 0
        self.last_error: str | None = None
        self._last: dict[str, float | None] = {}
        self._frame0: int | None = None

    # ================================================================= wiring
    def bind(self, engine: Any) -> None:
        """Send controls to this engine (``engine.request(action, value)`` → Future; the
        engine resolves it in its loop thread with a message, or raises ControlError)."""
        self._engine = engine
        self._request = engine.request

    def set_publisher(self, publish: Callable[[dict[str, Any]], object] | None) -> None:
        """Where updates go (set by the server); called on the sink thread, must not block
        (its return value is ignored)."""
        self._publish = publish
        self._next_publish = 0.0

    # ================================================================= sink side
    def __call__(self, doc: dict[str, Any]) -> None:
        """One engine document (the sink's thread)."""
        self.documents += 1
        kind = doc.get("doc")
        if kind == "frame":
            self._frame(doc)
        elif kind == "start":
            self._start(doc)
        elif kind == "transition":
            self._transition(doc)
        elif kind == "molecule_end":
            row = jsonable(doc.get("row") or {})
            self._molecules.append(row)
            if row.get("outcome") == "stretched":
                self.molecules_stretched += 1
        elif kind == "control":
            self._control(doc)
        elif kind == "stop":
            self._stop(doc)
            return
        else:
            return
        now = self._wall()
        if now >= self._next_publish or kind != "frame":
            self._next_publish = now + self.publish_period_s
            self.flush()

    def close(self) -> None:
        """After the stop document: a last update."""
        if not self.finished:
            self.finish(self.stop_reason or "ended")

    def _start(self, doc: dict[str, Any]) -> None:
        self.limits = limits_from_start(doc)
        self.gain_V_per_um, self.voltage_V = _initial_settings(doc)
        if self.limits is not None and not self.limits.has_gain:
            self.gain_V_per_um = None
        cal = doc.get("calibration") or {}
        st = cal.get("stagnation_px")
        if st is not None and len(st) == 2:  # continuous convention → pixel index (tracker)
            self.stagnation_px = (float(st[0]) - 0.5, float(st[1]) - 0.5)
        self.running = True

    def _frame(self, doc: dict[str, Any]) -> None:
        self.running = True
        if not self._limits_from_machine:
            self._limits_from_machine = True
            self._machine_limits()
        t = num(doc.get("t_s"))
        if t is not None and self.t0_s is None:
            self.t0_s = t
        self.t_s = t
        row = tuple(_f(doc.get(k)) for k in TRACE_FIELDS)
        self._rows.append(row)
        self.frames += 1
        fr = doc.get("frame")
        if isinstance(fr, int | np.integer):
            if self._frame0 is None:
                self._frame0 = int(fr)
            self.dropped_frames = max(int(fr) - self._frame0 + 1 - self.frames, 0)
        proc = row[-1]
        if proc > 0:
            k = int((math.log10(proc) - 1.0) * 10.0)
            self._hist[min(max(k, 0), self._hist.size - 1)] += 1
        now = self._wall()
        if now >= self._next_image and doc.get("image") is not None:
            self._next_image = now + self.image_period_s
            self._keep_image(doc)

    def _machine_limits(self) -> None:
        """The running protocol's own limits (``Machine.limits()``: constants of the protocol,
        read once, at the first frame), over those guessed from the start document."""
        limits = getattr(getattr(self._engine, "machine", None), "limits", None)
        if not callable(limits):
            return
        try:
            d = limits()
            self.limits = Limits(float(d["v_max_V"]), float(d["gain_max_V_per_um"]),
                                 bool(d["has_gain"]), str(d["voltage_name"]))
        except (KeyError, TypeError, ValueError):
            return
        if not self.limits.has_gain:
            self.gain_V_per_um = None

    def _keep_image(self, doc: dict[str, Any]) -> None:
        img = np.asarray(doc["image"])
        x0, y0, w, h = (int(doc.get(k) or 0) for k in ("roi_x0_px", "roi_y0_px", "roi_w_px",
                                                        "roi_h_px"))
        roi = (x0, y0, w, h)
        centroid = bbox = None
        threshold = math.nan
        m = doc.get("measurement")
        m = getattr(m, "measurement", m)  # an Observation carries the tracker's result
        if m is not None and getattr(m, "found", False) and hasattr(m, "x_px"):
            if hasattr(m, "threshold"):  # tracking: sensor px
                centroid = (float(m.x_px) - x0, float(m.y_px) - y0)
                bx, by, bw, bh = (int(v) for v in m.bbox)
                bbox = (bx - x0, by - y0, bw, bh)
                threshold = float(m.threshold)
            elif hasattr(m, "bbox"):  # a search candidate: frame px
                centroid = (float(m.x_px), float(m.y_px))
                bx, by, bw, bh = (int(v) for v in m.bbox)
                bbox = (bx, by, bw, bh)
        st = self.stagnation_px
        self._image_seq += 1
        self._image = ImageSnapshot(
            self._image_seq, int(doc.get("frame") or 0), _f(doc.get("t_s")),
            np.array(img, copy=True), roi, centroid, bbox, threshold,
            None if st is None else (st[0] - x0, st[1] - y0))

    def _transition(self, doc: dict[str, Any]) -> None:
        t = num(doc.get("t_s"))
        self.state = str(doc.get("to_state", ""))
        self.state_reason = str(doc.get("reason") or "")
        self.state_since_s = t
        self._events.append({"t_s": t, "state": self.state, "reason": self.state_reason})

    def _control(self, doc: dict[str, Any]) -> None:
        if not doc.get("accepted", True):
            return
        action, value, t = doc.get("action"), num(doc.get("value")), num(doc.get("t_s"))
        if action == "pause" and not self.paused:
            self.paused, self._t_pause = True, t
        elif action == "resume" and self.paused:
            self.paused = False
            if t is not None and self._t_pause is not None:
                self.paused_s += max(t - self._t_pause, 0.0)
        elif action == "gain":
            self.gain_V_per_um = value
        elif action == "voltage":
            self.voltage_V = value
        if action in ("pause", "resume", "gain", "voltage"):
            entry = {"t_s": t, "action": action, "value": value,
                     "source": doc.get("source", "request")}
            self.actions.append(entry)
            self._new_actions.append(entry)

    def _stop(self, doc: dict[str, Any]) -> None:
        if isinstance(doc.get("dropped_frames"), int | np.integer):
            self.dropped_frames = int(doc["dropped_frames"])
        if num(doc.get("paused_s")) is not None:  # the engine's own count
            self.paused_s = float(doc["paused_s"])
        elif self.paused and self._t_pause is not None and num(doc.get("t_s")) is not None:
            self.paused_s += max(float(doc["t_s"]) - self._t_pause, 0.0)
        self._t_pause = None
        self.paused = False
        self.finish(str(doc.get("stop_reason") or "ended"))

    def finish(self, stop_reason: str) -> None:
        """The run has ended: the page shows it (also called by the session on leaving)."""
        self.stop_reason = stop_reason
        self.running = False
        self.finished = True
        self.flush()

    def scalars(self) -> dict[str, Any]:
        """The live state's scalars (JSON-ready)."""
        elapsed = (self.t_s - self.t0_s) if self.t_s is not None and self.t0_s is not None \
            else None
        state = "finished" if self.finished else \
            (f"{self.state} (paused)" if self.paused else self.state)
        out = {
            "title": self.title, "running": self.running, "finished": self.finished,
            "stop_reason": self.stop_reason, "state": state, "protocol_state": self.state,
            "state_reason": self.state_reason, "state_since_s": self.state_since_s,
            "paused": self.paused, "paused_s": self.paused_s, "frames": self.frames,
            "t_s": self.t_s, "elapsed_s": elapsed, "dropped_frames": self.dropped_frames,
            "molecules": self.molecules_stretched, "molecules_recorded": len(self._molecules),
            "molecules_per_hour": (self.molecules_stretched / (elapsed / 3600.0)
                                   if elapsed else None),
            "gain_V_per_um": self.gain_V_per_um, "voltage_V": self.voltage_V,
            "limits": self.limits.as_dict() if self.limits else None,
            "hist_edges_us": list(HIST_EDGES_US), "hist_counts": self._hist.tolist(),
            "image_seq": self._image_seq, "actions": len(self.actions),
        }
        out.update(self._last)
        return jsonable(out)

    def flush(self) -> None:
        """Publish what is new (sink thread; a few µs plus the pipe's pickling)."""
        rows, self._rows = self._rows, []
        cols = None
        if rows:
            block = np.array(rows, np.float64).T
            cols = {name: block[k] for k, name in enumerate(TRACE_FIELDS)}
            self._last = {name: num(block[k, -1]) for k, name in enumerate(TRACE_FIELDS)}
        update = {"rows": cols, "events": self._events, "molecules": self._molecules,
                  "actions": self._new_actions, "scalars": self.scalars(),
                  "image": self._image}
        self._events, self._molecules, self._new_actions, self._image = [], [], [], None
        pub = self._publish
        if pub is None:
            return
        try:
            pub(update)
        except Exception as exc:  # noqa: BLE001 - a gone server must not fail the sink
            self.publish_errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    # ================================================================= control side
    def control(self, action: Any, value: Any = None, wait_s: float = 2.0) -> dict[str, Any]:
        """Check a control's shape and hand it to the engine; waits up to ``wait_s`` for the
        engine's answer (any thread but the engine's loop thread).

        Returns ``{"ok": True, "action", "value", "applied", "message"}`` (applied False: still
        queued after ``wait_s``; message: the engine's, e.g. ``"gain 2.5 V/µm"``). Raises
        :class:`ControlError` when refused (by the shape check, or by the protocol: its
        message).
        """
        v = check_control(action, value)
        request = self._request
        if request is None or self.finished:
            raise ControlError("no run in progress", 409)
        if action == "gain" and self.limits is not None and not self.limits.has_gain:
            raise ControlError("this controller has no proportional gain to change")
        try:
            fut = request(action, v, source="dashboard")
        except (ValueError, RuntimeError) as exc:  # refused before queuing
            raise ControlError(str(exc)) from None
        try:
            answer = fut.result(timeout=wait_s)
        except FutureTimeout:
            return {"ok": True, "action": action, "value": v, "applied": False, "message": ""}
        except (ValueError, RuntimeError) as exc:  # the protocol's refusal (ControlError)
            raise ControlError(str(exc)) from None
        return {"ok": True, "action": action, "value": v, "applied": True,
                "message": "" if answer is None else str(answer)}


def _f(v: Any) -> float:
    """float, NaN for missing/non-numeric."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan
