"""Seeded simulators shared by the analysis tests (independent of the code under test)."""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter


def simulate_ar2(
    a: float, alpha: float, q: float, n: int, seed: int, burn_in: int = 10_000
) -> np.ndarray:
    """``x_{n+1} = a x_n − α x_{n−1} + ξ_n`` with ``⟨ξ²⟩ = q``, burn-in discarded."""
    rng = np.random.default_rng(seed)
    xi = rng.normal(0.0, np.sqrt(q), n + burn_in)
    return lfilter([1.0], [1.0, -a, alpha], xi)[burn_in:]


def simulate_ou_fine(
    relaxation_time_s: float,
    variance: float,
    dt_s: float,
    n: int,
    seed: int,
    n_chains: int = 1,
) -> np.ndarray:
    """Exactly discretised OU samples on a fine grid, shape ``(n_chains, n)``."""
    rng = np.random.default_rng(seed)
    rho = np.exp(-dt_s / relaxation_time_s)
    noise = rng.normal(0.0, np.sqrt(variance * (1.0 - rho**2)), (n_chains, n))
    noise[:, 0] = rng.normal(0.0, np.sqrt(variance), n_chains)  # start in the stationary state
    return lfilter([1.0], [1.0, -rho], noise, axis=1)


def simulate_feedback_euler(
    kappa_per_s: float,
    strain_rate_per_s: float,
    diffusion_um2_per_s: float,
    frame_s: float,
    delay_frames: int,
    n_frames: int,
    n_sub: int,
    n_traj: int,
    seed: int,
) -> np.ndarray:
    """Euler–Maruyama of ``dx = [ε̇x + v]dt + √(2D)dW`` with a piecewise-constant delayed
    correction ``v = −κ x_{n−d}`` held over each frame. Returns the frame-time samples,
    shape ``(n_traj, n_frames)``."""
    rng = np.random.default_rng(seed)
    dt = frame_s / n_sub
    x = np.zeros(n_traj)
    prev = np.zeros(n_traj)  # x_{n-1}
    out = np.empty((n_traj, n_frames))
    amp = np.sqrt(2.0 * diffusion_um2_per_s * dt)
    for n in range(n_frames):
        out[:, n] = x
        measured = x if delay_frames == 0 else prev
        v = -kappa_per_s * measured
        prev = x.copy()
        for _ in range(n_sub):
            x = x + (strain_rate_per_s * x + v) * dt + amp * rng.standard_normal(n_traj)
    return out


def simulate_feedback_blurred(
    kappa_per_s: float,
    strain_rate_per_s: float,
    diffusion_um2_per_s: float,
    frame_s: float,
    n_frames: int,
    n_sub: int,
    n_traj: int,
    seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Camera trap with full-frame exposure: frame n is exposed over [t_n, t_{n+1}), its
    average position m_n sets v = −κ m_n during the next frame (one frame of latency).
    Returns (true x at t_n, m_n), each of shape ``(n_traj, n_frames)``."""
    rng = np.random.default_rng(seed)
    dt = frame_s / n_sub
    amp = np.sqrt(2.0 * diffusion_um2_per_s * dt)
    x = np.zeros(n_traj)
    v = np.zeros(n_traj)
    true = np.empty((n_traj, n_frames))
    meas = np.empty((n_traj, n_frames))
    for n in range(n_frames):
        true[:, n] = x
        acc = np.zeros(n_traj)
        for _ in range(n_sub):
            x = x + (strain_rate_per_s * x + v) * dt + amp * rng.standard_normal(n_traj)
            acc += x
        meas[:, n] = acc / n_sub
        v = -kappa_per_s * meas[:, n]
    return true, meas


def simulate_ou_camera(
    corner_frequency_hz: float,
    diffusion_um2_per_s: float,
    frame_s: float,
    exposure_s: float,
    n_frames: int,
    seed: int,
    n_sub: int = 20,
) -> np.ndarray:
    """Camera samples of an OU process ``dx = −2π f_c x dt + √(2D) dW``.

    The path is drawn exactly (AR(1) with ``ρ = e^{−λ dt}``) on a fine grid of ``dt =
    exposure/n_sub`` (``frame/n_sub`` without exposure), started in the stationary state; each
    sample is the trapezoid average of the path over the exposure ``[t_n − t_e, t_n]`` (the
    instantaneous ``x(t_n)`` for ``t_e = 0``). ``frame_s`` must be a multiple of ``dt``.
    """
    dt = (exposure_s if exposure_s > 0 else frame_s) / n_sub
    per_frame = int(round(frame_s / dt))
    if abs(per_frame * dt - frame_s) > 1e-9 * frame_s:
        raise ValueError("frame_s must be a multiple of exposure_s/n_sub")
    lam = 2 * np.pi * corner_frequency_hz
    var = diffusion_um2_per_s / lam
    path = simulate_ou_fine(1 / lam, var, dt, n_frames * per_frame + 1, seed)[0]
    ends = per_frame * np.arange(1, n_frames + 1)
    if exposure_s == 0:
        return path[ends]
    w = np.ones(n_sub + 1)
    w[[0, -1]] = 0.5
    w /= w.sum()
    idx = ends[:, None] - n_sub + np.arange(n_sub + 1)[None, :]
    return path[idx] @ w
