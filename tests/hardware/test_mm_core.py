"""MMCamera on the real C++ core: pymmcore-plus CMMCorePlus + Micro-Manager's DemoCamera DCam."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pymmcore_plus")

from ekstretch.clock import WallClock  # noqa: E402
from ekstretch.hardware.base import Camera, CameraTimeout, HardwareError  # noqa: E402
from ekstretch.hardware.micromanager import MMCamera, SequenceStopped, open_camera  # noqa: E402
from ekstretch.hardware.profile import load_profile  # noqa: E402

SIDE = 256  # DCam sensor side used here (OnCameraCCDXSize/YSize), px


def dcam_core(adapter_dir: Path, pixel_type: str = "16bit", side: int = SIDE) -> object:
    from pymmcore_plus import CMMCorePlus

    core = CMMCorePlus(mm_path=str(adapter_dir))
    core.loadDevice("Cam", "DemoCamera", "DCam")
    core.initializeDevice("Cam")
    core.setProperty("Cam", "OnCameraCCDXSize", side)
    core.setProperty("Cam", "OnCameraCCDYSize", side)
    core.setProperty("Cam", "PixelType", pixel_type)
    core.setCameraDevice("Cam")
    core.setCircularBufferMemoryFootprint(16)  # MiB; (re)initialised at every sequence start
    return core


@pytest.fixture
def make_cam(mm_demo_dir: Path) -> Iterator:
    """Factory of MMCameras on DCam; every one is closed (devices unloaded) afterwards."""
    made: list[MMCamera] = []

    def make(pixel_type: str = "16bit", **kw) -> MMCamera:
        core = dcam_core(mm_demo_dir, pixel_type)
        cam = MMCamera(core, "Cam", 0.2, WallClock(), poll_s=1e-4, **kw)
        made.append(cam)
        return cam

    yield make
    for cam in made:
        cam.close()
        assert list(cam.core.getLoadedDevices()) == ["Core"]


def spy_restarts(cam: MMCamera) -> list[str]:
    """Record the core's sequence stops/starts (to see whether an ROI change restarts)."""
    calls: list[str] = []
    core = cam.core
    stop, start = core.stopSequenceAcquisition, core.startContinuousSequenceAcquisition

    def spy_stop(*a):
        calls.append("stop")
        return stop(*a)

    def spy_start(*a):
        calls.append("start")
        return start(*a)

    core.stopSequenceAcquisition = spy_stop
    core.startContinuousSequenceAcquisition = spy_start
    return calls


@pytest.mark.parametrize(("pixel_type", "top"), [("8bit", 255), ("16bit", 4095)])
def test_sequence_newest_frame_metadata_and_drops(make_cam, pixel_type: str, top: int) -> None:
    cam = make_cam(pixel_type)
    if pixel_type == "16bit":
        cam.core.setProperty("Cam", "BitDepth", 12)
    assert isinstance(cam, Camera)
    assert cam.sensor_shape == (SIDE, SIDE) and cam.roi == (0, 0, SIDE, SIDE)
    cam.set_exposure(0.005, 0.005)
    cam.start_sequence()
    f1 = cam.next_frame(2.0)
    assert f1.image.dtype == np.uint16 and f1.image.shape == (SIDE, SIDE)
    assert 0 < int(f1.image.max()) <= top  # 8-bit widened, 12-bit in 16-bit words
    assert f1.roi == (0, 0, SIDE, SIDE) and f1.exposure_s == pytest.approx(0.005)
    assert f1.t_available_s <= cam.clock.now()
    time.sleep(0.15)  # DCam sleeps ≥ 5 ms per frame: ≥ 10 frames pile up in the C++ buffer
    f2 = cam.next_frame(2.0)
    assert f2.frame_number >= f1.frame_number + 5  # the newest, not the next one
    # every number not returned counts as dropped (numbers start at 0)
    assert cam.dropped_frames == f2.frame_number + 1 - cam.frames_returned
    assert cam.dropped_frames >= f2.frame_number - f1.frame_number - 1
    assert cam.buffer_overflows == 0 and cam.frames_lost_in_buffer == 0
    # ElapsedTime-ms: one frame per ≥ exposure (DCam waits the exposure for each frame)
    period = (f2.t_available_s - f1.t_available_s) / (f2.frame_number - f1.frame_number)
    assert 0.0045 <= period < 0.06
    f3 = cam.next_frame(2.0)
    assert f3.frame_number > f2.frame_number and f3.t_available_s > f2.t_available_s


