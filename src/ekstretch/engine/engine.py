"""The run engine: camera → protocol → controller → outputs, frame by frame, documents out.

Each iteration: wait for the next frame → ``machine.observe`` (tracking) → ``machine.decide``
→ the controller, exactly once when the command asks for feedback → write the voltages → hand
the frame's record (and the protocol's documents) to the sinks → apply an ROI request. Between
"frame in hand" and "voltages written" nothing touches a disk, a socket or an encoder; the time
it takes is measured every frame (``control_path_us``) and summarised in the stop document
(``control_path_p999_ms``, ``control_path_max_ms``).

Timing modes: ``asap`` writes as soon as the frame is processed; ``frame`` (the paper's) writes
one frame period after the end of the frame's exposure — exactly one frame of latency.

On every exit — normal end, exception, Ctrl-C, SIGTERM, SIGHUP, SIGQUIT, camera timeout past
its re-arms, processing overrun, a sink falling behind, a voltage request beyond the limits —
the outputs go to 0 V, and the stop reason says why. Live controls (pause, resume, stop, gain,
voltage) arrive through :meth:`RunEngine.request` from any thread and are applied at the start
of the next frame, on the loop's thread.
"""

from __future__ import annotations

import gc
import math
import queue
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ekstretch.clock import Clock, VirtualClock
from ekstretch.control.controllers import ControlInput
from ekstretch.engine import documents
from ekstretch.engine.commands import Command, Feedback, Observation
from ekstretch.engine.machine import ControlError, Machine
from ekstretch.engine.signals import Terminated, terminating_signals
from ekstretch.engine.sinks import SinkRunner
from ekstretch.hardware.base import Camera, CameraTimeout, Frame, VoltageLimitError, VoltageOutput

FAILURE_REASONS = frozenset({"error", "camera_timeout", "voltage_limit", "processing_overrun",
                             "writer_behind", "writer_error"})
"""Stop reasons that mean the run failed (exit code 1)."""

INTERRUPT_REASONS = frozenset({"interrupted", "terminated"})
"""Stop reasons of a signal (exit code 130 / 143)."""

VIRTUAL_SINK_WAIT_S = 60.0
"""On the twin's virtual clock, how long the loop waits for room in a full critical sink
before it stops the run with ``writer_behind`` (on a wall clock it never waits)."""

SWITCH_INTERVAL_S = 2e-4
"""The interpreter's thread switch interval during a run (default 5 ms): the longest a sink
thread running Python code can keep the loop waiting for the GIL."""

_gc_lock = threading.Lock()
_gc_runs = 0
_gc_was_enabled = True


#: glibc ``mallopt`` parameters (malloc.h) and the values :func:`keep_freed_memory` sets
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD_B = 32 * 2**20  # glibc's largest (HEAP_MAX_SIZE / 2 on 64-bit)
_TRIM_THRESHOLD_B = 1 * 2**30
_malloc_tuned: bool | None = None


def keep_freed_memory() -> bool:
    """Make the C allocator keep the memory a run frees, for the whole process (once).

    A frame image (0.2–0.7 MB), its compressed chunks and the tables are allocated and freed
    on different threads hundreds of times a second. glibc gives such blocks back to the
    kernel (``munmap``, heap trimming), and every unmapping interrupts the other threads of
    the process (a TLB shoot-down) — the loop among them, in the middle of a frame: with the
    writer running, the protocol's per-frame CPU had a p99 of 0.58 ms against 0.21 ms with
    the allocator told to keep what it frees (``benchmarks/profile_control_path.py``). So
    blocks up to 32 MiB come from the heap (``M_MMAP_THRESHOLD``) and the heap is not trimmed
    below 1 GiB of free memory (``M_TRIM_THRESHOLD``): the process keeps its peak working set
    instead of returning it. Only on glibc (a no-op elsewhere); returns True if set.
    """
    global _malloc_tuned
    if _malloc_tuned is None:
        _malloc_tuned = False
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6")
            _malloc_tuned = bool(libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_B)) and bool(
                libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_B))
        except (OSError, AttributeError):
            pass
    return _malloc_tuned


@contextmanager
def collections_at_safe_points() -> Iterator[None]:
    """Garbage collection off the control path for the duration of a run.

    Everything allocated before the loop (modules, settings, the twin, compiled kernels) is
    frozen (``gc.freeze``: no collection during the run scans it), and automatic
    collection is off, so neither the loop nor a sink thread can start one while a frame is
    being processed: the loop collects at its safe point instead (:func:`collect_if_due`,
    after the voltages are written), by CPython's own thresholds. Nested or concurrent runs
    share the state; the last one out restores it.
    """
    global _gc_runs, _gc_was_enabled
    with _gc_lock:
        if _gc_runs == 0:
            _gc_was_enabled = gc.isenabled()
            gc.freeze()  # O(1); garbage frozen with the rest is collected after the run
            gc.disable()
        _gc_runs += 1
    try:
        yield
    finally:
        with _gc_lock:
            _gc_runs -= 1
            if _gc_runs == 0:
                gc.unfreeze()
                if _gc_was_enabled:
                    gc.enable()


