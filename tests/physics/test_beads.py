"""Validation of free-bead Brownian dynamics against analytic results."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ekstretch.physics.brownian import (
    faxen_parallel_factor,
    hindered_diffusion,
    step_beads,
    stokes_einstein_diffusion,
    thermal_energy_pN_um,
)
from ekstretch.physics.fieldgrid import linear_field_grid

GRID = linear_field_grid(strain_rate_per_V=1.0, drift_per_V=1.0)


def test_thermal_energy_at_20C() -> None:
    assert thermal_energy_pN_um(293.15) == pytest.approx(4.047e-3, rel=1e-3)


def test_stokes_einstein_190nm_bead() -> None:
    # kT/(6πηa) with a = 95 nm, η = 1.0016 mPa·s: 2.26 µm²/s, "2.3" in PHYSICS.md
    d0 = stokes_einstein_diffusion(0.095)
    assert d0 == pytest.approx(4.0474e-21 / (6 * math.pi * 1.0016e-3 * 95e-9) * 1e12, rel=1e-3)
    assert d0 == pytest.approx(2.3, abs=0.05)


def test_hindered_diffusion_190nm_in_2um_slit() -> None:
    d = hindered_diffusion(0.095, 2.0, 293.15, 1.0016e-3)
    assert d == pytest.approx(2.0, abs=0.1)
    assert d < stokes_einstein_diffusion(0.095)


def test_faxen_factor_limits() -> None:
    assert faxen_parallel_factor(1e-6, 1.0) == pytest.approx(1.0, abs=1e-5)
    # leading order 1 − 9/16·(a/z)
    assert 1 - faxen_parallel_factor(1e-3, 1.0) == pytest.approx(9 / 16 * 1e-3, rel=1e-3)
    # the slit hinders more than either wall alone, and less than the two factors' product
    f = faxen_parallel_factor(0.4, 1.0)
    d_ratio = hindered_diffusion(0.4, 2.0) / stokes_einstein_diffusion(0.4)
    assert f * f < d_ratio < f
    with pytest.raises(ValueError):
        hindered_diffusion(1.2, 2.0)


def test_msd_without_field_gives_configured_diffusion() -> None:
    n = 20000
    diffusion = np.where(np.arange(n) % 2 == 0, 2.0, 0.5)
    pos = np.zeros((n, 2))
    rng = np.random.default_rng(11)
    dt, n_steps = 1e-3, 200
    step_beads(pos, diffusion, 1.0, GRID, 0.0, 0.0, dt, n_steps, rng)
    t = dt * n_steps
    for d_true in (2.0, 0.5):
        sel = diffusion == d_true
        d_est = np.mean(np.sum(pos[sel] ** 2, axis=1)) / (4 * t)
        assert d_est == pytest.approx(d_true, rel=0.05)
    # isotropic and unbiased
    assert abs(np.mean(pos[:, 0])) < 5 * math.sqrt(2 * 1.25 * t / n)


def test_uniform_drift_direction_and_speed() -> None:
    # V1 > V2 with drift_per_V = 1: u = −(V1 − V2)/2 · mobility (towards −x), no strain at x=0
    pos = np.zeros((1, 2))
    step_beads(pos, 0.0, 2.0, GRID, 3.0, -3.0, 1e-3, 100, np.random.default_rng(0))
    # strain term cancels (V1 + V2 = 0), drift = −2·3 µm/s for 0.1 s
    assert pos[0, 0] == pytest.approx(-0.6, rel=1e-9)
    assert pos[0, 1] == pytest.approx(0.0, abs=1e-12)


def test_elongational_field_mean_and_compressional_variance() -> None:
    # ideal field with ε̇ = 2 s⁻¹: ⟨x⟩ = x0·exp(ε̇t); Var(y) → D/ε̇ = 1 µm²
    n, d, eps, x0 = 8000, 2.0, 2.0, 1.0
    pos = np.zeros((n, 2))
    pos[:, 0] = x0
    rng = np.random.default_rng(5)
    dt = 1e-3
    times, mean_x, var_y = [], [], []
    for k in range(1, 11):
        step_beads(pos, d, 1.0, GRID, eps, eps, dt, 100, rng)
        times.append(0.1 * k)
        mean_x.append(pos[:, 0].mean())
        var_y.append(pos[:, 1].var())
    t = np.array(times)
    expected = x0 * np.exp(eps * t)
    # standard error of ⟨x⟩: sqrt(D/ε̇·(e^{2ε̇t} − 1)/n)
    sem = np.sqrt(d / eps * (np.exp(2 * eps * t) - 1) / n)
    assert np.all(np.abs(np.array(mean_x) - expected) < 4 * sem + 0.01 * expected)
    assert mean_x[-1] == pytest.approx(expected[-1], rel=0.05)
    # Var(y)(t) = D/ε̇·(1 − e^{−2ε̇t}); compare from t = 1 s (1 − e^{−4} = 0.98) and the curve
    var_expected = d / eps * (1 - np.exp(-2 * eps * t))
    np.testing.assert_allclose(var_y, var_expected, rtol=0.07)
    assert var_y[-1] == pytest.approx(d / eps, rel=0.07)


def test_deterministic_for_a_seed() -> None:
    def run(seed: int) -> np.ndarray:
        pos = np.random.default_rng(1).normal(size=(50, 2))
        step_beads(pos, 2.0, 1.0, GRID, 5.0, 4.0, 1e-3, 500, np.random.default_rng(seed))
        return pos

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


def test_input_validation() -> None:
    with pytest.raises(ValueError):
        step_beads(np.zeros((3, 3)), 1.0, 1.0, GRID, 0, 0, 1e-3, 1, np.random.default_rng(0))
    with pytest.raises(ValueError):
        step_beads(np.zeros((3, 2)), -1.0, 1.0, GRID, 0, 0, 1e-3, 1, np.random.default_rng(0))