def test_exposure_change_with_running_sequence(make_cam) -> None:
    cam = make_cam("8bit")
    cam.set_exposure(0.002, 0.002)
    cam.start_sequence()
    cam.next_frame(2.0)
    cam.set_exposure(0.04, 0.04)  # restarts the running sequence
    assert cam.running and cam.exposure_s == pytest.approx(0.04)
    frames = [cam.next_frame(2.0) for _ in range(4)]
    dt = np.diff([f.t_available_s for f in frames]) / np.diff([f.frame_number for f in frames])
    assert np.all(dt >= 0.038) and frames[-1].exposure_s == pytest.approx(0.04)


def test_buffer_overflow_in_the_core_is_counted(make_cam) -> None:
    cam = make_cam("16bit")
    cam.core.setProperty("Cam", "FastImage", 1)
    cam.core.setCircularBufferMemoryFootprint(1)  # 1 MiB: 8 frames of 256² × 2 B
    cam.set_exposure(0.001, 0.001)
    cam.start_sequence()
    f1 = cam.next_frame(2.0)
    time.sleep(0.25)  # ~100 frames into 8 slots: the core clears the full buffer, goes on
    f2 = cam.next_frame(2.0)
    assert cam.buffer_overflows >= 1 and cam.frames_lost_in_buffer > 0
    assert cam.dropped_frames == f2.frame_number + 1 - cam.frames_returned
    assert f2.frame_number - f1.frame_number > 8  # more frames than slots went by
    assert cam.dropped_frames >= cam.frames_lost_in_buffer


def test_hardware_roi_restarts_and_frames_carry_it(make_cam) -> None:
    cam = make_cam("16bit", roi_mode="hardware")
    cam.set_exposure(0.005, 0.005)
    cam.start_sequence()
    f1 = cam.next_frame(2.0)
    calls = spy_restarts(cam)
    cam.set_roi(40, 24, 64, 32)
    assert calls == ["stop", "start"] and cam.running
    assert cam.roi == cam.hardware_roi == (40, 24, 64, 32)
    f2 = cam.next_frame(2.0)
    assert f2.roi == (40, 24, 64, 32) and f2.image.shape == (32, 64)
    assert f2.frame_number > f1.frame_number
    with pytest.raises(ValueError, match="inside the 256×256 sensor"):
        cam.set_roi(200, 0, 64, 64)


def test_software_roi_crops_without_restart(make_cam) -> None:
    cam = make_cam("16bit")  # roi_mode chosen below
    core = cam.core
    core.setProperty("Cam", "FastImage", 0)
    core.snapImage()  # DCam renders its image once ...
    full = core.getImage().astype(np.uint16)
    core.setProperty("Cam", "FastImage", 1)  # ... and sends that same image in the sequence
    cam.set_roi_mode("software")
    cam.set_exposure(0.003, 0.003)
    cam.start_sequence()
    f0 = cam.next_frame(2.0)
    assert np.array_equal(f0.image, full) and f0.roi == (0, 0, SIDE, SIDE)
    calls = spy_restarts(cam)
    for roi in [(40, 24, 64, 32), (100, 150, 48, 48), (0, 0, 16, 8)]:
        t = time.perf_counter()
        cam.set_roi(*roi)
        assert time.perf_counter() - t < 0.05  # no stop, no start: µs (ms under load)
        f = cam.next_frame(2.0)
        x, y, w, h = roi
        assert f.roi == roi == cam.roi and f.image.shape == (h, w)
        assert np.array_equal(f.image, full[y:y + h, x:x + w])  # the right pixels
    assert calls == [] and cam.hardware_roi == (0, 0, SIDE, SIDE)
    assert cam.software_roi_changes == 3 and cam.hardware_roi_changes == 0


def test_software_roi_outside_the_search_field_grows_it(make_cam) -> None:
    cam = make_cam("8bit", roi_mode="software", search_roi=(0, 0, 128, 128))
    assert cam.hardware_roi == cam.roi == (0, 0, 128, 128)
    cam.set_roi(16, 16, 32, 32)
    cam.start_sequence()
    assert cam.next_frame(2.0).roi == (16, 16, 32, 32)
    calls = spy_restarts(cam)
    cam.set_roi(150, 100, 40, 40)  # outside: one restart with the bounding box
    assert calls == ["stop", "start"] and cam.hardware_roi == (0, 0, 190, 140)
    f = cam.next_frame(2.0)
    assert f.roi == (150, 100, 40, 40) and f.image.shape == (40, 40)


