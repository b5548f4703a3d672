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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
def _background_below(frame, threshold, max_samples, buf):  # pragma: no cover - numba
    """Median of the sampled pixels that are not bright (≤ threshold).

    Falls back to the median of all samples when every sample is bright, and to 0.0 when no
    sample is finite.
    """
    n = _sample_grid(frame, max_samples, buf)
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


def estimate_background(
    frame: np.ndarray, threshold: float, max_samples: int = DEFAULT_MAX_SAMPLES
) -> float:
    """Background level (ADU): median of the sampled pixels that are not bright.

    Falls back to the median of all samples when every sampled pixel is bright, and to 0.0
    when the frame holds no finite pixel.
    """
    frame = check_frame(frame)
    return float(_background_below(frame, float(threshold), max_samples, _buffer(max_samples)))
