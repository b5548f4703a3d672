"""Validation of the DNA bead-spring chain model against independent results.

References used here are computed in this file, not by the code under test: the Marko–Siggia
formula written out by hand, the exact Boltzmann statistics of a 2-D spring by scipy
quadrature (springs of a free or end-pulled chain are independent in equilibrium), the
discrete Rouse relaxation time, the WLC-dumbbell steady state of PHYSICS.md, and ⟨Δr²⟩ = 4Dt.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy import integrate, optimize, special

from ekstretch.physics.brownian import thermal_energy_pN_um
from ekstretch.physics.dna import (
    ChainParameters,
    centre_of_mass,
    chain_arrays,
    chain_extension_x,
    chain_extensions_x,
    chain_parameters,
    equilibrium_chain,
    marko_siggia_energy_pN_um,
    marko_siggia_force_pN,
    radii_of_gyration,
    radius_of_gyration,
    step_chains,
)
from ekstretch.physics.fieldgrid import linear_field_grid

A_UM = 0.053
KT = thermal_energy_pN_um(293.15)
GRID = linear_field_grid(strain_rate_per_V=1.0, drift_per_V=1.0)
LAMBDA = (21.0, 10)  # contour µm, springs
T4 = (72.0, 30)
TAU_RATIO = (72.0 / 21.0) ** 1.65


# ---------------------------------------------------------------------------------------------
# independent references


def _u_over_kT(r: float, q0: float) -> float:
    """Marko–Siggia spring energy / kT, integrated by hand from the force law."""
    x = r / q0
    return (q0 / (4 * (1 - x)) - q0 / 4 - r / 4 + r * x / 2) / A_UM


def _spring_moment(q0: float, power: int) -> float:
    """⟨R^power⟩ of a free 2-D spring, density ∝ R·exp(−U/kT), by quadrature."""

    def weight(r: float) -> float:
        return r * math.exp(-_u_over_kT(r, q0))

    num = integrate.quad(lambda r: r**power * weight(r), 0, q0, limit=400)[0]
    return num / integrate.quad(weight, 0, q0, limit=400)[0]


def _pulled_spring_mean_x(q0: float, force_pN: float) -> float:
    """⟨Q_x⟩ of a 2-D spring under a constant force along x (Bessel-weighted quadrature)."""
    b = force_pN / KT

    def moment(order: int, power: int) -> float:
        # ∫ R^power·I_order(bR)·e^{−U/kT} dR with exponential scaling to avoid overflow
        return integrate.quad(
            lambda r: (
                r**power * special.ive(order, b * r) * math.exp(b * (r - q0) - _u_over_kT(r, q0))
            ),
            0,
            q0,
            limit=400,
            points=[0.9 * q0, 0.99 * q0],
        )[0]

    return moment(1, 2) / moment(0, 1)


def _marko_siggia_extension(force_pN: float) -> float:
    """Fractional extension of a continuous WLC at a force: inverse of the Marko–Siggia law."""
    return optimize.brentq(
        lambda z: KT / A_UM * (0.25 / (1 - z) ** 2 - 0.25 + z) - force_pN, 0.0, 1 - 1e-12
    )


def _dumbbell_extension(wi: float) -> float:
    """Largest root of 1/(4(1−x)²) − 1/4 + x = 3·Wi·x (PHYSICS.md), 0 if only the coil."""
    grid = np.linspace(1e-4, 1 - 1e-6, 200001)
    g = 0.25 / (1 - grid) ** 2 - 0.25 + grid - 3 * wi * grid
    sign_change = np.nonzero(np.diff(np.sign(g)))[0]
    return float(grid[sign_change[-1]]) if sign_change.size else 0.0


# ---------------------------------------------------------------------------------------------
# helpers


def _ensemble(
    params: ChainParameters, n_chains: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
    rng = np.random.default_rng(seed)
    pos = np.concatenate([equilibrium_chain(params, rng) for _ in range(n_chains)])
    return pos, chain_arrays([params] * n_chains).chain_start, rng


def _step(
    pos: np.ndarray,
    params: ChainParameters,
    n_chains: int,
    rng: np.random.Generator,
    eps: float,
    dt: float,
    n_steps: int = 1,
    **kwargs: object,
):
    ca = chain_arrays([params] * n_chains)
    return step_chains(
        pos,
        ca.chain_start,
        ca.q0,
        ca.persistence,
        ca.zeta,
        ca.d_extra,
        1.0,
        params.kT_pN_um,
        GRID,
        eps,
        eps,
        dt,
        n_steps,
        rng,
        **kwargs,
    )


def _recentre(pos: np.ndarray, n_beads: int) -> None:
    """Shift every chain's centre of mass to the origin (the ideal field is translation-free)."""
    p = pos.reshape(-1, n_beads, 2)
    p -= p.mean(axis=1, keepdims=True)


