"""The run engine: timing modes, documents, safe shutdown on every exit path, sinks that fall
behind, declared transitions, one controller call per frame."""

from __future__ import annotations

import enum
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from ekstretch.clock import VirtualClock, WallClock
from ekstretch.control.controllers import (
    ControlInput,
    ProportionalController,
    proportional_voltages,
)
from ekstretch.engine import Command, EngineSettings, Feedback, Machine, Observation, RunEngine
from ekstretch.engine.documents import FRAME_COLUMNS, serialisable
from ekstretch.engine.machine import ControlError, TransitionError
from ekstretch.engine.sinks import CallableSink, MemorySink, SinkRunner
from ekstretch.hardware.base import CameraTimeout, Frame, VoltageLimitError, check_voltage


class FakeCamera:
    """Frames every frame_s on a clock; optional timeouts after n frames."""

    def __init__(self, clock, frame_s: float = 0.01, latency_s: float = 0.002,
                 fail_after: int | None = None, fail_times: int = 10**9) -> None:
        self.clock, self.frame_s, self.latency_s = clock, frame_s, latency_s
        self.fail_after, self.fail_times = fail_after, fail_times
        self.n = 0
        self.failed = 0
        self.started = self.stopped = False
        self.sensor_shape = (64, 64)
        self.pixel_um = 0.2
        self.roi = (0, 0, 64, 64)
        self.dropped_frames = 0
        self.rearms = 0

    def set_roi(self, x0, y0, w, h) -> None:
        self.roi = (x0, y0, w, h)

    def start_sequence(self) -> None:
        self.started = True
        self.t0 = self.clock.now()

    def stop_sequence(self) -> None:
        self.stopped = True

    def rearm(self) -> None:
        self.rearms += 1

    def next_frame(self, timeout_s: float) -> Frame:
        if self.fail_after is not None and self.n >= self.fail_after \
                and self.failed < self.fail_times:
            self.failed += 1
            raise CameraTimeout(f"no frame within {timeout_s} s")
        t_end = self.t0 + (self.n + 1) * self.frame_s
        t_av = t_end + self.latency_s
        self.clock.sleep_until(t_av)
        f = Frame(np.zeros((4, 4), np.uint16), self.n, t_end, t_av, self.roi, 0.001)
        self.n += 1
        return f


class FakeOutput:
    """Records (time, V1, V2) of every write and zero."""

    def __init__(self, clock, v_max: float = 200.0) -> None:
        self.clock = clock
        self.v_max_V = v_max
        self.log: list[tuple[float, float, float]] = []

    def write(self, v1: float, v2: float) -> None:
        check_voltage(v1, self.v_max_V, "V1")
        check_voltage(v2, self.v_max_V, "V2")
        self.log.append((self.clock.now(), v1, v2))

    def zero(self) -> None:
        self.log.append((self.clock.now(), 0.0, 0.0))

    def close(self) -> None:
        self.zero()

    @property
    def last(self) -> tuple[float, float]:
        return self.log[-1][1:]


class S(enum.StrEnum):
    A = "a"
    B = "b"


class Scripted(Machine):
    """A two-state machine whose observe/decide are given as functions."""

    State = S
    TRANSITIONS = {S.A: frozenset({S.B}), S.B: frozenset()}
    initial = S.A

    def __init__(self, decide=None, observe=None) -> None:
        super().__init__()
        self._decide = decide or (lambda m, f, o: Command(voltages=(25.0, 15.0)))
        self._observe = observe or (lambda f: Observation(True, x_um=0.5, y_um=0.0))

    def observe(self, frame):
        return self._observe(frame)

    def decide(self, frame, obs):
        return self._decide(self, frame, obs)


class CountingController:
    """A proportional law that counts its calls per frame."""

    def __init__(self) -> None:
        self.inner = ProportionalController(2.0, 20.0, 200.0)
        self.v_max_V = 200.0
        self.calls: dict[float, int] = {}
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def update(self, inp, target=None):
        self.calls[inp.t_s] = self.calls.get(inp.t_s, 0) + 1
        return self.inner.update(inp, target)


