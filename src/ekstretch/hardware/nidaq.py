"""Electrode voltages through NI-DAQmx analog outputs and a high-voltage amplifier.

:class:`NIDaqVoltageOutput` owns one NI-DAQmx task with two analog-output voltage channels
(V1 = left reservoir, V2 = right), created with the DAQ range in DAQ volts, started once
(on-demand timing), and written with single-sample writes of an
``AnalogMultiChannelWriter``: DAQ volts = electrode volts / amplifier gain.

Safety: every request is validated against [0, v_max_V] electrode volts *before* anything is
sent; the outputs go to 0 V when the task opens, when it closes, and whenever a write fails.
Where the device has a hardware watchdog (``nidaqmx.system.WatchdogTask``), it is armed with
0 V expiration states on both channels and reset by a thread of this process every quarter
of ``watchdog_timeout_s``: if the process dies or stalls, the card itself goes to 0 V —
a backstop behind the guardian process (:mod:`ekstretch.hardware.guardian`).
``nidaqmx`` is imported only when an output opens; a missing package or a missing NI-DAQmx
driver gives a :class:`~ekstretch.hardware.base.HardwareError` that says which is missing.
"""

from __future__ import annotations

import importlib
import logging
import threading
from types import ModuleType
from typing import Any

import numpy as np

from ekstretch.hardware.base import HardwareError, check_voltage
from ekstretch.hardware.profile import OutputProfile

log = logging.getLogger(__name__)

DRIVER_MISSING = (
    "the NI-DAQmx driver is not installed: the Python package 'nidaqmx' is present but cannot "
    "find the NI-DAQmx C library (nicaiu / libnidaqmx). Install NI-DAQmx from ni.com "
    "(Linux: `python -m nidaqmx installdriver`), then check the device in NI MAX or with "
    "`nidaqmxconfig`."
)
PACKAGE_MISSING = (
    "NI-DAQ outputs need the Python package 'nidaqmx' (>= 1.0), which is not installed: "
    "pip install 'ekstretch[hardware]'"
)


def import_nidaqmx() -> ModuleType:
    """Import ``nidaqmx`` with the submodules used here.

    Raises:
        HardwareError: the package is not installed (PACKAGE_MISSING).
    """
    try:
        mod = importlib.import_module("nidaqmx")
        importlib.import_module("nidaqmx.constants")
        importlib.import_module("nidaqmx.stream_writers")
    except ImportError as exc:
        raise HardwareError(PACKAGE_MISSING) from exc
    return mod


WATCHDOG_TIMEOUT_S = 1.0
"""Hardware watchdog timeout, s: the outputs go to 0 V this long after the process stops."""


