"""Feedback-trap theory: closed forms against independent computations and simulations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _analysis_sim import simulate_ar2, simulate_feedback_euler
from scipy.integrate import quad
from scipy.linalg import solve_discrete_lyapunov

from ekstretch.analysis import theory as th


def lyapunov_variance(a: float, alpha: float, q: float, delay: int) -> float:
    """Variance of x_{n+1} = a x_n − α x_{n−d} + ξ from the discrete Lyapunov equation."""
    dim = delay + 1
    f = np.zeros((dim, dim))
    f[0, 0] += a
    f[0, delay] += -alpha
    f[1:, :-1] += np.eye(dim - 1) if dim > 1 else 0.0
    qm = np.zeros((dim, dim))
    qm[0, 0] = q
    return float(solve_discrete_lyapunov(f, qm)[0, 0])


# --- AR(2) closed form -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("a", "alpha"), [(1.0, 0.2), (1.0, 0.4656), (1.0, 0.9), (1.1, 0.3), (1.3, 0.8), (0.8, -0.1)]
)
def test_ar2_variance_matches_lyapunov(a: float, alpha: float) -> None:
    assert th.ar2_is_stable(a, alpha)
    assert th.ar2_stationary_variance(a, alpha, 0.7) == pytest.approx(
        lyapunov_variance(a, alpha, 0.7, delay=1), rel=1e-10
    )


@pytest.mark.parametrize(("a", "phi"), [(1.0, 0.5), (1.2, 0.4), (0.9, -0.3)])
def test_ar1_variance_matches_lyapunov(a: float, phi: float) -> None:
    alpha = a - phi
    assert th.ar1_stationary_variance(phi, 1.3) == pytest.approx(
        lyapunov_variance(a, alpha, 1.3, delay=0), rel=1e-10
    )


@pytest.mark.parametrize(("a", "alpha", "seed"), [(1.0, 0.4656, 1), (1.15, 0.7, 2), (1.0, 0.9, 3)])
def test_ar2_variance_matches_long_simulation(a: float, alpha: float, seed: int) -> None:
    q = 2 * 2.04 * 0.037
    x = simulate_ar2(a, alpha, q, n=1_000_000, seed=seed)
    assert np.var(x) == pytest.approx(th.ar2_stationary_variance(a, alpha, q), rel=0.03)


def test_ar2_a1_matches_physics_md_expression() -> None:
    d, ts = 2.04, 0.037
    alphas = np.linspace(0.05, 0.95, 19)
    expected = 2 * d * ts * (1 + alphas) / (alphas * (1 - alphas) * (2 + alphas))
    np.testing.assert_allclose(th.ar2_stationary_variance(1.0, alphas, 2 * d * ts), expected)


def test_ar2_optimum_at_a1() -> None:
    opt = th.ar2_optimal_alpha(1.0)
    assert round(opt.alpha, 2) == 0.47
    assert opt.alpha == pytest.approx(0.46557, abs=1e-4)
    # in units of D t_s (q = 2 D t_s)
    assert 2 * opt.variance_over_q == pytest.approx(4.778, abs=1e-3)
    # it is a minimum: neighbours are worse
    for da in (-0.02, 0.02):
        assert th.ar2_stationary_variance(1.0, opt.alpha + da, 1.0) > opt.variance_over_q


def test_ar2_stability_region_and_inf() -> None:
    a = 1.2
    assert not th.ar2_is_stable(a, 0.2)  # α must exceed a − 1
    assert th.ar2_is_stable(a, 0.21)
    assert th.ar2_is_stable(a, 0.99)
    assert not th.ar2_is_stable(a, 1.0)  # boundary is unstable
    assert math.isinf(th.ar2_stationary_variance(a, 1.0, 1.0))
    assert math.isinf(th.ar2_stationary_variance(a, 0.1, 1.0))
    v = th.ar2_stationary_variance(a, np.array([0.1, 0.5, 1.5]), 1.0)
    assert np.isinf(v[0]) and np.isfinite(v[1]) and np.isinf(v[2])
    # the simulation of an "unstable" setting indeed blows up
    x = simulate_ar2(a, 1.02, 1.0, n=5000, seed=4, burn_in=0)
    assert np.abs(x[-100:]).max() > 1e3
    with pytest.raises(ValueError):
        th.ar2_optimal_alpha(2.0)
    with pytest.raises(ValueError):
        th.ar2_stationary_variance(1.0, 0.5, -1.0)


def test_ar2_psd_integrates_to_variance() -> None:
    ts, a, alpha, q = 0.037, 1.05, 0.6, 0.15
    f = np.linspace(0, 0.5 / ts, 200_001)
    integral = np.trapezoid(th.ar2_psd_um2_per_hz(f, a, alpha, q, ts), f)
    assert integral == pytest.approx(th.ar2_stationary_variance(a, alpha, q), rel=1e-6)


# --- ringing -----------------------------------------------------------------------------------


def test_ringing_near_instability_is_one_sixth_of_frame_rate() -> None:
    ts = 0.037
    f = th.ar2_ringing_frequency_hz(1.0, 0.999, ts)
    assert f == pytest.approx(1 / (6 * ts), rel=0.01)
    assert f == pytest.approx(4.5, abs=0.1)  # the paper's 4–5 Hz at t_s ≈ 37 ms
    assert math.isnan(th.ar2_ringing_frequency_hz(1.0, 0.2, ts))  # real roots: no ringing
    # the root angle matches the numerically computed roots
    roots = np.roots([1.0, -1.1, 0.8])
    theta = abs(np.angle(roots[0]))
    assert th.ar2_ringing_frequency_hz(1.1, 0.8, ts) == pytest.approx(theta / (2 * np.pi * ts))


# --- exact discretisation vs the continuous process -------------------------------------------


@pytest.mark.parametrize("delay", [1, 0])
def test_exact_discretisation_matches_euler_maruyama(delay: int) -> None:
    d, ts, rate = 2.04, 0.037, 8.0  # ε̇ t_s = 0.30: exact and approximate forms differ a lot
    a = math.exp(rate * ts)
    kappa = 0.5 * rate / (a - 1)  # exact α = 0.5
    drift = 2.3
    gain = kappa / drift
    sim = simulate_feedback_euler(kappa, rate, d, ts, delay, 420, 50, 2000, seed=10 + delay)
    var_sim = np.var(sim[:, 60:])
    sig_exact = th.trap_sigma_x_theory(gain, drift, rate, d, ts, delay_frames=delay)
    sig_approx = th.trap_sigma_x_theory(gain, drift, rate, d, ts, delay_frames=delay, exact=False)
    assert var_sim == pytest.approx(sig_exact**2, rel=0.05)
    # the test discriminates: the κ t_s / 2 D t_s approximation is far off here
    assert abs(var_sim / sig_approx**2 - 1) > 0.10


def test_exact_forms_reduce_to_small_strain_limits() -> None:
    d, ts = 2.0, 0.04
    assert th.ou_step_noise_variance_um2(d, 0.0, ts) == pytest.approx(2 * d * ts)
    assert th.ou_step_noise_variance_um2(d, 1e-12, ts) == pytest.approx(2 * d * ts)
    assert th.exact_feedback_alpha(10.0, 0.0, ts) == pytest.approx(10.0 * ts)
    rate = 3.0
    assert th.ou_step_noise_variance_um2(d, rate, ts) == pytest.approx(
        d * (math.exp(2 * rate * ts) - 1) / rate
    )
    assert th.exact_feedback_alpha(10.0, rate, ts) == pytest.approx(
        10.0 * (math.exp(rate * ts) - 1) / rate
    )
    # passive compressional axis: AR(1) with a = e^{−|ε̇| t_s} gives the OU variance D/|ε̇|
    m = th.discrete_trap_model(0.0, 1.0, -rate, d, ts, delay_frames=0)
    assert th.ar1_stationary_variance(m.a - m.alpha, m.q_um2) == pytest.approx(d / rate)


def test_gain_limits_and_instability_gain() -> None:
    drift, ts, rate, d = 2.3, 0.037, 1.0, 2.04
    lo, hi = th.feedback_gain_limits_V_per_um(drift, rate, ts)
    assert lo == pytest.approx(rate / drift)  # κ = ε̇
    assert hi == pytest.approx(rate / math.expm1(rate * ts) / drift)
    assert np.isfinite(th.trap_sigma_x_theory(lo * 1.01, drift, rate, d, ts))
    assert np.isinf(th.trap_sigma_x_theory(lo * 0.99, drift, rate, d, ts))
    assert np.isfinite(th.trap_sigma_x_theory(hi * 0.99, drift, rate, d, ts))
    assert np.isinf(th.trap_sigma_x_theory(hi * 1.01, drift, rate, d, ts))
    lo0, hi0 = th.feedback_gain_limits_V_per_um(drift, rate, ts, delay_frames=0)
    assert lo0 == pytest.approx(lo) and hi0 > 2 * hi
    with pytest.raises(ValueError):
        th.feedback_gain_limits_V_per_um(drift, 20.0, ts)  # ε̇ t_s > ln 2
    with pytest.raises(ValueError):
        th.trap_sigma_x_theory(1.0, drift, rate, d, ts, delay_frames=2)


def test_paper_gain_sweep_consistency() -> None:
    """PHYSICS.md: t_s ≈ 37 ms, drift ≈ 2.3 µm/s/V → optimum ≈ 5.5 V/µm, unstable ≈ 11.7."""
    drift, ts, d = 2.3, 0.037, 2.04
    opt = th.trap_optimum_theory(drift, 1e-9, d, ts)
    assert 5.0 < opt.gain_V_per_um < 6.0
    assert opt.sigma_x_um**2 == pytest.approx(4.778 * d * ts, rel=1e-3)
    _, hi = th.feedback_gain_limits_V_per_um(drift, 1e-9, ts)
    assert hi == pytest.approx(1 / (drift * ts), rel=1e-6)
    floor = th.trap_optimum_theory(drift, 1e-9, d, ts, delay_frames=0)
    assert floor.sigma_x_um == pytest.approx(th.feedback_floor_sigma_um(d, ts), rel=1e-6)
    assert floor.sigma_x_um == pytest.approx(0.39, abs=0.01)


# --- continuous pure delay ---------------------------------------------------------------------


def test_continuous_delay_optimum_numbers() -> None:
    u, v = th.continuous_delay_optimum()
    assert u == pytest.approx(0.739, abs=1e-3)
    assert v == pytest.approx(3.064, abs=1e-3)


def test_continuous_delay_formula_vs_fine_discretisation() -> None:
    """Independent check: Euler grid with a 200-step delay, variance from Lyapunov."""
    d, tau, n = 1.0, 1.0, 200
    dt = tau / n
    for kappa_tau in (0.3, 0.739, 1.2):
        kappa = kappa_tau / tau
        v_grid = lyapunov_variance(1.0, kappa * dt, 2 * d * dt, delay=n)
        assert th.continuous_delay_variance_um2(kappa, tau, d) == pytest.approx(v_grid, rel=0.02)
    assert th.continuous_delay_variance_um2(1e-6, 1.0, d) == pytest.approx(d / 1e-6, rel=1e-5)
    assert math.isinf(th.continuous_delay_variance_um2(1.6, 1.0, d))


# --- confinement estimate ----------------------------------------------------------------------


def test_paper_confinement_estimate() -> None:
    """τ = 10 ms, R = 500 nm → r ≈ 20 nm (paper). Criterion √(2Dτ) = R gives 17.2 nm, i.e.
    "≈ 20 nm" at the paper's one significant figure; we require 15–25 nm."""
    d_max = th.max_confinable_diffusion_um2_per_s(0.5, 0.010)
    assert d_max == pytest.approx(12.5)
    assert th.rms_diffusion_step_um(d_max, 0.010) == pytest.approx(0.5)
    r = th.smallest_confinable_radius_nm(0.5, 0.010)
    assert r == pytest.approx(1.380649e-23 * 293.15 / (6 * np.pi * 1e-3 * 12.5e-12) * 1e9)
    assert r == pytest.approx(17.18, abs=0.01)
    assert 15.0 <= r <= 25.0
    # round trip and the 190 nm bead of PHYSICS.md (D ≈ 2.3 µm²/s in bulk water at 20 °C)
    assert th.stokes_einstein_diffusion_um2_per_s(r) == pytest.approx(12.5)
    assert th.stokes_einstein_diffusion_um2_per_s(95.0) == pytest.approx(2.26, abs=0.01)
    # warmer, less viscous buffer → larger D at fixed r → the smallest radius grows
    assert th.smallest_confinable_radius_nm(0.5, 0.010, 310.0, 0.7e-3) > r


# --- motion blur -------------------------------------------------------------------------------


@pytest.mark.parametrize("beta", [1e-4, 0.05, 0.0999, 0.1, 0.5, 1.0, 3.0, 30.0])
def test_motion_blur_factor_matches_integral(beta: float) -> None:
    # S(β) = (2/β²) ∫₀^β (β − u) e^{−u} du : variance of the box-averaged OU (unit τ_r)
    integral, _ = quad(lambda u: (beta - u) * np.exp(-u), 0.0, beta)
    assert th.motion_blur_factor(beta, 1.0) == pytest.approx(2 * integral / beta**2, rel=1e-9)


def test_motion_blur_limits_and_inverse() -> None:
    assert th.motion_blur_factor(0.0, 1.0) == 1.0
    assert th.motion_blur_factor(1000.0, 1.0) == pytest.approx(2e-3, rel=1e-3)
    assert th.blur_corrected_variance(0.852, 1.0, 2.0) == pytest.approx(
        0.852 / th.motion_blur_factor(1.0, 2.0)
    )
    with pytest.raises(ValueError):
        th.motion_blur_factor(1.0, 0.0)
