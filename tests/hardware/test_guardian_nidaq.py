"""NI-DAQ outputs: the hardware watchdog (fake nidaqmx) and the guardian zeroing them after a
SIGKILL of the run process (a fake nidaqmx package that the guardian process imports)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
import types
from collections import namedtuple
from pathlib import Path

import pytest

from ekstretch.hardware.nidaq import NIDaqVoltageOutput
from ekstretch.hardware.profile import OutputProfile
from ekstretch.hardware.twin_card import child_env

from .test_nidaq import PROFILE, fake_nidaqmx, install


def with_watchdog(calls: list, refuse: bool = False) -> types.ModuleType:
    """fake_nidaqmx plus nidaqmx.system.WatchdogTask, types.AOExpirationState and
    constants.WatchdogAOExpirState, shaped as in nidaqmx 1.x."""
    mod = fake_nidaqmx(calls)
    mod.constants.WatchdogAOExpirState = types.SimpleNamespace(VOLTAGE="WD_VOLTAGE")
    mod.types = types.ModuleType("nidaqmx.types")
    mod.types.AOExpirationState = namedtuple(
        "AOExpirationState", ["physical_channel", "expiration_state", "output_type"])
    mod.system = types.ModuleType("nidaqmx.system")

    class WatchdogTask:
        def __init__(self, device_name, task_name="", timeout=10):
            calls.append(("WatchdogTask", device_name, timeout))

        def cfg_watchdog_ao_expir_states(self, states):
            if refuse:
                raise RuntimeError("-200077: watchdog expiration states not supported")
            calls.append(("cfg_ao_expir", tuple(tuple(s) for s in states)))

        def start(self):
            calls.append(("wd_start",))

        def reset_timer(self):
            calls.append(("wd_reset",))

        def stop(self):
            calls.append(("wd_stop",))

        def close(self):
            calls.append(("wd_close",))

    mod.system.WatchdogTask = WatchdogTask
    return mod


def test_watchdog_armed_with_zero_expiration_states_reset_and_closed(monkeypatch) -> None:
    calls: list = []
    install(monkeypatch, with_watchdog(calls))
    out = NIDaqVoltageOutput(PROFILE, watchdog_timeout_s=0.04)
    assert out.watchdog_armed
    assert calls[6:9] == [
        ("WatchdogTask", "Dev1", 0.04),
        ("cfg_ao_expir", (("Dev1/ao2", 0.0, "WD_VOLTAGE"), ("Dev1/ao3", 0.0, "WD_VOLTAGE"))),
        ("wd_start",),
    ]
    assert calls[5] == ("write", (0.0, 0.0), 0.5)  # zeroed before the watchdog runs
    time.sleep(0.15)  # reset every 10 ms
    out.write(40.0, 20.0)
    out.close()
    assert calls.count(("wd_reset",)) >= 3
    tail = [c for c in calls if c != ("wd_reset",)][-6:]
    assert tail == [("write", (2.0, 1.0), 0.5), ("write", (0.0, 0.0), 0.5), ("wd_stop",),
                    ("wd_close",), ("stop",), ("close",)]
    n = len(calls)
    time.sleep(0.05)
    assert len(calls) == n  # no resets after close


def test_watchdog_per_device_and_a_device_without_one(monkeypatch) -> None:
    calls: list = []
    install(monkeypatch, with_watchdog(calls))
    two = OutputProfile(v1_channel="Dev1/ao0", v2_channel="Dev2/ao0", v_max_V=100.0)
    out = NIDaqVoltageOutput(two, watchdog_timeout_s=1.0)
    assert [c[1] for c in calls if c[0] == "WatchdogTask"] == ["Dev1", "Dev2"]
    out.close()
    calls.clear()
    install(monkeypatch, with_watchdog(calls, refuse=True))
    out = NIDaqVoltageOutput(PROFILE)
    assert not out.watchdog_armed  # runs, guarded by the guardian only
    assert ("wd_close",) in calls
    out.write(10.0, 10.0)
    out.close()
    with pytest.raises(ValueError, match="watchdog_timeout_s"):
        NIDaqVoltageOutput(PROFILE, nidaqmx=with_watchdog([]), watchdog_timeout_s=float("inf"))


FAKE_PACKAGE = {
    "__init__.py": '''
        import json, os
        from nidaqmx import constants, stream_writers  # noqa: F401

        def log(*call):
            with open(os.environ["FAKE_NIDAQMX_LOG"], "a") as f:
                f.write(json.dumps([os.getpid(), *call]) + "\\n")

        class _Channels:
            def add_ao_voltage_chan(self, chan, name_to_assign_to_channel="", min_val=-10.0,
                                    max_val=10.0, units=None):
                log("add_ao_voltage_chan", chan, name_to_assign_to_channel, min_val, max_val)

        class Task:
            def __init__(self):
                log("Task")
                self.ao_channels = _Channels()
                self.out_stream = "OUT"
            def start(self):
                log("start")
            def stop(self):
                log("stop")
            def close(self):
                log("close")
        ''',
    "constants.py": '''
        import types
        VoltageUnits = types.SimpleNamespace(VOLTS="VOLTS")
        ''',
    "stream_writers.py": '''
        class AnalogMultiChannelWriter:
            def __init__(self, out_stream, auto_start=None):
                pass
            def write_one_sample(self, data, timeout=10):
                import nidaqmx
                nidaqmx.log("write", [float(v) for v in data], timeout)
        ''',
}

NI_WRITER = r"""
import sys, time
from ekstretch.hardware.guardian import Guardian
from ekstretch.hardware.nidaq import NIDaqVoltageOutput
from ekstretch.hardware.profile import OutputProfile
prof = OutputProfile(v1_channel="Dev1/ao2", v2_channel="Dev1/ao3", daq_range_V=(-10, 10),
                     amplifier_gain_V_per_V=20.0, v_max_V=150.0, write_timeout_s=0.5)
