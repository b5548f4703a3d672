"""The coil's equilibrium reference for ``--equilibrate auto``, measured on the digital twin.

Coils of the sample's preset are placed at the stagnation point in an exact equilibrium
conformation (the twin's own sampler: independent, isotropic Marko–Siggia springs), imaged at
0 V with the run's camera settings and ROI, and measured by the protocol's own tracker — so the
reference includes the optics (PSF, noise, threshold) exactly as the protocol sees a molecule.
See :mod:`ekstretch.analysis.relaxation` for the criterion.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ekstretch.analysis.relaxation import RELAXED_QUANTILE, CoilReference, coil_reference

__all__ = ["twin_coil_reference"]


def twin_coil_reference(settings: Any, n_coils: int = 120, frames_per_coil: int = 3,
                        quantile: float = RELAXED_QUANTILE, seed: int = 0) -> CoilReference:
    """Measure ``n_coils`` fresh equilibrium coils (``frames_per_coil`` frames each, field
    off) with the stretch protocol's tracker; the reference at ``quantile``. Deterministic for
    a seed (its own generator: the run's twin is not touched)."""
    from ekstretch.physics.microscope import SimulatedMicroscope
    from ekstretch.protocols.follow import Follower

    mic = SimulatedMicroscope(settings, seed=seed, inflow=False)
    t = settings.tracking
    n = min(t.roi_px, *mic.sensor_shape)
    c, r = mic.stagnation_px
    x0, y0 = int(c) - n // 2, int(r) - n // 2
    mic.set_roi(x0, y0, n, n)
    f = Follower(mic.sensor_shape, mic.stagnation_px, mic.pixel_um, t.search_px, t.roi_px,
                 t.threshold_adu, t.neighborhood, t.min_density, t.jump_um)
    mic.write_voltages(0.0, 0.0)
    ext, sig = [], []
    for _ in range(n_coils):
        mic.clear_objects()
        mic.add_object(0.0, 0.0)
        f.tracker.reset((0.0, 0.0))
        for _ in range(frames_per_coil):
            fr = mic.next_frame()
            m = f.tracker.update(fr.image, fr.roi[:2]).measurement
            if m.found:
                ext.append(m.extension_x_um)
                sig.append(m.sigma_major_um)
    return coil_reference(np.array(ext), np.array(sig), quantile)
