"""The digital twin as real hardware: a pure-Python Micro-Manager camera and its outputs.

:class:`TwinCameraDevice` is a pymmcore-plus ``unicore`` camera device: loaded into a
``UniMMCore`` it serves the twin's frames through the real pymmcore-plus code path
(sequence thread, circular buffer, image metadata), in real time on the wall clock.
:class:`TwinVoltageOutput` writes electrode voltages to the same twin, stamped with the wall
clock, so the twin sees them when they were written — the feedback latency is the real one
of the loop.

Timing of frame n in the device's sequence thread (all on the shared wall clock): wait until
the end of its exposure, apply the voltage writes made so far at their write times, render
the exposure (the world is integrated only up to the exposure end, so every write made before
then acts on it), then wait until ``t_end + readout + transfer`` and hand the frame to the
core. Rendering must fit in the readout time; a device thread that falls behind skips frames
(counted in :attr:`TwinCameraDevice.skipped_frames`) rather than drifting.

Only the device thread touches the twin while a sequence runs. The voltages live on the twin's
output card (:mod:`ekstretch.hardware.twin_card`), a process of its own that keeps its last
value when ekstretch dies and logs every write: :class:`TwinVoltageOutput` writes to the card,
and the device thread reads the card's records back and applies them at their times, so the
physics follows the card (whoever wrote it — the guardian too) and the control loop never
waits for rendering.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
from pymmcore_plus.experimental.unicore import CameraDevice

from ekstretch.clock import Clock
from ekstretch.hardware.base import HardwareError, check_voltage
from ekstretch.hardware.twin_card import CardError, TwinCard, open_card
from ekstretch.physics.microscope import SimFrame, SimulatedMicroscope

log = logging.getLogger(__name__)

TWIN_CAMERA_LABEL = "TwinCamera"
"""Device label of the twin's camera in the UniMMCore."""


class _SleepingClock:
    """The shared clock for the device thread: same time, but waits by sleeping only.

    A spin-wait would hold the GIL and delay the control loop's thread; ``time.sleep`` is
    accurate to ~0.1 ms on Linux, enough for frame timing.
    """

    def __init__(self, clock: Clock) -> None:
        self._clock = clock

    def now(self) -> float:
        """Current time of the shared clock, s."""
        return self._clock.now()

    def sleep_until(self, t_s: float) -> None:
        """Sleep (without spinning) until the shared clock reaches t_s."""
        while (left := t_s - self._clock.now()) > 0:
            time.sleep(left)