def _engine(machine_fail_after=None, timing="asap", frame_s=0.01, clock=None, sinks=(),
            fail_times=10**9, rearms=3):
    clock = clock or VirtualClock()
    cam = FakeCamera(clock, frame_s=frame_s, fail_after=machine_fail_after,
                     fail_times=fail_times)
    out = FakeOutput(clock)
    mem = MemorySink()
    runner = SinkRunner([mem, *sinks])
    eng = RunEngine(cam, out, clock, EngineSettings(frame_s=frame_s, timing=timing,
                                                    processing_s=1e-4, camera_rearms=rearms),
                    CountingController(), runner)
    return eng, cam, out, mem, runner


def _run(eng, runner, machine, **kw):
    res = eng.run(machine, **kw)
    runner.close()
    return res


def test_frame_documents_have_the_contract_columns_and_one_per_frame():
    eng, cam, out, mem, runner = _engine()
    res = _run(eng, runner, Scripted(), max_frames=20)
    cols = mem.columns()
    assert set(FRAME_COLUMNS) <= set(cols)
    assert res.frames == 20 and len(cols["frame"]) == 20
    assert np.all(np.diff(cols["frame"]) == 1)
    np.testing.assert_allclose(np.diff(cols["t_s"]), 0.01)
    assert res.stop_reason == "completed"
    assert out.last == (0.0, 0.0) and cam.stopped
    # every logged document is valid JSON (null, not NaN)
    for d in mem.docs:
        json.dumps(serialisable(d), allow_nan=False)
    assert mem.docs[0]["doc"] == "transition" and mem.docs[0]["to_state"] == "a"


@pytest.mark.parametrize(("timing", "expected_delay"), [("asap", 0.002 + 1e-4), ("frame", 0.01)])
def test_timing_modes_set_when_voltages_act(timing, expected_delay):
    eng, cam, out, mem, runner = _engine(timing=timing)
    _run(eng, runner, Scripted(), max_frames=5)
    t_end = mem.columns()["t_s"]
    writes = [t for t, v1, v2 in out.log if (v1, v2) == (25.0, 15.0)]
    np.testing.assert_allclose(np.array(writes) - t_end, expected_delay, atol=1e-12)


def test_exception_mid_run_zeroes_and_keeps_the_frames_before():
    calls = {"n": 0}

    def observe(frame):
        calls["n"] += 1
        if calls["n"] == 7:
            raise RuntimeError("tracker exploded")
        return Observation(True, x_um=0.1)

    eng, cam, out, mem, runner = _engine()
    res = _run(eng, runner, Scripted(observe=observe), max_frames=50)
    assert res.stop_reason == "error" and "tracker exploded" in res.error
    assert len(mem.columns()["frame"]) == 6
    assert out.last == (0.0, 0.0)


def test_keyboard_interrupt_zeroes():
    def decide(m, frame, obs):
        if frame.frame_number == 3:
            raise KeyboardInterrupt
        return Command(voltages=(30.0, 30.0))

    eng, cam, out, mem, runner = _engine()
    res = _run(eng, runner, Scripted(decide), max_frames=50)
    assert res.stop_reason == "interrupted" and res.frames == 3
    assert out.last == (0.0, 0.0)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT])
def test_termination_signals_zero_and_restore_the_handlers(sig):
    from ekstretch.engine import signals

    before = signal.getsignal(sig)
    signals._State.raised = None

    def decide(m, frame, obs):
        if frame.frame_number == 4:
            os.kill(os.getpid(), sig)
        return Command(voltages=(30.0, 30.0))

    eng, cam, out, mem, runner = _engine()
    res = _run(eng, runner, Scripted(decide), max_frames=50)
    signals._State.raised = None
    assert res.stop_reason == "terminated" and signal.Signals(sig).name in res.error
    assert out.last == (0.0, 0.0)
    assert signal.getsignal(sig) == before


def test_camera_timeouts_are_re_armed_then_stop_the_run():
    eng, cam, out, mem, runner = _engine(machine_fail_after=5, fail_times=2)
    res = _run(eng, runner, Scripted(), max_frames=10)
    assert res.stop_reason == "completed" and res.rearms == 2 and cam.rearms == 2
    names = [d.get("name") for d in mem.docs if d["doc"] == "event"]
    assert names.count("camera_rearm") == 2
    eng, cam, out, mem, runner = _engine(machine_fail_after=5, rearms=3)
    res = _run(eng, runner, Scripted(), max_frames=50)
    assert res.stop_reason == "camera_timeout" and res.rearms == 3 and res.frames == 5
    assert out.last == (0.0, 0.0)


