"""Background statistics and the brightness threshold that turns a frame into a binary image.

All statistics are computed from a sparse, regular sub-sample of the frame (at most
``max_samples`` pixels on a strided grid), so their cost does not grow with the frame size.
Non-finite pixels (NaN, ±inf) are never sampled and are never *bright* anywhere in the
tracker (see :func:`ekstretch.tracking.cluster.cluster_from_seed`).

Automatic threshold (ADU)::

    threshold = median + k_sigma * sigma,   sigma = 1.4826 * MAD

where median and MAD (median absolute deviation) are taken over the sampled pixels. For a
Gaussian background 1.4826·MAD is the standard deviation, and it is insensitive to the few
object pixels in the sample. When the MAD is 0 (flat or coarsely quantised background) sigma
falls back to the sample standard deviation; when that is 0 too (constant frame) the threshold
equals the median, so a constant frame has no bright pixel (brightness is ``value > threshold``).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
from numba import njit

from ekstretch.tracking.cluster import check_frame

__all__ = [
    "DEFAULT_K_SIGMA",
    "DEFAULT_MAX_SAMPLES",
    "BackgroundStats",
    "auto_threshold",
    "background_stats",
    "estimate_background",
    "resolve_threshold",
    "threshold_and_background",
]

DEFAULT_K_SIGMA = 5.0
"""Default number of robust standard deviations above the median for the auto threshold."""

DEFAULT_MAX_SAMPLES = 1024
"""Default maximum number of sampled pixels for background statistics."""

_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True, slots=True)
class BackgroundStats:
    """Robust background statistics of a frame (ADU).

    Attributes:
        median: median of the sampled finite pixels, ADU.
        sigma: robust standard deviation (1.4826·MAD, fallback std), ADU.
        n_samples: number of finite pixels sampled.
    """

    median: float
    sigma: float
    n_samples: int


@njit(cache=True)
def _sample_grid(frame, max_samples, buf):  # pragma: no cover - numba
    """Copy finite pixels of a strided grid (≤ max_samples points) into ``buf``; return count."""
    ny, nx = frame.shape
    side = max(1, int(math.sqrt(max_samples)))
    sy = (ny + side - 1) // side
    sx = (nx + side - 1) // side
    # offset the grid by half a stride so it does not sit on the frame border
    n = 0
    for r in range(sy // 2, ny, sy):
        for c in range(sx // 2, nx, sx):
            v = float(frame[r, c])
            if math.isfinite(v) and n < buf.shape[0]:
                buf[n] = v
                n += 1
    return n


@njit(cache=True)
def _median_sigma(frame, max_samples, buf):  # pragma: no cover - numba
    """Median and robust sigma of the sampled pixels; (nan, nan, 0) when none is finite."""
    n = _sample_grid(frame, max_samples, buf)
    if n == 0:
        return np.nan, np.nan, 0
    s = buf[:n]
    med = np.median(s)
    dev = np.abs(s - med)
    sigma = _MAD_TO_SIGMA * np.median(dev)
    if sigma == 0.0:
        sigma = np.std(s)
    return med, sigma, n


@njit(cache=True)
def _background_below(frame, threshold, max_samples, buf):  # pragma: no cover - numba
    """Median of the sampled pixels that are not bright (≤ threshold).

    Falls back to the median of all samples when every sample is bright, and to 0.0 when no
    sample is finite.
    """
    return _median_below(buf, _sample_grid(frame, max_samples, buf), threshold)


@njit(cache=True)
def _median_below(buf, n, threshold):  # pragma: no cover - numba
    """:func:`_background_below` of the samples ``buf[:n]`` (reorders them)."""
    if n == 0:
        return 0.0
    m = 0
    for i in range(n):
        if buf[i] <= threshold:
            buf[m] = buf[i]
            m += 1
    if m == 0:
        return np.median(buf[:n])
    return np.median(buf[:m])


@njit(cache=True)
def _levels(frame, threshold, auto, k_sigma, max_samples, buf):  # pragma: no cover - numba
    """(threshold, background) from one sample of the frame: :func:`auto_threshold` (when
    ``auto``, else ``threshold``) and :func:`estimate_background` at it, the same values."""
    med, sigma, n = _median_sigma(frame, max_samples, buf)  # leaves the samples in buf
    if auto:
        threshold = np.inf if n == 0 else med + k_sigma * sigma
    return threshold, _median_below(buf, n, threshold)


def _buffer(max_samples: int) -> np.ndarray:
    if not isinstance(max_samples, int | np.integer) or max_samples < 1:
        raise ValueError(f"max_samples must be a positive integer, got {max_samples!r}")
    # the strided grid holds at most side² ≤ max_samples points
    return np.empty(int(max_samples), dtype=np.float64)


def background_stats(frame: np.ndarray, max_samples: int = DEFAULT_MAX_SAMPLES) -> BackgroundStats:
    """Robust median and sigma (ADU) of a 2-D frame from ≤ ``max_samples`` strided pixels.

    Raises:
        TypeError, ValueError: for a non-array, non-numeric or non-2-D ``frame``.
    """
    frame = check_frame(frame)
    med, sigma, n = _median_sigma(frame, max_samples, _buffer(max_samples))
    return BackgroundStats(median=float(med), sigma=float(sigma), n_samples=int(n))


def auto_threshold(
    frame: np.ndarray, k_sigma: float = DEFAULT_K_SIGMA, max_samples: int = DEFAULT_MAX_SAMPLES
) -> float:
    """Automatic threshold ``median + k_sigma·sigma`` (ADU); see the module docstring.

    Returns ``+inf`` (nothing is bright) when the frame holds no finite pixel.

    Raises:
        ValueError: if ``k_sigma`` is negative or not finite; TypeError/ValueError for a bad frame.
    """
    if not math.isfinite(k_sigma) or k_sigma < 0:
        raise ValueError(f"k_sigma must be a finite number >= 0, got {k_sigma!r}")
    stats = background_stats(frame, max_samples)
    if stats.n_samples == 0:
        return math.inf
    return stats.median + k_sigma * stats.sigma


def resolve_threshold(
    frame: np.ndarray,
    threshold: float | None,
    k_sigma: float = DEFAULT_K_SIGMA,
    max_samples: int = DEFAULT_MAX_SAMPLES,
) -> float:
    """Return ``threshold`` if given (fixed, ADU), else :func:`auto_threshold` of ``frame``.

    Raises:
        ValueError: if a fixed ``threshold`` is NaN.
    """
    if threshold is None:
        return auto_threshold(frame, k_sigma, max_samples)
    threshold = float(threshold)
    if math.isnan(threshold):
        raise ValueError("threshold must be a number (ADU), got NaN")
    return threshold


def threshold_and_background(
    frame: np.ndarray,
    threshold: float | None,
    k_sigma: float = DEFAULT_K_SIGMA,
    max_samples: int = DEFAULT_MAX_SAMPLES,
) -> tuple[float, float]:
    """:func:`resolve_threshold` and :func:`estimate_background` at it, in one pass over one
    sample of the frame (the same values; ``frame`` must have passed ``check_frame``).

    Raises:
        ValueError: as :func:`resolve_threshold`.
    """
    if threshold is None:
        if not math.isfinite(k_sigma) or k_sigma < 0:
            raise ValueError(f"k_sigma must be a finite number >= 0, got {k_sigma!r}")
        thr, auto = 0.0, True
    else:
        thr, auto = float(threshold), False
        if math.isnan(thr):
            raise ValueError("threshold must be a number (ADU), got NaN")
    thr, bg = _levels(frame, thr, auto, float(k_sigma), max_samples, _sample_buffer(max_samples))
    return float(thr), float(bg)


_tls = threading.local()


def _sample_buffer(max_samples: int) -> np.ndarray:
    """:func:`_buffer`, kept per thread between calls (the search's hot path)."""
    buf: np.ndarray | None = getattr(_tls, "samples", None)
    if buf is None or buf.shape[0] != max_samples:
        buf = _tls.samples = _buffer(max_samples)
    return buf


def estimate_background(
    frame: np.ndarray, threshold: float, max_samples: int = DEFAULT_MAX_SAMPLES
) -> float:
    """Background level (ADU): median of the sampled pixels that are not bright.

    Falls back to the median of all samples when every sampled pixel is bright, and to 0.0
    when the frame holds no finite pixel.
    """
    frame = check_frame(frame)
    return float(_background_below(frame, float(threshold), max_samples, _buffer(max_samples)))


# --------------------------------------------------------------------------------------------
# local background (rectangular annulus) and the smoothed detection image
# --------------------------------------------------------------------------------------------

DEFAULT_DETECT_K_SIGMA = 3.5
"""Default factor of the automatic threshold on the smoothed detection image (chosen by
``benchmarks/bench_tracker_snr.py``; see docs/tracking.md)."""

DEFAULT_ANNULUS_GAP_PX = 3
"""Gap between the object's bounding box and the background annulus, px."""

DEFAULT_ANNULUS_WIDTH_PX = 8
"""Width of the background annulus, px."""

DEFAULT_BORDER_PX = 4
"""Width of the frame border used as the background region when no object box is known, px."""

LOCAL_MAX_SAMPLES = 400
"""Most pixels sampled from the annulus / border (strided) for the local statistics."""

MIN_LOCAL_SAMPLES = 24
"""Fewer annulus samples than this (box at the frame edge) fall back to the whole frame."""

PLANE_GAIN = 0.5
"""The fitted background slopes are used only if they cut the region's robust spread below
this fraction of a constant background's; otherwise the background is the median."""

SMOOTH_NOISE_FACTOR = 0.375
"""Noise sigma of the 3×3 binomial-smoothed image over that of white pixel noise:
√(Σ w²) = (1 + 4 + 1)/16 for the kernel [1, 2, 1]/4 ⊗ [1, 2, 1]/4 (for reference; the
tracker measures the smoothed image's sigma directly)."""


@njit(cache=True, inline="always")
def _row3(frame, r, c, cl, cr):  # pragma: no cover - numba
    return (float(frame[r, cl]) + 2.0 * float(frame[r, c]) + float(frame[r, cr])) * 0.25


@njit(cache=True)
def _smooth_at(frame, r, c):  # pragma: no cover - numba
    """The detection-image value at (r, c): the same float64 operations, in the same order,
    as :func:`_smooth_into`, rounded to float32."""
    ny, nx = frame.shape
    cl = c - 1 if c > 0 else 0
    cr = c + 1 if c < nx - 1 else nx - 1
    ru = r - 1 if r > 0 else 0
    rd = r + 1 if r < ny - 1 else ny - 1
    t = _row3(frame, ru, c, cl, cr) + 2.0 * _row3(frame, r, c, cl, cr) + _row3(frame, rd, c, cl, cr)
    return np.float32(t * 0.25)


@njit(cache=True)
def _smooth_into(frame, tmp, out, mask, bg):  # pragma: no cover - numba
    """3×3 binomial smoothing of ``frame`` into ``out`` (float32): ``[1, 2, 1]/4`` along each
    row (edge pixels replicated), then the same along each column, sums in float64. With
    ``mask``, pixels whose raw value is not above ``bg`` (or is not finite) are set to NaN.
    ``tmp`` is a float64 work array of at least ``frame.size``."""
    ny, nx = frame.shape
    for r in range(ny):
        base = r * nx
        if nx == 1:
            a = float(frame[r, 0])
            tmp[base] = (a + 2.0 * a + a) * 0.25
            continue
        a = float(frame[r, 0])
        b = float(frame[r, 1])
        tmp[base] = (a + 2.0 * a + b) * 0.25
        for c in range(1, nx - 1):
            d = float(frame[r, c + 1])
            tmp[base + c] = (a + 2.0 * b + d) * 0.25
            a = b
            b = d
        tmp[base + nx - 1] = (a + 2.0 * b + b) * 0.25
    for r in range(ny):
        bu = (r - 1 if r > 0 else 0) * nx
        bm = r * nx
        bd = (r + 1 if r < ny - 1 else ny - 1) * nx
        if mask:
            for c in range(nx):
                v = (tmp[bu + c] + 2.0 * tmp[bm + c] + tmp[bd + c]) * 0.25
                out[r, c] = v if float(frame[r, c]) > bg else np.nan
        else:
            for c in range(nx):
                out[r, c] = (tmp[bu + c] + 2.0 * tmp[bm + c] + tmp[bd + c]) * 0.25


@njit(cache=True)
def _take(frame, prefilter, r, c, n, raw_buf, det_buf, aux):  # pragma: no cover - numba
    """Append sample (r, c): raw value, detection value, row, column and the difference to
    the next pixel of the row (the previous one at the last column; NaN if none)."""
    ny, nx = frame.shape
    v = float(frame[r, c])
    d = float(_smooth_at(frame, r, c)) if prefilter else float(np.float32(v))
    if math.isfinite(v) and math.isfinite(d):
        raw_buf[n] = v
        det_buf[n] = d
        aux[n, 0] = r
        aux[n, 1] = c
        if nx > 1:
            aux[n, 2] = float(frame[r, c + 1 if c < nx - 1 else c - 1]) - v
        elif ny > 1:
            aux[n, 2] = float(frame[r + 1 if r < ny - 1 else r - 1, c]) - v
        else:
            aux[n, 2] = np.nan
        return n + 1
    return n


@njit(cache=True)
def _annulus_sample(
    frame, prefilter, r0, r1, c0, c1, outer, max_samples, raw_buf, det_buf, aux
):  # pragma: no cover - numba
    """Finite pixels of the rectangular annulus between the inner rectangle rows r0..r1,
    cols c0..c1 (inclusive) and that rectangle grown by ``outer`` px, clipped to the frame,
    taken with a regular stride (every k-th in raster order) so that at most ``max_samples``
    are kept (see :func:`_take`); returns the count."""
    ny, nx = frame.shape
    orow0 = max(r0 - outer, 0)
    orow1 = min(r1 + outer, ny - 1)
    ocol0 = max(c0 - outer, 0)
    ocol1 = min(c1 + outer, nx - 1)
    if orow0 > orow1 or ocol0 > ocol1:
        return 0
    # number of annulus pixels (outer area minus the inner rectangle clipped to it)
    area = (orow1 - orow0 + 1) * (ocol1 - ocol0 + 1)
    irow0 = max(r0, orow0)
    irow1 = min(r1, orow1)
    icol0 = max(c0, ocol0)
    icol1 = min(c1, ocol1)
    has_inner = irow0 <= irow1 and icol0 <= icol1
    if has_inner:
        area -= (irow1 - irow0 + 1) * (icol1 - icol0 + 1)
    if area <= 0:
        return 0
    stride = (area + max_samples - 1) // max_samples
    left = 0  # pixels to skip before the next sample
    n = 0
    for r in range(orow0, orow1 + 1):
        if has_inner and irow0 <= r and r <= irow1:
            for c in range(ocol0, icol0):
                if left == 0:
                    n = _take(frame, prefilter, r, c, n, raw_buf, det_buf, aux)
                    left = stride
                left -= 1
            for c in range(icol1 + 1, ocol1 + 1):
                if left == 0:
                    n = _take(frame, prefilter, r, c, n, raw_buf, det_buf, aux)
                    left = stride
                left -= 1
        else:
            for c in range(ocol0, ocol1 + 1):
                if left == 0:
                    n = _take(frame, prefilter, r, c, n, raw_buf, det_buf, aux)
                    left = stride
                left -= 1
        if n >= max_samples:
            break
    return n


@njit(cache=True)
def _robust(buf, n):  # pragma: no cover - numba
    """(median, 1.4826·MAD, falling back to the std when the MAD is 0) of ``buf[:n]``."""
    s = buf[:n].copy()
    med = np.median(s)
    for i in range(n):
        s[i] = abs(s[i] - med)
    sigma = _MAD_TO_SIGMA * np.median(s)
    if sigma == 0.0:
        sigma = np.std(buf[:n])
    return med, sigma


@njit(cache=True)
def _clipped_std(x, n, clip):  # pragma: no cover - numba
    """Std of the finite ``x[:n]`` within ``clip`` robust sigmas of their median (NaN if
    fewer than 2)."""
    m = 0
    s = np.empty(n)
    for i in range(n):
        if math.isfinite(x[i]):
            s[m] = x[i]
            m += 1
    if m < 2:
        return np.nan
    med, sig = _robust(s, m)
    lim = clip * max(sig, 1e-12)
    k = 0
    acc = 0.0
    acc2 = 0.0
    for i in range(m):
        if abs(s[i] - med) <= lim:
            acc += s[i]
            acc2 += s[i] * s[i]
            k += 1
    if k < 2:
        return sig
    mean = acc / k
    return math.sqrt(max(acc2 / k - mean * mean, 0.0))


@njit(cache=True)
def _fit_plane(raw, aux, n, sigma, med, plane):  # pragma: no cover - numba
    """Robust plane ``b0 + sx·(c − cc) + sy·(r − rc)`` through the raw samples into
    ``plane = [b0, sx, sy, rc, cc]``: least squares over the samples within 4 sigma of the
    current model, twice, starting from their median ``med``; a constant (the median) when
    the samples do not span two dimensions."""
    rc = 0.0
    cc = 0.0
    for i in range(n):
        rc += aux[i, 0]
        cc += aux[i, 1]
    rc /= n
    cc /= n
    plane[0] = med
    plane[1] = 0.0
    plane[2] = 0.0
    plane[3] = rc
    plane[4] = cc
    lim = 4.0 * max(sigma, 0.5)
    for _ in range(2):
        s1 = sx = sy = sxx = syy = sxy = sv = sxv = syv = 0.0
        for i in range(n):
            x = aux[i, 1] - cc
            y = aux[i, 0] - rc
            model = plane[0] + plane[1] * x + plane[2] * y
            if abs(raw[i] - model) > lim:
                continue
            v = raw[i]
            s1 += 1.0
            sx += x
            sy += y
            sxx += x * x
            syy += y * y
            sxy += x * y
            sv += v
            sxv += x * v
            syv += y * v
        if s1 < 3:
            return
        # solve [[s1, sx, sy], [sx, sxx, sxy], [sy, sxy, syy]] p = [sv, sxv, syv] (Cramer)
        det = (s1 * (sxx * syy - sxy * sxy) - sx * (sx * syy - sxy * sy)
               + sy * (sx * sxy - sxx * sy))
        scale = s1 * (sxx + 1.0) * (syy + 1.0)
        if abs(det) <= 1e-9 * scale:
            plane[0] = sv / s1  # degenerate (one row or column): a constant
            plane[1] = 0.0
            plane[2] = 0.0
            continue
        plane[0] = (sv * (sxx * syy - sxy * sxy) - sx * (sxv * syy - sxy * syv)
                    + sy * (sxv * sxy - sxx * syv)) / det
        plane[1] = (s1 * (sxv * syy - sxy * syv) - sv * (sx * syy - sxy * sy)
                    + sy * (sx * syv - sxv * sy)) / det
        plane[2] = (s1 * (sxx * syv - sxv * sxy) - sx * (sx * syv - sxv * sy)
                    + sv * (sx * sxy - sxx * sy)) / det


@njit(cache=True)
def _local_stats(
    frame, prefilter, has_box, r0, r1, c0, c1, gap, width, border, max_samples, raw_buf,
    det_buf, aux, plane,
):  # pragma: no cover - numba
    """Local background of the region around the object: (median of the detection image's
    residual from the plane, detection-image sigma, raw pixel sigma, n, region); the plane
    ``[b0, sx, sy, rc, cc]`` is written into ``plane``.

    region 1: annulus around the box (rows r0..r1, cols c0..c1) from ``gap`` to
    ``gap + width`` px; region 2: the frame border ``border`` px wide (no box); region 0: the
    whole frame's strided grid (annulus too small, e.g. at the frame edge).

    The detection image's median and sigma (1.4826·MAD, std if the MAD is 0) are those of
    its residuals from the plane, so a background gradient does not inflate the sigma. The
    raw pixel noise (reported only) comes from the differences of horizontally neighbouring
    pixels (clipped std / √2).
    """
    ny, nx = frame.shape
    n = 0
    region = 0
    if has_box:
        n = _annulus_sample(frame, prefilter, r0 - gap, r1 + gap, c0 - gap, c1 + gap, width,
                            max_samples, raw_buf, det_buf, aux)
        region = 1
    elif ny > 2 * border and nx > 2 * border:
        n = _annulus_sample(frame, prefilter, border, ny - 1 - border, border, nx - 1 - border,
                            border, max_samples, raw_buf, det_buf, aux)
        region = 2
    if n < MIN_LOCAL_SAMPLES:
        region = 0
        side = max(1, int(math.sqrt(max_samples)))
        sy = (ny + side - 1) // side
        sx = (nx + side - 1) // side
        n = 0
        for r in range(sy // 2, ny, sy):
            for c in range(sx // 2, nx, sx):
                if n < max_samples:
                    n = _take(frame, prefilter, r, c, n, raw_buf, det_buf, aux)
    plane[:] = 0.0
    if n == 0:
        plane[0] = np.nan
        return np.nan, np.nan, np.nan, 0, region
    sigma_raw = _clipped_std(aux[:, 2], n, 5.0) / math.sqrt(2.0)
    if not math.isfinite(sigma_raw):  # a single pixel
        sigma_raw = 0.0
    med_raw = np.median(raw_buf[:n])  # (np.median works on a copy)
    _fit_plane(raw_buf, aux, n, sigma_raw, med_raw, plane)
    # keep the slopes only if they explain the region clearly better than a constant (a ramp,
    # not a neighbour's glow on one side), and take the level robustly (median residual)
    flat = raw_buf[:n] - med_raw
    tilt = np.empty(n)
    for i in range(n):
        tilt[i] = raw_buf[i] - (plane[0] + plane[1] * (aux[i, 1] - plane[4])
                                + plane[2] * (aux[i, 0] - plane[3]))
    _, s_flat = _robust(flat, n)
    med_tilt, s_tilt = _robust(tilt, n)
    if s_tilt < PLANE_GAIN * s_flat:
        plane[0] += med_tilt
    else:
        plane[0] = med_raw
        plane[1] = 0.0
        plane[2] = 0.0
    resid = np.empty(n)
    for i in range(n):  # detection values relative to the plane
        model = plane[0] + plane[1] * (aux[i, 1] - plane[4]) + plane[2] * (aux[i, 0] - plane[3])
        resid[i] = det_buf[i] - model
    med, sigma_det = _robust(resid, n)
    return med, sigma_det, sigma_raw, n, region


@dataclass(frozen=True, slots=True)
class LocalStats:
    """Local background statistics (ADU).

    Attributes:
        background: the background plane's value at the region's centre (``row_px, col_px``).
        slope_x, slope_y: the plane's slopes along columns and rows, ADU/px.
        median: median of the detection image over the region, relative to the plane.
        sigma: robust noise sigma of the detection image's residuals from the plane.
        noise_sigma: raw pixel noise sigma (from neighbour differences).
        n_samples: number of pixels sampled.
        region: ``"annulus"`` (around the given box), ``"border"`` (the frame's border) or
            ``"frame"`` (strided grid over the whole frame: the fallback).
        row_px, col_px: the region samples' mean position (the plane's origin), px.
    """

    background: float
    median: float
    sigma: float
    n_samples: int
    region: str
    slope_x: float = 0.0
    slope_y: float = 0.0
    noise_sigma: float = math.nan
    row_px: float = math.nan
    col_px: float = math.nan

    def plane_at(self, x_px: float, y_px: float) -> float:
        """The background plane at ``(x_px, y_px)`` = (col, row), ADU."""
        return (self.background + self.slope_x * (x_px - self.col_px)
                + self.slope_y * (y_px - self.row_px))


REGION_NAMES = ("frame", "annulus", "border")


def check_box(box: tuple[int, int, int, int] | None) -> tuple[bool, int, int, int, int]:
    """Validate an ``(x0, y0, w, h)`` box (frame px); return ``(has_box, r0, r1, c0, c1)``."""
    if box is None:
        return False, 0, 0, 0, 0
    try:
        x0, y0, w, h = (int(v) for v in box)
    except (TypeError, ValueError):
        raise ValueError(f"box must be (x0, y0, w, h) in px, got {box!r}") from None
    if w < 1 or h < 1:
        raise ValueError(f"box must have a positive size, got {box!r}")
    return True, y0, y0 + h - 1, x0, x0 + w - 1


def smooth_frame(frame: np.ndarray) -> np.ndarray:
    """The 3×3 binomial-smoothed frame (float32), the tracker's detection image before masking."""
    frame = check_frame(frame)
    out = np.empty(frame.shape, dtype=np.float32)
    _smooth_into(frame, np.empty(frame.size), out, False, 0.0)
    return out


def local_stats(
    frame: np.ndarray,
    box: tuple[int, int, int, int] | None = None,
    *,
    prefilter: bool = True,
    gap_px: int = DEFAULT_ANNULUS_GAP_PX,
    width_px: int = DEFAULT_ANNULUS_WIDTH_PX,
    border_px: int = DEFAULT_BORDER_PX,
    max_samples: int = LOCAL_MAX_SAMPLES,
) -> LocalStats:
    """Background and noise of the region around an object (see :class:`LocalStats`).

    ``box = (x0, y0, w, h)`` (frame px) is the object's bounding box (e.g. the last frame's
    cluster): the annulus from ``gap_px`` to ``gap_px + width_px`` around it is used. Without a
    box the frame's border (``border_px`` wide) is used. Fewer than ``MIN_LOCAL_SAMPLES``
    finite samples fall back to a strided grid over the whole frame.
    """
    frame = check_frame(frame)
    has_box, r0, r1, c0, c1 = check_box(box)
    raw_buf = _buffer(max_samples)
    det_buf = np.empty_like(raw_buf)
    aux = np.empty((raw_buf.shape[0], 3))
    plane = np.empty(5)
    med, sigma, sigma_raw, n, region = _local_stats(
        frame, bool(prefilter), has_box, r0, r1, c0, c1, int(gap_px), int(width_px),
        int(border_px), int(max_samples), raw_buf, det_buf, aux, plane,
    )
    b0, sx, sy, rc, cc = plane.tolist()
    return LocalStats(float(b0), float(med), float(sigma), int(n), REGION_NAMES[region],
                      sx, sy, float(sigma_raw), rc, cc)
