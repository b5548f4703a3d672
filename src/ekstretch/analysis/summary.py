"""The numbers of a run: trap statistics, gain-sweep frequency response, stretching statistics.

Pure cores (arrays in, frozen dataclasses out) built on :mod:`ekstretch.analysis.theory`,
:mod:`~ekstretch.analysis.trap_stats`, :mod:`~ekstretch.analysis.spectra` and
:mod:`~ekstretch.analysis.stretching`; each result has ``to_dict()`` giving flat JSON-ready
numbers with units in the keys. :func:`analyze` dispatches a loaded dataset
(:mod:`ekstretch.analysis.datasets`); for stretch runs it reads one video frame per molecule
through the dataset (the only I/O here).

Trap (Fig. 3): positional RMS, Gaussian fits of the displacement histograms, stiffness
``k = k_B T/σ²`` from the RMS (and from the Gaussian width, the paper's wording), the motion-
blur correction for the camera exposure, and the paper's confinement estimate
``√(2Dτ) = R`` → ``D_max``, ``r_min`` at the run's latency (one frame) or a given one.

Sweep (Fig. 4): σ_x, σ_y per gain; Welch PSD of x per gain; the paper's fit
(:func:`ekstretch.analysis.spectra.fit_gain_sweep`) → ``γ_eff(g)``, its line and x-intercept.

Stretch (Fig. 5): per molecule the trajectory aligned at field-on, final extension, extension
time (90 % of final), and the conformation classified from the intensity profile along x at
the moment the extension first reaches ``conformation_fraction`` (50 %) of its final value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from ekstretch.analysis import spectra, stretching, theory, trap_stats
from ekstretch.analysis.datasets import (
    Dataset,
    MoleculeData,
    StretchDataset,
    SweepDataset,
    TableDataset,
    Trajectory,
    TrapDataset,
)

__all__ = [
    "ConfinementEstimate",
    "GainPoint",
    "MoleculeAnalysis",
    "StretchSummary",
    "SweepSummary",
    "TrapSummary",
    "analyze",
    "analyze_molecule",
    "analyze_stretch",
    "chain_conformation",
    "confinement_estimate",
    "longest_finite_run",
    "molecule_profile",
    "stretch_summary",
    "sweep_summary",
    "trap_summary",
]

FloatArray = npt.NDArray[np.float64]


def _f(v: Any) -> float | None:
    """JSON-friendly float: None for NaN/inf."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


# ---------------------------------------------------------------------------------------------
# Trap
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ConfinementEstimate:
    """The paper's estimate: an object is held within ``radius_um`` at ``latency_s`` while its
    RMS step per feedback cycle ``√(2Dτ)`` is at most the radius.

    Attributes:
        radius_um, latency_s: the criterion's inputs.
        max_diffusion_um2_per_s: ``D_max = R²/(2τ)``.
        min_radius_nm: smallest Stokes–Einstein radius ``k_B T/(6π η D_max)``.
    """

    radius_um: float
    latency_s: float
    max_diffusion_um2_per_s: float
    min_radius_nm: float


def confinement_estimate(
    radius_um: float,
    latency_s: float,
    temperature_K: float = theory.DEFAULT_TEMPERATURE_K,
    viscosity_Pa_s: float = theory.DEFAULT_VISCOSITY_PA_S,
) -> ConfinementEstimate:
    """:class:`ConfinementEstimate` for a radius (µm) and latency (s); τ = 10 ms, R = 0.5 µm
    give 12.5 µm²/s and 17.2 nm (the paper's "r ≈ 20 nm")."""
    if not (radius_um > 0 and latency_s > 0):
        raise ValueError("radius_um and latency_s must be > 0")
    return ConfinementEstimate(
        radius_um=float(radius_um),
        latency_s=float(latency_s),
        max_diffusion_um2_per_s=float(theory.max_confinable_diffusion_um2_per_s(radius_um,
                                                                               latency_s)),
        min_radius_nm=float(theory.smallest_confinable_radius_nm(
            radius_um, latency_s, temperature_K, viscosity_Pa_s)),
    )


