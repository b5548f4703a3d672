"""Micro-Manager cameras through pymmcore-plus (≥ 0.18): the Camera protocol.

:class:`MMCamera` runs any Micro-Manager camera in continuous sequence acquisition and hands
the control loop the newest frame it has not yet returned. Frame numbers come from the
``ImageNumber`` metadata, arrival times from ``ElapsedTime-ms`` (both set by the core), so:

* frames the loop did not pick up before a newer one arrived are *dropped* — counted from the
  gaps in the image numbers, whatever the cause (slow loop, circular-buffer overflow);
* frames lost inside the core are counted on their own: every frame in the circular buffer
  is popped, so a gap between two consecutively popped image numbers means the core lost
  them (the C++ core clears a full buffer and carries on in continuous acquisition, so
  ``isBufferOverflowed()`` alone rarely sees it): :attr:`MMCamera.buffer_overflows` counts
  such events, :attr:`MMCamera.frames_lost_in_buffer` the frames;
* ``t_available_s`` = sequence start on the loop's clock + ``ElapsedTime-ms``;
  ``t_exposure_end_s`` = ``t_available_s`` − readout latency (the profile's ``readout_s``,
  else the camera's ``ReadoutTime`` property, else 0).

ROI modes. Search needs the full field, tracking a small ROI, and a camera cannot change its
ROI while a sequence runs: a hardware ROI change stops and restarts the sequence (tens of ms
and a lost frame or two, measured by ``ekstretch hardware check``). In ``roi_mode =
"software"`` (the profile default) the camera's ROI stays fixed (the *search field*, default
the whole sensor) and :meth:`MMCamera.set_roi` only chooses the crop handed to the loop: no
restart, no lost frame. A request outside the search field grows the hardware ROI (one
restart, logged). Frames carry the crop's ``roi`` in sensor px either way.

Pixel types: 8- and 16-bit monochrome; 8-bit frames are widened to uint16.

A stall (:class:`~ekstretch.hardware.base.CameraTimeout`, or :class:`SequenceStopped` when
the sequence stopped by itself) is recoverable with :meth:`MMCamera.rearm`.

Works with ``CMMCorePlus`` (C++ device adapters from a configuration file or loaded directly)
and with ``UniMMCore`` (pure-Python devices such as the twin's camera,
:mod:`ekstretch.hardware.twin_device`). pymmcore-plus is imported only when a camera opens.
Cameras that own their core release it on :meth:`MMCamera.close` and, if never closed, at
interpreter exit (stop, unload, detach the core's callback: a C++ notification reaching a
finalising interpreter would abort it with "FATAL: exception not rethrown").

The frame period: ``set_exposure(exposure_s, frame_s)`` sets the camera's exposure, the
``Interval-ms`` property where the camera has one, and the interval of the continuous
acquisition; cameras that ignore both run at their own rate (≈ exposure + readout), which
``ekstretch hardware check`` measures.
"""

from __future__ import annotations

import atexit
import logging
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ekstretch.clock import Clock
from ekstretch.hardware.base import CameraTimeout, Frame, HardwareError

log = logging.getLogger(__name__)

_KW_INTERVAL = "Interval-ms"
_KW_READOUT = "ReadoutTime"
RoiMode = Literal["software", "hardware"]
ROI_MODES = ("software", "hardware")

_OPEN: weakref.WeakSet[MMCamera] = weakref.WeakSet()


@atexit.register
def _close_open_cameras() -> None:
    """Release cameras never closed, before the interpreter finalises (no abort at exit)."""
    for cam in list(_OPEN):
        try:
            cam.close()
        except Exception:  # noqa: BLE001 - exiting; nothing else to do
            log.debug("closing camera at exit failed", exc_info=True)


class SequenceStopped(CameraTimeout):
    """The camera's sequence acquisition stopped by itself (a stall; :meth:`MMCamera.rearm`
    restarts it)."""


