"""Spectra: Welch PSD against analytic spectra; the paper's oscillator fits recover parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _analysis_sim import simulate_ar2

from ekstretch.analysis import spectra as sp
from ekstretch.analysis import theory as th

FRAME_S = 0.037
FREQ = np.fft.rfftfreq(256, FRAME_S)  # the Welch grid for nperseg = 256

# synthetic gain sweep of the paper's shape: ω0² ∝ g, γ_eff = γ0 (1 − g/g*)
GAINS = np.array([1.0, 2.1, 3.2, 4.4, 5.5, 6.6, 7.7, 8.8, 10.0, 11.1])
OMEGA0_MAX = 2 * np.pi * 4.5
GAMMA0, G_STAR, AMP = 40.0, 13.0, 3.0e3


def model_spectrum(gain: float, noise_segments: int | None = None, seed: int = 0):
    omega0 = OMEGA0_MAX * math.sqrt(gain / GAINS.max())
    gamma = GAMMA0 * (1 - gain / G_STAR)
    p = sp.damped_oscillator_psd(FREQ, AMP, omega0, gamma)
    k = 1
    if noise_segments is not None:
        rng = np.random.default_rng(seed)
        p = p * rng.gamma(noise_segments, 1.0 / noise_segments, p.size)
        k = noise_segments
    return sp.PowerSpectrum(FREQ, p, FRAME_S, k), omega0, gamma


def test_full_fit_recovers_parameters_noise_free() -> None:
    spec, omega0, gamma = model_spectrum(11.1)
    fit = sp.fit_damped_oscillator(spec)
    assert fit.amplitude == pytest.approx(AMP, rel=1e-6)
    assert fit.omega0_rad_per_s == pytest.approx(omega0, rel=1e-6)
    assert fit.gamma_eff_per_s == pytest.approx(gamma, rel=1e-6)
    assert fit.natural_frequency_hz == pytest.approx(4.5, rel=1e-6)
    assert fit.log_residual_rms < 1e-8


@pytest.mark.parametrize("gain", [1.0, 3.2, 6.6])
def test_full_fit_recovers_overdamped_and_underdamped(gain: float) -> None:
    spec, omega0, gamma = model_spectrum(gain)
    fit = sp.fit_damped_oscillator(spec)
    assert fit.omega0_rad_per_s == pytest.approx(omega0, rel=1e-4)
    assert fit.gamma_eff_per_s == pytest.approx(gamma, rel=1e-4)
    assert fit.amplitude == pytest.approx(AMP, rel=1e-4)


def test_gain_sweep_recovers_instability_gain_noise_free() -> None:
    spectra = [model_spectrum(g)[0] for g in GAINS]
    res = sp.fit_gain_sweep(spectra, GAINS)
    assert res.reference_index == GAINS.size - 1
    np.testing.assert_allclose(res.gamma_eff_per_s, GAMMA0 * (1 - GAINS / G_STAR), rtol=1e-6)
    np.testing.assert_allclose(res.omega0_rad_per_s, OMEGA0_MAX * np.sqrt(GAINS / 11.1), 1e-6)
    assert res.slope_per_s_per_V_per_um == pytest.approx(-GAMMA0 / G_STAR, rel=1e-6)
    assert res.intercept_per_s == pytest.approx(GAMMA0, rel=1e-6)
    assert res.instability_gain_V_per_um == pytest.approx(G_STAR, rel=1e-6)
    assert res.instability_gain_err_V_per_um < 1e-5


def test_gain_sweep_noisy_spectra_sensible() -> None:
    k = 20
    spectra = [model_spectrum(g, k, seed=i)[0] for i, g in enumerate(GAINS)]
    res = sp.fit_gain_sweep(spectra, GAINS)
    assert res.reference.omega0_rad_per_s == pytest.approx(OMEGA0_MAX, rel=0.03)
    assert res.reference.amplitude == pytest.approx(AMP * math.exp(-1 / (4 * k)), rel=0.05)
    assert res.reference.log_residual_rms == pytest.approx(1 / math.sqrt(k), rel=0.25)
    np.testing.assert_allclose(res.gamma_eff_per_s, GAMMA0 * (1 - GAINS / G_STAR), rtol=0.15)
    assert res.instability_gain_V_per_um == pytest.approx(G_STAR, rel=0.08)
    err = res.instability_gain_err_V_per_um
    assert 0 < err < 1.0
    assert abs(res.instability_gain_V_per_um - G_STAR) < 4 * err


def test_gain_sweep_input_validation() -> None:
    spec = model_spectrum(5.5)[0]
    with pytest.raises(ValueError):
        sp.fit_gain_sweep([spec], [5.5])
    with pytest.raises(ValueError):
        sp.fit_gain_sweep([spec, spec], [5.5])


def test_aliased_lorentzian_equals_alias_sum() -> None:
    d, fc = 2.0, 1.5
    f = np.linspace(0.01, 0.5 / FRAME_S, 50)
    n = np.arange(-20_000, 20_001)[:, None]
    # two-sided Lorentzian D/(2π²(fc² + f²)) summed over aliases, times 2 for one-sided
    alias_sum = 2 * np.sum(d / (2 * np.pi**2 * (fc**2 + (f + n / FRAME_S) ** 2)), axis=0)
    closed = sp.aliased_lorentzian_psd_um2_per_hz(f, d, fc, FRAME_S)
    np.testing.assert_allclose(closed, alias_sum, rtol=1e-4)
    # aliasing matters near Nyquist: the plain Lorentzian is clearly lower there
    plain = d / (np.pi**2 * (fc**2 + f[-1] ** 2))
    assert closed[-1] > 1.5 * plain


def test_welch_psd_of_ou_matches_aliased_lorentzian() -> None:
    d, fc = 2.04, 1.0
    tau = 1 / (2 * np.pi * fc)
    rho = math.exp(-FRAME_S / tau)
    var = d * tau
    x = simulate_ar2(rho, 0.0, var * (1 - rho**2), n=2**19, seed=11)  # exact OU sampling
    spec = sp.psd_welch(x, FRAME_S, nperseg=512)
    assert spec.n_segments == 2 * 2**19 // 512 - 1
    assert np.trapezoid(spec.psd_um2_per_hz, spec.frequency_hz) == pytest.approx(var, rel=0.03)
    theory = sp.aliased_lorentzian_psd_um2_per_hz(spec.frequency_hz, d, fc, FRAME_S)
    ratio = spec.psd_um2_per_hz[3:-1] / theory[3:-1]
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.01)
    assert np.max(np.abs(ratio - 1)) < 0.15
    # and it is the AR(1) spectrum of the theory module
    np.testing.assert_allclose(
        theory, th.ar2_psd_um2_per_hz(spec.frequency_hz, rho, 0.0, var * (1 - rho**2), FRAME_S)
    )
    # no ringing in an OU process
    assert math.isnan(sp.ringing_frequency_hz(x, FRAME_S))


def test_ringing_frequency_of_ar2_near_instability() -> None:
    x = simulate_ar2(1.0, 0.95, 0.15, n=200_000, seed=12)
    f_ring = sp.ringing_frequency_hz(x, FRAME_S)
    fine = np.linspace(0.1, 0.5 / FRAME_S, 100_001)
    f_peak = fine[np.argmax(th.ar2_psd_um2_per_hz(fine, 1.0, 0.95, 0.15, FRAME_S))]
    assert f_ring == pytest.approx(f_peak, abs=0.05)
    assert f_ring == pytest.approx(1 / (6 * FRAME_S), rel=0.05)
    assert f_ring == pytest.approx(th.ar2_ringing_frequency_hz(1.0, 0.95, FRAME_S), rel=0.03)


@pytest.mark.parametrize(("alpha", "rings"), [(0.2, False), (0.4, False), (0.7, True)])
def test_ringing_detection_criterion(alpha: float, rings: bool) -> None:
    x = simulate_ar2(1.0, alpha, 0.15, n=100_000, seed=13)
    f_ring = sp.ringing_frequency_hz(x, FRAME_S)
    assert math.isnan(f_ring) is not rings


def test_psd_welch_rejects_nan() -> None:
    x = np.zeros(100)
    x[5] = np.nan
    with pytest.raises(ValueError):
        sp.psd_welch(x, FRAME_S)


def test_paper_procedure_on_exact_trap_predicts_instability() -> None:
    """End to end: spectra of the exact AR(2) trap (t_s = 37 ms, drift 2.3 µm/s/V, ε̇ = 1/s)
    swept over the paper's gains; the paper's fit puts the instability within 10 % of the exact
    gain (observed: 12.4 vs 11.5 V/µm — the Taylor-expanded delay model is approximate)."""
    drift, rate, d = 2.3, 1.0, 2.04
    gains = np.array([1.0, 2.2, 3.3, 4.4, 5.5, 6.6, 7.7, 8.8, 10.0, 11.1])
    spectra = []
    for i, g in enumerate(gains):
        m = th.discrete_trap_model(g, drift, rate, d, FRAME_S)
        spectra.append(sp.psd_welch(simulate_ar2(m.a, m.alpha, m.q_um2, 8000, seed=i), FRAME_S))
    res = sp.fit_gain_sweep(spectra, gains)
    _, exact = th.feedback_gain_limits_V_per_um(drift, rate, FRAME_S)
    assert res.slope_per_s_per_V_per_um < 0
    assert res.instability_gain_V_per_um == pytest.approx(exact, rel=0.10)
    assert res.reference.natural_frequency_hz == pytest.approx(4.5, abs=0.3)


# ------------------------------------------------------------------ fits that refuse nonsense


def test_oscillator_fit_of_a_lorentzian_is_failed_not_a_number() -> None:
    """An over-damped (Lorentzian) spectrum determines only A/γ and ω0²/γ: the paper's
    oscillator fit must say so instead of returning ω0 far above Nyquist (the 20-s sweep that
    printed 1121 Hz and 2.8e6 1/s)."""
    p = sp.aliased_lorentzian_psd_um2_per_hz(FREQ, 2.0, 2.8, FRAME_S)
    rng = np.random.default_rng(0)
    for k in (1, 3):
        noisy = p if k == 1 else p * rng.gamma(k, 1 / k, p.size)
        fit = sp.fit_damped_oscillator(sp.PowerSpectrum(FREQ, noisy, FRAME_S, k))
        assert not fit.ok and fit.reason
        assert math.isnan(fit.omega0_rad_per_s) and math.isnan(fit.gamma_eff_per_s)
        assert fit.result.params == {}


def test_oscillator_fit_reports_errors_for_every_parameter() -> None:
    spec = model_spectrum(11.1, noise_segments=20, seed=3)[0]
    fit = sp.fit_damped_oscillator(spec)
    assert fit.ok
    for k in ("amplitude", "omega0_rad_per_s", "gamma_eff_per_s", "natural_frequency_hz"):
        assert 0 < fit.result.stderr[k] < fit.result.params[k]
    assert fit.result.method


def test_gain_sweep_with_failed_reference_raises_or_reports_failure() -> None:
    lorentz = sp.PowerSpectrum(FREQ, sp.aliased_lorentzian_psd_um2_per_hz(FREQ, 2.0, 2.8,
                                                                           FRAME_S), FRAME_S, 1)
    spectra = [model_spectrum(g)[0] for g in GAINS[:-1]] + [lorentz]
    with pytest.raises(sp.FitFailedError, match="reference fit at 11.1 V/µm failed"):
        sp.fit_gain_sweep(spectra, GAINS)
    res = sp.fit_gain_sweep(spectra, GAINS, raise_on_failure=False)
    assert not res.ok and "search bound" in res.reason
    assert math.isnan(res.instability_gain_V_per_um)
    assert math.isnan(res.instability_gain_err_V_per_um)
    assert np.all(np.isnan(res.gamma_eff_per_s))


def test_instability_line_refuses_rising_damping_and_imprecise_intercepts() -> None:
    g = np.array([2.0, 4.0, 6.0, 8.0])
    rising = sp.instability_gain_fit(g, 10 + 2 * g)
    assert not rising.ok and "does not fall" in rising.reason
    assert math.isnan(rising.value("instability_gain_V_per_um"))
    noisy = sp.instability_gain_fit(g, [30.0, 10.0, 35.0, 12.0])  # slope ≈ −2 ± 5
    assert not noisy.ok
    good = sp.instability_gain_fit(g, 40 * (1 - g / 13))
    assert good.ok and good.params["instability_gain_V_per_um"] == pytest.approx(13)
    two = sp.instability_gain_fit(g[:2], [30.0, 25.0], [1.0, 1.0])  # errors propagated
    assert two.ok and two.stderr["instability_gain_V_per_um"] > 0


def test_gain_sweep_error_includes_the_reference_uncertainty() -> None:
    k = 20
    spectra = [model_spectrum(g, k, seed=i)[0] for i, g in enumerate(GAINS)]
    res = sp.fit_gain_sweep(spectra, GAINS)
    ols_only = sp.instability_gain_fit(GAINS, res.gamma_eff_per_s, res.gamma_eff_err_per_s)
    assert res.instability.ok and "central differences" in res.instability.method
    assert res.instability_gain_err_V_per_um > ols_only.error("instability_gain_V_per_um")


@pytest.mark.parametrize("exposure_s", [0.0, 0.02, FRAME_S])
def test_lorentzian_fit_recovers_noise_free_model(exposure_s: float) -> None:
    p = sp.blurred_lorentzian_psd_um2_per_hz(FREQ, 2.0, 2.8, FRAME_S, exposure_s)
    fit = sp.fit_lorentzian_psd(sp.PowerSpectrum(FREQ, p, FRAME_S, 1), exposure_s)
    assert fit.ok
    assert fit.params["corner_frequency_hz"] == pytest.approx(2.8, rel=1e-6)
    assert fit.params["diffusion_um2_per_s"] == pytest.approx(2.0, rel=1e-6)
    assert fit.params["variance_um2"] == pytest.approx(2.0 / (2 * np.pi * 2.8), rel=1e-6)


def test_lorentzian_fit_of_white_noise_fails_above_nyquist() -> None:
    fit = sp.fit_lorentzian_psd(sp.PowerSpectrum(FREQ, np.full(FREQ.size, 0.1), FRAME_S, 1))
    assert not fit.ok and "above" in fit.reason and "Nyquist" in fit.reason
    assert math.isnan(fit.value("corner_frequency_hz"))


def test_blurred_psd_model_matches_numerical_autocovariance() -> None:
    """Lag factors of an exposure-averaged OU, by direct double integration."""
    lam, te = 2 * np.pi * 2.8, 0.02
    s = np.linspace(0, te, 801)
    for k, expected in ((0, th.motion_blur_factor(te, 1 / lam)),
                        (1, th.exposure_lag_factor(lam * te) * np.exp(-lam * FRAME_S))):
        d = np.abs(s[:, None] - s[None, :] + k * FRAME_S)
        num = np.trapezoid(np.trapezoid(np.exp(-lam * d), s, axis=1), s) / te**2
        assert num == pytest.approx(expected, rel=1e-4)
