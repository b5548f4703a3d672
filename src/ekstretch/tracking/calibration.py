"""Calibration of the stagnation point, strain rate and drift from images of free particles.

Pure cores (arrays in, results out; acquisition lives in :mod:`ekstretch.protocols.calibrate`):

* :func:`fit_streak_stagnation` — the paper's method: a long exposure of free particles at
  V1 = V2 shows hyperbolic streaks. The summed intensity of an incompressible flow carries no
  information about the stagnation point; the streak *orientations* do. The local orientation
  comes from the structure tensor of the background-subtracted, smoothed image; the
  orientation field of a planar elongational flow, θ(x, y) = direction of
  (x − xs, −(y − ys)), is fitted to the confident pixels in the doubled-angle representation
  (robust nonlinear least squares). Uncertainty from a block jackknife over image tiles.
* :func:`detect_particles`, :func:`link_tracks`, :func:`velocity_samples`, :func:`fit_flow` —
  velocimetry: per-frame centroids, trackpy linking, displacement / frame time, and a robust
  fit of u = ε̇(x − xs) + u0, v = −ε̇(y − ys) + v0 (one offset pair per movie, zero for the
  reference movie) → stagnation point, strain rate, and offsets.
* :func:`drift_per_volt` — x-drift per volt of (V1 − V2)/2 from the offsets of step movies.
* :class:`Calibration` — the result, stored as ``calibration.json``.

Pixel coordinates in this module are *image index* coordinates of the array handed in:
x = column, y = row, the centre of pixel ``[r, c]`` at ``(c, r)``. The :class:`Calibration`
stores the stagnation point in *sensor* pixels with the twin's convention (pixel (i, j)
covers [i, i+1) × [j, j+1), centre at i + 0.5): sensor = ROI origin + index + 0.5.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import ndimage, optimize

from ekstretch.tracking.cluster import check_frame
from ekstretch.tracking.search import find_candidates

__all__ = [
    "Calibration",
    "CalibrationError",
    "FlowFit",
    "OrientationField",
    "StreakFit",
    "VelocitySamples",
    "combine_estimates",
    "detect_particles",
    "drift_per_volt",
    "fit_flow",
    "fit_streak_stagnation",
    "link_tracks",
    "streak_orientation",
    "velocity_samples",
]

FORMAT_NAME = "ekstretch.calibration"
FORMAT_VERSION = 1
_MAD_TO_SIGMA = 1.4826


class CalibrationError(ValueError):
    """A calibration could not be computed, or a calibration file is missing or malformed."""


# ============================================================================ streak image
@dataclass(frozen=True)
class OrientationField:
    """Local streak orientation of an image (arrays shaped like the image).

    Attributes:
        cos2, sin2: doubled-angle unit vector of the streak direction θ (x = column,
            y = row; θ measured from +x towards +y).
        coherence: (λ1 − λ2)/(λ1 + λ2) of the structure tensor, 0 (isotropic) … 1 (one line).
        energy: λ1 + λ2, the smoothed squared gradient, ADU²/px².
        noise_energy: median energy that white noise of the image's robust noise level
            (1.4826·MAD of pixel differences / √2) gives through the same filters, ADU²/px².
    """

    cos2: np.ndarray
    sin2: np.ndarray
    coherence: np.ndarray
    energy: np.ndarray
    noise_energy: float


def streak_orientation(
    image: np.ndarray,
    *,
    derivative_sigma_px: float = 1.5,
    integration_sigma_px: float = 6.0,
    background_sigma_px: float = 20.0,
) -> OrientationField:
    """Structure-tensor orientation of the streaks of a long-exposure image.

    Steps: 3×3 median (hot pixels); subtract a Gaussian background of σ =
    ``background_sigma_px``; Gaussian derivatives Ix, Iy (σ = ``derivative_sigma_px``);
    J = G_σi * [[Ix², IxIy], [IxIy, Iy²]] (σi = ``integration_sigma_px``). The gradient is
    across a streak, so the streak's doubled angle is that of the gradient plus π.

    Args:
        image: 2-D long exposure (sum of frames), ADU.

    Raises:
        TypeError, ValueError: bad image or non-positive scales.
    """
    img = check_frame(image, "image").astype(np.float64)
    for name, v in (("derivative_sigma_px", derivative_sigma_px),
                    ("integration_sigma_px", integration_sigma_px),
                    ("background_sigma_px", background_sigma_px)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0 (px), got {v!r}")
    if not np.all(np.isfinite(img)):
        raise ValueError("image must be finite everywhere")
    # robust noise level from horizontal pixel differences (streak pixels are a minority)
    diff = (img[:, 1:] - img[:, :-1]).ravel() / math.sqrt(2.0)
    sigma_n = _MAD_TO_SIGMA * float(np.median(np.abs(diff - np.median(diff))))
    scales = (derivative_sigma_px, integration_sigma_px, background_sigma_px)
    cos2, sin2, coherence, energy = _structure_tensor(img, *scales)
    # energy of white noise of that level through the same pipeline (median → background →
    # derivative → integration), measured on a fixed 128×128 noise patch
    noise = np.random.default_rng(0).normal(0.0, 1.0, (128, 128))
    noise_energy = sigma_n**2 * float(np.median(_structure_tensor(noise, *scales)[3]))
    return OrientationField(cos2, sin2, coherence, energy, noise_energy)


def _structure_tensor(img: np.ndarray, sigma_d: float, sigma_i: float, sigma_bg: float):
    """(cos2, sin2, coherence, energy) of the streak direction; see streak_orientation."""
    img = ndimage.median_filter(img, size=3, mode="reflect")
    img = img - ndimage.gaussian_filter(img, sigma_bg, mode="reflect")
    ix = ndimage.gaussian_filter(img, sigma_d, order=(0, 1), mode="reflect")
    iy = ndimage.gaussian_filter(img, sigma_d, order=(1, 0), mode="reflect")
    jxx = ndimage.gaussian_filter(ix * ix, sigma_i, mode="reflect")
    jyy = ndimage.gaussian_filter(iy * iy, sigma_i, mode="reflect")
    jxy = ndimage.gaussian_filter(ix * iy, sigma_i, mode="reflect")
    energy = jxx + jyy
    aniso = np.hypot(jxx - jyy, 2.0 * jxy)
    safe = np.where(aniso > 0, aniso, 1.0)
    cos2 = np.where(aniso > 0, -(jxx - jyy) / safe, 1.0)
    sin2 = np.where(aniso > 0, -2.0 * jxy / safe, 0.0)
    coherence = np.where(energy > 0, aniso / np.where(energy > 0, energy, 1.0), 0.0)
    return cos2, sin2, coherence, energy


@dataclass(frozen=True)
class StreakFit:
    """Stagnation point fitted to a streak image, image index px.

    Attributes:
        x_px, y_px: stagnation point (column, row).
        sigma_x_px, sigma_y_px: block-jackknife standard errors, px.
        n_pixels: confident sample pixels used in the final fit.
        rms_angle_rad: robust RMS of the orientation residuals, rad.
    """

    x_px: float
    y_px: float
    sigma_x_px: float
    sigma_y_px: float
    n_pixels: int
    rms_angle_rad: float


def _model_doubled(px: np.ndarray, py: np.ndarray, p: np.ndarray):
    """Doubled-angle unit vector (cos 2θ, sin 2θ) of the direction (x − xs, −(y − ys)),
    ``p = (xs, ys)``."""
    dx, dy = px - p[0], py - p[1]
    r2 = dx * dx + dy * dy
    r2 = np.where(r2 > 0, r2, 1.0)
    return (dx * dx - dy * dy) / r2, -2.0 * dx * dy / r2


def _line_intersection(px, py, cos2, sin2, w) -> tuple[float, float]:
    """Weighted least-squares point closest to the lines through each pixel along the
    direction from the stagnation point (angle α = −θ)."""
    theta = 0.5 * np.arctan2(sin2, cos2)
    nx, ny = np.sin(theta), np.cos(theta)  # normal of the line of direction (cosθ, −sinθ)
    a = np.array([[np.sum(w * nx * nx), np.sum(w * nx * ny)],
                  [np.sum(w * nx * ny), np.sum(w * ny * ny)]])
    c = nx * px + ny * py
    b = np.array([np.sum(w * nx * c), np.sum(w * ny * c)])
    sol = np.linalg.solve(a, b)
    return float(sol[0]), float(sol[1])


def _fit_orientation(px, py, cos2, sin2, w, p0, min_radius_px, max_radius_px, f_scale):
    """Robust doubled-angle fit from parameters p0; returns (p, residual norms, mask used)."""
    p = np.asarray(p0, dtype=np.float64)
    keep = np.ones(px.shape, dtype=bool)
    r_max = math.inf if max_radius_px is None else max_radius_px
    for _ in range(5):
        r = np.hypot(px - p[0], py - p[1])
        keep = (r > min_radius_px) & (r <= r_max)
        if keep.sum() < 10:
            raise CalibrationError("too few confident streak pixels away from the centre")
        sw = np.sqrt(w[keep])
        qx, qy, c2, s2 = px[keep], py[keep], cos2[keep], sin2[keep]

        def resid(q, qx=qx, qy=qy, c2=c2, s2=s2, sw=sw):
            mc, ms = _model_doubled(qx, qy, q)
            return np.concatenate([sw * (c2 - mc), sw * (s2 - ms)])

        sol = optimize.least_squares(resid, p, loss="soft_l1", f_scale=f_scale,
                                     x_scale=10.0)
        moved = math.hypot(sol.x[0] - p[0], sol.x[1] - p[1])
        p = sol.x
        if moved < 1e-3:
            break
    mc, ms = _model_doubled(px, py, p)
    res = np.hypot(cos2 - mc, sin2 - ms)
    return p, res, keep


def fit_streak_stagnation(
    image: np.ndarray,
    *,
    derivative_sigma_px: float = 1.5,
    integration_sigma_px: float = 3.0,
    background_sigma_px: float = 20.0,
    min_coherence: float = 0.3,
    min_snr: float = 5.0,
    min_radius_px: float = 40.0,
    max_radius_px: float | None = None,
    initial_px: tuple[float, float] | None = None,
    n_blocks: int = 4,
) -> StreakFit:
    """Stagnation point of a planar elongational flow from its long-exposure streak image.

    Sample pixels on a grid of stride ≈ σi (away from a border of 2σi + 2σd), keep those
    with coherence ≥ ``min_coherence`` and energy ≥ ``min_snr`` × the white-noise energy,
    weight them by coherence · E/(E + min_snr·E_noise), start from the weighted intersection of
    the lines each pixel's orientation implies (the streak angle θ at (x, y) points along
    (x − xs, −(y − ys)), so the direction to the centre is at −θ), then minimise
    Σ w·|m − f(xs, ys)|² with a soft-L1 loss, where m and f are the measured and model
    doubled-angle vectors and pixels within ``min_radius_px`` of the estimate are left out
    (the model is singular there and Brownian motion dominates), as are pixels beyond
    ``max_radius_px`` (None: none) if given. The standard errors come
    from a leave-one-tile-out jackknife over ``n_blocks × n_blocks`` tiles.

    Args:
        image: 2-D long exposure at V1 = V2, ADU (any constant offset is removed).
        initial_px: optional start (x, y); default the line-intersection estimate.

    Raises:
        CalibrationError: too few confident streak pixels, or the fit leaves the image.
    """
    of = streak_orientation(image, derivative_sigma_px=derivative_sigma_px,
                            integration_sigma_px=integration_sigma_px,
                            background_sigma_px=background_sigma_px)
    ny, nx = of.energy.shape
    stride = max(1, int(round(integration_sigma_px)))
    margin = int(math.ceil(2 * integration_sigma_px + 2 * derivative_sigma_px))
    if nx <= 2 * margin + 4 or ny <= 2 * margin + 4:
        raise CalibrationError(f"image {nx}×{ny} px is too small for σi={integration_sigma_px}")
    rows, cols = np.mgrid[margin:ny - margin:stride, margin:nx - margin:stride]
    rows, cols = rows.ravel(), cols.ravel()
    coh, en = of.coherence[rows, cols], of.energy[rows, cols]
    e_ref = min_snr * max(of.noise_energy, 1e-300)
    ok = (coh >= min_coherence) & (en >= e_ref)
    if ok.sum() < 20:
        raise CalibrationError(
            f"only {int(ok.sum())} confident streak pixels (coherence >= {min_coherence}, "
            f"energy >= {min_snr}× noise): too few particles or too short an exposure"
        )
    px, py = cols[ok].astype(np.float64), rows[ok].astype(np.float64)
    c2, s2 = of.cos2[rows[ok], cols[ok]], of.sin2[rows[ok], cols[ok]]
    w = coh[ok] * en[ok] / (en[ok] + e_ref)
    if initial_px is None:
        x0, y0 = _line_intersection(px, py, c2, s2, w)
        # refine the start with angle-like weights (1/r²) a few times
        for _ in range(3):
            r2 = np.maximum((px - x0) ** 2 + (py - y0) ** 2, min_radius_px**2)
            x0, y0 = _line_intersection(px, py, c2, s2, w / r2)
    else:
        x0, y0 = (float(v) for v in initial_px)
    if not (0 <= x0 < nx and 0 <= y0 < ny):
        x0, y0 = nx / 2, ny / 2
    pfit, res, keep = _fit_orientation(px, py, c2, s2, w, [x0, y0], min_radius_px,
                                       max_radius_px, 0.3)
    xs, ys = float(pfit[0]), float(pfit[1])
    if not (-0.5 <= xs < nx - 0.5 and -0.5 <= ys < ny - 0.5):
        raise CalibrationError(f"streak fit left the image: ({xs:.1f}, {ys:.1f}) px")
    used = keep
    # robust angular RMS: |m − f| = 2|sin Δθ|
    dtheta = np.arcsin(np.clip(res[used] / 2, 0, 1))
    rms = float(_MAD_TO_SIGMA * np.median(dtheta))
    # block jackknife over tiles
    bx = np.minimum((px * n_blocks / nx).astype(int), n_blocks - 1)
    by = np.minimum((py * n_blocks / ny).astype(int), n_blocks - 1)
    block = by * n_blocks + bx
    est = []
    for b in np.unique(block):
        m = block != b
        if m.sum() < 10:
            continue
        try:
            pb = _fit_orientation(px[m], py[m], c2[m], s2[m], w[m], pfit, min_radius_px,
                                  max_radius_px, 0.3)[0]
        except CalibrationError:
            continue
        est.append((pb[0], pb[1]))
    if len(est) >= 2:
        e = np.array(est)
        k = len(e)
        var = (k - 1) / k * np.sum((e - e.mean(axis=0)) ** 2, axis=0)
        sx, sy = (float(v) for v in np.sqrt(var))
    else:
        sx = sy = float("nan")
    return StreakFit(xs, ys, sx, sy, int(used.sum()), rms)


# ============================================================================ velocimetry
def detect_particles(
    image: np.ndarray,
    *,
    threshold: float | None = None,
    min_pixels: int = 4,
    edge_px: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroids of the bright particles of one frame, image index px.

    Uses :func:`ekstretch.tracking.search.find_candidates` (threshold, connected regions,
    background-subtracted centroids) and drops regions within ``edge_px`` of the border
    (their centroids are biased). Returns ``(x_px, y_px, intensity_adu)``.
    """
    frame = check_frame(image)
    ny, nx = frame.shape
    cands = find_candidates(frame, (0.0, 0.0), 1.0, threshold, min_pixels=min_pixels)
    keep = [c for c in cands
            if c.bbox[0] >= edge_px and c.bbox[1] >= edge_px
            and c.bbox[0] + c.bbox[2] <= nx - edge_px and c.bbox[1] + c.bbox[3] <= ny - edge_px]
    return (np.array([c.x_px for c in keep], dtype=np.float64),
            np.array([c.y_px for c in keep], dtype=np.float64),
            np.array([c.intensity for c in keep], dtype=np.float64))