@dataclass(frozen=True, eq=False)
class TrapSummary:
    """Statistics of the trapped part of a trajectory (Fig. 3).

    Attributes:
        stats: :class:`~ekstretch.analysis.trap_stats.TrapStatistics` (RMS about the mean,
            stiffness, blur correction).
        fit_x, fit_y: Gaussian fits of the displacement histograms (None if not fittable).
        confinement: the paper's confinement estimate at ``latency_s``.
        duration_s, n_lost: span of the trapped part (s) and frames missing in it.
        blur_corrected: whether an exposure was known (else the "corrected" values equal the
            measured ones).
    """

    stats: trap_stats.TrapStatistics
    fit_x: trap_stats.GaussianFit | None
    fit_y: trap_stats.GaussianFit | None
    confinement: ConfinementEstimate
    duration_s: float
    n_lost: int
    blur_corrected: bool

    def to_dict(self) -> dict[str, Any]:
        """Flat numbers (units in the keys; None for unavailable)."""
        s = self.stats
        out: dict[str, Any] = {
            "kind": "trap",
            "n_samples": s.n_samples,
            "n_lost_frames": self.n_lost,
            "duration_s": _f(self.duration_s),
            "frame_s": _f(s.frame_s),
            "exposure_s": _f(s.exposure_s),
            "temperature_K": _f(s.temperature_K),
            "mean_x_um": _f(s.mean_x_um),
            "mean_y_um": _f(s.mean_y_um),
            "sigma_x_um": _f(s.sigma_x_um),
            "sigma_y_um": _f(s.sigma_y_um),
            "stiffness_x_nN_per_m": _f(s.stiffness_x_nN_per_m),
            "stiffness_y_nN_per_m": _f(s.stiffness_y_nN_per_m),
            "blur_corrected": self.blur_corrected,
            "relaxation_time_x_s": _f(s.relaxation_time_x_s),
            "relaxation_time_y_s": _f(s.relaxation_time_y_s),
            "blur_factor_x": _f(s.blur_factor_x),
            "blur_factor_y": _f(s.blur_factor_y),
            "sigma_x_blur_corrected_um": _f(s.sigma_x_blur_corrected_um),
            "sigma_y_blur_corrected_um": _f(s.sigma_y_blur_corrected_um),
            "stiffness_x_blur_corrected_nN_per_m": _f(s.stiffness_x_blur_corrected_nN_per_m),
            "stiffness_y_blur_corrected_nN_per_m": _f(s.stiffness_y_blur_corrected_nN_per_m),
        }
        for axis, fit in (("x", self.fit_x), ("y", self.fit_y)):
            out[f"gaussian_sigma_{axis}_um"] = None if fit is None else _f(fit.sigma_um)
            out[f"gaussian_sigma_{axis}_err_um"] = None if fit is None else _f(fit.sigma_err_um)
            out[f"gaussian_centre_{axis}_um"] = None if fit is None else _f(fit.centre_um)
            out[f"stiffness_{axis}_gaussian_nN_per_m"] = (
                None if fit is None else _f(trap_stats.stiffness_nN_per_m(fit.sigma_um,
                                                                            s.temperature_K)))
        c = self.confinement
        out.update(
            confinement_radius_um=_f(c.radius_um),
            confinement_latency_s=_f(c.latency_s),
            confinement_max_diffusion_um2_per_s=_f(c.max_diffusion_um2_per_s),
            confinement_min_radius_nm=_f(c.min_radius_nm),
        )
        return out


def _gaussian_fit(x: FloatArray) -> trap_stats.GaussianFit | None:
    x = x[np.isfinite(x)]
    if x.size < 20 or not np.ptp(x) > 0:
        return None
    try:
        return trap_stats.fit_displacement_histogram(x, bins="auto")
    except (RuntimeError, ValueError):
        return None


def trap_summary(
    trajectory: Trajectory,
    exposure_s: float | None,
    temperature_K: float = theory.DEFAULT_TEMPERATURE_K,
    viscosity_Pa_s: float = theory.DEFAULT_VISCOSITY_PA_S,
    confinement_radius_um: float = 0.5,
    latency_s: float | None = None,
) -> TrapSummary:
    """Trap statistics of a trapped trajectory.

    Args:
        trajectory: positions on a regular grid (µm; y may be all-NaN for 1-D data).
        exposure_s: camera exposure (s) for the blur correction; None or 0 disables it.
        temperature_K, viscosity_Pa_s: for ``k_B T`` and the Stokes–Einstein radius.
        confinement_radius_um: radius of the confinement estimate (µm, paper: 0.5).
        latency_s: feedback latency of the estimate (s); default one frame (the loop's
            latency is exactly one frame).
    """
    x, y = trajectory.x_um, trajectory.y_um
    if not np.isfinite(x).sum() >= 3:
        raise ValueError("need at least 3 finite x samples")
    frame_s = trajectory.frame_s
    exp = 0.0 if exposure_s is None else float(exposure_s)
    if exp > frame_s * (1 + 1e-9):
        raise ValueError(f"exposure {exp:g} s is longer than the frame time {frame_s:g} s")
    exp = min(exp, frame_s)
    y_eff = y if trajectory.has_y else np.zeros_like(x)
    stats = trap_stats.trap_statistics(x, np.where(np.isfinite(x), y_eff, np.nan), frame_s,
                                       exposure_s=exp, temperature_K=temperature_K)
    if not trajectory.has_y:  # a 1-D table: no y statistics
        nan = math.nan
        stats = trap_stats.TrapStatistics(**{
            **stats.__dict__, "mean_y_um": nan, "sigma_y_um": nan, "stiffness_y_nN_per_m": nan,
            "relaxation_time_y_s": nan, "blur_factor_y": nan, "sigma_y_blur_corrected_um": nan,
            "stiffness_y_blur_corrected_nN_per_m": nan})
    return TrapSummary(
        stats=stats,
        fit_x=_gaussian_fit(x),
        fit_y=_gaussian_fit(y) if trajectory.has_y else None,
        confinement=confinement_estimate(confinement_radius_um, latency_s or frame_s,
                                         temperature_K, viscosity_Pa_s),
        duration_s=trajectory.duration_s,
        n_lost=trajectory.n_lost,
        blur_corrected=exp > 0,
    )


