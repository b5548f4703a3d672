"""ROI geometry and ROI tracking with loss detection."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ekstretch.tracking.roi import Roi, RoiPolicy, RoiTracker, TrackStatus

from .synthetic import camera, gaussian_spot, stretched_line

PIXEL_UM = 0.2
SENSOR = (256, 320)  # rows, cols
STAG = (160.0, 128.0)  # x_px, y_px on the sensor


def _sensor_frame(rng, x_px, y_px, shape=SENSOR):
    return camera(gaussian_spot(shape, x_px, y_px, 1.4, 6000.0), rng)


def test_roi_crop_and_bounds():
    frame = np.arange(20 * 30).reshape(20, 30)
    roi = Roi(5, 3, 10, 4)
    assert roi.crop(frame).shape == (4, 10) and roi.crop(frame)[0, 0] == frame[3, 5]
    assert roi.center_px == (9.5, 4.5) and roi.as_tuple() == (5, 3, 10, 4)
    with pytest.raises(ValueError, match="outside"):
        Roi(25, 0, 10, 4).crop(frame)
    with pytest.raises(ValueError, match="outside"):
        Roi(-1, 0, 10, 4).check_inside(frame.shape)
    with pytest.raises(ValueError, match="positive"):
        Roi(0, 0, 0, 4)
    with pytest.raises(TypeError, match="integer"):
        Roi(0.5, 0, 4, 4)


def test_policy_centres_clips_and_recentres_only_when_far_off_centre():
    policy = RoiPolicy(SENSOR, (64, 48), recenter_fraction=0.25)
    roi = policy.centred_on(160.0, 128.0)
    assert roi.as_tuple() == (128, 104, 64, 48)
    assert policy.centred_on(2.0, 3.0).origin == (0, 0)
    assert policy.centred_on(319.0, 255.0).origin == (320 - 64, 256 - 48)
    cx, cy = roi.center_px
    assert policy.update(roi, cx + 0.2 * 32, cy) is roi  # within 25 % of the half width
    moved = policy.update(roi, cx + 0.3 * 32, cy)
    assert moved != roi and moved.center_px[0] == pytest.approx(cx + 0.3 * 32, abs=0.5)
    assert policy.update(roi, math.nan, math.nan) is roi
    with pytest.raises(ValueError, match="fit the sensor"):
        RoiPolicy(SENSOR, (400, 48))
    with pytest.raises(ValueError, match="recenter_fraction"):
        RoiPolicy(SENSOR, (64, 48), recenter_fraction=2.0)


def test_positions_are_in_the_sensor_frame_whatever_the_roi():
    rng = np.random.default_rng(31)
    full = _sensor_frame(rng, 171.3, 120.6)
    results = []
    for origin in ((130, 90), (150, 100), (140, 96)):
        tracker = RoiTracker(STAG, PIXEL_UM, threshold=None)
        roi = Roi(origin[0], origin[1], 64, 48)
        results.append(tracker.update(roi.crop(full), origin))
    for r in results:
        assert r.status is TrackStatus.OK and r.ok
        assert r.measurement.x_um == pytest.approx((171.3 - 160.0) * PIXEL_UM, abs=0.03)
        assert r.measurement.y_um == pytest.approx((120.6 - 128.0) * PIXEL_UM, abs=0.03)
        assert r.measurement.x_px == pytest.approx(171.3, abs=0.15)
    # the background comes from each ROI's border (local), so the ROIs agree to its noise
    assert results[0].measurement.x_um == pytest.approx(results[1].measurement.x_um, abs=2e-3)


def test_following_an_object_with_a_policy():
    rng = np.random.default_rng(32)
    policy = RoiPolicy(SENSOR, (48, 48), recenter_fraction=0.25)
    tracker = RoiTracker(STAG, PIXEL_UM, threshold=160.0, max_jump_um=1.0, policy=policy)
    roi = policy.centred_on(*STAG)
    for k in range(40):  # drifts 0.5 px/frame along x: the ROI must follow
        x = STAG[0] + 0.5 * k
        result = tracker.update(roi.crop(_sensor_frame(rng, x, STAG[1])), roi.origin)
        assert result.status is TrackStatus.OK, k
        assert result.measurement.x_um == pytest.approx(0.5 * k * PIXEL_UM, abs=0.05)
        roi = result.next_roi
    assert roi.center_px[0] > STAG[0] + 10
    assert tracker.last_position_um[0] == pytest.approx(0.5 * 39 * PIXEL_UM, abs=0.05)


def test_loss_detection():
    rng = np.random.default_rng(33)
    tracker = RoiTracker(STAG, PIXEL_UM, threshold=160.0, max_jump_um=1.5)
    roi = Roi(128, 104, 64, 48)
    ok = tracker.update(roi.crop(_sensor_frame(rng, *STAG)), roi.origin)
    assert ok.status is TrackStatus.OK and math.isnan(ok.jump_um)
    # no object
    empty = tracker.update(roi.crop(camera(np.zeros(SENSOR), rng)), roi.origin)
    assert empty.status is TrackStatus.LOST_EMPTY and not empty.measurement.found
    # cut by the ROI border
    edge = tracker.update(roi.crop(_sensor_frame(rng, 129.0, 128.0)), roi.origin)
    assert edge.status is TrackStatus.LOST_EDGE and edge.measurement.touches_edge
    # a jump of 3 µm from the last good position (losses do not move it)
    jump = tracker.update(roi.crop(_sensor_frame(rng, STAG[0] + 15.0, STAG[1])), roi.origin)
    assert jump.status is TrackStatus.LOST_JUMP and jump.jump_um == pytest.approx(3.0, abs=0.05)
    assert tracker.last_position_um == pytest.approx((0.0, 0.0), abs=0.05)
    back = tracker.update(roi.crop(_sensor_frame(rng, STAG[0] + 1.0, STAG[1])), roi.origin)
    assert back.ok and back.jump_um == pytest.approx(0.2, abs=0.05)
    tracker.reset()
    assert tracker.last_position_um is None
    tracker.reset((1.0, -1.0))
    assert tracker.last_position_um == pytest.approx((1.0, -1.0))


def test_a_stretched_dna_in_an_roi():
    rng = np.random.default_rng(34)
    photons = stretched_line(SENSOR, (130.0, 128.0), (190.0, 129.0), 1.3, 300.0)
    full = camera(photons, rng)
    policy = RoiPolicy(SENSOR, (128, 64))
    roi = policy.centred_on(*STAG)
    r = RoiTracker(STAG, PIXEL_UM, policy=policy).update(roi.crop(full), roi.origin)
    assert r.ok and r.measurement.extension_x_um == pytest.approx(60 * PIXEL_UM, abs=0.5)


def test_bad_input():
    tracker = RoiTracker(STAG, PIXEL_UM, policy=RoiPolicy(SENSOR, (64, 48)))
    with pytest.raises(ValueError, match="outside"):
        tracker.update(np.zeros((48, 64), dtype=np.uint16), (300, 0))
    with pytest.raises(ValueError, match="roi_origin"):
        tracker.update(np.zeros((48, 64), dtype=np.uint16), 5)
    with pytest.raises(ValueError, match="2-D"):
        tracker.update(np.zeros((2, 48, 64), dtype=np.uint16), (0, 0))
    with pytest.raises(ValueError, match="pixel_um"):
        RoiTracker(STAG, -1.0)
    with pytest.raises(ValueError, match="max_jump_um"):
        RoiTracker(STAG, 1.0, max_jump_um=0.0)
    with pytest.raises(ValueError, match="odd"):
        RoiTracker(STAG, 1.0, neighborhood=4)