class NIDaqVoltageOutput:
    """Two electrode voltages through NI-DAQmx (the VoltageOutput protocol).

    Opening creates the task and both channels (``min_val``/``max_val`` = the profile's
    ``daq_range_V``, DAQ volts), starts the task and writes 0 V. Use as a context manager or
    call :meth:`close` (0 V, stop, release).

    Args:
        profile: the output part of a hardware profile (``kind = "nidaqmx"``).
        nidaqmx: the nidaqmx module (default: imported now; tests pass a fake).
        watchdog_timeout_s: hardware watchdog timeout, s (None: no watchdog); a device
            without one runs without (``watchdog_armed`` False, logged).

    Raises:
        HardwareError: nidaqmx or the NI-DAQmx driver missing, or the device refusing the
            channels (the message names the channel and the range).
    """

    def __init__(self, profile: OutputProfile, nidaqmx: ModuleType | None = None,
                 watchdog_timeout_s: float | None = WATCHDOG_TIMEOUT_S) -> None:
        self.profile = profile
        self._watchdog: _AOWatchdog | None = None
        self._gain = float(profile.amplifier_gain_V_per_V)
        self._v_max = float(profile.v_max_V)
        self._closed = False
        self._task: Any = None
        self.v = (0.0, 0.0)
        self.writes = 0
        nx = nidaqmx if nidaqmx is not None else import_nidaqmx()
        not_found = _error_class(nx, "DaqNotFoundError")
        try:
            self._task = nx.Task()
        except not_found as exc:
            raise HardwareError(DRIVER_MISSING) from exc
        except OSError as exc:  # the C library present but unloadable
            raise HardwareError(f"{DRIVER_MISSING} ({exc})") from exc
        lo, hi = (float(v) for v in profile.daq_range_V)
        try:
            for name, chan in (("V1", profile.v1_channel), ("V2", profile.v2_channel)):
                try:
                    self._task.ao_channels.add_ao_voltage_chan(
                        chan, name_to_assign_to_channel=name, min_val=lo, max_val=hi,
                        units=nx.constants.VoltageUnits.VOLTS,
                    )
                except Exception as exc:
                    raise HardwareError(
                        f"output.{name.lower()}_channel={chan!r}: NI-DAQmx refused an analog "
                        f"output on it with range [{lo}, {hi}] V: {exc}"
                    ) from exc
            self._writer = nx.stream_writers.AnalogMultiChannelWriter(
                self._task.out_stream, auto_start=False
            )
            self._task.start()
            self._send(0.0, 0.0)
            if watchdog_timeout_s is not None:
                self._watchdog = _AOWatchdog.arm(
                    nx, (profile.v1_channel, profile.v2_channel), watchdog_timeout_s)
        except BaseException:
            self._release()
            raise

    # ------------------------------------------------------------------ protocol
    @property
    def v_max_V(self) -> float:
        """Upper electrode voltage limit, V (the lower limit is 0 V)."""
        return self._v_max

    @property
    def watchdog_armed(self) -> bool:
        """Whether the device's hardware watchdog guards the outputs."""
        return self._watchdog is not None

    @property
    def gain_V_per_V(self) -> float:
        """Amplifier gain, electrode V per DAQ V."""
        return self._gain

    def daq_volts(self, v1: float, v2: float) -> np.ndarray:
        """DAQ output volts for electrode volts (no validation)."""
        return np.array([v1 / self._gain, v2 / self._gain], dtype=np.float64)

    def write(self, v1: float, v2: float) -> None:
        """Set V1, V2 (electrode volts).

        Raises:
            VoltageLimitError: outside [0, v_max_V] or not finite — nothing is written.
            HardwareError: the device failed; the outputs were sent to 0 V.
        """
        a = check_voltage(v1, self._v_max, "V1")
        b = check_voltage(v2, self._v_max, "V2")
        self._send(a, b)
        self.writes += 1

    def zero(self) -> None:
        """Both outputs to 0 V."""
        self._send(0.0, 0.0)

    def close(self) -> None:
        """0 V, stop and release the task (idempotent; always releases)."""
        if self._closed:
            return
        try:
            if self._task is not None:
                self._send(0.0, 0.0)
        finally:
            self._release()

    def guardian_spec(self) -> dict[str, Any]:
        """Everything a separate process needs to reopen the channels and write 0 V
        (JSON-serialisable; :func:`zero_from_spec`)."""
        p = self.profile
        return {
            "kind": "nidaqmx",
            "channels": [p.v1_channel, p.v2_channel],
            "daq_range_V": [float(v) for v in p.daq_range_V],
            "write_timeout_s": float(p.write_timeout_s),
        }

    def __enter__(self) -> NIDaqVoltageOutput:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _send(self, v1: float, v2: float) -> None:
        if self._closed:
            raise HardwareError("NI-DAQ output is closed")
        data = self.daq_volts(v1, v2)
        try:
            self._writer.write_one_sample(data, timeout=self.profile.write_timeout_s)
        except Exception as exc:
            if v1 != 0.0 or v2 != 0.0:
                self._try_zero()
            raise HardwareError(
                f"NI-DAQ write of V1={v1:g} V, V2={v2:g} V failed: {exc}; outputs sent to 0 V"
            ) from exc
        self.v = (v1, v2)

    def _try_zero(self) -> None:
        try:
            self._writer.write_one_sample(np.zeros(2), timeout=self.profile.write_timeout_s)
            self.v = (0.0, 0.0)
        except Exception:  # noqa: BLE001 - already failing; the task close follows
            log.error("NI-DAQ: could not zero the outputs after a failed write", exc_info=True)

    def _release(self) -> None:
        self._closed = True
        watchdog, self._watchdog = self._watchdog, None
        if watchdog is not None:
            watchdog.close()
        task, self._task = self._task, None
        if task is None:
            return
        try:
            task.stop()
        except Exception:  # noqa: BLE001 - closing anyway
            log.debug("NI-DAQ task stop failed", exc_info=True)
        finally:
            task.close()


