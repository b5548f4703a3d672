"""RoiTracker's identity check: a molecule next to a bright crowd, an identity switch, and a
molecule that stretches (must not be flagged)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ekstretch.tracking.roi import MIN_HISTORY, RoiPolicy, RoiTracker, TrackFlags, TrackStatus

from .synthetic import camera, gaussian_spot, stretched_line

PIXEL_UM = 0.183
SENSOR = (256, 320)
STAG = (160.0, 128.0)
DNA_PX = 35.0
PSF_PX = 1.6


def _crowd_frame(rng, k, brightness=6.0, contact_px=5.0):
    """A stretched DNA (35 px, held at the stagnation point) and a crowd of six bright
    molecules (peak ``brightness`` × the DNA's) drifting in at 1 px/frame from 30 px away
    until they touch it (centres ``contact_px`` from its axis / ends) at frame 30."""
    ph = stretched_line(SENSOR, (STAG[0] - DNA_PX / 2, STAG[1]), (STAG[0] + DNA_PX / 2, STAG[1]),
                        PSF_PX, 60.0)
    total = brightness * ph.max() * 2 * math.pi * PSF_PX**2
    gap = max(30.0 - k, 0.0)
    for dx, dy in ((-12, 0), (-2, 2), (8, -1), (16, 3)):  # along its side
        ph += gaussian_spot(SENSOR, STAG[0] + dx, STAG[1] + contact_px + gap + dy, PSF_PX, total)
    for side in (1, -1):  # at its ends
        ph += gaussian_spot(SENSOR, STAG[0] + side * (DNA_PX / 2 + contact_px + gap),
                            STAG[1] + 1, PSF_PX, total)
    return camera(ph, rng, background_photons=5.0, read_noise_adu=1.5)


def _run_crowd(**kw):
    rng = np.random.default_rng(80)
    policy = RoiPolicy(SENSOR, (128, 96))
    tracker = RoiTracker(STAG, PIXEL_UM, policy=policy, max_jump_um=None, **kw)
    tracker.reset((0.0, 0.0))
    roi = policy.centred_on(*STAG)
    out = []
    for k in range(45):
        r = tracker.update(roi.crop(_crowd_frame(rng, k)), roi.origin)
        out.append(r)
        roi = r.next_roi
    return out


def test_dna_next_to_a_bright_crowd_is_flagged_and_stays_on_the_molecule():
    results = _run_crowd()
    before = [r.measurement for r in results[:20]]
    assert all(r.status is TrackStatus.OK and not r.flags for r in results[:20])
    ext0 = np.median([m.extension_x_um for m in before])
    assert ext0 == pytest.approx(DNA_PX * PIXEL_UM, rel=0.1)
    in_contact = results[30:]
    # every frame in contact is flagged merged, recovered and still usable
    assert all(r.merged and r.recovered and r.status is TrackStatus.OK for r in in_contact)
    assert all(r.intensity_ratio > 1.5 for r in in_contact)
    for r in in_contact:
        m = r.measurement
        # the crowd's glow inside the footprint still pulls the centroid by ≲ 2 px of the
        # 35 px molecule (the unchecked cluster: ≈ 4–5 px, twice the pixels)
        assert abs(m.x_px - STAG[0]) < 2.0 and abs(m.y_px - STAG[1]) < 2.0, m
        assert m.extension_x_um == pytest.approx(ext0, rel=0.15), m
        assert m.n_pixels < 1.5 * np.median([b.n_pixels for b in before])


def test_without_the_identity_check_the_cluster_follows_the_crowd():
    """The scene really merges: the unchecked cluster takes in the crowd."""
    results = _run_crowd(identity_check=False)
    ext0 = np.median([r.measurement.extension_x_um for r in results[:20]])
    n0 = np.median([r.measurement.n_pixels for r in results[:20]])
    merged = [r.measurement for r in results[30:]]
    assert all(not r.flags for r in results)
    assert np.median([m.n_pixels for m in merged]) > 2 * n0
    assert np.median([m.extension_x_um for m in merged]) > 1.15 * ext0
    assert np.median([m.y_px - STAG[1] for m in merged]) > 3.0


def test_without_recovery_a_merge_is_reported_as_lost():
    results = _run_crowd(recover=False)
    assert all(r.status is TrackStatus.LOST_MERGED and r.flags == TrackFlags.MERGED
               for r in results[30:])
    assert not any(r.ok for r in results[30:])


def _bead(rng, *spots):
    ph = np.zeros(SENSOR)
    for x, y in spots:
        ph += gaussian_spot(SENSOR, x, y, PSF_PX, 5000.0)
    return camera(ph, rng)


def test_an_identity_switch_is_flagged_jumped_and_the_last_position_kept():
    rng = np.random.default_rng(81)
    tracker = RoiTracker(STAG, PIXEL_UM, max_jump_um=None)
    for _ in range(MIN_HISTORY + 2):
        r = tracker.update(_bead(rng, STAG, (STAG[0] + 40, STAG[1])), (0, 0))
        assert r.ok and not r.flags
    # the bead bleaches; the other one, 40 px away, is the nearest bright object
    r = tracker.update(_bead(rng, (STAG[0] + 40, STAG[1])), (0, 0))
    assert r.status is TrackStatus.LOST_JUMP and r.jumped and not r.recovered
    assert r.measurement.x_px == pytest.approx(STAG[0] + 40, abs=0.5)
    assert tracker.last_position_um == pytest.approx((0.0, 0.0), abs=0.05)
    # it comes back: tracked again at its own place
    r = tracker.update(_bead(rng, STAG, (STAG[0] + 40, STAG[1])), (0, 0))
    assert r.ok and not r.flags and abs(r.measurement.x_um) < 0.05


def test_two_equal_beads_touching_is_merged():
    rng = np.random.default_rng(82)
    tracker = RoiTracker(STAG, PIXEL_UM, max_jump_um=None)
    for _ in range(6):
        assert tracker.update(_bead(rng, STAG), (0, 0)).ok
    r = tracker.update(_bead(rng, STAG, (STAG[0] + 3.0, STAG[1] + 2.0)), (0, 0))
    assert r.merged and r.intensity_ratio > 1.8 and r.n_pixels_ratio > 1.3


def test_a_molecule_that_stretches_is_not_flagged():
    """Extension 4 → 60 px at constant total dye: size grows, intensity does not."""
    rng = np.random.default_rng(83)
    tracker = RoiTracker(STAG, PIXEL_UM, max_jump_um=None)
    photons = 6000.0
    for k in range(40):
        half = 2.0 + 0.7 * k
        ph = stretched_line(SENSOR, (STAG[0] - half, STAG[1]), (STAG[0] + half, STAG[1]),
                            PSF_PX, photons / (2 * half))
        r = tracker.update(camera(ph, rng), (0, 0))
        assert r.ok and not r.flags, (k, r.intensity_ratio, r.n_pixels_ratio)
    assert r.measurement.extension_x_um > 50 * PIXEL_UM


def test_flags_text_and_defaults():
    assert TrackFlags.NONE.names == ""
    assert (TrackFlags.MERGED | TrackFlags.RECOVERED).names == "merged|recovered"
    t = RoiTracker(STAG, PIXEL_UM)
    assert t.prefilter and t.identity_check and t.history_size == 0
    assert not RoiTracker(STAG, PIXEL_UM, threshold=150.0).prefilter
    with pytest.raises(ValueError, match="history_frames"):
        RoiTracker(STAG, PIXEL_UM, history_frames=1)
    with pytest.raises(ValueError, match="merge_intensity_factor"):
        RoiTracker(STAG, PIXEL_UM, merge_intensity_factor=0.9)
