"""Fixtures of the dashboard tests: twin trap runs in a thread, a synthetic dataset, and a
headless Chromium driven by Playwright (skipped with a reason where there is none)."""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ekstretch import __version__
from ekstretch.config import load_settings
from ekstretch.control.controllers import ProportionalController
from ekstretch.protocols.backend import make_instrument
from ekstretch.tracking.calibration import Calibration


def truth_calibration(instrument, settings) -> Calibration:
    """The twin's true stagnation point and coefficients (no calibration run needed)."""
    from ekstretch.physics.microscope import SimulatedMicroscope

    mic = instrument.microscope or SimulatedMicroscope(settings, inflow=False)
    mu = abs(settings.object.mobility_um2_per_V_s)
    c = mic.field_coefficients
    return Calibration(
        stagnation_px=tuple(mic.stagnation_px), stagnation_sigma_px=(0.0, 0.0),
        pixel_um=mic.pixel_um, strain_rate_per_s_per_V=c.strain_rate_per_V * mu,
        drift_um_per_s_per_V=c.drift_per_V * mu, voltage_V=0.0, method="truth", n_tracks=0,
        timestamp="2026-01-01T00:00:00+00:00", software_version=__version__)


@dataclass
class TrapRig:
    """A trap run on the run engine, as the trap command runs it (an ExperimentRun writing a
    run folder), with any extra sinks; ``memory`` keeps the frame records and documents."""

    settings: Any
    instrument: Any
    calibration: Calibration
    controller: ProportionalController
    params: Any
    gain: float
    root: Path
    memory: Any = None
    engine: Any = None
    result: Any = None
    error: BaseException | None = None
    thread: threading.Thread | None = field(default=None, repr=False)
    bound: threading.Event = field(default_factory=threading.Event, repr=False)

    def run(self, *sinks: Any) -> Any:
        """Run the trap here (blocking); hubs among ``sinks`` are bound to the engine."""
        from ekstretch.commands.trap import trap_machine
        from ekstretch.engine.run import ExperimentRun
        from ekstretch.engine.sinks import MemorySink

        self.memory = MemorySink()
        s = self.settings
        plan = {"voltage_V": self.params.vs_V, "gain_V_per_um": self.gain,
                "hold_s": self.params.hold_s, "timing": "asap", "controller": "proportional"}
        with ExperimentRun.new(self.root, "trap", s, self.calibration, self.instrument,
                               self.controller, plan, "twin-test", None,
                               [self.memory, *sinks], force=True) as run:
            self.engine = run.engine
            for sink in sinks:
                if hasattr(sink, "bind"):
                    sink.bind(run.engine)
            self.bound.set()
            machine = trap_machine(self.instrument, s, self.calibration, self.params,
                                   self.gain)
            return run.run(machine)

    def start(self, *sinks: Any) -> TrapRig:
        """Run the trap in a background thread (returns once the engine exists)."""

        def target() -> None:
            try:
                self.result = self.run(*sinks)
            except BaseException as exc:  # noqa: BLE001 - reported by join()
                self.error = exc
            finally:
                self.bound.set()

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()
        assert self.bound.wait(60), "the run did not start"
        return self

    def join(self, timeout_s: float) -> Any:
        """Wait for the background run; its RunResult."""
        assert self.thread is not None
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), f"the run did not end within {timeout_s} s"
        if self.error is not None:
            raise self.error
        return self.result

    def records(self) -> dict[str, np.ndarray]:
        """The frame records by column (from the memory sink)."""
        return self.memory.columns()

    def controls(self) -> list[dict[str, Any]]:
        """The run's control documents."""
        return [d for d in self.memory.docs if d["doc"] == "control"]


def _make_rig(root: Path, hold_s=3.0, gain=1.1, vs=20.0, preset="bead190", seed=1,
              backend="sim") -> TrapRig:
    from ekstretch.commands.trap import trap_params

    s = load_settings(preset, overrides={"seed": seed})
    ins = (make_instrument(s) if backend == "sim"
           else make_instrument(s, "micromanager", hardware="twin"))
    cal = truth_calibration(ins, s)
    ctrl = ProportionalController(gain, vs, s.device.electronics.v_max_V)
    return TrapRig(s, ins, cal, ctrl, trap_params(s, vs, hold_s), gain, root)


