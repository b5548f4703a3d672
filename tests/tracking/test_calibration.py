"""Calibration: streak-orientation stagnation fit, velocimetry, drift step test, the
Calibration file, the protocol on the twin, and the ``calibrate`` command."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from scipy import ndimage

from ekstretch.calibration import (
    Calibration,
    CalibrationError,
    VelocitySamples,
    combine_estimates,
    drift_per_volt,
    fit_flow,
    fit_streak_stagnation,
    link_tracks,
    velocity_samples,
)
from ekstretch.commands.calibrate import calibrate
from ekstretch.config import load_settings
from ekstretch.hardware.base import CameraTimeout
from ekstretch.hardware.sim import SimCamera, SimVoltageOutput
from ekstretch.physics.microscope import SimulatedMicroscope
from ekstretch.protocols.calibrate import (
    CalibrationPlan,
    analyse_calibration,
    run_calibration,
    twin_tracer_settings,
)


# ============================================================================ synthetic data
def streak_image(
    rng: np.random.Generator,
    shape: tuple[int, int] = (400, 400),
    xs: float = 203.3,
    ys: float = 196.7,
    n_streaks: int = 300,
    psf_px: float = 1.6,
    background: float = 800.0,
) -> np.ndarray:
    """Long exposure of particles on the analytic hyperbolae x−xs = a·e^{t}, y−ys = b·e^{−t}:
    particles enter at the top or bottom edge at a uniformly random column and are sampled
    at equal time steps until they leave (so intensity ∝ dwell time, as in a real exposure);
    Gaussian PSF, Poisson shot noise, read noise and an offset."""
    ny, nx = shape
    acc = np.zeros(shape)
    edges = (np.arange(ny + 1) - 0.5, np.arange(nx + 1) - 0.5)
    for _ in range(n_streaks):
        x0 = rng.uniform(-0.5, nx - 0.5)
        y0 = -0.5 if rng.random() < 0.5 else ny - 0.5
        t_end = math.log(2 * max(nx, ny) / max(abs(x0 - xs), 1e-3))
        t = np.arange(0.0, t_end, 0.002)
        x = xs + (x0 - xs) * np.exp(t)
        y = ys + (y0 - ys) * np.exp(-t)
        h, _, _ = np.histogram2d(y, x, bins=edges)
        acc += 800.0 * h
    expected = ndimage.gaussian_filter(acc, psf_px) + background
    return rng.poisson(expected) + rng.normal(100.0 * 100, 16.0, shape)


def flow_tracks(
    rng: np.random.Generator,
    *,
    xs: float,
    ys: float,
    eps: float,
    u0: float = 0.0,
    v0: float = 0.0,
    n_particles: int = 60,
    n_frames: int = 120,
    dt: float = 0.035,
    d_px2_per_s: float = 1.0,
    loc_px: float = 0.05,
    half_px: float = 250.0,
) -> pd.DataFrame:
    """Detections (x, y, frame) of particles in dx/dt = ε̇(x−xs)+u0, dy/dt = −ε̇(y−ys)+v0 with
    Brownian motion (exact discretisation of the Ornstein–Uhlenbeck steps) plus localisation
    noise; particles leaving the field are replaced by new ones entering at the top/bottom."""
    cx, cy = xs + u0 / -eps, ys + v0 / eps  # stagnation point with the offsets
    a_x, a_y = math.exp(eps * dt), math.exp(-eps * dt)
    s_x = math.sqrt(d_px2_per_s * (a_x**2 - 1) / eps)
    s_y = math.sqrt(d_px2_per_s * (1 - a_y**2) / eps)
    pos = np.column_stack([rng.uniform(-half_px, half_px, n_particles) + xs,
                           rng.uniform(-half_px, half_px, n_particles) + ys])
    rows = []
    for f in range(n_frames):
        obs = pos + rng.normal(0.0, loc_px, pos.shape)
        rows.append(pd.DataFrame({"x": obs[:, 0], "y": obs[:, 1], "frame": f}))
        pos[:, 0] = cx + a_x * (pos[:, 0] - cx) + rng.normal(0, s_x, n_particles)
        pos[:, 1] = cy + a_y * (pos[:, 1] - cy) + rng.normal(0, s_y, n_particles)
        out = (np.abs(pos[:, 0] - xs) > half_px) | (np.abs(pos[:, 1] - ys) > half_px)
        k = int(out.sum())
        if k:
            pos[out, 0] = rng.uniform(-half_px, half_px, k) + xs
            pos[out, 1] = ys + rng.choice([-1.0, 1.0], k) * half_px * 0.99
    return pd.concat(rows, ignore_index=True)


def samples_from(det: pd.DataFrame, group: int, offset: int, dt: float) -> VelocitySamples:
    tracks = link_tracks(det, 30.0, min_length=5)
    return velocity_samples(tracks, frame_s=dt, group=group, track_offset=offset)


# ============================================================================ streak fit
@pytest.mark.parametrize(("xs", "ys", "seed"), [(203.3, 196.7, 1), (170.6, 231.2, 2)])
def test_streak_fit_recovers_stagnation_point(xs, ys, seed):
    img = streak_image(np.random.default_rng(seed), xs=xs, ys=ys)
    fit = fit_streak_stagnation(img)
    assert abs(fit.x_px - xs) < 0.2
    assert abs(fit.y_px - ys) < 0.2
    assert 0 < fit.sigma_x_px < 0.5 and 0 < fit.sigma_y_px < 0.5
    assert fit.n_pixels > 1000
    # the intensity alone would not do: the summed image is nearly uniform far out
    assert fit.rms_angle_rad < 0.1


def test_streak_fit_start_far_off_converges():
    xs, ys = 203.3, 196.7
    img = streak_image(np.random.default_rng(5), xs=xs, ys=ys)
    fit = fit_streak_stagnation(img, initial_px=(150.0, 250.0))
    assert math.hypot(fit.x_px - xs, fit.y_px - ys) < 0.3


def test_streak_fit_refuses_pure_noise():
    rng = np.random.default_rng(0)
    img = rng.normal(1000.0, 30.0, (300, 300))
    with pytest.raises(CalibrationError, match="confident streak pixels"):
        fit_streak_stagnation(img)


# ============================================================================ velocimetry
def test_flow_fit_recovers_stagnation_point_and_strain_rate():
    rng = np.random.default_rng(11)
    xs, ys, eps, dt = 301.4, 287.9, 1.6, 0.035
    det = flow_tracks(rng, xs=xs, ys=ys, eps=eps, dt=dt)
    samples = samples_from(det, 0, 0, dt)
    fit = fit_flow(samples)
    assert abs(fit.x_px - xs) < 0.2
    assert abs(fit.y_px - ys) < 0.2
    assert abs(fit.strain_rate_per_s / eps - 1) < 0.02
    assert fit.n_tracks > 60 and fit.n_vectors > 3000


def test_flow_fit_errors_are_honest_at_bead_diffusion():
    """190 nm beads (D = 2 µm²/s = 60 px²/s) and 0.3 px localisation noise: the estimates
    lie within 4 standard errors of the truth over several seeds."""
    xs, ys, eps, dt = 301.4, 287.9, 1.6, 0.035
    pulls = []
    for seed in range(4):
        det = flow_tracks(np.random.default_rng(seed), xs=xs, ys=ys, eps=eps, dt=dt,
                          d_px2_per_s=60.0, loc_px=0.3)
        fit = fit_flow(samples_from(det, 0, 0, dt))
        pulls += [(fit.x_px - xs) / fit.sigma_x_px, (fit.y_px - ys) / fit.sigma_y_px,
                  (fit.strain_rate_per_s - eps) / fit.sigma_strain_rate_per_s]
        assert fit.sigma_x_px < 1.5
    assert np.max(np.abs(pulls)) < 4.0
    assert 0.3 < np.sqrt(np.mean(np.square(pulls))) < 2.0


def test_flow_fit_rejects_outliers():
    rng = np.random.default_rng(12)
    xs, ys, eps, dt = 250.0, 260.0, 1.2, 0.035
    good = samples_from(flow_tracks(rng, xs=xs, ys=ys, eps=eps, dt=dt), 0, 0, dt)
    n_bad = len(good) // 20  # 5 % mislinks: large random velocities
    bad = VelocitySamples(
        rng.uniform(0, 500, n_bad), rng.uniform(0, 500, n_bad),
        rng.normal(0, 3000, n_bad), rng.normal(0, 3000, n_bad), np.full(n_bad, dt),
        np.arange(n_bad) + 10_000, np.zeros(n_bad, dtype=np.int64),
    )
    fit = fit_flow(VelocitySamples.concatenate([good, bad]))
    assert fit.n_outliers >= 0.8 * n_bad
    assert abs(fit.x_px - xs) < 0.2 and abs(fit.y_px - ys) < 0.2
    assert abs(fit.strain_rate_per_s / eps - 1) < 0.02


def test_drift_per_volt_from_step_movies():
    rng = np.random.default_rng(13)
    xs, ys, eps, dt, pixel_um = 300.0, 300.0, 1.5, 0.035, 0.183
    k_um = 2.4  # µm/(s·V); V1 > V2 (d > 0) drives towards −x: u0 = −k·d
    d = 10.0
    parts = []
    for g, dv in ((0, 0.0), (1, d), (2, -d)):
        u0 = -k_um * dv / pixel_um
        det = flow_tracks(rng, xs=xs, ys=ys, eps=eps, u0=u0, dt=dt, n_frames=100)
        parts.append(samples_from(det, g, 10_000 * g, dt))
    fit = fit_flow(VelocitySamples.concatenate(parts), max_radius_px=220.0)
    drift, sigma = drift_per_volt(fit, {0: 0.0, 1: d, 2: -d}, pixel_um)
    assert drift > 0
    assert abs(drift / k_um - 1) < 0.02
    assert 0 < sigma < 0.05 * k_um
    assert abs(fit.x_px - xs) < 0.2 and abs(fit.strain_rate_per_s / eps - 1) < 0.02
    with pytest.raises(CalibrationError, match="no step movie"):
        drift_per_volt(fit, {0: 0.0}, pixel_um)


def test_flow_fit_needs_vectors_and_reference_movie():
    z = np.zeros(5)
    few = VelocitySamples(z, z, z, z, z + 0.03, np.arange(5), np.zeros(5, dtype=np.int64))
    with pytest.raises(CalibrationError, match="only 5"):
        fit_flow(few)
    rng = np.random.default_rng(3)
    s = samples_from(flow_tracks(rng, xs=200, ys=200, eps=1.0, n_frames=40), 1, 0, 0.035)
    with pytest.raises(CalibrationError, match="group 0"):
        fit_flow(s)


def test_combine_estimates_inverse_variance_and_birge():
    mean, sigma, birge = combine_estimates([(1.0, 1.0), (3.0, 1.0)])
    assert mean == pytest.approx(2.0)
    assert birge == pytest.approx(math.sqrt(2.0))
    assert sigma == pytest.approx(math.sqrt(0.5) * math.sqrt(2.0))
    mean, sigma, _ = combine_estimates([(1.0, 0.1), (2.0, float("nan"))])
    assert (mean, sigma) == (1.0, 0.1)


# ============================================================================ file format
def _example() -> Calibration:
    return Calibration(
        stagnation_px=(611.25, 608.5), stagnation_sigma_px=(0.4, 0.5), pixel_um=0.183,
        strain_rate_per_s_per_V=0.016, drift_um_per_s_per_V=2.43, voltage_V=100.0,
        method="streak+velocimetry", n_tracks=400, timestamp="2024-01-01T00:00:00+00:00",
        software_version="0.1.0", strain_rate_sigma_per_s_per_V=4e-5, step_V=10.0,
        roi=(300, 300, 600, 600), streak_px=(611.0, 609.0), streak_sigma_px=(1.0, 1.0),
        velocimetry_px=(611.3, 608.4), velocimetry_sigma_px=(0.5, 0.5),
        extra={"n_outliers": 3},
    )


def test_calibration_json_round_trip(tmp_path):
    cal = _example()
    path = cal.to_json(tmp_path / "calibration.json")
    back = Calibration.load(path)
    assert back.stagnation_px == cal.stagnation_px
    assert back.roi == cal.roi and back.extra == cal.extra
    assert math.isnan(back.drift_sigma_um_per_s_per_V)  # NaN is stored as null
    assert json.loads(path.read_text())["format"] == "ekstretch.calibration"
    assert back.to_dict() == cal.to_dict()
    # coordinates
    assert cal.sensor_px_to_um(611.25 + 10, 608.5) == pytest.approx((1.83, 0.0))
    assert cal.um_to_sensor_px(1.83, 0.0) == pytest.approx((621.25, 608.5))
    assert cal.stagnation_in_frame((300, 300, 600, 600)) == (310.75, 308.0)


def test_calibration_load_errors(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        Calibration.load(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match="malformed JSON"):
        Calibration.load(bad)
    d = _example().to_dict()
    for mutate, message in [
        (lambda x: x.pop("pixel_um"), "missing field"),
        (lambda x: x.update(format="other"), "not an ekstretch calibration"),
        (lambda x: x.update(format_version=99), "format_version"),
        (lambda x: x.update(stagnation_px=[1.0]), "malformed field"),
        (lambda x: x.update(drift_um_per_s_per_V=-1.0), "must be > 0"),
        (lambda x: x.update(n_tracks="many"), "malformed field"),
    ]:
        dd = json.loads(json.dumps(d))
        mutate(dd)
        bad.write_text(json.dumps(dd))
        with pytest.raises(CalibrationError, match=message):
            Calibration.load(bad)


def test_analysis_falls_back_to_velocimetry_without_streaks():
    """A streak image without streaks: the stagnation point comes from velocimetry alone,
    converted from frame index px to sensor px (ROI origin + 0.5)."""
    rng = np.random.default_rng(21)
    xs, ys, eps, dt, pixel_um, d, k_um = 300.0, 290.0, 1.5, 0.035, 0.183, 10.0, 2.4
    det, times = {}, {}
    for g, dv in ((0, 0.0), (1, d), (2, -d)):
        det[g] = flow_tracks(rng, xs=xs, ys=ys, eps=eps, u0=-k_um * dv / pixel_um, dt=dt,
                             n_frames=80)
        times[g] = {f: f * dt for f in range(80)}
    streak = rng.normal(1000.0, 30.0, (600, 600))
    plan = CalibrationPlan(voltage_V=100.0, step_V=d, search_range_um=30 * pixel_um)
    cal = analyse_calibration(streak, det, times, {0: 0.0, 1: d, 2: -d},
                              roi=(300, 310, 600, 600), pixel_um=pixel_um, plan=plan,
                              frame_s=dt, exposure_s=dt)
    assert cal.method == "velocimetry" and cal.streak_px is None
    assert "confident streak pixels" in cal.extra["streak_error"]
    assert cal.stagnation_px[0] == pytest.approx(300 + xs + 0.5, abs=0.3)
    assert cal.stagnation_px[1] == pytest.approx(310 + ys + 0.5, abs=0.3)
    assert cal.strain_rate_per_s_per_V == pytest.approx(eps / 100.0, rel=0.02)
    assert cal.drift_um_per_s_per_V == pytest.approx(k_um, rel=0.03)


def test_analysis_refuses_too_few_tracers():
    rng = np.random.default_rng(22)
    det = {g: flow_tracks(rng, xs=300.0, ys=300.0, eps=1.5, u0=-100.0 * dv, n_particles=3,
                          n_frames=60)
           for g, dv in ((0, 0.0), (1, 1.0), (2, -1.0))}
    times = {g: {f: f * 0.035 for f in range(60)} for g in det}
    with pytest.raises(CalibrationError, match="too few free tracer particles"):
        analyse_calibration(np.zeros((600, 600)), det, times, {0: 0.0, 1: 1.0, 2: -1.0},
                            roi=(0, 0, 600, 600), pixel_um=0.183,
                            plan=CalibrationPlan(search_range_um=30 * 0.183),
                            frame_s=0.035, exposure_s=0.035)


# ============================================================================ twin
@pytest.fixture(scope="module")
def twin_run():
    s = twin_tracer_settings(load_settings(None, None, {"seed": 7}))
    mic = SimulatedMicroscope(s)
    cam, out = SimCamera(mic), SimVoltageOutput(mic)
    stages: list[str] = []
    cal = run_calibration(cam, out, mic.clock, s,
                          progress=lambda st, f: stages.append(st))
    return mic, out, cal, stages


def test_twin_calibration_accuracy(twin_run):
    mic, out, cal, stages = twin_run
    mu = abs(mic.settings.object.mobility_um2_per_V_s)
    tx, ty = mic.stagnation_px
    err_um = math.hypot(cal.stagnation_px[0] - tx, cal.stagnation_px[1] - ty) * mic.pixel_um
    assert err_um < 0.5
    true_strain = mic.field_coefficients.strain_rate_per_V * mu
    true_drift = mic.field_coefficients.drift_per_V * mu
    assert abs(cal.strain_rate_per_s_per_V / true_strain - 1) < 0.05
    assert abs(cal.drift_um_per_s_per_V / true_drift - 1) < 0.10
    assert cal.method == "streak+velocimetry"
    assert cal.n_tracks > 100
    assert cal.pixel_um == mic.pixel_um
    # each method on its own is within 1 µm; the combination sits between them
    for px in (cal.streak_px, cal.velocimetry_px):
        assert math.hypot(px[0] - tx, px[1] - ty) * mic.pixel_um < 1.0
    lo, hi = sorted([cal.streak_px[0], cal.velocimetry_px[0]])
    assert lo - 1e-9 <= cal.stagnation_px[0] <= hi + 1e-9


def test_twin_calibration_budget_and_zero_outputs(twin_run):
    mic, out, cal, stages = twin_run
    assert mic.clock.now() <= 60.0
    assert out.v == (0.0, 0.0)
    assert mic.voltages.at(mic.clock.now() + 1e-5) == (0.0, 0.0)  # after the µs slew
    assert stages[0] == "fill" and stages[-1] == "done"
    assert {"streak", "movie 0", "movie +d", "movie -d", "analysis"} <= set(stages)


_SHORT = CalibrationPlan(fill_s=0.3, streak_s=0.5, movie_s=0.5, step_s=1.0)


@pytest.mark.parametrize("fail_after", [3, 35])  # in the streak; in the +d movie (V1 ≠ V2)
def test_outputs_zero_after_camera_failure(fail_after):
    s = twin_tracer_settings(load_settings(None, None, {"seed": 3}))
    mic = SimulatedMicroscope(s)
    cam, out = SimCamera(mic, fail_after=fail_after), SimVoltageOutput(mic)
    seen: list[str] = []
    with pytest.raises(CameraTimeout):
        run_calibration(cam, out, mic.clock, s, plan=_SHORT,
                        progress=lambda st, f: seen.append(st))
    assert out.v == (0.0, 0.0)
    assert mic.voltages.at(mic.clock.now() + 1e-5) == (0.0, 0.0)
    assert out.writes >= 1
    if fail_after == 35:
        assert "movie +d" in seen


def test_twin_without_tracers_fails_cleanly():
    """At the experiment's low concentration there is nothing to calibrate on: a
    CalibrationError, outputs at 0 V."""
    s = load_settings(None, None, {"seed": 4, "sample": {"concentration_pM": 0.0}})
    mic = SimulatedMicroscope(s)
    cam, out = SimCamera(mic), SimVoltageOutput(mic)
    with pytest.raises(CalibrationError):
        run_calibration(cam, out, mic.clock, s, plan=_SHORT)
    assert out.v == (0.0, 0.0)
    assert mic.voltages.at(mic.clock.now() + 1e-5) == (0.0, 0.0)


def test_plan_voltages_checked_before_any_write():
    s = load_settings(None, None, {})
    mic = SimulatedMicroscope(s, inflow=False)
    cam, out = SimCamera(mic), SimVoltageOutput(mic)
    with pytest.raises(ValueError, match="inside"):
        run_calibration(cam, out, mic.clock, s, plan=CalibrationPlan(voltage_V=195.0))
    assert out.writes == 0


def test_twin_tracer_settings_raise_only():
    s = load_settings(None, None, {"sample": {"concentration_pM": 10.0}})
    t = twin_tracer_settings(s)
    assert t.sample.concentration_pM == 10.0 and t.sample.max_objects >= 400
    assert s.sample.max_objects != t.sample.max_objects  # the input is not modified


# ============================================================================ command
def test_cli_calibrate_tracer_refuses_then_forces(tmp_path):
    out = tmp_path / "cal"
    out.mkdir()
    (out / "calibration.json").write_text("{}")
    runner = CliRunner()
    r = runner.invoke(calibrate, ["--tracer", "--out", str(out), "--seed", "2"])
    assert r.exit_code == 2 and "--force" in r.output
    r = runner.invoke(calibrate, ["--tracer", "--out", str(out), "--voltage", "300"])
    assert r.exit_code == 2 and "--voltage" in r.output
    r = runner.invoke(calibrate, ["--tracer", "--out", str(out), "--seed", "2", "--force",
                                  "--json"])
    assert r.exit_code == 0, r.output
    printed = json.loads(r.output)
    cal = Calibration.load(out / "calibration.json")
    assert printed["stagnation_px"] == list(cal.stagnation_px)
    assert cal.voltage_V == 100.0 and cal.step_V == 10.0
    assert cal.strain_rate_per_s_per_V > 0 and cal.drift_um_per_s_per_V > 0
