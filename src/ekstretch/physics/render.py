"""From point emitters to the camera's frame: PSF, background and sensor noise.

:class:`Renderer` turns the emitters of one exposure (all blur samples, ROI pixels; see
:mod:`ekstretch.physics.scene`) into expected photons per pixel with the pixel-integrated
Gaussian PSF (``optics.render_expected_into``) and then into a noisy uint16 frame with the
sCMOS model (``camera.expose``: uniform background, dark current, hot pixels, shot and read
noise, gain, offset, clipping). The expected-photon buffer is kept between frames and only
the rows that were drawn are cleared.

The noise draws come from the generator passed in (the twin's, after the world's draws of
the same frame), so a frame is reproducible from the seed.
"""

from __future__ import annotations

import numpy as np

from ekstretch.config import Settings
from ekstretch.physics import camera, optics

__all__ = ["Renderer", "sensor_model"]


def sensor_model(settings: Settings) -> camera.SensorModel:
    """The camera's sensor model from the settings (hot-pixel pattern seeded from
    ``settings.seed``, so a device keeps its hot pixels for a seed)."""
    cam = settings.device.camera
    return camera.SensorModel(
        qe=cam.qe,
        read_noise_e=cam.read_noise_e,
        gain_e_per_adu=cam.gain_e_per_adu,
        offset_adu=cam.offset_adu,
        bit_depth=cam.bit_depth,
        full_well_e=cam.full_well_e,
        dark_current_e_per_px_per_s=cam.dark_current_e_per_px_per_s,
        hot_pixel_fraction=cam.hot_pixel_fraction,
        hot_pixel_e_per_s=cam.hot_pixel_e_per_s,
        seed_pattern=int(settings.seed) + 7919,
        sensor_shape=(cam.sensor_height_px, cam.sensor_width_px),
    )


class Renderer:
    """PSF rendering and sensor noise of the twin's camera.

    Args:
        settings: validated settings (optics: pixel size, PSF, background; camera: sensor).
    """

    def __init__(self, settings: Settings) -> None:
        opt = settings.device.optics
        self.sensor = sensor_model(settings)
        self.pixel_um = opt.pixel_um
        self.psf_sigma_px = opt.psf_sigma_um / opt.pixel_um
        self.background_photons_per_px_per_s = opt.background_photons_per_px_per_s
        self._expected: np.ndarray | None = None

    def _expected_buffer(self, h: int, w: int) -> np.ndarray:
        """A zeroed float64 (h, w) image for the expected photons, kept between frames (the
        caller re-zeroes the rows it rendered)."""
        buf = self._expected
        if buf is None or buf.shape != (h, w):
            buf = self._expected = np.zeros((h, w))
        return buf

    def frame(self, emitters_xy_px: np.ndarray, photons: np.ndarray,
              roi: tuple[int, int, int, int], exposure_s: float,
              rng: np.random.Generator) -> np.ndarray:
        """The uint16 frame (ADU) of an ROI (x0, y0, width, height) whose emitters (ROI px,
        photons over the exposure) were exposed for exposure_s; draws the noise from rng."""
        x0, y0, w, h = roi
        expected = self._expected_buffer(h, w)
        lo, hi = optics.render_expected_into(emitters_xy_px[None], photons, expected,
                                             self.psf_sigma_px)
        bg = self.background_photons_per_px_per_s * exposure_s
        try:
            return camera.expose(expected, self.sensor, exposure_s, rng,
                                 background_photons_per_px=bg, roi_origin=(x0, y0))
        finally:
            expected[lo:hi] = 0.0  # the buffer is all zeros again
