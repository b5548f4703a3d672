"""DNA as free-draining bead-spring chains with Marko–Siggia springs (2-D Brownian dynamics).

Model (units µm, s, pN; kT in pN·µm). A chain of ``N_b = n_springs + 1`` beads at r_i::

    dr_i = [u(r_i) + (F_i − F_{i−1})/ζ + f_ext,i/ζ]·dt + √(2kT/ζ)·dW_i + √(2·D_extra)·dW_c

F_s is the Marko–Siggia force of spring s (bead s → s+1, pulling the beads together),
u the electrokinetic velocity (same mobility for every bead: free draining), dW_c one
common-mode Wiener increment per chain (adds centre-of-mass diffusion, leaves the internal
modes untouched; see :func:`chain_parameters`).

Integrator (per chain, per sub-step of length δt): flow, external force and noise are
explicit; the spring forces are fully implicit (backward Euler). The new positions minimise
the strictly convex function::

    Φ(r) = ζ/(2δt)·Σ|r_i − p_i|² + Σ_s U(|r_{s+1} − r_s|),
    p_i = r_i⁰ + δt·(u(r_i⁰) + f_ext,i/ζ) + noise,

U being the (convex, increasing) Marko–Siggia potential that diverges at Q₀. Φ is minimised by
damped Newton (block-tridiagonal 2×2 solve, backtracking line search that only accepts
iterates with every spring < Q₀), so no spring can reach Q₀ and stiff springs are stable at
any δt. Sub-steps: δt ≤ ``spring_fraction``·ζ/(4H) (resolves the Gaussian spring modes, so
equilibrium statistics are accurate) and δt ≤ ``max_strain``/ε̇_loc with ε̇_loc the largest
relative velocity of neighbouring beads per unit spring length (keeps the explicit flow term
accurate). A sub-step whose Newton solve does not converge, or that leaves a spring above
(1 − 1e-3)·Q₀, is rejected and retried with half the sub-step and fresh random numbers (this
is a safety net: it was never triggered in the validation runs, so its bias is immaterial).

Randomness: kernels draw from a ``numpy.random.Generator`` inside numba; chains are advanced
one after the other, so results are identical for an identical generator state and call
sequence.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from ekstretch.physics.brownian import DEFAULT_TEMPERATURE_K, thermal_energy_pN_um
from ekstretch.physics.fieldgrid import FieldGrid, velocity_at_point

MAX_FRACTIONAL_SPRING_EXTENSION = 1.0 - 1e-3
"""A sub-step leaving any spring longer than this fraction of Q₀ is rejected."""


def marko_siggia_force_pN(
    R_um: np.ndarray | float, Q0_um: float, persistence_um: float, kT: float
) -> np.ndarray | float:
    """Marko–Siggia spring force (pN) at extension R (µm): (kT/A)[1/(4(1−R/Q₀)²) − 1/4 + R/Q₀].

    ``kT`` in pN·µm. Valid for 0 ≤ R < Q₀; returns inf at R ≥ Q₀.
    """
    x = np.asarray(R_um, dtype=np.float64) / Q0_um
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (kT / persistence_um) * (0.25 / (1.0 - x) ** 2 - 0.25 + x)
    f = np.where(x < 1.0, f, np.inf)
    return float(f) if f.ndim == 0 else f


def marko_siggia_energy_pN_um(
    R_um: np.ndarray | float, Q0_um: float, persistence_um: float, kT: float
) -> np.ndarray | float:
    """Spring potential U(R) = ∫₀ᴿ F dR' (pN·µm); inf at R ≥ Q₀."""
    r = np.asarray(R_um, dtype=np.float64)
    x = r / Q0_um
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (kT / persistence_um) * (
            0.25 * Q0_um * (1.0 / (1.0 - x) - 1.0) - 0.25 * r + 0.5 * r * x
        )
    u = np.where(x < 1.0, u, np.inf)
    return float(u) if u.ndim == 0 else u