def link_tracks(
    detections: pd.DataFrame,
    search_range_px: float,
    *,
    min_length: int = 3,
    memory: int = 0,
) -> pd.DataFrame:
    """Link detections (columns ``x``, ``y``, ``frame``; px, frame number) into tracks with
    trackpy; returns the rows of tracks of at least ``min_length`` points with a
    ``particle`` column, sorted by particle and frame."""
    import trackpy

    for col in ("x", "y", "frame"):
        if col not in detections.columns:
            raise ValueError(f"detections need column {col!r}; got {list(detections.columns)}")
    if not (math.isfinite(search_range_px) and search_range_px > 0):
        raise ValueError(f"search_range_px must be > 0, got {search_range_px!r}")
    if detections.empty:
        return detections.assign(particle=pd.Series(dtype=np.int64))
    trackpy.quiet()
    linked = trackpy.link(detections.reset_index(drop=True), search_range_px, memory=memory,
                          adaptive_stop=max(0.5, 0.2 * search_range_px), adaptive_step=0.9)
    linked["particle"] = _canonical_labels(linked["particle"].to_numpy(),
                                           linked.index.to_numpy())
    sizes = linked.groupby("particle")["frame"].transform("size")
    out = linked[sizes >= min_length]
    return out.sort_values(["particle", "frame"]).reset_index(drop=True)


