"""Search a (large) frame for objects to trap, nearest to the stagnation point first.

Runs on every search frame (600×600 px) and on the stretch protocol's perturbation checks, so
the labelling and per-region sums are one numba pass over the frame. Steps:

1. bright = ``frame > threshold`` (NaN/±inf never bright; threshold automatic when None);
2. label the bright connected regions (8-connected by default; regions numbered in raster
   order of their first pixel, as ``scipy.ndimage.label`` numbers them);
3. drop regions with fewer than ``min_pixels`` pixels (hot pixels, noise);
4. per region: background-subtracted intensity centroid (weights ``max(v - b, 0)``), total
   intensity ``sum(v - b)`` (ADU), pixel count, bounding box;
5. optionally drop regions whose centroid lies in the central horizontal band
   ``|y_um| < exclude_band_um`` (so released molecules, which leave along x, are not
   recaptured; off by default so the stagnation point's neighbourhood is searched too);
6. mark each candidate ``passed_intensity = intensity >= min_intensity`` (reported, not
   dropped) and rank by distance to the stagnation point (ties: brighter first).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
from numba import njit

from ekstretch.tracking.cluster import _lowest_bit, check_frame, check_start
from ekstretch.tracking.threshold import (
    DEFAULT_K_SIGMA,
    resolve_threshold,
    threshold_and_background,
)

__all__ = ["Candidate", "best_candidate", "find_candidates"]


@dataclass(frozen=True, slots=True)
class Candidate:
    """A bright region found by :func:`find_candidates`.

    Attributes:
        x_um, y_um: intensity centroid relative to the stagnation point, µm.
        x_px, y_px: intensity centroid in frame pixels (col, row).
        distance_um: distance of the centroid from the stagnation point, µm.
        intensity: background-subtracted total intensity, ADU.
        n_pixels: number of bright pixels in the region.
        bbox: ``(x0, y0, w, h)`` in frame pixels.
        passed_intensity: True if ``intensity >= min_intensity``.
    """

    x_um: float
    y_um: float
    x_px: float
    y_px: float
    distance_um: float
    intensity: float
    n_pixels: int
    bbox: tuple[int, int, int, int]
    passed_intensity: bool


def find_candidates(
    frame: np.ndarray,
    stagnation_px: tuple[float, float],
    pixel_um: float,
    threshold: float | None = None,
    *,
    k_sigma: float = DEFAULT_K_SIGMA,
    background: float | None = None,
    min_pixels: int = 4,
    min_intensity: float = 0.0,
    exclude_band_um: float | None = None,
    connectivity: int = 2,
) -> list[Candidate]:
    """Candidate objects of ``frame``, nearest to the stagnation point first.

    Args:
        frame: 2-D search frame, ADU.
        stagnation_px: stagnation point ``(x_px, y_px)`` in frame pixels.
        pixel_um: pixel size, µm.
        threshold: brightness threshold, ADU (None: automatic, median + ``k_sigma``·sigma).
        k_sigma: automatic-threshold factor.
        background: background level, ADU (None: median of non-bright sampled pixels).
        min_pixels: regions with fewer pixels are dropped (hot pixels).
        min_intensity: intensity screen, ADU; sets ``passed_intensity`` per candidate.
        exclude_band_um: drop candidates with ``|y_um| <`` this half height, µm (None: off).
        connectivity: 1 for 4-connected, 2 for 8-connected regions.

    Raises:
        TypeError, ValueError: for a bad frame or parameters.
    """
    frame = check_frame(frame)
    xs, ys = check_start(stagnation_px, "stagnation_px")
    if not (math.isfinite(pixel_um) and pixel_um > 0):
        raise ValueError(f"pixel_um must be a finite number > 0 (µm), got {pixel_um!r}")
    if not isinstance(min_pixels, int | np.integer) or min_pixels < 1:
        raise ValueError(f"min_pixels must be an integer >= 1, got {min_pixels!r}")
    if exclude_band_um is not None and not exclude_band_um >= 0:
        raise ValueError(f"exclude_band_um must be >= 0 (µm) or None, got {exclude_band_um!r}")
    if connectivity not in (1, 2):
        raise ValueError(f"connectivity must be 1 or 2, got {connectivity!r}")
    if background is None:
        thr, bg = threshold_and_background(frame, threshold, k_sigma)
    else:
        thr, bg = resolve_threshold(frame, threshold, k_sigma), float(background)
    if not math.isfinite(bg):
        raise ValueError(f"background must be finite (ADU), got {background!r}")

    count, total, sw, swx, swy, sx, sy, box = _label_regions(
        frame, float(thr), float(bg), connectivity == 2, int(min_pixels),
        frame.dtype.kind in "iu", *_workspace(frame.size)
    )
    out: list[Candidate] = []
    for k in range(count.shape[0]):
        if sw[k] > 0:
            cx, cy = swx[k] / sw[k], swy[k] / sw[k]
        else:
            cx, cy = sx[k] / count[k], sy[k] / count[k]
        x_um = (cx - xs) * pixel_um
        y_um = (cy - ys) * pixel_um
        if exclude_band_um is not None and abs(y_um) < exclude_band_um:
            continue
        r0, r1, c0, c1 = box[k]
        out.append(
            Candidate(
                x_um=float(x_um),
                y_um=float(y_um),
                x_px=float(cx),
                y_px=float(cy),
                distance_um=float(math.hypot(x_um, y_um)),
                intensity=float(total[k]),
                n_pixels=int(count[k]),
                bbox=(int(c0), int(r0), int(c1 - c0), int(r1 - r0)),
                passed_intensity=bool(total[k] >= min_intensity),
            )
        )
    out.sort(key=lambda c: (c.distance_um, -c.intensity))
    return out


@njit(cache=True, inline="always")
def _any_above(frame, r, thr, integer):  # pragma: no cover - numba
    """Whether a pixel of row ``r`` may be bright (``> thr``): its maximum in the frame's
    own dtype for an integer frame, else its count of pixels ``> thr`` (NaN never counts;
    ±inf may, the per-pixel test then rejects it). Both are loops the compiler vectorises."""
    if integer:
        top = frame[r, 0]
        for c in range(1, frame.shape[1]):
            v = frame[r, c]
            top = v if v > top else top
        return np.float64(top) > thr
    hits = 0
    for c in range(frame.shape[1]):
        hits += frame[r, c] > thr
    return hits > 0


@njit(cache=True)
def _raster_order(pix, m, ny, nx):  # pragma: no cover - numba
    """The permutation that sorts the flat indices ``pix[:m]`` (unique) ascending."""
    count = np.zeros(max(nx, ny) + 1, dtype=np.int64)
    for i in range(m):
        count[pix[i] % nx + 1] += 1
    for c in range(nx):
        count[c + 1] += count[c]
    by_col = np.empty(m, dtype=np.int64)
    for i in range(m):
        c = pix[i] % nx
        by_col[count[c]] = i
        count[c] += 1
    count[: ny + 1] = 0
    for i in range(m):
        count[pix[i] // nx + 1] += 1
    for r in range(ny):
        count[r + 1] += count[r]
    order = np.empty(m, dtype=np.int64)
    for j in range(m):
        i = by_col[j]
        r = pix[i] // nx
        order[count[r]] = i
        count[r] += 1
    return order


@njit(cache=True, nogil=True)
def _label_regions(  # pragma: no cover - numba
    frame, thr, bg, diagonal, min_pixels, integer, seen, stack, pix, region, flag_words, flags
):
    """Bright regions (value > thr, finite) of ``frame`` with at least ``min_pixels`` pixels,
    in raster order of their first pixel: pixel count, Σ(v − bg), and with w = max(v − bg, 0)
    Σw, Σw·col, Σw·row, Σcol, Σrow, and the bounding box (row0, row1, col0, col1) as
    half-open ranges. Sums run over each region's pixels in raster order (as
    ``np.bincount`` over ``ndimage.label`` output does), so they are bit-identical.

    ``integer``: the frame has an integer dtype (then each row's maximum is taken in that
    dtype). Workspace (see :func:`_workspace`): ``seen`` (uint8, all zero on entry and on
    return), ``stack``, ``pix`` (flat index of every bright pixel) and ``region`` (its
    region), int64, at least frame.size entries each; ``flag_words`` (int64, at least
    ``ncols / 8 + 1``) and ``flags``, its uint8 view."""
    ny, nx = frame.shape
    seen = seen[: ny * nx].reshape((ny, nx))
    nwords = (nx + 7) // 8
    m = 0
    n = 0
    for r in range(ny):
        # most rows hold no bright pixel: one pass rules them out
        if not _any_above(frame, r, thr, integer):
            continue
        # the row's pixels > thr as bytes (vectorised), found eight at a time through the
        # int64 view of the same buffer
        for c in range(nx):
            flags[c] = frame[r, c] > thr
        for c in range(nx, nwords * 8):
            flags[c] = 0
        for i in range(nwords):
            word = flag_words[i]
            while word != 0:
                c = 8 * i + (_lowest_bit(word) >> 3)
                word &= word - 1
                v = np.float64(frame[r, c])
                if not math.isfinite(v) or seen[r, c]:
                    continue
                # a new region: flood-fill it (all its pixels come later in raster order)
                n += 1
                seen[r, c] = 1
                stack[0] = r * nx + c
                top = 1
                while top > 0:
                    top -= 1
                    q = stack[top]
                    pix[m] = q
                    region[m] = n - 1
                    m += 1
                    qr = q // nx
                    qc = q - qr * nx
                    for dr in range(-1, 2):
                        rr = qr + dr
                        if rr < 0 or rr >= ny:
                            continue
                        for dc in range(-1, 2):
                            if (dr == 0 and dc == 0) or (not diagonal and dr != 0 and dc != 0):
                                continue
                            cc = qc + dc
                            if cc < 0 or cc >= nx or seen[rr, cc]:
                                continue
                            w = np.float64(frame[rr, cc])
                            if not (math.isfinite(w) and w > thr):
                                continue
                            seen[rr, cc] = 1
                            stack[top] = rr * nx + cc
                            top += 1
    for i in range(m):  # leave the workspace clean
        q = pix[i]
        seen[q // nx, q % nx] = 0
    # per-region sums over the bright pixels in raster order: pix[:m] sorted (its flat indices
    # are unique, so the order is argsort's) by two stable counting passes, column then row —
    # linear in m, where a comparison sort of a stretched molecule's pixels cost ≈ 0.1 ms
    order = _raster_order(pix, m, ny, nx)
    count = np.zeros(n, dtype=np.int64)
    acc = np.zeros((n, 6))  # total, sw, swx, swy, sx, sy
    box = np.empty((n, 4), dtype=np.int64)
    for i in range(m):
        q = pix[order[i]]
        r = q // nx
        c = q - r * nx
        k = region[order[i]]
        v = np.float64(frame[r, c]) - bg
        wv = max(v, 0.0)
        if count[k] == 0:
            box[k, 0] = r
            box[k, 1] = r + 1
            box[k, 2] = c
            box[k, 3] = c + 1
        else:
            box[k, 1] = max(box[k, 1], r + 1)
            box[k, 2] = min(box[k, 2], c)
            box[k, 3] = max(box[k, 3], c + 1)
        count[k] += 1
        acc[k, 0] += v
        acc[k, 1] += wv
        acc[k, 2] += wv * c
        acc[k, 3] += wv * r
        acc[k, 4] += np.float64(c)
        acc[k, 5] += np.float64(r)
    keep = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        keep[k] = count[k] >= min_pixels
    idx = np.nonzero(keep)[0]
    a = acc[idx]
    return (count[idx], a[:, 0].copy(), a[:, 1].copy(), a[:, 2].copy(), a[:, 3].copy(),
            a[:, 4].copy(), a[:, 5].copy(), box[idx])


_local = threading.local()


def _workspace(size: int) -> tuple[np.ndarray, ...]:
    """Per-thread scratch arrays of :func:`_label_regions` for frames of up to ``size`` px
    (kept between calls: allocating and zeroing them cost more than the labelling)."""
    ws = getattr(_local, "ws", None)
    if ws is None or ws[0].shape[0] < size:
        words = np.zeros(size // 8 + 2, dtype=np.int64)
        ws = (np.zeros(size, dtype=np.uint8), np.empty(size, dtype=np.int64),
              np.empty(size, dtype=np.int64), np.empty(size, dtype=np.int64), words,
              words.view(np.uint8))
        _local.ws = ws
    return ws


def best_candidate(candidates: list[Candidate]) -> Candidate | None:
    """The nearest candidate that passed the intensity screen, or None."""
    for c in candidates:
        if c.passed_intensity:
            return c
    return None
