"""Settings: presets, validation messages, TOML files and ``ekstretch config show``."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from ekstretch.cli import main
from ekstretch.config import (
    PRESETS,
    ConfigError,
    Settings,
    load_settings,
    preset_names,
    settings_for_preset,
)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_loads_with_its_values(name) -> None:
    s = load_settings(name)
    assert isinstance(s, Settings)
    assert s.object.name == name
    for section, values in PRESETS[name].items():
        for key, value in values.items():
            assert getattr(getattr(s, section), key) == pytest.approx(value), (section, key)
    # the object settings a mixture would use are the same
    assert settings_for_preset(name, s) == s.object
    assert s.object.brightness_photons_per_s > 0


def test_default_preset_and_names() -> None:
    assert load_settings().object.name == "bead190"
    assert preset_names() == ["bead190", "bead800", "bead930", "lambda", "t4"]
    t4 = load_settings("t4")
    assert t4.object.kind == "dna" and t4.object.base_pairs == 165_648
    assert t4.object.relaxation_time_s > load_settings("lambda").object.relaxation_time_s


def _error(overrides=None, preset=None, toml=None) -> str:
    with pytest.raises(ConfigError) as exc:
        load_settings(preset, toml, overrides)
    return str(exc.value)


@pytest.mark.parametrize(
    ("overrides", "needles"),
    [
        # negative exposure: field, value, the bound
        ({"timing": {"exposure_s": -0.01}}, ["timing.exposure_s", "-0.01", "1e-07 <= exposure_s"]),
        # voltage above the amplifier limit
        (
            {"control": {"stretch_voltage_V": 250.0}},
            ["control.stretch_voltage_V", "250", "v_max_V=200"],
        ),
        (
            {"device": {"electronics": {"v_max_V": 300.0}}},
            ["v_max_V", "300", "daq_max_V*amplifier_gain_V_per_V = 200"],
        ),
        # unphysical time steps
        ({"timing": {"dt_s": 0.02}}, ["dt_s", "0.02", "dt_s <= 0.005"]),
        (
            {"timing": {"dt_s": 0.004, "frame_s": 0.01, "exposure_s": 0.01}},
            ["dt_s=0.004", "unphysical", "frame_s/4"],
        ),
        (
            {"timing": {"dt_s": 0.006, "frame_s": 0.1, "exposure_s": 0.1}},
            ["dt_s", "0.006", "dt_s <= 0.005"],
        ),
        ({"timing": {"dt_s": 0.0}}, ["timing.dt_s", "0.0", "1e-06 <= dt_s"]),
        # exposure longer than the frame
        ({"timing": {"frame_s": 0.035, "exposure_s": 0.05}}, ["exposure_s=0.05", "frame_s=0.035"]),
        # unknown key
        ({"timing": {"frame_ms": 10}}, ["timing.frame_ms", "10", "unknown setting"]),
        ({"objekt": {"name": "x"}}, ["objekt", "unknown setting"]),
        # other bounds
        ({"device": {"camera": {"qe": 1.5}}}, ["device.camera.qe", "1.5", "0 < qe <= 1"]),
        ({"tracking": {"neighborhood": 4}}, ["neighborhood=4", "odd"]),
        ({"sample": {"mixture": {"phage": 1.0}}}, ["phage", "known", "t4"]),
        ({"object": {"kind": "cell"}}, ["object.kind", "cell", "'bead' or 'dna'"]),
    ],
)
def test_bad_values_name_field_value_and_allowed(overrides, needles) -> None:
    msg = _error(overrides)
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_unknown_preset() -> None:
    msg = _error(preset="t7")
    assert "'t7'" in msg and "bead190" in msg and "t4" in msg
    with pytest.raises(ConfigError, match="t7"):
        settings_for_preset("t7", load_settings())


def test_dna_needs_its_chain_parameters() -> None:
    msg = _error({"object": {"kind": "dna"}})
    assert "base_pairs=0" in msg and "DNA" in msg


def test_malformed_toml_file(tmp_path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('preset = "t4"\n[timing\nframe_s = 0.1\n')
    msg = _error(toml=path)
    assert "malformed TOML" in msg and str(path) in msg


def test_missing_toml_file(tmp_path) -> None:
    assert "not found" in _error(toml=tmp_path / "nope.toml")


def test_bad_value_in_toml_file(tmp_path) -> None:
    path = tmp_path / "s.toml"
    path.write_text("[timing]\nexposure_s = -1.0\n")
    assert "timing.exposure_s = -1.0" in _error(toml=path)


def test_toml_file_with_preset_and_override(tmp_path) -> None:
    path = tmp_path / "run.toml"
    path.write_text(
        'preset = "lambda"\nseed = 7\n[control]\ngain_V_per_um = 3.5\n'
        "[device.geometry]\narm_resistance_factors = [1.0, 1.0, 1.0, 1.0]\n"
    )
    s = load_settings(toml_path=path)
    assert s.object.name == "lambda" and s.object.base_pairs == 48_502
    assert s.control.gain_V_per_um == 3.5  # the file overrides the preset's 2.2
    assert s.timing.frame_s == 0.05  # the rest of the preset stands
    assert s.seed == 7
    assert s.device.geometry.arm_resistance_factors == (1.0, 1.0, 1.0, 1.0)
    # the argument wins over the file's preset; overrides win over the file
    s2 = load_settings("t4", path, {"control": {"gain_V_per_um": 1.0}})
    assert s2.object.name == "t4" and s2.control.gain_V_per_um == 1.0 and s2.seed == 7


def test_config_show_json_for_t4() -> None:
    res = CliRunner().invoke(main, ["config", "show", "--preset", "t4", "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    assert data["object"]["name"] == "t4"
    assert data["object"]["base_pairs"] == 165_648
    assert data["object"]["n_springs"] == 30
    assert data["timing"]["frame_s"] == 0.05
    assert data["control"]["gain_V_per_um"] == 2.2
    assert data == load_settings("t4").model_dump(mode="json")


def test_config_show_rejects_bad_file(tmp_path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[timing]\nexposure_s = -1.0\n")
    res = CliRunner().invoke(main, ["config", "show", "--config", str(path)])
    assert res.exit_code != 0
    assert "timing.exposure_s" in res.output


def test_config_show_text_round_trips_through_toml(tmp_path) -> None:
    src = tmp_path / "run.toml"
    src.write_text('preset = "lambda"\n[control]\ngain_V_per_um = 3.5\n')
    res = CliRunner().invoke(main, ["config", "show", "--config", str(src), "--seed", "3"])
    assert res.exit_code == 0, res.output
    dumped = tmp_path / "dumped.toml"
    dumped.write_text(res.output)
    again = load_settings(toml_path=dumped)
    assert again == load_settings(toml_path=src, overrides={"seed": 3})
    assert again.control.gain_V_per_um == 3.5 and again.object.name == "lambda"