def test_voltage_request_beyond_limits_stops_before_writing():
    def decide(m, frame, obs):
        return Command(voltages=(250.0 if frame.frame_number == 2 else 20.0, 20.0))

    eng, cam, out, mem, runner = _engine()
    res = _run(eng, runner, Scripted(decide), max_frames=50)
    assert res.stop_reason == "voltage_limit" and "250" in res.error
    assert all(v1 <= 200 for _, v1, _ in out.log)
    assert out.last == (0.0, 0.0)


def _slow_observe(frame):
    time.sleep(0.012)  # longer than the 10 ms frame, in wall time
    return Observation(True, x_um=0.0)


def test_processing_overrun_stops_on_a_wall_clock_only():
    eng, cam, out, mem, runner = _engine(clock=WallClock())
    res = _run(eng, runner, Scripted(observe=_slow_observe), max_frames=50)
    assert res.stop_reason == "processing_overrun" and res.overruns == 3
    assert out.last == (0.0, 0.0)
    eng, cam, out, mem, runner = _engine()
    res = _run(eng, runner, Scripted(observe=_slow_observe), max_frames=5)
    assert res.stop_reason == "completed" and res.overruns == 5


def test_live_requests_from_another_thread():
    eng, cam, out, mem, runner = _engine()
    m = Scripted()
    m.apply_control = lambda action, value: (_ for _ in ()).throw(ControlError("no such"))
    bad = eng.request("gain", 3.0)
    stop = eng.request("stop")
    t = threading.Thread(target=lambda: None)
    t.start()
    t.join()
    res = _run(eng, runner, m, max_frames=100)
    assert res.stop_reason == "stopped by user" and res.frames == 1
    assert stop.result() == "stopping"
    with pytest.raises(ControlError):
        bad.result()
    ctl = [d for d in mem.docs if d["doc"] == "control"]
    assert [c["accepted"] for c in ctl] == [False, True]
    assert out.last == (0.0, 0.0)


def test_pause_holds_with_feedback_and_freezes_the_machine():
    def decide(m, frame, obs):
        if frame.frame_number == 10:
            m.go(S.B, frame.t_exposure_end_s, "ten frames")
        return Command(feedback=Feedback(20.0))

    class Holding(Scripted):
        def hold(self, frame, obs):
            return Command(feedback=Feedback(20.0))

    eng, cam, out, mem, runner = _engine()
    eng.request("pause")
    m = Holding(decide)
    res = _run(eng, runner, m, max_frames=30)
    assert res.frames == 30 and m.state == S.A  # frozen: no transition while paused
    assert set(mem.columns()["state"]) == {"paused"}
    assert all(c == 1 for c in eng.controller.calls.values())


def test_controller_is_called_once_per_feedback_frame_and_reset_after_open_loop():
    def decide(m, frame, obs):
        if frame.frame_number % 5 == 0:
            return Command(voltages=(10.0, 10.0))
        return Command(feedback=Feedback(20.0, setpoint_um=0.25, gain_V_per_um=4.0))

    eng, cam, out, mem, runner = _engine()
    _run(eng, runner, Scripted(decide), max_frames=20)
    ctrl = eng.controller
    assert len(ctrl.calls) == 16 and set(ctrl.calls.values()) == {1}
    assert ctrl.resets == 4  # feedback resumed after each open-loop frame
    cols = mem.columns()
    v1 = cols["V1_V"][cols["frame"] % 5 != 0]
    np.testing.assert_allclose(v1, 20.0 + 4.0 * (0.5 - 0.25))  # set-point and gain as inputs


def test_undeclared_transition_raises_and_stops_safely():
    def decide(m, frame, obs):
        if frame.frame_number == 2:
            m.go(S.B, frame.t_exposure_end_s, "declared")
        if frame.frame_number == 4:
            m.go(S.A, frame.t_exposure_end_s, "not declared")
        return Command(voltages=(20.0, 20.0))

    m = Scripted(decide)
    with pytest.raises(TransitionError):
        m.state = S.B
        m.go(S.A, 0.0, "not declared")
    eng, cam, out, mem, runner = _engine()
    res = _run(eng, runner, Scripted(decide), max_frames=20)
    assert res.stop_reason == "error" and "TransitionError" in res.error
    assert out.last == (0.0, 0.0)
    assert "a --> b" in Scripted.diagram()