Rect = tuple[int, int, int, int]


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
        roi_mode: ``hardware`` (set_roi sets the camera's ROI: a sequence restart) or
            ``software`` (a fixed hardware ROI, ``search_roi``, cropped in software).
        search_roi: the hardware ROI of the software mode (default: the whole sensor).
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
        roi_mode: RoiMode = "hardware",
        search_roi: Rect | None = None,
    ) -> None:
        if not pixel_um > 0:
            raise ValueError(f"pixel_um must be > 0, got {pixel_um}")
        if roi_mode not in ROI_MODES:
            raise ValueError(f"roi_mode={roi_mode!r}; allowed: {', '.join(ROI_MODES)}")
        self.core = core
        self.label = label
        self._pixel_um = float(pixel_um)
        self.clock = clock
        self._readout_cfg = readout_s
        self.poll_s = float(poll_s)
        self._diagnose = diagnose
        self._release_core = release_core
        self._closed = False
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
        self._last_popped = -1
        self._latency_s = 0.0
        self._overflow_seen = False
        self.dropped_frames_total = 0
        self.buffer_overflows = 0
        self.frames_lost_in_buffer = 0
        self.frames_returned = 0
        self.rearms = 0
        self.hardware_roi_changes = 0
        self.software_roi_changes = 0
        self._roi_mode: RoiMode = "hardware"
        self._hw_roi: Rect = (0, 0, self._sensor[1], self._sensor[0])
        self._sw_roi: Rect = self._hw_roi
        self._search_roi: Rect | None = None
        if release_core:
            _OPEN.add(self)
        self.set_roi_mode(roi_mode, search_roi)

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
    def roi(self) -> Rect:
        """Current ROI (x0, y0, width, height), sensor px: the region frames carry."""
        if self._roi_mode == "software":
            return self._sw_roi
        x, y, w, h = self.core.getROI(self.label)
        return (int(x), int(y), int(w), int(h))

    @property
    def hardware_roi(self) -> Rect:
        """The camera's own ROI (x0, y0, width, height), sensor px."""
        x, y, w, h = self.core.getROI(self.label)
        return (int(x), int(y), int(w), int(h))

    @property
    def roi_mode(self) -> RoiMode:
        """``software`` (fixed hardware ROI, crops) or ``hardware``."""
        return self._roi_mode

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
    def _check_rect(self, rect: Rect, name: str) -> Rect:
        x0, y0, width, height = (int(v) for v in rect)
        h, w = self._sensor
        if width <= 0 or height <= 0 or x0 < 0 or y0 < 0 or x0 + width > w or y0 + height > h:
            raise ValueError(
                f"{name} (x0={x0}, y0={y0}, w={width}, h={height}) must lie inside the "
                f"{w}×{h} sensor"
            )
        return (x0, y0, width, height)

    def set_roi_mode(self, mode: RoiMode, search_roi: Rect | None = None) -> None:
        """Switch the ROI mode; ``software`` sets the hardware ROI to ``search_roi``
        (default: the whole sensor), restarting a running sequence if that changes it.

        The current ROI is kept if it lies inside the search field (else the ROI becomes
        the search field).
        """
        if mode not in ROI_MODES:
            raise ValueError(f"roi_mode={mode!r}; allowed: {', '.join(ROI_MODES)}")
        current = self.roi
        if mode == "software":
            h, w = self._sensor
            field = self._check_rect(search_roi or self._search_roi or (0, 0, w, h),
                                     "search_roi")
            self._search_roi = field
            self._roi_mode = "software"
            self._sw_roi = current if _inside(current, field) else field
            self._set_hardware_roi(field)
        else:
            self._roi_mode = "hardware"
            self._set_hardware_roi(current)

    def set_roi(self, x0: int, y0: int, width: int, height: int) -> None:
        """Set the ROI, sensor px.

        Hardware mode: the camera's ROI (a running sequence is restarted with it). Software
        mode: the crop of the running sequence's frames (no restart) when it lies inside the
        hardware ROI; otherwise the hardware ROI grows to cover it (one restart).

        Raises:
            ValueError: the ROI does not lie inside the sensor.
        """
        rect = self._check_rect((x0, y0, width, height), "ROI")
        if self._roi_mode == "software":
            if _inside(rect, self._hw_roi):
                self._sw_roi = rect
                self.software_roi_changes += 1
                return
            grown = _union(self._hw_roi, rect)
            log.warning("camera %r: ROI %s outside the hardware ROI %s; growing it to %s "
                        "(a sequence restart)", self.label, rect, self._hw_roi, grown)
            self._sw_roi = rect
            self._set_hardware_roi(grown)
            return
        self._set_hardware_roi(rect)

    def _set_hardware_roi(self, rect: Rect) -> None:
        if rect == self.hardware_roi:
            self._hw_roi = rect
            return
        was_running = self._running
        if was_running:
            self.stop_sequence()
        self.core.setROI(self.label, *rect)
        self._hw_roi = self.hardware_roi
        self.hardware_roi_changes += 1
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

    def _check_pixel_type(self) -> None:
        core = self.core
        comps = int(core.getNumberOfComponents())
        bpp = int(core.getBytesPerPixel())
        if comps != 1 or bpp not in (1, 2):
            raise HardwareError(
                f"camera {self.label!r}: {bpp} bytes per pixel × {comps} components is not "
                "supported; set an 8- or 16-bit monochrome pixel type (e.g. camera.properties."
                "PixelType = \"16bit\")"
            )

    # ------------------------------------------------------------------ acquisition
    def start_sequence(self) -> None:
        """Start continuous acquisition (frame numbers keep counting across sequences).

        Raises:
            HardwareError: an unsupported pixel type (colour, 32-bit).
        """
        core = self.core
        if core.isSequenceRunning():
            core.stopSequenceAcquisition()
        self._check_pixel_type()
        self._latency_s = self._camera_latency_s()
        self._base = self._next_number
        self._last_raw = -1
        self._last_popped = -1
        self._overflow_seen = False
        core.startContinuousSequenceAcquisition(self._frame_s * 1e3)
        self._t0 = self.clock.now()
        self._running = True

    def stop_sequence(self) -> None:
        """Stop acquisition (frames not yet picked up are discarded)."""
        if self.core.isSequenceRunning():
            self.core.stopSequenceAcquisition()
        self._running = False

    def rearm(self) -> None:
        """Recover from a stall: stop the sequence (if it still runs) and start it again.

        Frame numbers keep counting after the last returned frame; frames the camera never
        delivered during the stall are not counted as dropped (they are unknown), so the
        first frame after a re-arm adds no drops. Counted in :attr:`rearms`.
        """
        self.rearms += 1
        log.warning("camera %r: re-arming the sequence (re-arm %d)", self.label, self.rearms)
        self.stop_sequence()
        self.start_sequence()

    def next_frame(self, timeout_s: float) -> Frame:
        """The newest frame not yet returned; older unreturned frames count as dropped.

        Starts a sequence if none is running.

        Raises:
            CameraTimeout: no new frame within timeout_s.
            SequenceStopped: the camera's sequence stopped by itself (a CameraTimeout).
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
                raise SequenceStopped(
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
        lost = 0
        while core.getRemainingImageCount() > 0:
            try:
                img, md = core.popNextImageAndMD()
            except (IndexError, RuntimeError):  # emptied in between
                break
            popped = _int(md.get("ImageNumber"), self._last_popped + 1)
            lost += max(popped - self._last_popped - 1, 0)
            self._last_popped = popped
        t_pick = self.clock.now()
        flag = bool(core.isBufferOverflowed())
        if lost > 0 or (flag and not self._overflow_seen):
            self.frames_lost_in_buffer += lost
            self.buffer_overflows += 1
            log.warning("camera %r: circular buffer overflow; %d frame(s) lost in the core",
                        self.label, lost)
        self._overflow_seen = flag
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
        image, roi = self._crop(meta, img)
        self.frames_returned += 1
        return Frame(
            image=image,
            frame_number=number,
            t_exposure_end_s=t_avail - self._latency_s,
            t_available_s=t_avail,
            roi=roi,
            exposure_s=self._exposure_s,
            truth=None,
        )

    def _crop(self, meta: dict[str, Any], img: np.ndarray) -> tuple[np.ndarray, Rect]:
        """The frame's image (uint16) and ROI in sensor px; the software crop if any."""
        x = _int(meta.get("ROI-X-start"), None)
        y = _int(meta.get("ROI-Y-start"), None)
        if x is None or y is None:
            x, y = self._hw_roi[:2]
        full = (x, y, int(img.shape[1]), int(img.shape[0]))
        if self._roi_mode == "software" and _inside(self._sw_roi, full):
            sx, sy, sw, sh = self._sw_roi
            img = img[sy - y:sy - y + sh, sx - x:sx - x + sw]
            full = self._sw_roi
        if img.dtype == np.uint16:
            return np.ascontiguousarray(img), full
        if img.dtype == np.uint8:
            return img.astype(np.uint16), full
        raise HardwareError(f"camera {self.label!r}: frames of dtype {img.dtype} are not "
                            "supported (8- or 16-bit monochrome only)")

    def close(self) -> None:
        """Stop acquisition and release the camera's core (idempotent)."""
        if self._closed:
            return
        self._closed = True
        _OPEN.discard(self)
        try:
            self.stop_sequence()
        finally:
            if self._release_core:
                release_core(self.core)


