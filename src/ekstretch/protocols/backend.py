"""Building the instrument a protocol runs on: the twin (default) or real hardware.

Every instrument whose outputs are real-time (the twin's output card, NI-DAQ, Micro-Manager
DA) comes with a guardian (:mod:`ekstretch.hardware.guardian`), a separate process that
zeroes the outputs if this process dies without closing them; the twin on virtual time has
no electrodes to guard.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ekstretch.clock import Clock
from ekstretch.config import Settings
from ekstretch.hardware.base import Camera, VoltageOutput


@dataclass
class Instrument:
    """Camera, outputs and the clock they share; ``microscope`` is the twin (or None);
    ``guardian`` the process that zeroes the outputs if this one dies (or None)."""

    camera: Camera
    output: VoltageOutput
    clock: Clock
    microscope: Any = None
    guardian: Any = None
    run_dir: Path | None = None
    _closed: bool = field(default=False, repr=False)

    def close(self) -> None:
        """Outputs to 0 V and release devices (the camera too, if it can be closed), then
        stop the guardian — quietly if the 0 V succeeded, else after it zeroed the outputs
        itself. Idempotent."""
        if self._closed:
            return
        self._closed = True
        zeroed = False
        try:
            self.output.close()
            zeroed = True
        finally:
            try:
                close_camera = getattr(self.camera, "close", None)
                if callable(close_camera):
                    close_camera()
            finally:
                if self.guardian is not None:
                    self.guardian.stop(zero=not zeroed)


BACKENDS = ("sim", "micromanager")
"""Backend names accepted by :func:`make_instrument` (and ``--backend``)."""


OUTPUTS_LOG = "twin_outputs.jsonl"
"""The twin output card's log of every write, in the run folder."""
GUARDIAN_LOG = "guardian.jsonl"
"""The guardian's log (armed, stopped, parent_died with what it zeroed), in the run folder."""


def make_instrument(settings: Settings, backend: str = "sim", *,
                    run_dir: str | os.PathLike | None = None, guardian: bool = True,
                    on_guardian_event: Callable[[str, dict[str, Any]], None] | None = None,
                    **kwargs: Any) -> Instrument:
    """An instrument for a backend name.

    ``sim``: the twin on a virtual clock (``kwargs`` go to SimulatedMicroscope).
    ``micromanager``: real hardware from a hardware profile, ``hardware=`` a profile name
    (``twin``), a TOML path or a :class:`~ekstretch.hardware.profile.HardwareProfile`; the
    instrument runs on a wall clock, and its outputs are guarded by a guardian process
    (``guardian=False`` only for tests of the unguarded path).

    Args:
        run_dir: the run folder: the twin output card logs to ``twin_outputs.jsonl`` and the
            guardian to ``guardian.jsonl`` in it (None: no logs).
        on_guardian_event: called with ``(name, data)`` when the guardian dies during the run
            (``guardian_died``; it is restarted: ``guardian_restarted``).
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
        rd = None if run_dir is None else Path(run_dir)
        if rd is not None:
            rd.mkdir(parents=True, exist_ok=True)
        ins = _hardware_instrument(settings, kwargs.pop("hardware", None), run_dir=rd,
                                   **kwargs)
        if guardian:
            _guard(ins, rd, on_guardian_event)
        return ins
    raise ValueError(f"unknown backend {backend!r}; available: {', '.join(BACKENDS)}")


def _guard(ins: Instrument, run_dir: Path | None,
           on_event: Callable[[str, dict[str, Any]], None] | None) -> None:
    """Start the guardian of the instrument's outputs (before any nonzero write); an output
    that cannot be guarded closes the instrument and raises."""
    import time

    from ekstretch.hardware.base import HardwareError
    from ekstretch.hardware.guardian import Guardian

    spec_of = getattr(ins.output, "guardian_spec", None)
    try:
        if not callable(spec_of):
            raise HardwareError(f"{type(ins.output).__name__} gives no guardian_spec(): its "
                                "outputs cannot be guarded against a crash")
        t0 = time.perf_counter() - ins.clock.now()
        log = None if run_dir is None else run_dir / GUARDIAN_LOG
        try:
            ins.guardian = Guardian([spec_of()], log, t0, on_event=on_event).start()
        except (RuntimeError, ValueError) as exc:
            raise HardwareError(f"cannot start the output guardian: {exc}") from exc
    except BaseException:
        ins.close()
        raise


def _hardware_instrument(settings: Settings, hardware: Any, seed: int | None = None,
                         run_dir: Path | None = None) -> Instrument:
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

        log = None if run_dir is None else run_dir / OUTPUTS_LOG
        core, device, out = open_twin(settings, clock, seed=seed, outputs_log=log)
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
    try:
        cam.set_exposure(settings.timing.exposure_s, settings.timing.frame_s)
    except BaseException:
        Instrument(cam, out, clock).close()
        raise
    return Instrument(cam, out, clock, None, run_dir=run_dir)