# ---------------------------------------------------------------------------------------------
# Gain sweep
# ---------------------------------------------------------------------------------------------


def longest_finite_run(x: npt.ArrayLike) -> tuple[int, int]:
    """``(start, stop)`` of the longest run of consecutive finite samples (stop exclusive)."""
    ok = np.concatenate([[False], np.isfinite(np.asarray(x, dtype=float)), [False]])
    d = np.diff(ok.astype(np.int8))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    if starts.size == 0:
        return 0, 0
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])


@dataclass(frozen=True, eq=False)
class GainPoint:
    """One gain of a sweep.

    Attributes:
        gain_V_per_um: proportional gain.
        sigma_x_um, sigma_y_um: positional RMS about the mean (µm).
        stiffness_x_nN_per_m: ``k_B T/σ_x²``.
        n_samples: finite x samples held.
        ringing_hz: PSD peak frequency (NaN without ringing; see
            :func:`~ekstretch.analysis.spectra.ringing_frequency_hz`).
        spectrum: Welch PSD of x over the longest gap-free stretch (None if < 8 samples).
    """

    gain_V_per_um: float
    sigma_x_um: float
    sigma_y_um: float
    stiffness_x_nN_per_m: float
    n_samples: int
    ringing_hz: float
    spectrum: spectra.PowerSpectrum | None


@dataclass(frozen=True, eq=False)
class SweepSummary:
    """A gain sweep (Fig. 4).

    Attributes:
        points: per gain, ascending.
        fit: the paper's gain-sweep fit over the gains with a spectrum (None if < 2).
        fit_error: why there is no fit.
        voltage_V: stretching voltage of the sweep (NaN if unknown).
        nperseg: Welch segment length (samples).
    """

    points: tuple[GainPoint, ...]
    fit: spectra.GainSweepFit | None
    fit_error: str | None
    voltage_V: float
    nperseg: int

    @property
    def fitted_points(self) -> tuple[GainPoint, ...]:
        """The points that entered the fit (those with a spectrum), in fit order."""
        return tuple(p for p in self.points if p.spectrum is not None)

    def to_dict(self) -> dict[str, Any]:
        """Per-gain table plus the fit (units in the keys)."""
        rows = []
        fitted = {p.gain_V_per_um: i for i, p in enumerate(self.fitted_points)}
        for p in self.points:
            row: dict[str, Any] = {
                "gain_V_per_um": _f(p.gain_V_per_um),
                "sigma_x_um": _f(p.sigma_x_um),
                "sigma_y_um": _f(p.sigma_y_um),
                "stiffness_x_nN_per_m": _f(p.stiffness_x_nN_per_m),
                "n_samples": p.n_samples,
                "ringing_hz": _f(p.ringing_hz),
                "gamma_eff_per_s": None,
                "gamma_eff_err_per_s": None,
                "omega0_rad_per_s": None,
            }
            if self.fit is not None and p.gain_V_per_um in fitted:
                i = fitted[p.gain_V_per_um]
                row.update(gamma_eff_per_s=_f(self.fit.gamma_eff_per_s[i]),
                           gamma_eff_err_per_s=_f(self.fit.gamma_eff_err_per_s[i]),
                           omega0_rad_per_s=_f(self.fit.omega0_rad_per_s[i]))
            rows.append(row)
        good = [p for p in self.points if math.isfinite(p.sigma_x_um)]
        best = min(good, key=lambda p: p.sigma_x_um) if good else None
        out: dict[str, Any] = {
            "kind": "sweep",
            "voltage_V": _f(self.voltage_V),
            "n_gains": len(self.points),
            "best_gain_V_per_um": None if best is None else _f(best.gain_V_per_um),
            "best_sigma_x_um": None if best is None else _f(best.sigma_x_um),
            "gains": rows,
            "fit_error": self.fit_error,
        }
        f = self.fit
        out.update(
            instability_gain_V_per_um=None if f is None else _f(f.instability_gain_V_per_um),
            instability_gain_err_V_per_um=None if f is None
            else _f(f.instability_gain_err_V_per_um),
            gamma_eff_slope_per_s_per_V_per_um=None if f is None
            else _f(f.slope_per_s_per_V_per_um),
            gamma_eff_intercept_per_s=None if f is None else _f(f.intercept_per_s),
            reference_gain_V_per_um=None if f is None
            else _f(f.gains_V_per_um[f.reference_index]),
            reference_amplitude=None if f is None else _f(f.reference.amplitude),
            reference_natural_frequency_hz=None if f is None
            else _f(f.reference.natural_frequency_hz),
        )
        return out