def _end_to_end_x(pos: np.ndarray, n_beads: int) -> np.ndarray:
    p = pos.reshape(-1, n_beads, 2)
    return p[:, -1, 0] - p[:, 0, 0]


# ---------------------------------------------------------------------------------------------
# spring law and parameters


def test_marko_siggia_force_matches_formula() -> None:
    q0 = 2.1
    assert marko_siggia_force_pN(0.0, q0, A_UM, KT) == 0.0
    # x = 1/2: 1/(4·¼) − ¼ + ½ = 1.25
    assert marko_siggia_force_pN(1.05, q0, A_UM, KT) == pytest.approx(1.25 * KT / A_UM)
    # x = 0.9: 25 − 0.25 + 0.9
    assert marko_siggia_force_pN(0.9 * q0, q0, A_UM, KT) == pytest.approx(25.65 * KT / A_UM)
    assert marko_siggia_force_pN(q0, q0, A_UM, KT) == np.inf
    # small-extension slope is H = 3kT/(2AQ0)
    h = 3 * KT / (2 * A_UM * q0)
    assert marko_siggia_force_pN(1e-6, q0, A_UM, KT) / 1e-6 == pytest.approx(h, rel=1e-5)
    # the energy is the integral of the force
    r = np.linspace(0.01, 0.99 * q0, 50)
    dr = 1e-6
    du = (
        marko_siggia_energy_pN_um(r + dr, q0, A_UM, KT)
        - marko_siggia_energy_pN_um(r - dr, q0, A_UM, KT)
    ) / (2 * dr)
    np.testing.assert_allclose(du, marko_siggia_force_pN(r, q0, A_UM, KT), rtol=1e-6)
    assert marko_siggia_energy_pN_um(0.5, q0, A_UM, KT) == pytest.approx(KT * _u_over_kT(0.5, q0))


def test_chain_parameters_derivation() -> None:
    p = chain_parameters(21.0, 10, A_UM, 1.0, 0.47)
    assert p.q0_um == pytest.approx(2.1)
    assert p.n_beads == 11
    assert p.kT_pN_um == pytest.approx(4.047e-3, rel=1e-3)
    assert p.spring_constant_pN_per_um == pytest.approx(3 * KT / (2 * A_UM * 2.1))
    # effective stiffness 2kT/⟨R²⟩ with ⟨R²⟩ from an independent quadrature
    h_eff = 2 * KT / _spring_moment(2.1, 2)
    assert p.effective_spring_constant_pN_per_um == pytest.approx(h_eff, rel=1e-4)
    # τ = τ₁/2, τ₁ = ζ/(4·H_eff·sin²(π/2N_b))
    tau1 = p.zeta_pN_s_per_um / (4 * h_eff * math.sin(math.pi / 22) ** 2)
    assert tau1 / 2 == pytest.approx(1.0, rel=1e-4)
    assert p.d_extra_um2_per_s == pytest.approx(0.47 - KT / (11 * p.zeta_pN_s_per_um))
    # a slow-diffusing request never gives a negative extra diffusivity
    assert chain_parameters(21.0, 10, A_UM, 1.0, 1e-4).d_extra_um2_per_s == 0.0
    with pytest.raises(ValueError):
        chain_parameters(21.0, 0, A_UM, 1.0, 0.47)


def test_conformation_helpers() -> None:
    chain = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [-1.0, 2.0]])
    assert chain_extension_x(chain) == 2.0
    np.testing.assert_allclose(centre_of_mass(chain), [0.25, 1.0])
    d2 = np.sum((chain - [0.25, 1.0]) ** 2, axis=1)
    assert radius_of_gyration(chain) == pytest.approx(math.sqrt(d2.mean()))
    stacked = np.concatenate([chain, chain[:2] + 5.0])
    starts = np.array([0, 4, 6])
    np.testing.assert_allclose(chain_extensions_x(stacked, starts), [2.0, 1.0])
    np.testing.assert_allclose(radii_of_gyration(stacked, starts), [math.sqrt(d2.mean()), 0.5])