@dataclass(frozen=True)
class ChainParameters:
    """Parameters of one bead-spring chain; build with :func:`chain_parameters`.

    Attributes:
        contour_um: contour length L, µm.
        n_springs: number of springs N_s (beads N_b = N_s + 1).
        persistence_um: persistence length A, µm.
        relaxation_time_s: longest relaxation time τ of the mean-square extension, s.
        diffusion_um2_per_s: centre-of-mass diffusion coefficient D, µm²/s.
        temperature_K: temperature, K.
        kT_pN_um: k_B·T, pN·µm.
        q0_um: maximum spring length Q₀ = L/N_s, µm.
        spring_constant_pN_per_um: small-extension stiffness H = 3kT/(2·A·Q₀), pN/µm.
        effective_spring_constant_pN_per_um: H_eff = 2kT/⟨R²⟩ in 2-D equilibrium, pN/µm.
        zeta_pN_s_per_um: bead drag coefficient ζ, pN·s/µm.
        d_extra_um2_per_s: common-mode diffusivity added to every bead, µm²/s.
    """

    contour_um: float
    n_springs: int
    persistence_um: float
    relaxation_time_s: float
    diffusion_um2_per_s: float
    temperature_K: float
    kT_pN_um: float
    q0_um: float
    spring_constant_pN_per_um: float
    effective_spring_constant_pN_per_um: float
    zeta_pN_s_per_um: float
    d_extra_um2_per_s: float

    @property
    def n_beads(self) -> int:
        """Number of beads N_b = N_s + 1."""
        return self.n_springs + 1

    @property
    def rouse_time_s(self) -> float:
        """Discrete Rouse time τ₁ = ζ/(4H_eff·sin²(π/(2N_b))) of the first mode amplitude, s."""
        return self.zeta_pN_s_per_um / (
            4.0
            * self.effective_spring_constant_pN_per_um
            * math.sin(math.pi / (2 * self.n_beads)) ** 2
        )

    @property
    def spring_time_s(self) -> float:
        """Fastest small-extension time scale ζ/(4H), s."""
        return self.zeta_pN_s_per_um / (4.0 * self.spring_constant_pN_per_um)

    @property
    def free_draining_diffusion_um2_per_s(self) -> float:
        """Centre-of-mass diffusion of the bare free-draining chain, kT/(N_b·ζ), µm²/s."""
        return self.kT_pN_um / (self.n_beads * self.zeta_pN_s_per_um)


def chain_parameters(
    contour_um: float,
    n_springs: int,
    persistence_um: float,
    relaxation_time_s: float,
    diffusion_um2_per_s: float,
    temperature_K: float = DEFAULT_TEMPERATURE_K,
) -> ChainParameters:
    """Derive spring and drag parameters of a chain from its measurable properties.

    Q₀ = L/N_s; H = 3kT/(2·A·Q₀) (small-extension stiffness). τ is the relaxation time of
    ⟨x²⟩, i.e. half the discrete Rouse time of the first mode: τ₁ = ζ/(4·H_eff·sin²(π/(2N_b)))
    = 2τ. H_eff = 2kT/⟨R²⟩ is the effective stiffness of a spring in 2-D equilibrium, ⟨R²⟩
    the exact Boltzmann average (:func:`spring_mean_square_length`); with Q₀ ≈ 20 Kuhn
    lengths H_eff ≈ 1.16·H because thermal fluctuations already sample the Marko–Siggia
    nonlinearity, and using H instead would make the simulated τ ≈ 15 % shorter than asked.
    The chain's free-draining centre-of-mass diffusion kT/(N_b·ζ) is far below experiment
    (no hydrodynamic interaction), so D_extra = max(0, D − kT/(N_b·ζ)) is added as a
    common-mode random displacement of all beads (internal modes untouched).
    """
    if not contour_um > 0:
        raise ValueError(f"contour must be > 0 µm, got {contour_um}")
    if int(n_springs) != n_springs or n_springs < 1:
        raise ValueError(f"n_springs must be a positive integer, got {n_springs}")
    if not persistence_um > 0:
        raise ValueError(f"persistence length must be > 0 µm, got {persistence_um}")
    if not relaxation_time_s > 0:
        raise ValueError(f"relaxation time must be > 0 s, got {relaxation_time_s}")
    if not diffusion_um2_per_s >= 0:
        raise ValueError(f"diffusion must be >= 0 µm²/s, got {diffusion_um2_per_s}")
    n_springs = int(n_springs)
    kT = thermal_energy_pN_um(temperature_K)
    q0 = contour_um / n_springs
    h = 3.0 * kT / (2.0 * persistence_um * q0)
    h_eff = 2.0 * kT / spring_mean_square_length(q0, persistence_um, kT)
    n_beads = n_springs + 1
    zeta = 2.0 * relaxation_time_s * 4.0 * h_eff * math.sin(math.pi / (2 * n_beads)) ** 2
    d_extra = max(0.0, diffusion_um2_per_s - kT / (n_beads * zeta))
    return ChainParameters(
        contour_um=float(contour_um),
        n_springs=n_springs,
        persistence_um=float(persistence_um),
        relaxation_time_s=float(relaxation_time_s),
        diffusion_um2_per_s=float(diffusion_um2_per_s),
        temperature_K=float(temperature_K),
        kT_pN_um=kT,
        q0_um=q0,
        spring_constant_pN_per_um=h,
        effective_spring_constant_pN_per_um=h_eff,
        zeta_pN_s_per_um=zeta,
        d_extra_um2_per_s=d_extra,
    )