def _canonical_labels(labels: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Track labels renumbered 0, 1, … in the order of each track's first row.

    trackpy numbers new tracks while iterating over sets of its point objects, which are
    hashed by memory address, so the same links get different numbers from run to run; the
    numbers order the velocity vectors and hence the float sums of the flow fit. Renumbered,
    the labels depend only on which detections were linked."""
    uniq, inv = np.unique(labels, return_inverse=True)
    first = np.full(uniq.size, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(first, inv, rows.astype(np.int64))
    rank = np.empty(uniq.size, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(uniq.size)
    return rank[inv]


@dataclass(frozen=True)
class VelocitySamples:
    """Displacement vectors between consecutive frames of linked tracks.

    Attributes:
        x_px, y_px: position at the first of the two frames, px.
        u_px_per_s, v_px_per_s: displacement / time between the frames, px/s.
        dt_s: time between the two frames, s.
        track: track id (unique across groups).
        group: movie index (0 = reference movie at V1 = V2).
    """

    x_px: np.ndarray
    y_px: np.ndarray
    u_px_per_s: np.ndarray
    v_px_per_s: np.ndarray
    dt_s: np.ndarray
    track: np.ndarray
    group: np.ndarray

    def __len__(self) -> int:
        return int(self.x_px.size)

    @staticmethod
    def concatenate(parts: Iterable[VelocitySamples]) -> VelocitySamples:
        """Join samples of several movies (track ids must already be distinct)."""
        parts = list(parts)
        if not parts:
            z = np.zeros(0)
            return VelocitySamples(z, z, z, z, z, z.astype(np.int64), z.astype(np.int64))
        return VelocitySamples(*(np.concatenate([getattr(p, f.name) for p in parts])
                                 for f in fields(VelocitySamples)))


def velocity_samples(
    tracks: pd.DataFrame,
    frame_times_s: Mapping[int, float] | None = None,
    frame_s: float | None = None,
    *,
    group: int = 0,
    track_offset: int = 0,
) -> VelocitySamples:
    """Velocity vectors from linked tracks (``x``, ``y``, ``frame``, ``particle``).

    Only pairs of consecutive frame numbers are used; the time between them comes from
    ``frame_times_s`` (frame number → time, s) or, if None, ``frame_s``.
    """
    if frame_times_s is None and frame_s is None:
        raise ValueError("give frame_times_s or frame_s")
    t = tracks.sort_values(["particle", "frame"])
    x = t["x"].to_numpy(np.float64)
    y = t["y"].to_numpy(np.float64)
    fr = t["frame"].to_numpy(np.int64)
    pid = t["particle"].to_numpy(np.int64)
    nxt = (pid[1:] == pid[:-1]) & (fr[1:] == fr[:-1] + 1)
    i0 = np.nonzero(nxt)[0]
    i1 = i0 + 1
    if frame_times_s is not None:
        tt = np.array([frame_times_s[int(f)] for f in fr], dtype=np.float64)
        dt = tt[i1] - tt[i0]
    else:
        dt = np.full(i0.size, float(frame_s))
    if np.any(~(dt > 0)):
        raise ValueError("frame times must increase with the frame number")
    return VelocitySamples(
        x[i0], y[i0], (x[i1] - x[i0]) / dt, (y[i1] - y[i0]) / dt, dt,
        pid[i0] + track_offset, np.full(i0.size, group, dtype=np.int64),
    )


@dataclass(frozen=True)
class FlowFit:
    """Planar elongational flow fitted to velocity vectors (image px, s).

    Model (exact for a linear flow sampled at interval Δt): a particle at x moves on average
    by (e^{ε̇Δt} − 1)(x − xs + u0_g/ε̇) in x and (e^{−ε̇Δt} − 1)(y − ys − v0_g/ε̇) in y, i.e.
    dx/dt = ε̇(x − xs) + u0_g, dy/dt = −ε̇(y − ys) + v0_g, with u0_0 = v0_0 = 0.

    Attributes:
        x_px, y_px: stagnation point of the reference movie (group 0), px.
        sigma_x_px, sigma_y_px: standard errors (cluster-robust by track), px.
        strain_rate_per_s, sigma_strain_rate_per_s: ε̇ and its standard error, 1/s.
        offsets_px_per_s: group → (u0, v0), px/s (group 0 is (0, 0)).
        offset_sigmas_px_per_s: group → standard errors of (u0, v0), px/s.
        n_vectors, n_tracks, n_outliers: vectors used, tracks they come from, vectors rejected.
        noise_px_per_s: robust standard deviation of the velocity residuals, px/s.
    """

    x_px: float
    y_px: float
    sigma_x_px: float
    sigma_y_px: float
    strain_rate_per_s: float
    sigma_strain_rate_per_s: float
    offsets_px_per_s: dict[int, tuple[float, float]]
    offset_sigmas_px_per_s: dict[int, tuple[float, float]]
    n_vectors: int
    n_tracks: int
    n_outliers: int
    noise_px_per_s: float


def _flow_residuals(p, x, y, u, v, dt, gidx, n_other):
    eps, xs, ys = p[0], p[1], p[2]
    u0 = np.concatenate([[0.0], p[3:3 + n_other]])[gidx]
    v0 = np.concatenate([[0.0], p[3 + n_other:3 + 2 * n_other]])[gidx]
    ax = np.expm1(eps * dt) / dt
    ay = np.expm1(-eps * dt) / dt
    return np.concatenate([u - ax * (x - xs + u0 / eps), v - ay * (y - ys - v0 / eps)])


def fit_flow(
    samples: VelocitySamples,
    *,
    center_px: tuple[float, float] | None = None,
    max_radius_px: float | None = None,
    reject_sigma: float = 4.0,
    min_vectors: int = 20,
) -> FlowFit:
    """Robust fit of a planar elongational flow with per-movie offsets to velocity vectors.

    Vectors farther than ``max_radius_px`` from ``center_px`` (default: a first fit) are left
    out (the real field is linear only near its centre). A soft-L1 fit gives a robust scale
    σ (1.4826·MAD of the residuals); vectors with a residual beyond ``reject_sigma``·σ are
    rejected and the model is refitted by ordinary least squares. Standard errors are
    cluster-robust (sandwich estimator over tracks), so correlated steps of one track (motion
    blur) are not counted as independent. Group 0 must be present.

    Raises:
        CalibrationError: too few vectors, no group 0, or a non-expanding flow.
    """
    groups = np.unique(samples.group)
    if len(samples) < min_vectors:
        raise CalibrationError(f"only {len(samples)} velocity vectors (need {min_vectors})")
    if 0 not in groups:
        raise CalibrationError("velocity samples need the reference movie (group 0)")
    others = [int(g) for g in groups if g != 0]
    gmap = {0: 0, **{g: k + 1 for k, g in enumerate(others)}}
    gidx_all = np.array([gmap[int(g)] for g in samples.group], dtype=np.int64)
    x, y = samples.x_px, samples.y_px
    u, v, dt = samples.u_px_per_s, samples.v_px_per_s, samples.dt_s
    sel = np.ones(len(samples), dtype=bool)

    def linear_start(m):
        ref = m & (gidx_all == 0)
        if ref.sum() < 3:
            raise CalibrationError("too few vectors in the reference movie")
        ax, bx = np.polyfit(x[ref], u[ref], 1)
        ay, by = np.polyfit(y[ref], v[ref], 1)
        eps = 0.5 * (ax - ay)
        if not eps > 0:
            raise CalibrationError(f"the fitted flow does not expand along x (ε̇ = {eps:.3g})")
        return np.concatenate([[eps, -bx / ax, -by / ay], np.zeros(2 * len(others))])

    def robust(m, p0):
        args = (x[m], y[m], u[m], v[m], dt[m], gidx_all[m], len(others))
        r0 = _flow_residuals(p0, *args)
        scale = _MAD_TO_SIGMA * float(np.median(np.abs(r0))) or 1.0
        sol = optimize.least_squares(_flow_residuals, p0, args=args, loss="soft_l1",
                                     f_scale=scale)
        return sol.x

    p = robust(sel, linear_start(sel))
    if center_px is None:
        cx, cy = p[1], p[2]
    else:
        cx, cy = (float(c) for c in center_px)
    if max_radius_px is not None:
        sel = np.hypot(x - cx, y - cy) <= max_radius_px
        if sel.sum() < min_vectors:
            raise CalibrationError(
                f"only {int(sel.sum())} vectors within {max_radius_px:.0f} px of the centre"
            )
        p = robust(sel, p)
    n_sel = int(sel.sum())
    r = _flow_residuals(p, x[sel], y[sel], u[sel], v[sel], dt[sel], gidx_all[sel], len(others))
    ru, rv = r[:n_sel], r[n_sel:]
    sigma = _MAD_TO_SIGMA * float(np.median(np.abs(r)))
    good = np.zeros(len(samples), dtype=bool)
    good[np.nonzero(sel)[0]] = (np.abs(ru) <= reject_sigma * sigma) & (
        np.abs(rv) <= reject_sigma * sigma)
    if good.sum() < min_vectors:
        raise CalibrationError(f"only {int(good.sum())} vectors left after outlier rejection")
    args = (x[good], y[good], u[good], v[good], dt[good], gidx_all[good], len(others))
    sol = optimize.least_squares(_flow_residuals, p, args=args, loss="linear")
    p = sol.x
    if not p[0] > 0:
        raise CalibrationError(f"the fitted flow does not expand along x (ε̇ = {p[0]:.3g})")
    # cluster-robust covariance (tracks as clusters); residual stacked as [u..., v...]
    jac = sol.jac
    res = sol.fun
    ng = int(good.sum())
    trk = samples.track[good]
    bread = np.linalg.pinv(jac.T @ jac)
    uniq, inv = np.unique(trk, return_inverse=True)
    score = jac * res[:, None]
    cl = np.zeros((uniq.size, p.size))
    np.add.at(cl, np.concatenate([inv, inv]), score)
    meat = cl.T @ cl
    n_par = p.size
    corr = uniq.size / max(uniq.size - 1, 1) * (2 * ng - 1) / max(2 * ng - n_par, 1)
    cov = corr * bread @ meat @ bread
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    offs = {0: (0.0, 0.0)}
    offs_se = {0: (0.0, 0.0)}
    k = len(others)
    for j, g in enumerate(others):
        offs[g] = (float(p[3 + j]), float(p[3 + k + j]))
        offs_se[g] = (float(se[3 + j]), float(se[3 + k + j]))
    return FlowFit(
        x_px=float(p[1]), y_px=float(p[2]), sigma_x_px=float(se[1]), sigma_y_px=float(se[2]),
        strain_rate_per_s=float(p[0]), sigma_strain_rate_per_s=float(se[0]),
        offsets_px_per_s=offs, offset_sigmas_px_per_s=offs_se,
        n_vectors=ng, n_tracks=int(uniq.size), n_outliers=int(n_sel - ng),
        noise_px_per_s=sigma,
    )


def drift_per_volt(
    fit: FlowFit, step_V: Mapping[int, float], pixel_um: float
) -> tuple[float, float]:
    """x-drift per volt of (V1 − V2)/2 from the offsets of step movies, µm/(s·V).

    ``step_V`` maps group → d = (V1 − V2)/2 of that movie (V1 = Vs + d, V2 = Vs − d). With
    V1 > V2 objects drift towards −x, so u0 = −k·d with k > 0; k is the weighted
    least-squares slope through the origin over the groups, returned with its standard
    error as ``(k, sigma_k)``.

    Raises:
        CalibrationError: no step movie with d ≠ 0 in the fit.
    """
    num = den = 0.0
    for g, d in step_V.items():
        if g == 0 or d == 0 or g not in fit.offsets_px_per_s:
            continue
        u0 = fit.offsets_px_per_s[g][0] * pixel_um
        s = max(fit.offset_sigmas_px_per_s[g][0] * pixel_um, 1e-12)
        num += -u0 * d / s**2
        den += d * d / s**2
    if den == 0:
        raise CalibrationError("no step movie with (V1 − V2)/2 != 0 in the flow fit")
    return num / den, 1.0 / math.sqrt(den)


def combine_estimates(
    estimates: Iterable[tuple[float, float]],
) -> tuple[float, float, float]:
    """Inverse-variance mean of ``(value, sigma)`` pairs (non-finite ones skipped).

    Returns ``(mean, sigma, birge)``; when the estimates disagree by more than their errors
    allow (Birge ratio √(χ²/dof) > 1) the returned sigma is inflated by that ratio.
    """
    vals = [(float(v), float(s)) for v, s in estimates
            if math.isfinite(v) and math.isfinite(s) and s > 0]
    if not vals:
        raise CalibrationError("no estimate with a finite uncertainty to combine")
    w = np.array([1.0 / s**2 for _, s in vals])
    x = np.array([v for v, _ in vals])
    mean = float(np.sum(w * x) / np.sum(w))
    sigma = float(1.0 / math.sqrt(np.sum(w)))
    birge = 1.0
    if len(vals) > 1:
        chi2 = float(np.sum(w * (x - mean) ** 2))
        birge = math.sqrt(chi2 / (len(vals) - 1))
        sigma *= max(1.0, birge)
    return mean, sigma, birge


# ============================================================================ result
@dataclass(frozen=True)
class Calibration:
    """A calibration of the cross-slot as seen by the camera (``calibration.json``).

    Attributes:
        stagnation_px: stagnation point (x = column, y = row) in sensor px, pixel (i, j)
            covering [i, i+1) × [j, j+1).
        stagnation_sigma_px: its standard errors, px.
        pixel_um: pixel size in the sample plane, µm.
        strain_rate_per_s_per_V: ε̇ per volt of Vs = (V1 + V2)/2, 1/(s·V).
        drift_um_per_s_per_V: x-drift speed per volt of (V1 − V2)/2, µm/(s·V), > 0; V1 > V2
            moves objects towards −x.
        voltage_V: Vs used for the streak image and velocimetry, V.
        method: how the stagnation point was obtained ("streak+velocimetry", "streak",
            "velocimetry").
        n_tracks: tracks used by the velocimetry fit.
        timestamp: when the calibration was made (ISO 8601, UTC).
        software_version: ekstretch version that made it.
        strain_rate_sigma_per_s_per_V, drift_sigma_um_per_s_per_V: standard errors.
        step_V: d of the drift step test, V.
        n_vectors: velocity vectors used.
        roi: camera ROI (x0, y0, width, height) of the calibration images, sensor px.
        frame_s, exposure_s: camera timing of the movies, s.
        streak_px, streak_sigma_px: the streak-image estimate, sensor px (None if it failed).
        velocimetry_px, velocimetry_sigma_px: the velocimetry estimate, sensor px.
    """

    stagnation_px: tuple[float, float]
    stagnation_sigma_px: tuple[float, float]
    pixel_um: float
    strain_rate_per_s_per_V: float
    drift_um_per_s_per_V: float
    voltage_V: float
    method: str
    n_tracks: int
    timestamp: str
    software_version: str
    strain_rate_sigma_per_s_per_V: float = float("nan")
    drift_sigma_um_per_s_per_V: float = float("nan")
    step_V: float = 0.0
    n_vectors: int = 0
    roi: tuple[int, int, int, int] = (0, 0, 0, 0)
    frame_s: float = float("nan")
    exposure_s: float = float("nan")
    streak_px: tuple[float, float] | None = None
    streak_sigma_px: tuple[float, float] | None = None
    velocimetry_px: tuple[float, float] | None = None
    velocimetry_sigma_px: tuple[float, float] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    # ------------------------------------------------------------------ coordinates
    def sensor_px_to_um(self, col: Any, row: Any) -> tuple[Any, Any]:
        """Sensor px (continuous) → sample µm relative to the stagnation point."""
        return ((np.asarray(col) - self.stagnation_px[0]) * self.pixel_um,
                (np.asarray(row) - self.stagnation_px[1]) * self.pixel_um)

    def um_to_sensor_px(self, x_um: Any, y_um: Any) -> tuple[Any, Any]:
        """Sample µm relative to the stagnation point → sensor px (continuous)."""
        return (np.asarray(x_um) / self.pixel_um + self.stagnation_px[0],
                np.asarray(y_um) / self.pixel_um + self.stagnation_px[1])

    def stagnation_in_frame(self, roi: tuple[int, int, int, int]) -> tuple[float, float]:
        """Stagnation point in the index coordinates of a frame of ``roi`` (pixel centre at
        integer index), e.g. for :func:`ekstretch.tracking.search.find_candidates`."""
        return (self.stagnation_px[0] - roi[0] - 0.5, self.stagnation_px[1] - roi[1] - 0.5)

    def strain_rate_per_s(self, stretch_voltage_V: float) -> float:
        """Strain rate at Vs = ``stretch_voltage_V``, 1/s."""
        return self.strain_rate_per_s_per_V * stretch_voltage_V

    # ------------------------------------------------------------------ storage
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists, NaN as null), with format name and version."""
        d = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION}
        for k, v in asdict(self).items():
            d[k] = _to_json_value(v)
        return d

    def to_json(self, path: str | Path) -> Path:
        """Write the calibration as JSON (atomically: temp file + rename); returns the path."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")
        os.replace(tmp, path)
        return path

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "calibration") -> Calibration:
        """Build from a dict as written by :meth:`to_dict`.

        Raises:
            CalibrationError: wrong format name/version, missing or ill-typed fields.
        """
        if not isinstance(data, Mapping):
            raise CalibrationError(f"{source}: expected a JSON object, got {type(data).__name__}")
        if data.get("format") != FORMAT_NAME:
            raise CalibrationError(
                f"{source}: not an ekstretch calibration (format={data.get('format')!r})"
            )
        if data.get("format_version") != FORMAT_VERSION:
            raise CalibrationError(
                f"{source}: unsupported format_version {data.get('format_version')!r} "
                f"(this version reads {FORMAT_VERSION})"
            )
        kw = {f.name: data[f.name] for f in fields(cls) if f.name in data}
        missing = [f.name for f in fields(cls) if f.name not in data and _is_required(f)]
        if missing:
            raise CalibrationError(f"{source}: missing field(s) {', '.join(missing)}")
        try:
            out = cls(**{k: _from_json_value(k, v) for k, v in kw.items()})
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: malformed field: {exc}") from None
        out._validate(source)
        return out

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read ``calibration.json``.

        Raises:
            CalibrationError: the file is missing, unreadable, not JSON, or not a valid
                calibration.
        """
        path = Path(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise CalibrationError(
                f"calibration file not found: {path} (run `ekstretch calibrate --out DIR`)"
            ) from None
        except OSError as exc:
            raise CalibrationError(f"cannot read calibration file {path}: {exc}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path}: malformed JSON: {exc}") from None
        return cls.from_dict(data, source=str(path))

    def _validate(self, source: str) -> None:
        def finite(name: str, v: Any, positive: bool = False) -> None:
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise CalibrationError(f"{source}: {name} must be a finite number, got {v!r}")
            if positive and not v > 0:
                raise CalibrationError(f"{source}: {name} must be > 0, got {v!r}")

        for i, v in enumerate(self.stagnation_px):
            finite(f"stagnation_px[{i}]", v)
        finite("pixel_um", self.pixel_um, positive=True)
        finite("strain_rate_per_s_per_V", self.strain_rate_per_s_per_V, positive=True)
        finite("drift_um_per_s_per_V", self.drift_um_per_s_per_V, positive=True)
        finite("voltage_V", self.voltage_V)
        if not isinstance(self.method, str) or not isinstance(self.timestamp, str):
            raise CalibrationError(f"{source}: method and timestamp must be strings")


def _is_required(f: Any) -> bool:
    return f.default is MISSING and f.default_factory is MISSING


_PAIR_FIELDS = {"stagnation_px", "stagnation_sigma_px", "streak_px", "streak_sigma_px",
                "velocimetry_px", "velocimetry_sigma_px"}


def _to_json_value(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, tuple | list):
        return [_to_json_value(e) for e in v]
    if isinstance(v, dict):
        return {str(k): _to_json_value(e) for k, e in v.items()}
    if isinstance(v, np.generic):
        return _to_json_value(v.item())
    return v


def _from_json_value(name: str, v: Any) -> Any:
    def num(e: Any) -> float:
        if e is None:
            return float("nan")
        if isinstance(e, bool) or not isinstance(e, int | float):
            raise ValueError(f"{name} must hold numbers, got {e!r}")
        return float(e)

    if name in _PAIR_FIELDS:
        if v is None and name not in ("stagnation_px", "stagnation_sigma_px"):
            return None
        if not isinstance(v, list) or len(v) != 2:
            raise ValueError(f"{name} must be a list of two numbers, got {v!r}")
        return (num(v[0]), num(v[1]))
    if name == "roi":
        if not isinstance(v, list) or len(v) != 4 or not all(
                isinstance(e, int) and not isinstance(e, bool) for e in v):
            raise ValueError(f"roi must be a list of four integers, got {v!r}")
        return tuple(v)
    if name in ("n_tracks", "n_vectors"):
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{name} must be an integer, got {v!r}")
        return v
    if name in ("method", "timestamp", "software_version"):
        if not isinstance(v, str):
            raise ValueError(f"{name} must be a string, got {v!r}")
        return v
    if name == "extra":
        if not isinstance(v, dict):
            raise ValueError(f"extra must be an object, got {v!r}")
        return v
    return num(v)
