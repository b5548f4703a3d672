"""Local background, the smoothed detection image and detection vs SNR on twin frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ekstretch.tracking.cluster import workspace_for
from ekstretch.tracking.measure import track_frame, track_frame_local
from ekstretch.tracking.reference import reference_detection_image
from ekstretch.tracking.roi import RoiTracker, TrackStatus
from ekstretch.tracking.threshold import (
    DEFAULT_DETECT_K_SIGMA,
    auto_threshold,
    local_stats,
    smooth_frame,
)

from .synthetic import TwinBeadCamera, camera, gaussian_spot, stretched_line

PIXEL_UM = 0.183


def test_detection_image_equals_the_pure_python_transcription():
    rng = np.random.default_rng(70)
    for shape, dtype in (((17, 23), np.uint16), ((1, 9), np.float64), ((8, 1), np.int32),
                         ((30, 31), np.float32)):
        frame = (rng.normal(100, 20, shape)).astype(dtype)
        if dtype in (np.float64, np.float32):
            frame.flat[rng.integers(0, frame.size, 2)] = np.nan
        ref = np.array(reference_detection_image(frame), dtype=np.float64)
        got = smooth_frame(frame).astype(np.float64)
        np.testing.assert_array_equal(got, ref)
    # the masked image the tracker clusters: NaN where the raw pixel is not above b
    frame = rng.poisson(20, (40, 50)).astype(np.uint16)
    ref = np.array(reference_detection_image(frame, 20.0))
    assert np.isnan(ref[frame <= 20]).all() and np.isfinite(ref[frame > 20]).all()


def test_smoothing_preserves_a_constant_and_the_total_of_a_spot():
    flat = np.full((20, 30), 1234, dtype=np.uint16)
    assert (smooth_frame(flat) == 1234.0).all()
    spot = gaussian_spot((41, 41), 20.2, 19.7, 1.5, 1e4)
    # a binomial kernel sums to 1: the total is kept away from the edges
    assert smooth_frame(spot).sum(dtype=np.float64) == pytest.approx(spot.sum(), rel=1e-6)


def test_local_background_plane_from_the_annulus_not_the_whole_frame():
    """A molecule on a steep background ramp (its surroundings far brighter than most of the
    frame, as next to a crowd): the annulus's plane is the background under it, and the
    noise from neighbour differences is the pixel noise, not the ramp's spread."""
    rng = np.random.default_rng(71)
    shape = (128, 128)
    rows, cols = np.indices(shape, dtype=np.float64)
    ramp = 5.0 * cols + 2.0 * rows  # photons/px: 0 … 889 across the frame
    dna = stretched_line(shape, (50.0, 64.0), (78.0, 64.0), 1.6, 600.0)  # peak SNR ≈ 7
    frame = camera(ramp + dna, rng, background_photons=20.0)
    box = (49, 61, 31, 7)
    loc = local_stats(frame, box)
    assert loc.region == "annulus" and loc.n_samples >= 200
    truth_bg = 120.0 + 5.0 * 64.0 + 2.0 * 64.0  # offset + 20 photons + the ramp at the DNA
    assert loc.plane_at(64.0, 64.0) == pytest.approx(truth_bg, rel=0.01)
    assert loc.slope_x == pytest.approx(5.0, rel=0.05)
    assert loc.slope_y == pytest.approx(2.0, abs=0.4)  # ± 3 sigma of the fit (29 rows)
    # Poisson + 2 ADU read noise at the annulus's level (≈ 470 photons: σ ≈ 21.8 ADU)
    assert loc.noise_sigma == pytest.approx(math.sqrt(truth_bg - 100.0 + 4.0), rel=0.12)
    whole = local_stats(frame, None)
    assert whole.region == "border"
    # the molecule's own intensity (over the cluster's pixels) and length with the plane ...
    m = track_frame_local(frame, (64.0, 64.0), PIXEL_UM, box=box)
    flat = workspace_for(shape).out[: m.n_pixels]
    truth = dna.ravel()[flat].sum()
    assert m.found and m.intensity == pytest.approx(truth, rel=0.1)
    assert m.extension_x_um == pytest.approx(28 * PIXEL_UM, abs=0.4)
    assert m.background == pytest.approx(truth_bg, rel=0.01)
    # ... while the whole-frame median + 5·MAD threshold sits on the ramp's spread
    old = track_frame(frame, (64.0, 64.0), PIXEL_UM, auto_threshold(frame))
    assert not old.found or abs(old.intensity - truth) > 0.5 * truth


def test_annulus_at_the_frame_edge_falls_back_to_the_whole_frame():
    frame = np.random.default_rng(72).normal(100, 2, (20, 20))
    assert local_stats(frame, (0, 0, 20, 20)).region == "frame"
    assert local_stats(frame, (0, 0, 20, 20), gap_px=0).n_samples > 0


def test_a_single_hot_pixel_is_not_an_object_with_the_prefilter():
    rng = np.random.default_rng(73)
    frame = camera(np.zeros((64, 64)), rng)
    frame[30, 33] = 5000
    m = track_frame_local(frame, (32.0, 32.0), PIXEL_UM)
    assert not m.found
    # ...while a faint spot of the same total is found
    spot = camera(gaussian_spot((64, 64), 33.0, 30.0, 1.6, 1500.0), rng)
    assert track_frame_local(spot, (32.0, 32.0), PIXEL_UM).found


def _detection_rates(cam, snr, rng, n_seq=8, seq_len=40):
    """(found, off, blank false) fractions of the default RoiTracker on twin bead sequences
    (the bead wanders 0.7 px rms per frame about the ROI centre; every 10th frame empty)."""
    c = ((cam.shape[1] - 1) / 2.0, (cam.shape[0] - 1) / 2.0)
    found = off = blank = n_obj = n_blank = 0
    for _ in range(n_seq):
        t = RoiTracker(c, cam.pixel_um)
        x, y = c
        t.reset((0.0, 0.0))
        for i in range(seq_len):
            x += -0.1 * (x - c[0]) + rng.normal(0, 0.7)
            y += -0.1 * (y - c[1]) + rng.normal(0, 0.7)
            empty = i % 10 == 5
            r = t.update(cam.frame(rng, None if empty else x, y, snr), (0, 0))
            ok = r.status is TrackStatus.OK
            if empty:
                n_blank += 1
                blank += ok
                continue
            n_obj += 1
            if ok:
                d = math.hypot(r.measurement.x_px - x, r.measurement.y_px - y)
                found += d < 2.0
                off += d >= 2.0
    return found / n_obj, off / n_obj, blank / n_blank


@pytest.mark.parametrize("background", [None, 40.0])
def test_default_tracker_finds_twin_beads_at_snr_4_with_few_false_detections(background):
    """Done-when of issue 16 (short version; benchmarks/bench_tracker_snr.py runs 3–20):
    ≥ 99 % of frames found at SNR 4 and 20, ≤ 1 % false detections."""
    cam = TwinBeadCamera(background_photons=background, shape=(96, 96))
    rng = np.random.default_rng(74 if background is None else 75)
    assert DEFAULT_DETECT_K_SIGMA == 3.5
    for snr in (4.0, 20.0):
        found, off, blank = _detection_rates(cam, snr, rng)
        assert found >= 0.99, (snr, found)
        assert off <= 0.01 and blank <= 0.01, (snr, off, blank)
    # blank frames with a fresh tracker (ROI-border background): nothing is reported
    c = (47.5, 47.5)
    fresh = sum(RoiTracker(c, cam.pixel_um).update(cam.frame(rng), (0, 0)).ok
                for _ in range(100))
    assert fresh <= 1