out = NIDaqVoltageOutput(prof)
g = Guardian([out.guardian_spec()], sys.argv[1]).start()
out.write(100.0, 30.0)
print(g.pid, flush=True)
time.sleep(60)
"""


def test_guardian_zeroes_nidaq_outputs_after_sigkill(tmp_path: Path) -> None:
    pkg = tmp_path / "fake" / "nidaqmx"
    pkg.mkdir(parents=True)
    for name, text in FAKE_PACKAGE.items():
        (pkg / name).write_text(textwrap.dedent(text))
    env = child_env()
    env["PYTHONPATH"] = f"{tmp_path / 'fake'}:{env['PYTHONPATH']}"
    env["FAKE_NIDAQMX_LOG"] = str(tmp_path / "calls.jsonl")
    glog = tmp_path / "guardian.jsonl"
    proc = subprocess.Popen([sys.executable, "-c", NI_WRITER, str(glog)],
                            stdout=subprocess.PIPE, text=True, env=env)
    try:
        guardian_pid = int(proc.stdout.readline())
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        deadline = time.perf_counter() + 5
        while not (glog.exists() and "parent_died" in glog.read_text()):
            assert time.perf_counter() < deadline, "the guardian did not report"
            time.sleep(0.01)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.wait()
    calls = [json.loads(line) for line in (tmp_path / "calls.jsonl").read_text().splitlines()]
    writer_calls = [c[1:] for c in calls if c[0] == proc.pid]
    guardian_calls = [c[1:] for c in calls if c[0] == guardian_pid]
    assert writer_calls[-1] == ["write", [5.0, 1.5], 0.5]  # 100 V, 30 V left on the card
    assert guardian_calls == [
        ["Task"],
        ["add_ao_voltage_chan", "Dev1/ao2", "V1", -10.0, 10.0],
        ["add_ao_voltage_chan", "Dev1/ao3", "V2", -10.0, 10.0],
        ["start"], ["write", [0.0, 0.0], 0.5], ["stop"], ["close"],
    ]
    died = json.loads(glog.read_text().splitlines()[-1])
    assert died["event"] == "parent_died" and died["ok"]
    assert [(o["kind"], o["ok"]) for o in died["outputs"]] == [("nidaqmx", True)]
