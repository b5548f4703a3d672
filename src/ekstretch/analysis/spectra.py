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
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares, minimize_scalar
from scipy.signal import welch

from ekstretch.analysis.fitting import FitFailedError, FitResult, checked, covariance_stderr, failed
from ekstretch.analysis.theory import exposure_lag_factor, motion_blur_factor

__all__ = [
    "GainSweepFit",
    "OscillatorFit",
    "PowerSpectrum",
    "aliased_lorentzian_psd_um2_per_hz",
    "blurred_lorentzian_psd_um2_per_hz",
    "damped_oscillator_psd",
    "fit_damped_oscillator",
    "fit_gain_sweep",
    "fit_gamma_eff",
    "fit_lorentzian_psd",
    "instability_gain_fit",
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


def blurred_lorentzian_psd_um2_per_hz(
    frequency_hz: npt.ArrayLike,
    diffusion_um2_per_s: float,
    corner_frequency_hz: float,
    frame_s: float,
    exposure_s: float = 0.0,
) -> FloatArray:
    """One-sided PSD (µm²/Hz) of an OU process averaged over an exposure and sampled.

    The sample ``X_n`` is the mean of ``x(t)`` over ``[t_n − t_e, t_n]`` (``0 ≤ t_e ≤ t_s``).
    For the OU autocovariance ``σ² e^{−λ|τ|}`` (``λ = 2π f_c``, ``σ² = D/λ``) the sampled
    autocovariance is ``c₀ = σ² S(β)`` at lag 0 (:func:`~ekstretch.analysis.theory.
    motion_blur_factor`, ``β = λ t_e``) and ``c_k = σ² B(β) ρ^k`` for ``k ≥ 1`` with
    ``B = (sinh(β/2)/(β/2))²`` and ``ρ = e^{−λ t_s}`` (two exposure windows never overlap).
    Summing the series, ``S(f) = 2 t_s [c₀ + 2 c₁ ρ (cos θ − ρ)/(1 − 2ρ cos θ + ρ²)]`` with
    ``c₁ = σ² B`` and ``θ = 2π f t_s``. For ``t_e = 0`` this is
    :func:`aliased_lorentzian_psd_um2_per_hz`; both include every alias exactly.
    """
    if not 0 <= exposure_s <= frame_s * (1 + 1e-9):
        raise ValueError("need 0 <= exposure_s <= frame_s")
    f = np.asarray(frequency_hz, dtype=float)
    lam = 2.0 * np.pi * corner_frequency_hz
    var = diffusion_um2_per_s / lam
    rho = math.exp(-lam * frame_s)
    c0 = var * float(motion_blur_factor(exposure_s, 1.0 / lam))
    c1 = var * float(exposure_lag_factor(lam * exposure_s))
    cos = np.cos(2.0 * np.pi * f * frame_s)
    return 2.0 * frame_s * (c0 + 2.0 * c1 * rho * (cos - rho) / (1.0 - 2.0 * rho * cos + rho**2))


def _fit_band(
    spectrum: PowerSpectrum, f_min_hz: float | None, f_max_hz: float | None
) -> tuple[FloatArray, FloatArray] | str:
    f = np.asarray(spectrum.frequency_hz, dtype=float)
    p = np.asarray(spectrum.psd_um2_per_hz, dtype=float)
    keep = (f > 0) & np.isfinite(p) & (p > 0)
    if f_min_hz is not None:
        keep &= f >= f_min_hz
    if f_max_hz is not None:
        keep &= f <= f_max_hz
    if keep.sum() < 4:
        return "fewer than 4 positive-frequency bins with PSD > 0 to fit"
    return f[keep], p[keep]


def _neighbour_inflation(ratio_minus_one: FloatArray, max_lag: int = 3) -> float:
    """``1 + 2 Σ_k ρ_k`` (k = 1..max_lag, only positive terms) of the residuals: neighbouring
    Welch bins are correlated (Hann window, overlap), which the independent-bin covariance
    would ignore."""
    r = ratio_minus_one - np.mean(ratio_minus_one)
    c0 = float(r @ r)
    if not c0 > 0:
        return 1.0
    s = 0.0
    for k in range(1, min(max_lag, r.size - 1) + 1):
        s += max(float(r[:-k] @ r[k:]) / c0, 0.0)
    return 1.0 + 2.0 * s


LORENTZIAN_STDERR_METHOD = (
    "Gauss-Newton covariance of the Whittle fit, scaled by the residual scatter of PSD/model "
    "and inflated for correlated neighbouring bins"
)


def fit_lorentzian_psd(
    spectrum: PowerSpectrum,
    exposure_s: float = 0.0,
    f_min_hz: float | None = None,
    f_max_hz: float | None = None,
) -> FitResult:
    """Fit :func:`blurred_lorentzian_psd_um2_per_hz` (``D``, ``f_c``) to a Welch spectrum.

    Maximum likelihood for averaged periodograms (Whittle: minimise
    ``Σ ln M + P/M``), which is unbiased for the level, unlike a fit of ``ln P``. For a given
    ``f_c`` the best ``D`` is closed form (the mean of ``P/shape``), so only ``ln f_c`` is
    searched: a 64-point log grid over ``[f₁/10, 10 f_Nyq]`` then a bounded scalar minimum.
    ``exposure_s`` = 0 fits the aliased Lorentzian of instantaneous positions; > 0 includes
    the exposure averaging exactly (the blur-corrected fit). Uncertainties:
    :data:`LORENTZIAN_STDERR_METHOD`.

    Failed (``ok`` False, with the reason) when: fewer than 4 bins; ``f_c`` above the Nyquist
    frequency or below the lowest bin fitted (not resolved); an error not smaller than its
    value; a non-finite value. Params: ``corner_frequency_hz``, ``diffusion_um2_per_s``,
    ``variance_um2`` (= ``D/(2π f_c)``, the true variance of the positions).
    """
    band = _fit_band(spectrum, f_min_hz, f_max_hz)
    if isinstance(band, str):
        return failed(band, LORENTZIAN_STDERR_METHOD)
    f, p = band
    ts = spectrum.frame_s
    te = float(exposure_s)
    if not 0 <= te <= ts * (1 + 1e-9):
        return failed(f"exposure {te:g} s is not within [0, frame {ts:g} s]")
    te = min(te, ts)
    nyq = 0.5 / ts

    def shape(fc: float) -> FloatArray:  # model for D = 1
        return blurred_lorentzian_psd_um2_per_hz(f, 1.0, fc, ts, te)

    def profile(log_fc: float) -> tuple[float, float]:
        m = shape(math.exp(log_fc))
        level = float(np.mean(p / m))
        return float(np.sum(np.log(level * m)) + f.size), level

    lo, hi = math.log(f[0] / 10.0), math.log(10.0 * nyq)
    grid = np.linspace(lo, hi, 64)
    costs = [profile(g)[0] for g in grid]
    i = int(np.argmin(costs))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    res = minimize_scalar(lambda g: profile(g)[0], bounds=(a, b), method="bounded",
                          options={"xatol": 1e-10})
    log_fc = float(res.x)
    fc = math.exp(log_fc)
    _, d = profile(log_fc)
    m = d * shape(fc)
    ratio = p / m - 1.0
    h = 1e-5
    dlog = (np.log(shape(math.exp(log_fc + h))) - np.log(shape(math.exp(log_fc - h)))) / (2 * h)
    jac = np.column_stack([np.ones_like(f), dlog])
    dof = f.size - 2
    s2 = float(ratio @ ratio) / dof * _neighbour_inflation(ratio) if dof > 0 else math.inf
    err = covariance_stderr(jac, s2)
    var = d / (2.0 * math.pi * fc)
    # var = D/(2π f_c): relative errors of D and f_c combine with their correlation
    cov_rel = _relative_covariance(jac, s2)
    var_rel2 = cov_rel[0, 0] + cov_rel[1, 1] - 2 * cov_rel[0, 1] if np.all(
        np.isfinite(cov_rel)) else math.inf
    var_err = var * math.sqrt(max(var_rel2, 0.0))
    return checked(
        {"corner_frequency_hz": fc, "diffusion_um2_per_s": d, "variance_um2": var},
        {"corner_frequency_hz": fc * err[1], "diffusion_um2_per_s": d * err[0],
         "variance_um2": var_err},
        LORENTZIAN_STDERR_METHOD,
        positive=("corner_frequency_hz", "diffusion_um2_per_s", "variance_um2"),
        bounds={"corner_frequency_hz": (float(f[0]), nyq, "the resolvable band (lowest "
                                        "fitted bin to the Nyquist frequency)")},
    )


def _relative_covariance(jac: FloatArray, s2: float) -> FloatArray:
    e = covariance_stderr(jac, s2)
    if not np.all(np.isfinite(e)):
        return np.full((jac.shape[1], jac.shape[1]), math.inf)
    return np.asarray(np.linalg.inv(jac.T @ jac) * s2, dtype=np.float64)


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
        result: the checked :class:`~ekstretch.analysis.fitting.FitResult` (params
            ``amplitude``, ``omega0_rad_per_s``, ``gamma_eff_per_s``, ``natural_frequency_hz``
            of the free parameters). When it failed, every number above is NaN and
            ``result.reason`` says why.
    """

    amplitude: float
    omega0_rad_per_s: float
    gamma_eff_per_s: float
    amplitude_err: float
    omega0_err_rad_per_s: float
    gamma_eff_err_per_s: float
    log_residual_rms: float
    n_points: int
    result: FitResult = field(default_factory=lambda: FitResult(True))

    @property
    def ok(self) -> bool:
        """Whether the fit passed its checks."""
        return self.result.ok

    @property
    def reason(self) -> str | None:
        """Why the fit failed (None if it did not)."""
        return self.result.reason

    @property
    def natural_frequency_hz(self) -> float:
        """``ω₀/(2π)`` in Hz."""
        return self.omega0_rad_per_s / (2.0 * np.pi)


OSCILLATOR_STDERR_METHOD = (
    "Jacobian covariance of the least-squares fit of ln PSD, scaled by the residual variance"
)


def _failed_oscillator(reason: str, n_points: int = 0) -> OscillatorFit:
    nan = math.nan
    return OscillatorFit(nan, nan, nan, nan, nan, nan, nan, n_points,
                         failed(reason, OSCILLATOR_STDERR_METHOD))


def _log_shape(w: FloatArray, omega0: FloatArray | float, gamma: FloatArray | float) -> FloatArray:
    return -np.log((omega0**2 - w**2) ** 2 + (gamma * w) ** 2)


def _lsq_errors(res: object, n: int) -> FloatArray:
    jac = np.asarray(res.jac)  # type: ignore[attr-defined]
    resid = np.asarray(res.fun)  # type: ignore[attr-defined]
    dof = n - jac.shape[1]
    if dof <= 0:
        return np.full(jac.shape[1], math.inf)
    return covariance_stderr(jac, float(resid @ resid) / dof)


def _at_bound(x: FloatArray, lo: FloatArray, hi: FloatArray) -> bool:
    span = hi - lo
    return bool(np.any((x - lo < 1e-6 * span) | (hi - x < 1e-6 * span)))


# search box of the log-parameters, relative to the fitted band [ω_lo, ω_hi]
_OMEGA_RANGE = (1e-2, 1e2)
_GAMMA_RANGE = (1e-3, 1e3)


def fit_damped_oscillator(
    spectrum: PowerSpectrum, f_min_hz: float | None = None, f_max_hz: float | None = None
) -> OscillatorFit:
    """Fit ``A, ω₀, γ_eff`` of :func:`damped_oscillator_psd` in log space.

    Fits ``ln A, ln ω₀, ln γ`` (all positive) by ``scipy.optimize.least_squares`` (trust
    region, bounded) on ``ln model − ln PSD`` over the bins with ``f > 0`` within
    ``[f_min_hz, f_max_hz]``. The start is the best point of a 48 × 48 logarithmic grid in
    (ω₀, γ) spanning ``2π·[f_lo/10, 10 f_hi]`` (for each grid point the best ``ln A`` is the
    mean log offset), so no initial guess is needed and under- and over-damped spectra both
    work. ``ω₀`` is confined to ``[ω_lo/100, 100 ω_hi]`` and ``γ`` to ``[ω_lo/1000,
    1000 ω_hi]`` (no overflow).

    The fit is returned as failed (every number NaN, ``result.reason`` set) when it does not
    converge, ends on the search bound, has a natural frequency above the Nyquist frequency,
    or a parameter whose error is not smaller than itself (e.g. a strongly over-damped
    spectrum, a Lorentzian, where only ``A/γ`` and ``ω₀²/γ`` are determined).
    """
    band = _fit_band(spectrum, f_min_hz, f_max_hz)
    if isinstance(band, str):
        return _failed_oscillator(band)
    f, p = band
    w = 2.0 * np.pi * f
    lp = np.log(p)
    grid = np.geomspace(w[0] / 10.0, w[-1] * 10.0, 48)
    om, ga = np.meshgrid(grid, grid, indexing="ij")
    shape = _log_shape(w[None, None, :], om[..., None], ga[..., None])
    offset = np.mean(lp - shape, axis=-1)  # best ln A² per grid point
    cost = np.sum((shape + offset[..., None] - lp) ** 2, axis=-1)
    i, j = np.unravel_index(np.argmin(cost), cost.shape)
    x0 = np.array([0.5 * offset[i, j], math.log(om[i, j]), math.log(ga[i, j])])
    lo = np.array([-np.inf, math.log(w[0] * _OMEGA_RANGE[0]), math.log(w[0] * _GAMMA_RANGE[0])])
    hi = np.array([np.inf, math.log(w[-1] * _OMEGA_RANGE[1]), math.log(w[-1] * _GAMMA_RANGE[1])])

    def resid(theta: FloatArray) -> FloatArray:
        return 2.0 * theta[0] + _log_shape(w, np.exp(theta[1]), np.exp(theta[2])) - lp

    res = least_squares(resid, x0, bounds=(lo, hi), method="trf", x_scale="jac",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    n = int(f.size)
    if res.status <= 0:
        return _failed_oscillator(f"oscillator fit did not converge ({res.message})", n)
    if _at_bound(res.x[1:], lo[1:], hi[1:]):
        om0, gam = np.exp(res.x[1:])
        return _failed_oscillator(
            f"oscillator fit ended on its search bound (natural frequency "
            f"{om0 / (2 * np.pi):.4g} Hz, damping {gam:.4g} 1/s)", n)
    err = _lsq_errors(res, n)
    amp, om0, gam = (float(v) for v in np.exp(res.x))
    nyq = 0.5 / spectrum.frame_s
    result = checked(
        {"amplitude": amp, "omega0_rad_per_s": om0, "gamma_eff_per_s": gam,
         "natural_frequency_hz": om0 / (2 * np.pi)},
        {"amplitude": amp * err[0], "omega0_rad_per_s": om0 * err[1],
         "gamma_eff_per_s": gam * err[2], "natural_frequency_hz": om0 * err[1] / (2 * np.pi)},
        OSCILLATOR_STDERR_METHOD,
        positive=("amplitude", "omega0_rad_per_s", "gamma_eff_per_s"),
        bounds={"natural_frequency_hz": (0.0, nyq, "the Nyquist frequency")},
    )
    if not result.ok:
        return _failed_oscillator(f"oscillator fit: {result.reason}", n)
    return OscillatorFit(
        amplitude=amp,
        omega0_rad_per_s=om0,
        gamma_eff_per_s=gam,
        amplitude_err=amp * float(err[0]),
        omega0_err_rad_per_s=om0 * float(err[1]),
        gamma_eff_err_per_s=gam * float(err[2]),
        log_residual_rms=float(np.sqrt(np.mean(res.fun**2))),
        n_points=n,
        result=result,
    )


def fit_gamma_eff(
    spectrum: PowerSpectrum,
    amplitude: float,
    omega0_rad_per_s: float,
    f_min_hz: float | None = None,
    f_max_hz: float | None = None,
) -> OscillatorFit:
    """Fit only ``γ_eff`` (log space) with ``A`` and ``ω₀`` fixed (step 2 of the paper).

    The start is the best of 200 log-spaced values in ``2π·[f_lo/100, 100 f_hi]``; ``γ`` is
    confined to ``[ω_lo/1000, 1000 ω_hi]``. Failed (NaN numbers, reason set) when ``A`` or
    ``ω₀`` is not a positive finite number, on non-convergence, on the bound, or when the
    error of ``γ`` is not smaller than ``γ``.
    """
    if not (math.isfinite(amplitude) and amplitude > 0
            and math.isfinite(omega0_rad_per_s) and omega0_rad_per_s > 0):
        return _failed_oscillator("fixed amplitude and natural frequency must be finite and > 0")
    band = _fit_band(spectrum, f_min_hz, f_max_hz)
    if isinstance(band, str):
        return _failed_oscillator(band)
    f, p = band
    w = 2.0 * np.pi * f
    lp = np.log(p)
    la2 = 2.0 * math.log(amplitude)
    grid = np.geomspace(w[0] / 100.0, w[-1] * 100.0, 200)
    cost = [np.sum((la2 + _log_shape(w, omega0_rad_per_s, g) - lp) ** 2) for g in grid]
    x0 = np.array([math.log(grid[int(np.argmin(cost))])])
    lo = np.array([math.log(w[0] * _GAMMA_RANGE[0])])
    hi = np.array([math.log(w[-1] * _GAMMA_RANGE[1])])
    x0 = np.clip(x0, lo + 1e-3, hi - 1e-3)

    def resid(theta: FloatArray) -> FloatArray:
        return la2 + _log_shape(w, omega0_rad_per_s, np.exp(theta[0])) - lp

    res = least_squares(resid, x0, bounds=(lo, hi), method="trf", x_scale="jac",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    n = int(f.size)
    if res.status <= 0:
        return _failed_oscillator(f"γ_eff fit did not converge ({res.message})", n)
    if _at_bound(res.x, lo, hi):
        return _failed_oscillator(
            f"γ_eff fit ended on its search bound ({math.exp(res.x[0]):.4g} 1/s)", n)
    err = _lsq_errors(res, n)
    gam = float(np.exp(res.x[0]))
    result = checked({"gamma_eff_per_s": gam}, {"gamma_eff_per_s": gam * float(err[0])},
                     OSCILLATOR_STDERR_METHOD, positive=("gamma_eff_per_s",))
    if not result.ok:
        return _failed_oscillator(f"γ_eff fit: {result.reason}", n)
    return OscillatorFit(
        amplitude=float(amplitude),
        omega0_rad_per_s=float(omega0_rad_per_s),
        gamma_eff_per_s=gam,
        amplitude_err=0.0,
        omega0_err_rad_per_s=0.0,
        gamma_eff_err_per_s=gam * float(err[0]),
        log_residual_rms=float(np.sqrt(np.mean(res.fun**2))),
        n_points=n,
        result=result,
    )


@dataclass(frozen=True, eq=False)
class GainSweepFit:
    """Result of the paper's gain-sweep procedure (:func:`fit_gain_sweep`).

    Attributes:
        gains_V_per_um: gains of the spectra, in input order.
        reference_index: index of the highest gain (the full 3-parameter fit).
        reference: that full fit.
        fits: per-gain fits (the reference fit at ``reference_index``); a failed one has NaN
            numbers and its ``reason``, and is left out of the line.
        omega0_rad_per_s: ``ω₀,max √(g/g_max)`` per gain (NaN if the reference failed).
        gamma_eff_per_s, gamma_eff_err_per_s: fitted ``γ_eff`` and errors per gain (NaN where
            the fit failed).
        slope_per_s_per_V_per_um, intercept_per_s: line ``γ_eff = slope·g + intercept``.
        slope_err_per_s_per_V_per_um, intercept_err_per_s: their standard errors.
        instability_gain_V_per_um: x-intercept ``−intercept/slope`` (γ_eff changes sign).
        instability_gain_err_V_per_um: its error by linear propagation (incl. covariance).
        instability: the checked :class:`~ekstretch.analysis.fitting.FitResult` of the line
            (params ``instability_gain_V_per_um``, ``slope_per_s_per_V_per_um``,
            ``intercept_per_s``). When it failed, the five numbers above are NaN.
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
    instability: FitResult = field(default_factory=lambda: FitResult(True))

    @property
    def ok(self) -> bool:
        """Whether the reference fit and the instability line both passed their checks."""
        return self.reference.ok and self.instability.ok

    @property
    def reason(self) -> str | None:
        """Why the sweep fit failed (None if it did not)."""
        if not self.reference.ok:
            return f"reference fit at {self.gains_V_per_um[self.reference_index]:g} V/µm " \
                   f"failed: {self.reference.reason}"
        return self.instability.reason


INSTABILITY_STDERR_METHOD = (
    "OLS covariance of the γ_eff(gain) line (residual scatter; with two gains, propagated from "
    "the per-gain γ_eff errors), propagated to the x-intercept with the slope–intercept "
    "covariance"
)


def instability_gain_fit(
    gains_V_per_um: npt.ArrayLike,
    gamma_eff_per_s: npt.ArrayLike,
    gamma_eff_err_per_s: npt.ArrayLike | None = None,
) -> FitResult:
    """Step 3 of the paper: line ``γ_eff = m g + b`` and its x-intercept ``g* = −b/m``.

    Unweighted OLS (as in the paper's Fig. 4c) over the finite points. Errors:
    :data:`INSTABILITY_STDERR_METHOD`; ``var g* = (var b + g*² var m + 2 g* cov(b, m))/m²``.
    Failed when fewer than two distinct finite gains, when ``γ_eff`` does not fall with gain
    (``m ≥ 0``: no instability predicted), when ``g* ≤ 0``, or when an error is not finite or
    the error of ``g*`` is not smaller than ``g*``.
    """
    g = np.asarray(gains_V_per_um, dtype=float)
    gam = np.asarray(gamma_eff_per_s, dtype=float)
    gerr = (np.full_like(gam, np.nan) if gamma_eff_err_per_s is None
            else np.asarray(gamma_eff_err_per_s, dtype=float))
    ok = np.isfinite(g) & np.isfinite(gam)
    g, gam, gerr = g[ok], gam[ok], gerr[ok]
    if np.unique(g).size < 2:
        return failed("need γ_eff at two or more distinct gains for the line",
                      INSTABILITY_STDERR_METHOD)
    design = np.column_stack([g, np.ones_like(g)])
    xtx_inv = np.linalg.inv(design.T @ design)
    coef = xtx_inv @ design.T @ gam
    slope, intercept = float(coef[0]), float(coef[1])
    dof = g.size - 2
    if dof > 0:
        r = gam - design @ coef
        cov = xtx_inv * float(r @ r) / dof
    else:  # two gains: the line passes through both; propagate their errors
        cov = xtx_inv @ design.T @ np.diag(gerr**2) @ design @ xtx_inv
    if not slope < 0:
        return failed(f"γ_eff does not fall with gain (slope {slope:.4g} 1/s per V/µm): no "
                      "instability predicted", INSTABILITY_STDERR_METHOD)
    x_int = -intercept / slope
    var_x = (cov[1, 1] + x_int**2 * cov[0, 0] + 2 * x_int * cov[0, 1]) / slope**2
    return checked(
        {"instability_gain_V_per_um": x_int, "slope_per_s_per_V_per_um": slope,
         "intercept_per_s": intercept},
        {"instability_gain_V_per_um": math.sqrt(var_x) if var_x >= 0 else math.nan,
         "slope_per_s_per_V_per_um": math.sqrt(cov[0, 0]),
         "intercept_per_s": math.sqrt(cov[1, 1])},
        INSTABILITY_STDERR_METHOD,
        positive=("instability_gain_V_per_um",),
    )


def _with_reference_uncertainty(
    line: FitResult,
    spectra: Sequence[PowerSpectrum],
    g: FloatArray,
    ref: OscillatorFit,
    f_min_hz: float | None,
    f_max_hz: float | None,
) -> FitResult:
    """Add to the error of ``g*`` the part propagated from the reference fit.

    The per-gain ``γ_eff`` are fitted with the reference ``A`` and ``ω₀`` fixed, so the OLS
    scatter of the line does not see their uncertainty. ``∂g*/∂ln A`` and ``∂g*/∂ln ω₀`` are
    taken by central differences (refitting every other gain at ``±1σ``) and combined with the
    reference errors in quadrature (their correlation neglected); the result is re-checked.
    """
    ref_i = int(np.argmax(g))
    base = line.params["instability_gain_V_per_um"]

    def g_star(amp: float, om0: float) -> float:
        gam = [ref.gamma_eff_per_s if i == ref_i else
               fit_gamma_eff(spectra[i], amp, om0 * math.sqrt(g[i] / g[ref_i]), f_min_hz,
                             f_max_hz).gamma_eff_per_s for i in range(g.size)]
        return instability_gain_fit(g, gam).value("instability_gain_V_per_um")

    rel_a = ref.amplitude_err / ref.amplitude
    rel_w = ref.omega0_err_rad_per_s / ref.omega0_rad_per_s
    var = line.stderr["instability_gain_V_per_um"] ** 2
    for rel, shift in ((rel_a, lambda k: (ref.amplitude * math.exp(k), ref.omega0_rad_per_s)),
                       (rel_w, lambda k: (ref.amplitude, ref.omega0_rad_per_s * math.exp(k)))):
        if rel == 0:
            continue
        hi, lo = g_star(*shift(rel)), g_star(*shift(-rel))
        if not (math.isfinite(hi) and math.isfinite(lo)):
            return failed(f"instability gain {base:.4g} V/µm is not stable against the "
                          "reference fit's uncertainty (±1σ gives no instability)", line.method)
        var += (0.5 * (hi - lo)) ** 2
    stderr = {**line.stderr, "instability_gain_V_per_um": math.sqrt(var)}
    return checked(line.params, stderr, line.method + "; plus the reference fit's A and ω₀ "
                   "errors propagated by central differences", positive=(
                       "instability_gain_V_per_um",))


def fit_gain_sweep(
    spectra: Sequence[PowerSpectrum],
    gains_V_per_um: npt.ArrayLike,
    f_min_hz: float | None = None,
    f_max_hz: float | None = None,
    raise_on_failure: bool = True,
) -> GainSweepFit:
    """The paper's three-step fit of a gain sweep (see module docstring).

    Needs at least two distinct positive gains (``ValueError`` otherwise). Per-gain
    ``γ_eff`` fits that fail are left out of the line (their ``reason`` is kept in ``fits``).
    The line and its intercept: :func:`instability_gain_fit`.

    When the reference fit or the instability line fails, ``raise_on_failure`` (default)
    raises :class:`~ekstretch.analysis.fitting.FitFailedError` (a ``ValueError``) with the
    reason; otherwise the result is returned with ``ok`` False, its ``reason``, and NaN for
    every number that was not determined.
    """
    g = np.asarray(gains_V_per_um, dtype=float)
    if g.ndim != 1 or g.size != len(spectra):
        raise ValueError("need one gain per spectrum")
    if g.size < 2 or not np.all(np.isfinite(g)) or np.any(g <= 0) or np.unique(g).size < 2:
        raise ValueError("need at least two distinct positive gains")
    ref_i = int(np.argmax(g))
    ref = fit_damped_oscillator(spectra[ref_i], f_min_hz, f_max_hz)
    nan = math.nan
    if not ref.ok:
        omega0 = np.full(g.size, nan)
        fits: tuple[OscillatorFit, ...] = tuple(
            ref if i == ref_i else _failed_oscillator("reference fit failed")
            for i in range(g.size))
        line = failed(f"reference fit at {g[ref_i]:g} V/µm failed: {ref.reason}",
                      INSTABILITY_STDERR_METHOD)
    else:
        omega0 = ref.omega0_rad_per_s * np.sqrt(g / g[ref_i])
        fits = tuple(
            ref
            if i == ref_i
            else fit_gamma_eff(spectra[i], ref.amplitude, float(omega0[i]), f_min_hz, f_max_hz)
            for i in range(g.size)
        )
        line = instability_gain_fit(g, [fi.gamma_eff_per_s for fi in fits],
                                    [fi.gamma_eff_err_per_s for fi in fits])
        if line.ok:
            line = _with_reference_uncertainty(line, spectra, g, ref, f_min_hz, f_max_hz)
        if not line.ok:
            bad = [f"{g[i]:g} V/µm: {fi.reason}" for i, fi in enumerate(fits) if not fi.ok]
            if bad:
                line = failed(f"{line.reason} (failed γ_eff fits: {'; '.join(bad)})",
                              line.method)
    out = GainSweepFit(
        gains_V_per_um=g,
        reference_index=ref_i,
        reference=ref,
        fits=fits,
        omega0_rad_per_s=omega0,
        gamma_eff_per_s=np.array([fi.gamma_eff_per_s for fi in fits]),
        gamma_eff_err_per_s=np.array([fi.gamma_eff_err_per_s for fi in fits]),
        slope_per_s_per_V_per_um=line.value("slope_per_s_per_V_per_um"),
        intercept_per_s=line.value("intercept_per_s"),
        slope_err_per_s_per_V_per_um=line.error("slope_per_s_per_V_per_um"),
        intercept_err_per_s=line.error("intercept_per_s"),
        instability_gain_V_per_um=line.value("instability_gain_V_per_um"),
        instability_gain_err_V_per_um=line.error("instability_gain_V_per_um"),
        instability=line,
    )
    if raise_on_failure and not out.ok:
        raise FitFailedError(out.reason)
    return out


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
