"""A DNA molecule next to a bright crowd, on the twin's real render path: the identity check
flags the frames where the cluster takes in the crowd and keeps the molecule's own cluster,
so its extension stays the isolated molecule's (issue 16, item 4)."""

from __future__ import annotations

import numpy as np

from ekstretch.config import load_settings
from ekstretch.physics.microscope import SimulatedMicroscope
from ekstretch.tracking.roi import RoiTracker, TrackStatus


def test_twin_dna_next_to_a_crowd_is_flagged_merged_and_keeps_its_extension():
    """A T4 coil held at the stagnation point (15 V, truth feedback) in a 448-px ROI; after
    10 frames four λ coils appear 1.6 µm beside it (spread over ±3 µm along x), which the
    compressional flow keeps in contact. Without the check the cluster doubles and its
    extension grows by ≈ 5 µm; with it every contact frame is ``merged|recovered`` and the
    extension stays within 1 µm of the isolated molecule's."""
    s = load_settings("t4", overrides={"seed": 11, "tracking": {"search_px": 448}})
    mic = SimulatedMicroscope(s, inflow=False)
    mic.add_object(0.0, 0.0)
    sx, sy = mic.stagnation_px
    checked = RoiTracker((sx - 0.5, sy - 0.5), mic.pixel_um, max_jump_um=None)
    plain = RoiTracker((sx - 0.5, sy - 0.5), mic.pixel_um, max_jump_um=None,
                       identity_check=False)
    before, contact = [], []
    for i in range(26):
        fr = mic.next_frame()
        x, y = float(fr.truth.x_um[0]), float(fr.truth.y_um[0])
        mic.write_voltages(15.0 + 2.0 * x, max(15.0 - 2.0 * x, 0.0))
        if i == 10:
            for j in range(4):
                mic.add_object(x - 3.0 + 2.0 * j, y + 1.6, preset="lambda")
        r = checked.update(fr.image, fr.roi[:2])
        q = plain.update(fr.image, fr.roi[:2])
        (before if i < 10 else contact).append((r, q))
    iso_n = np.median([r.measurement.n_pixels for r, _ in before[3:]])
    iso_ext = np.median([r.measurement.extension_x_um for r, _ in before[3:]])
    assert all(r.ok and not r.flags for r, _ in before)
    merged = [(r, q) for r, q in contact if q.measurement.n_pixels > 1.5 * iso_n]
    assert len(merged) >= 12  # the crowd is in the plain cluster in nearly every frame
    for r, q in merged:
        assert r.merged, (r.flags, q.measurement.n_pixels)
        assert r.status in (TrackStatus.OK, TrackStatus.LOST_MERGED)
    recovered = [r for r, _ in merged if r.recovered and r.ok]
    assert len(recovered) >= 0.8 * len(merged)
    assert all(r.measurement.n_pixels < 1.3 * iso_n for r in recovered)
    ext_checked = np.median([r.measurement.extension_x_um for r in recovered])
    ext_plain = np.median([q.measurement.extension_x_um for _, q in merged])
    assert abs(ext_checked - iso_ext) < 1.0, (ext_checked, iso_ext)
    assert ext_plain - iso_ext > 3.0, (ext_plain, iso_ext)  # what the check prevents
