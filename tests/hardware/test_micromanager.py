"""MMCamera over the real pymmcore-plus code path (UniMMCore + pure-Python camera devices)."""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping

import numpy as np
import pytest

pytest.importorskip("pymmcore_plus")

from pymmcore_plus.experimental.unicore import CameraDevice  # noqa: E402

from ekstretch.clock import WallClock  # noqa: E402
from ekstretch.config import load_settings  # noqa: E402
from ekstretch.hardware.base import Camera, CameraTimeout, HardwareError  # noqa: E402
from ekstretch.hardware.micromanager import MMCamera  # noqa: E402
from ekstretch.hardware.twin_device import TWIN_CAMERA_LABEL, _quiet_core, open_twin  # noqa: E402

SENSOR = (64, 96)  # (height, width)


class CountingCamera(CameraDevice):
    """Frames every ``period_s``; pixel value = image index in the sequence; optional limit."""

    def __init__(self, period_s: float = 0.01, limit: int | None = None,
                 sensor: tuple[int, int] = SENSOR) -> None:
        self.period_s = period_s
        self.limit = limit
        self._sensor = sensor
        self._roi = (0, 0, sensor[1], sensor[0])
        self._exp = 5.0
        super().__init__()

    def get_exposure(self) -> float:
        return self._exp

    def set_exposure(self, exposure: float) -> None:
        self._exp = float(exposure)

    def get_readout_time(self) -> float:
        return 1.5

    def shape(self) -> tuple[int, int]:
        return (self._roi[3], self._roi[2])

    def dtype(self):
        return np.uint16

    def get_roi(self) -> tuple[int, int, int, int]:
        return self._roi

    def set_roi(self, x: int, y: int, width: int, height: int) -> None:
        self._roi = (x, y, width, height)

    def clear_roi(self) -> None:
        self._roi = (0, 0, self._sensor[1], self._sensor[0])

    def start_sequence(self, n, get_buffer) -> Iterator[Mapping]:
        i = 0
        t_next = time.perf_counter() + self.period_s
        while (n is None or i < n) and (self.limit is None or i < self.limit):
            time.sleep(max(0.0, t_next - time.perf_counter()))
            t_next += self.period_s
            buf = get_buffer(self.shape(), np.uint16)
            buf[:] = i
            yield {}
            i += 1


def make_camera(device: CountingCamera, buffer_mb: int | None = None) -> MMCamera:
    core = _quiet_core(__import__("pymmcore_plus.experimental.unicore",
                                  fromlist=["UniMMCore"]).UniMMCore)
    core.loadPyDevice("Cam", device)
    core.initializeDevice("Cam")
    if buffer_mb is not None:
        core.setCameraDevice("Cam")
        core.setCircularBufferMemoryFootprint(buffer_mb)
    return MMCamera(core, "Cam", 0.2, WallClock(), poll_s=1e-4, release_core=False)


def test_camera_protocol_geometry_and_exposure() -> None:
    cam = make_camera(CountingCamera())
    assert isinstance(cam, Camera)
    assert cam.sensor_shape == SENSOR and cam.roi == (0, 0, 96, 64) and cam.pixel_um == 0.2
    cam.set_exposure(0.004, 0.01)
    assert cam.exposure_s == pytest.approx(0.004)
    with pytest.raises(ValueError, match="exposure_s"):
        cam.set_exposure(0.02, 0.01)
    with pytest.raises(ValueError, match="inside the 96×64 sensor"):
        cam.set_roi(50, 0, 64, 64)


def test_newest_frame_numbers_timestamps_and_dropped() -> None:
    cam = make_camera(CountingCamera(period_s=0.01))
    cam.start_sequence()
    try:
        f1 = cam.next_frame(2.0)
        assert f1.image.shape == (64, 96) and f1.image.dtype == np.uint16
        assert int(f1.image[0, 0]) == f1.frame_number  # the core's ImageNumber
        assert f1.t_available_s <= cam.clock.now()
        assert f1.t_available_s - f1.t_exposure_end_s == pytest.approx(1.5e-3)
        assert f1.exposure_s == pytest.approx(0.005) and f1.truth is None
        time.sleep(0.25)  # ~25 frames pile up
        f2 = cam.next_frame(2.0)
        assert int(f2.image[0, 0]) == f2.frame_number
        assert f2.frame_number >= f1.frame_number + 8  # the newest, not the next
        assert cam.dropped_frames == f2.frame_number - f1.frame_number - 1
        f3 = cam.next_frame(2.0)
        assert f3.frame_number > f2.frame_number and f3.t_available_s > f2.t_available_s
    finally:
        cam.stop_sequence()


