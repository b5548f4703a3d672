"""The held-object regression against an exact synthetic linear flow (fine-step Brownian
dynamics with P feedback, exposure averaging and actuation delay), its frame-pair selection,
the online accumulator, and the comparison of two calibrations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ekstretch.calibration import Calibration, CalibrationError, compare_calibrations
from ekstretch.calibration.held import Accumulator, fit_axis, fit_held, pair_rows

from .synthetic_held import simulate_held

BEAD = {"eps": 1.6, "c": 2.46, "xs": 0.8, "ys": -0.6, "d_um2_s": 2.0}
DNA_LIKE = {"eps": 0.8, "c": 2.46, "xs": -1.2, "ys": 0.4, "d_um2_s": 0.19, "frame_s": 0.05,
            "exposure_s": 0.05, "delay_s": 0.004, "step_V": 15.0, "gain": 2.75}


@pytest.mark.parametrize("case", [BEAD, DNA_LIKE], ids=["bead_strobed", "dna_full_exposure"])
def test_fit_recovers_flow_within_its_errors(case):
    pulls = []
    for seed in range(3):
        fr, x, y, d, u = simulate_held(np.random.default_rng(seed), n_cycles=10, **case)
        f = fit_held(fr, x, y, d, u, case.get("frame_s", 0.035))
        for est, sig, true in ((f.strain_rate_per_s, f.sigma_strain_rate_per_s, case["eps"]),
                               (f.x.centre_um, f.x.sigma_centre_um, case["xs"]),
                               (f.y.centre_um, f.y.sigma_centre_um, case["ys"]),
                               (f.x.drift_um_per_s_per_V, f.x.sigma_drift_um_per_s_per_V,
                                case["c"])):
            assert 0 < sig < 0.5 * max(abs(true), 1.0)
            pulls.append((est - true) / sig)
        assert f.diffusion_um2_per_s == pytest.approx(case["d_um2_s"], rel=0.35)
    pulls = np.array(pulls)
    assert np.max(np.abs(pulls)) < 4.0
    assert np.sqrt(np.mean(pulls**2)) < 2.0  # errors not underestimated grossly


def test_pairs_skip_restarted_sequences_and_object_changes():
    fr = np.arange(10)
    t = fr * 0.035
    t[5:] += 0.02  # the camera restarted after frame 4 (an ROI change): 5 is early
    pos = np.linspace(0, 1, 10)
    d = np.zeros(10)
    ok = np.ones(10, bool)
    _, _, idx = pair_rows(fr, pos, d, ok)
    assert list(idx) == list(range(2, 9))
    _, _, idx = pair_rows(fr, pos, d, ok, t_s=t, frame_s=0.035)
    assert set(idx) == {2, 3, 7, 8}  # pairs 4, 5, 6 contain the interval 4 → 5
    obj = np.array([0] * 6 + [1] * 4)
    _, _, idx = pair_rows(fr, pos, d, ok, obj)
    assert set(idx) == {2, 3, 4, 8}  # pairs 5, 6, 7 join the two objects
    ok[7] = False
    _, _, idx = pair_rows(fr, pos, d, ok)
    assert not set(idx) & {6, 7, 8}


def test_online_accumulator_equals_batch():
    fr, x, y, d, u = simulate_held(np.random.default_rng(5), n_cycles=4, **BEAD)
    xr, tr, _ = pair_rows(fr, x, d, u)
    one = Accumulator()
    for row, target in zip(xr, tr, strict=True):
        one.add(row, target)
    batch = Accumulator()
    batch.add_rows(xr, tr)
    a, b = fit_axis(one, 0.035, 1.0), fit_axis(batch, 0.035, 1.0)
    assert a.rate_per_s == pytest.approx(b.rate_per_s, rel=1e-9)
    assert a.drift_um_per_s_per_V == pytest.approx(b.drift_um_per_s_per_V, rel=1e-9)


def test_fit_refuses_too_little_or_no_flow():
    with pytest.raises(CalibrationError, match="frame pairs"):
        fit_held(np.arange(5), np.zeros(5), np.zeros(5), np.zeros(5), np.ones(5, bool), 0.035)
    rng = np.random.default_rng(1)
    n = 400
    x = np.cumsum(rng.normal(0, 0.1, n))  # free diffusion: no expanding flow in x
    y = np.cumsum(rng.normal(0, 0.1, n))
    with pytest.raises(CalibrationError, match="no (expanding|compressing) flow"):
        fit_held(np.arange(n), x, y, np.zeros(n), np.ones(n, bool),
                 0.035)


def _cal(x_px=600.0, sx=0.5, eps=0.016, seps=0.0002, c=2.46, sc=0.02):
    return Calibration(stagnation_px=(x_px, 610.0), stagnation_sigma_px=(sx, sx), pixel_um=0.2,
                       strain_rate_per_s_per_V=eps, drift_um_per_s_per_V=c, voltage_V=100.0,
                       method="held", n_tracks=1, timestamp="t", software_version="v",
                       strain_rate_sigma_per_s_per_V=seps, drift_sigma_um_per_s_per_V=sc)


def test_compare_calibrations_moved_beyond_uncertainty():
    ref = _cal()
    same = compare_calibrations(ref, _cal(x_px=600.0 + 2 * 0.5 * math.sqrt(2)))  # 2σ
    assert not any(r.moved for r in same)
    moved = {r.name: r for r in compare_calibrations(ref, _cal(x_px=603.0))}  # 4.2σ
    assert moved["stagnation_x_um"].moved and not moved["stagnation_y_um"].moved
    assert moved["stagnation_x_um"].difference == pytest.approx(0.6)
    drift = {r.name: r for r in compare_calibrations(ref, _cal(c=2.6))}
    assert drift["drift_um_per_s_per_V"].moved and not drift["strain_rate_per_s_per_V"].moved


def test_docs_state_diagram_is_the_transition_table():
    from pathlib import Path

    from ekstretch.protocols.calibrate_instrument import HeldCalibrationProtocol

    doc = (Path(__file__).parents[2] / "docs" / "calibration.md").read_text()
    assert HeldCalibrationProtocol.diagram() in doc
