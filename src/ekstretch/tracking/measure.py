"""Measurements of a clustered object, and one-call per-frame tracking (:func:`track_frame`).

Coordinates: x = image columns (elongational axis), y = image rows; a frame pixel ``(row, col)``
has its centre at ``(x_px, y_px) = (col, row)``. Positions are reported in µm relative to the
stagnation point ``(xs_px, ys_px)``::

    x_um = (col_centroid - xs_px) * pixel_um,   y_um = (row_centroid - ys_px) * pixel_um

Centroid weights are the background-subtracted pixel values clipped at 0 (``max(v - b, 0)``);
if they sum to 0 the centroid falls back to the unweighted mean of the cluster pixels. The
total intensity is the unclipped sum of ``v - b`` over the cluster (ADU). The background ``b``
(ADU) is passed in, or estimated: by :func:`track_frame` as the median of the non-bright
pixels of a sparse strided sample of the frame (≤ 256 pixels, see
:mod:`ekstretch.tracking.threshold`), by :func:`track_frame_local` (the default tracker) as
the median of an annulus around the object or of the frame's border.

``extension_x_um`` is the distance between the two ends of the cluster's x profile (the
background-subtracted intensity summed over the cluster's rows, per column), each end where
the profile falls to half of its level at that end (the maximum over the ``END_WINDOW_PX``
outermost columns), interpolated to sub-pixel; for a uniformly dyed line blurred by the PSF
this is the line's length, not inflated by the PSF tails above threshold. ``extent_x_um`` is
the pixel span ``(max - min + 1 px) * pixel_um`` of the cluster's columns and
``extension_y_um`` the same span of its rows. The principal axis comes from the
intensity-weighted second moments; ``angle_rad`` is measured from +x towards +y (image rows,
i.e. clockwise on screen), in (-π/2, π/2]. ``length_major_um``/``length_minor_um`` are the
projected extents (max - min + 1 px) of the pixel centres along the principal axes, and
``sigma_major_um``/``sigma_minor_um`` the weighted rms sizes along them.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
from numba import njit

from ekstretch.tracking.cluster import (
    DEFAULT_MAX_START_TRIES,
    DEFAULT_MIN_DENSITY,
    DEFAULT_NEIGHBORHOOD,
    ClusterWorkspace,
    _grow,
    check_cluster_params,
    check_frame,
    check_start,
    workspace_for,
)
from ekstretch.tracking.detect import _fill_residuals, _grow_det
from ekstretch.tracking.threshold import (
    DEFAULT_ANNULUS_GAP_PX,
    DEFAULT_ANNULUS_WIDTH_PX,
    DEFAULT_BORDER_PX,
    DEFAULT_DETECT_K_SIGMA,
    LOCAL_MAX_SAMPLES,
    _background_below,
    _local_stats,
    check_box,
)

__all__ = ["Measurement", "measure_cluster", "run_local", "track_frame", "track_frame_local"]

# layout of the kernel result vector
_N, _CX, _CY, _INT, _R0, _R1, _C0, _C1, _ANG, _LMAJ, _LMIN, _SMAJ, _SMIN, _BG, _XL, _XR = range(16)
_NRES = 16
#: the level of each end of the x profile is its maximum over this many outermost columns, px
END_WINDOW_PX = 6


@dataclass(frozen=True, slots=True)
class Measurement:
    """One frame's measurement of the tracked object.

    Attributes:
        found: False when the cluster is empty (no object); float fields are then NaN.
        x_um, y_um: intensity centroid relative to the stagnation point, µm.
        x_px, y_px: intensity centroid in the frame's pixel coordinates (col, row), px.
        extension_x_um: projected extension along x, µm: the distance between the two ends
            of the cluster's x profile, each where the profile falls to half of its level at
            that end (sub-pixel; free of the PSF tails above threshold, see
            ``_half_level_ends``).
        extension_y_um: projected extent along y (rows spanned × pixel), µm.
        intensity: background-subtracted total intensity of the cluster, ADU.
        n_pixels: number of cluster pixels.
        bbox: bounding box ``(x0, y0, w, h)`` in frame pixels; (0, 0, 0, 0) when not found.
        angle_rad: principal-axis angle from +x towards +y, rad, in (-π/2, π/2].
        length_major_um, length_minor_um: projected extents along the principal axes, µm.
        sigma_major_um, sigma_minor_um: weighted rms sizes along the principal axes, µm.
        background: background level subtracted, ADU.
        threshold: brightness threshold used, ADU.
        touches_edge: True if the cluster touches the frame border.
        extent_x_um: columns spanned by the cluster × pixel, µm (includes the PSF tails).
        noise_sigma: robust noise sigma of the detection image around the object, ADU (NaN
            when the threshold was not automatic-local, i.e. from :func:`track_frame`).
    """

    found: bool
    x_um: float
    y_um: float
    x_px: float
    y_px: float
    extension_x_um: float
    extension_y_um: float
    intensity: float
    n_pixels: int
    bbox: tuple[int, int, int, int]
    angle_rad: float
    length_major_um: float
    length_minor_um: float
    sigma_major_um: float
    sigma_minor_um: float
    background: float
    threshold: float
    touches_edge: bool
    extent_x_um: float = math.nan
    noise_sigma: float = math.nan

    @classmethod
    def empty(
        cls, background: float = math.nan, threshold: float = math.nan,
        noise_sigma: float = math.nan,
    ) -> Measurement:
        """The "no object" measurement."""
        nan = math.nan
        return cls(
            False,
            nan,
            nan,
            nan,
            nan,
            nan,
            nan,
            0.0,
            0,
            (0, 0, 0, 0),
            nan,
            nan,
            nan,
            nan,
            nan,
            float(background),
            float(threshold),
            False,
            nan,
            float(noise_sigma),
        )


@njit(cache=True, inline="always")
def _row_of(p, nx, inv_nx):  # pragma: no cover - numba
    """``p // nx`` for a flat index ``p >= 0`` by a multiplication (exact: corrected by one
    where the rounded product falls on the wrong side of a row boundary)."""
    r = int(p * inv_nx)
    if r * nx > p:
        r -= 1
    elif (r + 1) * nx <= p:
        r += 1
    return r


@njit(cache=True)
def _measure(frame, idx, n, bg, res):  # pragma: no cover - numba
    """Moments of the cluster pixels ``idx[:n]`` (flat indices) into ``res``."""
    nx = frame.shape[1]
    inv_nx = 1.0 / nx
    res[:] = np.nan
    res[_N] = n
    res[_BG] = bg
    res[_INT] = 0.0
    if n == 0:
        return
    prof = np.zeros(nx)  # the x profile (see _half_level_ends), by frame column
    # shift coordinates to the first pixel to keep the moment sums well conditioned
    p0 = idx[0]
    ry = p0 // nx
    rx = p0 - ry * nx
    sw = 0.0
    swx = 0.0
    swy = 0.0
    swxx = 0.0
    swyy = 0.0
    swxy = 0.0
    sx = 0.0
    sy = 0.0
    total = 0.0
    rmin = ry
    rmax = ry
    cmin = rx
    cmax = rx
    for i in range(n):
        p = idx[i]
        r = _row_of(p, nx, inv_nx)
        c = p - r * nx
        v = float(frame[r, c]) - bg
        total += v
        w = v if v > 0.0 else 0.0
        prof[c] += w
        x = float(c - rx)
        y = float(r - ry)
        sw += w
        swx += w * x
        swy += w * y
        swxx += w * x * x
        swyy += w * y * y
        swxy += w * x * y
        sx += x
        sy += y
        rmin = min(rmin, r)
        rmax = max(rmax, r)
        cmin = min(cmin, c)
        cmax = max(cmax, c)
    if sw > 0.0:
        mx = swx / sw
        my = swy / sw
        mu20 = swxx / sw - mx * mx
        mu02 = swyy / sw - my * my
        mu11 = swxy / sw - mx * my
    else:  # no positive weight: unweighted moments
        mx = sx / n
        my = sy / n
        mu20 = 0.0
        mu02 = 0.0
        mu11 = 0.0
        for i in range(n):
            p = idx[i]
            r = p // nx
            c = p - r * nx
            dx = (c - rx) - mx
            dy = (r - ry) - my
            mu20 += dx * dx
            mu02 += dy * dy
            mu11 += dx * dy
        mu20 /= n
        mu02 /= n
        mu11 /= n
    angle = 0.5 * math.atan2(2.0 * mu11, mu20 - mu02)
    if angle <= -0.5 * math.pi:
        angle += math.pi
    ca = math.cos(angle)
    sa = math.sin(angle)
    pmin = np.inf
    pmax = -np.inf
    qmin = np.inf
    qmax = -np.inf
    for i in range(n):
        p = idx[i]
        r = _row_of(p, nx, inv_nx)
        c = p - r * nx
        dx = (c - rx) - mx
        dy = (r - ry) - my
        a = dx * ca + dy * sa
        b = -dx * sa + dy * ca
        pmin = min(pmin, a)
        pmax = max(pmax, a)
        qmin = min(qmin, b)
        qmax = max(qmax, b)
    tr = 0.5 * (mu20 + mu02)
    disc = math.sqrt(max(0.25 * (mu20 - mu02) ** 2 + mu11 * mu11, 0.0))
    res[_CX] = mx + rx
    res[_CY] = my + ry
    res[_INT] = total
    res[_R0] = rmin
    res[_R1] = rmax
    res[_C0] = cmin
    res[_C1] = cmax
    res[_ANG] = angle
    res[_LMAJ] = pmax - pmin + 1.0
    res[_LMIN] = qmax - qmin + 1.0
    res[_SMAJ] = math.sqrt(max(tr + disc, 0.0))
    res[_SMIN] = math.sqrt(max(tr - disc, 0.0))
    _half_level_ends(prof[cmin : cmax + 1], res)


@njit(cache=True)
def _half_level_ends(prof, res):  # pragma: no cover - numba
    """Sub-pixel x of the cluster's two ends: where its x profile (background-subtracted
    intensity summed over the cluster's rows) falls to half of the level at that end.

    For a uniformly dyed line blurred by the PSF the half level sits exactly at the end, so
    the extension is not inflated by the PSF tails above threshold; a crossing outside the
    cluster falls back to the cluster's pixel edge. ``prof``: the profile over the cluster's
    columns (summed by :func:`_measure`, in the cluster's pixel order).
    """
    m = prof.shape[0]
    w = min(END_WINDOW_PX, m)
    lev = 0.0
    for i in range(w):
        lev = max(lev, prof[i])
    half = 0.5 * lev
    xl = -0.5
    for i in range(m):
        if prof[i] >= half:
            if i > 0 and prof[i] > prof[i - 1]:
                xl = (i - 1) + (half - prof[i - 1]) / (prof[i] - prof[i - 1])
            elif i > 0:
                xl = i - 0.5
            break
    lev = 0.0
    for i in range(m - w, m):
        lev = max(lev, prof[i])
    half = 0.5 * lev
    xr = m - 0.5
    for i in range(m - 1, -1, -1):
        if prof[i] >= half:
            if i < m - 1 and prof[i] > prof[i + 1]:
                xr = (i + 1) - (half - prof[i + 1]) / (prof[i] - prof[i + 1])
            elif i < m - 1:
                xr = i + 0.5
            break
    # ends relative to the first column, so the extension does not depend on where the
    # cluster sits in the frame (to the last bit)
    res[_XL] = max(xl, -0.5)
    res[_XR] = min(xr, m - 0.5)


@njit(cache=True)
def _track(
    frame,
    thr,
    bg,
    estimate_bg,
    max_samples,
    start_y,
    start_x,
    half,
    min_density,
    max_tries,
    max_r2,
    stamp,
    gen,
    ibuf,
    fbuf,
    tbuf,
):  # pragma: no cover - numba
    """Background + cluster + moments in one call (one dispatch on the hot path).

    ``tbuf`` = [result vector (_NRES) | background samples (max_samples)].
    """
    res = tbuf[:_NRES]
    if estimate_bg:
        bg = _background_below(frame, thr, max_samples, tbuf[_NRES:])
    n, _, _ = _grow(
        frame, thr, start_y, start_x, half, min_density, max_tries, max_r2, stamp, gen, ibuf, fbuf
    )
    npx = frame.shape[0] * frame.shape[1]
    _measure(frame, ibuf[npx : 2 * npx], n, bg, res)


def _to_measurement(
    res: np.ndarray,
    shape: tuple[int, int],
    stagnation_xy: tuple[float, float],
    pixel_um: float,
    threshold: float,
    noise_sigma: float = math.nan,
    x0: int = 0,
    y0: int = 0,
) -> Measurement:
    """The result vector as a Measurement; ``x_px``, ``y_px`` and ``bbox`` shifted by
    ``(x0, y0)``."""
    n, cx, cy, intensity, r0, r1, c0, c1, ang, lmaj, lmin, smaj, smin, bg, xl, xr = res.tolist()
    if n == 0:
        return Measurement.empty(bg, threshold, noise_sigma)
    xs, ys = stagnation_xy
    r0, r1, c0, c1 = int(r0), int(r1), int(c0), int(c1)
    ny, nx = shape
    return Measurement(
        True,
        (cx - xs) * pixel_um,
        (cy - ys) * pixel_um,
        cx + x0 if x0 else cx,
        cy + y0 if y0 else cy,
        (xr - xl) * pixel_um,
        (r1 - r0 + 1) * pixel_um,
        intensity,
        int(n),
        (c0 + x0, r0 + y0, c1 - c0 + 1, r1 - r0 + 1),
        ang,
        lmaj * pixel_um,
        lmin * pixel_um,
        smaj * pixel_um,
        smin * pixel_um,
        bg,
        threshold,
        r0 == 0 or c0 == 0 or r1 == ny - 1 or c1 == nx - 1,
        (c1 - c0 + 1) * pixel_um,
        noise_sigma,
    )


def _check_pixel_um(pixel_um: float) -> float:
    pixel_um = float(pixel_um)
    if not (math.isfinite(pixel_um) and pixel_um > 0):
        raise ValueError(f"pixel_um must be a finite number > 0 (µm), got {pixel_um!r}")
    return pixel_um


def measure_cluster(
    frame: np.ndarray,
    pixels: np.ndarray,
    stagnation_px: tuple[float, float],
    pixel_um: float,
    background: float,
    threshold: float = math.nan,
) -> Measurement:
    """Measure given cluster pixels of ``frame``.

    Args:
        frame: 2-D image, ADU.
        pixels: ``(n, 2)`` ``(row, col)`` cluster pixels (e.g. from ``cluster_frame``).
        stagnation_px: stagnation point ``(x_px, y_px)`` in frame pixels.
        pixel_um: pixel size in the sample plane, µm.
        background: background level to subtract, ADU.
        threshold: threshold that produced the cluster (only recorded), ADU.

    Raises:
        ValueError: if ``pixels`` is not ``(n, 2)`` or lies outside the frame.
    """
    frame = check_frame(frame)
    xs, ys = check_start(stagnation_px, "stagnation_px")
    pixel_um = _check_pixel_um(pixel_um)
    pixels = np.asarray(pixels)
    if pixels.ndim != 2 or pixels.shape[1] != 2 or pixels.dtype.kind not in "iu":
        raise ValueError(
            f"pixels must be an (n, 2) integer array of (row, col), got "
            f"{pixels.shape} {pixels.dtype}"
        )
    ny, nx = frame.shape
    if len(pixels) and (pixels.min() < 0 or pixels[:, 0].max() >= ny or pixels[:, 1].max() >= nx):
        raise ValueError(f"pixels lie outside the frame of shape {frame.shape}")
    background = float(background)
    if not math.isfinite(background):
        raise ValueError(f"background must be finite (ADU), got {background!r}")
    flat = (pixels[:, 0].astype(np.int64) * nx + pixels[:, 1]).astype(np.int64)
    res = np.empty(_NRES, dtype=np.float64)
    _measure(frame, flat, len(flat), background, res)
    return _to_measurement(res, frame.shape, (xs, ys), pixel_um, float(threshold))


BACKGROUND_SAMPLES = 256
"""Pixels sampled (strided grid) for the per-frame background estimate of :func:`track_frame`."""


class _TrackBuffers:
    """Small per-thread buffer for :func:`track_frame`: result vector + background samples."""

    def __init__(self) -> None:
        self.tbuf = np.empty(_NRES + BACKGROUND_SAMPLES, dtype=np.float64)
        self.res = self.tbuf[:_NRES]


_tls = threading.local()


def _buffers_for_thread() -> _TrackBuffers:
    buf: _TrackBuffers | None = getattr(_tls, "buffers", None)
    if buf is None:
        buf = _tls.buffers = _TrackBuffers()
    return buf


def track_frame(
    frame: np.ndarray,
    stagnation_px: tuple[float, float],
    pixel_um: float,
    threshold: float,
    neighborhood: int = DEFAULT_NEIGHBORHOOD,
    min_density: int = DEFAULT_MIN_DENSITY,
    *,
    start_px: tuple[float, float] | None = None,
    background: float | None = None,
    max_start_tries: int = DEFAULT_MAX_START_TRIES,
    max_start_radius_px: float | None = None,
    workspace: ClusterWorkspace | None = None,
) -> Measurement:
    """Threshold, cluster, centroid and extension of one frame (the hot path, numba).

    Args:
        frame: 2-D image (rows, cols), integer or float dtype, ADU. NaN/±inf pixels are
            never bright (treated as missing), and are ignored by the background estimate.
        stagnation_px: stagnation point ``(x_px, y_px)`` = (col, row) in frame pixels; origin
            of the reported ``x_um, y_um``. May lie outside the frame (e.g. for an ROI).
        pixel_um: pixel size in the sample plane, µm.
        threshold: brightness threshold, ADU (bright = ``value > threshold``); see
            :mod:`ekstretch.tracking.threshold` for the automatic one.
        neighborhood: side of the square density neighbourhood, px (odd).
        min_density: minimum number of other bright pixels in the neighbourhood.
        start_px: where the cluster search starts, ``(x_px, y_px)`` (default: the stagnation
            point; a tracker passes the previous centroid).
        background: background level, ADU (default: estimated from a sparse sample).
        max_start_tries: bright start pixels tried, nearest first, before "no object".
        max_start_radius_px: start pixels must lie within this distance of the start, px.
        workspace: work arrays to reuse (default: a thread-local cache by frame shape).

    Returns:
        The :class:`Measurement` (``found=False`` for no object).

    Raises:
        TypeError, ValueError: on bad input (dtype, shape, non-finite parameters).
    """
    frame = check_frame(frame)
    xs, ys = check_start(stagnation_px, "stagnation_px")
    sx, sy = (xs, ys) if start_px is None else check_start(start_px, "start_px")
    pixel_um = _check_pixel_um(pixel_um)
    threshold = float(threshold)
    if math.isnan(threshold):
        raise ValueError("threshold must be a number (ADU), got NaN")
    half, max_r2 = check_cluster_params(
        neighborhood, min_density, max_start_tries, max_start_radius_px
    )
    if background is None:
        estimate, bg = True, 0.0
    else:
        estimate, bg = False, float(background)
        if not math.isfinite(bg):
            raise ValueError(f"background must be finite (ADU), got {background!r}")
    ws = workspace_for(frame.shape) if workspace is None else workspace
    if ws.shape != frame.shape:
        raise ValueError(f"workspace is for shape {ws.shape}, frame has shape {frame.shape}")
    buf = _buffers_for_thread()
    ws.reserve(2 * half + 1)
    _track(
        frame,
        threshold,
        bg,
        estimate,
        BACKGROUND_SAMPLES,
        sy,
        sx,
        half,
        int(min_density),
        int(max_start_tries),
        max_r2,
        ws.stamp,
        ws.next_gen(),
        ws.ibuf,
        ws.fbuf,
        buf.tbuf,
    )
    return _to_measurement(buf.res, frame.shape, (xs, ys), pixel_um, threshold)


# --------------------------------------------------------------------------------------------
# the default tracker: local background, smoothed detection image, automatic threshold
# --------------------------------------------------------------------------------------------

_EXTRA = 11  # threshold, det median, det sigma, n samples, region, plane (5), raw sigma


@njit(cache=True, nogil=True)
def _track_local(
    frame, resid, bits, spans, prefilter, thr_in, k_sigma, bg_in, has_box, r0, r1,
    c0, c1, gap, width, border, max_samples, raw_buf, det_buf, aux, plane, start_y, start_x,
    half, min_density, max_tries, max_r2, stamp, gen, ibuf, fbuf, res, extra,
):  # pragma: no cover - numba
    """Local background + detection image + threshold + cluster + moments, one dispatch.

    With a sloped background plane the clustering reads the 3×3 binomial smoothing of the
    residual ``float32(frame − plane)``, NaN where the residual is ``<= 0`` (prefilter), each
    value computed where it is first read (:mod:`ekstretch.tracking.detect`: ``bits``
    receives whether each is bright, in the row spans ``spans`` of generation ``gen``), and
    ``resid`` (float32) receives the residuals of the cluster's pixels, on which the moments
    are taken with background 0; without the
    prefilter ``resid`` receives the whole residual image and the clustering reads it. With a
    constant background ``b0`` (no slope, a given threshold or background) the same is done on
    the frame itself against ``threshold + b0``.
    ``thr_in``/``bg_in`` NaN mean automatic/estimated; a given ``thr_in`` is absolute (ADU).
    """
    ny, nx = frame.shape
    med, sigma, sigma_raw, ns, region = _local_stats(
        frame, prefilter, has_box, r0, r1, c0, c1, gap, width, border, max_samples, raw_buf,
        det_buf, aux, plane,
    )
    b0 = plane[0]
    sx = plane[1]
    sy = plane[2]
    rc = plane[3]
    cc = plane[4]
    if ns == 0:
        b0 = bg_in if math.isfinite(bg_in) else 0.0
        sx = 0.0
        sy = 0.0
        thr = thr_in - b0 if math.isfinite(thr_in) or math.isinf(thr_in) else np.inf
    elif math.isnan(thr_in) and math.isnan(bg_in):
        thr = med + k_sigma * sigma
    else:  # a constant background
        b0 = bg_in if not math.isnan(bg_in) else np.median(raw_buf[:ns].copy())
        sx = 0.0
        sy = 0.0
        if math.isnan(thr_in):
            thr = np.median(det_buf[:ns] - b0) + k_sigma * sigma
        else:
            thr = thr_in - b0
    npx = ny * nx
    idx = ibuf[npx : 2 * npx]
    if sx == 0.0 and sy == 0.0:
        # a constant background: work on the frame itself (no residual image)
        thr_abs = thr + b0
        if prefilter:  # the detection image, computed where the clustering reads it
            n, _, _ = _grow_det(frame, bits, spans, False, b0, 0.0, 0.0, 0.0, 0.0,
                                b0, thr_abs, start_y, start_x, half, min_density, max_tries,
                                max_r2, gen, ibuf, fbuf)
        else:
            n, _, _ = _grow(frame, thr_abs, start_y, start_x, half, min_density, max_tries,
                            max_r2, stamp, gen, ibuf, fbuf)
        _measure(frame, idx, n, b0, res)
    else:
        if prefilter:  # the residuals' detection image, where the clustering reads it
            n, _, _ = _grow_det(frame, bits, spans, True, b0, sx, sy, rc, cc, 0.0,
                                thr, start_y, start_x, half, min_density, max_tries, max_r2,
                                gen, ibuf, fbuf)
            _fill_residuals(frame, resid, idx, n, b0, sx, sy, rc, cc)
        else:
            for r in range(ny):
                off = b0 + sy * (r - rc) - sx * cc
                for c in range(nx):
                    resid[r, c] = float(frame[r, c]) - (off + sx * c)
            n, _, _ = _grow(resid, thr, start_y, start_x, half, min_density, max_tries, max_r2,
                            stamp, gen, ibuf, fbuf)
        _measure(resid, idx, n, 0.0, res)
    extra[0] = thr
    extra[1] = med
    extra[2] = sigma
    extra[3] = ns
    extra[4] = region
    extra[5] = b0
    extra[6] = sx
    extra[7] = sy
    extra[8] = rc
    extra[9] = cc
    extra[10] = sigma_raw


class _LocalBuffers:
    """Per-thread buffers of :func:`track_frame_local`."""

    def __init__(self) -> None:
        self.res = np.empty(_NRES, dtype=np.float64)
        self.extra = np.empty(_EXTRA, dtype=np.float64)
        self.raw = np.empty(LOCAL_MAX_SAMPLES, dtype=np.float64)
        self.det = np.empty(LOCAL_MAX_SAMPLES, dtype=np.float64)
        self.aux = np.empty((LOCAL_MAX_SAMPLES, 3), dtype=np.float64)
        self.plane = np.empty(5, dtype=np.float64)


def _local_buffers_for_thread() -> _LocalBuffers:
    buf: _LocalBuffers | None = getattr(_tls, "local_buffers", None)
    if buf is None:
        buf = _tls.local_buffers = _LocalBuffers()
    return buf


def track_frame_local(
    frame: np.ndarray,
    stagnation_px: tuple[float, float],
    pixel_um: float,
    threshold: float | None = None,
    neighborhood: int = DEFAULT_NEIGHBORHOOD,
    min_density: int = DEFAULT_MIN_DENSITY,
    *,
    k_sigma: float = DEFAULT_DETECT_K_SIGMA,
    prefilter: bool = True,
    box: tuple[int, int, int, int] | None = None,
    start_px: tuple[float, float] | None = None,
    background: float | None = None,
    max_start_tries: int = DEFAULT_MAX_START_TRIES,
    max_start_radius_px: float | None = None,
    gap_px: int = DEFAULT_ANNULUS_GAP_PX,
    width_px: int = DEFAULT_ANNULUS_WIDTH_PX,
    border_px: int = DEFAULT_BORDER_PX,
    workspace: ClusterWorkspace | None = None,
) -> Measurement:
    """One frame with a *local* background and threshold (the default tracker, numba).

    1. Detection image: the frame smoothed by a 3×3 binomial kernel ([1, 2, 1]/4 along rows
       and columns; ``prefilter=True``), or the raw frame.
    2. Local background from the pixels around the object: the rectangular annulus
       ``gap_px … gap_px + width_px`` outside ``box`` (the last frame's bounding box), or the
       frame's border (``border_px`` wide) without a box; see
       :func:`ekstretch.tracking.threshold.local_stats`. The background ``b(x, y)`` is a plane
       fitted robustly to the raw pixels there (a constant — ``background``, or their median
       — when ``threshold`` or ``background`` is given); the detection image's noise sigma is
       the robust sigma of its residuals from that plane (a gradient does not inflate it).
    3. Threshold, relative to ``b``: the detection image's median residual there +
       ``k_sigma`` · its sigma (or the given absolute ``threshold``). With the prefilter,
       pixels whose raw value is not above ``b`` are never bright (a hot pixel spread over
       3×3 by the smoothing has no density).
    4. The paper's density clustering on the detection image from ``start_px``; centroid,
       intensity and extensions from the **raw** pixels of the cluster minus ``b``
       (see :func:`measure_cluster`).

    Returns:
        The :class:`Measurement`; ``background`` and ``threshold`` are the plane and the
        threshold at the centroid (at the start point if no object), ADU; ``noise_sigma`` is
        the detection image's local sigma.

    Raises:
        TypeError, ValueError: on bad input.
    """
    frame = check_frame(frame)
    xs, ys = check_start(stagnation_px, "stagnation_px")
    sx, sy = (xs, ys) if start_px is None else check_start(start_px, "start_px")
    pixel_um = _check_pixel_um(pixel_um)
    if threshold is None:
        thr_in = math.nan
    else:
        thr_in = float(threshold)
        if math.isnan(thr_in):
            raise ValueError("threshold must be a number (ADU), got NaN")
    if not (math.isfinite(k_sigma) and k_sigma >= 0):
        raise ValueError(f"k_sigma must be a finite number >= 0, got {k_sigma!r}")
    if background is None:
        bg_in = math.nan
    else:
        bg_in = float(background)
        if not math.isfinite(bg_in):
            raise ValueError(f"background must be finite (ADU), got {background!r}")
    for name, v in (("gap_px", gap_px), ("width_px", width_px), ("border_px", border_px)):
        if not isinstance(v, int | np.integer) or v < (0 if name == "gap_px" else 1):
            raise ValueError(f"{name} must be a non-negative integer (px), got {v!r}")
    has_box, r0, r1, c0, c1 = check_box(box)
    half, max_r2 = check_cluster_params(
        neighborhood, min_density, max_start_tries, max_start_radius_px
    )
    ws = workspace_for(frame.shape) if workspace is None else workspace
    if ws.shape != frame.shape:
        raise ValueError(f"workspace is for shape {ws.shape}, frame has shape {frame.shape}")
    return run_local(frame, xs, ys, sx, sy, pixel_um, thr_in, float(k_sigma), bg_in,
                     bool(prefilter), has_box, r0, r1, c0, c1, int(gap_px), int(width_px),
                     int(border_px), half, int(min_density), int(max_start_tries), max_r2, ws)


def run_local(
    frame: np.ndarray, xs: float, ys: float, sx: float, sy: float, pixel_um: float,
    thr_in: float, k_sigma: float, bg_in: float, prefilter: bool, has_box: bool, r0: int,
    r1: int, c0: int, c1: int, gap: int, width: int, border: int, half: int, min_density: int,
    max_tries: int, max_r2: float, ws: ClusterWorkspace, x0: int = 0, y0: int = 0,
) -> Measurement:
    """:func:`track_frame_local` on validated input (the live tracker validates its settings
    once): stagnation ``(xs, ys)`` and start ``(sx, sy)`` in frame px, ``thr_in``/``bg_in``
    NaN for automatic/estimated, the box as inclusive rows/cols, ``half``/``max_r2`` from
    :func:`~ekstretch.tracking.cluster.check_cluster_params`, ``ws`` for the frame's shape.
    ``x_px``, ``y_px`` and ``bbox`` of the result are shifted by the origin ``(x0, y0)`` (the
    frame's position on the sensor); everything else is in the frame's coordinates."""
    ws.reserve(2 * half + 1)
    buf = _local_buffers_for_thread()
    _track_local(
        frame, ws.resid_image(), ws.det_bits(), ws.spans, prefilter, thr_in,
        k_sigma, bg_in, has_box, r0, r1, c0, c1, gap, width, border, LOCAL_MAX_SAMPLES,
        buf.raw, buf.det, buf.aux, buf.plane, sy, sx, half, min_density,
        max_tries, max_r2, ws.stamp, ws.next_gen(), ws.ibuf, ws.fbuf,
        buf.res, buf.extra,
    )  # fmt: skip
    thr, _, sigma, _, _, b0, slope_x, slope_y, rc, cc, _ = buf.extra.tolist()
    res = buf.res
    at_x, at_y = (res[_CX], res[_CY]) if res[_N] > 0 else (sx, sy)
    bg = b0 + slope_x * (at_x - cc) + slope_y * (at_y - rc)
    if not math.isfinite(bg):
        bg = b0
    res[_BG] = bg  # the plane at the object (the moments were taken relative to the plane)
    return _to_measurement(res, frame.shape, (xs, ys), pixel_um, thr + bg, sigma, x0, y0)
