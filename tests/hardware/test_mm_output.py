"""Electrode outputs through Micro-Manager DA devices: DemoCamera D-DA/D-DA2 on the real core."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("pymmcore")

from ekstretch.hardware.base import HardwareError, VoltageLimitError, VoltageOutput  # noqa: E402
from ekstretch.hardware.mm_output import MMVoltageOutput, zero_from_spec  # noqa: E402
from ekstretch.hardware.profile import OutputProfile, load_profile, open_output  # noqa: E402


def da_profile(adapter_dir: Path, **kw) -> OutputProfile:
    base = {"kind": "micromanager", "adapter": "DemoCamera", "v1_channel": "D-DA",
            "v2_channel": "D-DA2", "micromanager_path": str(adapter_dir),
            "daq_range_V": (0.0, 10.0), "amplifier_gain_V_per_V": 20.0, "v_max_V": 150.0}
    return OutputProfile.model_validate({**base, **kw})


def device_volts(out: MMVoltageOutput, prop: str = "Voltage") -> tuple[float, float]:
    """The DA volts the two devices report (read from the core, not from the backend)."""
    return tuple(float(out.core.getProperty(lab, prop)) for lab in ("V1", "V2"))


def test_write_maps_through_the_gain_and_reads_back(mm_demo_dir: Path) -> None:
    with MMVoltageOutput(da_profile(mm_demo_dir)) as out:
        assert isinstance(out, VoltageOutput) and out.v_max_V == 150.0
        assert device_volts(out) == (0.0, 0.0) and out.v == (0.0, 0.0)
        out.write(100.0, 30.0)
        assert device_volts(out) == pytest.approx((5.0, 1.5))  # DA volts = V / 20
        assert device_volts(out, "Real Voltage") == pytest.approx((5.0, 1.5))  # gate open
        assert out.read_back_V() == pytest.approx((100.0, 30.0))
        out.write(150.0, 0.0)
        assert device_volts(out) == pytest.approx((7.5, 0.0))
        out.zero()
        assert device_volts(out) == (0.0, 0.0)
        out.write(40.0, 20.0)
        core = out.core
        sent: list = []
        set_property = core.setProperty
        core.setProperty = lambda *a: (sent.append(a), set_property(*a))[1]
    assert sent == [("V1", "Voltage", 0.0), ("V2", "Voltage", 0.0)]  # 0 V at close
    assert list(core.getLoadedDevices()) == ["Core"]  # devices unloaded
    out.close()  # idempotent
    with pytest.raises(HardwareError, match="closed"):
        out.write(1.0, 1.0)


@pytest.mark.parametrize("bad", [(150.01, 0.0), (0.0, -0.1), (float("nan"), 1.0),
                                 (1.0, float("inf"))])
def test_limits_checked_before_any_write(mm_demo_dir: Path, bad) -> None:
    out = MMVoltageOutput(da_profile(mm_demo_dir))
    try:
        out.write(60.0, 40.0)
        with pytest.raises(VoltageLimitError, match="outside the allowed range"):
            out.write(*bad)
        assert device_volts(out) == pytest.approx((3.0, 2.0))  # untouched
    finally:
        out.close()


def test_failed_write_zeroes_and_reports(mm_demo_dir: Path) -> None:
    out = MMVoltageOutput(da_profile(mm_demo_dir))
    try:
        out.write(60.0, 40.0)
        out.core.unloadDevice("V2")  # the second DA disappears underneath
        with pytest.raises(HardwareError, match="V1=100 V, V2=50 V failed.*zeroing failed"):
            out.write(100.0, 50.0)  # V2 cannot be zeroed: the message says so
        assert float(out.core.getProperty("V1", "Voltage")) == 0.0  # V1 was set, then zeroed
    finally:
        with pytest.raises(HardwareError, match="V1=0 V, V2=0 V failed"):
            out.close()  # reports the device it cannot zero, and still releases
    assert list(out.core.getLoadedDevices()) == ["Core"]


def test_device_limits_and_types_checked_at_open(mm_demo_dir: Path) -> None:
    with pytest.raises(HardwareError, match=r"accepts 0…10 V but v_max_V=300.*needs 0…15 V"):
        MMVoltageOutput(da_profile(mm_demo_dir, daq_range_V=(0.0, 15.0), v_max_V=300.0))
    with pytest.raises(HardwareError, match="'V1' is not a signal-output"):
        MMVoltageOutput(da_profile(mm_demo_dir, v1_channel="DCam"))
    with pytest.raises(HardwareError, match="voltage_property='Volts'.*'Voltage'"):
        MMVoltageOutput(da_profile(mm_demo_dir, voltage_property="Volts"))
    with pytest.raises(HardwareError, match="cannot load the DA devices.*MICROMANAGER_PATH"):
        MMVoltageOutput(da_profile(mm_demo_dir / "nothing-here"))


def test_devices_from_a_configuration_file(mm_demo_dir: Path, tmp_path: Path) -> None:
    (tmp_path / "da.cfg").write_text(
        "Device,Left,DemoCamera,D-DA\nDevice,Right,DemoCamera,D-DA2\n"
        "Property,Core,Initialize,1\n")
    (tmp_path / "p.toml").write_text(textwrap.dedent(f"""
        name = "cfg-da"
        [camera]
        kind = "micromanager"
        config = "scope.cfg"
        pixel_um = 0.2
        [output]
        kind = "micromanager"
        config = "da.cfg"
        micromanager_path = "{mm_demo_dir}"
        v1_channel = "Left"
        v2_channel = "Right"
        daq_range_V = [0.0, 10.0]
        amplifier_gain_V_per_V = 20.0
        v_max_V = 200.0
    """))
    prof = load_profile(tmp_path / "p.toml")
    assert prof.output.config == tmp_path.resolve() / "da.cfg"
    out = open_output(prof.output)
    try:
        assert isinstance(out, MMVoltageOutput) and out.labels == ("Left", "Right")
        out.write(200.0, 10.0)
        assert float(out.core.getProperty("Left", "Voltage")) == pytest.approx(10.0)
        assert float(out.core.getProperty("Right", "Voltage")) == pytest.approx(0.5)
        spec = out.guardian_spec()
        assert spec["config"] == str(tmp_path.resolve() / "da.cfg") and spec["devices"] == []
    finally:
        out.close()


GUARDIAN = textwrap.dedent("""
    import json, sys
    import pymmcore
    import ekstretch.hardware.mm_output as mm_output
    spec = json.loads(sys.argv[1])
    seen = {}

    class Observed(pymmcore.CMMCore):
        def initializeDevice(self, label):  # a device still holding a voltage when reopened
            super().initializeDevice(label)
            self.setProperty(label, "Voltage", 7.0)

        def unloadAllDevices(self):
            seen.update({lab: float(self.getProperty(lab, "Voltage")) for lab in spec["labels"]})
            super().unloadAllDevices()

    def new_core(paths):
        core = Observed()
        core.setDeviceAdapterSearchPaths(paths)
        return core

    mm_output._new_core = new_core
    mm_output.zero_from_spec(spec)
    print(json.dumps(seen))
