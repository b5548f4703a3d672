"""Trap statistics: stiffness, Gaussian fit, blur correction, escapes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _analysis_sim import simulate_ar2, simulate_feedback_blurred, simulate_ou_fine

from ekstretch.analysis import theory as th
from ekstretch.analysis import trap_stats as ts


def blurred_ou(
    tau_s: float, var: float, frame_s: float, exposure_s: float, n_frames: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(instantaneous, exposure-averaged) frame samples of an OU process.

    The fine grid has 40 points per frame; the measurement averages the (midpoint) samples
    inside the exposure window at the start of each frame."""
    n_sub = 40
    dt = frame_s / n_sub
    fine = simulate_ou_fine(tau_s, var, dt, n_frames * n_sub, seed).reshape(n_frames, n_sub)
    n_exp = round(exposure_s / dt)
    return fine[:, 0], fine[:, :n_exp].mean(axis=1)


def test_stiffness_of_one_micron_is_paper_value() -> None:
    assert ts.stiffness_nN_per_m(1.0) == pytest.approx(4.047, abs=1e-3)
    assert ts.stiffness_nN_per_m(1.0, 293.0) == pytest.approx(4.05, abs=5e-3)
    assert ts.stiffness_nN_per_m(0.5) == pytest.approx(4 * 4.047, abs=4e-3)
    np.testing.assert_allclose(ts.stiffness_nN_per_m(np.array([1.0, 2.0])), [4.0474, 1.0118], 1e-4)


def test_known_sigma_gaussian_sample() -> None:
    rng = np.random.default_rng(0)
    sigma, n = 0.8, 200_000
    x = rng.normal(0.3, sigma, n)
    assert ts.positional_rms_um(x) == pytest.approx(sigma, rel=0.01)
    assert ts.positional_rms_um(x, about="zero") == pytest.approx(math.hypot(sigma, 0.3), rel=0.01)
    fit = ts.fit_displacement_histogram(x, bins=80)
    assert fit.centre_um == pytest.approx(0.3, abs=5 * fit.centre_err_um)
    assert fit.sigma_um == pytest.approx(sigma, abs=5 * fit.sigma_err_um)
    assert fit.sigma_err_um < 0.01 * sigma
    # amplitude of a Gaussian histogram: n·bin/(√(2π)σ)
    width = np.diff(fit.bin_centres_um)[0]
    assert fit.amplitude == pytest.approx(n * width / (math.sqrt(2 * math.pi) * sigma), rel=0.02)
    k = ts.stiffness_nN_per_m(fit.sigma_um)
    assert k == pytest.approx(4.047 / sigma**2, rel=0.02)
    with pytest.raises(ValueError):
        ts.positional_rms_um(x, about="median")  # type: ignore[arg-type]


def test_rms_ignores_nan_frames() -> None:
    x = np.array([1.0, np.nan, -1.0, 1.0, -1.0])
    assert ts.positional_rms_um(x) == pytest.approx(1.0)
    assert math.isnan(ts.positional_rms_um(np.array([np.nan])))


def test_relaxation_time_from_blurred_ou() -> None:
    frame, tau = 0.04, 0.08
    true, blurred = blurred_ou(tau, 1.0, frame, frame, 100_000, seed=3)
    assert ts.relaxation_time_from_autocorrelation_s(true, frame) == pytest.approx(tau, rel=0.05)
    assert ts.relaxation_time_from_autocorrelation_s(blurred, frame) == pytest.approx(tau, rel=0.05)
    assert ts.relaxation_time_from_corner_frequency_s(1 / (2 * np.pi * tau)) == pytest.approx(tau)
    # white noise: decorrelated within a frame → NaN
    white = np.random.default_rng(1).normal(size=10_000)
    assert math.isnan(ts.relaxation_time_from_autocorrelation_s(white, frame))