class ChainArrays(NamedTuple):
    """Per-chain arrays for :func:`step_chains`, stacked from several ChainParameters."""

    chain_start: np.ndarray  # (n_chains + 1,) int64 bead offsets
    q0: np.ndarray  # µm
    persistence: np.ndarray  # µm
    zeta: np.ndarray  # pN·s/µm
    d_extra: np.ndarray  # µm²/s


def chain_arrays(params: Sequence[ChainParameters]) -> ChainArrays:
    """Stack chain parameters into the arrays :func:`step_chains` takes (chains in order)."""
    n_beads = np.array([p.n_beads for p in params], dtype=np.int64)
    chain_start = np.zeros(len(params) + 1, dtype=np.int64)
    np.cumsum(n_beads, out=chain_start[1:])
    return ChainArrays(
        chain_start=chain_start,
        q0=np.array([p.q0_um for p in params], dtype=np.float64),
        persistence=np.array([p.persistence_um for p in params], dtype=np.float64),
        zeta=np.array([p.zeta_pN_s_per_um for p in params], dtype=np.float64),
        d_extra=np.array([p.d_extra_um2_per_s for p in params], dtype=np.float64),
    )


class ChainStepStats(NamedTuple):
    """Integrator counters accumulated over one :func:`step_chains` call."""

    substeps: int  # accepted sub-steps, summed over chains
    rejections: int  # rejected (halved) sub-steps
    newton_iterations: int  # Newton iterations of accepted and rejected sub-steps
    failures: int  # outer steps abandoned (positions left unchanged), normally 0
    max_spring_fraction: float  # largest R/Q₀ of any spring at any accepted sub-step


# ---------------------------------------------------------------------------------------------
# numba kernels


@njit(cache=True, inline="always")
def _ms_energy(r, q0, c):
    x = r / q0
    return c * (0.25 * q0 * (1.0 / (1.0 - x) - 1.0) - 0.25 * r + 0.5 * r * x)


@njit(cache=True, inline="always")
def _ms_f_over_r(x, q0, c):
    # F/R written without the 1/R so that it is regular at R = 0
    om = 1.0 - x
    return c / q0 * ((2.0 - x) / (4.0 * om * om) + 1.0)


@njit(cache=True, inline="always")
def _ms_dfdr(x, q0, c):
    om = 1.0 - x
    return c / q0 * (0.5 / (om * om * om) + 1.0)


@njit(cache=True)
def _objective(r, p, n, a_coef, q0, c):
    """Φ(r) for the first n beads; inf if any spring is at or beyond Q₀."""
    phi = 0.0
    for i in range(n):
        dx = r[i, 0] - p[i, 0]
        dy = r[i, 1] - p[i, 1]
        phi += a_coef * (dx * dx + dy * dy)
    for s in range(n - 1):
        dx = r[s + 1, 0] - r[s, 0]
        dy = r[s + 1, 1] - r[s, 1]
        length = math.sqrt(dx * dx + dy * dy)
        if not length < q0:
            return np.inf
        phi += _ms_energy(length, q0, c)
    return phi


@njit(cache=True)
def _max_fraction(r, n, q0):
    m = 0.0
    for s in range(n - 1):
        dx = r[s + 1, 0] - r[s, 0]
        dy = r[s + 1, 1] - r[s, 1]
        f = math.sqrt(dx * dx + dy * dy) / q0
        if not f <= m:  # also propagates NaN
            m = f
    return m