@pytest.fixture(scope="session")
def _warm_jit(tmp_path_factory) -> None:
    """One short twin trap first, so numba's compilation (seconds with a cold cache) does not
    land in a timed run."""
    rig = _make_rig(tmp_path_factory.mktemp("warm") / "run", hold_s=0.2, seed=2)
    try:
        rig.run()
    finally:
        rig.instrument.close()


@pytest.fixture
def trap_rig(_warm_jit, tmp_path):
    """Factory: (hold_s, gain, vs, preset, seed, backend) → TrapRig (sim: virtual time;
    micromanager: the twin through pymmcore-plus on the wall clock)."""
    made: list[TrapRig] = []

    def make(**kwargs: Any) -> TrapRig:
        rig = _make_rig(tmp_path / f"run{len(made)}", **kwargs)
        made.append(rig)
        return rig

    yield make
    for rig in made:
        if rig.thread is not None and rig.thread.is_alive():
            if rig.engine is not None:
                rig.engine.request("stop")
            rig.thread.join(30.0)
        rig.instrument.close()


def make_dataset(root: Path, n_molecules: int = 2, n_frames: int = 12) -> Path:
    """A small stretch dataset written by the real dataset writer (synthetic molecules: a
    bright line that lengthens frame by frame); molecule 2 is flagged 'perturbed'."""
    import json

    from ekstretch.data.writer import DatasetWriter
    from ekstretch.engine import documents

    pixel_um, side = 0.5, 48
    root.mkdir(parents=True, exist_ok=True)
    w = DatasetWriter(root, pixel_um, 0.05, realtime=False)
    w(documents.make("start", 0.0, run_kind="stretch", seed=7, backend="sim",
                     settings={"object": {"name": "t4"}, "timing": {"frame_s": 0.05,
                                                                    "exposure_s": 0.05}},
                     calibration={"stagnation_px": [100.5, 80.5], "pixel_um": pixel_um},
                     software_version="test", hardware_profile=None,
                     plan={"duration_s": 60.0}, session=1, wall_time_iso="now"))
    yy, xx = np.mgrid[0:side, 0:side]
    for mid in range(1, n_molecules + 1):
        w(documents.make("molecule_start", 10.0 * mid, molecule_id=mid))
        for k in range(n_frames):
            half = 2 + k * 1.5  # px
            cx, cy = side / 2 + 3.0, side / 2 - 2.0
            img = 100 + 900 * np.exp(-((yy - cy) ** 2) / 2.0) * (np.abs(xx - cx) <= half)
            x0, y0 = 100 - side // 2, 80 - side // 2
            w({"doc": "frame", "t_s": 10.0 * mid + 0.05 * k, "frame": k, "segment": 0,
               "state": "stretch", "found": True, "track_status": "ok",
               "x_um": (x0 + cx - 100.0) * pixel_um, "y_um": (y0 + cy - 80.0) * pixel_um,
               "extension_um": 2 * half * pixel_um, "intensity_adu": 5e4,
               "V1_V": 50.0 + k, "V2_V": 50.0 - k, "molecule_id": mid, "roi_x0_px": x0,
               "roi_y0_px": y0, "roi_w_px": side, "roi_h_px": side, "recording": True,
               "image": img.astype(np.uint16)})
        w(documents.make("molecule_end", 10.0 * mid + 0.6, molecule_id=mid, row={
            "molecule_id": mid, "t_start_s": 10.0 * mid, "t_end_s": 10.0 * mid + 0.6,
            "max_extension_um": 2 * (2 + (n_frames - 1) * 1.5) * pixel_um,
            "extension_time_s": 0.3, "intensity_adu": 5e4, "outcome": "stretched",
            "flags": "" if mid == 1 else "perturbed", "n_frames": n_frames}))
    w(documents.make("stop", 30.0, stop_reason="duration", frames=n_frames * n_molecules))
    w.close()
    (root / "summary.json").write_text(json.dumps({"molecules": n_molecules,
                                                   "stop_reason": "duration"}))
    return root


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    """A synthetic two-molecule dataset folder."""
    return make_dataset(tmp_path / "run")