def test_a_sink_that_falls_behind_stops_the_run_without_touching_frame_timing():
    """A critical sink sleeping 200 ms per document, on a wall clock (an instrument): the frame
    timing and the dropped frames are those of a run without it, and the run stops with
    writer_behind once its queue is full."""
    slow = CallableSink(lambda d: time.sleep(0.2), name="slow")
    eng, cam, out, mem, runner = _engine(sinks=[], clock=WallClock())
    ref = _run(eng, runner, Scripted(), max_frames=300)
    ref_t = mem.columns()["t_s"]
    clock = WallClock()
    cam = FakeCamera(clock)
    out = FakeOutput(clock)
    mem = MemorySink()
    slow.max_docs = 100
    runner = SinkRunner([mem, slow])
    eng = RunEngine(cam, out, clock, EngineSettings(frame_s=0.01, processing_s=1e-4),
                    CountingController(), runner)
    t0 = time.perf_counter()
    res = eng.run(Scripted(), max_frames=300)
    wall = time.perf_counter() - t0
    assert res.stop_reason == "writer_behind" and "slow" in res.error
    assert res.dropped_frames == ref.dropped_frames == 0
    n = res.frames
    deadline = time.monotonic() + 5
    while len(mem._rows) < n and time.monotonic() < deadline:
        time.sleep(0.01)  # the memory sink runs on its own thread
    # every frame came on its 10-ms tick, as without the slow sink
    t = mem.columns()["t_s"][:n]
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-9)
    np.testing.assert_allclose(np.diff(ref_t[:n]), 0.01, atol=1e-9)
    assert wall < 0.01 * n + 1.0  # the loop never waited on the sink (n ≈ 100 of 300)
    assert n < 200


def test_on_virtual_time_a_full_sink_is_waited_for_and_the_run_is_unchanged():
    """The twin's clock: a critical sink that is slower than the simulation throttles the run
    (the loop waits for room) instead of stopping it; every document arrives and the records
    are those of a run without the slow sink."""
    eng, cam, out, mem, runner = _engine(sinks=[])
    _run(eng, runner, Scripted(), max_frames=120)
    ref = mem.columns()
    seen: list[int] = []
    slow = CallableSink(lambda d: (time.sleep(0.002), seen.append(d["seq"])), name="slow")
    slow.max_docs = 10
    clock = VirtualClock()
    mem2 = MemorySink()
    runner2 = SinkRunner([mem2, slow])
    eng2 = RunEngine(FakeCamera(clock), FakeOutput(clock), clock,
                     EngineSettings(frame_s=0.01, processing_s=1e-4), CountingController(),
                     runner2)
    res = eng2.run(Scripted(), max_frames=120)
    runner2.close(10.0)
    assert res.stop_reason == "completed" and res.frames == 120
    assert seen == sorted(seen) and len(seen) >= 120
    got = mem2.columns()
    for k in ("t_s", "frame", "V1_V", "V2_V", "state"):
        np.testing.assert_array_equal(got[k], ref[k])
    assert out.last == (0.0, 0.0)
    threading.Thread(target=runner.close, daemon=True).start()


def test_a_lossy_sink_gets_every_non_frame_document():
    got: list[str] = []
    lossy = CallableSink(lambda d: (got.append(d["doc"]), time.sleep(0.01)), name="lossy",
                         critical=False)
    eng, cam, out, mem, runner = _engine(sinks=[lossy])
    eng.sinks._workers[1].max_docs = 5

    def decide(m, frame, obs):
        if frame.frame_number == 50:
            m.go(S.B, frame.t_exposure_end_s, "half way")
        return Command(voltages=(20.0, 20.0))

    res = _run(eng, runner, Scripted(decide), max_frames=100)
    assert res.stop_reason == "completed"
    assert got.count("transition") == 2
    stats = runner.stats()["lossy"]
    assert stats["dropped_documents"] > 0
    assert got.count("frame") + stats["dropped_documents"] == 100


