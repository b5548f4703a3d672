"""Electrode voltages through two Micro-Manager signal-output (DA) devices.

Many labs drive their high-voltage amplifier from a Micro-Manager DA device — an Arduino,
an NI-DAQ through the ``NIDAQHub`` adapter, a DemoCamera ``D-DA`` in tests. An
``[output] kind = "micromanager"`` profile names the two devices, either by label in a
Micro-Manager configuration file (``config``) or by device name in an adapter (``adapter``,
loaded under the labels ``V1`` and ``V2``).

:class:`MMVoltageOutput` opens the devices in their own ``pymmcore.CMMCore`` (not the
camera's: the outputs open first, at 0 V, and a guardian process can reopen them on its own
— :meth:`MMVoltageOutput.guardian_spec`, :func:`zero_from_spec`). A write sets each device's
``voltage_property`` (``Voltage`` for DemoCamera and NIDAQHub) to electrode volts / amplifier
gain: V1 first, then V2 (two property writes, a few µs apart; not one atomic update as on an
NI-DAQ task).

Safety, as for NI-DAQ: every request is validated against [0, v_max_V] electrode volts
(:func:`~ekstretch.hardware.base.check_voltage`) before anything is sent; opening checks
that each device's property accepts the whole DAQ range the profile needs; the outputs go to
0 V when they open, when they close, and whenever a write fails.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from ekstretch.hardware.base import HardwareError, check_voltage
from ekstretch.hardware.profile import OutputProfile, adapter_search_path

log = logging.getLogger(__name__)

LABELS = ("V1", "V2")
"""Device labels of a directly loaded pair (``adapter`` profiles)."""

PACKAGE_MISSING = (
    "Micro-Manager DA outputs need the Python package 'pymmcore' (installed with "
    "pymmcore-plus >= 0.18), which is not installed: pip install 'ekstretch[hardware]'"
)


def _new_core(adapter_paths: list[str]) -> Any:
    try:
        import pymmcore
    except ImportError as exc:
        raise HardwareError(PACKAGE_MISSING) from exc
    core = pymmcore.CMMCore()
    if adapter_paths:
        core.setDeviceAdapterSearchPaths(adapter_paths)
    return core


def _load(core: Any, config: str | None, devices: list[dict[str, str]]) -> None:
    """Load a configuration, or each {"label", "adapter", "device"} and initialise it."""
    if config is not None:
        core.loadSystemConfiguration(config)
        return
    for d in devices:
        core.loadDevice(d["label"], d["adapter"], d["device"])
    for d in devices:
        core.initializeDevice(d["label"])


class MMVoltageOutput:
    """Two electrode voltages through Micro-Manager DA devices (the VoltageOutput protocol).

    Args:
        profile: the output part of a hardware profile (``kind = "micromanager"``).

    Raises:
        HardwareError: pymmcore missing; the adapter or configuration does not load; a
            device is not a signal-output device, lacks ``voltage_property``, or its limits
            do not cover the DAQ volts the profile needs.
    """

    def __init__(self, profile: OutputProfile) -> None:
        if profile.kind != "micromanager":
            raise ValueError(f"output.kind={profile.kind!r}: MMVoltageOutput needs "
                             "kind = 'micromanager'")
        self.profile = profile
        self._gain = float(profile.amplifier_gain_V_per_V)
        self._v_max = float(profile.v_max_V)
        self._prop = profile.voltage_property
        self._closed = False
        self.v = (0.0, 0.0)
        self.writes = 0
        path = adapter_search_path(profile.micromanager_path)
        self._adapter_paths = [path] if path else []
        self._config = str(profile.config) if profile.config is not None else None
        chans = (profile.v1_channel, profile.v2_channel)
        if self._config is None:
            self.labels = LABELS
            self._devices = [{"label": lab, "adapter": str(profile.adapter), "device": dev}
                             for lab, dev in zip(LABELS, chans, strict=True)]
        else:
            self.labels = chans
            self._devices = []
        self.core = _new_core(self._adapter_paths)
        try:
            try:
                _load(self.core, self._config, self._devices)
            except Exception as exc:  # noqa: BLE001 - pymmcore raises plain RuntimeError
                src = (f"configuration {self._config}" if self._config else
                       f"devices {list(chans)} from adapter {profile.adapter!r}")
                raise HardwareError(
                    f"output: cannot load the DA {src}: {exc} (device adapters searched in "
                    f"{self._adapter_paths or 'pymmcore defaults'}; set output."
                    "micromanager_path or MICROMANAGER_PATH)"
                ) from exc
            for name, label in zip(("v1_channel", "v2_channel"), self.labels, strict=True):
                self._check_device(name, label)
            self._send(0.0, 0.0)
        except BaseException:
            self._release()
            raise

    def _check_device(self, field: str, label: str) -> None:
        import pymmcore

        core = self.core
        if label not in core.getLoadedDevices():
            raise HardwareError(f"output.{field}={label!r}: no such device; loaded: "
                                f"{list(core.getLoadedDevices())}")
        if core.getDeviceType(label) != pymmcore.SignalIODevice:
            raise HardwareError(f"output.{field}={label!r} is not a signal-output (DA) device")
        if not core.hasProperty(label, self._prop) or core.isPropertyReadOnly(label, self._prop):
            raise HardwareError(
                f"output.voltage_property={self._prop!r}: device {label!r} has no writable "
                f"property of that name; its properties: "
                f"{list(core.getDevicePropertyNames(label))}"
            )
        need = self._v_max / self._gain
        if core.hasPropertyLimits(label, self._prop):
            lo = float(core.getPropertyLowerLimit(label, self._prop))
            hi = float(core.getPropertyUpperLimit(label, self._prop))
            if lo > 0.0 or hi < need * (1 - 1e-9):
                raise HardwareError(
                    f"output.{field}={label!r}: the device accepts {lo:g}…{hi:g} V but "
                    f"v_max_V={self._v_max:g} at amplifier_gain_V_per_V={self._gain:g} needs "
                    f"0…{need:g} V"
                )

    # ------------------------------------------------------------------ protocol
    @property
    def v_max_V(self) -> float:
        """Upper electrode voltage limit, V (the lower limit is 0 V)."""
        return self._v_max

    @property
    def gain_V_per_V(self) -> float:
        """Amplifier gain, electrode V per DA V."""
        return self._gain

    def da_volts(self, v1: float, v2: float) -> tuple[float, float]:
        """DA output volts for electrode volts (no validation)."""
        return (v1 / self._gain, v2 / self._gain)

    def write(self, v1: float, v2: float) -> None:
        """Set V1, V2 (electrode volts).

        Raises:
            VoltageLimitError: outside [0, v_max_V] or not finite — nothing is written.
            HardwareError: a device failed; the outputs were sent to 0 V.
        """
        a = check_voltage(v1, self._v_max, "V1")
        b = check_voltage(v2, self._v_max, "V2")
        self._send(a, b)
        self.writes += 1

    def zero(self) -> None:
        """Both outputs to 0 V."""
        self._send(0.0, 0.0)

    def read_back_V(self) -> tuple[float, float]:
        """Electrode volts the devices report (their ``voltage_property`` × gain)."""
        return tuple(float(self.core.getProperty(lab, self._prop)) * self._gain
                     for lab in self.labels)  # type: ignore[return-value]

    def close(self) -> None:
        """0 V and unload the devices (idempotent; always unloads)."""
        if self._closed:
            return
        try:
            self._send(0.0, 0.0)
        finally:
            self._release()

    def __enter__(self) -> MMVoltageOutput:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def guardian_spec(self) -> dict[str, Any]:
        """Everything a separate process needs to reopen the devices and write 0 V
        (JSON-serialisable; :func:`zero_from_spec`)."""
        return {
            "kind": "mm_da",
            "adapter_paths": list(self._adapter_paths),
            "config": self._config,
            "devices": [dict(d) for d in self._devices],
            "labels": list(self.labels),
            "voltage_property": self._prop,
        }

    # ------------------------------------------------------------------ internals
    def _send(self, v1: float, v2: float) -> None:
        if self._closed:
            raise HardwareError("Micro-Manager DA output is closed")
        da = self.da_volts(v1, v2)
        try:
            for lab, u in zip(self.labels, da, strict=True):
                self.core.setProperty(lab, self._prop, _fmt(u))
        except Exception as exc:
            zeroed = self._try_zero()
            raise HardwareError(
                f"Micro-Manager DA write of V1={v1:g} V, V2={v2:g} V failed: {exc}; "
                + ("outputs sent to 0 V" if zeroed else
                   "zeroing failed too: switch the amplifier off")
            ) from exc
        self.v = (v1, v2)

    def _try_zero(self) -> bool:
        """Every device to 0 V, each tried; whether all took it."""
        ok = True
        for lab in self.labels:
            try:
                self.core.setProperty(lab, self._prop, _fmt(0.0))
            except Exception:  # noqa: BLE001 - already failing; try the other one too
                ok = False
                log.error("Micro-Manager DA %r: could not zero after a failed write", lab,
                          exc_info=True)
        if ok:
            self.v = (0.0, 0.0)
        return ok

    def _release(self) -> None:
        self._closed = True
        try:
            self.core.unloadAllDevices()
        except Exception:  # noqa: BLE001 - closing anyway
            log.debug("unloading the DA devices failed", exc_info=True)


def _fmt(v: float) -> float:
    """A DA volt value for setProperty (finite; -0.0 as 0.0)."""
    if not math.isfinite(v):
        raise HardwareError(f"DA value {v} is not finite")
    return float(v) + 0.0


def zero_from_spec(spec: dict[str, Any]) -> None:
    """Reopen the DA devices described by :meth:`MMVoltageOutput.guardian_spec` in this
    process, set both to 0 V and unload them (for a guardian process after a crash).

    Raises:
        ValueError: not an ``mm_da`` spec.
        HardwareError: the devices do not load or refuse 0 V (both are still tried).
    """
    if spec.get("kind") != "mm_da":
        raise ValueError(f"zero_from_spec: spec kind {spec.get('kind')!r} is not 'mm_da'")
    core = _new_core([str(p) for p in spec.get("adapter_paths", [])])
    prop = str(spec["voltage_property"])
    errors: list[str] = []
    try:
        try:
            _load(core, spec.get("config"), list(spec.get("devices", [])))
        except Exception as exc:  # noqa: BLE001
            raise HardwareError(f"guardian: cannot load the DA devices: {exc}") from exc
        for lab in spec["labels"]:
            try:
                core.setProperty(lab, prop, 0.0)
            except Exception as exc:  # noqa: BLE001 - zero the other one anyway
                errors.append(f"{lab}: {exc}")
    finally:
        try:
            core.unloadAllDevices()
        except Exception:  # noqa: BLE001
            log.debug("guardian: unloading the DA devices failed", exc_info=True)
    if errors:
        raise HardwareError(f"guardian: could not zero {'; '.join(errors)}")
