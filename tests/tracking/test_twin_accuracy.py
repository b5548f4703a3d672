"""Tracker accuracy on the twin's images, against the twin's ground truth."""

from __future__ import annotations

import numpy as np

from ekstretch.config import load_settings
from ekstretch.physics.microscope import SimulatedMicroscope
from ekstretch.tracking.roi import RoiTracker


def test_projected_extension_of_stretching_t4_matches_the_chain():
    """Within 0.5 µm of the true chain extension once stretched; small error throughout."""
    s = load_settings("t4", overrides={"seed": 3, "tracking": {"search_px": 448}})
    mic = SimulatedMicroscope(s, inflow=False)
    mic.add_object(0.0, 0.0)
    sx, sy = mic.stagnation_px
    tracker = RoiTracker((sx - 0.5, sy - 0.5), mic.pixel_um, max_jump_um=None)
    errors = []
    for i in range(180):
        v = 0.0 if i < 10 else 60.0
        fr = mic.next_frame()
        x = float(fr.truth.x_um[0])
        mic.write_voltages(v + 2.0 * x, max(v - 2.0 * x, 0.0))
        if i % 6 == 5:
            m = tracker.update(fr.image, fr.roi[:2]).measurement
            errors.append((float(fr.truth.extension_um[0]),
                           m.extension_x_um - float(fr.truth.extension_um[0])))
    ext, err = np.array(errors).T
    assert ext[-1] > 50.0  # it did stretch
    stretched = ext > 50.0
    assert stretched.sum() >= 3
    assert np.max(np.abs(err[stretched])) < 0.5, err
    # while it unravels (motion blur within the 50 ms exposure) the error stays small too
    assert np.sqrt(np.mean(err**2)) < 0.35, err


def test_bead_centroid_error_below_a_tenth_of_a_pixel():
    s = load_settings("bead190", overrides={"seed": 4, "tracking": {"search_px": 128}})
    mic = SimulatedMicroscope(s, inflow=False)
    mic.add_object(0.0, 0.0)
    sx, sy = mic.stagnation_px
    tracker = RoiTracker((sx - 0.5, sy - 0.5), mic.pixel_um, max_jump_um=None)
    err = []
    for _ in range(60):
        fr = mic.next_frame()
        m = tracker.update(fr.image, fr.roi[:2]).measurement
        err.append([m.x_um - fr.truth.x_um[0], m.y_um - fr.truth.y_um[0]])
        mic.write_voltages(0.0, 0.0)
    err_px = np.asarray(err) / mic.pixel_um
    assert np.sqrt(np.mean(err_px**2)) < 0.1


def test_an_interfering_molecule_3um_away_and_hot_pixels_stay_out():
    """A λ coil 3 µm from a stretched, trapped T4, on a sensor with 25× the hot pixels: the
    cluster grown from the stagnation point holds only the T4."""
    s = load_settings("t4", overrides={
        "seed": 6, "tracking": {"search_px": 448},
        "device": {"camera": {"hot_pixel_fraction": 5e-3}},
    })
    mic = SimulatedMicroscope(s, inflow=False)
    mic.add_object(0.0, 0.0)
    for _ in range(100):  # stretch it at 60 V, held at x = 0 by truth feedback
        fr = mic.next_frame()
        x = float(fr.truth.x_um[0])
        mic.write_voltages(60.0 + 2.0 * x, max(60.0 - 2.0 * x, 0.0))
    assert fr.truth.extension_um[0] > 40.0
    mic.add_object(float(fr.truth.x_um[0]), float(fr.truth.y_um[0]) + 3.0, preset="lambda")
    sx, sy = mic.stagnation_px
    tracker = RoiTracker((sx - 0.5, sy - 0.5), mic.pixel_um, max_jump_um=None)
    fr = mic.next_frame()
    m = tracker.update(fr.image, fr.roi[:2]).measurement
    t4 = np.flatnonzero(fr.truth.preset == "t4")[0]
    lam = np.flatnonzero(fr.truth.preset == "lambda")[0]
    assert abs(fr.truth.y_um[lam] - fr.truth.y_um[t4]) > 2.0  # still about 3 µm away
    # the centroid is the T4's, not pulled towards the λ
    assert abs(m.y_um - fr.truth.y_um[t4]) < 0.2
    assert abs(m.x_um - fr.truth.x_um[t4]) < 0.3
    assert abs(m.extension_x_um - fr.truth.extension_um[t4]) < 0.6
    # intensity is the T4's alone (the λ adds 29 %): within 15 % of the expected total
    expected = (s.object.brightness_photons_per_s * s.timing.exposure_s * s.device.camera.qe
                / s.device.camera.gain_e_per_adu)
    assert 0.85 * expected < m.intensity < 1.15 * expected