def sweep_summary(
    held: Mapping[float, Trajectory],
    nperseg: int = 256,
    f_min_hz: float | None = None,
    f_max_hz: float | None = None,
    voltage_V: float = math.nan,
    temperature_K: float = theory.DEFAULT_TEMPERATURE_K,
) -> SweepSummary:
    """Per-gain statistics and the paper's fit of the x spectra.

    Args:
        held: gain (V/µm) → trapped trajectory.
        nperseg: Welch segment length (capped at each gap-free stretch's length).
        f_min_hz, f_max_hz: frequency band of the oscillator fits (default all bins > 0).
        voltage_V: recorded with the result.
        temperature_K: for the stiffness.
    """
    points = []
    for g in sorted(held):
        tr = held[g]
        x = tr.x_um
        n = int(np.isfinite(x).sum())
        a, b = longest_finite_run(x)
        seg = x[a:b]
        spec = spectra.psd_welch(seg, tr.frame_s, nperseg) if seg.size >= 8 else None
        sx = trap_stats.positional_rms_um(x)
        try:
            ring = spectra.ringing_frequency_hz(seg, tr.frame_s, min(nperseg, seg.size)) \
                if seg.size >= 64 else math.nan
        except ValueError:
            ring = math.nan
        points.append(GainPoint(
            gain_V_per_um=float(g), sigma_x_um=sx,
            sigma_y_um=trap_stats.positional_rms_um(tr.y_um) if tr.has_y else math.nan,
            stiffness_x_nN_per_m=float(trap_stats.stiffness_nN_per_m(sx, temperature_K)),
            n_samples=n, ringing_hz=ring, spectrum=spec,
        ))
    fit_pts = [p for p in points if p.spectrum is not None and p.gain_V_per_um > 0]
    fit, err = None, None
    if len({p.gain_V_per_um for p in fit_pts}) < 2:
        err = "need spectra at two or more distinct positive gains"
    else:
        try:
            fit = spectra.fit_gain_sweep([p.spectrum for p in fit_pts],  # type: ignore[misc]
                                         [p.gain_V_per_um for p in fit_pts], f_min_hz, f_max_hz)
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
            err = f"gain-sweep fit failed: {exc}"
    return SweepSummary(tuple(points), fit, err, float(voltage_V), int(nperseg))


# ---------------------------------------------------------------------------------------------
# Stretching
# ---------------------------------------------------------------------------------------------


def molecule_profile(
    image: npt.ArrayLike,
    seed_xy_px: tuple[float, float] | None = None,
    threshold_sigma: float = 5.0,
    pad_px: int = 3,
    smooth_px: float = 1.0,
) -> tuple[FloatArray, tuple[int, int, int, int]]:
    """Intensity profile along x of the molecule in an ROI image.

    The background (median) is subtracted and the molecule found as the density cluster of
    pixels above ``median + threshold_sigma × robust σ`` of a lightly smoothed copy
    (Gaussian ``smooth_px``), grown from the bright pixel nearest ``seed_xy_px`` (col, row;
    default the image centre) — the tracker's own algorithm
    (:func:`ekstretch.tracking.cluster.cluster_frame`). The cluster's bounding box, padded by
    ``pad_px`` (to hold the PSF wings), is the crop; the profile is the sum over its rows of
    the background-subtracted image, per column.

    Returns:
        ``(profile, (col0, row0, width, height))``; an empty profile when no molecule is found.
    """
    from scipy.ndimage import gaussian_filter

    from ekstretch.tracking.cluster import cluster_frame
    from ekstretch.tracking.threshold import background_stats

    img = np.asarray(image, dtype=float)
    if img.ndim != 2:
        raise ValueError("image must be 2-D")
    bg = background_stats(img)
    sub = img - bg.median
    smooth = gaussian_filter(sub, smooth_px) if smooth_px > 0 else sub
    sm_stats = background_stats(smooth)
    thr = sm_stats.median + threshold_sigma * sm_stats.sigma
    h, w = img.shape
    seed = seed_xy_px if seed_xy_px is not None else (w / 2.0, h / 2.0)
    pix = cluster_frame(smooth, thr, seed)
    if len(pix) == 0:
        return np.zeros(0), (0, 0, 0, 0)
    r0 = max(int(pix[:, 0].min()) - pad_px, 0)
    r1 = min(int(pix[:, 0].max()) + pad_px + 1, h)
    c0 = max(int(pix[:, 1].min()) - pad_px, 0)
    c1 = min(int(pix[:, 1].max()) + pad_px + 1, w)
    return sub[r0:r1, c0:c1].sum(axis=0), (c0, r0, c1 - c0, r1 - r0)


