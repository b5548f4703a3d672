"""The live state hub between a running frame loop and the dashboard's web server.

The loop thread only ever *writes* into the hub, and only cheap things: one row into a
preallocated ring of trace values (under a lock held for a few array stores), a reference to
the newest ROI image at most ``image_hz`` times per second (a copy of the array, nothing
encoded), a histogram bin increment. Everything costly — JSON, PNG encoding, sockets — happens
in the server's threads, which *read* the hub. A slow or vanished browser therefore cannot slow
the loop: the loop never waits for a reader, and readers never hold the lock while doing I/O.

Controls travel the other way through a queue: the server validates a request (against the
limits found at :meth:`LiveHub.attach`), enqueues it, and the loop thread applies it at the
start of its next frame, so the protocol and the controller are only ever touched by the loop
thread. Stop is also signalled straight to the loop (:meth:`FrameLoop.request_stop`).

Pause (see docs/dashboard.md): the protocol's state machine is frozen — no transitions, no
recording, its timers do not count the paused time. If an object is held (any state but
``search`` and ``release``) the feedback keeps holding it with the current gain and voltage;
otherwise the outputs are at 0 V. Frames while paused are recorded with phase ``paused``.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ekstretch.engine.commands import Command, Observation
from ekstretch.engine.engine import control_input
from ekstretch.hardware.base import Frame

TRACE_FIELDS = ("t_s", "x_um", "y_um", "extension_um", "V1", "V2", "processing_us")
"""Columns of the trace ring, in order."""

IDLE_STATES = ("search", "release")
"""Protocol states without a held object: pause puts the outputs at 0 V there."""

HIST_EDGES_US = tuple(10 ** (1 + k / 10) for k in range(41))
"""Processing-time histogram bin edges, µs (10 µs … 100 ms, 10 bins per decade)."""

MAX_GAIN_V_PER_UM = 100.0
"""Upper gain limit accepted from the dashboard, V/µm (about 7× the paper's fastest loop,
13.3 V/µm). It is further capped at ``v_max / pixel`` (beyond that one pixel of error already
saturates the amplifier)."""


class ControlError(ValueError):
    """A control request that was refused (the message says why)."""


@dataclass(frozen=True)
class Limits:
    """What the dashboard may set: 0 ≤ voltage ≤ v_max_V, 0 ≤ gain ≤ gain_max_V_per_um."""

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


def _num(v: float) -> float | None:
    """NaN/inf → None (JSON null)."""
    return float(v) if v is not None and math.isfinite(v) else None


class LiveHub:
    """Loop hooks, live state and controls of one run (thread-safe as described above).

    Args:
        title: shown on the page (e.g. ``"trap bead190"``).
        image_hz: at most this many images per second are kept for the page.
        capacity: frames kept in the trace ring.
        clock: wall clock used for decimation (``time.perf_counter``).
    """

    def __init__(self, title: str = "ekstretch", image_hz: float = 8.0, capacity: int = 8192,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.title = title
        self.image_period_s = 1.0 / image_hz
        self._wall = clock
        self._lock = threading.Lock()
        self._ring = np.full((len(TRACE_FIELDS), capacity), np.nan)
        self._n = 0  # rows written so far (the ring holds the last `capacity`)
        self._hist = np.zeros(len(HIST_EDGES_US) - 1, np.int64)
        self._image: ImageSnapshot | None = None
        self._image_seq = 0
        self._next_image_wall = 0.0
        self._events: list[dict[str, Any]] = []
        self._molecules: list[dict[str, Any]] = []
        self._actions: list[dict[str, Any]] = []
        self._commands: queue.SimpleQueue[tuple[str, float, threading.Event]] = queue.SimpleQueue()
        self.state_reason = ""
        self.state_since_s = math.nan
        self.t_s = math.nan
        self.t0_s = math.nan
        self.dropped_frames = 0
        self.paused = False
        self.paused_s = 0.0
        self.stop_reason: str | None = None
        self.running = False
        self.finished = False
        self.limits: Limits | None = None
        self._ov = np.full(capacity, np.nan)
        self._n_ov = 0
        self.errors = 0
        self.last_error: str | None = None
        self._raw_state = "starting"
        self.event_sink: Callable[..., None] | None = None
        self._t_pause: float = math.nan
        self._stop_requested = False
        self._loop: Any = None
        self._proto: Any = None
        self._ctrl: Any = None
        self._t_offset = 0.0
        self._n_events_seen = 0
        self._stagnation_px: tuple[float, float] | None = None

    # ================================================================== loop side
    def attach(self, loop: Any, protocol: Any, controller: Any) -> Callable[[Frame, Observation],
                                                                           Command]:
        """Hook into a loop before it runs: wraps ``loop.tracker`` and ``loop.on_frame`` and
        returns the policy to run (the protocol's, with pause, stop and live settings)."""
        self._loop, self._proto, self._ctrl = loop, protocol, controller
        self._t_offset = float(getattr(protocol, "t_offset_s", 0.0) or 0.0)
        follower = getattr(protocol, "follower", None)
        self._stagnation_px = getattr(follower, "stagnation_index_px", None)
        v_max = float(getattr(controller, "v_max_V", None) or loop.output.v_max_V)
        has_gain = hasattr(controller, "gain_V_per_um")
        pixel_um = float(loop.camera.pixel_um)
        params = getattr(protocol, "params", None)
        self.limits = Limits(
            v_max_V=v_max,
            gain_max_V_per_um=min(MAX_GAIN_V_PER_UM, v_max / pixel_um),
            has_gain=bool(has_gain),
            voltage_name="stretch_V" if hasattr(params, "stretch_V") else "Vs",
        )
        inner_track, inner_policy, inner_on_frame = loop.tracker, protocol.policy, loop.on_frame
        self._t_frame0 = 0.0

        def track(frame: Frame) -> Observation:
            self._t_frame0 = time.perf_counter()
            if self.paused and protocol.state == "search":
                return Observation(False, status="paused")
            return inner_track(frame)

        def policy(frame: Frame, obs: Observation) -> Command:
            if not self._commands.empty():
                self._apply_commands(frame.t_exposure_end_s)
            if self._stop_requested:
                cmd = Command(0.0, 0.0, str(protocol.state), stop=True, reason="stopped by user")
            elif self.paused:
                cmd = self._hold(frame, obs)
            else:
                cmd = inner_policy(frame, obs)
            self._proc_s = time.perf_counter() - self._t_frame0
            return cmd

        def on_frame(frame: Frame, obs: Observation, cmd: Command) -> None:
            w0 = time.perf_counter()
            try:
                self._observe(frame, obs, cmd)
            except Exception as exc:  # noqa: BLE001 - an observer must never stop the loop
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            self._ov[self._n_ov % self._ov.size] = (time.perf_counter() - w0) * 1e6
            self._n_ov += 1
            if inner_on_frame is not None:
                inner_on_frame(frame, obs, cmd)

        self._proc_s = math.nan
        loop.tracker = track
        loop.on_frame = on_frame
        self.running = True
        return policy

    def _hold(self, frame: Frame, obs: Observation) -> Command:
        """Paused: feedback on a held object without advancing the protocol, else 0 V."""
        p = self._proto
        if p.state in IDLE_STATES:
            return Command(0.0, 0.0, "paused")
        inp = control_input(frame, obs, p.frame_s, p.timing, p.processing_s)
        v1, v2 = self._ctrl.update(inp)
        return Command(v1, v2, "paused")

    def _apply_commands(self, t_s: float) -> None:
        """Apply queued control requests (loop thread)."""
        while True:
            try:
                action, value, done = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                self._apply(action, value, t_s)
            finally:
                done.set()

    def _apply(self, action: str, value: float, t_s: float) -> None:
        p, c = self._proto, self._ctrl
        if action == "pause" and not self.paused:
            self.paused = True
            self._t_pause = t_s
        elif action == "resume" and self.paused:
            self.paused = False
            dt = max(t_s - self._t_pause, 0.0)
            self.paused_s += dt
            shift = getattr(p, "shift_timers", None)
            if shift is not None:
                shift(dt)
        elif action == "gain":
            if hasattr(p, "set_gain"):
                p.set_gain(value)
            else:
                c.gain_V_per_um = value
        elif action == "voltage":
            if self.limits is not None and self.limits.voltage_name == "stretch_V":
                p.params = replace(p.params, stretch_V=value)
            else:
                c.vs_V = value
        else:
            return
        entry = {"t_s": t_s + self._t_offset, "action": action,
                 "value": None if math.isnan(value) else value}
        self._actions.append(entry)
        if self.event_sink is not None:
            try:
                self.event_sink(**entry)
            except Exception:  # noqa: BLE001 - logging a control must not stop the loop
                pass

    def _observe(self, frame: Frame, obs: Observation, cmd: Command) -> None:
        """One frame into the hub (loop thread; a few µs)."""
        t = frame.t_exposure_end_s + self._t_offset
        if math.isnan(self.t0_s):
            self.t0_s = t
        proc_us = self._proc_s * 1e6
        with self._lock:
            i = self._n % self._ring.shape[1]
            r = self._ring
            r[0, i] = t
            r[1, i] = obs.x_um
            r[2, i] = obs.y_um
            r[3, i] = obs.extension_um
            r[4, i] = cmd.v1
            r[5, i] = cmd.v2
            r[6, i] = proc_us
            self._n += 1
        if proc_us > 0:
            k = int((math.log10(proc_us) - 1.0) * 10.0)
            self._hist[min(max(k, 0), self._hist.size - 1)] += 1
        self.t_s = t
        p = self._proto
        events = getattr(p, "events", None)  # the trap protocol keeps its own list
        if events is not None and len(events) > self._n_events_seen:
            for e in events[self._n_events_seen:]:
                self.on_event(e.t_s + self._t_offset, e.state, e.reason)
            self._n_events_seen = len(events)
        if str(p.state) != self._raw_state:  # a protocol that reports no events
            self.on_event(t, str(p.state), "")
        now = self._wall()
        if now >= self._next_image_wall:
            self._next_image_wall = now + self.image_period_s
            self._keep_image(frame, obs, t)
            self.dropped_frames = int(getattr(self._loop.camera, "dropped_frames", 0))

    def _keep_image(self, frame: Frame, obs: Observation, t: float) -> None:
        x0, y0, _, _ = frame.roi
        centroid = bbox = None
        threshold = math.nan
        extra = obs.extra
        m = getattr(extra, "measurement", None)
        if m is not None and m.found:  # tracking: sensor px
            centroid = (m.x_px - x0, m.y_px - y0)
            bx, by, bw, bh = m.bbox
            bbox = (bx - x0, by - y0, bw, bh)
            threshold = float(m.threshold)
        elif obs.status == "found" and extra is not None and hasattr(extra, "bbox"):
            centroid = (extra.x_px, extra.y_px)  # search candidate: frame px
            bbox = tuple(extra.bbox)
        st = self._stagnation_px
        self._image_seq += 1
        self._image = ImageSnapshot(
            self._image_seq, int(frame.frame_number), t, np.array(frame.image, copy=True),
            tuple(int(v) for v in frame.roi), centroid, bbox, threshold,
            None if st is None else (st[0] - x0, st[1] - y0))

    def on_event(self, t_s: float, state: str, reason: str) -> None:
        """A protocol state transition (loop thread)."""
        self._events.append({"t_s": _num(t_s), "state": state, "reason": reason})
        self._raw_state, self.state_reason, self.state_since_s = state, reason, t_s

    def on_molecule(self, row: dict[str, Any]) -> None:
        """A finished molecule (loop thread)."""
        self._molecules.append({k: (_num(v) if isinstance(v, float) else
                                    v.item() if isinstance(v, np.generic) else v)
                                for k, v in row.items()})

    def run_finished(self, stop_reason: str) -> None:
        """The loop has ended (called by the command after the run)."""
        self.stop_reason = stop_reason
        self.running = False
        self.finished = True

    # ================================================================== server side
    def request(self, action: str, value: Any = None, wait_s: float = 1.0) -> dict[str, Any]:
        """Validate and enqueue a control; waits up to ``wait_s`` for the loop to apply it.

        Raises :class:`ControlError` with a clear message when refused.
        """
        if not self.running or self._loop is None:
            raise ControlError("no run in progress")
        lim = self.limits
        assert lim is not None
        v = math.nan
        if action in ("gain", "voltage"):
            v = _number(value, action)
            if action == "gain":
                if not lim.has_gain:
                    raise ControlError("this controller has no proportional gain to change")
                if not 0.0 <= v <= lim.gain_max_V_per_um:
                    raise ControlError(f"gain {v:g} V/µm is outside [0, "
                                       f"{lim.gain_max_V_per_um:g}] V/µm")
            elif not 0.0 <= v <= lim.v_max_V:
                raise ControlError(f"voltage {v:g} V is outside [0, {lim.v_max_V:g}] V "
                                   "(the amplifier limit)")
        elif action == "stop":
            self._stop_requested = True
            self._loop.request_stop("stopped by user")
            return {"ok": True, "action": "stop", "applied": True}
        elif action not in ("pause", "resume"):
            raise ControlError(f"unknown action {action!r}; use pause, resume, stop, gain or "
                               "voltage")
        done = threading.Event()
        self._commands.put((action, v, done))
        applied = done.wait(wait_s)
        return {"ok": True, "action": action, "value": None if math.isnan(v) else v,
                "applied": applied}

    def trace_since(self, since: int) -> tuple[int, dict[str, list[float | None]]]:
        """Trace rows with index ≥ ``since`` still in the ring; returns (next index, columns)."""
        with self._lock:
            n = self._n
            cap = self._ring.shape[1]
            start = max(since, n - cap, 0)
            idx = np.arange(start, n) % cap
            block = self._ring[:, idx].copy()
        cols = {name: [_num(v) for v in block[k].tolist()]
                for k, name in enumerate(TRACE_FIELDS)}
        return n, cols

    def image(self) -> ImageSnapshot | None:
        """The newest kept image."""
        return self._image

    def snapshot(self) -> dict[str, Any]:
        """Scalars of the live state (JSON-ready)."""
        with self._lock:
            n = self._n
            last = self._ring[:, (n - 1) % self._ring.shape[1]].copy() if n else None
        c = self._ctrl
        elapsed = (self.t_s - self.t0_s) if n else math.nan
        mols = sum(1 for m in self._molecules if m.get("outcome") == "stretched")
        img = self._image
        hist_counts = self._hist.tolist()
        out: dict[str, Any] = {
            "title": self.title,
            "running": self.running,
            "finished": self.finished,
            "stop_reason": self.stop_reason,
            "state": self.state,
            "protocol_state": self._raw_state,
            "state_reason": self.state_reason,
            "state_since_s": _num(self.state_since_s),
            "paused": self.paused,
            "paused_s": self.paused_s,
            "frames": n,
            "t_s": _num(self.t_s),
            "elapsed_s": _num(elapsed),
            "dropped_frames": self.dropped_frames,
            "molecules": mols,
            "molecules_recorded": len(self._molecules),
            "molecules_per_hour": _num(mols / (elapsed / 3600.0)) if n and elapsed > 0 else None,
            "gain_V_per_um": _num(getattr(c, "gain_V_per_um", math.nan)) if c else None,
            "voltage_V": self._voltage(),
            "limits": self.limits.as_dict() if self.limits else None,
            "hist_edges_us": list(HIST_EDGES_US),
            "hist_counts": hist_counts,
            "image_seq": img.seq if img else 0,
            "actions": len(self._actions),
        }
        if last is not None:
            out.update({name: _num(float(last[k])) for k, name in enumerate(TRACE_FIELDS)})
        return out

    @property
    def state(self) -> str:
        """The protocol's state as shown ("hold", "hold (paused)", "finished")."""
        if self.finished:
            return "finished"
        return f"{self._raw_state} (paused)" if self.paused else self._raw_state

    @property
    def overhead_us(self) -> np.ndarray:
        """The hub's own cost per frame (its on_frame work), µs, for the last frames."""
        n = min(self._n_ov, self._ov.size)
        return self._ov[:n].copy()

    def _voltage(self) -> float | None:
        if self.limits is None:
            return None
        if self.limits.voltage_name == "stretch_V":
            return _num(self._proto.params.stretch_V)
        return _num(getattr(self._ctrl, "vs_V", math.nan))

    def events_since(self, k: int) -> list[dict[str, Any]]:
        """State events from index k on."""
        return list(self._events[k:])

    def molecules_since(self, k: int) -> list[dict[str, Any]]:
        """Finished molecules from index k on."""
        return list(self._molecules[k:])

    @property
    def actions(self) -> list[dict[str, Any]]:
        """Control actions applied so far (t_s on the experiment clock, action, value)."""
        return list(self._actions)

    def summary_fields(self) -> dict[str, Any]:
        """Flat keys for summary.json."""
        ov = np.asarray(self.overhead_us)
        return {
            "dashboard_controls": len(self._actions),
            "dashboard_paused_s": self.paused_s,
            "dashboard_median_overhead_us": float(np.median(ov)) if ov.size else None,
        }


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise ControlError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except ValueError:
        raise ControlError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ControlError(f"{name} must be finite, got {value!r}")
    return v
