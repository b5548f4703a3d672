"""Tracer velocimetry (pure cores): the twin's tracer-sample calibration method.

Per-frame centroids (:func:`detect_particles`), trackpy linking with deterministic track labels
(:func:`link_tracks`), displacement / frame time (:func:`velocity_samples`), and a robust fit of
u = ε̇(x − xs) + u0, v = −ε̇(y − ys) + v0 with one offset pair per movie (zero for the reference
movie) → stagnation point, strain rate and offsets (:func:`fit_flow`); the x-drift per volt from
the offsets of step movies (:func:`drift_per_volt`). It needs tens of free particles: on an
instrument at the paper's dilute concentration use :mod:`ekstretch.calibration.held` instead.
Coordinates are image index px (x = column, y = row).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields

import numpy as np
import pandas as pd
from scipy import optimize

from ekstretch.calibration.record import CalibrationError
from ekstretch.tracking.cluster import check_frame
from ekstretch.tracking.search import find_candidates

__all__ = [
    "FlowFit",
    "VelocitySamples",
    "detect_particles",
    "drift_per_volt",
    "fit_flow",
    "link_tracks",
    "velocity_samples",
]

_MAD_TO_SIGMA = 1.4826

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
    the labels depend only on which detections were linked (the determinism fix of branch
    ``det``)."""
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
        assert frame_s is not None  # checked above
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