@njit(cache=True)
def _implicit_spring_solve(r, p, n, zeta, dt, q0, c, k_spring, g, cinv, rhs, d, trial):
    """Backward-Euler spring update: r ← argmin Φ, starting from the feasible r given.

    Returns the number of Newton iterations, or −1 if the solve did not converge.
    """
    a_diag = zeta / dt
    half_a = 0.5 * a_diag
    tol = 1e-10 * q0
    inv_q0 = 1.0 / q0
    cq = c * inv_q0
    tiny2 = (1e-12 * q0) ** 2
    phi = _objective(r, p, n, half_a, q0, c)
    for it in range(1, 80):
        # gradient g and spring Hessian blocks K_s = U'' q̂q̂ᵀ + (F/R)(I − q̂q̂ᵀ)
        for i in range(n):
            g[i, 0] = a_diag * (r[i, 0] - p[i, 0])
            g[i, 1] = a_diag * (r[i, 1] - p[i, 1])
        for s in range(n - 1):
            dx = r[s + 1, 0] - r[s, 0]
            dy = r[s + 1, 1] - r[s, 1]
            len2 = dx * dx + dy * dy
            length = math.sqrt(len2)
            x = length * inv_q0
            inv_om = 1.0 / (1.0 - x)
            inv_om2 = inv_om * inv_om
            fr = cq * (0.25 * (2.0 - x) * inv_om2 + 1.0)  # F/R
            kl = cq * (0.5 * inv_om2 * inv_om + 1.0)  # dF/dR
            g[s, 0] -= fr * dx
            g[s, 1] -= fr * dy
            g[s + 1, 0] += fr * dx
            g[s + 1, 1] += fr * dy
            if len2 > tiny2:
                w = (kl - fr) / len2
                k_spring[s, 0] = fr + w * dx * dx
                k_spring[s, 1] = w * dx * dy
                k_spring[s, 2] = fr + w * dy * dy
            else:  # kl = fr at R = 0: isotropic
                k_spring[s, 0] = kl
                k_spring[s, 1] = 0.0
                k_spring[s, 2] = kl
        # block Thomas on M d = −g, M = a·I + Σ spring blocks (SPD, block tridiagonal)
        for i in range(n):
            m00 = a_diag
            m01 = 0.0
            m11 = a_diag
            b0 = -g[i, 0]
            b1 = -g[i, 1]
            if i > 0:
                k00 = k_spring[i - 1, 0]
                k01 = k_spring[i - 1, 1]
                k11 = k_spring[i - 1, 2]
                m00 += k00
                m01 += k01
                m11 += k11
                # M_{i-1,i} = −K; subtract Kᵀ C⁻¹ K and add K C⁻¹ rhs'
                c00 = cinv[i - 1, 0]
                c01 = cinv[i - 1, 1]
                c11 = cinv[i - 1, 2]
                t00 = c00 * k00 + c01 * k01
                t01 = c00 * k01 + c01 * k11
                t10 = c01 * k00 + c11 * k01
                t11 = c01 * k01 + c11 * k11
                m00 -= k00 * t00 + k01 * t10
                m01 -= k00 * t01 + k01 * t11
                m11 -= k01 * t01 + k11 * t11
                y0 = c00 * rhs[i - 1, 0] + c01 * rhs[i - 1, 1]
                y1 = c01 * rhs[i - 1, 0] + c11 * rhs[i - 1, 1]
                b0 += k00 * y0 + k01 * y1
                b1 += k01 * y0 + k11 * y1
            if i < n - 1:
                m00 += k_spring[i, 0]
                m01 += k_spring[i, 1]
                m11 += k_spring[i, 2]
            inv_det = 1.0 / (m00 * m11 - m01 * m01)
            cinv[i, 0] = m11 * inv_det
            cinv[i, 1] = -m01 * inv_det
            cinv[i, 2] = m00 * inv_det
            rhs[i, 0] = b0
            rhs[i, 1] = b1
        dmax = 0.0
        slope = 0.0
        for i in range(n - 1, -1, -1):
            b0 = rhs[i, 0]
            b1 = rhs[i, 1]
            if i < n - 1:
                b0 += k_spring[i, 0] * d[i + 1, 0] + k_spring[i, 1] * d[i + 1, 1]
                b1 += k_spring[i, 1] * d[i + 1, 0] + k_spring[i, 2] * d[i + 1, 1]
            d[i, 0] = cinv[i, 0] * b0 + cinv[i, 1] * b1
            d[i, 1] = cinv[i, 1] * b0 + cinv[i, 2] * b1
            slope += g[i, 0] * d[i, 0] + g[i, 1] * d[i, 1]
            dmax = max(dmax, abs(d[i, 0]), abs(d[i, 1]))
        if not dmax < 1e300:  # NaN or overflow
            return -1
        # backtracking line search, feasible iterates only
        alpha = 1.0
        accepted = False
        for _ in range(60):
            for i in range(n):
                trial[i, 0] = r[i, 0] + alpha * d[i, 0]
                trial[i, 1] = r[i, 1] + alpha * d[i, 1]
            phi_trial = _objective(trial, p, n, half_a, q0, c)
            if phi_trial <= phi + 1e-4 * alpha * slope or alpha * dmax < tol:
                if phi_trial < np.inf:
                    accepted = True
                    break
            alpha *= 0.5
        if not accepted:
            return -1
        for i in range(n):
            r[i, 0] = trial[i, 0]
            r[i, 1] = trial[i, 1]
        phi = phi_trial
        # quadratic convergence: after a full step of size d the error is O(d²/Q₀)
        if alpha * dmax < tol or (alpha == 1.0 and dmax < 1e-6 * q0):
            return it
    return -1


