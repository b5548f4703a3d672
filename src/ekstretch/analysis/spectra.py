"""Power spectra of trap trajectories and the paper's delayed damped-oscillator fits.

Units: positions µm, frequencies Hz (``frequency_hz``) or rad/s (``omega…_rad_per_s``), PSDs
one-sided in µm²/Hz. All functions are pure.

The paper (section "Trapping capabilities") models the trapped bead as a damped oscillator
with a delayed spring, ``|x(ω)|² = A²/[(ω₀² − ω²)² + (γ_eff ω)²]`` with ``ω₀² = k/m ∝ gain`` and
``γ_eff = (c − kτ)/m`` linear in gain, and fits a gain sweep in three steps
(:func:`fit_gain_sweep`): (1) ``A, ω₀, γ_eff`` at the highest gain; (2) for every other gain
``A`` fixed and ``ω₀ = ω₀,max √(g/g_max)``, only ``γ_eff`` free; (3) a straight line
``γ_eff(g)`` whose x-intercept is the predicted instability gain.

Fits are least squares on ``ln PSD`` (equal weights: a Welch estimate averaged over ``K``
segments has a multiplicative, nearly log-normal error of roughly constant relative size
``≈ 1/√K`` at every frequency, so log residuals are homoscedastic and the peak and the tails
count alike). The model depends on ``γ_eff²`` only, so a spectrum cannot tell the sign of
``γ_eff``; fits report ``γ_eff > 0`` and the sign change is found by extrapolating the line.
Because ``E[ln(χ²_{2K}/2K)] < 0`` the log fit underestimates ``A`` by a factor
``≈ exp(−1/(4K))`` (≈ 1 % for K = 20). In the full fit ``ω₀`` and ``γ_eff`` are not affected
(only the overall level is); the fixed-``A`` fits of step 2 inherit the bias of ``A`` as a
``γ_eff`` bias of the same relative size (a few % for K ≈ 20), which scales the line but
leaves its x-intercept unchanged to first order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.signal import welch

__all__ = [
    "GainSweepFit",
    "OscillatorFit",
    "PowerSpectrum",
    "aliased_lorentzian_psd_um2_per_hz",
    "damped_oscillator_psd",
    "fit_damped_oscillator",
    "fit_gain_sweep",
    "fit_gamma_eff",
    "psd_welch",
    "ringing_frequency_hz",
]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class PowerSpectrum:
    """One-sided power spectral density.

    Attributes:
        frequency_hz: frequencies (Hz), from 0 to the Nyquist frequency ``1/(2 t_s)``.
        psd_um2_per_hz: PSD (µm²/Hz); integrates to the variance over ``[0, 1/(2 t_s)]``.
        frame_s: sampling interval (s).
        n_segments: number of Welch segments averaged (sets the relative noise ≈ 1/√K).
    """

    frequency_hz: FloatArray
    psd_um2_per_hz: FloatArray
    frame_s: float
    n_segments: int


def psd_welch(
    x_um: npt.ArrayLike, frame_s: float, nperseg: int = 256, detrend: str | bool = "constant"
) -> PowerSpectrum:
    """Welch PSD of positions ``x_um`` sampled every ``frame_s`` (Hann window, 50 % overlap).

    ``nperseg`` is capped at the series length. The trajectory must be contiguous and finite
    (lost frames would break the uniform sampling): ``ValueError`` otherwise.
    """
    x = np.asarray(x_um, dtype=float)
    if x.ndim != 1 or x.size < 8:
        raise ValueError("x_um must be 1-D with at least 8 samples")
    if not np.all(np.isfinite(x)):
        raise ValueError("x_um contains NaN/inf; pass a contiguous, finite segment")
    if not frame_s > 0:
        raise ValueError("frame_s must be > 0")
    nseg = int(min(nperseg, x.size))
    f, p = welch(
        x,
        fs=1.0 / frame_s,
        window="hann",
        nperseg=nseg,
        noverlap=nseg // 2,
        detrend=detrend,
        scaling="density",
        return_onesided=True,
    )
    step = nseg - nseg // 2
    n_segments = (x.size - nseg) // step + 1
    return PowerSpectrum(f, p, float(frame_s), int(n_segments))


def damped_oscillator_psd(
    frequency_hz: npt.ArrayLike,
    amplitude: float,
    omega0_rad_per_s: float,
    gamma_eff_per_s: float,
) -> FloatArray:
    """The paper's ``A²/[(ω₀² − ω²)² + (γ_eff ω)²]`` at ``ω = 2π f`` (units of ``A²``·s⁴)."""
    w = 2.0 * np.pi * np.asarray(frequency_hz, dtype=float)
    return amplitude**2 / ((omega0_rad_per_s**2 - w**2) ** 2 + (gamma_eff_per_s * w) ** 2)


