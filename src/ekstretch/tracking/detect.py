"""The default tracker's detection image, computed lazily where the clustering reads it.

The detection image (docs/tracking.md, "The default tracker") is the frame minus its local
background ``b(x, y)`` (a plane, or a constant ``b0``), smoothed by the 3×3 binomial kernel,
NaN where the background-subtracted raw pixel is not above 0. :func:`_grow_det` is the
paper's clustering (:func:`ekstretch.tracking.cluster._grow`, the same ring search, the same
flood fill in the same order) on that image. Only whether a detection pixel is *bright*
matters to the clustering, so the kernel keeps bits, 32 columns to a word (``bits[r, 0, j]``
the bright pixels of columns ``32j … 32j + 31`` of row ``r``, ``bits[r, 1, j]`` those not
queued by the flood yet in this call, in place of :func:`_grow`'s generation stamp): the
flood's 5×5 density count is five shifted words and a popcount, and the bright pixels it
queues are the set bits of five more.

The words are computed lazily: each row has one contiguous span of words computed in this
call (``spans[r] = (gen, lo, hi)``, valid when ``gen`` is the call's generation), grown
when a read falls outside it, one pass along the row per growth. The cost therefore follows
the cluster's area, not the ROI's: a 448-px ROI costs what a 128-px one does.

Every bright bit is the one the whole-image passes give (:func:`ekstretch.tracking.threshold.
_smooth_into` of the frame, or of the residual image ``float32(frame − plane)``, then
``value > threshold`` and finite): the same float64 operations in the same order, rounded to
float32 at the same points.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ekstretch.tracking.cluster import _bright, _lowest_bit, _popcount

__all__: list[str] = []

#: columns per word of the bit rows (int64 words holding 32 bits: shifts stay non-negative)
WORD_BITS = 32
#: words computed beyond a flood window that reaches past its rows' computed spans
SPAN_PAD_WORDS = 1


@njit(cache=True, inline="always")
def _src(frame, r, c, sloped, b0, sx, sy, rc, cc):  # pragma: no cover - numba
    """The pixel the smoothing reads: the raw value, or with a sloped background the residual
    ``float32(frame − plane)`` (as the residual image holds it)."""
    if sloped:
        off = b0 + sy * (r - rc) - sx * cc
        return float(np.float32(float(frame[r, c]) - (off + sx * c)))
    return float(frame[r, c])


@njit(cache=True)
def _fill_words(frame, bits, r, j0, j1, sloped, b0, sx, sy, rc, cc, bg, thr,
                scratch):  # pragma: no cover - numba
    """Words ``j0 … j1 - 1`` of row ``r``: the bright bits of the detection image (the 3×3
    binomial smoothing, edges replicated, rounded to float32; bright if ``> thr`` and finite
    and the (residual) pixel is above ``bg``; 0 past the last column), all unqueued.
    ``scratch``: float64, at least 3·(WORD_BITS + 2)."""
    ny, nx = frame.shape
    ru = r - 1 if r > 0 else 0
    rd = r + 1 if r < ny - 1 else ny - 1
    for j in range(j0, j1):
        a = j * WORD_BITS
        if a >= 1 and a + WORD_BITS < nx:
            # a word away from the left and right edges: no clamping, a constant trip count
            # (the compiler vectorises it)
            w = np.int64(0)
            for k in range(WORD_BITS):
                c = a + k
                t = ((_src(frame, ru, c - 1, sloped, b0, sx, sy, rc, cc)
                      + 2.0 * _src(frame, ru, c, sloped, b0, sx, sy, rc, cc)
                      + _src(frame, ru, c + 1, sloped, b0, sx, sy, rc, cc)) * 0.25
                     + 2.0 * ((_src(frame, r, c - 1, sloped, b0, sx, sy, rc, cc)
                               + 2.0 * _src(frame, r, c, sloped, b0, sx, sy, rc, cc)
                               + _src(frame, r, c + 1, sloped, b0, sx, sy, rc, cc)) * 0.25)
                     + (_src(frame, rd, c - 1, sloped, b0, sx, sy, rc, cc)
                        + 2.0 * _src(frame, rd, c, sloped, b0, sx, sy, rc, cc)
                        + _src(frame, rd, c + 1, sloped, b0, sx, sy, rc, cc)) * 0.25)
                v = np.float32(t * 0.25)
                hit = (_src(frame, r, c, sloped, b0, sx, sy, rc, cc) > bg) & _bright(v, thr)
                w |= np.int64(hit) << k
            bits[r, 0, j] = w
            bits[r, 1, j] = w
            continue
        _fill_edge_word(frame, bits, r, ru, rd, a, min(WORD_BITS, nx - a), sloped, b0, sx, sy,
                        rc, cc, bg, thr, scratch)


@njit(cache=True)
def _fill_edge_word(frame, bits, r, ru, rd, a, m, sloped, b0, sx, sy, rc, cc, bg, thr,
                    scratch):  # pragma: no cover - numba
    """:func:`_fill_words` of the word of columns ``a … a + m - 1`` at a frame edge."""
    nx = frame.shape[1]
    # scratch = the three rows' source values over columns a - 1 … a + m (edges replicated)
    o_m = m + 2
    o_d = 2 * (m + 2)
    for i in range(m + 2):
        c = min(max(a - 1 + i, 0), nx - 1)
        scratch[i] = _src(frame, ru, c, sloped, b0, sx, sy, rc, cc)
        scratch[o_m + i] = _src(frame, r, c, sloped, b0, sx, sy, rc, cc)
        scratch[o_d + i] = _src(frame, rd, c, sloped, b0, sx, sy, rc, cc)
    w = np.int64(0)
    for i in range(m):
        t = ((scratch[i] + 2.0 * scratch[i + 1] + scratch[i + 2]) * 0.25
             + 2.0 * ((scratch[o_m + i] + 2.0 * scratch[o_m + i + 1] + scratch[o_m + i + 2])
                      * 0.25)
             + (scratch[o_d + i] + 2.0 * scratch[o_d + i + 1] + scratch[o_d + i + 2]) * 0.25)
        v = np.float32(t * 0.25)
        hit = (scratch[o_m + i + 1] > bg) & _bright(v, thr)
        w |= np.int64(hit) << i
    bits[r, 0, a // WORD_BITS] = w
    bits[r, 1, a // WORD_BITS] = w


@njit(cache=True)
def _grow_span(frame, bits, spans, gen, r, jlo, jhi, sloped, b0, sx, sy, rc, cc, bg, thr,
               scratch):  # pragma: no cover - numba
    """Make words ``jlo … jhi - 1`` of row ``r`` valid in this call (fill the missing ones)."""
    if spans[r, 0] != gen:
        _fill_words(frame, bits, r, jlo, jhi, sloped, b0, sx, sy, rc, cc, bg, thr, scratch)
        spans[r, 0] = gen
        spans[r, 1] = jlo
        spans[r, 2] = jhi
        return
    if jlo < spans[r, 1]:
        _fill_words(frame, bits, r, jlo, spans[r, 1], sloped, b0, sx, sy, rc, cc, bg, thr,
                    scratch)
        spans[r, 1] = jlo
    if jhi > spans[r, 2]:
        _fill_words(frame, bits, r, spans[r, 2], jhi, sloped, b0, sx, sy, rc, cc, bg, thr,
                    scratch)
        spans[r, 2] = jhi


@njit(cache=True, inline="always")
def _ensure(frame, bits, spans, gen, r, clo, chi, sloped, b0, sx, sy, rc, cc, bg, thr,
            scratch):  # pragma: no cover - numba
    """Make the words of columns ``clo … chi`` of row ``r`` valid in this call."""
    jlo = clo // WORD_BITS
    jhi = chi // WORD_BITS + 1
    if spans[r, 0] != gen or jlo < spans[r, 1] or jhi > spans[r, 2]:
        _grow_span(frame, bits, spans, gen, r, jlo, jhi, sloped, b0, sx, sy, rc, cc, bg, thr,
                   scratch)


@njit(cache=True, inline="always")
def _window_bits(bits, r, plane, j, k, mask):  # pragma: no cover - numba
    """The bits of columns ``32j + k …`` (as many as ``mask`` holds) of row ``r``."""
    return ((bits[r, plane, j] >> k) | (bits[r, plane, j + 1] << (WORD_BITS - k))) & mask


@njit(cache=True)
def _prepare_window(frame, bits, spans, gen, r, rlo, rhi, clo, chi, sloped, b0, sx, sy, rc, cc,
                    bg, thr, scratch):  # pragma: no cover - numba
    """Make the words of columns ``clo … chi`` of rows ``rlo … rhi`` valid, and record in
    ``spans[r, 3:6]`` the words valid in all those rows (the flood's test for a pixel of row
    ``r``: one comparison instead of one per row of its window)."""
    # one word more on either side than the window needs: fewer misses for a few more words
    jlo = max(clo // WORD_BITS - SPAN_PAD_WORDS, 0)
    jhi = min(chi // WORD_BITS + 1 + SPAN_PAD_WORDS, (frame.shape[1] - 1) // WORD_BITS + 1)
    lo = 0
    hi = bits.shape[2]
    for rr in range(rlo, rhi + 1):
        _grow_span(frame, bits, spans, gen, rr, jlo, jhi, sloped, b0, sx, sy, rc, cc, bg, thr,
                   scratch)
        lo = max(lo, spans[rr, 1])
        hi = min(hi, spans[rr, 2])
    spans[r, 3] = gen
    spans[r, 4] = lo
    spans[r, 5] = hi


@njit(cache=True)
def _flood_det(frame, bits, spans, sloped, b0, sx, sy, rc, cc, bg, thr, p0, half, min_density,
               gen, queue, out, scratch):  # pragma: no cover - numba
    """:func:`ekstretch.tracking.cluster._flood` on the lazy bright bits: the same tests in
    the same order (the window's bright pixels not queued yet are queued in raster order).
    The queue holds ``row << 20 | col``; ``out`` receives flat indices."""
    ny, nx = frame.shape
    r0 = p0 // nx
    c0 = p0 - r0 * nx
    bits[r0, 1, c0 // WORD_BITS] &= ~(np.int64(1) << (c0 % WORD_BITS))
    queue[0] = (r0 << 20) | c0
    qt = 1
    qh = 0
    nout = 0
    while True:
        # the flood, until a window reaches words not computed yet (then computed below: a
        # call in this loop would cost reference counting on every pixel)
        miss = False
        r = 0
        c = 0
        while qh < qt:
            q = queue[qh]
            r = q >> 20
            c = q & 0xFFFFF
            clo = max(c - half, 0)
            chi = min(c + half, nx - 1)
            if ((spans[r, 3] != gen) | (clo // WORD_BITS < spans[r, 4])
                    | (chi // WORD_BITS >= spans[r, 5])):
                miss = True
                break
            qh += 1
            rlo = max(r - half, 0)
            rhi = min(r + half, ny - 1)
            # the density count (the pixel under test is bright itself: counted, subtracted)
            m = 0
            if chi - clo < WORD_BITS:  # one word-sized chunk per row (neighbourhoods ≤ 31)
                j = clo // WORD_BITS
                k = clo - j * WORD_BITS
                mask = (np.int64(1) << (chi + 1 - clo)) - 1
                for rr in range(rlo, rhi + 1):
                    m += _popcount(_window_bits(bits, rr, 0, j, k, mask))
                if m - 1 < min_density:
                    continue
                out[nout] = r * nx + c
                nout += 1
                # queue the window's bright pixels not queued yet, in raster order
                for rr in range(rlo, rhi + 1):
                    w = _window_bits(bits, rr, 1, j, k, mask)
                    if w != 0:
                        bits[rr, 1, j] &= ~(w << k)
                        bits[rr, 1, j + 1] &= ~(w >> (WORD_BITS - k))
                        while w != 0:
                            queue[qt] = (rr << 20) | (clo + _lowest_bit(w))
                            qt += 1
                            w &= w - 1
                continue
            for a in range(clo, chi + 1, WORD_BITS):
                j = a // WORD_BITS
                k = a - j * WORD_BITS
                mask = (np.int64(1) << min(chi + 1 - a, WORD_BITS)) - 1
                for rr in range(rlo, rhi + 1):
                    m += _popcount(_window_bits(bits, rr, 0, j, k, mask))
            if m - 1 >= min_density:
                out[nout] = r * nx + c
                nout += 1
                for rr in range(rlo, rhi + 1):
                    for a in range(clo, chi + 1, WORD_BITS):
                        j = a // WORD_BITS
                        k = a - j * WORD_BITS
                        mask = (np.int64(1) << min(chi + 1 - a, WORD_BITS)) - 1
                        w = _window_bits(bits, rr, 1, j, k, mask)
                        if w != 0:
                            bits[rr, 1, j] &= ~(w << k)
                            bits[rr, 1, j + 1] &= ~(w >> (WORD_BITS - k))
                            while w != 0:
                                queue[qt] = (rr << 20) | (a + _lowest_bit(w))
                                qt += 1
                                w &= w - 1
        if not miss:
            return nout, qh
        _prepare_window(frame, bits, spans, gen, r, max(r - half, 0), min(r + half, ny - 1),
                        max(c - half, 0), min(c + half, nx - 1), sloped, b0, sx, sy, rc, cc, bg,
                        thr, scratch)


@njit(cache=True, inline="always")
def _is_bright(bits, r, c):  # pragma: no cover - numba
    return (bits[r, 0, c // WORD_BITS] >> (c % WORD_BITS)) & 1


@njit(cache=True, inline="always")
def _consider(bits, r, c, start_y, start_x, max_r2, nx, pend, pend_d2,
              npend):  # pragma: no cover - numba
    """A ring pixel: appended to the start candidates if bright and within the radius."""
    if _is_bright(bits, r, c):
        dy = r - start_y
        dx = c - start_x
        d2 = dx * dx + dy * dy
        if d2 <= max_r2:
            pend[npend] = r * nx + c
            pend_d2[npend] = d2
            return npend + 1
    return npend


@njit(cache=True)
def _grow_det(frame, bits, spans, sloped, b0, sx, sy, rc, cc, bg, thr, start_y, start_x, half,
              min_density, max_tries, max_r2, gen, ibuf, fbuf):  # pragma: no cover - numba
    """:func:`ekstretch.tracking.cluster._grow` (ring search for start pixels in order of
    distance, then flood fill) on the lazy bright bits (``bits``: int64, rows × 2 × words,
    see the module docstring; ``spans``: int64, rows × 3). Returns (n_eligible, n_tested,
    n_start_tries); the eligible flat indices are in ``ibuf[n:2n]``."""
    ny, nx = frame.shape
    n = ny * nx
    queue = ibuf[:n]
    out = ibuf[n : 2 * n]
    pend = ibuf[2 * n : 3 * n]
    pend_d2 = fbuf
    scratch = np.empty(3 * (WORD_BITS + 2))
    r0 = min(max(int(round(start_y)), 0), ny - 1)
    c0 = min(max(int(round(start_x)), 0), nx - 1)
    rmax = max(max(r0, ny - 1 - r0), max(c0, nx - 1 - c0))
    npend = 0
    tries = 0
    ntested = 0
    for ring in range(rmax + 1):
        # same scan order as _grow: top and bottom rows by column, then the sides by row
        rt = r0 - ring
        rb = r0 + ring
        ca = max(c0 - ring, 0)
        cb = min(c0 + ring, nx - 1)
        cl = c0 - ring
        cr = c0 + ring
        ra = max(r0 - ring + 1, 0)
        rz = min(r0 + ring - 1, ny - 1)
        if rt >= 0:
            _ensure(frame, bits, spans, gen, rt, ca, cb, sloped, b0, sx, sy, rc, cc, bg, thr,
                    scratch)
        if ring > 0 and rb < ny:
            _ensure(frame, bits, spans, gen, rb, ca, cb, sloped, b0, sx, sy, rc, cc, bg, thr,
                    scratch)
        if ring == 0:
            npend = _consider(bits, r0, c0, start_y, start_x, max_r2, nx, pend, pend_d2, npend)
        else:
            for r in range(ra, rz + 1):
                _ensure(frame, bits, spans, gen, r, ca, cb, sloped, b0, sx, sy, rc, cc, bg,
                        thr, scratch)
            for c in range(ca, cb + 1):
                if rt >= 0:
                    npend = _consider(bits, rt, c, start_y, start_x, max_r2, nx, pend, pend_d2,
                                      npend)
                if rb < ny:
                    npend = _consider(bits, rb, c, start_y, start_x, max_r2, nx, pend, pend_d2,
                                      npend)
            for r in range(ra, rz + 1):
                if cl >= 0:
                    npend = _consider(bits, r, cl, start_y, start_x, max_r2, nx, pend, pend_d2,
                                      npend)
                if cr < nx:
                    npend = _consider(bits, r, cr, start_y, start_x, max_r2, nx, pend, pend_d2,
                                      npend)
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
            nout, nt = _flood_det(frame, bits, spans, sloped, b0, sx, sy, rc, cc, bg, thr, p,
                                  half, min_density, gen, queue, out, scratch)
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
