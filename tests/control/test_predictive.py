"""Predictive (Kalman + latency-compensating) controller: filter consistency, σ against the exact
theory on a fine-step plant, adaptation, clamping, loss coasting, and a short twin trap."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest
from click.testing import CliRunner

from ekstretch.analysis.theory import ou_step_noise_variance_um2, trap_optimum_theory
from ekstretch.control.controllers import (
    CONTROLLERS,
    ControlInput,
    ProportionalController,
    controller_params,
    make_controller,
)
from ekstretch.control.predictive import PredictiveController, segment_transition

C_DRIFT = 2.455  # µm/(s·V)
KS = 0.01606  # 1/(s·V)
VS = 50.0
D = 2.0
TS = 0.035


@dataclass
class PlantRun:
    true_mean: np.ndarray  # exposure-mean x, µm
    x_end: np.ndarray  # x at the end of each exposure, µm
    v: np.ndarray  # (n, 2) commanded voltages
    est: np.ndarray  # controller's x estimate after each update (NaN for P)
    est_var: np.ndarray


def run_plant(ctrl, n_frames: int, *, exposure_s: float, delay_s: float, seed: int,
              meas_noise_um: float = 0.01, n_sub: int = 35, x0: float = 0.0,
              drift=lambda n: C_DRIFT, strain=lambda n: KS, lost=lambda n: False,
              v_max: float = 200.0) -> PlantRun:
    """Fine-step exact OU plant, independent of the controller's model: x relaxes/expands at
    ε̇ = k_s·(V1+V2)/2, drifts at −c·(V1−V2)/2, y relaxes at −ε̇; the camera reports the
    exposure average (trapezoid over the sub-steps) plus Gaussian localisation noise."""
    rng = np.random.default_rng(seed)
    dt = TS / n_sub
    ne = round(exposure_s / dt)
    nd = round(delay_s / dt)
    x, y = x0, 0.0
    v1 = v2 = VS
    pending: list[tuple[int, float, float]] = []
    out = PlantRun(*(np.full(n_frames, np.nan) for _ in range(2)), np.zeros((n_frames, 2)),
                   np.full(n_frames, np.nan), np.full(n_frames, np.nan))
    step = 0
    for n in range(n_frames):
        c, ks = drift(n), strain(n)
        ax = ay = 0.0
        for k in range(n_sub):
            while pending and pending[0][0] <= step:
                _, v1, v2 = pending.pop(0)
            lam = ks * 0.5 * (v1 + v2)
            vel = -c * 0.5 * (v1 - v2)
            z = lam * dt
            g = math.expm1(z) / z if z != 0 else 1.0
            xn = math.exp(z) * x + dt * g * vel + math.sqrt(
                2 * D * dt * (math.expm1(2 * z) / (2 * z) if z != 0 else 1.0)
            ) * rng.standard_normal()
            yn = math.exp(-z) * y + math.sqrt(
                2 * D * dt * (math.expm1(-2 * z) / (-2 * z) if z != 0 else 1.0)
            ) * rng.standard_normal()
            if k < ne:
                ax += 0.5 * (x + xn)
                ay += 0.5 * (y + yn)
            x, y = xn, yn
            step += 1
            if k == max(ne, 1) - 1:
                zx = ax / ne if ne else x
                zy = ay / ne if ne else y
                out.true_mean[n], out.x_end[n] = zx, x
                found = not lost(n)
                mx = zx + meas_noise_um * rng.standard_normal()
                my = zy + meas_noise_um * rng.standard_normal()
                inp = ControlInput(step * dt, found, mx if found else math.nan,
                                   my if found else math.nan, TS, exposure_s, delay_s)
                o1, o2 = ctrl.update(inp)
                assert 0.0 <= o1 <= v_max and 0.0 <= o2 <= v_max
                out.v[n] = o1, o2
                if isinstance(ctrl, PredictiveController):
                    out.est[n] = ctrl.position_estimate_um
                    out.est_var[n] = ctrl.position_variance_um2
                pending.append((step + nd, o1, o2))
                pending.sort()
    return out


def predictive(**kw) -> PredictiveController:
    args = dict(vs_V=VS, v_max_V=200.0, drift_um_per_s_per_V=C_DRIFT,
                strain_rate_per_s_per_V=KS, diffusion_um2_per_s=D, meas_noise_um=0.01)
    args.update(kw)
    return PredictiveController(**args)


def test_segment_transition_limits_and_exact_variance():
    tr = segment_transition(0.0, 0.01, 2.0)
    assert tr.phi == pytest.approx(np.array([[1.0, 0.0], [0.01, 1.0]]))
    assert tr.gamma == pytest.approx([0.01, 0.5e-4])
    assert tr.q == pytest.approx(np.array([[4e-2, 2e-4], [2e-4, 4e-6 / 3]]), rel=1e-12)
    # the position variance equals the exact OU step noise, on both sides of the series limit
    for lam, h in ((0.8, 0.035), (30.0, 0.035), (-30.0, 0.035)):
        q = segment_transition(lam, h, 2.0).q
        assert q[0, 0] == pytest.approx(ou_step_noise_variance_um2(2.0, lam, h), rel=1e-12)
        assert np.all(np.linalg.eigvalsh(q) > 0)
    a = segment_transition(0.4999 / 0.035, 0.035, 2.0).q
    b = segment_transition(0.5001 / 0.035, 0.035, 2.0).q
    assert a == pytest.approx(b, rel=1e-3)


def test_kalman_filter_error_matches_its_variance():
    ctrl = predictive(adapt=False, meas_noise_um=0.05)
    r = run_plant(ctrl, 3000, exposure_s=0.005, delay_s=0.0027, seed=11, meas_noise_um=0.05)
    err = (r.est - r.x_end)[100:]
    ratio = np.mean(err**2) / np.mean(r.est_var[100:])
    assert 0.85 < ratio < 1.15
    assert abs(np.mean(err)) < 4 * np.std(err) / math.sqrt(err.size / 3)
    nu = np.array([v for v, _ in ctrl.innovations])[100:]
    s = np.array([s for _, s in ctrl.innovations])[100:]
    assert 0.88 < np.mean(nu**2 / s) < 1.12


@pytest.mark.parametrize(("delay_s", "frames_of_noise"), [(0.0027, 1), (TS, 2)])
def test_sigma_matches_exact_prediction_error(delay_s, frames_of_noise):
    """Instantaneous measurements: deadbeat leaves exactly the unpredictable diffusion from the
    measurement to the next (asap) or next-but-one (one frame of delay) frame: Var = q(k·tₛ)."""
    eps = KS * VS
    ctrl = predictive(adapt=False, meas_noise_um=0.002)
    r = run_plant(ctrl, 4000, exposure_s=0.0, delay_s=delay_s, seed=5, meas_noise_um=0.002)
    var = np.var(r.true_mean[50:])
    q = ou_step_noise_variance_um2(D, eps, frames_of_noise * TS)
    assert var / q == pytest.approx(1.0, abs=0.08)


def test_predictive_beats_best_p_with_one_frame_delay_on_same_plant():
    """The same plant under the paper's P law at its theoretical best gain reproduces the AR(2)
    theory (validating the plant); the predictive law with the same delay is tighter."""
    eps = KS * VS
    opt = trap_optimum_theory(C_DRIFT, eps, D, TS, delay_frames=1)
    p = run_plant(ProportionalController(opt.gain_V_per_um, VS, 200.0), 4000, exposure_s=0.0,
                  delay_s=TS, seed=6)
    assert np.std(p.true_mean[50:]) / opt.sigma_x_um == pytest.approx(1.0, abs=0.06)
    k = run_plant(predictive(adapt=False), 4000, exposure_s=0.0, delay_s=TS, seed=6)
    assert np.std(k.true_mean[50:]) < 0.93 * opt.sigma_x_um


def test_exposure_averaging_and_asap_reach_the_floor():
    """5 ms strobed exposure, 2.7 ms actuation delay (the twin's bead190 asap numbers)."""
    r = run_plant(predictive(), 3000, exposure_s=0.005, delay_s=0.0027, seed=7)
    floor = math.sqrt(2 * D * TS)
    assert np.std(r.true_mean[50:]) / floor == pytest.approx(1.0, abs=0.06)
    # full-frame exposure (DNA presets): still stable and close to the floor
    r = run_plant(predictive(), 2000, exposure_s=TS, delay_s=0.0027, seed=8)
    assert np.std(r.true_mean[50:]) / floor < 1.1


def test_adapts_to_a_step_in_drift():
    def drift(n: int) -> float:
        return C_DRIFT * (0.5 if n >= 500 else 1.0)

    fixed = run_plant(predictive(adapt=False), 2500, exposure_s=0.005, delay_s=0.0027,
                      seed=9, drift=drift)
    ctrl = predictive(adapt=True)
    adapt = run_plant(ctrl, 2500, exposure_s=0.005, delay_s=0.0027, seed=9, drift=drift)
    assert ctrl.drift_estimate_um_per_s_per_V == pytest.approx(0.5 * C_DRIFT, rel=0.15)
    floor = math.sqrt(2 * D * TS)
    late_fixed = np.std(fixed.true_mean[1000:])
    late_adapt = np.std(adapt.true_mean[1000:])
    # a model with twice the true drift halves the loop gain: Var = q/(1 − 0.5²) without adaptation
    assert late_fixed / floor == pytest.approx(math.sqrt(1 / 0.75), abs=0.07)
    assert late_adapt / floor < 1.06
    assert late_adapt < 0.93 * late_fixed


def test_adapts_to_a_step_in_strain_rate():
    ks0 = 0.04  # ε̇ = 2 /s at 50 V, stepping to 8 /s

    def strain(n: int) -> float:
        return ks0 * (4.0 if n >= 300 else 1.0)

    ctrl = predictive(strain_rate_per_s_per_V=ks0, adapt=True)
    run_plant(ctrl, 2300, exposure_s=0.005, delay_s=0.0027, seed=10, strain=strain)
    assert ctrl.strain_rate_estimate_per_s_per_V > 2.5 * ks0
    fixed = predictive(strain_rate_per_s_per_V=ks0, adapt=False)
    run_plant(fixed, 10, exposure_s=0.005, delay_s=0.0027, seed=10, strain=strain)
    assert fixed.strain_rate_estimate_per_s_per_V == ks0


def test_clamping_is_respected_and_predicted():
    """Far off-centre at a low Vs: the outputs saturate, the filter knows it."""
    vs, vmax = 5.0, 20.0
    ctrl = predictive(vs_V=vs, v_max_V=vmax, adapt=False)
    r = run_plant(ctrl, 400, exposure_s=0.005, delay_s=0.0027, seed=12, x0=15.0, v_max=vmax)
    first = r.v[0]
    assert first[1] == 0.0 or first[0] == vmax  # clamped at the start
    assert np.all(r.v >= 0) and np.all(r.v <= vmax)
    inside = np.nonzero(np.abs(r.true_mean) < 1.0)[0]
    # brought in about as fast as the saturated drift c·v_max/2 allows
    fastest = 14.0 / (C_DRIFT * vmax / 2 * TS)
    assert inside.size and fastest - 2 < inside[0] < fastest + 3
    nu = np.array([v for v, _ in ctrl.innovations])
    s = np.array([s for _, s in ctrl.innovations])
    assert np.all(np.abs(nu[:20]) < 5 * np.sqrt(s[:20]))  # saturation predicted, no surprises
    floor = math.sqrt(2 * D * TS) * math.sqrt(ou_step_noise_variance_um2(D, KS * vs, TS)
                                              / (2 * D * TS))
    assert np.std(r.true_mean[100:]) / floor < 1.12


def test_loss_coasts_then_falls_back():
    ctrl = predictive(adapt=False, coast_frames=3)
    short = lambda n: 500 <= n < 503  # noqa: E731
    long = lambda n: 800 <= n < 810  # noqa: E731
    r = run_plant(ctrl, 1100, exposure_s=0.005, delay_s=0.0027, seed=13,
                  lost=lambda n: short(n) or long(n))
    # coasting: still steering on the prediction (not V1 = V2)
    assert np.all(np.abs(r.v[500:503, 0] - r.v[500:503, 1]) > 1e-9)
    assert np.all(np.abs(r.v[800:803, 0] - r.v[800:803, 1]) > 1e-9)
    # beyond coast_frames: V1 = V2 = Vs
    assert np.allclose(r.v[803:810], VS)
    # the coasted frames stay near the trap (two frames of prediction ≈ σ√2 each)
    floor = math.sqrt(2 * D * TS)
    assert np.max(np.abs(r.true_mean[500:504])) < 5 * floor
    # and after re-acquisition the trap is as tight as before
    assert np.std(r.true_mean[830:]) / floor < 1.15


def test_same_frame_twice_gives_the_same_answer():
    ctrl = predictive()
    inp = ControlInput(0.04, True, 0.3, 0.1, TS, 0.005, 0.0027)
    a = ctrl.update(inp)
    assert ctrl.update(inp) == a
    nxt = ctrl.update(ControlInput(0.075, True, 0.2, 0.1, TS, 0.005, 0.0027))
    assert nxt != a


def test_not_found_before_first_fix_and_reset():
    ctrl = predictive()
    assert ctrl.update(ControlInput(0.04, False, math.nan, math.nan, TS, 0.005, 0.0)) == (VS, VS)
    ctrl.update(ControlInput(0.075, True, 1.0, 0.0, TS, 0.005, 0.0027))
    assert ctrl.position_estimate_um == pytest.approx(1.0)
    ctrl.reset()
    assert math.isnan(ctrl.position_estimate_um)
    assert ctrl.drift_estimate_um_per_s_per_V == C_DRIFT


def test_validation():
    with pytest.raises(ValueError, match="vs_V"):
        predictive(vs_V=300.0)
    with pytest.raises(ValueError, match="drift"):
        predictive(drift_um_per_s_per_V=0.0)
    with pytest.raises(ValueError, match="diffusion"):
        predictive(diffusion_um2_per_s=-1.0)


def _truth_calibration(ins, s):
    from ekstretch.protocols.calibrate import truth_calibration

    return truth_calibration(ins.microscope)


def test_factory_and_params():
    from ekstretch.config import load_settings
    from ekstretch.protocols.backend import make_instrument

    assert set(CONTROLLERS) >= {"proportional", "predictive"}
    p = make_controller("proportional", 2.0, 20.0, 200.0)
    assert isinstance(p, ProportionalController) and p.gain_V_per_um == 2.0
    s = load_settings("bead190", overrides={"control": {"controller": "predictive"}})
    ins = make_instrument(s)
    try:
        cal = _truth_calibration(ins, s)
    finally:
        ins.close()
    assert controller_params("proportional", s, cal) == {}
    k = make_controller("predictive", 2.0, 20.0, 200.0, **controller_params("predictive", s, cal))
    assert isinstance(k, PredictiveController)
    assert k.drift_um_per_s_per_V == cal.drift_um_per_s_per_V
    assert k.diffusion_um2_per_s == s.object.diffusion_um2_per_s
    assert not hasattr(k, "gain_V_per_um")
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("pid", 1.0, 20.0, 200.0)


def test_twin_trap_cli_with_predictive(tmp_path):
    from ekstretch.commands.trap import trap
    from ekstretch.config import load_settings
    from ekstretch.protocols.backend import make_instrument

    s = load_settings("bead190")
    ins = make_instrument(s)
    try:
        cal = _truth_calibration(ins, s)
    finally:
        ins.close()
    cal_path = cal.to_json(tmp_path / "cal.json")
    out = tmp_path / "run"
    res = CliRunner().invoke(trap, [
        "--object", "bead190", "--voltage", "50", "--controller", "predictive",
        "--calibration", str(cal_path), "--duration", "8", "--seed", "2", "--json",
        "--out", str(out)])
    assert res.exit_code == 0, res.output
    sm = json.loads((out / "summary.json").read_text())
    assert sm["stop_reason"] == "completed"
    assert sm["hold_frames"] > 200
    floor = math.sqrt(2 * s.object.diffusion_um2_per_s * s.timing.frame_s)
    assert sm["sigma_x_um"] < 1.2 * floor
