"""Synthetic fluorescence images with known truth for the tracking tests.

Expected photon images are built analytically (pixel-centre sampling of a Gaussian PSF, or a
line segment convolved with it), then passed through a camera model (Poisson shot noise,
Gaussian read noise, offset, uint16 clipping). All coordinates are ``(x_px, y_px)`` =
(col, row); every function that draws noise takes a ``numpy.random.Generator``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf

__all__ = [
    "add_hot_pixels",
    "camera",
    "gaussian_spot",
    "polyline",
    "stretched_line",
]


def _grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.indices(shape, dtype=np.float64)
    return cols, rows


def gaussian_spot(
    shape: tuple[int, int], x_px: float, y_px: float, sigma_px: float, photons: float
) -> np.ndarray:
    """Expected photons per pixel of a Gaussian spot holding ``photons`` in total.

    The PSF is integrated over each pixel (erf differences), so the intensity centroid of the
    noise-free image is exactly ``(x_px, y_px)`` away from the border.
    """
    ny, nx = shape
    s = math.sqrt(2.0) * sigma_px
    ex = np.arange(nx + 1, dtype=np.float64) - 0.5
    ey = np.arange(ny + 1, dtype=np.float64) - 0.5
    px = np.diff(0.5 * erf((ex - x_px) / s))
    py = np.diff(0.5 * erf((ey - y_px) / s))
    return photons * np.outer(py, px)


def stretched_line(
    shape: tuple[int, int],
    p0_xy: tuple[float, float],
    p1_xy: tuple[float, float],
    sigma_px: float,
    photons_per_px: float,
) -> np.ndarray:
    """Expected photons per pixel of a uniform line segment ``p0 → p1`` blurred by the PSF.

    ``photons_per_px`` is the photon count per pixel of contour length.
    """
    cols, rows = _grid(shape)
    (x0, y0), (x1, y1) = p0_xy, p1_xy
    length = math.hypot(x1 - x0, y1 - y0)
    if length == 0:
        return gaussian_spot(shape, x0, y0, sigma_px, 0.0)
    ux, uy = (x1 - x0) / length, (y1 - y0) / length
    t = (cols - x0) * ux + (rows - y0) * uy  # along the segment
    d = -(cols - x0) * uy + (rows - y0) * ux  # across
    s = math.sqrt(2.0) * sigma_px
    along = 0.5 * (erf((length - t) / s) - erf(-t / s))
    across = np.exp(-0.5 * (d / sigma_px) ** 2) / (math.sqrt(2 * math.pi) * sigma_px)
    return photons_per_px * along * across


def polyline(
    shape: tuple[int, int],
    points_xy: np.ndarray,
    sigma_px: float,
    photons_per_px: float,
) -> np.ndarray:
    """Expected photons of a chain of line segments through ``points_xy`` ((k, 2) of x, y)."""
    img = np.zeros(shape, dtype=np.float64)
    for a, b in zip(points_xy[:-1], points_xy[1:], strict=True):
        img += stretched_line(shape, tuple(a), tuple(b), sigma_px, photons_per_px)
    return img


def camera(
    photons: np.ndarray,
    rng: np.random.Generator,
    background_photons: float = 20.0,
    offset_adu: float = 100.0,
    read_noise_adu: float = 2.0,
    gain_adu_per_photon: float = 1.0,
) -> np.ndarray:
    """Noisy uint16 camera frame (ADU) from expected photons per pixel."""
    counts = rng.poisson(photons + background_photons).astype(np.float64)
    adu = offset_adu + gain_adu_per_photon * counts + rng.normal(0.0, read_noise_adu, photons.shape)
    return np.clip(np.rint(adu), 0, 65535).astype(np.uint16)


def add_hot_pixels(
    frame: np.ndarray, n: int, value: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Copy of ``frame`` with ``n`` random single hot pixels at ``value``; also their (row, col)."""
    out = frame.copy()
    rows = rng.integers(0, frame.shape[0], n)
    cols = rng.integers(0, frame.shape[1], n)
    out[rows, cols] = value
    return out, np.stack([rows, cols], axis=1)