def _contour_in_window(x: FloatArray, seg_len: FloatArray, lo: float, hi: float) -> float:
    """Contour (µm) of a polyline whose segments spread their length uniformly over their
    x-projection, lying in ``lo ≤ x ≤ hi``."""
    a, b = np.minimum(x[:-1], x[1:]), np.maximum(x[:-1], x[1:])
    span = b - a
    overlap = np.clip(np.minimum(b, hi) - np.maximum(a, lo), 0.0, None)
    point = span < 1e-9
    frac = np.where(point, ((a >= lo) & (a <= hi)).astype(float),
                    overlap / np.where(point, 1.0, span))
    return float(np.dot(frac, seg_len))


def chain_conformation(
    nodes_um: npt.ArrayLike,
    contour_um: float | None = None,
    coiled_max_extension_um: float = 3.0,
    coiled_max_fraction_of_contour: float = 0.15,
    fold_min_um: float = 2.5,
    end_window_um: float = 1.5,
    min_end_excess_fraction: float = 0.05,
) -> str:
    """Ground-truth conformation of a chain from its node positions (geometric rule).

    Used to check the image-based classifier against the twin. ``nodes_um`` (N, 2|3) are the
    chain's beads in contour order; x is the stretching axis. ``contour_um`` is the chain's
    contour ``L``, shared equally by its segments (a bead-spring chain: a compressed spring
    still holds ``L/(N − 1)`` of contour, coiled below the spring's resolution); None takes
    the polyline length (a chain resolved finely enough to be straight between nodes).
    In order:

    1. ``coiled``: projected extension ``E = max x − min x`` below ``coiled_max_extension_um``
       or below ``coiled_max_fraction_of_contour × L``;
    2. ``folded``: both ends on the same side of the centre of mass in x (the paper's
       definition), or, with the chain oriented so its first end is the left one, an end lying
       at least ``fold_min_um`` inside the extent (the contour runs past it and folds back);
    3. ``kinked``: both ends at the tips but the contour runs backwards by ≥ ``fold_min_um``
       somewhere (largest drawdown of x along the contour) — a fold in the middle;
    4. ends: the contour within ``end_window_um`` of a tip minus ``end_window_um`` (what a
       straight strand would hold there) is the end's stored excess; an end is coiled when the
       excess is ≥ ``min_end_excess_fraction × L``. Both ends → ``dumbbell``, one →
       ``half-dumbbell``, none → ``extended``.
    """
    nodes = np.asarray(nodes_um, dtype=float)
    if nodes.ndim != 2 or nodes.shape[0] < 3:
        raise ValueError("nodes_um must be (N >= 3, dims)")
    x = nodes[:, 0]
    seg = np.linalg.norm(np.diff(nodes, axis=0), axis=1)
    if contour_um is not None:
        if not contour_um > 0:
            raise ValueError("contour_um must be > 0")
        seg = np.full(seg.size, contour_um / seg.size)
    contour = float(seg.sum())
    lo, hi = float(x.min()), float(x.max())
    extent = hi - lo
    if extent < coiled_max_extension_um or extent < coiled_max_fraction_of_contour * contour:
        return "coiled"
    com = float(x.mean())
    if (x[0] - com) * (x[-1] - com) > 0:
        return "folded"
    if x[0] > x[-1]:
        x, seg = x[::-1].copy(), seg[::-1].copy()
    if x[0] - lo >= fold_min_um or hi - x[-1] >= fold_min_um:
        return "folded"
    if float(np.max(np.maximum.accumulate(x) - x)) >= fold_min_um:
        return "kinked"
    w = end_window_um
    n_coiled = sum(
        _contour_in_window(x, seg, a, b) - w >= min_end_excess_fraction * contour
        for a, b in ((lo, lo + w), (hi - w, hi))
    )
    return ("extended", "half-dumbbell", "dumbbell")[n_coiled]