@pytest.mark.parametrize(("contour", "n_springs"), [LAMBDA, T4])
def test_equilibrium_chain_samples_exact_spring_statistics(contour: float, n_springs: int) -> None:
    p = chain_parameters(contour, n_springs, A_UM, 1.0, 0.5)
    rng = np.random.default_rng(7)
    chains = np.stack([equilibrium_chain(p, rng, centre_um=(3.0, -2.0)) for _ in range(4000)])
    np.testing.assert_allclose(chains.mean(axis=1), np.tile([3.0, -2.0], (4000, 1)), atol=1e-12)
    b = np.linalg.norm(np.diff(chains, axis=1), axis=2)
    assert np.all(b < p.q0_um)
    assert np.mean(b**2) == pytest.approx(_spring_moment(p.q0_um, 2), rel=0.01)
    assert np.mean(b**4) == pytest.approx(_spring_moment(p.q0_um, 4), rel=0.03)
    steps = np.diff(chains, axis=1)
    assert abs(np.mean(steps[..., 0] * steps[..., 1])) < 0.01 * np.mean(b**2)  # isotropic


# ---------------------------------------------------------------------------------------------
# statics: force–extension and equilibrium size


@pytest.mark.parametrize("force_times_A_over_kT", [0.5, 2.0, 10.0, 50.0])
def test_force_extension_matches_boltzmann_and_marko_siggia(force_times_A_over_kT: float) -> None:
    contour, n_springs = LAMBDA
    p = chain_parameters(contour, n_springs, A_UM, 0.02, 0.0)
    force = force_times_A_over_kT * KT / A_UM
    n_chains = 100
    pos, _, rng = _ensemble(p, n_chains, seed=4)
    end_force = np.array([force, 0.0])
    _step(pos, p, n_chains, rng, 0.0, 5 * p.relaxation_time_s, end_force=end_force)
    samples = []
    for _ in range(100):
        st = _step(pos, p, n_chains, rng, 0.0, p.relaxation_time_s / 4, end_force=end_force)
        samples.append(_end_to_end_x(pos, p.n_beads))
    assert st.rejections == 0 and st.failures == 0
    simulated = np.mean(samples) / contour
    exact = n_springs * _pulled_spring_mean_x(p.q0_um, force) / contour
    assert simulated == pytest.approx(exact, rel=0.015)
    # the bead-spring chain follows the continuous WLC law; at low force it is softer by the
    # known few-Kuhn-lengths-per-spring effect (Underhill & Doyle 2005), ~6 % at fA/kT = 0.5
    ms = _marko_siggia_extension(force)
    assert simulated == pytest.approx(ms, rel=0.08 if force_times_A_over_kT < 5 else 0.005)


@pytest.mark.parametrize(
    ("contour", "n_springs", "n_chains", "n_tau"), [(*LAMBDA, 300, 20), (*T4, 60, 15)]
)
def test_equilibrium_radius_of_gyration_matches_exact_model(
    contour: float, n_springs: int, n_chains: int, n_tau: int
) -> None:
    tau = 0.02
    p = chain_parameters(contour, n_springs, A_UM, tau, 0.0)
    pos, starts, rng = _ensemble(p, n_chains, seed=8)
    # start from straight chains at 30 % extension so the result is the integrator's own
    # stationary state, not the initial sample
    pos[:] = np.tile(
        np.stack([np.linspace(0, 0.3 * contour, p.n_beads), np.zeros(p.n_beads)], 1),
        (n_chains, 1),
    )
    _step(pos, p, n_chains, rng, 0.0, 10 * tau)  # excess decays as e^{−t/τ}
    rg2 = []
    for _ in range(4 * n_tau):
        _step(pos, p, n_chains, rng, 0.0, tau / 4)
        rg2.append(np.mean(radii_of_gyration(pos, starts) ** 2))
    nb = p.n_beads
    exact = _spring_moment(p.q0_um, 2) * (nb * nb - 1) / (6 * nb)  # independent springs
    assert np.mean(rg2) == pytest.approx(exact, rel=0.05)


# ---------------------------------------------------------------------------------------------
# dynamics


