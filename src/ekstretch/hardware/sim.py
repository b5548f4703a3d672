"""Simulator backend: the Camera and VoltageOutput interfaces over the digital twin."""

from __future__ import annotations

from ekstretch.hardware.base import CameraTimeout, Frame, check_voltage
from ekstretch.physics.microscope import SimulatedMicroscope


class SimCamera:
    """The twin's camera. ``fail_after`` (frames) simulates a camera that stops delivering."""

    def __init__(self, microscope: SimulatedMicroscope, fail_after: int | None = None) -> None:
        self.mic = microscope
        self.fail_after = fail_after
        self._served = 0

    @property
    def sensor_shape(self) -> tuple[int, int]:
        """(height, width), px."""
        return self.mic.sensor_shape

    @property
    def pixel_um(self) -> float:
        """Sample-plane pixel size, µm."""
        return self.mic.pixel_um

    @property
    def roi(self) -> tuple[int, int, int, int]:
        """(x0, y0, width, height), sensor px."""
        return self.mic.roi

    @property
    def dropped_frames(self) -> int:
        """Frames superseded before the host read them."""
        return self.mic.dropped_frames

    def set_roi(self, x0: int, y0: int, width: int, height: int) -> None:
        """Set the ROI, sensor px."""
        self.mic.set_roi(x0, y0, width, height)

    def set_exposure(self, exposure_s: float, frame_s: float) -> None:
        """Set exposure and frame period, s."""
        self.mic.set_exposure(exposure_s, frame_s)

    def start_sequence(self) -> None:
        """Start acquisition at the clock's current time."""
        self.mic.start_sequence()

    def stop_sequence(self) -> None:
        """Stop acquisition."""
        self.mic.stop_sequence()

    def next_frame(self, timeout_s: float) -> Frame:
        """Advance the twin to the next frame; the virtual clock moves to its arrival."""
        if self.fail_after is not None and self._served >= self.fail_after:
            self.mic.clock.sleep_until(self.mic.clock.now() + timeout_s)
            raise CameraTimeout(f"no frame within {timeout_s:.3g} s (simulated camera fault)")
        fr = self.mic.next_frame()
        self._served += 1
        return Frame(fr.image, fr.frame_number, fr.t_end_s, fr.t_available_s, fr.roi,
                     fr.t_end_s - fr.t_start_s, fr.truth)


class SimVoltageOutput:
    """The twin's amplified DAQ outputs; writes act at the shared clock's current time."""

    def __init__(self, microscope: SimulatedMicroscope) -> None:
        self.mic = microscope
        self.v = (0.0, 0.0)
        self.writes = 0
        self.zero()

    @property
    def v_max_V(self) -> float:
        """Electrode limit, V."""
        return self.mic.amplifier.v_max_V

    def write(self, v1: float, v2: float) -> None:
        """Validate, then set the electrode voltages (V)."""
        a = check_voltage(v1, self.v_max_V, "V1")
        b = check_voltage(v2, self.v_max_V, "V2")
        self.mic.write_voltages(a, b)
        self.v = (a, b)
        self.writes += 1

    def zero(self) -> None:
        """Both electrodes to 0 V."""
        self.mic.write_voltages(0.0, 0.0)
        self.v = (0.0, 0.0)

    def close(self) -> None:
        """Zero (the twin has nothing to release)."""
        self.zero()
