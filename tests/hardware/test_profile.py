"""Hardware profiles: built-ins, the shipped example, validation messages."""

from __future__ import annotations

from pathlib import Path

import pytest

from ekstretch.hardware.profile import ProfileError, builtin_profiles, load_profile

EXAMPLE = """
name = "lab"
[camera]
kind = "micromanager"
config = "scope.cfg"
label = "Camera-1"
sensor_pixel_um = 11.0
magnification = 60.0
[output]
kind = "nidaqmx"
v1_channel = "Dev2/ao0"
v2_channel = "Dev2/ao1"
daq_range_V = [-10.0, 10.0]
amplifier_gain_V_per_V = 20.0
v_max_V = 150.0
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "profile.toml"
    p.write_text(text)
    return p


def test_builtins_load() -> None:
    assert {"twin", "prime95b-ni"} <= set(builtin_profiles())
    twin = load_profile("twin")
    assert twin.is_twin and twin.output.kind == "twin"
    prime = load_profile("prime95b-ni")
    assert prime.camera.label == "Camera-1"
    assert prime.camera.sample_pixel_um == pytest.approx(11.0 / 60.0)
    assert prime.output.v_max_V / prime.output.amplifier_gain_V_per_V <= 10.0


def test_file_profile_resolves_config_next_to_it(tmp_path: Path) -> None:
    prof = load_profile(write(tmp_path, EXAMPLE))
    assert prof.camera.config == tmp_path.resolve() / "scope.cfg"
    assert prof.output.v1_channel == "Dev2/ao0"
    assert prof.output.v_max_V == 150.0


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (("v_max_V = 150.0", "v_max_V = 250.0"), "v_max_V=250.0 needs 12.5 DAQ volts"),
        (("v2_channel = \"Dev2/ao1\"", "v2_channel = \"Dev2/ao0\""), "must be different"),
        (("daq_range_V = [-10.0, 10.0]", "daq_range_V = [1.0, 10.0]"), "0 V must be reachable"),
        (("magnification = 60.0", "magnification = -2"), "camera.magnification = -2"),
        (("label = \"Camera-1\"", "lable = \"Camera-1\""), "camera.lable"),
        (("kind = \"nidaqmx\"", "kind = \"twin\""), "use 'twin' for both or neither"),
        (("magnification = 60.0", "pixel_um = 0.2"), "not both"),
        (("kind = \"micromanager\"", "kind = \"pvcam\""), "camera.kind = 'pvcam'"),
    ],
)
def test_invalid_values_are_named(tmp_path: Path, change: tuple[str, str], needle: str) -> None:
    text = EXAMPLE.replace(*change)
    assert text != EXAMPLE
    with pytest.raises(ProfileError) as err:
        load_profile(write(tmp_path, text))
    assert needle in str(err.value)


def test_missing_and_malformed(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="not found.*built-in: .*twin"):
        load_profile(tmp_path / "nope.toml")
    with pytest.raises(ProfileError, match="malformed TOML"):
        load_profile(write(tmp_path, "name = \n"))
    with pytest.raises(ProfileError, match="config: a Micro-Manager configuration file"):
        load_profile(write(tmp_path, 'name = "x"\n[camera]\nkind = "micromanager"\n'))


def test_demo_profile_and_micromanager_outputs(tmp_path: Path) -> None:
    demo = load_profile("demo")
    assert demo.camera.adapter == "DemoCamera" and demo.camera.device == "DCam"
    assert demo.camera.roi_mode == "software" and demo.camera.config is None
    assert demo.output.kind == "micromanager" and demo.output.adapter == "DemoCamera"
    assert (demo.output.v1_channel, demo.output.v2_channel) == ("D-DA", "D-DA2")
    assert load_profile("prime95b-ni").camera.roi_mode == "software"  # the default
    mm = EXAMPLE.replace('kind = "nidaqmx"', 'kind = "micromanager"\nadapter = "Arduino"')
    prof = load_profile(write(tmp_path, mm))
    assert prof.output.kind == "micromanager" and prof.output.voltage_property == "Voltage"


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (('v1_channel = "Dev2/ao0"\n', ""), "v1_channel: name the Micro-Manager DA device"),
        (('adapter = "Arduino"', 'adapter = "Arduino"\nconfig = "da.cfg"'),
         "either config or adapter, not both"),
        (('adapter = "Arduino"\n', ""), "config: a Micro-Manager configuration file"),
        (('label = "Camera-1"', 'label = "Camera-1"\nroi_mode = "crop"'),
         "camera.roi_mode = 'crop'"),
        (('label = "Camera-1"', 'label = "Camera-1"\nsearch_roi = [0, 0, 0, 10]'),
         "search_roi=[0, 0, 0, 10] must be"),
        (('config = "scope.cfg"', 'adapter = "DemoCamera"'), "adapter and device go together"),
        (('v_max_V = 150.0', 'v_max_V = 150.0\nvoltage_property = ""'),
         "output.voltage_property"),
    ],
)
def test_invalid_micromanager_values_are_named(tmp_path: Path, change: tuple[str, str],
                                               needle: str) -> None:
    mm = EXAMPLE.replace('kind = "nidaqmx"', 'kind = "micromanager"\nadapter = "Arduino"')
    text = mm.replace(*change)
    assert text != mm
    with pytest.raises(ProfileError) as err:
        load_profile(write(tmp_path, text))
    assert needle in str(err.value)


def test_nidaq_output_takes_no_micromanager_devices(tmp_path: Path) -> None:
    text = EXAMPLE.replace('kind = "nidaqmx"', 'kind = "nidaqmx"\nadapter = "DemoCamera"')
    with pytest.raises(ProfileError, match="kind='nidaqmx' takes none"):
        load_profile(write(tmp_path, text))