@pytest.mark.parametrize(("tau", "exposure", "seed"), [(0.08, 0.04, 5), (0.05, 0.03, 6)])
def test_blur_correction_recovers_true_variance(tau: float, exposure: float, seed: int) -> None:
    frame, var = 0.04, 0.5
    true, blurred = blurred_ou(tau, var, frame, exposure, 200_000, seed)
    s_expected = th.motion_blur_factor(exposure, tau)
    assert np.var(blurred) == pytest.approx(var * s_expected, rel=0.03)  # the blur is real
    assert np.var(blurred) < 0.92 * var
    y = simulate_ar2(0.5, 0.0, 1.0, true.size, seed)  # unused axis
    stats = ts.trap_statistics(blurred, y, frame, exposure_s=exposure)
    assert stats.sigma_x_blur_corrected_um**2 == pytest.approx(var, rel=0.05)
    assert stats.stiffness_x_blur_corrected_nN_per_m == pytest.approx(
        ts.stiffness_nN_per_m(math.sqrt(var)), rel=0.05
    )
    assert stats.stiffness_x_nN_per_m > 1.08 * stats.stiffness_x_blur_corrected_nN_per_m
    assert stats.n_samples == true.size
    # with the relaxation time given (e.g. from a PSD corner) the result is the same formula
    given = ts.trap_statistics(blurred, y, frame, exposure_s=exposure, relaxation_time_x_s=tau)
    assert given.blur_factor_x == pytest.approx(s_expected)
    assert given.sigma_x_blur_corrected_um**2 == pytest.approx(var, rel=0.05)


def test_trap_statistics_no_blur_and_nan_frames() -> None:
    rng = np.random.default_rng(7)
    x = rng.normal(0, 1.0, 50_000)
    y = rng.normal(0, 0.5, 50_000)
    x[::10] = np.nan
    stats = ts.trap_statistics(x, y, 0.037, exposure_s=0.0)
    assert stats.n_samples == 45_000
    assert stats.blur_factor_x == 1.0
    assert stats.sigma_x_um == pytest.approx(1.0, rel=0.02)
    assert stats.sigma_y_um == pytest.approx(0.5, rel=0.02)
    assert stats.stiffness_x_nN_per_m == stats.stiffness_x_blur_corrected_nN_per_m
    assert stats.stiffness_y_nN_per_m == pytest.approx(4 * 4.047, rel=0.04)
    with pytest.raises(ValueError):
        ts.trap_statistics(x, y, 0.037, exposure_s=0.05)  # exposure longer than the frame


def test_autocovariance_nan_aware() -> None:
    x = np.array([1.0, -1.0, 1.0, -1.0, np.nan, -1.0, 1.0])
    c = ts.autocovariance(x, 2)
    mean = np.nanmean(x)
    assert c[0] == pytest.approx(np.nanmean((x - mean) ** 2))
    assert c[1] < 0 < c[2]


def test_escape_detection() -> None:
    t = np.arange(10) * 0.1
    x = np.array([0.0, 0.5, -0.9, np.nan, 1.2, 3.0, 0.0, 0.0, 0.0, 0.0])
    assert ts.first_escape_index(x, 1.0) == 4
    assert ts.first_escape_time_s(t, x, 1.0) == pytest.approx(0.4)
    assert math.isnan(ts.first_escape_time_s(t, x, 5.0))
    y = np.array([0.0, 0.0, 0.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert ts.first_escape_index(x, 1.0, y) == 2  # radial distance √(0.81 + 0.81) > 1


@pytest.mark.parametrize(("alpha", "lo", "hi"), [(0.2, 0.97, 1.05), (0.47, 1.03, 1.17)])
def test_blur_correction_on_delayed_feedback_trap_characterised(
    alpha: float, lo: float, hi: float
) -> None:
    """Characterisation (documented in docs/analysis.md): for the trap with one frame of
    latency and full-frame exposure the OU-based correction is good at low gain and
    over-corrects by ~10 % near the optimum gain (the autocorrelation is not exponential),
    while the raw blurred variance is ~13 % low there."""
    d, frame = 2.04, 0.037
    true, meas = simulate_feedback_blurred(alpha / frame, 1.0, d, frame, 700, 40, 200, seed=8)
    true, meas = true[:, 150:], meas[:, 150:]
    corrected = []
    for row in meas[:40]:
        s = ts.trap_statistics(row, row, frame, exposure_s=frame)
        corrected.append(s.sigma_x_blur_corrected_um**2 / s.sigma_x_um**2)
    ratio = np.var(meas) * np.median(corrected) / np.var(true)
    assert lo < ratio < hi
    assert np.var(meas) < np.var(true)  # blur always lowers the measured variance