def test_timeout_raises_camera_timeout() -> None:
    cam = make_camera(CountingCamera(period_s=0.4))
    cam.start_sequence()
    try:
        with pytest.raises(CameraTimeout, match="no frame within 0.05 s"):
            cam.next_frame(0.05)
    finally:
        cam.stop_sequence()


def test_roi_change_restarts_sequence_and_numbers_keep_counting() -> None:
    cam = make_camera(CountingCamera(period_s=0.01))
    cam.start_sequence()
    try:
        f1 = cam.next_frame(2.0)
        cam.set_roi(8, 4, 32, 16)
        assert cam.running and cam.roi == (8, 4, 32, 16)
        f2 = cam.next_frame(2.0)
        assert f2.roi == (8, 4, 32, 16) and f2.image.shape == (16, 32)
        assert f2.frame_number > f1.frame_number
    finally:
        cam.stop_sequence()


def test_buffer_overflow_detected() -> None:
    cam = make_camera(CountingCamera(period_s=0.003, sensor=(512, 512)), buffer_mb=1)
    cam.start_sequence()
    try:
        f1 = cam.next_frame(2.0)
        time.sleep(0.2)  # 0.5 MiB frames into a 1 MiB buffer
        f2 = cam.next_frame(2.0)
        assert cam.buffer_overflows == 1
        assert cam.dropped_frames >= f2.frame_number - f1.frame_number - 1 > 0
    finally:
        cam.stop_sequence()


def test_sequence_that_stops_by_itself_is_an_error() -> None:
    cam = make_camera(CountingCamera(period_s=0.005, limit=3))
    cam.start_sequence()
    time.sleep(0.1)
    cam.next_frame(1.0)  # the newest of the three
    with pytest.raises(HardwareError, match="stopped by itself"):
        cam.next_frame(1.0)


def test_twin_device_real_time_frames_and_voltages() -> None:
    s = load_settings("bead190", overrides={"seed": 5})
    clock = WallClock()
    core, device, out = open_twin(s, clock)
    cam = MMCamera(core, TWIN_CAMERA_LABEL, s.device.optics.pixel_um, clock, release_core=False)
    assert cam.sensor_shape == (1200, 1200)
    cam.set_roi(536, 536, 128, 128)
    cam.set_exposure(s.timing.exposure_s, s.timing.frame_s)
    assert cam.readout_latency_s == 0.0  # read at sequence start
    cam.start_sequence()
    try:
        assert cam.readout_latency_s == pytest.approx(
            device.microscope.readout_s + device.microscope.transfer_s)
        frames = [cam.next_frame(2.0) for _ in range(12)]
        t_write = clock.now()
        out.write(30.0, 10.0)
        for _ in range(3):
            frames.append(cam.next_frame(2.0))
    finally:
        cam.stop_sequence()
        out.close()
    periods = np.diff([f.t_available_s for f in frames])
    assert np.median(periods) == pytest.approx(s.timing.frame_s, rel=0.2)
    assert all(f.image.shape == (128, 128) for f in frames)
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    # the write reached the twin at the time it was made
    assert device.microscope.voltages.at(t_write + 1e-3) == (30.0, 10.0)
    assert out.v == (0.0, 0.0)
    assert device.error is None


def test_twin_device_error_stops_sequence_with_reason(monkeypatch) -> None:
    s = load_settings("bead190", overrides={"seed": 5})
    clock = WallClock()
    core, device, out = open_twin(s, clock)

    def broken() -> None:
        raise RuntimeError("render exploded")

    cam = MMCamera(core, TWIN_CAMERA_LABEL, 0.18, clock, release_core=False,
                   diagnose=lambda: None if device.error is None else repr(device.error))
    monkeypatch.setattr(device.microscope, "next_frame", broken)
    cam.start_sequence()
    with pytest.raises(HardwareError, match="render exploded"):
        cam.next_frame(2.0)
    out.close()
