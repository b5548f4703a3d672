"""Density-based clustering of bright pixels, grown from a start pixel (the paper's algorithm).

A pixel is *bright* when ``value > threshold``; NaN and ±inf pixels are never bright. Around
each pixel we look at a square *neighbourhood* of ``neighborhood × neighborhood`` pixels
(default 5×5, clipped at the image border). A bright pixel is *eligible* when its
neighbourhood holds at least ``min_density`` (default 6) **other** bright pixels.

Algorithm (paper, "Tracking of deformable objects"), as implemented:

1. Start at the bright pixel nearest the start point (Euclidean distance from the float start
   position ``(x_px, y_px) = (col, row)``; ties broken by lower row, then lower column).
2. Test it for the minimum density. If eligible it joins the *eligible* list and all bright
   pixels of its neighbourhood not seen before join the *prospective* list.
3. Test the prospective pixels in first-in-first-out order, growing both lists the same way;
   every pixel is tested at most once.
4. Stop when the prospective list is exhausted. The result is the eligible list: the pixels
   that meet the density and are contiguous with the start through this growth.

Ineligible start: if the nearest bright pixel is not eligible (an isolated noise pixel), the
next nearest bright pixel is tried, and so on, up to ``max_start_tries`` bright pixels within
``max_start_radius_px`` of the start point. If none of them is eligible the result is an
empty cluster — "no object", a normal outcome, not an error.

Implementation: numba kernels working on the raw frame (thresholding is done lazily, pixel by
pixel), with work arrays preallocated in a :class:`ClusterWorkspace` and a generation stamp
instead of clearing a full-image "seen" mask. The nearest bright pixel is found by scanning
square rings outward from the start, stopping as soon as the nearest candidates are certain.
The cost therefore grows with the cluster area (≈ neighborhood² reads per tested pixel), not
with the image area — except when no bright pixel is near, where the ring scan may cover the
whole image (bound it with ``max_start_radius_px``).
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Callable

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

__all__ = [
    "DEFAULT_MAX_START_TRIES",
    "DEFAULT_MIN_DENSITY",
    "DEFAULT_NEIGHBORHOOD",
    "ClusterWorkspace",
    "check_cluster_params",
    "check_frame",
    "check_start",
    "cluster_from_seed",
    "cluster_frame",
    "cluster_mask",
    "workspace_for",
]

DEFAULT_NEIGHBORHOOD = 5
"""Default side of the square neighbourhood, px (odd)."""

DEFAULT_MIN_DENSITY = 6
"""Default minimum number of other bright pixels in the neighbourhood for eligibility."""

DEFAULT_MAX_START_TRIES = 64
"""Default number of bright start pixels tried (in order of distance) before "no object"."""


# --------------------------------------------------------------------------------------------
# validation at the API boundary (numba kernels assume all of this holds)
# --------------------------------------------------------------------------------------------


def check_frame(frame: object, name: str = "frame") -> np.ndarray:
    """Validate a 2-D numeric image and return it in native byte order (no copy if already so).

    Raises:
        TypeError: if ``frame`` is not a numpy array or its dtype is not integer/float.
        ValueError: if it is not 2-D or is empty.
    """
    if not isinstance(frame, np.ndarray):
        raise TypeError(f"{name} must be a numpy.ndarray, got {type(frame).__name__}")
    if frame.dtype.kind not in "uif":
        raise TypeError(
            f"{name} must have an integer or floating dtype (e.g. uint16, float32), "
            f"got {frame.dtype}"
        )
    if frame.ndim != 2:
        raise ValueError(f"{name} must be 2-D (rows, cols), got shape {frame.shape}")
    if frame.size == 0:
        raise ValueError(f"{name} must not be empty, got shape {frame.shape}")
    if not frame.dtype.isnative:
        frame = frame.astype(frame.dtype.newbyteorder("="))
    return frame


def check_start(start_xy_px: tuple[float, float], name: str = "start_xy_px") -> tuple[float, float]:
    """Validate a ``(x_px, y_px)`` = (col, row) point; return it as two floats.

    Raises:
        ValueError: if it is not a pair of finite numbers.
    """
    try:
        x_in, y_in = start_xy_px
        x, y = float(x_in), float(y_in)
    except (TypeError, ValueError):
        raise ValueError(
            f"{name} must be a pair of numbers (x_px, y_px), got {start_xy_px!r}"
        ) from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{name} must be finite, got {start_xy_px!r}")
    return x, y


def check_cluster_params(
    neighborhood: int, min_density: int, max_start_tries: int, max_start_radius_px: float | None
) -> tuple[int, float]:
    """Validate clustering parameters; return ``(half_width_px, max_start_radius_px²)``.

    Raises:
        ValueError: for an even or < 3 neighbourhood, a density outside
            ``0 .. neighborhood²-1``, ``max_start_tries < 1`` or a negative/NaN radius.
    """
    if not isinstance(neighborhood, int | np.integer) or neighborhood < 3 or neighborhood % 2 == 0:
        raise ValueError(f"neighborhood must be an odd integer >= 3 (px), got {neighborhood!r}")
    n_other = neighborhood * neighborhood - 1
    if not isinstance(min_density, int | np.integer) or not 0 <= min_density <= n_other:
        raise ValueError(
            f"min_density must be an integer in 0..{n_other} for a {neighborhood}x{neighborhood} "
            f"neighbourhood, got {min_density!r}"
        )
    if not isinstance(max_start_tries, int | np.integer) or max_start_tries < 1:
        raise ValueError(f"max_start_tries must be an integer >= 1, got {max_start_tries!r}")
    if max_start_radius_px is None:
        max_r2 = math.inf
    else:
        radius = float(max_start_radius_px)
        if not radius >= 0:
            raise ValueError(
                f"max_start_radius_px must be >= 0 or None, got {max_start_radius_px!r}"
            )
        max_r2 = radius * radius
    return int(neighborhood) // 2, max_r2


# --------------------------------------------------------------------------------------------
# work arrays
# --------------------------------------------------------------------------------------------


class ClusterWorkspace:
    """Preallocated work arrays for clustering images of one shape (not thread-safe).

    Holds a per-pixel generation stamp (``stamp[p] == gen`` means "seen in this call"), so no
    full-image array is cleared between calls, plus flat-index buffers for the prospective
    queue, the eligible output and the start candidates.
    """

    _GEN_LIMIT = 2**31 - 2

    def __init__(self, shape: tuple[int, int], neighborhood: int = DEFAULT_NEIGHBORHOOD) -> None:
        ny, nx = (int(v) for v in shape)
        if ny < 1 or nx < 1:
            raise ValueError(f"shape must be positive (rows, cols), got {shape!r}")
        n = ny * nx
        self.shape = (ny, nx)
        self.n = n
        self.stamp = np.zeros(n, dtype=np.int32)
        # one int64 buffer (fewer kernel arguments = cheaper dispatch):
        # [0, n) prospective queue | [n, 2n) eligible output | [2n, 3n) start candidates |
        # [3n, ...) bright neighbours of the pixel under test
        self.ibuf = np.empty(3 * n + neighborhood * neighborhood, dtype=np.int64)
        self.fbuf = np.empty(n, dtype=np.float64)  # squared distances of the start candidates
        # the default tracker's detection image, computed lazily where the clustering reads
        # it (ekstretch.tracking.detect): bright / not-yet-queued bits, 32 columns a word,
        # valid in one span of words per row; spans[r] = (generation, first, end word) of
        # row r, then the same of the words valid in all the rows of a window centred on r
        self.spans = np.zeros((ny, 6), dtype=np.int64)
        self.gen = 0
        self._bits: np.ndarray | None = None
        self._resid: np.ndarray | None = None

    def det_bits(self) -> np.ndarray:
        """int64 ``(rows, 2, words)`` array for the detection image's bits (first use)."""
        if self._bits is None:
            if self.shape[1] >= 2**20:
                raise ValueError(f"frames wider than 2**20 px are not supported: {self.shape}")
            self._bits = np.zeros((self.shape[0], 2, (self.shape[1] + 31) // 32 + 1),
                                  dtype=np.int64)
        return self._bits

    def resid_image(self) -> np.ndarray:
        """float32 ``shape`` array for the background-subtracted frame (first use)."""
        if self._resid is None:
            self._resid = np.empty(self.shape, dtype=np.float32)
        return self._resid

    def next_gen(self) -> int:
        """Advance and return the generation number (clears the stamps on wrap-around)."""
        self.gen += 1
        if self.gen >= self._GEN_LIMIT:
            self.stamp.fill(0)
            self.spans.fill(0)
            self.gen = 1
        return self.gen

    def reserve(self, neighborhood: int) -> None:
        """Make room for the neighbour list of a ``neighborhood × neighborhood`` window."""
        size = 3 * self.n + neighborhood * neighborhood
        if self.ibuf.shape[0] < size:
            self.ibuf = np.empty(size, dtype=np.int64)

    @property
    def out(self) -> np.ndarray:
        """Eligible flat pixel indices written by the last run (first n are valid)."""
        return self.ibuf[self.n : 2 * self.n]


_local = threading.local()
_CACHE_SIZE = 4


def workspace_for(shape: tuple[int, int]) -> ClusterWorkspace:
    """Thread-local cached :class:`ClusterWorkspace` for ``shape`` (last few shapes kept)."""
    cache: OrderedDict[tuple[int, int], ClusterWorkspace] | None = getattr(_local, "cache", None)
    if cache is None:
        cache = OrderedDict()
        _local.cache = cache
    key = (int(shape[0]), int(shape[1]))
    ws = cache.get(key)
    if ws is None:
        ws = ClusterWorkspace(key)
        cache[key] = ws
        while len(cache) > _CACHE_SIZE:
            cache.popitem(last=False)
    else:
        cache.move_to_end(key)
    return ws


# --------------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------------


def _ctpop(typingctx, x):  # pragma: no cover - numba
    def codegen(context, builder, sig, args):
        return builder.ctpop(args[0])

    return x(x), codegen


def _cttz(typingctx, x):  # pragma: no cover - numba
    def codegen(context, builder, sig, args):
        return builder.cttz(args[0], context.get_constant(types.boolean, True))

    return x(x), codegen


#: number of set bits of an integer (LLVM ``ctpop``)
_popcount: Callable[[int], int] = intrinsic(_ctpop)  # type: ignore[assignment]
#: index of the lowest set bit of a non-zero integer (LLVM ``cttz``)
_lowest_bit: Callable[[int], int] = intrinsic(_cttz)  # type: ignore[assignment]


@njit(cache=True, inline="always")
def _bright(v, thr):  # pragma: no cover - numba
    # (v - v) == 0 rejects NaN and ±inf; it is constant-folded away for integer frames
    return (v > thr) & ((v - v) == 0)


@njit(cache=True)
def _flood(frame, thr, p0, half, min_density, stamp, gen, queue, out, nb):  # pragma: no cover
    """Grow the eligible set from flat pixel ``p0``; return (n_eligible, n_tested)."""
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
        # branch-free count of the bright pixels of the window, listing them in nb[:m] (each
        # index is written, the count advances only if bright). The pixel under test is bright
        # itself, so it is counted (and listed: it is already stamped, so it is not queued
        # again) and subtracted from the density.
        m = 0
        if half == 2 and r >= 2 and r < ny - 2 and c >= 2 and c < nx - 2:
            # default 5x5 window away from the border: constant bounds (unrolled, ~2x faster)
            for dr in range(-2, 3):
                rr = r + dr
                base = rr * nx
                for dc in range(-2, 3):
                    cc = c + dc
                    nb[m] = base + cc
                    m += _bright(frame[rr, cc], thr)
        else:
            rlo = max(r - half, 0)
            rhi = min(r + half, ny - 1)
            clo = max(c - half, 0)
            chi = min(c + half, nx - 1)
            for rr in range(rlo, rhi + 1):
                base = rr * nx
                for cc in range(clo, chi + 1):
                    nb[m] = base + cc
                    m += _bright(frame[rr, cc], thr)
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
def _grow(
    frame, thr, start_y, start_x, half, min_density, max_tries, max_r2, stamp, gen, ibuf, fbuf
):  # pragma: no cover - numba
    """Ring search for start pixels in order of distance, then flood fill.

    Returns (n_eligible, n_tested, n_start_tries); the eligible flat indices are in
    ``ibuf[n:2n]`` (see :class:`ClusterWorkspace`).
    """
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
        # --- scan the square ring at Chebyshev distance `ring` from (r0, c0)
        if ring == 0:
            if _bright(frame[r0, c0], thr):
                dy = r0 - start_y
                dx = c0 - start_x
                d2 = dx * dx + dy * dy
                if d2 <= max_r2:
                    pend[npend] = r0 * nx + c0
                    pend_d2[npend] = d2
                    npend += 1
        else:
            rt = r0 - ring
            rb = r0 + ring
            for c in range(max(c0 - ring, 0), min(c0 + ring, nx - 1) + 1):
                dx = c - start_x
                if rt >= 0 and _bright(frame[rt, c], thr):
                    dy = rt - start_y
                    d2 = dx * dx + dy * dy
                    if d2 <= max_r2:
                        pend[npend] = rt * nx + c
                        pend_d2[npend] = d2
                        npend += 1
                if rb < ny and _bright(frame[rb, c], thr):
                    dy = rb - start_y
                    d2 = dx * dx + dy * dy
                    if d2 <= max_r2:
                        pend[npend] = rb * nx + c
                        pend_d2[npend] = d2
                        npend += 1
            cl = c0 - ring
            cr = c0 + ring
            for r in range(max(r0 - ring + 1, 0), min(r0 + ring - 1, ny - 1) + 1):
                dy = r - start_y
                if cl >= 0 and _bright(frame[r, cl], thr):
                    dx = cl - start_x
                    d2 = dx * dx + dy * dy
                    if d2 <= max_r2:
                        pend[npend] = r * nx + cl
                        pend_d2[npend] = d2
                        npend += 1
                if cr < nx and _bright(frame[r, cr], thr):
                    dx = cr - start_x
                    d2 = dx * dx + dy * dy
                    if d2 <= max_r2:
                        pend[npend] = r * nx + cr
                        pend_d2[npend] = d2
                        npend += 1
        # --- every pixel not scanned yet is at distance >= ring + 0.5 from the start, so
        # pending candidates closer than that are final: try them nearest first.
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
            nout, nt = _flood(frame, thr, p, half, min_density, stamp, gen, queue, out, nb)
            ntested += nt
            if nout > 0 or tries >= max_tries:
                return nout, ntested, tries
        if last:
            break
    return 0, ntested, tries


def run_cluster(
    frame: np.ndarray,
    threshold: float,
    start_x_px: float,
    start_y_px: float,
    half: int,
    min_density: int,
    max_start_tries: int,
    max_r2: float,
    ws: ClusterWorkspace,
) -> int:
    """Run the kernel on validated input; eligible flat indices are ``ws.out[:n]``. Returns n."""
    ws.reserve(2 * half + 1)
    nout, _, _ = _grow(
        frame,
        threshold,
        start_y_px,
        start_x_px,
        half,
        min_density,
        max_start_tries,
        max_r2,
        ws.stamp,
        ws.next_gen(),
        ws.ibuf,
        ws.fbuf,
    )
    return int(nout)


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------


def cluster_frame(
    frame: np.ndarray,
    threshold: float,
    start_xy_px: tuple[float, float],
    neighborhood: int = DEFAULT_NEIGHBORHOOD,
    min_density: int = DEFAULT_MIN_DENSITY,
    max_start_tries: int = DEFAULT_MAX_START_TRIES,
    max_start_radius_px: float | None = None,
) -> np.ndarray:
    """Cluster the bright pixels (``frame > threshold``) contiguous with the start point.

    Args:
        frame: 2-D image (rows, cols), any integer or float dtype, ADU.
        threshold: brightness threshold, ADU (a pixel is bright when ``value > threshold``).
        start_xy_px: start point ``(x_px, y_px)`` = (col, row) in pixels; may lie outside the
            image (the search then starts at the nearest image pixel).
        neighborhood: side of the square neighbourhood, px (odd, >= 3).
        min_density: minimum number of other bright pixels in the neighbourhood.
        max_start_tries: number of bright start pixels tried, nearest first.
        max_start_radius_px: only bright pixels within this distance of the start point are
            tried as start pixels, px (None: no limit).

    Returns:
        ``(n, 2)`` int64 array of ``(row, col)`` of the eligible pixels in the order they were
        found (breadth first from the start pixel); ``n == 0`` means no object.
    """
    frame = check_frame(frame)
    threshold = float(threshold)
    if math.isnan(threshold):
        raise ValueError("threshold must be a number (ADU), got NaN")
    x, y = check_start(start_xy_px)
    half, max_r2 = check_cluster_params(
        neighborhood, min_density, max_start_tries, max_start_radius_px
    )
    ws = workspace_for(frame.shape)
    n = run_cluster(
        frame, threshold, x, y, half, int(min_density), int(max_start_tries), max_r2, ws
    )
    flat = ws.out[:n]
    rows, cols = np.divmod(flat, frame.shape[1])
    return np.stack([rows, cols], axis=1)


def cluster_from_seed(
    binary: np.ndarray,
    start_xy_px: tuple[float, float],
    neighborhood: int = DEFAULT_NEIGHBORHOOD,
    min_density: int = DEFAULT_MIN_DENSITY,
    max_start_tries: int = DEFAULT_MAX_START_TRIES,
    max_start_radius_px: float | None = None,
) -> np.ndarray:
    """Cluster a binary image (True = bright) from the start point; see :func:`cluster_frame`.

    Returns:
        ``(n, 2)`` int64 array of ``(row, col)`` of the eligible pixels, breadth-first order;
        empty for no object.

    Raises:
        TypeError: if ``binary`` is not a bool array.
    """
    if not isinstance(binary, np.ndarray) or binary.dtype != np.bool_:
        raise TypeError(
            "binary must be a numpy bool array (True = bright), got "
            f"{getattr(binary, 'dtype', type(binary).__name__)}"
        )
    return cluster_frame(
        binary.view(np.uint8),
        0.5,
        start_xy_px,
        neighborhood,
        min_density,
        max_start_tries,
        max_start_radius_px,
    )


def cluster_mask(shape: tuple[int, int], pixels: np.ndarray) -> np.ndarray:
    """Bool mask of ``shape`` (rows, cols) with the ``(n, 2)`` ``(row, col)`` pixels set."""
    mask = np.zeros(shape, dtype=bool)
    if len(pixels):
        mask[pixels[:, 0], pixels[:, 1]] = True
    return mask