def zero_from_spec(spec: dict[str, Any], nidaqmx: ModuleType | None = None) -> None:
    """Open the channels of :meth:`NIDaqVoltageOutput.guardian_spec` in a new task, write
    0 V to both and release the task (for a guardian process after a crash).

    Raises:
        ValueError: not an ``nidaqmx`` spec.
        HardwareError: nidaqmx or its driver missing, or the device refusing.
    """
    if spec.get("kind") != "nidaqmx":
        raise ValueError(f"zero_from_spec: spec kind {spec.get('kind')!r} is not 'nidaqmx'")
    nx = nidaqmx if nidaqmx is not None else import_nidaqmx()
    lo, hi = (float(v) for v in spec["daq_range_V"])
    try:
        task = nx.Task()
    except (OSError, _error_class(nx, "DaqNotFoundError")) as exc:
        raise HardwareError(f"{DRIVER_MISSING} ({exc})") from exc
    try:
        for i, chan in enumerate(spec["channels"]):
            task.ao_channels.add_ao_voltage_chan(
                chan, name_to_assign_to_channel=f"V{i + 1}", min_val=lo, max_val=hi,
                units=nx.constants.VoltageUnits.VOLTS,
            )
        writer = nx.stream_writers.AnalogMultiChannelWriter(task.out_stream, auto_start=False)
        task.start()
        writer.write_one_sample(np.zeros(len(spec["channels"])),
                                timeout=float(spec.get("write_timeout_s", 1.0)))
    except Exception as exc:
        raise HardwareError(f"guardian: could not zero NI-DAQ {spec['channels']}: {exc}") from exc
    finally:
        try:
            task.stop()
        except Exception:  # noqa: BLE001 - closing anyway
            log.debug("NI-DAQ guardian task stop failed", exc_info=True)
        finally:
            task.close()


def _error_class(nx: ModuleType, name: str) -> type[BaseException]:
    errors = getattr(nx, "errors", None)
    cls = getattr(errors, name, None)
    return cls if isinstance(cls, type) and issubclass(cls, BaseException) else _Never


class _Never(Exception):
    """Placeholder for an error class the module does not define (never raised)."""


class _AOWatchdog:
    """A device's hardware watchdog with 0 V expiration states on the AO channels, reset by
    a daemon thread every ``timeout_s / 4`` while this process runs."""

    def __init__(self, tasks: list[Any], timeout_s: float) -> None:
        self._tasks = tasks
        self._stop = threading.Event()
        self._period_s = timeout_s / 4
        self.resets = 0
        self._thread = threading.Thread(target=self._run, name="ni-watchdog", daemon=True)
        self._thread.start()

    @classmethod
    def arm(cls, nx: ModuleType, channels: tuple[str, ...],
            timeout_s: float) -> _AOWatchdog | None:
        """One watchdog task per device of the channels; None if the device (or the nidaqmx
        module) has no watchdog — logged, the guardian process still guards the outputs."""
        # the nidaqmx module is typed Any here: which parts it has is checked at run time
        system: Any = getattr(nx, "system", None)
        types_: Any = getattr(nx, "types", None)
        state = getattr(getattr(nx, "constants", None), "WatchdogAOExpirState", None)
        if not (hasattr(system, "WatchdogTask") and hasattr(types_, "AOExpirationState")
                and state is not None):
            log.info("NI-DAQ: no hardware watchdog in this nidaqmx; relying on the guardian")
            return None
        if not (timeout_s > 0 and np.isfinite(timeout_s)):
            raise ValueError(f"watchdog_timeout_s={timeout_s} must be a finite time > 0")
        devices: dict[str, list[str]] = {}
        for chan in channels:
            devices.setdefault(chan.split("/", 1)[0].lstrip("/"), []).append(chan)
        tasks: list[Any] = []
        try:
            for device, chans in devices.items():
                wd = system.WatchdogTask(device, timeout=timeout_s)
                tasks.append(wd)
                wd.cfg_watchdog_ao_expir_states([
                    types_.AOExpirationState(physical_channel=c, expiration_state=0.0,
                                             output_type=state.VOLTAGE) for c in chans])
                wd.start()
        except Exception as exc:  # noqa: BLE001 - a device without AO expiration states
            log.warning("NI-DAQ: hardware watchdog not armed (%s); relying on the guardian",
                        exc)
            for wd in tasks:
                _close_quietly(wd)
            return None
        return cls(tasks, timeout_s)

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            try:
                for wd in self._tasks:
                    wd.reset_timer()
                self.resets += 1
            except Exception:  # noqa: BLE001 - expired or device gone: writes now fail
                log.error("NI-DAQ: watchdog reset failed; outputs at the expiration "
                          "state (0 V)", exc_info=True)
                return

    def close(self) -> None:
        """Stop resetting, then stop and clear the watchdog tasks (after the 0 V write)."""
        self._stop.set()
        self._thread.join()
        for wd in self._tasks:
            _close_quietly(wd)


def _close_quietly(task: Any) -> None:
    try:
        task.stop()
    except Exception:  # noqa: BLE001 - closing anyway
        log.debug("NI-DAQ watchdog stop failed", exc_info=True)
    finally:
        task.close()
