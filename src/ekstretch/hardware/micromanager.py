"""Micro-Manager cameras through pymmcore-plus (≥ 0.18): the Camera protocol.

:class:`MMCamera` runs any Micro-Manager camera in continuous sequence acquisition and hands
the control loop the newest frame it has not yet returned. Frame numbers come from the
``ImageNumber`` metadata, arrival times from ``ElapsedTime-ms`` (both set by the core), so:

* frames the loop did not pick up before a newer one arrived are *dropped* — counted from the
  gaps in the image numbers, whatever the cause (slow loop, circular-buffer overflow);
* a circular-buffer overflow is also counted on its own (:attr:`MMCamera.buffer_overflows`);
* ``t_available_s`` = sequence start on the loop's clock + ``ElapsedTime-ms``;
  ``t_exposure_end_s`` = ``t_available_s`` − readout latency (the profile's ``readout_s``,
  else the camera's ``ReadoutTime`` property, else 0).

Works with ``CMMCorePlus`` (C++ device adapters from a configuration file) and with
``UniMMCore`` (pure-Python devices such as the twin's camera,
:mod:`ekstretch.hardware.twin_device`). pymmcore-plus is imported only when a camera opens.

The frame period: ``set_exposure(exposure_s, frame_s)`` sets the camera's exposure, the
``Interval-ms`` property where the camera has one, and the interval of the continuous
acquisition; cameras that ignore both run at their own rate (≈ exposure + readout), which
``ekstretch hardware check`` measures.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ekstretch.clock import Clock
from ekstretch.hardware.base import CameraTimeout, Frame, HardwareError

log = logging.getLogger(__name__)

_KW_INTERVAL = "Interval-ms"
_KW_READOUT = "ReadoutTime"


class MMCamera:
    """A Micro-Manager camera in continuous acquisition (the Camera protocol).

    Args:
        core: a ``CMMCorePlus`` (or ``UniMMCore``) with the camera loaded and initialised.
        label: camera device label (made the core's current camera).
        pixel_um: pixel size in the sample plane, µm.
        clock: the control loop's clock (a wall clock); frame times are given on it.
        readout_s: exposure end → frame at the host, s (None: the camera's ``ReadoutTime``
            property, else 0).
        poll_s: polling interval while waiting for a frame, s.
        diagnose: optional callable giving the device's own error message (or None) when
            the sequence stops by itself.
        release_core: whether :meth:`close` unloads the core's devices (real hardware:
            yes, to release the camera; the twin's UniMMCore needs no release).
    """

    def __init__(
        self,
        core: Any,
        label: str,
        pixel_um: float,
        clock: Clock,
        readout_s: float | None = None,
        poll_s: float = 2e-4,
        diagnose: Callable[[], str | None] | None = None,
        release_core: bool = True,
    ) -> None:
        if not pixel_um > 0:
            raise ValueError(f"pixel_um must be > 0, got {pixel_um}")
        self.core = core
        self.label = label
        self._pixel_um = float(pixel_um)
        self.clock = clock
        self._readout_cfg = readout_s
        self.poll_s = float(poll_s)
        self._diagnose = diagnose
        self._release_core = release_core
        core.setCameraDevice(label)
        if core.isSequenceRunning():
            core.stopSequenceAcquisition()
        core.clearROI()
        self._sensor = (int(core.getImageHeight()), int(core.getImageWidth()))
        self._exposure_s = float(core.getExposure()) / 1e3
        self._frame_s = self._exposure_s
        self._running = False
        self._t0 = 0.0
        self._base = 0
        self._next_number = 0
        self._last_raw = -1
        self._latency_s = 0.0
        self._overflow_seen = False
        self.dropped_frames_total = 0
        self.buffer_overflows = 0
        self.frames_returned = 0

    # ------------------------------------------------------------------ properties
    @property
    def sensor_shape(self) -> tuple[int, int]:
        """(height, width) of the full sensor, px."""
        return self._sensor

    @property
    def pixel_um(self) -> float:
        """Pixel size in the sample plane, µm."""
        return self._pixel_um

    @property
    def roi(self) -> tuple[int, int, int, int]:
        """Current ROI (x0, y0, width, height), sensor px."""
        x, y, w, h = self.core.getROI(self.label)
        return (int(x), int(y), int(w), int(h))

    @property
    def dropped_frames(self) -> int:
        """Frames lost since the camera opened (gaps in the image numbers)."""
        return self.dropped_frames_total

    @property
    def exposure_s(self) -> float:
        """Exposure, s."""
        return self._exposure_s

    @property
    def frame_s(self) -> float:
        """Requested frame period, s."""
        return self._frame_s

    @property
    def readout_latency_s(self) -> float:
        """Exposure end → frame at the host used for ``t_exposure_end_s``, s."""
        return self._latency_s

    @property
    def running(self) -> bool:
        """Whether a sequence is running."""
        return self._running

    # ------------------------------------------------------------------ settings
    def set_roi(self, x0: int, y0: int, width: int, height: int) -> None:
        """Set the ROI, sensor px; a running sequence is restarted with it.

        Raises:
            ValueError: the ROI does not lie inside the sensor.
        """
        h, w = self._sensor
        if width <= 0 or height <= 0 or x0 < 0 or y0 < 0 or x0 + width > w or y0 + height > h:
            raise ValueError(
                f"ROI (x0={x0}, y0={y0}, w={width}, h={height}) must lie inside the "
                f"{w}×{h} sensor"
            )
        was_running = self._running
        if was_running:
            self.stop_sequence()
        self.core.setROI(self.label, int(x0), int(y0), int(width), int(height))
        if was_running:
            self.start_sequence()

    def set_exposure(self, exposure_s: float, frame_s: float) -> None:
        """Set exposure and frame period, s (0 < exposure ≤ frame); restarts a sequence."""
        if not (0 < exposure_s <= frame_s * (1 + 1e-9)):
            raise ValueError(f"need 0 < exposure_s ({exposure_s}) <= frame_s ({frame_s})")
        was_running = self._running
        if was_running:
            self.stop_sequence()
        self.core.setExposure(self.label, exposure_s * 1e3)
        if self._has_writable(_KW_INTERVAL):
            self.core.setProperty(self.label, _KW_INTERVAL, frame_s * 1e3)
        self._exposure_s = float(self.core.getExposure(self.label)) / 1e3
        self._frame_s = float(frame_s)
        if was_running:
            self.start_sequence()

    def _has_writable(self, prop: str) -> bool:
        core = self.core
        return bool(core.hasProperty(self.label, prop)
                    and not core.isPropertyReadOnly(self.label, prop))

    def _camera_latency_s(self) -> float:
        if self._readout_cfg is not None:
            return float(self._readout_cfg)
        if self.core.hasProperty(self.label, _KW_READOUT):
            try:
                return max(float(self.core.getProperty(self.label, _KW_READOUT)) / 1e3, 0.0)
            except (TypeError, ValueError):
                return 0.0
        return 0.0

    # ------------------------------------------------------------------ acquisition
    def start_sequence(self) -> None:
        """Start continuous acquisition (frame numbers keep counting across sequences)."""
        core = self.core
        if core.isSequenceRunning():
            core.stopSequenceAcquisition()
        self._latency_s = self._camera_latency_s()
        self._base = self._next_number
        self._last_raw = -1
        self._overflow_seen = False
        core.startContinuousSequenceAcquisition(self._frame_s * 1e3)
        self._t0 = self.clock.now()
        self._running = True

    def stop_sequence(self) -> None:
        """Stop acquisition (frames not yet picked up are discarded)."""
        if self.core.isSequenceRunning():
            self.core.stopSequenceAcquisition()
        self._running = False

    def next_frame(self, timeout_s: float) -> Frame:
        """The newest frame not yet returned; older unreturned frames count as dropped.

        Starts a sequence if none is running.

        Raises:
            CameraTimeout: no new frame within timeout_s.
            HardwareError: the camera's sequence stopped by itself.
        """
        if not self._running:
            self.start_sequence()
        deadline = time.perf_counter() + timeout_s
        while True:
            got = self._newest()
            if got is not None:
                return got
            if not self.core.isSequenceRunning():
                self._running = False
                why = self._diagnose() if self._diagnose is not None else None
                raise HardwareError(
                    f"camera {self.label!r}: the sequence acquisition stopped by itself "
                    f"({why or 'device error or buffer overflow with stop-on-overflow'})"
                )
            if time.perf_counter() >= deadline:
                raise CameraTimeout(
                    f"camera {self.label!r}: no frame within {timeout_s:.3g} s "
                    f"(exposure {self._exposure_s * 1e3:.3g} ms, frame "
                    f"{self._frame_s * 1e3:.3g} ms)"
                )
            time.sleep(self.poll_s)

    def _newest(self) -> Frame | None:
        """Pop every frame in the circular buffer; the newest as a Frame, or None."""
        core = self.core
        img: np.ndarray | None = None
        md: Any = None
        while core.getRemainingImageCount() > 0:
            try:
                img, md = core.popNextImageAndMD()
            except (IndexError, RuntimeError):  # emptied in between
                break
        t_pick = self.clock.now()
        if core.isBufferOverflowed() and not self._overflow_seen:
            self._overflow_seen = True
            self.buffer_overflows += 1
            log.warning("camera %r: circular buffer overflowed; frames lost", self.label)
        if img is None:
            return None
        meta = dict(md)
        raw = _int(meta.get("ImageNumber"), self._last_raw + 1)
        gap = raw - self._last_raw - 1
        if gap > 0:
            self.dropped_frames_total += gap
        self._last_raw = raw
        number = self._base + raw
        self._next_number = number + 1
        elapsed_ms = _float(meta.get("ElapsedTime-ms"))
        t_avail = self._t0 + elapsed_ms / 1e3 if elapsed_ms is not None else t_pick
        t_avail = min(t_avail, t_pick)
        x0, y0, w, h = self._roi_from(meta, img)
        self.frames_returned += 1
        return Frame(
            image=img,
            frame_number=number,
            t_exposure_end_s=t_avail - self._latency_s,
            t_available_s=t_avail,
            roi=(x0, y0, w, h),
            exposure_s=self._exposure_s,
            truth=None,
        )

    def _roi_from(self, meta: dict[str, Any], img: np.ndarray) -> tuple[int, int, int, int]:
        x = _int(meta.get("ROI-X-start"), None)
        y = _int(meta.get("ROI-Y-start"), None)
        if x is None or y is None:
            x, y, _, _ = self.roi
        return (x, y, int(img.shape[1]), int(img.shape[0]))

    def close(self) -> None:
        """Stop acquisition and release the camera's core."""
        try:
            self.stop_sequence()
        finally:
            if self._release_core:
                try:
                    self.core.unloadAllDevices()
                except Exception:  # noqa: BLE001 - releasing on exit; nothing left to do
                    log.debug("unloadAllDevices failed", exc_info=True)


def _int(v: Any, default: Any) -> Any:
    try:
        return int(float(v))
    except (TypeError, ValueError):
        return default


def _float(v: Any) -> float | None:
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def open_camera(profile: Any, clock: Clock) -> MMCamera:
    """Open the camera of a ``kind = "micromanager"`` camera profile.

    Loads the Micro-Manager configuration into a ``CMMCorePlus``, selects the camera, sets
    the profile's device properties and circular buffer, and finds the pixel size.

    Raises:
        HardwareError: pymmcore-plus missing, configuration missing or failing to load,
            unknown camera label, or no pixel size.
    """
    try:
        from pymmcore_plus import CMMCorePlus
    except ImportError as exc:
        raise HardwareError(
            "Micro-Manager cameras need the Python package 'pymmcore-plus' (>= 0.18), which "
            "is not installed: pip install 'ekstretch[hardware]'"
        ) from exc
    cfg = Path(profile.config)
    if not cfg.is_file():
        raise HardwareError(f"camera.config: Micro-Manager configuration not found: {cfg}")
    mm_path = str(profile.micromanager_path) if profile.micromanager_path else None
    core = CMMCorePlus(mm_path=mm_path)
    try:
        core.loadSystemConfiguration(str(cfg))
    except Exception as exc:  # noqa: BLE001 - pymmcore raises plain RuntimeError/OSError
        raise HardwareError(
            f"cannot load Micro-Manager configuration {cfg}: {exc} (device adapters searched "
            f"in {list(core.getDeviceAdapterSearchPaths())}; set camera.micromanager_path or "
            "run `mmcore install`)"
        ) from exc
    return _camera_on_core(core, profile, clock)


def _camera_on_core(core: Any, profile: Any, clock: Clock) -> MMCamera:
    """Select, configure and wrap the profile's camera on an opened core."""
    label = profile.label or core.getCameraDevice()
    cameras = list(core.getLoadedDevicesOfType(_camera_type()))
    if not label or label not in cameras:
        raise HardwareError(
            f"camera.label={label!r}: no such camera in the configuration; loaded cameras: "
            f"{cameras or 'none'}"
        )
    for name, value in profile.properties.items():
        try:
            core.setProperty(label, name, value)
        except Exception as exc:  # noqa: BLE001
            raise HardwareError(
                f"camera.properties.{name}={value!r}: Micro-Manager refused it: {exc}"
            ) from exc
    if profile.buffer_mb is not None:
        core.setCircularBufferMemoryFootprint(int(profile.buffer_mb))
    pixel_um = profile.sample_pixel_um
    if pixel_um is None:
        pixel_um = float(core.getPixelSizeUm())
        if not pixel_um > 0:
            raise HardwareError(
                "no pixel size: set camera.pixel_um (or sensor_pixel_um + magnification) in "
                "the profile, or define a pixel-size calibration in the Micro-Manager "
                "configuration"
            )
    return MMCamera(core, label, pixel_um, clock, readout_s=profile.readout_s)


def _camera_type() -> Any:
    from pymmcore_plus import DeviceType

    return DeviceType.Camera
