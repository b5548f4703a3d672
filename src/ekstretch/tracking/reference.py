"""Pure-Python transcription of the paper's tracker: a baseline for speed and a test oracle.

Plain lists and loops, no numpy vectorisation and no numba: the image is thresholded pixel by
pixel into a list-of-lists binary image, the bright pixels are ranked by distance to the start
point, and the eligible/prospective lists grow exactly as described in the paper (see
:mod:`ekstretch.tracking.cluster` for the rules, which this module follows to the letter:
same neighbour order, same first-in-first-out prospective list, same tie and ineligible-start
rules, so the result — including its order — is identical to the numba version).
"""

from __future__ import annotations

import math

import numpy as np

from ekstretch.tracking.measure import END_WINDOW_PX

__all__ = ["reference_cluster", "reference_detection_image", "reference_track_frame"]


def reference_cluster(
    binary: list[list[bool]] | np.ndarray,
    start_xy_px: tuple[float, float],
    neighborhood: int = 5,
    min_density: int = 6,
    max_start_tries: int = 64,
    max_start_radius_px: float | None = None,
) -> list[tuple[int, int]]:
    """Paper's density clustering on a binary image (rows of bools).

    Args:
        binary: binary image, ``binary[row][col]`` True for bright pixels.
        start_xy_px: start point ``(x_px, y_px)`` = (col, row), px.
        neighborhood: side of the square neighbourhood, px (odd).
        min_density: minimum number of other bright pixels in the neighbourhood.
        max_start_tries: bright start pixels tried, nearest first.
        max_start_radius_px: only bright pixels this close to the start are tried, px.

    Returns:
        List of eligible ``(row, col)`` in the order they were tested; empty for no object.
    """
    if isinstance(binary, np.ndarray):
        binary = binary.tolist()
    ny = len(binary)
    nx = len(binary[0])
    half = neighborhood // 2
    x0, y0 = float(start_xy_px[0]), float(start_xy_px[1])
    max_r2 = math.inf if max_start_radius_px is None else float(max_start_radius_px) ** 2

    # bright pixels in order of distance to the start (ties: lower row, then lower column)
    candidates = []
    for r in range(ny):
        for c in range(nx):
            if binary[r][c]:
                dy = r - y0
                dx = c - x0
                d2 = dx * dx + dy * dy
                if d2 <= max_r2:
                    candidates.append((d2, r, c))
    candidates.sort()

    seen = set()  # pixels already tested or waiting in the prospective list
    for _, r_start, c_start in candidates[:max_start_tries]:
        eligible = []
        prospective = [(r_start, c_start)]
        seen.add((r_start, c_start))
        i = 0
        while i < len(prospective):
            r, c = prospective[i]
            i += 1
            neighbours = []
            for rr in range(max(r - half, 0), min(r + half, ny - 1) + 1):
                for cc in range(max(c - half, 0), min(c + half, nx - 1) + 1):
                    if binary[rr][cc] and (rr != r or cc != c):
                        neighbours.append((rr, cc))
            if len(neighbours) >= min_density:
                eligible.append((r, c))
                for q in neighbours:
                    if q not in seen:
                        seen.add(q)
                        prospective.append(q)
        if eligible:
            return eligible
    return []


def reference_detection_image(
    frame: np.ndarray, background: float | None = None
) -> list[list[float]]:
    """The default tracker's detection image in pure Python (test oracle).

    3×3 binomial smoothing: ``[1, 2, 1]/4`` along each row with the edge pixels replicated,
    then the same along each column, in float64 with the same operation order as the numba
    kernel, each result rounded to float32. With ``background``, pixels whose raw value is not
    above it (or is not finite) become NaN.
    """
    values = frame.tolist()
    ny, nx = len(values), len(values[0])
    rows = []
    for r in range(ny):
        row = values[r]
        out = []
        for c in range(nx):
            cl, cr = max(c - 1, 0), min(c + 1, nx - 1)
            out.append((float(row[cl]) + 2.0 * float(row[c]) + float(row[cr])) * 0.25)
        rows.append(out)
    det = []
    for r in range(ny):
        ru, rd = max(r - 1, 0), min(r + 1, ny - 1)
        out = []
        for c in range(nx):
            v = float(np.float32((rows[ru][c] + 2.0 * rows[r][c] + rows[rd][c]) * 0.25))
            if background is not None and not float(values[r][c]) > background:
                v = math.nan
            out.append(v)
        det.append(out)
    return det


def reference_track_frame(
    frame: np.ndarray,
    stagnation_px: tuple[float, float],
    pixel_um: float,
    threshold: float,
    background: float,
    neighborhood: int = 5,
    min_density: int = 6,
) -> dict[str, float]:
    """Threshold + cluster + centroid + extension in pure Python (the benchmark baseline).

    Args:
        frame: 2-D image, ADU.
        stagnation_px: stagnation point ``(x_px, y_px)``, also the start point, px.
        pixel_um: pixel size in the sample plane, µm.
        threshold: brightness threshold, ADU.
        background: background level subtracted before the centroid, ADU.

    Returns:
        Dict with ``x_um, y_um`` (centroid relative to the stagnation point), ``extension_x_um,
        extension_y_um, intensity`` (ADU) and ``n_pixels``; NaN positions for no object.
    """
    values = frame.tolist()
    binary = [[v > threshold and v < math.inf for v in row] for row in values]
    pixels = reference_cluster(binary, stagnation_px, neighborhood, min_density)
    if not pixels:
        nan = math.nan
        return {
            "x_um": nan,
            "y_um": nan,
            "extension_x_um": nan,
            "extension_y_um": nan,
            "intensity": 0.0,
            "n_pixels": 0,
        }
    sw = swx = swy = total = 0.0
    rmin = cmin = math.inf
    rmax = cmax = -math.inf
    for r, c in pixels:
        v = values[r][c] - background
        total += v
        w = v if v > 0 else 0.0
        sw += w
        swx += w * c
        swy += w * r
        rmin, rmax = min(rmin, r), max(rmax, r)
        cmin, cmax = min(cmin, c), max(cmax, c)
    if sw > 0:
        cx, cy = swx / sw, swy / sw
    else:
        cx = sum(c for _, c in pixels) / len(pixels)
        cy = sum(r for r, _ in pixels) / len(pixels)
    xs, ys = stagnation_px
    # ends of the x profile at half of each end's level (see measure._half_level_ends)
    m = int(cmax - cmin) + 1
    prof = [0.0] * m
    for r, c in pixels:
        v = values[r][c] - background
        if v > 0:
            prof[c - int(cmin)] += v
    window = min(END_WINDOW_PX, m)
    half = 0.5 * max(prof[:window])
    xl = -0.5
    for i in range(m):
        if prof[i] >= half:
            if i > 0:
                xl = (i - 1) + (half - prof[i - 1]) / (prof[i] - prof[i - 1]) \
                    if prof[i] > prof[i - 1] else i - 0.5
            break
    half = 0.5 * max(prof[m - window:])
    xr = m - 0.5
    for i in range(m - 1, -1, -1):
        if prof[i] >= half:
            if i < m - 1:
                xr = (i + 1) - (half - prof[i + 1]) / (prof[i] - prof[i + 1]) \
                    if prof[i] > prof[i + 1] else i + 0.5
            break
    return {
        "x_um": (cx - xs) * pixel_um,
        "y_um": (cy - ys) * pixel_um,
        "extension_x_um": (min(xr, m - 0.5) - max(xl, -0.5)) * pixel_um,
        "extension_y_um": (rmax - rmin + 1) * pixel_um,
        "intensity": total,
        "n_pixels": len(pixels),
    }
