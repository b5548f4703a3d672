"""Exact theory of the camera feedback trap and the paper's confinement estimates.

Units: µm, s, V (``DESIGN.md``); temperatures in K, viscosities in Pa·s, radii of particles in
nm (names carry units). All functions are pure. Functions documented as *broadcasting* accept
scalars or arrays and return a ``float`` for scalar input and an ``ndarray`` otherwise.

Model and timing convention
---------------------------
Along the elongational axis the object obeys ``dx = (ε̇ x + v(t)) dt + sqrt(2 D) dW`` where
``v(t)`` is the electrokinetic correction velocity. The camera samples ``x_n = x(n t_s)`` and the
controller sets a constant velocity ``v = -κ x_m`` for one whole frame, where
``κ = gain_V_per_um × drift_um_per_s_per_V`` (1/s). With ``delay_frames = d`` the velocity
computed from ``x_n`` acts during ``[t_{n+d}, t_{n+d+1})``:

* ``d = 1`` (the paper's "latency exactly one frame"): ``x_{n+1} = a x_n − α x_{n−1} + ξ_n``,
  an AR(2) process;
* ``d = 0`` (act right after read-out, zero processing time): ``x_{n+1} = (a − α) x_n + ξ_n``,
  an AR(1) process.

Integrating the linear ODE exactly over one frame with constant ``v`` gives
``x_{n+1} = a x_n + v (a − 1)/ε̇ + ξ_n`` with

* ``a = exp(ε̇ t_s)``,
* ``α = κ (a − 1)/ε̇``  (exact; ``→ κ t_s`` as ``ε̇ → 0``, the approximation of ``PHYSICS.md``),
* ``q = ⟨ξ²⟩ = D (exp(2 ε̇ t_s) − 1)/ε̇``  (exact; ``→ 2 D t_s`` as ``ε̇ → 0``).

``ξ_n`` is independent of all earlier samples, so the recursion is exact at the frame times
(no Euler error); the measurement here is the instantaneous position (see
:func:`motion_blur_factor` for exposure averaging).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize_scalar

BOLTZMANN_J_PER_K = 1.380649e-23
"""Boltzmann constant (exact SI value), J/K."""

DEFAULT_TEMPERATURE_K = 293.15
"""Default temperature, 20 °C (the paper's lab temperature assumption)."""

DEFAULT_VISCOSITY_PA_S = 1.0e-3
"""Default viscosity of the buffer (water at ~20 °C), Pa·s."""

__all__ = [
    "BOLTZMANN_J_PER_K",
    "DEFAULT_TEMPERATURE_K",
    "DEFAULT_VISCOSITY_PA_S",
    "DiscreteTrapModel",
    "OptimalGain",
    "TrapOptimum",
    "ar1_stationary_variance",
    "ar2_is_stable",
    "ar2_optimal_alpha",
    "ar2_psd_um2_per_hz",
    "ar2_ringing_frequency_hz",
    "ar2_stationary_variance",
    "blur_corrected_variance",
    "continuous_delay_optimum",
    "continuous_delay_variance_um2",
    "discrete_trap_model",
    "exact_feedback_alpha",
    "exposure_lag_factor",
    "feedback_floor_sigma_um",
    "feedback_gain_limits_V_per_um",
    "max_confinable_diffusion_um2_per_s",
    "motion_blur_factor",
    "ou_step_noise_variance_um2",
    "rms_diffusion_step_um",
    "smallest_confinable_radius_nm",
    "stokes_einstein_diffusion_um2_per_s",
    "stokes_einstein_radius_nm",
    "thermal_energy_J",
    "trap_optimum_theory",
    "trap_sigma_x_theory",
]


def _out(value: npt.NDArray[Any]) -> Any:
    """Return a Python float for 0-d results, the array otherwise."""
    value = np.asarray(value)
    return float(value) if value.ndim == 0 else value


def _expm1_over(rate: npt.ArrayLike, time_s: npt.ArrayLike) -> Any:
    """``(exp(rate·t) − 1)/rate`` with the limit ``t`` at ``rate = 0`` (units of ``t``)."""
    rate = np.asarray(rate, dtype=float)
    time_s = np.asarray(time_s, dtype=float)
    rt = rate * time_s
    small = np.abs(rt) < 1e-8
    safe_rate = np.where(small, 1.0, rate)
    exact = np.expm1(rt) / safe_rate
    series = time_s * (1.0 + rt / 2.0 + rt * rt / 6.0)
    return np.where(small, series, exact)


# ---------------------------------------------------------------------------------------------
# Exact discretisation
# ---------------------------------------------------------------------------------------------


def ou_step_noise_variance_um2(
    diffusion_um2_per_s: npt.ArrayLike, strain_rate_per_s: npt.ArrayLike, frame_s: npt.ArrayLike
) -> Any:
    """Exact variance ``q`` (µm²) of the noise added per frame by ``dx = ε̇x dt + √(2D) dW``.

    ``q = 2D ∫₀^{t_s} e^{2ε̇u} du = D (e^{2ε̇ t_s} − 1)/ε̇``, tending to ``2 D t_s`` as
    ``ε̇ → 0``. Valid for either sign of ``ε̇`` (negative on the compressional axis).
    Broadcasting.
    """
    d = np.asarray(diffusion_um2_per_s, dtype=float)
    return _out(2.0 * d * _expm1_over(2.0 * np.asarray(strain_rate_per_s, float), frame_s))


def exact_feedback_alpha(
    kappa_per_s: npt.ArrayLike, strain_rate_per_s: npt.ArrayLike, frame_s: npt.ArrayLike
) -> Any:
    """Exact dimensionless feedback coefficient ``α = κ (e^{ε̇ t_s} − 1)/ε̇``.

    This is the displacement (per µm of measured offset) produced by a constant correction
    velocity ``−κ x`` held for one frame while the strain field amplifies it; ``→ κ t_s`` as
    ``ε̇ → 0``. ``kappa_per_s`` is ``gain_V_per_um × drift_um_per_s_per_V``. Broadcasting.
    """
    k = np.asarray(kappa_per_s, dtype=float)
    return _out(k * _expm1_over(np.asarray(strain_rate_per_s, float), frame_s))


@dataclass(frozen=True)
class DiscreteTrapModel:
    """Coefficients of ``x_{n+1} = a x_n − α x_{n−d} + ξ_n`` for one camera trap setting.

    Attributes:
        a: per-frame growth factor ``exp(ε̇ t_s)`` (dimensionless).
        alpha: feedback coefficient ``α`` (dimensionless).
        q_um2: per-frame noise variance ``⟨ξ²⟩`` (µm²).
        frame_s: frame interval ``t_s`` (s).
        delay_frames: delay ``d`` (0 or 1).
        exact: whether ``α`` and ``q`` use the exact forms (else ``κ t_s`` and ``2 D t_s``).
    """

    a: float
    alpha: float
    q_um2: float
    frame_s: float
    delay_frames: int
    exact: bool


def _check_delay(delay_frames: int) -> None:
    if delay_frames not in (0, 1):
        raise ValueError(f"delay_frames must be 0 or 1, got {delay_frames!r}")


def discrete_trap_model(
    gain_V_per_um: float,
    drift_um_per_s_per_V: float,
    strain_rate_per_s: float,
    diffusion_um2_per_s: float,
    frame_s: float,
    delay_frames: int = 1,
    exact: bool = True,
) -> DiscreteTrapModel:
    """Discrete-time coefficients of the camera trap (see module docstring).

    Args:
        gain_V_per_um: proportional gain ``G`` (V/µm) of ``V1 = Vs + G x, V2 = Vs − G x``.
        drift_um_per_s_per_V: drift velocity along −x per volt of ``(V1 − V2)/2`` (µm/s/V).
        strain_rate_per_s: elongational strain rate ``ε̇`` at the trap (1/s).
        diffusion_um2_per_s: diffusion coefficient ``D`` (µm²/s).
        frame_s: frame interval ``t_s`` (s), > 0.
        delay_frames: 1 (AR(2), the paper's latency) or 0 (AR(1)).
        exact: use the exact ``α`` and ``q``; ``False`` gives ``α = κ t_s`` and ``q = 2 D t_s``.
    """
    _check_delay(delay_frames)
    if not frame_s > 0:
        raise ValueError(f"frame_s must be > 0, got {frame_s!r}")
    if diffusion_um2_per_s < 0:
        raise ValueError("diffusion_um2_per_s must be >= 0")
    kappa = gain_V_per_um * drift_um_per_s_per_V
    a = math.exp(strain_rate_per_s * frame_s)
    if exact:
        alpha = float(exact_feedback_alpha(kappa, strain_rate_per_s, frame_s))
        q = float(ou_step_noise_variance_um2(diffusion_um2_per_s, strain_rate_per_s, frame_s))
    else:
        alpha = kappa * frame_s
        q = 2.0 * diffusion_um2_per_s * frame_s
    return DiscreteTrapModel(a, alpha, q, frame_s, delay_frames, exact)


# ---------------------------------------------------------------------------------------------
# AR(1) / AR(2) stationary statistics
# ---------------------------------------------------------------------------------------------


def ar2_is_stable(a: npt.ArrayLike, alpha: npt.ArrayLike) -> Any:
    """Whether ``x_{n+1} = a x_n − α x_{n−1} + ξ`` is stationary (both roots inside |z| = 1).

    With ``φ1 = a``, ``φ2 = −α`` the stationarity triangle is ``|φ2| < 1``, ``φ1 + φ2 < 1``,
    ``φ2 − φ1 < 1``, i.e. ``α < 1``, ``α > a − 1``, ``α > −1 − a`` and ``α > −1``. For the trap
    (``a = e^{ε̇t_s} > 0``) this reduces to ``a − 1 < α < 1``. Boundaries count as unstable.
    Broadcasting; returns ``bool`` or a boolean array.
    """
    a = np.asarray(a, dtype=float)
    alpha = np.asarray(alpha, dtype=float)
    phi1, phi2 = a, -alpha
    ok = (np.abs(phi2) < 1.0) & (phi1 + phi2 < 1.0) & (phi2 - phi1 < 1.0)
    return bool(ok) if ok.ndim == 0 else ok


def ar2_stationary_variance(a: npt.ArrayLike, alpha: npt.ArrayLike, q: npt.ArrayLike) -> Any:
    """Exact stationary variance of ``x_{n+1} = a x_n − α x_{n−1} + ξ_n``, ``⟨ξ²⟩ = q``.

    For ``x_n = φ1 x_{n−1} + φ2 x_{n−2} + ξ`` the Yule–Walker equations give
    ``Var = (1 − φ2) q / [(1 + φ2)((1 − φ2)² − φ1²)]``; with ``φ1 = a, φ2 = −α``:
    ``Var = (1 + α) q / [(1 − α)((1 + α)² − a²)]``. For ``a = 1`` and ``q = 2 D t_s`` this is
    ``2 D t_s (1 + α)/[α (1 − α)(2 + α)]``.

    Outside the stable region (:func:`ar2_is_stable`, boundaries included) the process has no
    stationary distribution and the function returns ``inf`` (it does not raise), so that it
    can be used directly in gain sweeps and minimisers. Units of ``q`` (e.g. µm²).
    Broadcasting. Raises ``ValueError`` for negative ``q``.
    """
    a = np.asarray(a, dtype=float)
    alpha = np.asarray(alpha, dtype=float)
    q = np.asarray(q, dtype=float)
    if np.any(q < 0):
        raise ValueError("q must be >= 0")
    stable = np.asarray(ar2_is_stable(a, alpha))
    with np.errstate(divide="ignore", invalid="ignore"):
        var = (1.0 + alpha) * q / ((1.0 - alpha) * ((1.0 + alpha) ** 2 - a**2))
    return _out(np.where(stable, var, np.inf))


def ar1_stationary_variance(phi: npt.ArrayLike, q: npt.ArrayLike) -> Any:
    """Stationary variance ``q/(1 − φ²)`` of ``x_{n+1} = φ x_n + ξ``; ``inf`` if ``|φ| ≥ 1``.

    For the trap without delay ``φ = a − α``. Units of ``q``. Broadcasting.
    """
    phi = np.asarray(phi, dtype=float)
    q = np.asarray(q, dtype=float)
    if np.any(q < 0):
        raise ValueError("q must be >= 0")
    stable = np.abs(phi) < 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        var = q / (1.0 - phi**2)
    return _out(np.where(stable, var, np.inf))


@dataclass(frozen=True)
class OptimalGain:
    """Optimum of the stationary variance over the feedback coefficient.

    Attributes:
        alpha: optimal ``α`` (dimensionless).
        variance_over_q: minimal variance in units of the per-frame noise ``q``.
    """

    alpha: float
    variance_over_q: float


def ar2_optimal_alpha(a: float) -> OptimalGain:
    """Minimise the AR(2) variance over ``α`` within the stable interval ``(a − 1, 1)``.

    Numerical (bounded Brent). For ``a = 1``: ``α* ≈ 0.4656`` and ``Var* ≈ 2.389 q``, i.e.
    ``≈ 4.778 D t_s`` with ``q = 2 D t_s``. Raises ``ValueError`` if no ``α`` is stable
    (``a ≥ 2``, i.e. ``ε̇ t_s ≥ ln 2``).
    """
    lo = max(a - 1.0, -1.0 - a, -1.0)
    hi = 1.0
    if not lo < hi:
        raise ValueError(f"no stable alpha exists for a = {a!r} (need a < 2)")
    width = hi - lo
    res = minimize_scalar(
        lambda al: ar2_stationary_variance(a, al, 1.0),
        bounds=(lo + 1e-12 * width, hi - 1e-12 * width),
        method="bounded",
        options={"xatol": 1e-10},
    )
    return OptimalGain(alpha=float(res.x), variance_over_q=float(res.fun))


def ar2_ringing_frequency_hz(a: npt.ArrayLike, alpha: npt.ArrayLike, frame_s: float) -> Any:
    """Ringing frequency (Hz) from the complex roots of ``z² − a z + α = 0``.

    The roots are ``√α e^{±iθ}`` with ``cos θ = a/(2√α)`` when ``α > a²/4``; the impulse
    response rings at ``f = θ/(2π t_s)`` (at most the Nyquist frequency). At the instability
    ``α → 1`` with ``a = 1``: ``θ = π/3``, ``f = 1/(6 t_s)``. Returns NaN where the roots are
    real (``α ≤ a²/4``, no oscillation). Broadcasting.
    """
    a = np.asarray(a, dtype=float)
    alpha = np.asarray(alpha, dtype=float)
    complex_roots = alpha > a * a / 4.0
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_theta = np.clip(a / (2.0 * np.sqrt(np.where(complex_roots, alpha, 1.0))), -1, 1)
    theta = np.arccos(cos_theta)
    return _out(np.where(complex_roots, theta / (2.0 * np.pi * frame_s), np.nan))


def ar2_psd_um2_per_hz(
    frequency_hz: npt.ArrayLike, a: float, alpha: float, q: float, frame_s: float
) -> Any:
    """One-sided PSD (units of ``q``/Hz) of the sampled AR(2) trap, ``0 ≤ f ≤ 1/(2 t_s)``.

    ``S(f) = 2 t_s q / |1 − a e^{−iθ} + α e^{−2iθ}|²`` with ``θ = 2π f t_s``; its integral
    over ``[0, 1/(2 t_s)]`` equals :func:`ar2_stationary_variance` (same normalisation as
    ``scipy.signal.welch(..., scaling="density")``). Broadcasting in ``frequency_hz``.
    """
    theta = 2.0 * np.pi * np.asarray(frequency_hz, dtype=float) * frame_s
    h = 1.0 - a * np.exp(-1j * theta) + alpha * np.exp(-2j * theta)
    return _out(2.0 * frame_s * q / np.abs(h) ** 2)


# ---------------------------------------------------------------------------------------------
# Trap-level helpers
# ---------------------------------------------------------------------------------------------


def trap_sigma_x_theory(
    gain_V_per_um: float,
    drift_um_per_s_per_V: float,
    strain_rate_per_s: float,
    diffusion_um2_per_s: float,
    frame_s: float,
    delay_frames: int = 1,
    exact: bool = True,
) -> float:
    """Stationary RMS position σ_x (µm) of the camera trap at the frame times.

    Uses :func:`discrete_trap_model`, then the AR(2) closed form (``delay_frames = 1``) or the
    AR(1) form ``q/(1 − (a − α)²)`` (``delay_frames = 0``). Returns ``inf`` when the setting is
    unstable (the object escapes). True (instantaneous) position, no exposure averaging.
    """
    m = discrete_trap_model(
        gain_V_per_um,
        drift_um_per_s_per_V,
        strain_rate_per_s,
        diffusion_um2_per_s,
        frame_s,
        delay_frames,
        exact,
    )
    if delay_frames == 1:
        var = ar2_stationary_variance(m.a, m.alpha, m.q_um2)
    else:
        var = ar1_stationary_variance(m.a - m.alpha, m.q_um2)
    return math.sqrt(var)


def _kappa_from_alpha(alpha: float, strain_rate_per_s: float, frame_s: float, exact: bool) -> float:
    factor = float(_expm1_over(np.asarray(strain_rate_per_s), np.asarray(frame_s)))
    return alpha / (factor if exact else frame_s)


def feedback_gain_limits_V_per_um(
    drift_um_per_s_per_V: float,
    strain_rate_per_s: float,
    frame_s: float,
    delay_frames: int = 1,
    exact: bool = True,
) -> tuple[float, float]:
    """Open interval ``(G_min, G_max)`` of gains (V/µm) for which the trap is stable.

    Delay 1: ``a − 1 < α < 1``; delay 0: ``a − 1 < α < a + 1``. With the exact
    ``α = κ(a − 1)/ε̇`` the lower limit is exactly ``κ = ε̇`` (feedback must beat the strain
    rate) and the delay-1 upper limit (the *instability gain*) is ``κ = ε̇/(e^{ε̇t_s} − 1)``
    (``→ 1/t_s`` for ``ε̇ → 0``). Raises ``ValueError`` if the interval is empty.
    """
    _check_delay(delay_frames)
    if drift_um_per_s_per_V <= 0:
        raise ValueError("drift_um_per_s_per_V must be > 0")
    a = math.exp(strain_rate_per_s * frame_s)
    lo_alpha = a - 1.0
    hi_alpha = 1.0 if delay_frames == 1 else a + 1.0
    if not lo_alpha < hi_alpha:
        raise ValueError(
            f"no stable gain: strain_rate·frame = {strain_rate_per_s * frame_s:.3g} >= ln 2"
        )
    lo = _kappa_from_alpha(lo_alpha, strain_rate_per_s, frame_s, exact) / drift_um_per_s_per_V
    hi = _kappa_from_alpha(hi_alpha, strain_rate_per_s, frame_s, exact) / drift_um_per_s_per_V
    return lo, hi


@dataclass(frozen=True)
class TrapOptimum:
    """Best proportional gain of the camera trap.

    Attributes:
        gain_V_per_um: optimal gain (V/µm).
        alpha: corresponding feedback coefficient (dimensionless).
        sigma_x_um: minimal RMS position (µm).
    """

    gain_V_per_um: float
    alpha: float
    sigma_x_um: float


def trap_optimum_theory(
    drift_um_per_s_per_V: float,
    strain_rate_per_s: float,
    diffusion_um2_per_s: float,
    frame_s: float,
    delay_frames: int = 1,
    exact: bool = True,
) -> TrapOptimum:
    """Gain minimising σ_x: numerical for delay 1, ``α = a`` (σ² = q) for delay 0."""
    _check_delay(delay_frames)
    if drift_um_per_s_per_V <= 0:
        raise ValueError("drift_um_per_s_per_V must be > 0")
    m = discrete_trap_model(
        0.0, 1.0, strain_rate_per_s, diffusion_um2_per_s, frame_s, delay_frames, exact
    )
    if delay_frames == 1:
        opt = ar2_optimal_alpha(m.a)
        alpha, var = opt.alpha, opt.variance_over_q * m.q_um2
    else:
        alpha, var = m.a, m.q_um2
    gain = _kappa_from_alpha(alpha, strain_rate_per_s, frame_s, exact) / drift_um_per_s_per_V
    return TrapOptimum(gain_V_per_um=gain, alpha=alpha, sigma_x_um=math.sqrt(var))


# ---------------------------------------------------------------------------------------------
# Continuous pure delay (Küchler & Mensch 1992)
# ---------------------------------------------------------------------------------------------


def continuous_delay_variance_um2(
    kappa_per_s: npt.ArrayLike, delay_s: npt.ArrayLike, diffusion_um2_per_s: npt.ArrayLike
) -> Any:
    """Variance of ``dx = −κ x(t − τ) dt + √(2D) dW`` (no strain): ``D(1 + sin κτ)/(κ cos κτ)``.

    Stationary for ``0 < κτ < π/2``; returns ``inf`` otherwise. ``κτ → 0`` gives the OU value
    ``D/κ``. Minimum ``≈ 3.064 D τ`` at ``κτ ≈ 0.739`` (:func:`continuous_delay_optimum`).
    Units µm². Broadcasting.
    """
    k = np.asarray(kappa_per_s, dtype=float)
    tau = np.asarray(delay_s, dtype=float)
    d = np.asarray(diffusion_um2_per_s, dtype=float)
    u = k * tau
    ok = (k > 0) & (u < np.pi / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        var = d * (1.0 + np.sin(u)) / (np.where(ok, k, 1.0) * np.cos(u))
    return _out(np.where(ok, var, np.inf))


def continuous_delay_optimum() -> tuple[float, float]:
    """``(κτ*, Var*/(Dτ))`` minimising :func:`continuous_delay_variance_um2`: ≈ (0.739, 3.064)."""
    res = minimize_scalar(
        lambda u: (1.0 + math.sin(u)) / (u * math.cos(u)),
        bounds=(1e-9, math.pi / 2 - 1e-9),
        method="bounded",
        options={"xatol": 1e-10},
    )
    return float(res.x), float(res.fun)


# ---------------------------------------------------------------------------------------------
# Confinement estimate of the paper
# ---------------------------------------------------------------------------------------------


def thermal_energy_J(temperature_K: float = DEFAULT_TEMPERATURE_K) -> float:
    """``k_B T`` in J (4.047e-21 J at 293.15 K)."""
    if not temperature_K > 0:
        raise ValueError("temperature_K must be > 0")
    return BOLTZMANN_J_PER_K * temperature_K


def stokes_einstein_diffusion_um2_per_s(
    radius_nm: npt.ArrayLike,
    temperature_K: float = DEFAULT_TEMPERATURE_K,
    viscosity_Pa_s: float = DEFAULT_VISCOSITY_PA_S,
) -> Any:
    """Stokes–Einstein ``D = k_B T/(6π η r)`` in µm²/s for a sphere of radius ``r`` (nm)."""
    r_m = np.asarray(radius_nm, dtype=float) * 1e-9
    d_m2 = thermal_energy_J(temperature_K) / (6.0 * np.pi * viscosity_Pa_s * r_m)
    return _out(d_m2 * 1e12)


def stokes_einstein_radius_nm(
    diffusion_um2_per_s: npt.ArrayLike,
    temperature_K: float = DEFAULT_TEMPERATURE_K,
    viscosity_Pa_s: float = DEFAULT_VISCOSITY_PA_S,
) -> Any:
    """Hydrodynamic radius ``r = k_B T/(6π η D)`` in nm for ``D`` in µm²/s."""
    d_m2 = np.asarray(diffusion_um2_per_s, dtype=float) * 1e-12
    r_m = thermal_energy_J(temperature_K) / (6.0 * np.pi * viscosity_Pa_s * d_m2)
    return _out(r_m * 1e9)


def rms_diffusion_step_um(diffusion_um2_per_s: npt.ArrayLike, time_s: npt.ArrayLike) -> Any:
    """1-D RMS diffusive displacement ``√(2 D τ)`` (µm) during ``time_s``. Broadcasting."""
    return _out(np.sqrt(2.0 * np.asarray(diffusion_um2_per_s, float) * np.asarray(time_s, float)))


def feedback_floor_sigma_um(diffusion_um2_per_s: npt.ArrayLike, frame_s: npt.ArrayLike) -> Any:
    """The floor ``√(2 D t_s)`` (µm): σ_x of the best zero-delay trap (one frame of diffusion).

    No controller acting once per frame can do better; with strain the exact floor is
    ``√q`` (:func:`ou_step_noise_variance_um2`), reached at ``α = a`` with ``delay_frames=0``.
    """
    return rms_diffusion_step_um(diffusion_um2_per_s, frame_s)


def max_confinable_diffusion_um2_per_s(radius_um: npt.ArrayLike, latency_s: npt.ArrayLike) -> Any:
    """Largest ``D`` (µm²/s) held within ``radius_um`` at ``latency_s``.

    Criterion (the paper's): the 1-D RMS step per feedback cycle equals the radius,
    ``√(2 D τ) = R``, hence ``D = R²/(2τ)``. Broadcasting.
    """
    r = np.asarray(radius_um, dtype=float)
    return _out(r * r / (2.0 * np.asarray(latency_s, dtype=float)))


def smallest_confinable_radius_nm(
    radius_um: npt.ArrayLike,
    latency_s: npt.ArrayLike,
    temperature_K: float = DEFAULT_TEMPERATURE_K,
    viscosity_Pa_s: float = DEFAULT_VISCOSITY_PA_S,
) -> Any:
    """Smallest Stokes–Einstein radius (nm) confinable within ``radius_um`` at ``latency_s``.

    ``r = k_B T/(6π η D_max)`` with ``D_max`` from :func:`max_confinable_diffusion_um2_per_s`.
    For the paper's τ = 10 ms, R = 0.5 µm, 293.15 K, 1.0 mPa·s: ``D_max = 12.5 µm²/s`` and
    ``r = 17.2 nm``, which the paper quotes as "r ≈ 20 nm".
    """
    d = max_confinable_diffusion_um2_per_s(radius_um, latency_s)
    return stokes_einstein_radius_nm(d, temperature_K, viscosity_Pa_s)


# ---------------------------------------------------------------------------------------------
# Exposure averaging (motion blur; Wong & Halvorsen 2006)
# ---------------------------------------------------------------------------------------------


def motion_blur_factor(exposure_s: npt.ArrayLike, relaxation_time_s: npt.ArrayLike) -> Any:
    """Ratio measured/true variance of an OU process averaged over the exposure ``t_e``.

    ``S(β) = 2/β − 2(1 − e^{−β})/β²`` with ``β = t_e/τ_r`` (Wong & Halvorsen 2006);
    ``S → 1 − β/3`` for short exposures and ``→ 2/β`` for long ones. ``S = 1`` for ``t_e = 0``.
    A series is used for ``β < 0.1`` to avoid cancellation. Broadcasting.
    """
    te = np.asarray(exposure_s, dtype=float)
    tr = np.asarray(relaxation_time_s, dtype=float)
    if np.any(te < 0) or np.any(tr <= 0):
        raise ValueError("need exposure_s >= 0 and relaxation_time_s > 0")
    beta = te / tr
    small = beta < 0.1
    b = np.where(small, 1.0, beta)
    exact = 2.0 / b - 2.0 * (-np.expm1(-b)) / (b * b)
    # S(β) = 2 Σ_j (−β)^j/(j + 2)!, truncated at j = 9 (error < 1e-17 for β < 0.1)
    series = sum(2.0 * (-beta) ** j / math.factorial(j + 2) for j in range(10))
    return _out(np.where(small, series, exact))


def exposure_lag_factor(beta: npt.ArrayLike) -> Any:
    """``B(β) = (sinh(β/2)/(β/2))²``: lag-k ≥ 1 autocovariance of an exposure-averaged OU
    process relative to the instantaneous one, ``C_X(k t_s) = B(λ t_e) σ² e^{−λ k t_s}`` for
    ``t_e ≤ t_s`` (two exposure windows do not overlap). ``B → 1 + β²/12`` for short
    exposures. Broadcasting; ``β ≥ 0``."""
    b = np.asarray(beta, dtype=float)
    if np.any(b < 0):
        raise ValueError("need beta >= 0")
    h = 0.5 * b
    small = h < 1e-3
    hs = np.where(small, 1.0, h)
    ratio = np.where(small, 1.0 + h * h / 6.0 + h**4 / 120.0, np.sinh(hs) / hs)
    return _out(ratio**2)


def blur_corrected_variance(
    measured_variance: npt.ArrayLike, exposure_s: npt.ArrayLike, relaxation_time_s: npt.ArrayLike
) -> Any:
    """Invert the blur: true variance = measured / :func:`motion_blur_factor`. Broadcasting."""
    s = motion_blur_factor(exposure_s, relaxation_time_s)
    return _out(np.asarray(measured_variance, dtype=float) / s)
