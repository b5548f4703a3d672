"""Statistics of a trapped object's trajectory: RMS, Gaussian width, stiffness, escapes.

Positions in µm, times in s, stiffness in nN/m (``DESIGN.md``). Trajectories may contain NaN
for frames where the object was not localised; those frames are skipped (the lag structure of
the time series is kept for autocorrelations). All functions are pure.

Stiffness follows the paper: ``k = k_B T/σ²`` (equipartition) from the width ``σ`` of the
displacement distribution; σ = 1 µm at 293.15 K gives 4.047 nN/m — the paper's "k ≈ 4 nN/m".

Exposure averaging (motion blur) shrinks the measured variance (Wong & Halvorsen 2006, see
:func:`ekstretch.analysis.theory.motion_blur_factor`), so ``k`` from blurred data is an
overestimate. The blur correction divides the measured variance by ``S(t_e/τ_r)``, where the
relaxation time ``τ_r`` is either given or estimated from the autocorrelation at lags ≥ 1
frame (:func:`relaxation_time_from_autocorrelation_s`). The correction is exact for an OU
process (the passive compressional axis; a weakly delayed trap); for a trap with one frame of
delay the autocorrelation is not a single exponential and the correction is approximate. With
full-frame exposure (ε̇ = 1/s, t_s = 37 ms) the measured variance is 0.95, 0.90, 0.87 of the
true one at α = 0.2, 0.35, 0.47 and the corrected one 1.02, 1.07, 1.11 (see
``tests/analysis/test_analysis_trap_stats.py``): near the optimum gain, report both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.optimize import curve_fit

from ekstretch.analysis.fitting import FitResult, checked, failed
from ekstretch.analysis.theory import DEFAULT_TEMPERATURE_K, motion_blur_factor, thermal_energy_J

__all__ = [
    "GaussianFit",
    "TrapStatistics",
    "autocovariance",
    "diffusion_from_increments",
    "first_escape_index",
    "first_escape_time_s",
    "fit_displacement_histogram",
    "positional_rms_um",
    "relaxation_time_from_autocorrelation_s",
    "relaxation_time_from_corner_frequency_s",
    "stiffness_nN_per_m",
    "trap_statistics",
]

About = Literal["mean", "zero"]


def _as_1d(x: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    return arr


def positional_rms_um(x_um: npt.ArrayLike, about: About = "mean") -> float:
    """RMS displacement (µm) about the sample mean (``"mean"``, ddof 0) or the origin
    (``"zero"``, the calibrated trap centre). NaN samples are ignored; NaN if none remain."""
    x = _as_1d(x_um, "x_um")
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan
    if about == "mean":
        centre = float(np.mean(x))
    elif about == "zero":
        centre = 0.0
    else:
        raise ValueError(f"about must be 'mean' or 'zero', got {about!r}")
    return float(np.sqrt(np.mean((x - centre) ** 2)))


def stiffness_nN_per_m(
    sigma_um: npt.ArrayLike, temperature_K: float = DEFAULT_TEMPERATURE_K
) -> float | npt.NDArray[np.float64]:
    """Equipartition stiffness ``k = k_B T/σ²`` in nN/m for σ in µm (broadcasting)."""
    sigma_m = np.asarray(sigma_um, dtype=float) * 1e-6
    with np.errstate(divide="ignore"):
        k = thermal_energy_J(temperature_K) / sigma_m**2 * 1e9
    return float(k) if k.ndim == 0 else k


@dataclass(frozen=True, eq=False)
class GaussianFit:
    """Gaussian ``amplitude·exp(−(x − centre)²/(2σ²))`` fitted to a displacement histogram.

    Attributes:
        centre_um, sigma_um: fitted centre and width (µm, σ > 0).
        amplitude: peak height (counts per bin).
        centre_err_um, sigma_err_um, amplitude_err: 1-σ fit uncertainties (Poisson weights).
        bin_centres_um, counts: the histogram that was fitted.
    """

    centre_um: float
    sigma_um: float
    amplitude: float
    centre_err_um: float
    sigma_err_um: float
    amplitude_err: float
    bin_centres_um: npt.NDArray[np.float64]
    counts: npt.NDArray[np.float64]


def _gaussian(x: npt.NDArray[np.float64], amp: float, c: float, s: float) -> npt.NDArray:
    return amp * np.exp(-0.5 * ((x - c) / s) ** 2)


def fit_displacement_histogram(
    x_um: npt.ArrayLike,
    bins: int | str = "auto",
    range_um: tuple[float, float] | None = None,
) -> GaussianFit:
    """Histogram the displacements and fit a Gaussian with ``scipy.optimize.curve_fit``.

    Counts are weighted by their Poisson error ``√max(n, 1)`` (``absolute_sigma=True``), so
    the uncertainties are statistical. Starting values: sample mean, sample std, max count.
    NaN samples are ignored. Raises ``ValueError`` with fewer than 3 finite samples or fewer
    than 4 bins, ``RuntimeError`` if the fit does not converge.
    """
    x = _as_1d(x_um, "x_um")
    x = x[np.isfinite(x)]
    if x.size < 3:
        raise ValueError("need at least 3 finite samples")
    counts, edges = np.histogram(x, bins=bins, range=range_um)
    if counts.size < 4:
        raise ValueError("need at least 4 histogram bins for a 3-parameter fit")
    centres = 0.5 * (edges[:-1] + edges[1:])
    counts_f = counts.astype(float)
    p0 = (counts_f.max(), float(np.mean(x)), max(float(np.std(x)), float(np.diff(edges)[0])))
    popt, pcov = curve_fit(
        _gaussian,
        centres,
        counts_f,
        p0=p0,
        sigma=np.sqrt(np.maximum(counts_f, 1.0)),
        absolute_sigma=True,
        maxfev=10_000,
    )
    err = np.sqrt(np.diag(pcov))
    return GaussianFit(
        centre_um=float(popt[1]),
        sigma_um=float(abs(popt[2])),
        amplitude=float(popt[0]),
        centre_err_um=float(err[1]),
        sigma_err_um=float(err[2]),
        amplitude_err=float(err[0]),
        bin_centres_um=centres,
        counts=counts_f,
    )


def autocovariance(x: npt.ArrayLike, max_lag: int) -> npt.NDArray[np.float64]:
    """NaN-aware autocovariance ``C(k)``, ``k = 0..max_lag``, about the mean of finite samples.

    ``C(k)`` averages ``δx_i δx_{i+k}`` over the pairs where both samples are finite (units of
    ``x²``); lags with no valid pair are NaN.
    """
    arr = _as_1d(x, "x")
    if max_lag < 0:
        raise ValueError("max_lag must be >= 0")
    ok = np.isfinite(arr)
    if not ok.any():
        return np.full(max_lag + 1, np.nan)
    dx = np.where(ok, arr - np.mean(arr[ok]), 0.0)
    m = ok.astype(float)
    out = np.full(max_lag + 1, np.nan)
    n = arr.size
    for k in range(min(max_lag, n - 1) + 1):
        pairs = np.dot(m[: n - k], m[k:])
        if pairs > 0:
            out[k] = np.dot(dx[: n - k], dx[k:]) / pairs
    return out


def relaxation_time_from_autocorrelation_s(
    x_um: npt.ArrayLike, frame_s: float, max_lag: int = 20, min_ratio: float = 0.25
) -> float:
    """Relaxation time ``τ_r`` (s) from the exponential decay of the autocovariance.

    Fits ``ln C(k)`` linearly in ``k`` over lags ``1..K`` (slope ``−t_s/τ_r``), where ``K`` is
    the last consecutive lag with ``C(k) ≥ min_ratio·C(1)`` (at most ``max_lag``, at least 2).
    Lag 0 is excluded on purpose: for an OU process averaged over an exposure ``t_e ≤ t_s``,
    ``C(k t_s) ∝ e^{−k t_s/τ_r}`` for every ``k ≥ 1`` with a blur-dependent prefactor, and white
    localisation noise only adds to ``C(0)``; so the estimate is insensitive to both.
    Returns NaN when ``C(1)`` or ``C(2)`` is not positive (decorrelated within about a frame,
    ``τ_r`` unresolvable).
    """
    if not frame_s > 0:
        raise ValueError("frame_s must be > 0")
    c = autocovariance(x_um, max(max_lag, 2))
    if not (np.isfinite(c[1]) and np.isfinite(c[2]) and c[1] > 0 and c[2] > 0):
        return math.nan
    last = 2
    for k in range(3, max_lag + 1):
        if not (np.isfinite(c[k]) and c[k] >= min_ratio * c[1]):
            break
        last = k
    lags = np.arange(1, last + 1, dtype=float)
    slope = np.polyfit(lags, np.log(c[1 : last + 1]), 1)[0]
    return float(-frame_s / slope) if slope < 0 else math.inf


def relaxation_time_from_corner_frequency_s(corner_frequency_hz: float) -> float:
    """``τ_r = 1/(2π f_c)`` (s) for a Lorentzian corner frequency ``f_c`` (Hz)."""
    if not corner_frequency_hz > 0:
        raise ValueError("corner_frequency_hz must be > 0")
    return 1.0 / (2.0 * math.pi * corner_frequency_hz)


def first_escape_index(
    x_um: npt.ArrayLike, radius_um: float, y_um: npt.ArrayLike | None = None
) -> int | None:
    """Index of the first sample with ``|x| > radius`` (or ``√(x² + y²) > radius`` when
    ``y_um`` is given), measured from the trap centre at the origin; None if it never leaves.
    NaN samples never count as an escape."""
    x = _as_1d(x_um, "x_um")
    r = np.abs(x) if y_um is None else np.hypot(x, _as_1d(y_um, "y_um"))
    out = np.flatnonzero(r > radius_um)
    return int(out[0]) if out.size else None


def first_escape_time_s(
    t_s: npt.ArrayLike, x_um: npt.ArrayLike, radius_um: float, y_um: npt.ArrayLike | None = None
) -> float:
    """Time (s) of :func:`first_escape_index`; NaN if the object stays within the radius."""
    t = _as_1d(t_s, "t_s")
    if t.shape != _as_1d(x_um, "x_um").shape:
        raise ValueError("t_s and x_um must have the same shape")
    i = first_escape_index(x_um, radius_um, y_um)
    return math.nan if i is None else float(t[i])


@dataclass(frozen=True)
class TrapStatistics:
    """Summary of a trapped trajectory (x elongational, y compressional).

    Attributes:
        n_samples: frames where both x and y are finite.
        mean_x_um, mean_y_um: mean position (µm).
        sigma_x_um, sigma_y_um: RMS displacement about the mean or the origin (``about``).
        stiffness_x_nN_per_m, stiffness_y_nN_per_m: ``k_B T/σ²`` from the measured σ.
        relaxation_time_x_s, relaxation_time_y_s: τ_r used for the blur correction (given or
            estimated; NaN if unresolvable).
        blur_factor_x, blur_factor_y: ``S(t_e/τ_r)`` = measured/true variance (1 if t_e = 0).
        sigma_x_blur_corrected_um, sigma_y_blur_corrected_um: ``σ/√S`` (µm).
        stiffness_x_blur_corrected_nN_per_m, stiffness_y_blur_corrected_nN_per_m: ``k·S``.
        frame_s, exposure_s, temperature_K, about: the inputs used.
    """

    n_samples: int
    mean_x_um: float
    mean_y_um: float
    sigma_x_um: float
    sigma_y_um: float
    stiffness_x_nN_per_m: float
    stiffness_y_nN_per_m: float
    relaxation_time_x_s: float
    relaxation_time_y_s: float
    blur_factor_x: float
    blur_factor_y: float
    sigma_x_blur_corrected_um: float
    sigma_y_blur_corrected_um: float
    stiffness_x_blur_corrected_nN_per_m: float
    stiffness_y_blur_corrected_nN_per_m: float
    frame_s: float
    exposure_s: float
    temperature_K: float
    about: str


def _blur_factor(exposure_s: float, relaxation_time_s: float) -> float:
    if exposure_s == 0:
        return 1.0
    if not (np.isfinite(relaxation_time_s) and relaxation_time_s > 0):
        return math.nan if np.isnan(relaxation_time_s) else 1.0
    return float(motion_blur_factor(exposure_s, relaxation_time_s))


def trap_statistics(
    x_um: npt.ArrayLike,
    y_um: npt.ArrayLike,
    frame_s: float,
    *,
    exposure_s: float,
    temperature_K: float = DEFAULT_TEMPERATURE_K,
    about: About = "mean",
    relaxation_time_x_s: float | None = None,
    relaxation_time_y_s: float | None = None,
) -> TrapStatistics:
    """Positional RMS, stiffness and blur-corrected stiffness of a trapped trajectory.

    Args:
        x_um, y_um: positions per frame (µm), same length; NaN = not localised.
        frame_s: frame interval (s).
        exposure_s: camera exposure per frame (s), ``0 ≤ t_e ≤ t_s``; 0 disables the blur
            correction (instantaneous positions). Required so the choice is explicit.
        temperature_K: for ``k_B T``.
        about: RMS about the sample mean or about the origin (the trap centre).
        relaxation_time_x_s, relaxation_time_y_s: τ_r per axis (e.g. from
            :func:`relaxation_time_from_corner_frequency_s`); None = estimate with
            :func:`relaxation_time_from_autocorrelation_s`. An infinite τ_r means no blur.
    """
    x = _as_1d(x_um, "x_um")
    y = _as_1d(y_um, "y_um")
    if x.shape != y.shape:
        raise ValueError("x_um and y_um must have the same length")
    if not frame_s > 0:
        raise ValueError("frame_s must be > 0")
    if not 0 <= exposure_s <= frame_s:
        raise ValueError("need 0 <= exposure_s <= frame_s")
    ok = np.isfinite(x) & np.isfinite(y)
    xm = np.where(ok, x, np.nan)
    ym = np.where(ok, y, np.nan)
    sx = positional_rms_um(xm, about)
    sy = positional_rms_um(ym, about)
    if relaxation_time_x_s is None:
        relaxation_time_x_s = relaxation_time_from_autocorrelation_s(xm, frame_s)
    if relaxation_time_y_s is None:
        relaxation_time_y_s = relaxation_time_from_autocorrelation_s(ym, frame_s)
    bx = _blur_factor(exposure_s, relaxation_time_x_s)
    by = _blur_factor(exposure_s, relaxation_time_y_s)
    kx = stiffness_nN_per_m(sx, temperature_K)
    ky = stiffness_nN_per_m(sy, temperature_K)
    return TrapStatistics(
        n_samples=int(ok.sum()),
        mean_x_um=float(np.nanmean(xm)) if ok.any() else math.nan,
        mean_y_um=float(np.nanmean(ym)) if ok.any() else math.nan,
        sigma_x_um=sx,
        sigma_y_um=sy,
        stiffness_x_nN_per_m=float(kx),
        stiffness_y_nN_per_m=float(ky),
        relaxation_time_x_s=float(relaxation_time_x_s),
        relaxation_time_y_s=float(relaxation_time_y_s),
        blur_factor_x=bx,
        blur_factor_y=by,
        sigma_x_blur_corrected_um=sx / math.sqrt(bx),
        sigma_y_blur_corrected_um=sy / math.sqrt(by),
        stiffness_x_blur_corrected_nN_per_m=float(kx) * bx,
        stiffness_y_blur_corrected_nN_per_m=float(ky) * by,
        frame_s=float(frame_s),
        exposure_s=float(exposure_s),
        temperature_K=float(temperature_K),
        about=about,
    )


# ---------------------------------------------------------------------------------------------
# Diffusion coefficient of a controlled trajectory
# ---------------------------------------------------------------------------------------------

DIFFUSION_STDERR_METHOD = (
    "standard error of the mean of the per-increment terms, from their autocovariance up to "
    "lag 3 (neighbouring increments share an exposure)"
)
_REGULAR_STEP_TOLERANCE = 0.05  # relative deviation of Δt from the frame time still "regular"
_MIN_INCREMENTS = 20


def _expm1_over(z: float, y: npt.NDArray[np.float64] | float) -> npt.NDArray[np.float64]:
    """``(e^{z y} − 1)/z`` (→ ``y`` for ``z = 0``), stable for small ``z y``."""
    y = np.asarray(y, dtype=float)
    return y.copy() if z == 0 else np.expm1(z * y) / z


def _gauss_pieces(edges: list[float], n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights over consecutive intervals of ``edges``."""
    u, w = np.polynomial.legendre.leggauss(n)
    nodes, weights = [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b > a:
            nodes.append(0.5 * (b - a) * u + 0.5 * (a + b))
            weights.append(0.5 * (b - a) * w)
    if not nodes:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(nodes), np.concatenate(weights)


def _increment_noise_factors(rate: float, frame_s: float, exposure_s: float) -> tuple[float, float]:
    """``(v₀, v₁)`` with ``Var ξ_n = D v₀`` and ``Cov(ξ_n, ξ_{n+1}) = D v₁`` for the residual
    ``ξ_n = X_{n+1} − a X_n − (deterministic part)`` of exposure-averaged positions.

    ``ξ_n = √(2D) ∫ h(t_{n+1} − r) dW(r)`` with ``h(τ) = (1/t_e) ∫ e^{ε̇(τ − s)} ds`` over
    ``s ∈ [max(0, τ − t_s), min(t_e, τ)]``; ``v₀ = 2∫h²``, ``v₁ = 2∫h(τ)h(τ + t_s)dτ``.
    For ε̇ = 0: ``v₀ = 2(t_s − t_e/3)``, ``v₁ = t_e/3``.
    """
    ts, te = frame_s, exposure_s
    if te == 0:
        return 2.0 * float(_expm1_over(2.0 * rate, ts)), 0.0

    def h(tau: np.ndarray) -> np.ndarray:
        lo = np.maximum(0.0, tau - ts)
        hi = np.minimum(te, tau)
        return np.exp(rate * (tau - hi)) * _expm1_over(rate, np.maximum(hi - lo, 0.0)) / te

    nodes, weights = _gauss_pieces([0.0, te, ts, ts + te])
    v0 = 2.0 * float(np.sum(weights * h(nodes) ** 2))
    nodes, weights = _gauss_pieces([0.0, te])
    v1 = 2.0 * float(np.sum(weights * h(nodes) * h(nodes + ts)))
    return v0, v1


def _velocity_weights(
    rate: float, frame_s: float, exposure_s: float, delay_s: float
) -> dict[int, float]:
    """Weights ``W_j`` of the velocities ``u_{n+j}`` in ``X_{n+1} − a X_n``.

    The velocity computed from frame ``k`` acts during ``[t_k + δ, t_{k+1} + δ)``. With
    ``X_n`` the mean of ``x`` over ``[t_n − t_e, t_n]``, ``X_{n+1} − a X_n = Σ_j W_j u_{n+j} +
    ξ_n`` with ``W_j = (1/t_e) ∫₀^{t_e} ds ∫ e^{ε̇(t_s − s − r)} dr`` over
    ``r ∈ [−s, t_s − s) ∩ [j t_s + δ, (j + 1) t_s + δ)`` (times relative to ``t_n``).
    ``Σ_j W_j = (a − 1)/ε̇``.
    """
    ts, te = frame_s, exposure_s
    j_min = math.floor((-te - delay_s) / ts) - 1
    j_max = math.ceil((ts - delay_s) / ts) + 1
    out: dict[int, float] = {}
    for j in range(j_min, j_max + 1):
        b0, b1 = j * ts + delay_s, (j + 1) * ts + delay_s
        if te == 0:
            p, q = max(0.0, b0), min(ts, b1)
            w = float(np.exp(rate * (ts - q)) * _expm1_over(rate, q - p)) if q > p else 0.0
        else:
            kinks = sorted({0.0, te, *(min(max(v, 0.0), te) for v in (-b0, -b1, ts - b0,
                                                                        ts - b1))})
            s, ws = _gauss_pieces(kinks)
            p_arr = np.maximum(-s, b0)
            q_arr = np.minimum(ts - s, b1)
            inner = np.where(q_arr > p_arr, np.exp(rate * (ts - s - q_arr)) *
                             _expm1_over(rate, np.maximum(q_arr - p_arr, 0.0)), 0.0)
            w = float(np.sum(ws * inner)) / te
        if w != 0.0:
            out[j] = w
    return out


def _mean_and_stderr(values: np.ndarray, index: np.ndarray, max_lag: int = 3) -> tuple[float,
                                                                                       float]:
    """Mean of ``values`` (at integer positions ``index``) and its standard error from the
    autocovariance at lags 0..max_lag (pairs present in ``index`` only)."""
    n = values.size
    m = float(np.mean(values))
    d = values - m
    pos = {int(i): k for k, i in enumerate(index)}
    var_sum = float(d @ d) / n
    for lag in range(1, max_lag + 1):
        pairs = [(k, pos[int(i) + lag]) for k, i in enumerate(index) if int(i) + lag in pos]
        if pairs:
            a, b = np.array(pairs).T
            var_sum += 2.0 * float(d[a] @ d[b]) / n
    return m, math.sqrt(max(var_sum, 0.0) / n)


def diffusion_from_increments(
    t_s: npt.ArrayLike,
    x_um: npt.ArrayLike,
    v_diff_V: npt.ArrayLike,
    strain_rate_per_s: float,
    drift_um_per_s_per_V: float,
    frame_s: float,
    exposure_s: float,
    delay_frames: float,
    localization_noise: bool = False,
) -> FitResult:
    """Diffusion coefficient (µm²/s) of a trajectory under known applied motion.

    Model (``control/predictive.py``, ``DESIGN.md``): ``dx = (ε̇ x + u) dt + √(2D) dW`` with
    ``u = −c·(V1 − V2)/2`` (``c`` = ``drift_um_per_s_per_V``, ``v_diff_V`` = the recorded
    ``(V1 − V2)/2`` per frame), the voltages recorded with frame ``k`` acting during
    ``[t_k + δ, t_{k+1} + δ)``, ``δ = delay_frames × frame_s`` (0: from the end of the
    exposure; 1: the paper's one-frame latency; fractional values allowed, e.g. readout +
    processing), and ``X_n`` the mean of ``x`` over the exposure ``[t_n − t_e, t_n]``.

    Exactly, ``X_{n+1} − e^{ε̇ t_s} X_n = Σ_j W_j u_{n+j} + ξ_n`` (strain flow and the
    commanded drift integrated over the exposure windows; :func:`_velocity_weights`), with
    ``Var ξ_n = D v₀`` and ``Cov(ξ_n, ξ_{n+1}) = D v₁`` (:func:`_increment_noise_factors`;
    for ε̇ = 0 the classic ``2D(t_s − t_e/3)`` and ``D t_e/3``). Estimators:

    * ``localization_noise=False``: ``D = ⟨r²⟩/v₀`` over the residuals ``r_n``;
    * ``True``: white localisation noise of variance σ² adds ``σ²(1 + a²)`` to ``⟨r_n²⟩`` and
      ``−aσ²`` to ``⟨r_n r_{n+1}⟩``; both equations are solved for ``D`` and σ²
      (``localization_variance_um2``) — unbiased with noise, about 1.5× the error without.

    Only increments whose frames are consecutive with ``|Δt − t_s| ≤ 5 %`` of ``t_s`` and with
    finite positions and voltages for every velocity that acts in them are used. ε̇ is taken
    constant (no clamping of the voltages). Uncertainty: :data:`DIFFUSION_STDERR_METHOD`.
    Failed (with the reason) for fewer than 20 usable increments, a non-positive ``D`` or an
    error not smaller than ``D``.
    """
    t = _as_1d(t_s, "t_s")
    x = _as_1d(x_um, "x_um")
    v = _as_1d(v_diff_V, "v_diff_V")
    method = DIFFUSION_STDERR_METHOD
    if not (t.shape == x.shape == v.shape):
        raise ValueError("t_s, x_um and v_diff_V must have the same length")
    for name, val in (("strain_rate_per_s", strain_rate_per_s),
                      ("drift_um_per_s_per_V", drift_um_per_s_per_V)):
        if not math.isfinite(val):
            raise ValueError(f"{name} must be finite, got {val}")
    if not (math.isfinite(frame_s) and frame_s > 0):
        raise ValueError("frame_s must be finite and > 0")
    if not (math.isfinite(exposure_s) and 0 <= exposure_s <= frame_s * (1 + 1e-9)):
        raise ValueError("need 0 <= exposure_s <= frame_s")
    if not (math.isfinite(delay_frames) and delay_frames >= 0):
        raise ValueError("delay_frames must be finite and >= 0")
    te = min(float(exposure_s), frame_s)
    rate = float(strain_rate_per_s)
    a = math.exp(rate * frame_s)
    weights = _velocity_weights(rate, frame_s, te, delay_frames * frame_s)
    v0, v1 = _increment_noise_factors(rate, frame_s, te)
    n = x.size
    if n < 2:
        return failed("fewer than 2 samples", method)
    # rows i, i+1 are neighbouring frames when Δt ≈ t_s; a run id changes at every gap
    regular = np.abs(np.diff(t) - frame_s) <= _REGULAR_STEP_TOLERANCE * frame_s
    run = np.concatenate([[0], np.cumsum(~regular)])
    u = -float(drift_um_per_s_per_V) * v
    det = np.zeros(n - 1)
    usable = np.isfinite(x[:-1]) & np.isfinite(x[1:]) & regular
    idx = np.arange(n - 1)
    for j, w in weights.items():
        k = idx + j
        inside = (k >= 0) & (k < n)
        kk = np.clip(k, 0, n - 1)
        same = inside & (run[kk] == run[idx]) & np.isfinite(u[kk])
        usable &= same
        det += np.where(same, w * np.where(np.isfinite(u[kk]), u[kk], 0.0), 0.0)
    with np.errstate(invalid="ignore"):
        r = x[1:] - a * x[:-1] - det
    good = np.flatnonzero(usable)
    if good.size < _MIN_INCREMENTS:
        return failed(f"only {good.size} usable increments (need {_MIN_INCREMENTS})", method)
    rg = r[good]
    method = f"{method}; {good.size} increments"
    if not localization_noise:
        msq, msq_err = _mean_and_stderr(rg**2, good)
        d = msq / v0
        return checked({"diffusion_um2_per_s": d}, {"diffusion_um2_per_s": msq_err / v0},
                       method, positive=("diffusion_um2_per_s",))
    nxt = {int(i) for i in good}
    pair = np.array([i for i in good if int(i) + 1 in nxt], dtype=np.int64)
    if pair.size < _MIN_INCREMENTS:
        return failed(f"only {pair.size} pairs of neighbouring increments (need "
                      f"{_MIN_INCREMENTS})", method)
    r0, r1 = r[pair], r[pair + 1]
    den = a * v0 + (1.0 + a * a) * v1
    d, d_err = _mean_and_stderr((a * r0 * r0 + (1.0 + a * a) * r0 * r1) / den, pair)
    s2, s2_err = _mean_and_stderr((v1 * r0 * r0 - v0 * r0 * r1) / den, pair)
    return checked({"diffusion_um2_per_s": d, "localization_variance_um2": s2},
                   {"diffusion_um2_per_s": d_err, "localization_variance_um2": s2_err},
                   method, positive=("diffusion_um2_per_s",))