@njit(cache=True)
def _explicit_guess(r_old, p, n, q0, c, dt_over_zeta, r):
    """r = p + δt/ζ·F(r_old) if every spring's δt·k_local/ζ < 0.25 and r is feasible."""
    for i in range(n):
        r[i, 0] = p[i, 0]
        r[i, 1] = p[i, 1]
    for s in range(n - 1):
        dx = r_old[s + 1, 0] - r_old[s, 0]
        dy = r_old[s + 1, 1] - r_old[s, 1]
        x = math.sqrt(dx * dx + dy * dy) / q0
        if _ms_dfdr(x, q0, c) * dt_over_zeta > 0.25:
            return False
        fr = _ms_f_over_r(x, q0, c) * dt_over_zeta
        r[s, 0] += fr * dx
        r[s, 1] += fr * dy
        r[s + 1, 0] -= fr * dx
        r[s + 1, 1] -= fr * dy
    return _max_fraction(r, n, q0) < MAX_FRACTIONAL_SPRING_EXTENSION


@njit(cache=True)
def step_chains_kernel(
    pos,
    chain_start,
    q0,
    persistence,
    zeta,
    d_extra,
    mobility,
    kT,
    e,
    x0,
    y0,
    h,
    v1,
    v2,
    dt,
    n_steps,
    rng,
    end_force,
    spring_fraction,
    max_strain,
    stats,
    max_fraction_seen,
):
    """Numba kernel behind :func:`step_chains`; callable from other numba code.

    ``end_force`` (n_chains, 2) pN is applied to each chain's last bead and its negative to the
    first bead; ``stats`` (4,) int64 accumulates (substeps, rejections, newton iterations,
    failures) and ``max_fraction_seen`` (1,) float64 the largest R/Q₀ of any accepted
    sub-step. Chains are advanced one after the other through all ``n_steps``.
    """
    n_chains = chain_start.shape[0] - 1
    nmax = 1
    for ch in range(n_chains):
        nmax = max(nmax, chain_start[ch + 1] - chain_start[ch])
    r = np.empty((nmax, 2))
    r_old = np.empty((nmax, 2))
    p = np.empty((nmax, 2))
    u = np.empty((nmax, 2))
    g = np.empty((nmax, 2))
    cinv = np.empty((nmax, 3))
    rhs = np.empty((nmax, 2))
    d = np.empty((nmax, 2))
    trial = np.empty((nmax, 2))
    k_spring = np.empty((nmax, 3))
    for ch in range(n_chains):
        b0 = chain_start[ch]
        n = chain_start[ch + 1] - b0
        if n <= 0:
            continue
        q = q0[ch]
        c = kT / persistence[ch]
        z = zeta[ch]
        mu = mobility[ch]
        h_spring = 1.5 * c / q
        dt_spring = spring_fraction * z / (4.0 * h_spring)
        amp_bead = math.sqrt(2.0 * kT / z)
        amp_common = math.sqrt(2.0 * d_extra[ch])
        fx_end = end_force[ch, 0] / z
        fy_end = end_force[ch, 1] / z
        for i in range(n):
            r_old[i, 0] = pos[b0 + i, 0]
            r_old[i, 1] = pos[b0 + i, 1]
        for _ in range(n_steps):
            t_left = dt
            dt_try = dt
            halvings = 0
            failed = False
            while t_left > 1e-12 * dt:
                # explicit velocities and the local stretching rate
                rate = 0.0
                for i in range(n):
                    a, b = velocity_at_point(e, x0, y0, h, v1, v2, mu, r_old[i, 0], r_old[i, 1])
                    u[i, 0] = a
                    u[i, 1] = b
                for s in range(n - 1):
                    dx = r_old[s + 1, 0] - r_old[s, 0]
                    dy = r_old[s + 1, 1] - r_old[s, 1]
                    length = max(math.sqrt(dx * dx + dy * dy), 1e-3 * q)
                    dux = u[s + 1, 0] - u[s, 0]
                    duy = u[s + 1, 1] - u[s, 1]
                    rate = max(rate, math.sqrt(dux * dux + duy * duy) / length)
                dt_max = min(dt_spring, dt_try)
                if rate * dt_max > max_strain:
                    dt_max = max_strain / rate
                n_sub = math.ceil(t_left / dt_max * (1.0 - 1e-12))
                dts = t_left / max(n_sub, 1)
                # predictor: flow, end force, noise
                sb = amp_bead * math.sqrt(dts)
                sc = amp_common * math.sqrt(dts)
                cx = sc * rng.standard_normal()
                cy = sc * rng.standard_normal()
                for i in range(n):
                    p[i, 0] = r_old[i, 0] + dts * u[i, 0] + sb * rng.standard_normal() + cx
                    p[i, 1] = r_old[i, 1] + dts * u[i, 1] + sb * rng.standard_normal() + cy
                p[0, 0] -= dts * fx_end
                p[0, 1] -= dts * fy_end
                p[n - 1, 0] += dts * fx_end
                p[n - 1, 1] += dts * fy_end
                # initial guess: explicit Euler if the springs are soft enough, else the
                # predictor if feasible, else the old chain translated (always feasible)
                if _explicit_guess(r_old, p, n, q, c, dts / z, r):
                    pass
                elif _max_fraction(p, n, q) < MAX_FRACTIONAL_SPRING_EXTENSION:
                    for i in range(n):
                        r[i, 0] = p[i, 0]
                        r[i, 1] = p[i, 1]
                else:
                    mx = 0.0
                    my = 0.0
                    for i in range(n):
                        mx += p[i, 0] - r_old[i, 0]
                        my += p[i, 1] - r_old[i, 1]
                    mx /= n
                    my /= n
                    for i in range(n):
                        r[i, 0] = r_old[i, 0] + mx
                        r[i, 1] = r_old[i, 1] + my
                if n > 1:
                    iters = _implicit_spring_solve(
                        r, p, n, z, dts, q, c, k_spring, g, cinv, rhs, d, trial
                    )
                else:
                    iters = 0
                if iters >= 0:
                    stats[2] += iters
                else:
                    stats[2] += 80
                frac_new = _max_fraction(r, n, q)
                if iters < 0 or not frac_new < MAX_FRACTIONAL_SPRING_EXTENSION:
                    stats[1] += 1
                    halvings += 1
                    dt_try = 0.5 * dts
                    if halvings > 60:
                        failed = True
                        break
                    continue
                stats[0] += 1
                if frac_new > max_fraction_seen[0]:
                    max_fraction_seen[0] = frac_new
                for i in range(n):
                    r_old[i, 0] = r[i, 0]
                    r_old[i, 1] = r[i, 1]
                t_left -= dts
            if failed:
                stats[3] += 1
                for i in range(n):
                    r_old[i, 0] = pos[b0 + i, 0]
                    r_old[i, 1] = pos[b0 + i, 1]
                break
            for i in range(n):
                pos[b0 + i, 0] = r_old[i, 0]
                pos[b0 + i, 1] = r_old[i, 1]