@dataclass(frozen=True, eq=False)
class MoleculeAnalysis:
    """One stretched molecule.

    Attributes:
        molecule_id, outcome, flags: from ``molecules.parquet``.
        t_s: time since field-on (s); extension_um, x_um: per frame (µm).
        final_extension_um, max_extension_um: median of the last 1 s; maximum.
        extension_time_s: first time the extension reaches 90 % of the final one (NaN: never).
        conformation_index: frame at which the conformation was classified (first reaching
            ``conformation_fraction`` × final; None if never or no video).
        conformation: label (None if not classified); features: its features.
        profile: the profile classified (empty if none).
        truth: ``true_*`` columns of the molecule's row (twin only).
    """

    molecule_id: int
    outcome: str
    flags: str
    t_s: FloatArray
    extension_um: FloatArray
    x_um: FloatArray
    final_extension_um: float
    max_extension_um: float
    extension_time_s: float
    conformation_index: int | None
    conformation: str | None
    features: stretching.ConformationFeatures | None = field(default=None, repr=False)
    profile: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)
    truth: dict[str, Any] = field(default_factory=dict)

    @property
    def clean(self) -> bool:
        """Fully stretched, intact and unperturbed (outcome ``stretched``, no flags)."""
        return self.outcome == "stretched" and not self.flags


def first_reach_index(t_s: FloatArray, extension_um: FloatArray, level_um: float) -> int | None:
    """First index with ``t ≥ 0`` and extension ≥ ``level_um`` (None if never)."""
    ok = (t_s >= 0) & np.isfinite(extension_um) & (extension_um >= level_um)
    idx = np.flatnonzero(ok)
    return int(idx[0]) if idx.size else None


def analyze_molecule(
    t_s: npt.ArrayLike,
    extension_um: npt.ArrayLike,
    x_um: npt.ArrayLike | None = None,
    frame_at: Any = None,
    pixel_um: float = 0.183,
    seed_px_at: Any = None,
    conformation_fraction: float = 0.5,
    extension_fraction: float = 0.9,
    molecule_id: int = 0,
    outcome: str = "stretched",
    flags: str = "",
    truth: Mapping[str, Any] | None = None,
) -> MoleculeAnalysis:
    """Extension statistics and conformation of one molecule.

    Args:
        t_s: time since field-on (s), strictly increasing; extension_um: per sample (µm).
        x_um: centre-of-mass x (µm) per sample (kept for figures).
        frame_at: callable ``index → image`` (the ROI image of that sample), or None to skip
            the conformation.
        pixel_um: pixel size of the images (µm).
        seed_px_at: callable ``index → (col, row)`` of the molecule in that image (None: image
            centre).
        conformation_fraction: classify at the first sample reaching this fraction of the
            final extension.
        extension_fraction: threshold of the extension time (0.9 = the usual definition).
    """
    t = np.asarray(t_s, dtype=float)
    ext = np.asarray(extension_um, dtype=float)
    x = np.full_like(t, np.nan) if x_um is None else np.asarray(x_um, dtype=float)
    ok = np.isfinite(ext)
    final = stretching.final_extension_um(t, ext) if ok.any() else math.nan
    etime = stretching.extension_time_s(t[ok], ext[ok], extension_fraction) \
        if ok.sum() > 3 else math.nan
    k = first_reach_index(t, ext, conformation_fraction * final) \
        if math.isfinite(final) and final > 0 else None
    label, feats, prof = None, None, np.zeros(0)
    if k is not None and frame_at is not None:
        seed = seed_px_at(k) if seed_px_at is not None else None
        prof, _ = molecule_profile(frame_at(k), seed)
        if prof.size and prof.max() > 0:
            try:
                res = stretching.classify_conformation(prof, pixel_um)
                label, feats = res.label, res.features
            except ValueError:
                label = None
    return MoleculeAnalysis(
        molecule_id=int(molecule_id), outcome=str(outcome), flags=str(flags or ""),
        t_s=t, extension_um=ext, x_um=x, final_extension_um=final,
        max_extension_um=float(np.max(ext[ok])) if ok.any() else math.nan,
        extension_time_s=etime, conformation_index=k, conformation=label, features=feats,
        profile=prof, truth=dict(truth or {}),
    )