@pytest.fixture(scope="session")
def artifacts_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where screenshots go: $EKSTRETCH_TEST_ARTIFACTS, else pytest's kept tmp folder."""
    env = os.environ.get("EKSTRETCH_TEST_ARTIFACTS")
    path = Path(env) if env else tmp_path_factory.getbasetemp() / "dashboard-screenshots"
    path.mkdir(parents=True, exist_ok=True)
    return path


# ====================================================================== a fake run engine
class _FakeRefusal(ValueError):
    """What the fake protocol's apply_control raises (as the engine's ControlError would)."""


class FakeEngine:
    """A stand-in for the run engine (ENGINE_API.md) on the wall clock, for the hub's tests.

    A loop thread produces one frame every ``frame_s`` of wall time (a bead at a known place
    in a 64×64 image, V = Vs ± G·x), emits engine documents to the sinks through one bounded
    queue and thread per sink (frame documents are dropped for a non-critical sink whose
    queue is full, the others always delivered), applies ``request``s at the start of a frame
    (the Future resolved in the loop thread) and counts frames it was too late for, as a
    camera that keeps only the newest frame would drop them.
    """

    def __init__(self, sinks, frame_s=0.02, n_frames=None, gain=1.0, vs=20.0, v_max=200.0,
                 run_kind="trap", max_queue=64):
        import queue as _queue

        self.sinks, self.frame_s, self.n_frames = list(sinks), frame_s, n_frames
        self.gain, self.vs, self.v_max, self.run_kind = gain, vs, v_max, run_kind
        self.requests = _queue.SimpleQueue()
        self.queues = [_queue.Queue(max_queue) for _ in self.sinks]
        self.sink_dropped = [0] * len(self.sinks)
        self.dropped_frames = 0
        self.frames = 0
        self.paused = False
        self.state = "search"
        self.stop_reason = None
        self.seq = 0
        self.docs_out = []
        self._threads = []
        self.loop_thread = None
        self.loop_thread_id = None
        self.late_s = []

    # --------------------------------------------------------------- API
    def request(self, action, value=None, source="request"):
        from concurrent.futures import Future

        fut = Future()
        self.requests.put((action, value, fut))
        return fut

    def start(self):
        for sink, q in zip(self.sinks, self.queues, strict=True):
            t = threading.Thread(target=self._sink_loop, args=(sink, q), daemon=True)
            t.start()
            self._threads.append(t)
        self.loop_thread = threading.Thread(target=self._run, daemon=True)
        self.loop_thread.start()
        return self

    def join(self, timeout_s=30.0):
        self.loop_thread.join(timeout_s)
        assert not self.loop_thread.is_alive(), "the fake run did not end"
        for t in self._threads:
            t.join(timeout_s)

    # --------------------------------------------------------------- internals
    def _emit(self, doc):
        import queue as _queue

        self.seq += 1
        doc = {"schema_version": 1, "seq": self.seq, **doc}
        if doc["doc"] != "frame":
            self.docs_out.append(doc)
        for i, (sink, q) in enumerate(zip(self.sinks, self.queues, strict=True)):
            try:
                q.put_nowait(doc)
            except _queue.Full:
                if doc["doc"] == "frame" and not sink.critical:
                    self.sink_dropped[i] += 1
                else:
                    q.put(doc)

    @staticmethod
    def _sink_loop(sink, q):
        while True:
            doc = q.get()
            if doc is None:
                sink.close()
                return
            sink(doc)

    def _apply(self, action, value):
        if action == "pause":
            self.paused = True
        elif action == "resume":
            self.paused = False
        elif action == "gain":
            if not 0 <= value <= 100:
                raise _FakeRefusal(f"gain {value:g} V/µm is outside [0, 100] V/µm")
            self.gain = value
        elif action == "voltage":
            if not 0 <= value <= self.v_max:
                raise _FakeRefusal(f"voltage {value:g} V is outside [0, {self.v_max:g}] V "
                                   "(the amplifier limit)")
            self.vs = value
        elif action != "stop":
            raise _FakeRefusal(f"unknown action {action!r}")

    def _controls(self, t_s):
        import queue as _queue

        while True:
            try:
                action, value, fut = self.requests.get_nowait()
            except _queue.Empty:
                return
            try:
                self._apply(action, value)
            except _FakeRefusal as exc:
                self._emit({"doc": "control", "t_s": t_s, "action": action, "value": value,
                            "source": "dashboard", "accepted": False, "message": str(exc)})
                fut.set_exception(exc)
                continue
            self._emit({"doc": "control", "t_s": t_s, "action": action, "value": value,
                        "source": "dashboard", "accepted": True, "message": ""})
            fut.set_result(None)
            if action == "stop":
                self.stop_reason = "stopped by user"

    def _frame_doc(self, k, t_s):
        from types import SimpleNamespace

        x_um = 0.3 * np.sin(2 * np.pi * t_s)
        cx = 32.0 + x_um / 0.5
        yy, xx = np.mgrid[0:64, 0:64]
        img = (100 + 900 * np.exp(-((xx - cx) ** 2 + (yy - 30.0) ** 2) / 4.0)).astype(np.uint16)
        m = SimpleNamespace(found=True, x_px=100 + cx, y_px=50 + 30.0,
                            bbox=(100 + int(cx) - 3, 50 + 27, 7, 7), threshold=500.0)
        v1 = min(max(self.vs + self.gain * x_um, 0.0), self.v_max)
        v2 = min(max(self.vs - self.gain * x_um, 0.0), self.v_max)
        return {"doc": "frame", "stream": "frames", "t_s": t_s, "frame": k, "x_um": x_um,
                "y_um": 0.0, "extension_um": float("nan"), "intensity_adu": 5e4,
                "V1_V": v1, "V2_V": v2, "state": self.state, "molecule_id": -1,
                "found": True, "track_status": "found", "processing_us": 150.0,
                "control_path_us": 200.0, "roi_x0_px": 100, "roi_y0_px": 50,
                "roi_w_px": 64, "roi_h_px": 64, "image": img, "measurement": m}

    def _run(self):
        import time as _time

        self.loop_thread_id = threading.get_ident()
        self._emit({"doc": "start", "t_s": 0.0, "run_kind": self.run_kind, "seed": 1,
                    "settings": {"device": {"electronics": {"v_max_V": self.v_max},
                                            "optics": {"pixel_um": 0.5}},
                                 "control": {"gain_V_per_um": self.gain,
                                             "stretch_voltage_V": self.vs,
                                             "controller": "proportional"}},
                    "calibration": {"pixel_um": 0.5, "stagnation_px": [132.5, 80.5]},
                    "plan": {}, "session": 1, "backend": "fake"})
        t0 = _time.perf_counter()
        k = 0
        while self.stop_reason is None:
            due = t0 + k * self.frame_s
            now = _time.perf_counter()
            if now < due:
                _time.sleep(due - now)
                now = _time.perf_counter()
            late = now - due
            self.late_s.append(late)
            if late > self.frame_s:  # newer frames arrived meanwhile: keep the newest
                skip = int(late / self.frame_s)
                self.dropped_frames += skip
                k += skip
            t_s = k * self.frame_s
            self._controls(t_s)
            if self.stop_reason is not None:
                break
            if self.frames == 5 and not self.paused:
                self.state = "hold"
                self._emit({"doc": "transition", "t_s": t_s, "from_state": "search",
                            "to_state": "hold", "reason": "found", "molecule_id": -1})
            self._emit(self._frame_doc(k, t_s))
            self.frames += 1
            k += 1
            if self.n_frames is not None and self.frames >= self.n_frames:
                self.stop_reason = "completed"
        self._emit({"doc": "stop", "t_s": k * self.frame_s, "stop_reason": self.stop_reason,
                    "error": None, "frames": self.frames, "dropped_frames": self.dropped_frames,
                    "overruns": 0, "rearms": 0, "control_path_p999_ms": 0.2,
                    "control_path_max_ms": 0.3, "wall_s": _time.perf_counter() - t0})
        for q in self.queues:
            q.put(None)


@pytest.fixture
def fake_engine():
    """Factory: FakeEngine(sinks, ...) — stopped at teardown if still running."""
    made = []

    def make(*args, **kwargs):
        eng = FakeEngine(*args, **kwargs)
        made.append(eng)
        return eng

    yield make
    for eng in made:
        if eng.loop_thread is not None and eng.loop_thread.is_alive():
            eng.request("stop")
            eng.join(10)
