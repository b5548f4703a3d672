"""Stretching trajectories (final extension, extension time) and conformation classification.

Times in s (``t = 0`` when the stretching voltage is switched on), extensions and positions in
µm. All functions are pure.

Conformations (Perkins, Smith & Chu 1997) are classified from a 1-D intensity profile along
the molecule's long axis (intensity summed across it) by decomposing the profile into a
*single-strand level* and an *excess* over it — where extra contour is stored:

* ``coiled``: projected extension below ``coiled_max_extension_um`` (or below
  ``coiled_max_fraction_of_contour`` of the contour expected from the total intensity);
* ``dumbbell``: compact excess (a coiled end) at both ends;
* ``half-dumbbell``: compact excess at one end only;
* ``folded``: a wide excess at an end — a section of strand doubled back, i.e. a plateau at
  about twice the single-strand level extending ``≥ fold_min_width_um``;
* ``kinked``: excess concentrated in the middle third (a fold in the middle);
* ``extended``: no significant excess anywhere (uniformly stretched).

A fold shorter than ``fold_min_width_um`` is optically indistinguishable from a coiled end and
is reported as ``half-dumbbell``. See :class:`ConformationThresholds` and
:func:`classify_conformation` for the exact features and rules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.special import ndtr

__all__ = [
    "CONFORMATIONS",
    "AlignedTrajectory",
    "Conformation",
    "ConformationFeatures",
    "ConformationResult",
    "ConformationThresholds",
    "Histogram",
    "align_at_field_on",
    "classify_conformation",
    "extension_time_s",
    "final_extension_um",
    "histogram",
    "render_chain_profile",
]

FloatArray = npt.NDArray[np.float64]
Conformation = Literal["coiled", "dumbbell", "half-dumbbell", "folded", "kinked", "extended"]
CONFORMATIONS: tuple[Conformation, ...] = (
    "coiled",
    "dumbbell",
    "half-dumbbell",
    "folded",
    "kinked",
    "extended",
)


def _pair(t_s: npt.ArrayLike, values: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(values, dtype=float)
    if t.ndim != 1 or t.shape != v.shape:
        raise ValueError("t_s and the values must be 1-D arrays of the same length")
    if t.size > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("t_s must be strictly increasing")
    return t, v


# ---------------------------------------------------------------------------------------------
# Trajectories
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class AlignedTrajectory:
    """A trajectory with time measured from field-on.

    Attributes:
        t_s: time since the stretching field was switched on (negative before).
        extension_um: the extension samples (unchanged).
        field_on_index: index of the first field-on sample (its ``t_s`` is 0).
    """

    t_s: FloatArray
    extension_um: FloatArray
    field_on_index: int


def align_at_field_on(
    t_s: npt.ArrayLike, extension_um: npt.ArrayLike, phase: npt.ArrayLike, on: object = "stretch"
) -> AlignedTrajectory:
    """Shift time so that ``t = 0`` at the first sample whose ``phase`` equals ``on``.

    ``phase`` holds one label per sample (e.g. protocol phase names, or booleans "field on"
    with ``on=True``); the field-on sample is the first one labelled ``on`` (the start of the
    first run of ``on``). Raises ``ValueError`` if no sample is labelled ``on``.
    """
    t, ext = _pair(t_s, extension_um)
    ph = np.asarray(phase)
    if ph.shape != t.shape:
        raise ValueError("phase must have one label per sample")
    hits = np.flatnonzero(ph == on)
    if hits.size == 0:
        raise ValueError(f"no sample has phase {on!r}")
    i = int(hits[0])
    return AlignedTrajectory(t - t[i], ext, i)


def final_extension_um(
    t_s: npt.ArrayLike, extension_um: npt.ArrayLike, window_s: float = 1.0
) -> float:
    """Median extension (µm) over the last ``window_s`` of the trajectory (NaN ignored).

    Only samples at ``t ≥ 0`` (field on) count; NaN if there are none in the window.
    """
    t, ext = _pair(t_s, extension_um)
    if not window_s > 0:
        raise ValueError("window_s must be > 0")
    if t.size == 0:
        return math.nan
    sel = (t >= t[-1] - window_s) & (t >= 0) & np.isfinite(ext)
    return float(np.median(ext[sel])) if sel.any() else math.nan


def extension_time_s(
    t_s: npt.ArrayLike,
    extension_um: npt.ArrayLike,
    fraction: float = 0.9,
    final_window_s: float = 1.0,
) -> float:
    """Time (s after field-on) at which the extension first reaches ``fraction`` × final.

    The final extension is :func:`final_extension_um` with ``final_window_s``. The crossing is
    interpolated linearly between the last sample below and the first sample at or above the
    threshold (if the first field-on sample is already above it, its time is returned). NaN if
    the threshold is never reached after ``t = 0`` or the final extension is not positive.
    """
    t, ext = _pair(t_s, extension_um)
    if not fraction > 0:
        raise ValueError("fraction must be > 0")
    final = final_extension_um(t, ext, final_window_s)
    if not (np.isfinite(final) and final > 0):
        return math.nan
    level = fraction * final
    keep = (t >= 0) & np.isfinite(ext)
    tt, ee = t[keep], ext[keep]
    above = np.flatnonzero(ee >= level)
    if above.size == 0:
        return math.nan
    k = int(above[0])
    if k == 0:
        return float(tt[0])
    t0, t1, e0, e1 = tt[k - 1], tt[k], ee[k - 1], ee[k]
    return float(t0 + (level - e0) * (t1 - t0) / (e1 - e0))


@dataclass(frozen=True, eq=False)
class Histogram:
    """Counts of finite values.

    Attributes:
        edges: bin edges (len ``n_bins + 1``, units of the values).
        counts: counts per bin.
        centres: bin centres.
        n_used: finite values counted; n_dropped: NaN/inf values left out (e.g. molecules
            that never reached the extension threshold).
    """

    edges: FloatArray
    counts: npt.NDArray[np.int64]
    centres: FloatArray
    n_used: int
    n_dropped: int


def histogram(
    values: npt.ArrayLike,
    bins: int | str | npt.ArrayLike = "auto",
    range_: tuple[float, float] | None = None,
) -> Histogram:
    """Histogram of the finite ``values`` (e.g. extension times in s), NaN counted apart."""
    v = np.asarray(values, dtype=float).ravel()
    ok = np.isfinite(v)
    counts, edges = np.histogram(v[ok], bins=bins, range=range_)
    return Histogram(
        edges=edges,
        counts=counts.astype(np.int64),
        centres=0.5 * (edges[:-1] + edges[1:]),
        n_used=int(ok.sum()),
        n_dropped=int((~ok).sum()),
    )


# ---------------------------------------------------------------------------------------------
# Synthetic profiles (public so users can test the classifier on known shapes)
# ---------------------------------------------------------------------------------------------


def _g(z: FloatArray) -> FloatArray:
    """Antiderivative of the standard normal CDF: ``z Φ(z) + φ(z)``."""
    return z * ndtr(z) + np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)


def render_chain_profile(
    nodes_um: npt.ArrayLike,
    pixel_um: float,
    psf_sigma_um: float,
    intensity_per_um: float = 1.0,
    pad_um: float | None = None,
) -> FloatArray:
    """Render a chain polyline to a 1-D intensity profile along x (exact pixel integrals).

    Each segment between consecutive nodes carries ``intensity_per_um × (its contour length)``
    spread uniformly over its projection on x (a segment with no x extent is a point
    source), blurred by a Gaussian PSF of ``psf_sigma_um`` and integrated over pixels of
    ``pixel_um``. ``nodes_um`` has shape ``(N,)`` (x only, straight chain) or ``(N, 2|3)``.
    The pixel grid starts at ``min(x) − pad_um`` (default ``3 × psf_sigma_um``) and covers
    ``max(x) + pad_um``. Coiled ends are modelled by nodes that wander in y or z at nearly
    constant x; a fold by nodes that go back along x.
    """
    nodes = np.asarray(nodes_um, dtype=float)
    if nodes.ndim == 1:
        nodes = nodes[:, None]
    if nodes.ndim != 2 or nodes.shape[0] < 2:
        raise ValueError("nodes_um must hold at least 2 nodes, shape (N,) or (N, dims)")
    if not (pixel_um > 0 and psf_sigma_um > 0):
        raise ValueError("pixel_um and psf_sigma_um must be > 0")
    pad = 3.0 * psf_sigma_um if pad_um is None else pad_um
    x = nodes[:, 0]
    lo = x.min() - pad
    n_px = int(math.ceil((x.max() + pad - lo) / pixel_um))
    edges = lo + pixel_um * np.arange(n_px + 1)
    p0, p1 = edges[:-1, None], edges[1:, None]
    ell = np.linalg.norm(np.diff(nodes, axis=0), axis=1) * intensity_per_um
    u0 = np.minimum(x[:-1], x[1:])[None, :]
    u1 = np.maximum(x[:-1], x[1:])[None, :]
    dx = u1 - u0
    s = psf_sigma_um
    point = dx < 1e-9
    safe_dx = np.where(point, 1.0, dx)
    spread = (
        s
        / safe_dx
        * (_g((p1 - u0) / s) - _g((p1 - u1) / s) - _g((p0 - u0) / s) + _g((p0 - u1) / s))
    )
    at_point = ndtr((p1 - u0) / s) - ndtr((p0 - u0) / s)
    frac = np.where(point, at_point, spread)
    return np.asarray(frac @ ell, dtype=float)


# ---------------------------------------------------------------------------------------------
# Conformation classifier
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ConformationThresholds:
    """Configurable thresholds of :func:`classify_conformation` (defaults for YOYO-DNA).

    Attributes:
        edge_fraction: profile ends below ``edge_fraction × max`` are trimmed (background).
        coiled_max_extension_um: projected extension below this is ``coiled`` (µm).
        coiled_max_fraction_of_contour: with a contour calibration, extension below this
            fraction of the expected contour is ``coiled``.
        excess_margin: excess is intensity above ``(1 + margin) × single-strand level``; the
            margin rejects noise (a doubled strand is at ``2 ×``, well above ``1.3 ×``).
        min_excess_fraction: a region holds significant excess above this fraction of the
            total intensity.
        fold_min_width_um: effective width (``∫excess / max excess``) above which an end's
            excess is a doubled-strand plateau (fold) rather than a coiled end (blob). A coiled
            end imaged with a diffraction-limited PSF is ``≲ 2 µm`` wide.
    """

    edge_fraction: float = 0.02
    coiled_max_extension_um: float = 3.0
    coiled_max_fraction_of_contour: float = 0.15
    excess_margin: float = 0.3
    min_excess_fraction: float = 0.03
    fold_min_width_um: float = 2.5


@dataclass(frozen=True)
class ConformationFeatures:
    """Features of an intensity profile (fractions are of the total intensity).

    Attributes:
        extension_um: projected extension (µm): distance between the outermost points where
            the profile crosses half the single-strand level — for a uniformly stained strand
            blurred by a symmetric PSF exactly its end-to-end projection.
        extension_over_contour: extension / (total intensity × contour per intensity); NaN
            without a contour calibration.
        fraction_left, fraction_middle, fraction_right: intensity in the outer and middle
            thirds of the extent (uniform chain: 1/3 each).
        end_asymmetry: ``|f_left − f_right|/(f_left + f_right)``, 0 symmetric … 1.
        single_strand_level: median of the trimmed profile (intensity per pixel).
        excess_left, excess_middle, excess_right: excess fractions per third. The excess
            (intensity above ``(1 + excess_margin) × level``) is split into contiguous runs and
            each run is assigned whole to the third containing its centroid.
        excess_width_left_um, excess_width_middle_um, excess_width_right_um: effective width
            ``∫e/max e`` of the widest run per third (µm; 0 where there is none).
    """

    extension_um: float
    extension_over_contour: float
    fraction_left: float
    fraction_middle: float
    fraction_right: float
    end_asymmetry: float
    single_strand_level: float
    excess_left: float
    excess_middle: float
    excess_right: float
    excess_width_left_um: float
    excess_width_middle_um: float
    excess_width_right_um: float


@dataclass(frozen=True)
class ConformationResult:
    """Label and the features it was decided from."""

    label: Conformation
    features: ConformationFeatures = field(repr=False)


def _thirds_of_cumulative(p: FloatArray) -> tuple[float, float, float]:
    """Intensity in the thirds of the extent, splitting boundary pixels linearly."""
    cum = np.concatenate([[0.0], np.cumsum(p)])
    pos = np.arange(cum.size, dtype=float)
    n = float(p.size)
    c1, c2 = np.interp([n / 3.0, 2.0 * n / 3.0], pos, cum)
    total = cum[-1]
    return c1 / total, (c2 - c1) / total, (total - c2) / total


def _excess_runs(excess: FloatArray) -> list[tuple[float, float, float]]:
    """Contiguous runs of positive excess: (mass, effective width ∫e/max e in pixels,
    centroid in pixels from the profile's left edge)."""
    pos = np.concatenate([[False], excess > 0, [False]])
    starts = np.flatnonzero(pos[1:] & ~pos[:-1])
    stops = np.flatnonzero(~pos[1:] & pos[:-1])
    runs = []
    for a, b in zip(starts, stops, strict=True):
        e = excess[a:b]
        mass = float(e.sum())
        centroid = float(np.dot(np.arange(a, b) + 0.5, e) / mass)
        runs.append((mass, mass / float(e.max()), centroid))
    return runs


def _half_level_extension_px(p: FloatArray, half: float) -> float:
    """Distance (pixels) between the outermost crossings of ``half`` (linear interpolation
    between pixel centres; the trimmed profile's outer edges if it starts above ``half``)."""
    idx = np.flatnonzero(p >= half)
    i, j = int(idx[0]), int(idx[-1])
    left = 0.0 if i == 0 else (i - 0.5) + (half - p[i - 1]) / (p[i] - p[i - 1])
    n = p.size
    right = float(n) if j == n - 1 else (j + 0.5) + (p[j] - half) / (p[j] - p[j + 1])
    return right - left


def classify_conformation(
    profile: npt.ArrayLike,
    pixel_um: float,
    contour_um_per_intensity: float | None = None,
    thresholds: ConformationThresholds | None = None,
) -> ConformationResult:
    """Classify a molecule's conformation from its intensity profile along its long axis.

    Args:
        profile: 1-D intensity summed across the molecule, per pixel along its axis, over the
            cluster extent (background subtracted; orientation does not matter).
        pixel_um: pixel size along the profile (µm).
        contour_um_per_intensity: calibration of contour length per unit of integrated
            intensity (µm per intensity unit), e.g. from fully stretched molecules; optional.
        thresholds: :class:`ConformationThresholds` (defaults if None).

    Rules, in order: ``coiled`` (extension criteria); ``kinked`` if the middle third holds
    significant excess exceeding both ends; ``folded`` if an end with significant excess is
    wide (≥ ``fold_min_width_um``); ``dumbbell`` if both ends hold significant compact excess;
    ``half-dumbbell`` if one end does; else ``extended``. The single-strand level is the
    profile median, valid while coiled ends and folds occupy less than half of the extension.
    """
    th = thresholds or ConformationThresholds()
    p = np.asarray(profile, dtype=float)
    if p.ndim != 1 or p.size == 0 or not np.all(np.isfinite(p)):
        raise ValueError("profile must be a non-empty, finite 1-D array")
    if not pixel_um > 0:
        raise ValueError("pixel_um must be > 0")
    p = np.clip(p, 0.0, None)
    if not p.max() > 0:
        raise ValueError("profile has no positive intensity")
    above = np.flatnonzero(p > th.edge_fraction * p.max())
    p = p[above[0] : above[-1] + 1]
    total = float(p.sum())
    level = float(np.median(p))
    extension = _half_level_extension_px(p, 0.5 * level) * pixel_um
    if contour_um_per_intensity is not None:
        ext_over_contour = extension / (total * contour_um_per_intensity)
    else:
        ext_over_contour = math.nan
    f_l, f_m, f_r = _thirds_of_cumulative(p)
    asym = abs(f_l - f_r) / (f_l + f_r) if f_l + f_r > 0 else 0.0
    excess = np.clip(p - (1.0 + th.excess_margin) * level, 0.0, None)
    ex_frac, ex_width = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    for mass, width_px, centroid in _excess_runs(excess):
        region = min(int(3.0 * centroid / p.size), 2)
        ex_frac[region] += mass / total
        ex_width[region] = max(ex_width[region], width_px * pixel_um)
    feats = ConformationFeatures(
        extension_um=extension,
        extension_over_contour=ext_over_contour,
        fraction_left=f_l,
        fraction_middle=f_m,
        fraction_right=f_r,
        end_asymmetry=asym,
        single_strand_level=level,
        excess_left=ex_frac[0],
        excess_middle=ex_frac[1],
        excess_right=ex_frac[2],
        excess_width_left_um=ex_width[0],
        excess_width_middle_um=ex_width[1],
        excess_width_right_um=ex_width[2],
    )
    return ConformationResult(_decide(feats, th), feats)


def _decide(f: ConformationFeatures, th: ConformationThresholds) -> Conformation:
    if f.extension_um < th.coiled_max_extension_um:
        return "coiled"
    if np.isfinite(f.extension_over_contour) and (
        f.extension_over_contour < th.coiled_max_fraction_of_contour
    ):
        return "coiled"
    ends = [
        (e, w)
        for e, w in (
            (f.excess_left, f.excess_width_left_um),
            (f.excess_right, f.excess_width_right_um),
        )
        if e >= th.min_excess_fraction
    ]
    if f.excess_middle >= th.min_excess_fraction and f.excess_middle > max(
        f.excess_left, f.excess_right
    ):
        return "kinked"
    if any(w >= th.fold_min_width_um for _, w in ends):
        return "folded"
    if len(ends) == 2:
        return "dumbbell"
    if len(ends) == 1:
        return "half-dumbbell"
    return "extended"
