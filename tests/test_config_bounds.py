"""Settings that cannot hurt: finite, bounded values; the P gain against the predicted
instability gain; one-line refusals on the command line (exit code 2, no traceback)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from ekstretch.analysis.theory import feedback_gain_limits_V_per_um
from ekstretch.cli import main
from ekstretch.config import (
    UNSTABLE_GAIN_FACTOR,
    UNSTABLE_GAIN_FACTOR_ALLOWED,
    ConfigError,
    Settings,
    gain_limit_V_per_um,
    instability_gain_V_per_um,
    load_settings,
    predicted_field_coefficients,
    validate_for_run,
)


def _err(overrides=None, toml=None, preset=None) -> str:
    with pytest.raises(ConfigError) as exc:
        load_settings(preset, toml, overrides)
    msg = str(exc.value)
    assert "\n" not in msg and msg.isprintable(), msg
    return msg


@pytest.mark.parametrize(
    ("overrides", "needles"),
    [
        ({"object": {"mobility_um2_per_V_s": math.nan}},
         ["object.mobility_um2_per_V_s = nan", "not a finite number",
          "-200000 <= mobility_um2_per_V_s <= 200000"]),
        ({"object": {"mobility_um2_per_V_s": 0.0}}, ["mobility_um2_per_V_s=0.0", "[10, 200000]"]),
        ({"control": {"gain_V_per_um": math.inf}},
         ["control.gain_V_per_um = inf", "not a finite number"]),
        ({"control": {"watchdog_frames": math.inf}},
         ["control.watchdog_frames = inf", "1 <= watchdog_frames <= 1000"]),
        ({"control": {"watchdog_frames": 0.5}}, ["watchdog_frames = 0.5", "1 <= watchdog_frames"]),
        ({"control": {"watchdog_frames": 500}, "timing": {"frame_s": 0.05}},
         ["watchdog_frames=500", "25 s without a frame", "<= 10 s"]),
        ({"device": {"electronics": {"v_max_V": math.inf}}},
         ["device.electronics.v_max_V = inf", "0 < v_max_V <= 1000"]),
        ({"timing": {"frame_s": 1e-9, "exposure_s": 1e-9}},
         ["timing.frame_s = 1e-09", "0.001 <= frame_s <= 1"]),
        # frame shorter than the rolling readout of the search frame (600 rows × 20 µs)
        ({"timing": {"frame_s": 0.01, "exposure_s": 0.005, "dt_s": 1e-3}},
         ["frame_s=0.01", "search_px=600 rows", "12 ms", "frame_s >= 0.012"]),
        # and of the tracking ROI (readout + transfer + processing)
        ({"timing": {"frame_s": 0.002, "exposure_s": 0.001, "dt_s": 2.5e-4},
          "tracking": {"search_px": 64, "roi_px": 128}},
         ["roi_px=128", "readout + transfer + processing", "frame_s >= 0.0026"]),
        ({"timing": {"exposure_s": 1e-6}}, ["exposure_s=1e-06", "min_exposure_us", "1e-05"]),
        ({"tracking": {"search_px": 1100}, "device": {"camera": {"sensor_height_px": 1024}}},
         ["search_px=1100", "exceeds the sensor", "<= 1024"]),
        ({"device": {"geometry": {"grid_um": 0.2}}},
         ["grid_um=0.2", "4000 cells", "<= 1000"]),
        ({"device": {"geometry": {"arm_resistance_factors": [1, 1, 1, math.nan]}}},
         ["arm_resistance_factors[3] = nan", "not a finite number"]),
        ({"timing": {"frame_s": 1.0, "exposure_s": 0.01, "dt_s": 1e-5}},
         ["dt_s=1e-05", "100000 simulation steps", "dt_s >= frame_s/20000"]),
        ({"seed": 2**70}, ["seed = 1180591620717411303424", "seed <= 9.22337e+18"]),
        ({"object": {"name": "../../etc"}}, ["object.name", "pattern"]),
        ({"sample": {"mixture": {"t4": -1.0}}}, ["mixture['t4']=-1.0", "[0, 1e6]"]),
        ({"control": {"predictive_gain_scale": 3}}, ["predictive_gain_scale = 3", "<= 1.5"]),
    ],
)
def test_bad_values_are_refused_in_one_line(overrides, needles) -> None:
    msg = _err(overrides)
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_many_errors_stay_on_one_line() -> None:
    bad = {"timing": {"frame_s": math.nan, "exposure_s": math.inf, "dt_s": -1.0,
                      "blur_samples": 0, "frame_ms": 2}}
    msg = _err(bad)
    assert msg.startswith("invalid settings: timing.frame_s = nan")
    assert msg.endswith("; and 1 more")  # five problems, four shown


def test_unknown_key_with_line_breaks_is_escaped(tmp_path) -> None:
    path = tmp_path / "s.toml"
    path.write_text('[timing]\n"frame\\nms\\u2028" = 1\n')
    msg = _err(toml=path)
    assert "'frame\\\\nms" in msg or "frame\\nms" in msg
    assert "unknown setting" in msg


def test_settings_file_problems(tmp_path) -> None:
    raw = tmp_path / "latin1.toml"
    raw.write_bytes(b"[object]\nname = \"b\xe9ad\"\n")
    assert "not UTF-8 text (byte 0xe9 at offset 18)" in _err(toml=raw)
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (1 << 20) + "\n")
    assert "allowed: at most 1048576" in _err(toml=big)
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 40 + "]" * 40 + "\n")
    assert "nested deeper than 12" in _err(toml=deep)
    assert "not a regular file" in _err(toml=tmp_path)
    pre = tmp_path / "pre.toml"
    pre.write_text("preset = [1, 2]\n")
    assert "preset = [1, 2]" in _err(toml=pre)


# ---------------------------------------------------------------------------------------------
# the instability gain
# ---------------------------------------------------------------------------------------------


_INSTANT = {"timing": {"exposure_s": 1e-7}, "device": {"camera": {"min_exposure_us": 0.1}}}
"""A near-instantaneous exposure (0.1 µs), the sampling of the closed forms."""


def test_frame_timing_instability_gain_is_the_exact_ar2_limit() -> None:
    """Delay one frame, near-instantaneous exposure: the upper end of the stable interval of
    the exact AR(2) trap, κ = ε̇/(e^{ε̇tₛ} − 1), from analysis.theory."""
    s = load_settings("bead190", overrides=_INSTANT)
    drift, strain = predicted_field_coefficients(s)
    assert drift == pytest.approx(2.455, rel=2e-3)  # docs/device.md
    for vs in (0.0, 50.0, 150.0):
        g_star = instability_gain_V_per_um(s, "frame", vs_V=vs)
        exact = feedback_gain_limits_V_per_um(drift, strain * vs, s.timing.frame_s)[1]
        assert g_star == pytest.approx(exact, rel=2e-4), vs


def test_asap_instability_gain_matches_the_fractional_delay_closed_form() -> None:
    """No strain (Vs = 0), instantaneous exposure, delay δ < tₛ/2: x_{n+1} = (1 − κ(tₛ−δ)) x_n
    − κδ x_{n−1} is stable for κ < min(1/δ, 2/(tₛ − 2δ)) (Jury)."""
    s = load_settings("bead190", overrides=_INSTANT)
    cam, roi = s.device.camera, s.tracking.roi_px
    delay = cam.readout_s(roi) + cam.transfer_s(roi * roi) + s.control.processing_s
    kappa = min(1 / delay, 2 / (s.timing.frame_s - 2 * delay))
    drift, _ = predicted_field_coefficients(s)
    assert instability_gain_V_per_um(s, "asap", vs_V=0.0) == pytest.approx(
        kappa / drift, rel=2e-4)


def test_gain_bound_and_the_unstable_override() -> None:
    s = load_settings("bead190", overrides={"control": {"timing": "frame"}})
    limit, g_star = gain_limit_V_per_um(s)
    assert limit == pytest.approx(UNSTABLE_GAIN_FACTOR * g_star)
    # the paper: escape above ~11.5 V/µm at 35 ms frames, one frame of latency
    assert 10.5 < g_star < 12.5
    validate_for_run(s)
    validate_for_run(s, gain_V_per_um=0.99 * limit)  # past the instability: allowed to show it
    with pytest.raises(ConfigError) as exc:
        validate_for_run(s, gain_V_per_um=1.01 * limit)
    msg = str(exc.value)
    assert "control.gain_V_per_um" in msg and "predicted instability gain" in msg
    assert f"<= {limit:.3g}" in msg and "allow_unstable_gain" in msg and "\n" not in msg
    s.control.allow_unstable_gain = True
    validate_for_run(s, gain_V_per_um=1.01 * limit)
    validate_for_run(s, gain_V_per_um=0.99 * UNSTABLE_GAIN_FACTOR_ALLOWED * g_star)
    with pytest.raises(ConfigError, match="even with allow_unstable_gain"):
        validate_for_run(s, gain_V_per_um=1e9)


def test_validate_for_run_rechecks_values_assigned_after_loading() -> None:
    s = load_settings()
    s.timing.frame_s = 0.005  # the sub-model accepts it; the camera cannot read 600 rows
    with pytest.raises(ConfigError, match="search_px=600 rows"):
        validate_for_run(s)
    s = load_settings()
    with pytest.raises(ConfigError, match="timing = 'fast'"):
        validate_for_run(s, "fast")
    with pytest.raises(ConfigError, match="Vs = 250"):
        validate_for_run(s, vs_V=250.0)
    with pytest.raises(ConfigError, match="gain_V_per_um = nan"):
        validate_for_run(s, gain_V_per_um=math.nan)


def test_hardware_profile_limits() -> None:
    from ekstretch.hardware.profile import HardwareProfile

    prof = HardwareProfile.model_validate({
        "name": "rig", "camera": {"config": "x.cfg", "readout_s": 0.05},
        "output": {"v_max_V": 150.0, "amplifier_gain_V_per_V": 15.0}})
    s = load_settings()
    with pytest.raises(ConfigError, match="v_max_V <= output.v_max_V = 150"):
        validate_for_run(s, hardware=prof)
    s.device.electronics.v_max_V = 150.0
    with pytest.raises(ConfigError, match="frame_s >= camera.readout_s = 0.05"):
        validate_for_run(s, hardware=prof)
    s.timing.frame_s = s.timing.exposure_s = 0.05
    validate_for_run(s, hardware=prof)


def test_every_preset_passes_the_run_check() -> None:
    for name in ("bead190", "bead800", "bead930", "lambda", "t4"):
        for timing in ("asap", "frame"):
            validate_for_run(load_settings(name), timing)
    assert isinstance(load_settings(), Settings)


# ---------------------------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------------------------


def _refusal(args: list[str]) -> str:
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2, (res.output, res.exception)
    # fit_time_step (commands/experiment.py) may print a "note:" about shrunk ROIs first
    err = "\n".join(ln for ln in res.stderr.strip().splitlines() if not ln.startswith("note:"))
    assert err.startswith("Error: ") and "\n" not in err, err
    assert "Traceback" not in res.output and "Usage:" not in res.output
    return err


def test_cli_refusals_are_one_line(tmp_path) -> None:
    out = str(tmp_path / "run")
    nan = tmp_path / "nan.toml"
    nan.write_text("[object]\nmobility_um2_per_V_s = nan\n")
    raw = tmp_path / "raw.toml"
    raw.write_bytes(b"[timing]\nframe_s = 0.1\n\xff\xfe\n")
    vmax = tmp_path / "vmax.toml"
    vmax.write_text("[device.electronics]\nv_max_V = inf\n")
    wd = tmp_path / "wd.toml"
    wd.write_text("[control]\nwatchdog_frames = inf\n")
    cases = [
        (["--gain", "1e9"], "gain_V_per_um = 1000000000.0"),
        (["--gain", "100"], "predicted instability gain"),
        (["--gain", "inf"], "gain_V_per_um = inf"),
        (["--config", str(nan)], "mobility_um2_per_V_s = nan"),
        (["--config", str(raw)], "not UTF-8"),
        (["--config", str(vmax)], "v_max_V = inf"),
        (["--config", str(wd)], "watchdog_frames = inf"),
        (["--frame-ms", "1e-6"], "timing.frame_s = 1e-09"),
    ]
    for extra, needle in cases:
        assert needle in _refusal(["trap", "--duration", "1", "--out", out, *extra])
    assert not Path(out).exists()  # refused before anything was created


def test_cli_refusal_in_a_fresh_process(tmp_path) -> None:
    """The real process: exit code 2, one line on stderr, nothing on stdout, no hang."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "ekstretch.cli", "trap", "--gain", "1e9",
                        "--duration", "1", "--out", str(tmp_path / "r")],
                       capture_output=True, text=True, timeout=60, env=env)
    elapsed = time.perf_counter() - t0
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.count("\n") == 1 and p.stderr.startswith("Error: "), p.stderr
    assert elapsed < 30  # import time on a loaded machine; measured ≈ 1–2 s idle