@dataclass(frozen=True, eq=False)
class StretchSummary:
    """A stretch run (Fig. 5).

    Attributes:
        molecules: per recorded molecule, in recording order.
        n_in_table: rows of ``molecules.parquet`` (incl. molecules without a recording).
        extension_time_histogram: of the clean molecules' extension times (s).
        run_duration_s: span from the first field-on to the last one (s; NaN for < 2).
        conformation_fraction: where the conformation was classified.
    """

    molecules: tuple[MoleculeAnalysis, ...]
    n_in_table: int
    extension_time_histogram: stretching.Histogram
    run_duration_s: float
    conformation_fraction: float
    t_start_s: tuple[float, ...] = ()

    @property
    def clean(self) -> tuple[MoleculeAnalysis, ...]:
        """Molecules fully stretched, intact and unperturbed."""
        return tuple(m for m in self.molecules if m.clean)

    def conformation_counts(self, clean_only: bool = True) -> dict[str, int]:
        """Counts per label (all labels of the classifier, plus ``unclassified``)."""
        mols = self.clean if clean_only else self.molecules
        counts: dict[str, int] = {c: 0 for c in stretching.CONFORMATIONS}
        counts["unclassified"] = 0
        for m in mols:
            counts[m.conformation or "unclassified"] += 1
        return counts

    def to_dict(self) -> dict[str, Any]:
        """Flat numbers (units in the keys)."""
        clean = self.clean
        et = np.array([m.extension_time_s for m in clean], dtype=float)
        fe = np.array([m.final_extension_um for m in clean], dtype=float)
        outcomes: dict[str, int] = {}
        for m in self.molecules:
            outcomes[m.outcome] = outcomes.get(m.outcome, 0) + 1
        done = [m for m in self.molecules if m.outcome == "stretched"]
        n_done = len(done)
        me = np.array([m.max_extension_um for m in done], dtype=float)
        out: dict[str, Any] = {
            "kind": "stretch",
            "molecules_in_table": self.n_in_table,
            "molecules_recorded": len(self.molecules),
            "molecules_clean": len(clean),
            "intact_unperturbed_fraction": _f(len(clean) / n_done) if n_done else None,
            "outcomes": outcomes,
            "median_extension_time_s": _f(np.nanmedian(et)) if np.isfinite(et).any() else None,
            "mean_extension_time_s": _f(np.nanmean(et)) if np.isfinite(et).any() else None,
            "extension_time_never_reached": int((~np.isfinite(et)).sum()),
            "median_final_extension_um": _f(np.nanmedian(fe)) if np.isfinite(fe).any()
            else None,
            "median_max_extension_um": _f(np.nanmedian(me)) if np.isfinite(me).any()
            else None,
            "run_duration_s": _f(self.run_duration_s),
            "seconds_per_molecule": _f(self.run_duration_s / (len(self.molecules) - 1))
            if len(self.molecules) > 1 else None,
            "conformation_fraction": self.conformation_fraction,
            "conformation_counts": self.conformation_counts(clean_only=True),
            "conformation_counts_all": self.conformation_counts(clean_only=False),
        }
        by_label: dict[str, float | None] = {}
        for label in stretching.CONFORMATIONS:
            v = [m.extension_time_s for m in clean if m.conformation == label]
            v = [x for x in v if math.isfinite(x)]
            by_label[label] = _f(np.median(v)) if v else None
        out["median_extension_time_by_conformation_s"] = by_label
        out.update(_truth_checks(self.molecules))
        return out


def _truth_checks(mols: Sequence[MoleculeAnalysis]) -> dict[str, Any]:
    """Flags against the twin's ground truth (``true_broken``, ``true_perturbed``)."""
    out: dict[str, Any] = {}
    for name, col in (("broken", "true_broken"), ("perturbed", "true_perturbed")):
        pairs = [(name in m.flags.split(","), bool(m.truth[col])) for m in mols
                 if col in m.truth and m.truth[col] is not None
                 and not (isinstance(m.truth[col], float) and math.isnan(m.truth[col]))]
        if pairs:
            out[f"{name}_true_count"] = sum(t for _, t in pairs)
            out[f"{name}_flagged_count"] = sum(f for f, _ in pairs)
            out[f"{name}_flag_agreement"] = _f(sum(f == t for f, t in pairs) / len(pairs))
    return out


def stretch_summary(
    molecules: Sequence[MoleculeAnalysis],
    n_in_table: int | None = None,
    t_start_s: Sequence[float] = (),
    conformation_fraction: float = 0.5,
) -> StretchSummary:
    """Combine per-molecule analyses (extension-time histogram over the clean molecules)."""
    clean_times = [m.extension_time_s for m in molecules if m.clean]
    hist = stretching.histogram(clean_times, bins="auto") if any(
        math.isfinite(v) for v in clean_times) else stretching.histogram([], bins=1)
    ts = np.array([v for v in t_start_s if math.isfinite(v)], dtype=float)
    duration = float(ts.max() - ts.min()) if ts.size > 1 else math.nan
    return StretchSummary(
        molecules=tuple(molecules),
        n_in_table=len(molecules) if n_in_table is None else int(n_in_table),
        extension_time_histogram=hist,
        run_duration_s=duration,
        conformation_fraction=float(conformation_fraction),
        t_start_s=tuple(float(v) for v in t_start_s),
    )