def step_chains(
    pos: np.ndarray,
    chain_start: np.ndarray,
    q0: np.ndarray,
    persistence: np.ndarray,
    zeta: np.ndarray,
    d_extra: np.ndarray,
    mobility: np.ndarray,
    kT: float,
    field: FieldGrid,
    v1: float,
    v2: float,
    dt: float,
    n_steps: int,
    rng: np.random.Generator,
    end_force: np.ndarray | None = None,
    spring_fraction: float = 0.25,
    max_strain: float = 0.05,
) -> ChainStepStats:
    """Advance bead-spring chains by ``n_steps`` outer steps of ``dt`` seconds, in place.

    Args:
        pos: (n_total, 2) float64 C-contiguous bead positions, µm; chain k occupies rows
            ``chain_start[k]:chain_start[k+1]`` in bead order. Overwritten.
        chain_start: (n_chains + 1,) int64 bead offsets (``chain_arrays(...).chain_start``).
        q0, persistence, zeta, d_extra: (n_chains,) Q₀ µm, A µm, ζ pN·s/µm, D_extra µm²/s.
        mobility: (n_chains,) signed electrokinetic mobility of every bead, µm²/(V·s).
        kT: thermal energy, pN·µm.
        field: field per unit volt; v1, v2 electrode voltages (V), constant over the call.
        dt: outer step, s; the integrator sub-steps as needed (see module docstring).
        n_steps: number of outer steps.
        rng: random generator; its state is advanced.
        end_force: optional (n_chains, 2) force in pN pulling each chain's last bead (and the
            opposite force on its first bead), e.g. to emulate tweezers; zero by default.
        spring_fraction: sub-step limit as a fraction of the spring time ζ/(4H).
        max_strain: sub-step limit on local strain (ε̇_loc·δt) of the explicit flow term.

    Returns:
        Integrator counters (sub-steps, rejections, Newton iterations, failures).
    """
    if not (
        isinstance(pos, np.ndarray)
        and pos.dtype == np.float64
        and pos.ndim == 2
        and pos.shape[1] == 2
        and pos.flags.c_contiguous
        and pos.flags.writeable
    ):
        raise ValueError("pos must be a writeable C-contiguous float64 array of shape (n, 2)")
    chain_start = np.ascontiguousarray(chain_start, dtype=np.int64)
    n_chains = chain_start.shape[0] - 1
    if (
        chain_start.ndim != 1
        or n_chains < 0
        or chain_start[0] != 0
        or chain_start[-1] != pos.shape[0]
        or np.any(np.diff(chain_start) < 1)
    ):
        raise ValueError("chain_start must rise from 0 to len(pos) with at least 1 bead per chain")

    def per_chain(v: np.ndarray | float, name: str) -> np.ndarray:
        arr = np.ascontiguousarray(np.broadcast_to(np.asarray(v, dtype=np.float64), (n_chains,)))
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite")
        return arr

    q0 = per_chain(q0, "q0")
    persistence = per_chain(persistence, "persistence")
    zeta = per_chain(zeta, "zeta")
    d_extra = per_chain(d_extra, "d_extra")
    mobility = per_chain(mobility, "mobility")
    if np.any(q0 <= 0) or np.any(persistence <= 0) or np.any(zeta <= 0) or np.any(d_extra < 0):
        raise ValueError("need q0, persistence, zeta > 0 and d_extra >= 0")
    if end_force is None:
        forces = np.zeros((n_chains, 2))
    else:
        forces = np.ascontiguousarray(
            np.broadcast_to(np.asarray(end_force, dtype=np.float64), (n_chains, 2))
        )
    if not kT > 0 or not dt > 0 or n_steps < 0:
        raise ValueError("need kT > 0, dt > 0 and n_steps >= 0")
    if not 0 < spring_fraction <= 1 or not 0 < max_strain <= 1:
        raise ValueError("spring_fraction and max_strain must be in (0, 1]")
    springs = np.diff(pos, axis=0)
    springs[chain_start[1:-1] - 1] = 0.0  # no spring across chain boundaries
    lengths = np.hypot(springs[:, 0], springs[:, 1])
    beads_q0 = np.repeat(q0, np.diff(chain_start))[:-1] if pos.shape[0] else q0
    if not np.all(lengths < beads_q0):
        raise ValueError("every spring must be shorter than its Q0 (and positions finite)")
    stats = np.zeros(4, dtype=np.int64)
    max_fraction_seen = np.zeros(1)
    step_chains_kernel(
        pos,
        chain_start,
        q0,
        persistence,
        zeta,
        d_extra,
        mobility,
        float(kT),
        field.e,
        float(field.x0_um),
        float(field.y0_um),
        float(field.h_um),
        float(v1),
        float(v2),
        float(dt),
        int(n_steps),
        rng,
        forces,
        float(spring_fraction),
        float(max_strain),
        stats,
        max_fraction_seen,
    )
    return ChainStepStats(int(stats[0]), int(stats[1]), int(stats[2]), int(stats[3]),
                          float(max_fraction_seen[0]))


