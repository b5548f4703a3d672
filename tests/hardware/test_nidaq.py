"""NI-DAQ outputs against a fake nidaqmx: mapping, limits, and the exact call sequence."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from ekstretch.hardware.base import HardwareError, VoltageLimitError, VoltageOutput
from ekstretch.hardware.nidaq import DRIVER_MISSING, PACKAGE_MISSING, NIDaqVoltageOutput
from ekstretch.hardware.profile import OutputProfile

PROFILE = OutputProfile(v1_channel="Dev1/ao2", v2_channel="Dev1/ao3", daq_range_V=(-10, 10),
                        amplifier_gain_V_per_V=20.0, v_max_V=150.0, write_timeout_s=0.5)


def fake_nidaqmx(calls: list, fail_write_after: int | None = None,
                 task_error: str | None = None) -> types.ModuleType:
    """A stand-in for nidaqmx that logs every call into ``calls``."""
    mod = types.ModuleType("nidaqmx")
    constants = types.ModuleType("nidaqmx.constants")
    constants.VoltageUnits = types.SimpleNamespace(VOLTS="VOLTS")
    errors = types.ModuleType("nidaqmx.errors")

    class DaqNotFoundError(Exception):
        pass

    errors.DaqNotFoundError = DaqNotFoundError
    writers = types.ModuleType("nidaqmx.stream_writers")
    writes = {"n": 0}

    class Channels:
        def add_ao_voltage_chan(self, physical_channel, name_to_assign_to_channel="",
                                min_val=-10.0, max_val=10.0, units=None):
            calls.append(("add_ao_voltage_chan", physical_channel, name_to_assign_to_channel,
                          min_val, max_val, units))

    class Task:
        def __init__(self):
            if task_error == "not_found":
                raise DaqNotFoundError("Could not find an installation of NI-DAQmx.")
            if task_error == "oserror":
                raise OSError("libnidaqmx.so: cannot open shared object file")
            calls.append(("Task",))
            self.ao_channels = Channels()
            self.out_stream = "OUT_STREAM"

        def start(self):
            calls.append(("start",))

        def stop(self):
            calls.append(("stop",))

        def close(self):
            calls.append(("close",))

    class AnalogMultiChannelWriter:
        def __init__(self, out_stream, auto_start=None):
            calls.append(("writer", out_stream, auto_start))

        def write_one_sample(self, data, timeout=10):
            assert isinstance(data, np.ndarray) and data.dtype == np.float64
            writes["n"] += 1
            if fail_write_after is not None and writes["n"] > fail_write_after \
                    and np.any(data != 0):
                calls.append(("write_failed", tuple(data)))
                raise RuntimeError("device unplugged")
            calls.append(("write", tuple(float(v) for v in data), timeout))

    writers.AnalogMultiChannelWriter = AnalogMultiChannelWriter
    mod.Task = Task
    mod.constants = constants
    mod.errors = errors
    mod.stream_writers = writers
    return mod


def install(monkeypatch: pytest.MonkeyPatch, mod: types.ModuleType) -> None:
    for name in ("", ".constants", ".errors", ".stream_writers"):
        sub = mod if not name else getattr(mod, name[1:])
        monkeypatch.setitem(sys.modules, "nidaqmx" + name, sub)


def test_call_sequence_mapping_and_zero_on_open_and_close(monkeypatch) -> None:
    calls: list = []
    install(monkeypatch, fake_nidaqmx(calls))
    with NIDaqVoltageOutput(PROFILE) as out:
        assert isinstance(out, VoltageOutput)
        assert out.v_max_V == 150.0
        assert calls == [
            ("Task",),
            ("add_ao_voltage_chan", "Dev1/ao2", "V1", -10.0, 10.0, "VOLTS"),
            ("add_ao_voltage_chan", "Dev1/ao3", "V2", -10.0, 10.0, "VOLTS"),
            ("writer", "OUT_STREAM", False),
            ("start",),
            ("write", (0.0, 0.0), 0.5),
        ]
        calls.clear()
        out.write(100.0, 30.0)
        out.write(150.0, 0.0)
        out.zero()
        assert calls == [("write", (5.0, 1.5), 0.5), ("write", (7.5, 0.0), 0.5),
                         ("write", (0.0, 0.0), 0.5)]
        calls.clear()
    assert calls == [("write", (0.0, 0.0), 0.5), ("stop",), ("close",)]
    out.close()  # idempotent
    assert calls[-1] == ("close",) and len(calls) == 3
    with pytest.raises(HardwareError, match="closed"):
        out.write(1.0, 1.0)


@pytest.mark.parametrize("bad", [(150.01, 0.0), (0.0, -0.1), (float("nan"), 1.0),
                                 (1.0, float("inf"))])
def test_limits_checked_before_any_write(monkeypatch, bad) -> None:
    calls: list = []
    install(monkeypatch, fake_nidaqmx(calls))
    out = NIDaqVoltageOutput(PROFILE)
    out.write(10.0, 10.0)
    calls.clear()
    with pytest.raises(VoltageLimitError, match="outside the allowed range"):
        out.write(*bad)
    assert calls == []  # nothing reached the device
    out.close()
    assert calls == [("write", (0.0, 0.0), 0.5), ("stop",), ("close",)]


def test_failed_write_zeroes_and_reports(monkeypatch) -> None:
    calls: list = []
    install(monkeypatch, fake_nidaqmx(calls, fail_write_after=1))
    out = NIDaqVoltageOutput(PROFILE)
    calls.clear()
    with pytest.raises(HardwareError, match="V1=40 V, V2=20 V failed.*outputs sent to 0 V"):
        out.write(40.0, 20.0)
    assert calls == [("write_failed", (2.0, 1.0)), ("write", (0.0, 0.0), 0.5)]
    out.close()
    assert calls[-2:] == [("stop",), ("close",)]


def test_channel_refused_releases_task(monkeypatch) -> None:
    calls: list = []
    mod = fake_nidaqmx(calls)
    install(monkeypatch, mod)
    task_cls = mod.Task

    class BadTask(task_cls):
        def __init__(self):
            super().__init__()

            class Refuse:
                def add_ao_voltage_chan(self, chan, **kw):
                    raise RuntimeError("physical channel does not exist")

            self.ao_channels = Refuse()

    mod.Task = BadTask
    with pytest.raises(HardwareError, match=r"output.v1_channel='Dev1/ao2'.*\[-10.0, 10.0\]"):
        NIDaqVoltageOutput(PROFILE)
    assert calls[-2:] == [("stop",), ("close",)]


def test_missing_driver_is_named(monkeypatch) -> None:
    calls: list = []
    install(monkeypatch, fake_nidaqmx(calls, task_error="not_found"))
    with pytest.raises(HardwareError) as err:
        NIDaqVoltageOutput(PROFILE)
    assert str(err.value) == DRIVER_MISSING
    with pytest.raises(HardwareError, match="driver is not installed.*cannot open shared"):
        NIDaqVoltageOutput(PROFILE, nidaqmx=fake_nidaqmx(calls, task_error="oserror"))
    assert calls == []


def test_missing_driver_with_the_real_package() -> None:
    nidaqmx = pytest.importorskip("nidaqmx")
    try:
        nidaqmx.Task().close()
    except nidaqmx.errors.DaqNotFoundError:
        pass
    else:  # pragma: no cover - a machine with NI-DAQmx installed
        pytest.skip("NI-DAQmx driver present")
    with pytest.raises(HardwareError) as err:
        NIDaqVoltageOutput(PROFILE)
    assert str(err.value) == DRIVER_MISSING


def test_missing_package_is_named(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "nidaqmx", None)
    with pytest.raises(HardwareError) as err:
        NIDaqVoltageOutput(PROFILE)
    assert str(err.value) == PACKAGE_MISSING


def test_guardian_spec_reopens_and_zeroes(monkeypatch) -> None:
    import json

    from ekstretch.hardware.nidaq import zero_from_spec

    calls: list = []
    install(monkeypatch, fake_nidaqmx(calls))
    out = NIDaqVoltageOutput(PROFILE)
    out.write(100.0, 30.0)
    spec = json.loads(json.dumps(out.guardian_spec()))  # survives JSON to another process
    assert spec == {"kind": "nidaqmx", "channels": ["Dev1/ao2", "Dev1/ao3"],
                    "daq_range_V": [-10.0, 10.0], "write_timeout_s": 0.5}
    calls.clear()
    zero_from_spec(spec)
    assert calls == [
        ("Task",),
        ("add_ao_voltage_chan", "Dev1/ao2", "V1", -10.0, 10.0, "VOLTS"),
        ("add_ao_voltage_chan", "Dev1/ao3", "V2", -10.0, 10.0, "VOLTS"),
        ("writer", "OUT_STREAM", False),
        ("start",),
        ("write", (0.0, 0.0), 0.5),
        ("stop",),
        ("close",),
    ]
    with pytest.raises(ValueError, match="not 'nidaqmx'"):
        zero_from_spec({"kind": "mm_da"})
    out.close()