def _seed_function(ds: StretchDataset, traj: Any) -> Any:
    """index → (col, row) of the molecule in its ROI image, from x/y and the calibration."""
    if ds.stagnation_px is None or not {"roi_x0_px", "roi_y0_px", "y_um"} <= set(traj.columns):
        return None
    sx, sy = ds.stagnation_px
    x = traj["x_um"].to_numpy(float)
    y = traj["y_um"].to_numpy(float)
    x0 = traj["roi_x0_px"].to_numpy(float)
    y0 = traj["roi_y0_px"].to_numpy(float)

    def seed(k: int) -> tuple[float, float] | None:
        if not (math.isfinite(x[k]) and math.isfinite(y[k])):
            return None
        return (sx + x[k] / ds.pixel_um - x0[k], sy + y[k] / ds.pixel_um - y0[k])

    return seed


def _analyze_loaded(ds: StretchDataset, m: MoleculeData, conformation_fraction: float,
                    classify: bool) -> MoleculeAnalysis:
    traj = m.trajectory.sort_values("t_s")
    t_abs = traj["t_s"].to_numpy(float)
    t_on = m.row.get("t_start_s")
    if t_on is None or not math.isfinite(float(t_on)):
        phase = traj["state"].to_numpy() if "state" in traj.columns else np.array(["stretch"])
        t_on = t_abs[int(np.flatnonzero(phase == "stretch")[0])] if (phase == "stretch").any() \
            else t_abs[0]
    t = t_abs - float(t_on)
    n_frames = len(traj)
    frame_at = None
    if classify and m.video_path.exists():
        def frame_at(k: int) -> np.ndarray:
            return m.frames([int(k)])[0]
    truth = {k: v for k, v in m.row.items() if str(k).startswith("true_")}
    flags = m.row.get("flags")
    return analyze_molecule(
        t, traj["extension_um"].to_numpy(float), traj["x_um"].to_numpy(float),
        frame_at=frame_at if n_frames else None, pixel_um=ds.pixel_um,
        seed_px_at=_seed_function(ds, traj.reset_index(drop=True)),
        conformation_fraction=conformation_fraction, molecule_id=m.molecule_id,
        outcome=str(m.row.get("outcome", "stretched")),
        flags=flags if isinstance(flags, str) else "",
        truth=truth,
    )


def analyze_stretch(
    ds: StretchDataset,
    conformation_fraction: float = 0.5,
    classify: bool = True,
    progress: bool = True,
) -> StretchSummary:
    """Analyse every recorded molecule of a stretch run (one video frame read per molecule).

    Args:
        ds: the loaded run.
        conformation_fraction: classify when the extension first reaches this fraction of
            its final value.
        classify: read the videos and classify conformations.
        progress: tqdm bar over the molecules.
    """
    mols = [_analyze_loaded(ds, m, conformation_fraction, classify)
            for m in ds.iter_molecules(progress)]
    t_start: np.ndarray | list[float] = (ds.molecules["t_start_s"].to_numpy(float)
                                         if "t_start_s" in ds.molecules else [])
    return stretch_summary(mols, len(ds.molecules), list(t_start), conformation_fraction)


# ---------------------------------------------------------------------------------------------
# Dispatch
# ---------------------------------------------------------------------------------------------


def analyze(
    ds: Dataset,
    *,
    confinement_radius_um: float = 0.5,
    latency_s: float | None = None,
    nperseg: int = 256,
    conformation_fraction: float = 0.5,
    classify: bool = True,
    progress: bool = True,
) -> TrapSummary | SweepSummary | StretchSummary:
    """The summary of any loaded dataset (trap and plain tables → :class:`TrapSummary`)."""
    if isinstance(ds, TrapDataset):
        return trap_summary(ds.held, ds.exposure_s, ds.temperature_K, ds.viscosity_Pa_s,
                            confinement_radius_um, latency_s)
    if isinstance(ds, TableDataset):
        return trap_summary(ds.trajectory, ds.exposure_s, ds.temperature_K, ds.viscosity_Pa_s,
                            confinement_radius_um, latency_s)
    if isinstance(ds, SweepDataset):
        return sweep_summary(ds.held, nperseg, voltage_V=ds.voltage_V,
                             temperature_K=ds.temperature_K)
    if isinstance(ds, StretchDataset):
        return analyze_stretch(ds, conformation_fraction, classify, progress)
    raise TypeError(f"not a dataset: {type(ds).__name__}")
