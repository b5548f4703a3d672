"""Building the instrument a protocol runs on: the twin (default) or real hardware."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ekstretch.clock import Clock
from ekstretch.config import Settings
from ekstretch.hardware.base import Camera, VoltageOutput


@dataclass
class Instrument:
    """Camera, outputs and the clock they share; ``microscope`` is the twin (or None)."""

    camera: Camera
    output: VoltageOutput
    clock: Clock
    microscope: Any = None

    def close(self) -> None:
        """Outputs to 0 V and release devices."""
        self.output.close()


def make_instrument(settings: Settings, backend: str = "sim", **kwargs: Any) -> Instrument:
    """An instrument for a backend name ('sim'; real backends live in their own modules)."""
    if backend == "sim":
        from ekstretch.hardware.sim import SimCamera, SimVoltageOutput
        from ekstretch.physics.microscope import SimulatedMicroscope

        mic = SimulatedMicroscope(settings, **kwargs)
        cam = SimCamera(mic)
        out = SimVoltageOutput(mic)
        cam.set_exposure(settings.timing.exposure_s, settings.timing.frame_s)
        return Instrument(cam, out, mic.clock, mic)
    raise ValueError(f"unknown backend {backend!r}; available: sim")
