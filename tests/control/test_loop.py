"""Frame loop: timing modes, records, and safe shutdown on every exit path."""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest

from ekstretch.clock import VirtualClock
from ekstretch.control.controllers import ProportionalController, proportional_voltages
from ekstretch.control.loop import (
    RECORD_COLUMNS,
    Command,
    FrameLoop,
    LoopSettings,
    Observation,
)
from ekstretch.hardware.base import CameraTimeout, Frame, VoltageLimitError, check_voltage


class FakeCamera:
    """Frames every frame_s on a virtual clock; optional fault after n frames."""

    def __init__(self, clock: VirtualClock, frame_s: float = 0.01, latency_s: float = 0.002,
                 fail_after: int | None = None) -> None:
        self.clock = clock
        self.frame_s = frame_s
        self.latency_s = latency_s
        self.fail_after = fail_after
        self.n = 0
        self.started = False
        self.stopped = False
        self.sensor_shape = (64, 64)
        self.pixel_um = 0.2
        self.roi = (0, 0, 64, 64)
        self.dropped_frames = 0

    def start_sequence(self) -> None:
        self.started = True
        self.t0 = self.clock.now()

    def stop_sequence(self) -> None:
        self.stopped = True

    def next_frame(self, timeout_s: float) -> Frame:
        if self.fail_after is not None and self.n >= self.fail_after:
            raise CameraTimeout(f"no frame within {timeout_s} s")
        t_end = self.t0 + (self.n + 1) * self.frame_s
        t_av = t_end + self.latency_s
        self.clock.sleep_until(t_av)
        f = Frame(np.zeros((4, 4), np.uint16), self.n, t_end, t_av, self.roi, 0.001)
        self.n += 1
        return f


class FakeOutput:
    """Records (time, V1, V2) of every write and zero."""

    def __init__(self, clock: VirtualClock, v_max: float = 200.0) -> None:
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


def _loop(fail_after=None, timing="asap", tracker=None, frame_s=0.01, processing_s=1e-4):
    clock = VirtualClock()
    cam = FakeCamera(clock, frame_s=frame_s, fail_after=fail_after)
    out = FakeOutput(clock)
    st = LoopSettings(frame_s=frame_s, timing=timing, processing_s=processing_s)
    trk = tracker or (lambda f: Observation(True, x_um=0.5, y_um=0.0))
    return FrameLoop(cam, out, clock, st, trk), cam, out


def constant_policy(frame, obs):
    return Command(25.0, 15.0, "hold")


def test_records_have_contract_columns_and_one_row_per_frame():
    loop, cam, out = _loop()
    res = loop.run(constant_policy, max_frames=20)
    cols = res.records.columns()
    assert tuple(cols) == RECORD_COLUMNS
    assert len(res.records) == 20 and res.frames == 20
    assert np.all(np.diff(cols["frame"]) == 1)
    np.testing.assert_allclose(np.diff(cols["t_s"]), 0.01)
    assert res.stop_reason == "completed"
    assert out.last == (0.0, 0.0)  # zeroed at the normal end
    assert cam.stopped


@pytest.mark.parametrize(("timing", "expected_delay"), [("asap", 0.002 + 1e-4), ("frame", 0.01)])
def test_timing_modes_set_when_voltages_act(timing, expected_delay):
    """asap: written at availability + processing; frame: exactly one frame after the
    frame's exposure ended."""
    loop, cam, out = _loop(timing=timing)
    res = loop.run(constant_policy, max_frames=5)
    t_end = res.records.columns()["t_s"]
    writes = [t for t, v1, v2 in out.log if (v1, v2) == (25.0, 15.0)]
    np.testing.assert_allclose(np.array(writes) - t_end, expected_delay, atol=1e-12)


def test_exception_mid_loop_zeroes_and_keeps_data():
    calls = {"n": 0}

    def tracker(frame):
        calls["n"] += 1
        if calls["n"] == 7:
            raise RuntimeError("tracker exploded")
        return Observation(True, x_um=0.1)

    loop, cam, out = _loop(tracker=tracker)
    res = loop.run(constant_policy, max_frames=50)
    assert res.stop_reason == "error"
    assert "tracker exploded" in res.error
    assert len(res.records) == 6  # the frames before the fault are kept
    assert out.last == (0.0, 0.0)