def _measured_relaxation_time(
    contour: float, n_springs: int, tau: float, n_chains: int, seed: int
) -> float:
    """τ from the tail of ⟨X²⟩(t) − ⟨X²⟩_eq after stretching to 30 % in elongation.

    X is the end-to-end projection on x; ⟨X²⟩_eq = N_s⟨R²⟩/2 from quadrature. The fit window
    1.5τ–4.5τ starts at ≈ 14 % extension, where the chain is nearly linear.
    """
    p = chain_parameters(contour, n_springs, A_UM, tau, 0.0)
    pos, starts, rng = _ensemble(p, n_chains, seed)
    eps = 3.0 / tau
    for _ in range(1000):
        _step(pos, p, n_chains, rng, eps, tau / 50)
        _recentre(pos, p.n_beads)
        if np.mean(chain_extensions_x(pos, starts)) > 0.3 * contour:
            break
    else:
        raise AssertionError("chains did not stretch to 30 %")
    times = np.arange(46) * tau / 10
    x2 = np.empty(times.size)
    for k in range(times.size):
        x2[k] = np.mean(_end_to_end_x(pos, p.n_beads) ** 2)
        _step(pos, p, n_chains, rng, 0.0, tau / 10)
    x2_eq = n_springs * _spring_moment(p.q0_um, 2) / 2
    window = times >= 1.5 * tau * (1 - 1e-9)
    excess = x2[window] - x2_eq
    assert np.all(excess > 0)
    slope = np.polyfit(times[window], np.log(excess), 1)[0]
    return -1.0 / slope


def test_relaxation_times_and_their_length_scaling() -> None:
    tau_lambda = 0.02
    tau_t4 = tau_lambda * TAU_RATIO
    measured_lambda = _measured_relaxation_time(*LAMBDA, tau_lambda, 600, seed=1)
    measured_t4 = _measured_relaxation_time(*T4, tau_t4, 150, seed=1)
    assert measured_lambda == pytest.approx(tau_lambda, rel=0.15)
    assert measured_t4 == pytest.approx(tau_t4, rel=0.15)
    assert measured_t4 / measured_lambda == pytest.approx(TAU_RATIO, rel=0.2)


def _steady_extension(wi: float, n_chains: int, seed: int) -> float:
    contour, n_springs = LAMBDA
    tau = 0.02
    p = chain_parameters(contour, n_springs, A_UM, tau, 0.0)
    pos, starts, rng = _ensemble(p, n_chains, seed)
    eps = wi / tau
    t_total = max(30 * tau, 30 / eps)
    n_blocks = max(60, math.ceil(eps * t_total))  # recentre at least once per unit strain
    ext = []
    for k in range(n_blocks):
        _step(pos, p, n_chains, rng, eps, t_total / n_blocks)
        _recentre(pos, p.n_beads)
        if k >= n_blocks // 2:
            ext.append(np.mean(chain_extensions_x(pos, starts)) / contour)
    return float(np.mean(ext))


def test_coil_stretch_transition_fast() -> None:
    # dumbbell law (PHYSICS.md): no stretched branch below Wi = 0.5, x = 0.70 at Wi = 1.5
    assert _dumbbell_extension(0.3) == 0.0
    coil = _steady_extension(0.3, 50, seed=2)
    stretched = _steady_extension(1.5, 50, seed=2)
    assert coil < 0.12  # equilibrium extension ≈ 0.055 L
    assert stretched == pytest.approx(_dumbbell_extension(1.5), abs=0.06)


@pytest.mark.slow
def test_coil_stretch_curve_follows_dumbbell_law() -> None:
    wis = [0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.5, 2.0, 3.0, 10.0]
    ext = {wi: _steady_extension(wi, 100, seed=3) for wi in wis}
    assert ext[0.3] < 0.1 and ext[0.4] < 0.12
    assert ext[0.5] < ext[0.6] < ext[0.8] < ext[1.0] < ext[1.5] < ext[2.0] < ext[3.0] < ext[10.0]
    for wi in (1.0, 1.5, 2.0, 3.0, 10.0):
        assert ext[wi] == pytest.approx(_dumbbell_extension(wi), abs=0.05)


@pytest.mark.parametrize(("diffusion", "free_draining"), [(0.47, False), (0.0, True)])
def test_centre_of_mass_diffusion(diffusion: float, free_draining: bool) -> None:
    p = chain_parameters(*LAMBDA, A_UM, 0.1, diffusion)
    n_chains = 2000
    pos, _, rng = _ensemble(p, n_chains, seed=5)
    start = pos.reshape(n_chains, p.n_beads, 2).mean(axis=1)
    t = 0.5
    _step(pos, p, n_chains, rng, 0.0, 0.01, n_steps=50)
    disp = pos.reshape(n_chains, p.n_beads, 2).mean(axis=1) - start
    d_measured = np.mean(np.sum(disp**2, axis=1)) / (4 * t)
    expected = KT / (p.n_beads * p.zeta_pN_s_per_um) if free_draining else diffusion
    assert d_measured == pytest.approx(expected, rel=0.07)