class TwinCameraDevice(CameraDevice):
    """The twin's sCMOS camera as a Micro-Manager (pymmcore-plus unicore) camera device.

    Exposure and frame interval are the standard ``Exposure`` and ``Interval-ms`` properties
    (ms); ``ReadoutTime`` (ms) is the exposure-end → host latency of the current ROI.
    The ROI is a hardware ROI of the twin (only the ROI is rendered).

    Args:
        microscope: the twin; its clock must be the shared wall clock (see :func:`open_twin`).
        card: the twin's output card, whose records drive the twin's electrodes (None: only
            :meth:`queue_voltages` does).
    """

    def __init__(self, microscope: SimulatedMicroscope, card: TwinCard | None = None) -> None:
        self._mic = microscope
        self._card = card
        self._card_index = card.count if card is not None else 0
        self.card_records_lost = 0
        self._twin_lock = threading.Lock()
        self._writes: deque[tuple[float, float, float]] = deque()
        self.skipped_frames = 0
        self.frames_rendered = 0
        self.error: BaseException | None = None
        super().__init__()

    @property
    def microscope(self) -> SimulatedMicroscope:
        """The twin (owned by the sequence thread while one runs: read, don't drive)."""
        return self._mic

    # ----------------------------------------------------------------- properties
    def get_exposure(self) -> float:
        """Exposure, ms."""
        return self._mic.exposure_s * 1e3

    def set_exposure(self, exposure: float) -> None:
        """Exposure, ms; the frame interval grows to the exposure if shorter."""
        e_s = float(exposure) / 1e3
        with self._twin_lock:
            self._mic.set_exposure(e_s, max(self._mic.frame_s, e_s))

    def get_interval_ms(self) -> float:
        """Frame interval (period), ms."""
        return self._mic.frame_s * 1e3

    def set_interval_ms(self, value: float) -> None:
        """Frame interval, ms (at least the exposure)."""
        with self._twin_lock:
            self._mic.set_exposure(self._mic.exposure_s,
                                   max(float(value) / 1e3, self._mic.exposure_s))

    def get_readout_time(self) -> float:
        """Exposure end → frame at the host (rolling readout + transfer) for the ROI, ms."""
        return (self._mic.readout_s + self._mic.transfer_s) * 1e3

    def get_camera_name(self) -> str:
        """Camera model name."""
        return "ekstretch digital twin"

    # ----------------------------------------------------------------- image geometry
    def shape(self) -> tuple[int, int]:
        """(height, width) of the current ROI, px."""
        _, _, w, h = self._mic.roi
        return (h, w)

    def dtype(self) -> Any:
        """Pixel type (16-bit)."""
        return np.uint16

    def get_roi(self) -> tuple[int, int, int, int]:
        """(x0, y0, width, height), sensor px."""
        return tuple(int(v) for v in self._mic.roi)  # type: ignore[return-value]

    def set_roi(self, x: int, y: int, width: int, height: int) -> None:
        """Hardware ROI, sensor px (ValueError outside the sensor)."""
        with self._twin_lock:
            self._mic.set_roi(int(x), int(y), int(width), int(height))

    def clear_roi(self) -> None:
        """Full sensor."""
        h, w = self._mic.sensor_shape
        self.set_roi(0, 0, w, h)

    # ----------------------------------------------------------------- voltages
    def queue_voltages(self, t_s: float, v1: float, v2: float) -> None:
        """Record electrode voltages (V) written at t_s (shared clock); thread-safe."""
        self._writes.append((t_s, v1, v2))

    def _apply_writes(self) -> None:
        sched = self._mic.voltages
        while self._writes:
            t, v1, v2 = self._writes.popleft()
            sched.write(max(t, self._mic.world_t_s), v1, v2)
        if self._card is not None:
            # records in the order published (time order); a ring that lapped us still
            # holds the newest ones, so the card's present value is always applied
            self._card_index, recs, lost = self._card.records_since(self._card_index)
            self.card_records_lost += lost
            for t, v1, v2 in recs:
                sched.write(max(t, self._mic.world_t_s), v1, v2)

    # ----------------------------------------------------------------- acquisition
    def start_sequence(
        self, n: int | None, get_buffer: Callable[[Sequence[int], Any], np.ndarray]
    ) -> Iterator[Mapping]:
        """Render frames in real time in the core's sequence thread (see module doc)."""
        clock = self._mic.clock
        with self._twin_lock:
            self._mic.start_sequence()
            t_end = clock.now() + self._mic.exposure_s
        count = 0
        while n is None or count < n:
            clock.sleep_until(t_end)
            try:
                with self._twin_lock:
                    self._apply_writes()
                    before = self._mic.dropped_frames
                    fr: SimFrame = self._mic.next_frame()  # sleeps until t_available
                    self.skipped_frames += self._mic.dropped_frames - before
                    t_end = fr.t_start_s + self._mic.frame_s + self._mic.exposure_s
            except Exception as exc:  # noqa: BLE001 - end the sequence, report via .error
                self.error = exc
                log.exception("twin camera: frame rendering failed; sequence stopped")
                return
            buf = get_buffer(fr.image.shape, np.uint16)
            buf[:] = fr.image
            self.frames_rendered += 1
            count += 1
            yield {
                "ekstretch-TwinFrame": str(fr.frame_number),
                "ekstretch-ExposureStart-s": f"{fr.t_start_s:.6f}",
                "ekstretch-ExposureEnd-s": f"{fr.t_end_s:.6f}",
            }