def aliased_lorentzian_psd_um2_per_hz(
    frequency_hz: npt.ArrayLike,
    diffusion_um2_per_s: float,
    corner_frequency_hz: float,
    frame_s: float,
) -> FloatArray:
    """One-sided PSD (µm²/Hz) of an OU process sampled instantaneously every ``frame_s``.

    The continuous one-sided Lorentzian ``D/(π²(f_c² + f²))`` folded over all aliases
    ``f + n/t_s`` sums to ``2 t_s σ² (1 − ρ²)/(1 − 2ρ cos 2πf t_s + ρ²)`` with
    ``σ² = D/(2π f_c)`` and ``ρ = exp(−2π f_c t_s)`` (the AR(1) spectrum).
    """
    f = np.asarray(frequency_hz, dtype=float)
    var = diffusion_um2_per_s / (2.0 * np.pi * corner_frequency_hz)
    rho = math.exp(-2.0 * np.pi * corner_frequency_hz * frame_s)
    theta = 2.0 * np.pi * f * frame_s
    return 2.0 * frame_s * var * (1.0 - rho**2) / (1.0 - 2.0 * rho * np.cos(theta) + rho**2)


@dataclass(frozen=True)
class OscillatorFit:
    """Fit of :func:`damped_oscillator_psd` to one spectrum.

    Attributes:
        amplitude: ``A`` (units √(PSD)·s⁻², e.g. µm·s⁻²/√Hz).
        omega0_rad_per_s: natural frequency ``ω₀``.
        gamma_eff_per_s: effective damping ``|γ_eff|``.
        amplitude_err, omega0_err_rad_per_s, gamma_eff_err_per_s: 1-σ errors from the
            Jacobian and the residual scatter (0 for a fixed parameter).
        log_residual_rms: RMS of ``ln(model/data)``; ≈ 1/√K for a K-segment Welch PSD.
        n_points: number of frequency bins fitted.
    """

    amplitude: float
    omega0_rad_per_s: float
    gamma_eff_per_s: float
    amplitude_err: float
    omega0_err_rad_per_s: float
    gamma_eff_err_per_s: float
    log_residual_rms: float
    n_points: int

    @property
    def natural_frequency_hz(self) -> float:
        """``ω₀/(2π)`` in Hz."""
        return self.omega0_rad_per_s / (2.0 * np.pi)


def _select(
    spectrum: PowerSpectrum, f_min_hz: float | None, f_max_hz: float | None
) -> tuple[FloatArray, FloatArray]:
    f = np.asarray(spectrum.frequency_hz, dtype=float)
    p = np.asarray(spectrum.psd_um2_per_hz, dtype=float)
    keep = (f > 0) & np.isfinite(p) & (p > 0)
    if f_min_hz is not None:
        keep &= f >= f_min_hz
    if f_max_hz is not None:
        keep &= f <= f_max_hz
    if keep.sum() < 4:
        raise ValueError("fewer than 4 positive-frequency bins with PSD > 0 to fit")
    return f[keep], p[keep]


def _log_shape(w: FloatArray, omega0: FloatArray, gamma: FloatArray) -> FloatArray:
    return -np.log((omega0**2 - w**2) ** 2 + (gamma * w) ** 2)


def _errors(res: object, n: int) -> FloatArray:
    jac = np.asarray(res.jac)  # type: ignore[attr-defined]
    resid = np.asarray(res.fun)  # type: ignore[attr-defined]
    dof = n - jac.shape[1]
    if dof <= 0:
        return np.full(jac.shape[1], np.nan)
    s2 = float(resid @ resid) / dof
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        return np.full(jac.shape[1], np.nan)
    return np.sqrt(np.clip(np.diag(cov), 0.0, None))