def test_keyboard_interrupt_zeroes():
    def policy(frame, obs):
        if frame.frame_number == 3:
            raise KeyboardInterrupt
        return Command(30.0, 30.0, "hold")

    loop, cam, out = _loop()
    res = loop.run(policy, max_frames=50)
    assert res.stop_reason == "interrupted"
    assert len(res.records) == 3
    assert out.last == (0.0, 0.0)


def test_sigterm_zeroes_and_restores_handler():
    before = signal.getsignal(signal.SIGTERM)

    def policy(frame, obs):
        if frame.frame_number == 4:
            os.kill(os.getpid(), signal.SIGTERM)
        return Command(30.0, 30.0, "hold")

    loop, cam, out = _loop()
    res = loop.run(policy, max_frames=50)
    assert res.stop_reason == "terminated"
    assert out.last == (0.0, 0.0)
    assert signal.getsignal(signal.SIGTERM) == before


def test_camera_timeout_is_the_watchdog():
    loop, cam, out = _loop(fail_after=5)
    res = loop.run(constant_policy, max_frames=50)
    assert res.stop_reason == "camera_timeout"
    assert len(res.records) == 5
    assert out.last == (0.0, 0.0)


def test_voltage_request_beyond_limits_stops_before_writing():
    def policy(frame, obs):
        return Command(250.0 if frame.frame_number == 2 else 20.0, 20.0, "hold")

    loop, cam, out = _loop()
    res = loop.run(policy, max_frames=50)
    assert res.stop_reason == "voltage_limit"
    assert "250" in res.error
    assert all(v1 <= 200 for _, v1, _ in out.log)
    assert out.last == (0.0, 0.0)


def _slow_tracker(frame):
    import time

    time.sleep(0.012)  # longer than the 10 ms frame, in wall time
    return Observation(True, x_um=0.0)


def test_processing_overrun_stops_on_a_wall_clock():
    from ekstretch.clock import WallClock

    clock = WallClock()
    cam = FakeCamera(clock, frame_s=0.01)
    out = FakeOutput(clock)
    loop = FrameLoop(cam, out, clock, LoopSettings(frame_s=0.01), _slow_tracker)
    res = loop.run(constant_policy, max_frames=50)
    assert res.stop_reason == "processing_overrun"
    assert res.frames == 2 and res.overruns == 3
    assert out.last == (0.0, 0.0)


def test_processing_overrun_is_counted_not_fatal_on_a_virtual_clock():
    loop, cam, out = _loop(tracker=_slow_tracker)
    res = loop.run(constant_policy, max_frames=5)
    assert res.stop_reason == "completed" and res.overruns == 5


def test_request_stop_from_another_thread():
    loop, cam, out = _loop()
    timer = threading.Timer(0.0, loop.request_stop, args=("stopped by user",))
    timer.start()
    timer.join()
    res = loop.run(constant_policy, max_frames=100)
    assert res.stop_reason == "stopped by user"
    assert out.last == (0.0, 0.0)


def test_proportional_law_and_clamping():
    assert proportional_voltages(1.0, 0.0, 20.0, 2.0, 200.0) == (22.0, 18.0)
    assert proportional_voltages(-1.0, 0.0, 20.0, 2.0, 200.0) == (18.0, 22.0)
    assert proportional_voltages(30.0, 0.0, 20.0, 2.0, 200.0) == (80.0, 0.0)  # V2 clamped at 0
    assert proportional_voltages(100.0, 0.0, 150.0, 13.3, 200.0) == (200.0, 0.0)
    assert proportional_voltages(3.0, 1.0, 20.0, 2.0, 200.0) == (24.0, 16.0)  # set-point
    c = ProportionalController(1.1, 20.0, 200.0)
    from ekstretch.control.controllers import ControlInput

    assert c.update(ControlInput(0.0, False, float("nan"), 0.0, 0.035)) == (20.0, 20.0)
    with pytest.raises(ValueError, match="vs_V"):
        ProportionalController(1.0, 250.0, 200.0)


def test_check_voltage_rejects_nan_negative_and_over_limit():
    for bad in (float("nan"), float("inf"), -0.1, 200.01):
        with pytest.raises(VoltageLimitError):
            check_voltage(bad, 200.0, "V1")
    assert check_voltage(200.0, 200.0, "V1") == 200.0


def test_loop_overhead_is_small():
    """Loop overhead per frame (excluding tracker and camera) stays far below 1 ms."""
    loop, cam, out = _loop()
    res = loop.run(constant_policy, max_frames=2000)
    assert np.median(res.overhead_us) < 200.0