def test_rearm_after_the_sequence_stops_underneath(make_cam) -> None:
    cam = make_cam("8bit")
    cam.set_exposure(0.004, 0.004)
    cam.start_sequence()
    for _ in range(3):
        last = cam.next_frame(2.0)
    cam.core.stopSequenceAcquisition()  # the camera stalls underneath the loop
    with pytest.raises(SequenceStopped, match="stopped by itself") as err:
        while True:  # frames still in the buffer come first
            last = cam.next_frame(0.5)
    assert isinstance(err.value, CameraTimeout)
    dropped = cam.dropped_frames
    cam.rearm()
    assert cam.rearms == 1 and cam.running
    frames = [cam.next_frame(2.0) for _ in range(3)]
    numbers = [f.frame_number for f in frames]
    assert numbers[0] > last.frame_number and numbers == sorted(set(numbers))
    # only frames the loop skipped after the re-arm count as dropped, not the stall
    assert cam.dropped_frames - dropped == numbers[-1] - last.frame_number - 3


def test_rearm_after_a_timeout(make_cam) -> None:
    cam = make_cam("8bit")
    cam.set_exposure(0.003, 0.003)
    cam.start_sequence()
    cam.next_frame(2.0)
    cam.core.setExposure("Cam", 300.0)  # frames now take 0.3 s: the loop times out
    with pytest.raises(CameraTimeout, match="no frame within 0.05 s"):
        for _ in range(10):
            cam.next_frame(0.05)
    cam.core.setExposure("Cam", 3.0)
    cam.rearm()
    f = cam.next_frame(2.0)
    assert f.image.shape == (SIDE, SIDE) and cam.running


def test_unsupported_pixel_type_refused(make_cam) -> None:
    cam = make_cam("32bitRGB")
    with pytest.raises(HardwareError, match="8- or 16-bit monochrome"):
        cam.start_sequence()
    assert not cam.running


def test_demo_profile_camera(mm_demo_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MICROMANAGER_PATH", str(mm_demo_dir))
    prof = load_profile("demo")
    cam = open_camera(prof.camera, WallClock())
    try:
        assert cam.roi_mode == "software" and cam.sensor_shape == (512, 512)
        assert cam.core.getProperty("Camera", "PixelType") == "16bit"
        cam.set_roi(200, 200, 64, 64)
        f = cam.next_frame(2.0)
        assert f.roi == (200, 200, 64, 64) and f.image.dtype == np.uint16
    finally:
        cam.close()
    monkeypatch.setenv("MICROMANAGER_PATH", str(mm_demo_dir / "nothing-here"))
    with pytest.raises(HardwareError, match="cannot load device 'DCam'.*MICROMANAGER_PATH"):
        open_camera(prof.camera, WallClock())


EXIT_SCRIPT = textwrap.dedent("""
    import sys
    from ekstretch.clock import WallClock
    from ekstretch.hardware.micromanager import open_camera
    from ekstretch.hardware.mm_output import MMVoltageOutput
    from ekstretch.hardware.profile import load_profile
    prof = load_profile("demo")
    out = MMVoltageOutput(prof.output)
    cam = open_camera(prof.camera, WallClock())
    cam.set_exposure(0.002, 0.002)
    cam.start_sequence()
    cam.next_frame(2.0)
    out.write(20.0, 10.0)
    how = sys.argv[1]
    if how == "close":
        cam.close()
        out.close()
    elif how == "raise":
        raise RuntimeError("the experiment crashed")
    elif how == "exit":
        sys.exit(3)
    # "running": the sequence still runs at the end of the script
""")


def test_clean_unload_on_every_exit_path(mm_demo_dir: Path) -> None:
    """No 'FATAL: exception not rethrown' abort at interpreter exit, whatever the exit."""
    env = {**os.environ, "MICROMANAGER_PATH": str(mm_demo_dir),
           "PYTHONPATH": os.pathsep.join(sys.path)}
    cases = {"close": 0, "running": 0, "raise": 1, "exit": 3}
    procs = {how: subprocess.Popen([sys.executable, "-c", EXIT_SCRIPT, how], env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for how in cases}
    errs = {}
    for how, proc in procs.items():
        _, errs[how] = proc.communicate(timeout=120)
        assert "FATAL" not in errs[how], (how, errs[how])
        assert proc.returncode == cases[how], (how, proc.returncode, errs[how])
    assert "RuntimeError: the experiment crashed" in errs["raise"]