def fit_damped_oscillator(
    spectrum: PowerSpectrum, f_min_hz: float | None = None, f_max_hz: float | None = None
) -> OscillatorFit:
    """Fit ``A, ω₀, γ_eff`` of :func:`damped_oscillator_psd` in log space.

    Fits ``ln A, ln ω₀, ln γ`` (all positive) by ``scipy.optimize.least_squares`` on
    ``ln model − ln PSD`` over the bins with ``f > 0`` within ``[f_min_hz, f_max_hz]``.
    The start is the best point of a 48 × 48 logarithmic grid in (ω₀, γ) spanning
    ``2π·[f_lo/10, 10 f_hi]`` (for each grid point the best ``ln A`` is the mean log offset),
    so no initial guess is needed and under- and over-damped spectra both work.
    """
    f, p = _select(spectrum, f_min_hz, f_max_hz)
    w = 2.0 * np.pi * f
    lp = np.log(p)
    grid = np.geomspace(w[0] / 10.0, w[-1] * 10.0, 48)
    om, ga = np.meshgrid(grid, grid, indexing="ij")
    shape = _log_shape(w[None, None, :], om[..., None], ga[..., None])
    offset = np.mean(lp - shape, axis=-1)  # best ln A² per grid point
    cost = np.sum((shape + offset[..., None] - lp) ** 2, axis=-1)
    i, j = np.unravel_index(np.argmin(cost), cost.shape)
    x0 = np.array([0.5 * offset[i, j], math.log(om[i, j]), math.log(ga[i, j])])

    def resid(theta: FloatArray) -> FloatArray:
        return 2.0 * theta[0] + _log_shape(w, np.exp(theta[1]), np.exp(theta[2])) - lp

    res = least_squares(resid, x0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    err = _errors(res, f.size)
    amp, om0, gam = np.exp(res.x)
    return OscillatorFit(
        amplitude=float(amp),
        omega0_rad_per_s=float(om0),
        gamma_eff_per_s=float(gam),
        amplitude_err=float(amp * err[0]),
        omega0_err_rad_per_s=float(om0 * err[1]),
        gamma_eff_err_per_s=float(gam * err[2]),
        log_residual_rms=float(np.sqrt(np.mean(res.fun**2))),
        n_points=int(f.size),
    )


def fit_gamma_eff(
    spectrum: PowerSpectrum,
    amplitude: float,
    omega0_rad_per_s: float,
    f_min_hz: float | None = None,
    f_max_hz: float | None = None,
) -> OscillatorFit:
    """Fit only ``γ_eff`` (log space) with ``A`` and ``ω₀`` fixed (step 2 of the paper).

    The start is the best of 200 log-spaced values in ``2π·[f_lo/100, 100 f_hi]``.
    """
    f, p = _select(spectrum, f_min_hz, f_max_hz)
    w = 2.0 * np.pi * f
    lp = np.log(p)
    la2 = 2.0 * math.log(amplitude)
    grid = np.geomspace(w[0] / 100.0, w[-1] * 100.0, 200)
    cost = [np.sum((la2 + _log_shape(w, omega0_rad_per_s, g) - lp) ** 2) for g in grid]
    x0 = np.array([math.log(grid[int(np.argmin(cost))])])

    def resid(theta: FloatArray) -> FloatArray:
        return la2 + _log_shape(w, omega0_rad_per_s, np.exp(theta[0])) - lp

    res = least_squares(resid, x0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    err = _errors(res, f.size)
    gam = float(np.exp(res.x[0]))
    return OscillatorFit(
        amplitude=float(amplitude),
        omega0_rad_per_s=float(omega0_rad_per_s),
        gamma_eff_per_s=gam,
        amplitude_err=0.0,
        omega0_err_rad_per_s=0.0,
        gamma_eff_err_per_s=float(gam * err[0]),
        log_residual_rms=float(np.sqrt(np.mean(res.fun**2))),
        n_points=int(f.size),
    )


@dataclass(frozen=True, eq=False)
class GainSweepFit:
    """Result of the paper's gain-sweep procedure (:func:`fit_gain_sweep`).

    Attributes:
        gains_V_per_um: gains of the spectra, in input order.
        reference_index: index of the highest gain (the full 3-parameter fit).
        reference: that full fit.
        fits: per-gain fits (the reference fit at ``reference_index``).
        omega0_rad_per_s: ``ω₀,max √(g/g_max)`` per gain.
        gamma_eff_per_s, gamma_eff_err_per_s: fitted ``γ_eff`` and errors per gain.
        slope_per_s_per_V_per_um, intercept_per_s: line ``γ_eff = slope·g + intercept``.
        slope_err_per_s_per_V_per_um, intercept_err_per_s: OLS standard errors (NaN for 2 gains).
        instability_gain_V_per_um: x-intercept ``−intercept/slope`` (γ_eff changes sign).
        instability_gain_err_V_per_um: its error by linear propagation (incl. covariance).
    """

    gains_V_per_um: FloatArray
    reference_index: int
    reference: OscillatorFit
    fits: tuple[OscillatorFit, ...]
    omega0_rad_per_s: FloatArray
    gamma_eff_per_s: FloatArray
    gamma_eff_err_per_s: FloatArray
    slope_per_s_per_V_per_um: float
    intercept_per_s: float
    slope_err_per_s_per_V_per_um: float
    intercept_err_per_s: float
    instability_gain_V_per_um: float
    instability_gain_err_V_per_um: float


def fit_gain_sweep(
    spectra: Sequence[PowerSpectrum],
    gains_V_per_um: npt.ArrayLike,
    f_min_hz: float | None = None,
    f_max_hz: float | None = None,
) -> GainSweepFit:
    """The paper's three-step fit of a gain sweep (see module docstring).

    Needs at least two distinct positive gains. The line is an unweighted OLS fit (as in the
    paper's Fig. 4c); the instability gain error uses the OLS covariance of slope and
    intercept, ``var g* = (var b + g*² var m + 2 g* cov(b, m))/m²``.
    """
    g = np.asarray(gains_V_per_um, dtype=float)
    if g.ndim != 1 or g.size != len(spectra):
        raise ValueError("need one gain per spectrum")
    if g.size < 2 or np.any(g <= 0) or np.unique(g).size < 2:
        raise ValueError("need at least two distinct positive gains")
    ref_i = int(np.argmax(g))
    ref = fit_damped_oscillator(spectra[ref_i], f_min_hz, f_max_hz)
    omega0 = ref.omega0_rad_per_s * np.sqrt(g / g[ref_i])
    fits = tuple(
        ref
        if i == ref_i
        else fit_gamma_eff(spectra[i], ref.amplitude, float(omega0[i]), f_min_hz, f_max_hz)
        for i in range(g.size)
    )
    gam = np.array([fit.gamma_eff_per_s for fit in fits])
    gam_err = np.array([fit.gamma_eff_err_per_s for fit in fits])
    design = np.column_stack([g, np.ones_like(g)])
    coef, *_ = np.linalg.lstsq(design, gam, rcond=None)
    slope, intercept = float(coef[0]), float(coef[1])
    dof = g.size - 2
    if dof > 0:
        r = gam - design @ coef
        cov = np.linalg.inv(design.T @ design) * float(r @ r) / dof
    else:
        cov = np.full((2, 2), np.nan)
    if slope != 0:
        x_int = -intercept / slope
        var_x = (cov[1, 1] + x_int**2 * cov[0, 0] + 2 * x_int * cov[0, 1]) / slope**2
    else:  # γ_eff independent of gain: no predicted instability
        x_int, var_x = math.nan, math.nan
    return GainSweepFit(
        gains_V_per_um=g,
        reference_index=ref_i,
        reference=ref,
        fits=fits,
        omega0_rad_per_s=omega0,
        gamma_eff_per_s=gam,
        gamma_eff_err_per_s=gam_err,
        slope_per_s_per_V_per_um=slope,
        intercept_per_s=intercept,
        slope_err_per_s_per_V_per_um=float(np.sqrt(cov[0, 0])),
        intercept_err_per_s=float(np.sqrt(cov[1, 1])),
        instability_gain_V_per_um=float(x_int),
        instability_gain_err_V_per_um=float(np.sqrt(var_x)) if np.isfinite(var_x) else math.nan,
    )


def ringing_frequency_hz(
    x_um: npt.ArrayLike,
    frame_s: float,
    nperseg: int = 256,
    plateau_fraction: float = 0.1,
    peak_ratio: float = 2.0,
) -> float:
    """Frequency (Hz) of the PSD peak of a trajectory, or NaN when there is no ringing.

    Criterion: the *plateau* is the median Welch PSD over the bins ``0 < f ≤ plateau_fraction
    × f_Nyquist`` (at least the 3 lowest non-DC bins); the candidate is the highest bin above
    that band. The trajectory rings if the candidate exceeds ``peak_ratio × plateau``; the
    peak is then refined by a parabola through ``ln PSD`` of the three bins around it. An
    over-damped trap (Lorentzian-like, maximal at low frequency) returns NaN. For the AR(2)
    trap at ``a = 1`` (``nperseg = 256``) the exact spectrum crosses the default ratio 2 at
    ``α ≈ 0.51``, just above the optimum gain (``α ≈ 0.47``, ratio ≈ 1.6), so "ringing"
    means "gain above the optimum".
    """
    spec = psd_welch(x_um, frame_s, nperseg)
    f, p = spec.frequency_hz, spec.psd_um2_per_hz
    nyquist = 0.5 / frame_s
    n_low = max(3, int(np.count_nonzero((f > 0) & (f <= plateau_fraction * nyquist))))
    if f.size < n_low + 3:
        raise ValueError("spectrum too short for a plateau and a peak; use a larger nperseg")
    plateau = float(np.median(p[1 : 1 + n_low]))
    k = 1 + n_low + int(np.argmax(p[1 + n_low :]))
    if not p[k] > peak_ratio * plateau:
        return math.nan
    if k + 1 >= p.size:
        return float(f[k])
    y0, y1, y2 = np.log(p[k - 1 : k + 2])
    denom = y0 - 2.0 * y1 + y2
    shift = 0.5 * (y0 - y2) / denom if denom < 0 else 0.0
    return float(f[k] + shift * (f[1] - f[0]))