def test_proportional_law_and_clamping():
    assert proportional_voltages(1.0, 0.0, 20.0, 2.0, 200.0) == (22.0, 18.0)
    assert proportional_voltages(-1.0, 0.0, 20.0, 2.0, 200.0) == (18.0, 22.0)
    assert proportional_voltages(30.0, 0.0, 20.0, 2.0, 200.0) == (80.0, 0.0)
    assert proportional_voltages(100.0, 0.0, 150.0, 13.3, 200.0) == (200.0, 0.0)
    assert proportional_voltages(3.0, 1.0, 20.0, 2.0, 200.0) == (24.0, 16.0)
    c = ProportionalController(1.1, 20.0, 200.0)
    assert c.update(ControlInput(0.0, False, float("nan"), 0.0, 0.035)) == (20.0, 20.0)
    with pytest.raises(ValueError, match="vs_V"):
        ProportionalController(1.0, 250.0, 200.0)


def test_check_voltage_rejects_nan_negative_and_over_limit():
    for bad in (float("nan"), float("inf"), -0.1, 200.01):
        with pytest.raises(VoltageLimitError):
            check_voltage(bad, 200.0, "V1")
    assert check_voltage(200.0, 200.0, "V1") == 200.0


def test_garbage_is_collected_only_at_the_safe_point_and_gc_restored_after():
    """No collection starts between frame in hand and voltages written (not even one a sink
    thread's allocations would trigger): automatic collection is off during the run, what
    existed before it is frozen, and the loop collects after each frame's write when due."""
    import gc

    import ekstretch.engine.engine as engine_mod

    events = []
    in_path = {"now": False}

    def observe(frame):
        in_path["now"] = True
        junk = [[i] for i in range(3000)]  # allocations well past the gen-0 threshold
        junk.append(junk)  # a cycle: only a collection frees it
        return Observation(True, x_um=0.1)

    def decide(m, frame, obs):
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        in_path["now"] = False
        return Command(voltages=(10.0, 10.0))

    def on_gc(phase, info):
        if phase == "start":
            events.append((in_path["now"], info["generation"]))

    was_enabled = gc.isenabled()
    calls = {"n": 0}
    real = engine_mod.collect_if_due

    def counting():
        calls["n"] += 1
        real()

    engine_mod.collect_if_due = counting
    gc.callbacks.append(on_gc)
    try:
        eng, cam, out, mem, runner = _engine()
        res = _run(eng, runner, Scripted(observe=observe, decide=decide), max_frames=40)
    finally:
        gc.callbacks.remove(on_gc)
        engine_mod.collect_if_due = real
    assert res.stop_reason == "completed" and calls["n"] == 40
    run_events = events
    assert len(run_events) >= 30  # the loop did collect (3000 allocations a frame)
    assert not any(during for during, _ in run_events)
    assert gc.isenabled() == was_enabled and gc.get_freeze_count() == 0


def test_after_write_runs_once_per_frame_after_the_voltages_are_written():
    """Work a machine defers from decide (e.g. the stretch protocol's check for another
    molecule) runs after the frame's write: the output already holds that frame's voltages."""
    eng, cam, out, mem, runner = _engine()
    seen: list[tuple[int, int]] = []

    class Deferring(Scripted):
        def decide(self, frame, obs):
            self.frame_n = frame.frame_number
            return Command(voltages=(10.0 + frame.frame_number, 5.0))

        def after_write(self):
            seen.append((self.frame_n, len(out.log)))
            assert out.last == (10.0 + self.frame_n, 5.0)

    _run(eng, runner, Deferring(), max_frames=12)
    assert [f for f, _ in seen] == list(range(12))
    assert [n for _, n in seen] == list(range(1, 13))  # one write before each call