def collect_if_due() -> None:
    """The collection CPython would have started by now, if any: when the youngest generation
    is over its threshold, the oldest generation that is over its own (nothing if automatic
    collection was off before the run)."""
    if not _gc_was_enabled:  # collection was off before the run: leave it off
        return
    c0, c1, c2 = gc.get_count()
    t0, t1, t2 = gc.get_threshold()
    if t0 and c0 > t0:
        gc.collect(2 if c2 > t2 else 1 if c1 > t1 else 0)


Timing = Literal["asap", "frame"]


def parse_timing(value: str) -> Timing:
    """``value`` as a :data:`Timing`; ValueError unless it is 'asap' or 'frame'."""
    if value == "asap":
        return "asap"
    if value == "frame":
        return "frame"
    raise ValueError(f"timing must be 'asap' or 'frame', got {value!r}")


@dataclass(frozen=True)
class EngineSettings:
    """Timing of the loop (s) and its fault tolerance.

    Attributes:
        frame_s: frame period.
        timing: 'asap' or 'frame' (see the module docstring).
        processing_s: processing time charged on the twin's virtual clock per frame.
        watchdog_frames: no frame for this many frame periods = a camera timeout.
        max_overruns: consecutive frames processed slower than a frame period that stop a run
            on a wall clock (counted only, on a virtual clock).
        camera_rearms: camera timeouts survived (sequence re-armed, outputs at 0 V meanwhile,
            an ``event`` document each) before the run stops with ``camera_timeout``.
    """

    frame_s: float
    timing: Timing = "asap"
    processing_s: float = 5e-5
    watchdog_frames: float = 5.0
    max_overruns: int = 3
    camera_rearms: int = 3

    def __post_init__(self) -> None:
        if self.timing not in ("asap", "frame"):
            raise ValueError(f"timing must be 'asap' or 'frame', got {self.timing!r}")
        if not (math.isfinite(self.frame_s) and self.frame_s > 0):
            raise ValueError(f"frame_s must be finite and > 0, got {self.frame_s}")
        if not (math.isfinite(self.watchdog_frames) and 1 <= self.watchdog_frames <= 1000):
            raise ValueError(f"watchdog_frames must lie in [1, 1000], got {self.watchdog_frames}")


@dataclass
class RunResult:
    """What one :meth:`RunEngine.run` leaves (its records went to the sinks)."""

    stop_reason: str
    error: str | None = None
    frames: int = 0
    dropped_frames: int = 0
    overruns: int = 0
    rearms: int = 0
    paused_s: float = 0.0
    t_start_s: float = math.nan
    t_end_s: float = math.nan
    control_path_us: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def failed(self) -> bool:
        """Whether the stop reason is a failure."""
        return self.stop_reason in FAILURE_REASONS

    def timing_stats(self) -> dict[str, float | None]:
        """Control-path percentiles, ms (None without frames)."""
        return control_path_stats(self.control_path_us)


def control_path_stats(us: np.ndarray) -> dict[str, float | None]:
    """Median, p99.9 and max of control-path times (µs in) in ms."""
    if us.size == 0:
        return {"control_path_median_ms": None, "control_path_p999_ms": None,
                "control_path_max_ms": None}
    return {"control_path_median_ms": float(np.median(us)) / 1e3,
            "control_path_p999_ms": float(np.percentile(us, 99.9)) / 1e3,
            "control_path_max_ms": float(np.max(us)) / 1e3}


def control_input(frame: Frame, obs: Observation, frame_s: float, timing: str,
                  processing_s: float) -> ControlInput:
    """What the controller sees for this frame, including when its voltages will act: one
    frame after the exposure (``frame`` timing) or after readout, transfer and processing."""
    t = frame.t_exposure_end_s
    delay = frame_s if timing == "frame" else frame.t_available_s - t + processing_s
    return ControlInput(t, obs.found, obs.x_um, obs.y_um, frame_s, frame.exposure_s, delay)


