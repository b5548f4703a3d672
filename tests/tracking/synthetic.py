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


class TwinBeadCamera:
    """Bead frames from the digital twin's optics and camera at a chosen SNR.

    The bead is one point emitter rendered with the twin's PSF
    (:func:`ekstretch.physics.optics.render_expected`, σ = the preset's ``psf_sigma_um``) and
    exposed by the twin's sCMOS model (:func:`ekstretch.physics.camera.expose`: Poisson shot
    noise, read noise, dark current, the sensor's fixed hot pixels, 16-bit ADC).

    **SNR** = expected peak pixel signal above the background (ADU) / the background's noise
    sigma (ADU, from :func:`ekstretch.physics.camera.photon_transfer_expectation`: shot noise
    of the background, read noise, quantisation). The bead's photons are set per frame so
    that the expected peak is exactly ``snr · sigma`` whatever the sub-pixel position.

    Positions ``(x_px, y_px)`` are in the tracker's index convention (pixel centres at
    integers) within the ROI.
    """

    def __init__(
        self,
        preset: str = "bead190",
        shape: tuple[int, int] = (128, 128),
        background_photons: float | None = None,
        roi_origin: tuple[int, int] = (536, 536),
    ) -> None:
        from ekstretch.config import load_settings
        from ekstretch.physics.camera import SensorModel, photon_transfer_expectation

        s = load_settings(preset)
        cam, optics = s.device.camera, s.device.optics
        self.sensor = SensorModel(
            qe=cam.qe, read_noise_e=cam.read_noise_e, gain_e_per_adu=cam.gain_e_per_adu,
            offset_adu=cam.offset_adu, bit_depth=cam.bit_depth, full_well_e=cam.full_well_e,
            dark_current_e_per_px_per_s=cam.dark_current_e_per_px_per_s,
            hot_pixel_fraction=cam.hot_pixel_fraction, hot_pixel_e_per_s=cam.hot_pixel_e_per_s,
            sensor_shape=(cam.sensor_height_px, cam.sensor_width_px),
        )
        self.exposure_s = s.timing.exposure_s
        self.pixel_um = optics.pixel_um
        self.psf_sigma_px = optics.psf_sigma_um / optics.pixel_um
        self.background_photons = (optics.background_photons_per_px_per_s * self.exposure_s
                                   if background_photons is None else float(background_photons))
        self.shape = shape
        self.roi_origin = roi_origin
        _, var = photon_transfer_expectation(self.background_photons, self.sensor,
                                             self.exposure_s)
        self.noise_adu = math.sqrt(var)

    def expected(self, x_px: float, y_px: float, snr: float) -> np.ndarray:
        """Expected photons per pixel of a bead at ``(x_px, y_px)`` with the given SNR."""
        from ekstretch.physics.optics import render_expected

        xy = np.array([[[x_px + 0.5, y_px + 0.5]]])
        unit = render_expected(xy, np.ones(1), self.shape, self.psf_sigma_px)
        peak_photons = snr * self.noise_adu * self.sensor.gain_e_per_adu / self.sensor.qe
        return unit * (peak_photons / unit.max())

    def frame(self, rng: np.random.Generator, x_px: float | None = None,
              y_px: float | None = None, snr: float = 0.0) -> np.ndarray:
        """One noisy uint16 frame; no bead when ``x_px`` is None."""
        from ekstretch.physics.camera import expose

        img = (np.zeros(self.shape) if x_px is None or snr <= 0
               else self.expected(x_px, y_px, snr))
        return expose(img, self.sensor, self.exposure_s, rng,
                      background_photons_per_px=self.background_photons,
                      roi_origin=self.roi_origin)
