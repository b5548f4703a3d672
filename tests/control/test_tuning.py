"""Tuning: the exact P-trap theory for any delay/exposure, the P gain scan on the twin, the
predictive identification, and storing/reading the result in the calibration."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from ekstretch.analysis.theory import trap_optimum_theory, trap_sigma_x_theory
from ekstretch.control.controllers import ControlInput, ProportionalController
from ekstretch.control.predictive import predictive_params
from ekstretch.control.tuning import (
    proportional_optimum_theory,
    proportional_sigma_theory,
    tune_proportional,
    tuned_gain_V_per_um,
    with_tuning,
)

C, EPS, D, TS = 2.455, 0.803, 2.0, 0.035


@pytest.mark.parametrize("gain", [1.0, 3.0, 5.5, 9.0])
def test_theory_reduces_to_ar1_and_ar2(gain):
    for delay_frames, delay_s in ((1, TS), (0, 0.0)):
        exact = trap_sigma_x_theory(gain, C, EPS, D, TS, delay_frames)
        ours = proportional_sigma_theory(gain, C, EPS, D, TS, 0.0, delay_s)[0]
        assert ours == pytest.approx(exact, rel=1e-9)


def test_theory_unstable_and_optimum():
    assert proportional_sigma_theory(13.0, C, EPS, D, TS, 0.0, TS) == (math.inf, math.inf)
    g, s = proportional_optimum_theory(C, EPS, D, TS, 0.0, TS)
    ref = trap_optimum_theory(C, EPS, D, TS, 1)
    assert g == pytest.approx(ref.gain_V_per_um, rel=1e-4)
    assert s == pytest.approx(ref.sigma_x_um, rel=1e-7)
    # localisation noise adds to the measured σ only
    t, m = proportional_sigma_theory(5.0, C, EPS, D, TS, 0.005, 0.003, meas_noise_um=0.05)
    t0, _ = proportional_sigma_theory(5.0, C, EPS, D, TS, 0.005, 0.003)
    assert m**2 == pytest.approx(t**2 + 0.05**2)
    assert t > t0


def test_theory_with_exposure_and_delay_matches_simulation():
    """A fine-step plant with a 5 ms exposure and a 2.7 ms delay under P control."""
    rng = np.random.default_rng(3)
    gain, n_sub, te, dl = 9.0, 70, 0.005, 0.0027
    dt = TS / n_sub
    ne, nd = round(te / dt), round(dl / dt)
    ctrl = ProportionalController(gain, 50.0, 200.0)
    n = 6000
    x, v, pending, means, step = 0.0, 0.0, [], np.empty(n), 0
    a = math.exp(EPS * dt)
    g1 = math.expm1(EPS * dt) / EPS
    sd = math.sqrt(D * math.expm1(2 * EPS * dt) / EPS)
    for i in range(n):
        acc = 0.0
        for k in range(n_sub):
            while pending and pending[0][0] <= step:
                v = pending.pop(0)[1]
            xn = a * x + g1 * v + sd * rng.standard_normal()
            if k < ne:
                acc += 0.5 * (x + xn)
            x = xn
            step += 1
            if k == ne - 1:
                means[i] = acc / ne
                v1, v2 = ctrl.update(ControlInput(step * dt, True, means[i], 0.0, TS, te, dl))
                pending.append((step + nd, -C * (v1 - v2) / 2))
    expect = proportional_sigma_theory(gain, C, EPS, D, TS, te, dl)[0]
    assert np.std(means[100:]) / expect == pytest.approx(1.0, abs=0.05)


def _truth_calibration(ins, s):
    from ekstretch.protocols.calibrate import truth_calibration

    return truth_calibration(ins.microscope)


def test_tune_proportional_on_twin_finds_the_optimum():
    from ekstretch.config import load_settings
    from ekstretch.protocols.backend import make_instrument

    s = load_settings("bead190", overrides={"seed": 4})
    ins = make_instrument(s)
    try:
        cal = _truth_calibration(ins, s)
        res = tune_proportional(ins, s, cal, 50.0, "frame", hold_s=10.0)
    finally:
        ins.close()
    ref = trap_optimum_theory(cal.drift_um_per_s_per_V, cal.strain_rate_per_s(50.0),
                              s.object.diffusion_um2_per_s, s.timing.frame_s, 1)
    assert res["theory_gain_V_per_um"] == pytest.approx(ref.gain_V_per_um, rel=0.05)
    assert res["gain_V_per_um"] == pytest.approx(ref.gain_V_per_um, rel=0.2)
    assert len(res["scan"]) >= 5
    assert all(r["stop_reason"] == "completed" for r in res["scan"])


def test_tuning_is_stored_in_the_calibration(tmp_path):
    from ekstretch.calibration import Calibration
    from ekstretch.config import load_settings

    s = load_settings("bead190")
    cal = Calibration(
        stagnation_px=(600.0, 600.0), stagnation_sigma_px=(0.1, 0.1), pixel_um=0.183,
        strain_rate_per_s_per_V=0.016, drift_um_per_s_per_V=2.4, voltage_V=20.0,
        method="streak", n_tracks=10, timestamp="2024-01-01T00:00:00+00:00",
        software_version="test")
    res = {"object": "bead190", "voltage_V": 50.0, "timing": "asap", "frame_s": 0.035,
           "gain_V_per_um": 12.5, "scan": [{"gain_V_per_um": 12.5}]}
    cal2 = with_tuning(cal, "proportional", res)
    cal2 = with_tuning(cal2, "predictive", {"object": "bead190", "drift_um_per_s_per_V": 2.6,
                                            "diffusion_um2_per_s": 1.9})
    loaded = Calibration.load(cal2.to_json(tmp_path / "calibration.json"))
    assert "scan" not in loaded.extra["tuning"]["proportional"]
    assert tuned_gain_V_per_um(loaded, s, 50.0, "asap") == 12.5
    assert tuned_gain_V_per_um(loaded, s, 50.0, "frame") is None
    assert tuned_gain_V_per_um(loaded, s, 20.0, "asap") is None
    assert tuned_gain_V_per_um(cal, s, 50.0, "asap") is None
    p = predictive_params(s, loaded)
    assert p["drift_um_per_s_per_V"] == 2.6 and p["diffusion_um2_per_s"] == 1.9
    assert p["strain_rate_per_s_per_V"] == 0.016
    other = load_settings("bead800")
    assert predictive_params(other, loaded)["drift_um_per_s_per_V"] == 2.4


def test_tune_cli_predictive(tmp_path):
    from ekstretch.calibration import Calibration
    from ekstretch.commands.tune import tune
    from ekstretch.config import load_settings
    from ekstretch.protocols.backend import make_instrument

    s = load_settings("bead190")
    ins = make_instrument(s)
    try:
        cal = _truth_calibration(ins, s)
    finally:
        ins.close()
    path = cal.to_json(tmp_path / "cal.json")
    out = tmp_path / "tune"
    res = CliRunner().invoke(tune, [
        "--object", "bead190", "--voltage", "50", "--controller", "predictive",
        "--duration", "6", "--calibration", str(path), "--seed", "1", "--json",
        "--out", str(out)])
    assert res.exit_code == 0, res.output
    t = json.loads((out / "tuning.json").read_text())
    assert t["drift_um_per_s_per_V"] == pytest.approx(cal.drift_um_per_s_per_V, rel=0.25)
    assert t["diffusion_um2_per_s"] == pytest.approx(s.object.diffusion_um2_per_s, rel=0.3)
    tuned = Calibration.load(out / "calibration.json")
    assert tuned.extra["tuning"]["predictive"]["object"] == "bead190"
    assert tuned.stagnation_px == pytest.approx(cal.stagnation_px)
    # the holds are segments of one run folder (identification, verification)
    from ekstretch.data.reader import open_run

    run = open_run(out)
    assert run.run_kind == "tune" and run.stop is not None
    purposes = [d["data"]["purpose"] for d in run.of_kind("event", "segment_start")]
    assert purposes == ["identification", "verification"]
    assert set(run.frames["segment"]) == {0, 1}
    assert (run.frames[run.frames["segment"] == 0]["state"] == "hold").any()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["holds"] == 2 and summary["run_kind"] == "tune"
