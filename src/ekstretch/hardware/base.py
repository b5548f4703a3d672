"""Hardware interfaces: a camera and a two-channel electrode voltage output.

Shaped after pymmcore-plus (sequence acquisition, ROI, exposure, newest frame with its
number and timestamp, dropped frames) and nidaqmx (a started analog-output task with
single-sample writes, zero at open and close). Backends: ``sim`` (the digital twin) here,
real devices in their own modules, imported lazily.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


class HardwareError(RuntimeError):
    """A device failed or refused a request."""


class CameraTimeout(HardwareError):
    """No frame arrived within the timeout."""


class VoltageLimitError(HardwareError, ValueError):
    """A requested electrode voltage lies outside the validated limits."""


@dataclass(frozen=True)
class Frame:
    """One camera frame.

    Attributes:
        image: 2-D uint16 array (rows = y, cols = x) of the current ROI.
        frame_number: running number since the sequence started (gaps = dropped frames).
        t_exposure_end_s: end of the exposure on the loop's clock, s.
        t_available_s: when the frame reached the host, s.
        roi: (x0, y0, width, height) in sensor pixels.
        exposure_s: exposure time, s.
        truth: simulator ground truth, or None on real hardware.
    """

    image: np.ndarray
    frame_number: int
    t_exposure_end_s: float
    t_available_s: float
    roi: tuple[int, int, int, int]
    exposure_s: float
    truth: Any = None


@runtime_checkable
class Camera(Protocol):
    """A camera in continuous (sequence) acquisition."""

    @property
    def sensor_shape(self) -> tuple[int, int]:
        """(height, width) of the full sensor, px."""
        ...

    @property
    def pixel_um(self) -> float:
        """Pixel size in the sample plane, µm."""
        ...

    @property
    def roi(self) -> tuple[int, int, int, int]:
        """Current ROI (x0, y0, width, height), sensor px."""
        ...

    @property
    def dropped_frames(self) -> int:
        """Frames lost since the sequence started."""
        ...

    def set_roi(self, x0: int, y0: int, width: int, height: int) -> None:
        """Set the ROI (stops a running sequence)."""
        ...

    def set_exposure(self, exposure_s: float, frame_s: float) -> None:
        """Set exposure and frame period, s."""
        ...

    def start_sequence(self) -> None:
        """Start continuous acquisition."""
        ...

    def stop_sequence(self) -> None:
        """Stop acquisition."""
        ...

    def next_frame(self, timeout_s: float) -> Frame:
        """The newest frame not yet returned; raises CameraTimeout after timeout_s."""
        ...


@runtime_checkable
class VoltageOutput(Protocol):
    """Two electrode voltages (V1 left, V2 right) through DAQ + amplifier."""

    @property
    def v_max_V(self) -> float:
        """Upper electrode voltage limit, V (the lower limit is 0 V)."""
        ...

    def write(self, v1: float, v2: float) -> None:
        """Set V1, V2 (V); raises VoltageLimitError before touching hardware if outside
        [0, v_max_V] or not finite."""
        ...

    def zero(self) -> None:
        """Both outputs to 0 V."""
        ...

    def close(self) -> None:
        """Zero the outputs and release the device."""
        ...


def check_voltage(v: float, v_max_V: float, name: str) -> float:
    """Validate one electrode voltage request, V; returns it as float."""
    v = float(v)
    if not np.isfinite(v) or v < 0.0 or v > v_max_V:
        raise VoltageLimitError(f"{name}={v} V is outside the allowed range [0, {v_max_V}] V")
    return v