class TwinVoltageOutput:
    """Electrode voltages on the twin's output card (the VoltageOutput protocol).

    Limits are the twin amplifier's [0, v_max_V]; a request outside them raises
    VoltageLimitError before anything reaches the card. Zero at open and close; close also
    closes the card (its log complete and synced). ``guardian_spec()`` tells the guardian how
    to reach the card.
    """

    def __init__(self, card: TwinCard, v_max_V: float) -> None:
        self._card = card
        self._v_max = float(v_max_V)
        self._closed = False
        self.v = (0.0, 0.0)
        self.writes = 0
        self.zero()

    @property
    def card(self) -> TwinCard:
        """The output card."""
        return self._card

    def guardian_spec(self) -> dict[str, Any]:
        """What the guardian needs to zero these outputs (JSON)."""
        return self._card.guardian_spec()

    @property
    def v_max_V(self) -> float:
        """Electrode limit, V."""
        return self._v_max

    def write(self, v1: float, v2: float) -> None:
        """Validate, then set V1, V2 (V) from now on."""
        a = check_voltage(v1, self._v_max, "V1")
        b = check_voltage(v2, self._v_max, "V2")
        self._send(a, b)
        self.writes += 1

    def zero(self) -> None:
        """Both electrodes to 0 V."""
        self._send(0.0, 0.0)

    def _send(self, v1: float, v2: float) -> None:
        try:
            self._card.write(v1, v2)
        except CardError as exc:
            raise HardwareError(f"twin output card: {exc}") from exc
        self.v = (v1, v2)

    def close(self) -> None:
        """Zero and close the card (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send(0.0, 0.0)
        finally:
            self._card.close()


def open_twin(
    settings: Any, clock: Clock, seed: int | None = None,
    outputs_log: str | os.PathLike | None = None,
) -> tuple[Any, TwinCameraDevice, TwinVoltageOutput]:
    """A UniMMCore with the twin's camera loaded, and the twin's voltage output.

    Args:
        settings: validated :class:`~ekstretch.config.Settings` of the twin.
        clock: the shared wall clock (also the control loop's clock).
        seed: twin seed (default: ``settings.seed``).
        outputs_log: the output card's log of every write (``twin_outputs.jsonl`` in the
            run folder; None: no log).

    Returns:
        (core, device, output): the core has ``device`` as its current camera, label
        :data:`TWIN_CAMERA_LABEL`; ``output`` writes to the same twin.
    """
    from pymmcore_plus.experimental.unicore import UniMMCore

    mic = SimulatedMicroscope(settings, seed=seed, clock=_SleepingClock(clock))  # type: ignore[arg-type]
    mic.set_exposure(settings.timing.exposure_s, settings.timing.frame_s)
    # one frame now, so that the numba kernels compile here rather than in the first frames
    # of a real-time sequence (the voltages are 0 V; the world moves on by one frame)
    mic.next_frame()
    mic.stop_sequence()
    card = open_card(outputs_log, clock.now(), mic.amplifier.v_max_V)
    try:
        out = TwinVoltageOutput(card, mic.amplifier.v_max_V)
        device = TwinCameraDevice(mic, card)
        core = _quiet_core(UniMMCore)
        core.loadPyDevice(TWIN_CAMERA_LABEL, device)
        core.initializeDevice(TWIN_CAMERA_LABEL)
        core.setCameraDevice(TWIN_CAMERA_LABEL)
    except BaseException:
        card.close()
        raise
    return core, device, out


def _quiet_core(cls: type) -> Any:
    """Make a core without C++ device adapters, silencing pymmcore-plus's complaint that no
    Micro-Manager installation was found (the twin needs none)."""
    logger = logging.getLogger("pymmcore-plus")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        return cls()
    finally:
        logger.setLevel(level)