# ---------------------------------------------------------------------------------------------
# conformations


def _radial_density(
    q0_um: float, persistence_um: float, kT: float, grid_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Grid over [0, Q₀] and the unnormalised 2-D spring-length density R·exp(−U/kT)."""
    r = np.linspace(0.0, q0_um, grid_points)
    w = np.zeros_like(r)
    u = marko_siggia_energy_pN_um(r[:-1], q0_um, persistence_um, kT)
    w[:-1] = r[:-1] * np.exp(-u / kT)
    return r, w


def spring_mean_square_length(
    q0_um: float, persistence_um: float, kT: float, grid_points: int = 20001
) -> float:
    """Equilibrium ⟨R²⟩ (µm²) of one 2-D Marko–Siggia spring, density ∝ R·exp(−U(R)/kT)."""
    r, w = _radial_density(q0_um, persistence_um, kT, grid_points)
    return float(np.trapezoid(r * r * w, r) / np.trapezoid(w, r))


def spring_length_samples(
    params: ChainParameters, n: int, rng: np.random.Generator, grid_points: int = 4001
) -> np.ndarray:
    """n spring lengths (µm) from the exact 2-D equilibrium density ∝ R·exp(−U(R)/kT).

    Inverse-CDF sampling on a grid of ``grid_points`` nodes over [0, Q₀].
    """
    r, w = _radial_density(params.q0_um, params.persistence_um, params.kT_pN_um, grid_points)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(r))])
    cdf /= cdf[-1]
    return np.interp(rng.random(n), cdf, r)


def equilibrium_chain(
    params: ChainParameters,
    rng: np.random.Generator,
    centre_um: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """An equilibrium conformation (N_b, 2), µm, with its centre of mass at ``centre_um``.

    In equilibrium the springs of a free chain are independent and isotropic, so this is an
    exact sample (no relaxation run needed): spring lengths from
    :func:`spring_length_samples`, directions uniform.
    """
    lengths = spring_length_samples(params, params.n_springs, rng)
    angles = rng.uniform(0.0, 2.0 * np.pi, params.n_springs)
    steps = np.stack([lengths * np.cos(angles), lengths * np.sin(angles)], axis=1)
    chain = np.zeros((params.n_beads, 2))
    np.cumsum(steps, axis=0, out=chain[1:])
    chain += np.asarray(centre_um, dtype=np.float64) - chain.mean(axis=0)
    return chain


def chain_extension_x(pos_chain: np.ndarray) -> float:
    """Projected extension along x (max x − min x of the beads), µm."""
    x = np.asarray(pos_chain)[:, 0]
    return float(x.max() - x.min())


def radius_of_gyration(pos_chain: np.ndarray) -> float:
    """In-plane radius of gyration √⟨|r − r_cm|²⟩ of the beads, µm."""
    p = np.asarray(pos_chain, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))


def centre_of_mass(pos_chain: np.ndarray) -> np.ndarray:
    """Mean bead position (2,), µm."""
    return np.asarray(pos_chain, dtype=np.float64).mean(axis=0)


def chain_extensions_x(pos: np.ndarray, chain_start: np.ndarray) -> np.ndarray:
    """:func:`chain_extension_x` of every chain of a stacked position array, µm."""
    x = pos[:, 0]
    starts = np.asarray(chain_start[:-1])
    return np.maximum.reduceat(x, starts) - np.minimum.reduceat(x, starts)


def radii_of_gyration(pos: np.ndarray, chain_start: np.ndarray) -> np.ndarray:
    """:func:`radius_of_gyration` of every chain of a stacked position array, µm."""
    starts = np.asarray(chain_start[:-1])
    counts = np.diff(chain_start)
    cm = np.add.reduceat(pos, starts, axis=0) / counts[:, None]
    d2 = np.sum((pos - np.repeat(cm, counts, axis=0)) ** 2, axis=1)
    return np.sqrt(np.add.reduceat(d2, starts) / counts)
