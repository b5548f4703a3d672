"""The default tracker's detection image, computed lazily where the clustering reads it.

The detection image (docs/tracking.md, "The default tracker") is the frame minus its local
background ``b(x, y)`` (a plane, or a constant ``b0``), smoothed by the 3×3 binomial kernel,
NaN where the background-subtracted raw pixel is not above 0. :func:`_grow_det` is the
paper's clustering (:func:`ekstretch.tracking.cluster._grow`, the same ring search, the same
flood fill in the same order) on that image, but each detection pixel is computed only when
the clustering first reads it (:func:`_det_at`, memoised with a generation stamp), so the cost
follows the cluster's area, not the ROI's: a 448-px ROI costs what a 128-px one does.

Every value is the one the whole-image passes give (:func:`ekstretch.tracking.threshold.
_smooth_into` of the frame, or of the residual image ``float32(frame − plane)``): the same
float64 operations in the same order, rounded to float32 at the same points.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ekstretch.tracking.cluster import _bright

__all__: list[str] = []


@njit(cache=True, inline="always")
def _src(frame, r, c, sloped, b0, sx, sy, rc, cc):  # pragma: no cover - numba
    """The pixel the smoothing reads: the raw value, or with a sloped background the residual
    ``float32(frame − plane)`` (as the residual image holds it)."""
    if sloped:
        off = b0 + sy * (r - rc) - sx * cc
        return float(np.float32(float(frame[r, c]) - (off + sx * c)))
    return float(frame[r, c])


@njit(cache=True, inline="always")
def _row3s(frame, r, c, cl, cr, sloped, b0, sx, sy, rc, cc):  # pragma: no cover - numba
    return (_src(frame, r, cl, sloped, b0, sx, sy, rc, cc)
            + 2.0 * _src(frame, r, c, sloped, b0, sx, sy, rc, cc)
            + _src(frame, r, cr, sloped, b0, sx, sy, rc, cc)) * 0.25


@njit(cache=True)
def _det_value(frame, r, c, sloped, b0, sx, sy, rc, cc, bg):  # pragma: no cover - numba
    """Detection value at (r, c): 3×3 binomial smoothing (edges replicated) rounded to float32,
    NaN unless the (residual) pixel is above ``bg``."""
    ny, nx = frame.shape
    cl = c - 1 if c > 0 else 0
    cr = c + 1 if c < nx - 1 else nx - 1
    ru = r - 1 if r > 0 else 0
    rd = r + 1 if r < ny - 1 else ny - 1
    t = (_row3s(frame, ru, c, cl, cr, sloped, b0, sx, sy, rc, cc)
         + 2.0 * _row3s(frame, r, c, cl, cr, sloped, b0, sx, sy, rc, cc)
         + _row3s(frame, rd, c, cl, cr, sloped, b0, sx, sy, rc, cc))
    if _src(frame, r, c, sloped, b0, sx, sy, rc, cc) > bg:
        return np.float32(t * 0.25)
    return np.float32(np.nan)


@njit(cache=True, inline="always")
def _det_at(frame, det, dst, gen, r, c, sloped, b0, sx, sy, rc, cc, bg):  # pragma: no cover
    """The detection value at (r, c), computed on first use in this call (``dst`` stamps)."""
    p = r * frame.shape[1] + c
    if dst[p] != gen:
        det[r, c] = _det_value(frame, r, c, sloped, b0, sx, sy, rc, cc, bg)
        dst[p] = gen
    return det[r, c]


@njit(cache=True)
def _flood_det(frame, det, dst, sloped, b0, sx, sy, rc, cc, bg, thr, p0, half, min_density,
               stamp, gen, queue, out, nb):  # pragma: no cover - numba
    """:func:`ekstretch.tracking.cluster._flood` on the lazy detection image."""
    ny, nx = frame.shape
    stamp[p0] = gen
    queue[0] = p0
    qt = 1
    qh = 0
    nout = 0
    while qh < qt:
        p = queue[qh]
        qh += 1
        r = p // nx
        c = p - r * nx
        rlo = max(r - half, 0)
        rhi = min(r + half, ny - 1)
        clo = max(c - half, 0)
        chi = min(c + half, nx - 1)
        # compute the window's detection values not computed yet (a cheap stamp test each),
        # then count on plain reads, as _flood does
        for rr in range(rlo, rhi + 1):
            base = rr * nx
            for cc_ in range(clo, chi + 1):
                if dst[base + cc_] != gen:
                    det[rr, cc_] = _det_value(frame, rr, cc_, sloped, b0, sx, sy, rc, cc, bg)
                    dst[base + cc_] = gen
        m = 0
        if half == 2 and r >= 2 and r < ny - 2 and c >= 2 and c < nx - 2:
            for dr in range(-2, 3):
                rr = r + dr
                base = rr * nx
                for dc in range(-2, 3):
                    cc_ = c + dc
                    nb[m] = base + cc_
                    m += _bright(det[rr, cc_], thr)
        else:
            for rr in range(rlo, rhi + 1):
                base = rr * nx
                for cc_ in range(clo, chi + 1):
                    nb[m] = base + cc_
                    m += _bright(det[rr, cc_], thr)
        if m - 1 >= min_density:
            out[nout] = p
            nout += 1
            for i in range(m):
                q = nb[i]
                if stamp[q] != gen:
                    stamp[q] = gen
                    queue[qt] = q
                    qt += 1
    return nout, qh


@njit(cache=True)
def _consider(frame, det, dst, gen, r, c, sloped, b0, sx, sy, rc, cc, bg, thr, start_y,
              start_x, max_r2, pend, pend_d2, npend):  # pragma: no cover - numba
    """A ring pixel: appended to the start candidates if bright and within the radius."""
    if _bright(_det_at(frame, det, dst, gen, r, c, sloped, b0, sx, sy, rc, cc, bg), thr):
        dy = r - start_y
        dx = c - start_x
        d2 = dx * dx + dy * dy
        if d2 <= max_r2:
            pend[npend] = r * frame.shape[1] + c
            pend_d2[npend] = d2
            return npend + 1
    return npend


@njit(cache=True)
def _grow_det(frame, det, dst, sloped, b0, sx, sy, rc, cc, bg, thr, start_y, start_x, half,
              min_density, max_tries, max_r2, stamp, gen, ibuf, fbuf):  # pragma: no cover
    """:func:`ekstretch.tracking.cluster._grow` (ring search for start pixels in order of
    distance, then flood fill) on the lazy detection image; ``det`` (float32, frame shape)
    receives the values computed, ``dst`` their stamps. Returns (n_eligible, n_tested,
    n_start_tries); the eligible flat indices are in ``ibuf[n:2n]``."""
    ny, nx = frame.shape
    n = ny * nx
    queue = ibuf[:n]
    out = ibuf[n : 2 * n]
    pend = ibuf[2 * n : 3 * n]
    nb = ibuf[3 * n :]
    pend_d2 = fbuf
    r0 = min(max(int(round(start_y)), 0), ny - 1)
    c0 = min(max(int(round(start_x)), 0), nx - 1)
    rmax = max(max(r0, ny - 1 - r0), max(c0, nx - 1 - c0))
    npend = 0
    tries = 0
    ntested = 0
    for ring in range(rmax + 1):
        # same scan order as _grow: top and bottom rows by column, then the sides by row
        if ring == 0:
            npend = _consider(frame, det, dst, gen, r0, c0, sloped, b0, sx, sy, rc, cc, bg,
                              thr, start_y, start_x, max_r2, pend, pend_d2, npend)
        else:
            rt = r0 - ring
            rb = r0 + ring
            for c in range(max(c0 - ring, 0), min(c0 + ring, nx - 1) + 1):
                if rt >= 0:
                    npend = _consider(frame, det, dst, gen, rt, c, sloped, b0, sx, sy, rc, cc,
                                      bg, thr, start_y, start_x, max_r2, pend, pend_d2, npend)
                if rb < ny:
                    npend = _consider(frame, det, dst, gen, rb, c, sloped, b0, sx, sy, rc, cc,
                                      bg, thr, start_y, start_x, max_r2, pend, pend_d2, npend)
            cl = c0 - ring
            cr = c0 + ring
            for r in range(max(r0 - ring + 1, 0), min(r0 + ring - 1, ny - 1) + 1):
                if cl >= 0:
                    npend = _consider(frame, det, dst, gen, r, cl, sloped, b0, sx, sy, rc, cc,
                                      bg, thr, start_y, start_x, max_r2, pend, pend_d2, npend)
                if cr < nx:
                    npend = _consider(frame, det, dst, gen, r, cr, sloped, b0, sx, sy, rc, cc,
                                      bg, thr, start_y, start_x, max_r2, pend, pend_d2, npend)
        b = ring + 0.5
        last = ring == rmax or b * b > max_r2
        bound2 = np.inf if last else b * b
        while True:
            k = -1
            for i in range(npend):
                d2 = pend_d2[i]
                if d2 < bound2 and (
                    k < 0 or d2 < pend_d2[k] or (d2 == pend_d2[k] and pend[i] < pend[k])
                ):
                    k = i
            if k < 0:
                break
            p = pend[k]
            npend -= 1
            pend[k] = pend[npend]
            pend_d2[k] = pend_d2[npend]
            tries += 1
            nout, nt = _flood_det(frame, det, dst, sloped, b0, sx, sy, rc, cc, bg, thr, p, half,
                                  min_density, stamp, gen, queue, out, nb)
            ntested += nt
            if nout > 0 or tries >= max_tries:
                return nout, ntested, tries
        if last:
            break
    return 0, ntested, tries


@njit(cache=True)
def _fill_residuals(frame, resid, idx, n, b0, sx, sy, rc, cc):  # pragma: no cover - numba
    """``resid[r, c] = float32(frame − plane)`` at the cluster pixels ``idx[:n]`` only (what
    the moments read)."""
    nx = frame.shape[1]
    for i in range(n):
        p = idx[i]
        r = p // nx
        c = p - r * nx
        resid[r, c] = _src(frame, r, c, True, b0, sx, sy, rc, cc)

