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
        """Outputs to 0 V and release devices (the camera too, if it can be closed)."""
        try:
            self.output.close()
        finally:
            close_camera = getattr(self.camera, "close", None)
            if callable(close_camera):
                close_camera()


BACKENDS = ("sim", "micromanager")
"""Backend names accepted by :func:`make_instrument` (and ``--backend``)."""


def make_instrument(settings: Settings, backend: str = "sim", **kwargs: Any) -> Instrument:
    """An instrument for a backend name.

    ``sim``: the twin on a virtual clock (``kwargs`` go to SimulatedMicroscope).
    ``micromanager``: real hardware from a hardware profile, ``hardware=`` a profile name
    (``twin``), a TOML path or a :class:`~ekstretch.hardware.profile.HardwareProfile`; the
    instrument runs on a wall clock.
    """
    if backend == "sim":
        from ekstretch.hardware.sim import SimCamera, SimVoltageOutput
        from ekstretch.physics.microscope import SimulatedMicroscope

        mic = SimulatedMicroscope(settings, **kwargs)
        cam = SimCamera(mic)
        out = SimVoltageOutput(mic)
        cam.set_exposure(settings.timing.exposure_s, settings.timing.frame_s)
        return Instrument(cam, out, mic.clock, mic)
    if backend == "micromanager":
        return _hardware_instrument(settings, kwargs.pop("hardware", None), **kwargs)
    raise ValueError(f"unknown backend {backend!r}; available: {', '.join(BACKENDS)}")


def _hardware_instrument(settings: Settings, hardware: Any, seed: int | None = None) -> Instrument:
    """Camera over pymmcore-plus and outputs over nidaqmx or Micro-Manager DA devices (or
    the twin through both paths).

    The outputs open first (at 0 V), so a camera that fails to open leaves them safe.
    """
    from ekstretch.clock import WallClock
    from ekstretch.hardware.micromanager import MMCamera, open_camera
    from ekstretch.hardware.profile import HardwareProfile, load_profile

    if hardware is None:
        raise ValueError("the micromanager backend needs a hardware profile "
                         "(--hardware PROFILE, e.g. --hardware twin)")
    prof = hardware if isinstance(hardware, HardwareProfile) else load_profile(hardware)
    clock = WallClock()
    out: Any
    if prof.is_twin:
        from ekstretch.hardware.twin_device import TWIN_CAMERA_LABEL, open_twin

        core, device, out = open_twin(settings, clock, seed=seed)
        pixel_um = settings.device.optics.pixel_um

        def diagnose() -> str | None:
            return None if device.error is None else f"twin: {device.error!r}"

        try:
            cam = MMCamera(core, TWIN_CAMERA_LABEL, pixel_um, clock, diagnose=diagnose,
                           release_core=False)
        except BaseException:
            out.close()
            raise
    else:
        from ekstretch.hardware.profile import open_output

        v_set = settings.device.electronics.v_max_V
        if v_set > prof.output.v_max_V:
            raise ValueError(
                f"device.electronics.v_max_V={v_set} V exceeds the hardware limit "
                f"output.v_max_V={prof.output.v_max_V} V of profile {prof.name!r}; set "
                f"device.electronics.v_max_V <= {prof.output.v_max_V} in --config"
            )
        out = open_output(prof.output)
        try:
            cam = open_camera(prof.camera, clock)
        except BaseException:
            out.close()
            raise
    cam.set_exposure(settings.timing.exposure_s, settings.timing.frame_s)
    return Instrument(cam, out, clock, None)