def feedforward(v1: float, v2: float, fb: Feedback, v_max_V: float) -> tuple[float, float]:
    """Add the open-loop drive that moves the set-point at its velocity against the flow
    ε̇·x_set (unipolar amplifier: the common mode is raised when a channel would go negative)."""
    if fb.feedforward is None or not (fb.setpoint_velocity_um_per_s or fb.setpoint_um):
        return v1, v2
    eps, drift = fb.feedforward
    d = (eps * fb.setpoint_um - fb.setpoint_velocity_um_per_s) / drift
    v1, v2 = v1 + d, v2 - d
    lift = max(0.0, -min(v1, v2))
    return min(v1 + lift, v_max_V), min(v2 + lift, v_max_V)


class RunEngine:
    """Runs protocols (:class:`~ekstretch.engine.machine.Machine`) on an instrument.

    Args:
        camera, output, clock: the instrument (twin or hardware).
        settings: timing and fault tolerance.
        controller: the feedback law (``update(inp, Feedback)`` → (V1, V2)), called once per
            frame when the protocol asks for feedback.
        sinks: the run's :class:`~ekstretch.engine.sinks.SinkRunner`.
    """

    def __init__(self, camera: Camera, output: VoltageOutput, clock: Clock,
                 settings: EngineSettings, controller: Any, sinks: SinkRunner) -> None:
        self.camera, self.output, self.clock = camera, output, clock
        self.settings = settings
        self.controller = controller
        self.sinks = sinks
        self.virtual = isinstance(clock, VirtualClock)
        self._requests: queue.SimpleQueue[tuple[str, Any, Future, str]] = queue.SimpleQueue()
        self._seq = 0
        self.segment = 0
        self.paused = False
        self._t_pause = 0.0
        self.machine: Machine | None = None
        self.last_frame_doc: dict[str, Any] | None = None

    # ------------------------------------------------------------------ documents
    def emit(self, doc: dict[str, Any], final: bool = False) -> bool:
        """Number a document and hand it to the sinks (False: a critical sink is behind)."""
        doc["seq"] = self._seq
        self._seq += 1
        if final:
            self.sinks.put_final(doc)
            return True
        # on virtual time a full critical sink is waited for (the twin's clock stands still)
        return self.sinks.put(doc, VIRTUAL_SINK_WAIT_S if self.virtual else 0.0)

    # ------------------------------------------------------------------ live control
    def request(self, action: str, value: Any = None, source: str = "request") -> Future:
        """Queue a live control (any thread): 'pause', 'resume', 'stop', or a protocol control
        ('gain', 'voltage', …); ``source`` names who asked (logged in the control document).
        The future resolves to a message, or raises ControlError."""
        fut: Future = Future()
        self._requests.put((action, value, fut, source))
        return fut

    def _apply_requests(self, t_s: float, machine: Machine) -> str | None:
        stop = None
        while True:
            try:
                action, value, fut, source = self._requests.get_nowait()
            except queue.Empty:
                return stop
            accepted, msg = True, ""
            try:
                if action == "pause":
                    if not self.paused:
                        self.paused, self._t_pause = True, t_s
                    msg = "paused"
                elif action == "resume":
                    if self.paused:
                        self.paused = False
                        dt = max(t_s - self._t_pause, 0.0)
                        self._paused_s += dt
                        machine.shift_timers(dt)
                    msg = "resumed"
                elif action == "stop":
                    stop, msg = "stopped by user", "stopping"
                else:
                    msg = machine.apply_control(action, value)
                fut.set_result(msg)
            except ControlError as exc:
                accepted, msg = False, str(exc)
                fut.set_exception(exc)
            except Exception as exc:  # noqa: BLE001 - a bad request must not stop the loop
                accepted, msg = False, f"{type(exc).__name__}: {exc}"
                fut.set_exception(ControlError(msg))
            self.emit(documents.make("control", t_s, action=action,
                                     value=documents.json_safe(value), source=source,
                                     accepted=accepted, message=msg))

    # ------------------------------------------------------------------ the loop
    def run(self, machine: Machine, until_s: float | None = None,
            max_frames: int | None = None) -> RunResult:
        """Run ``machine`` until it stops, ``until_s`` (clock time), ``max_frames`` or a fault;
        outputs at 0 V on every exit."""
        st = self.settings
        self.machine = machine
        self._paused_s = 0.0
        res = RunResult("completed")
        cp = np.empty(4096)
        n = 0
        overruns = 0
        timeout = st.watchdog_frames * st.frame_s
        stop_after: str | None = None
        v_max = float(self.output.v_max_V)
        ctrl = self.controller
        sinks = self.sinks
        started = False
        closed_loop = False
        deferred = False  # a decide whose after_write has not run
        switch = sys.getswitchinterval()
        try:
            # a sink thread holding the GIL delays the loop by at most this much
            sys.setswitchinterval(SWITCH_INTERVAL_S)
            keep_freed_memory()
            with terminating_signals(), collections_at_safe_points():
                machine.warmup()
                roi = machine.initial_roi()
                if roi is not None:
                    self.camera.set_roi(*roi)
                self.camera.start_sequence()
                res.t_start_s = self.clock.now()
                while True:
                    if max_frames is not None and n >= max_frames:
                        res.stop_reason = "completed"
                        break
                    if until_s is not None and self.clock.now() >= until_s:
                        res.stop_reason = "duration"
                        break
                    try:
                        frame = self.camera.next_frame(timeout)
                    except CameraTimeout as exc:
                        if res.rearms >= st.camera_rearms:
                            raise
                        res.rearms += 1
                        _safe_zero(self.output)
                        self.emit(documents.make(
                            "event", self.clock.now(), name="camera_rearm",
                            data={"rearm": res.rearms, "of": st.camera_rearms,
                                  "error": str(exc)}))
                        rearm = getattr(self.camera, "rearm", None)
                        if callable(rearm):
                            rearm()
                        else:
                            self.camera.stop_sequence()
                            self.camera.start_sequence()
                        continue
                    sinks.hold()  # until the voltages are written (engine.sinks: the gate)
                    if self.virtual:
                        sinks.park()  # the twin's time stands still (engine.sinks: the gate)
                    w0 = time.perf_counter()
                    t = frame.t_exposure_end_s
                    if not started:
                        machine.start(t)
                        started = True
                    stop_req = self._apply_requests(t, machine)
                    if stop_req:
                        stop_after = stop_req
                    if self.paused:
                        if machine.state in machine.IDLE_STATES:
                            obs = Observation(False, status="paused")
                            cmd = Command(voltages=(0.0, 0.0))
                        else:
                            obs = machine.observe(frame)
                            cmd = machine.hold(frame, obs)
                        state = "paused"
                    else:
                        state = str(machine.state)  # the state the frame was taken in
                        obs = machine.observe(frame)
                        cmd = machine.decide(frame, obs)
                        deferred = True
                    if cmd.feedback is not None:
                        fb = cmd.feedback
                        if not closed_loop:  # voltages it did not choose were applied
                            ctrl.reset()
                            closed_loop = True
                        inp = control_input(frame, obs, st.frame_s, st.timing, st.processing_s)
                        v1, v2 = ctrl.update(inp, fb)
                        v1, v2 = feedforward(v1, v2, fb, v_max)
                    else:
                        v1, v2 = cmd.voltages  # type: ignore[misc]
                        closed_loop = False
                    w1 = time.perf_counter()
                    proc_s = w1 - w0
                    if proc_s > st.frame_s:
                        overruns += 1
                        res.overruns += 1
                        if not self.virtual and overruns >= st.max_overruns:
                            res.stop_reason = "processing_overrun"
                            res.error = (f"processing took {proc_s * 1e3:.1f} ms > frame "
                                         f"{st.frame_s * 1e3:.1f} ms in {overruns} "
                                         "consecutive frames")
                            break
                    else:
                        overruns = 0
                    if self.virtual:
                        self.clock.sleep_until(max(self.clock.now(), frame.t_available_s))
                        self.clock.advance(st.processing_s)  # type: ignore[attr-defined]
                    if st.timing == "frame":
                        t_due = frame.t_exposure_end_s + st.frame_s
                        if not self.virtual:  # the sinks may work while the loop sleeps
                            sinks.expect_frame(time.perf_counter() + t_due - self.clock.now())
                            sinks.release()
                        self.clock.sleep_until(t_due)
                        if not self.virtual:
                            sinks.hold()
                        w1 = time.perf_counter()
                    self.output.write(v1, v2)
                    w2 = time.perf_counter()
                    sinks.release()
                    if not self.virtual:
                        sinks.expect_frame(w0 + st.frame_s)
                    t_written = self.clock.now()
                    path_us = (proc_s + (w2 - w1)) * 1e6
                    if n == cp.size:
                        cp = np.concatenate([cp, np.empty_like(cp)])
                    cp[n] = path_us
                    n += 1
                    # ---------------- off the control path from here on
                    deferred = False
                    machine.after_write()
                    ok = self._emit_frame(frame, obs, cmd, state, v1, v2, proc_s, path_us,
                                          machine, t_written)
                    if cmd.roi is not None and cmd.roi != frame.roi:
                        self.camera.set_roi(*cmd.roi)
                    collect_if_due()
                    if not ok:
                        res.stop_reason = "writer_behind"
                        res.error = (f"sink {self.sinks.behind!r} fell behind (its bounded "
                                     "queue is full); stopped safely")
                        break
                    failed = self.sinks.failed()
                    if failed:
                        res.stop_reason, res.error = "writer_error", failed
                        break
                    if cmd.stop:
                        res.stop_reason = cmd.reason or "completed"
                        break
                    if stop_after:
                        res.stop_reason = stop_after
                        break
        except CameraTimeout as exc:
            res.stop_reason, res.error = "camera_timeout", str(exc)
        except VoltageLimitError as exc:
            res.stop_reason, res.error = "voltage_limit", str(exc)
        except KeyboardInterrupt:
            res.stop_reason, res.error = "interrupted", "interrupted by Ctrl-C (SIGINT)"
        except Terminated as exc:
            res.stop_reason, res.error = "terminated", f"terminated by {exc.signal_name}"
        except Exception as exc:  # noqa: BLE001 - any fault must end safely, and be reported
            res.stop_reason, res.error = "error", f"{type(exc).__name__}: {exc}"
        finally:
            _safe_zero(self.output)
            sinks.expect_frame(math.inf)
            sinks.release()
            sys.setswitchinterval(switch)
            try:
                self.camera.stop_sequence()
            except Exception:  # noqa: BLE001 - already shutting down
                pass
        res.t_end_s = self.clock.now()
        res.frames = n
        res.control_path_us = cp[:n].copy()
        res.dropped_frames = int(getattr(self.camera, "dropped_frames", 0))
        res.paused_s = self._paused_s
        if deferred:  # the work a last frame deferred, its write not done (a fault)
            try:
                machine.after_write()
            except Exception as exc:  # noqa: BLE001 - the run is over; say what was lost
                res.error = res.error or f"after the last frame: {type(exc).__name__}: {exc}"
        for doc in machine.take_documents():  # transitions of the last frame, if any
            self.emit(doc, final=True)
        return res

    def _emit_frame(self, frame: Frame, obs: Observation, cmd: Command, state: str, v1: float,
                    v2: float, proc_s: float, path_us: float, machine: Machine,
                    t_written_s: float) -> bool:
        tid, tx, ty, te = _nearest_truth(frame.truth, obs)
        x0, y0, w, h = frame.roi
        doc = {
            "doc": "frame", "schema_version": documents.SCHEMA_VERSION,
            "t_s": frame.t_exposure_end_s, "frame": int(frame.frame_number),
            "t_available_s": frame.t_available_s, "t_written_s": t_written_s,
            "segment": self.segment, "state": state, "found": bool(obs.found),
            "track_status": obs.status, "track_flags": obs.flags,
            "x_um": obs.x_um, "y_um": obs.y_um, "extension_um": obs.extension_um,
            "intensity_adu": obs.intensity_adu, "V1_V": float(v1), "V2_V": float(v2),
            "molecule_id": int(machine.molecule_id), "roi_x0_px": int(x0), "roi_y0_px": int(y0),
            "roi_w_px": int(w), "roi_h_px": int(h), "processing_us": proc_s * 1e6,
            "control_path_us": path_us, "true_id": tid, "true_x_um": tx, "true_y_um": ty,
            "true_extension_um": te, "recording": bool(getattr(machine, "recording", False)),
            "exposure_s": frame.exposure_s,
            "delay_s": (self.settings.frame_s if self.settings.timing == "frame" else
                        frame.t_available_s - frame.t_exposure_end_s
                        + self.settings.processing_s),
            "image": frame.image, "measurement": obs.measurement, "truth": frame.truth,
        }
        if cmd.record:
            doc.update(cmd.record)
        self.last_frame_doc = doc
        ok = self.emit(doc)
        for d in machine.take_documents():
            ok = self.emit(d) and ok
        for d in cmd.docs:
            ok = self.emit(d) and ok
        return ok


def _nearest_truth(truth: Any, obs: Observation) -> tuple[int, float, float, float]:
    """Ground truth of the simulated object nearest to the measurement (twin only)."""
    if truth is None or not obs.found or len(truth.object_id) == 0:
        return -1, math.nan, math.nan, math.nan
    d2 = (truth.x_um - obs.x_um) ** 2 + (truth.y_um - obs.y_um) ** 2
    k = int(np.argmin(d2))
    return (int(truth.object_id[k]), float(truth.x_um[k]), float(truth.y_um[k]),
            float(truth.extension_um[k]))


def _safe_zero(output: VoltageOutput) -> None:
    """Zero the outputs, retrying once; never raises."""
    for _ in range(2):
        try:
            output.zero()
            return
        except Exception:  # noqa: BLE001 - keep trying to reach a safe state
            continue