""")



def test_guardian_spec_zeroes_in_a_fresh_process(mm_demo_dir: Path) -> None:
    out = MMVoltageOutput(da_profile(mm_demo_dir))
    try:
        out.write(100.0, 50.0)
        spec = out.guardian_spec()
    finally:
        out.close()
    assert spec == {
        "kind": "mm_da", "adapter_paths": [str(mm_demo_dir)], "config": None,
        "devices": [{"label": "V1", "adapter": "DemoCamera", "device": "D-DA"},
                    {"label": "V2", "adapter": "DemoCamera", "device": "D-DA2"}],
        "labels": ["V1", "V2"], "voltage_property": "Voltage",
    }
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    res = subprocess.run([sys.executable, "-c", GUARDIAN, json.dumps(spec)], env=env,
                         capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == {"V1": 0.0, "V2": 0.0}  # 7 V held → zeroed, unloaded
    with pytest.raises(ValueError, match="not 'mm_da'"):
        zero_from_spec({"kind": "nidaqmx"})
    bad = {**spec, "adapter_paths": [str(mm_demo_dir / "nothing-here")]}
    with pytest.raises(HardwareError, match="guardian: cannot load"):
        zero_from_spec(bad)


def test_demo_profile_outputs(mm_demo_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MICROMANAGER_PATH", str(mm_demo_dir))
    prof = load_profile("demo")
    assert prof.output.kind == "micromanager" and prof.camera.roi_mode == "software"
    out = open_output(prof.output)
    try:
        assert out.v_max_V == 200.0
        out.write(200.0, 100.0)
        assert device_volts(out) == pytest.approx((10.0, 5.0))
        assert out.guardian_spec()["adapter_paths"] == [str(mm_demo_dir)]
    finally:
        out.close()