def release_core(core: Any) -> None:
    """Unload a core's devices and detach pymmcore-plus's callback from the C++ core.

    The callback goes last: a notification the core still sends after the unload would
    otherwise reach Python while the interpreter finalises and abort it ("FATAL: exception
    not rethrown").
    """
    try:
        core.unloadAllDevices()
    except Exception:  # noqa: BLE001 - releasing on exit; nothing left to do
        log.debug("unloadAllDevices failed", exc_info=True)
    try:
        import pymmcore

        if isinstance(core, pymmcore.CMMCore):
            pymmcore.CMMCore.registerCallback(core, None)
    except Exception:  # noqa: BLE001
        log.debug("detaching the core callback failed", exc_info=True)


def _inside(a: Rect, b: Rect) -> bool:
    """Whether rectangle a lies inside rectangle b."""
    return a[0] >= b[0] and a[1] >= b[1] and a[0] + a[2] <= b[0] + b[2] \
        and a[1] + a[3] <= b[1] + b[3]


def _union(a: Rect, b: Rect) -> Rect:
    """The bounding box of two rectangles."""
    x0, y0 = min(a[0], b[0]), min(a[1], b[1])
    x1, y1 = max(a[0] + a[2], b[0] + b[2]), max(a[1] + a[3], b[1] + b[3])
    return (x0, y0, x1 - x0, y1 - y0)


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

    Loads the Micro-Manager configuration (or the ``adapter``'s ``device``) into a
    ``CMMCorePlus``, selects the camera, sets the profile's device properties, circular
    buffer and ROI mode, and finds the pixel size. The core is released again if any of
    this fails.

    Raises:
        HardwareError: pymmcore-plus missing, configuration or adapter missing or failing
            to load, unknown camera label, or no pixel size.
    """
    from ekstretch.hardware.profile import adapter_search_path

    try:
        from pymmcore_plus import CMMCorePlus
    except ImportError as exc:
        raise HardwareError(
            "Micro-Manager cameras need the Python package 'pymmcore-plus' (>= 0.18), which "
            "is not installed: pip install 'ekstretch[hardware]'"
        ) from exc
    cfg = Path(profile.config) if profile.config is not None else None
    if cfg is not None and not cfg.is_file():
        raise HardwareError(f"camera.config: Micro-Manager configuration not found: {cfg}")
    mm_path = adapter_search_path(profile.micromanager_path)
    core = _quiet_core(CMMCorePlus, mm_path)
    try:
        label = _load_camera(core, profile, cfg)
        return _camera_on_core(core, profile, clock, label)
    except BaseException:
        release_core(core)
        raise


def _quiet_core(cls: type, mm_path: str | None) -> Any:
    """A core searching adapters in mm_path (None: pymmcore-plus's discovery, which logs an
    error when it finds no installation; the load that follows says what is missing)."""
    logger = logging.getLogger("pymmcore-plus")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        return cls(mm_path=mm_path) if mm_path else cls()
    finally:
        logger.setLevel(level)


def _adapter_hint(core: Any) -> str:
    paths = list(core.getDeviceAdapterSearchPaths())
    return (f"device adapters searched in {paths or 'no folder'}; set micromanager_path in "
            "the profile or the MICROMANAGER_PATH environment variable, or run `mmcore "
            "install` (the DemoCamera adapter builds with ../shared/tools/"
            "build-mm-demo-adapter DIR)")


def _load_camera(core: Any, profile: Any, cfg: Path | None) -> str:
    """Load the configuration or the adapter's device; the camera's label."""
    if cfg is not None:
        try:
            core.loadSystemConfiguration(str(cfg))
        except Exception as exc:  # noqa: BLE001 - pymmcore raises plain RuntimeError/OSError
            raise HardwareError(
                f"cannot load Micro-Manager configuration {cfg}: {exc} ({_adapter_hint(core)})"
            ) from exc
        return str(profile.label or core.getCameraDevice())
    label = str(profile.label or "Camera")
    try:
        core.loadDevice(label, profile.adapter, profile.device)
        core.initializeDevice(label)
    except Exception as exc:  # noqa: BLE001
        raise HardwareError(
            f"camera: cannot load device {profile.device!r} from adapter {profile.adapter!r}: "
            f"{exc} ({_adapter_hint(core)})"
        ) from exc
    return label


def _camera_on_core(core: Any, profile: Any, clock: Clock, label: str | None = None) -> MMCamera:
    """Select, configure and wrap the profile's camera on an opened core."""
    label = label or profile.label or core.getCameraDevice()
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
    core.setCameraDevice(label)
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
    try:
        return MMCamera(core, label, pixel_um, clock, readout_s=profile.readout_s,
                        roi_mode=profile.roi_mode, search_roi=profile.search_roi)
    except ValueError as exc:
        raise HardwareError(f"camera.search_roi: {exc}") from exc


def _camera_type() -> Any:
    from pymmcore_plus import DeviceType

    return DeviceType.Camera
