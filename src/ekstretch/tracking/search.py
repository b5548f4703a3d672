"""Search a (large) frame for objects to trap, nearest to the stagnation point first.

Not the hot path: runs once per capture attempt on the full search frame. Steps:

1. bright = ``frame > threshold`` (NaN/±inf never bright; threshold automatic when None);
2. label the bright connected regions (8-connected by default, ``scipy.ndimage.label``);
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
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ekstretch.tracking.cluster import check_frame, check_start
from ekstretch.tracking.threshold import DEFAULT_K_SIGMA, estimate_background, resolve_threshold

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
    thr = resolve_threshold(frame, threshold, k_sigma)
    bg = estimate_background(frame, thr) if background is None else float(background)
    if not math.isfinite(bg):
        raise ValueError(f"background must be finite (ADU), got {background!r}")

    values = frame.astype(np.float64, copy=False)
    bright = np.isfinite(values) & (values > thr)
    structure = ndimage.generate_binary_structure(2, connectivity)
    labels, n = ndimage.label(bright, structure=structure)
    if n == 0:
        return []
    sel = labels > 0
    lab = labels[sel]
    rows, cols = np.nonzero(sel)
    v = values[sel] - bg
    w = np.maximum(v, 0.0)
    nbin = n + 1
    count = np.bincount(lab, minlength=nbin)
    total = np.bincount(lab, weights=v, minlength=nbin)
    sw = np.bincount(lab, weights=w, minlength=nbin)
    swx = np.bincount(lab, weights=w * cols, minlength=nbin)
    swy = np.bincount(lab, weights=w * rows, minlength=nbin)
    sx = np.bincount(lab, weights=cols.astype(np.float64), minlength=nbin)
    sy = np.bincount(lab, weights=rows.astype(np.float64), minlength=nbin)
    slices = ndimage.find_objects(labels)

    out: list[Candidate] = []
    for k in range(1, nbin):
        if count[k] < min_pixels:
            continue
        if sw[k] > 0:
            cx, cy = swx[k] / sw[k], swy[k] / sw[k]
        else:
            cx, cy = sx[k] / count[k], sy[k] / count[k]
        x_um = (cx - xs) * pixel_um
        y_um = (cy - ys) * pixel_um
        if exclude_band_um is not None and abs(y_um) < exclude_band_um:
            continue
        sl_r, sl_c = slices[k - 1]
        out.append(
            Candidate(
                x_um=float(x_um),
                y_um=float(y_um),
                x_px=float(cx),
                y_px=float(cy),
                distance_um=float(math.hypot(x_um, y_um)),
                intensity=float(total[k]),
                n_pixels=int(count[k]),
                bbox=(sl_c.start, sl_r.start, sl_c.stop - sl_c.start, sl_r.stop - sl_r.start),
                passed_intensity=bool(total[k] >= min_intensity),
            )
        )
    out.sort(key=lambda c: (c.distance_um, -c.intensity))
    return out


def best_candidate(candidates: list[Candidate]) -> Candidate | None:
    """The nearest candidate that passed the intensity screen, or None."""
    for c in candidates:
        if c.passed_intensity:
            return c
    return None