def test_uniform_drift_moves_chain_rigidly_at_bead_velocity() -> None:
    p = chain_parameters(*LAMBDA, A_UM, 0.1, 0.0)
    n_chains = 400
    pos, starts, rng = _ensemble(p, n_chains, seed=6)
    start = pos.reshape(n_chains, p.n_beads, 2).mean(axis=1)
    ca = chain_arrays([p] * n_chains)
    # V1 − V2 = 2 V, V1 + V2 = 0 → u = −drift_per_V·mobility = −3 µm/s along x
    step_chains(pos, starts, ca.q0, ca.persistence, ca.zeta, ca.d_extra, 3.0, KT, GRID,
                1.0, -1.0, 0.01, 20, rng)  # fmt: skip
    disp = pos.reshape(n_chains, p.n_beads, 2).mean(axis=1) - start
    sem = math.sqrt(2 * KT / (p.n_beads * p.zeta_pN_s_per_um) * 0.2 / n_chains)
    assert np.mean(disp[:, 0]) == pytest.approx(-0.6, abs=5 * sem)
    assert abs(np.mean(disp[:, 1])) < 5 * sem


@pytest.mark.parametrize(("contour", "n_springs", "tau"), [(*T4, TAU_RATIO), (*LAMBDA, 0.1)])
def test_stable_at_wi_50_with_1ms_steps(contour: float, n_springs: int, tau: float) -> None:
    p = chain_parameters(contour, n_springs, A_UM, tau, 0.2)
    pos, _, rng = _ensemble(p, 1, seed=9)
    eps = 50.0 / tau
    worst = 0.0
    # recentre at least every unit of strain: the ideal grid ends at ±200 µm
    per_call = max(1, min(100, int(1.0 / (eps * 1e-3))))
    for _ in range(10000 // per_call):  # 10 s of 1 ms steps
        st = _step(pos, p, 1, rng, eps, 1e-3, n_steps=per_call)
        assert np.all(np.isfinite(pos))
        assert st.failures == 0
        worst = max(worst, st.max_spring_fraction)
        _recentre(pos, p.n_beads)
    assert worst < 1.0
    assert chain_extension_x(pos) / contour > 0.9  # it did get strongly stretched


def test_speed_31_beads_wi_10_for_10_s() -> None:
    p = chain_parameters(*T4, A_UM, TAU_RATIO, 0.2)
    pos, _, rng = _ensemble(p, 1, seed=10)
    eps = 10.0 / p.relaxation_time_s
    _step(pos, p, 1, rng, eps, 1e-3, n_steps=10)  # compile / warm
    t0 = time.perf_counter()
    _step(pos, p, 1, rng, eps, 1e-3, n_steps=10000)
    assert time.perf_counter() - t0 < 1.0


def test_deterministic_for_a_seed() -> None:
    p = chain_parameters(*LAMBDA, A_UM, 0.1, 0.47)

    def run(seed: int) -> np.ndarray:
        pos, _, _ = _ensemble(p, 5, seed=0)
        _step(pos, p, 5, np.random.default_rng(seed), 20.0, 1e-3, n_steps=300)
        return pos

    np.testing.assert_array_equal(run(1), run(1))
    assert not np.array_equal(run(1), run(2))


def test_rejects_invalid_input() -> None:
    p = chain_parameters(*LAMBDA, A_UM, 0.1, 0.47)
    pos, _, rng = _ensemble(p, 2, seed=0)
    pos[3] = pos[2] + [p.q0_um, 0.0]  # a spring at full length
    with pytest.raises(ValueError):
        _step(pos, p, 2, rng, 0.0, 1e-3)
    with pytest.raises(ValueError):
        ca = chain_arrays([p])
        step_chains(np.zeros((5, 2)), ca.chain_start, ca.q0, ca.persistence, ca.zeta,
                    ca.d_extra, 1.0, KT, GRID, 0.0, 0.0, 1e-3, 1, rng)  # fmt: skip