class _Intervals:
    """Perf-counter intervals recorded by several threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[float, float]] = []

    def add(self, t0: float, t1: float) -> None:
        with self.lock:
            self.items.append((t0, t1))


def _gated_run(clock, work_s: float, pieces: int = 1, timing: str = "asap"):
    """A run whose machine spends ~0.3 ms per frame and records its observe → decide
    interval, and a sink that busy-works ``work_s`` per document in ``pieces`` pieces with a
    checkpoint between them, recording each piece."""
    from ekstretch.engine.sinks import checkpoint

    control, sink_work = _Intervals(), _Intervals()

    def busy(dt):
        t_end = time.perf_counter() + dt
        while time.perf_counter() < t_end:
            pass

    def work(doc):
        for _ in range(pieces):
            t0 = time.perf_counter()
            busy(work_s / pieces)
            sink_work.add(t0, time.perf_counter())
            checkpoint()

    class Timed(Scripted):
        def observe(self, frame):
            self._t0 = time.perf_counter()
            busy(3e-4)
            return Observation(True, x_um=0.5, y_um=0.0)

        def decide(self, frame, obs):
            control.add(self._t0, time.perf_counter())
            return Command(voltages=(20.0, 10.0))

    sink = CallableSink(work, name="work")
    runner = SinkRunner([sink])
    eng = RunEngine(FakeCamera(clock, frame_s=0.01), FakeOutput(clock), clock,
                    EngineSettings(frame_s=0.01, processing_s=1e-4, timing=timing),
                    CountingController(), runner)
    res = eng.run(Timed(), max_frames=150)
    t_end = time.perf_counter()
    assert runner.close(10.0)
    return res, control.items, sink_work.items, t_end


def _overlaps(control, work):
    return sum(1 for a0, a1 in control if any(b0 < a1 and b1 > a0 for b0, b1 in work))


def test_on_virtual_time_no_sink_work_overlaps_a_control_path():
    """The twin's clock: the engine waits for the sinks to reach the gate before it takes a
    frame in hand, and they wait there until its voltages are written — a sink doing 2 ms of
    work per document (in pieces, with checkpoints) never runs during a control path, and
    every document is still handled."""
    res, control, work, _ = _gated_run(VirtualClock(), 2e-3, pieces=4)
    assert res.stop_reason == "completed" and len(control) == 150
    assert len(work) >= 4 * 150  # every frame document (and the others) was handled
    assert _overlaps(control, work) == 0


def test_on_a_wall_clock_sinks_work_between_frames():
    """A wall clock (an instrument, 10-ms frames): a sink doing 12 ms of work per document
    (it falls behind) in 1-ms pieces starts no piece during a control path nor within the
    margin before the next frame, so its work lands in the idle time between frames. Without
    the checkpoints the same work overlaps most control paths."""
    from ekstretch.engine import sinks

    res, control, work, t_end = _gated_run(WallClock(), 12e-3, pieces=12)
    assert res.stop_reason == "completed" and len(control) == 150
    gated = _overlaps(control, work)
    real_cp = sinks.checkpoint
    try:
        sinks.checkpoint = lambda: None  # the pieces no longer wait
        # (the test's sink imported checkpoint by name at call time: rebind before the run)
        res2, control2, work2, _ = _gated_run(WallClock(), 12e-3, pieces=12)
    finally:
        sinks.checkpoint = real_cp
    ungated = _overlaps(control2, work2)
    # a piece may only overlap a frame when it was preempted or the frame came early: rare
    assert gated <= 15, gated
    assert ungated >= 100, ungated
    assert sum(w[0] < t_end for w in work) > 300  # ≈ 6 of the 10 ms between frames were used


def test_on_a_wall_clock_with_frame_timing_sinks_work_while_the_loop_sleeps():
    """Frame timing (the voltages written one frame period after the exposure): the loop sleeps
    ≈ 9 ms of each 10-ms frame before its write, with the gate open — the sinks work then, and
    stop before the write and the next frame."""
    res, control, work, t_end = _gated_run(WallClock(), 12e-3, pieces=12, timing="frame")
    assert res.stop_reason == "completed" and len(control) == 150
    assert _overlaps(control, work) <= 15
    assert sum(w[0] < t_end for w in work) > 300


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_memory_is_kept_so_big_buffers_stop_faulting_pages():
    """The kernel's own page-fault count: 20 cycles of allocating and touching sixteen 1-MiB
    buffers (frame images, chunks) and freeing them fault their pages in again each cycle with
    glibc's defaults (the freed heap is trimmed, returned to the kernel), and not at all once
    the run's allocator setting is on."""
    code = textwrap.dedent("""
        import resource, numpy as np
        from ekstretch.engine.engine import keep_freed_memory
        def faults():
            r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(20):
                bufs = [np.ones(2**17) for _ in range(16)]  # 16 × 1 MiB, every page touched
                del bufs
            return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0
        before = faults()
        assert keep_freed_memory() and keep_freed_memory()  # set once, idempotent
        faults()  # the heap grows once
        print(before, faults())
    """)
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env)
    before, after = map(int, out.stdout.split())
    assert before > 19 * 16 * 200  # ≈ 256 pages per buffer, every cycle after the first
    assert after < 100, (before, after)
