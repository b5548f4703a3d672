"""Measurements and one-call tracking on synthetic images with known truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ekstretch.tracking.cluster import cluster_frame
from ekstretch.tracking.measure import Measurement, measure_cluster, track_frame
from ekstretch.tracking.reference import reference_track_frame
from ekstretch.tracking.threshold import auto_threshold, estimate_background

from .synthetic import add_hot_pixels, camera, gaussian_spot, stretched_line

PIXEL_UM = 0.183


def test_centroid_accuracy_on_gaussian_spots_with_poisson_noise():
    rng = np.random.default_rng(11)
    errors = []
    for _ in range(60):
        x, y = rng.uniform(28, 36, 2)
        photons = gaussian_spot((64, 64), x, y, 1.3, 4000.0)
        frame = camera(photons, rng, background_photons=20.0)
        peak_snr = photons.max() / math.sqrt(photons.max() + 20.0 + 4.0)
        assert peak_snr >= 10
        m = track_frame(frame, (32.0, 32.0), PIXEL_UM, auto_threshold(frame))
        assert m.found
        errors.append((m.x_px - x, m.y_px - y))
        assert m.x_um == pytest.approx((m.x_px - 32.0) * PIXEL_UM)
    rms = math.sqrt(np.mean(np.square(errors)))
    assert rms < 0.1


def test_projected_extension_of_a_stretched_line():
    rng = np.random.default_rng(12)
    for length_px, angle in ((60.0, 0.0), (40.0, 0.0), (50.0, 0.3)):
        cx, cy = 64.0, 64.0
        dx, dy = 0.5 * length_px * math.cos(angle), 0.5 * length_px * math.sin(angle)
        photons = stretched_line((128, 128), (cx - dx, cy - dy), (cx + dx, cy + dy), 1.2, 300.0)
        frame = camera(photons, rng)
        m = track_frame(frame, (64.0, 64.0), PIXEL_UM, auto_threshold(frame))
        assert m.found and not m.touches_edge
        true_x_um = 2 * dx * PIXEL_UM
        assert abs(m.extension_x_um - true_x_um) < 0.5
        assert abs(m.extension_y_um - (2 * dy * PIXEL_UM + m.length_minor_um)) < 0.5
        assert abs(m.length_major_um - length_px * PIXEL_UM) < 0.6
        assert m.angle_rad == pytest.approx(angle, abs=0.02)
        assert abs(m.x_um) < 0.05 and abs(m.y_um) < 0.05  # centred on the stagnation point


def test_interfering_molecule_3um_away_and_hot_pixels_stay_out():
    rng = np.random.default_rng(13)
    gap_px = 3.0 / PIXEL_UM
    line = stretched_line((128, 128), (34.0, 64.0), (94.0, 64.0), 1.2, 500.0)
    other_y = stretched_line((128, 128), (30.0, 64 + gap_px), (90.0, 64 + gap_px), 1.2, 500.0)
    other_x = stretched_line((128, 128), (94 + gap_px, 60.0), (124.0, 60.0), 1.2, 500.0)
    alone = camera(line, rng)
    m_alone = track_frame(alone, (64.0, 64.0), PIXEL_UM, auto_threshold(alone))
    frame = camera(line + other_y + other_x, rng)
    frame, hot = add_hot_pixels(frame, 80, 60000, rng)
    # hot pixels on a molecule would (rightly) be part of it; keep those off the molecules
    off = (np.abs(hot[:, 0] - 64) > 4) & (np.abs(hot[:, 0] - 64 - gap_px) > 4)
    off &= np.abs(hot[:, 0] - 60) > 4
    frame[hot[~off, 0], hot[~off, 1]] = camera(line + other_y + other_x, rng)[
        hot[~off, 0], hot[~off, 1]
    ]
    hot = hot[off]
    thr = auto_threshold(frame)
    pixels = cluster_frame(frame, thr, (64.0, 64.0))
    rows, cols = pixels[:, 0], pixels[:, 1]
    assert rows.max() < 64 + gap_px / 2 and cols.max() < 94 + gap_px / 2
    in_cluster = {tuple(p) for p in pixels.tolist()}
    assert len(hot) > 40 and not any(tuple(h) in in_cluster for h in hot.tolist())
    m = track_frame(frame, (64.0, 64.0), PIXEL_UM, thr)
    assert abs(m.x_um - m_alone.x_um) < 0.05 and abs(m.y_um - m_alone.y_um) < 0.05
    assert abs(m.extension_x_um - m_alone.extension_x_um) < 0.5


def test_roi_size_does_not_change_the_measurement():
    rng = np.random.default_rng(14)
    photons = stretched_line((512, 512), (220.0, 250.0), (290.0, 253.0), 1.5, 600.0)
    big = camera(photons, rng)
    small = big[192:320, 192:320]
    thr = 150.0
    m_big = track_frame(big, (256.0, 256.0), PIXEL_UM, thr, background=120.0)
    m_small = track_frame(small, (64.0, 64.0), PIXEL_UM, thr, background=120.0)
    assert m_big.n_pixels == m_small.n_pixels > 300
    assert m_big.x_um == pytest.approx(m_small.x_um, abs=1e-9)
    assert m_big.y_um == pytest.approx(m_small.y_um, abs=1e-9)
    assert m_big.extension_x_um == m_small.extension_x_um


def test_track_frame_agrees_with_pure_python_reference():
    rng = np.random.default_rng(15)
    photons = stretched_line((96, 96), (20.0, 47.0), (75.0, 50.0), 1.4, 500.0)
    photons += gaussian_spot((96, 96), 30.0, 20.0, 1.3, 3000.0)
    frame = camera(photons, rng)
    thr = auto_threshold(frame)
    bg = estimate_background(frame, thr)
    m = track_frame(frame, (47.5, 47.5), PIXEL_UM, thr, background=bg)
    ref = reference_track_frame(frame, (47.5, 47.5), PIXEL_UM, thr, bg)
    assert m.n_pixels == ref["n_pixels"]
    for key in ("x_um", "y_um", "extension_x_um", "extension_y_um", "intensity"):
        assert getattr(m, key) == pytest.approx(ref[key], rel=1e-12, abs=1e-9)


def test_measure_cluster_matches_track_frame_and_bbox():
    frame = np.full((40, 50), 10.0)
    frame[10:14, 20:31] = 110.0
    frame[12, 25] = 210.0
    m = track_frame(frame, (25.0, 12.0), 0.2, 50.0, background=10.0)
    pixels = cluster_frame(frame, 50.0, (25.0, 12.0))
    m2 = measure_cluster(frame, pixels, (25.0, 12.0), 0.2, 10.0, 50.0)
    assert m == m2
    assert m.bbox == (20, 10, 11, 4)
    assert m.n_pixels == 44 and m.intensity == pytest.approx(44 * 100.0 + 100.0)
    assert m.extension_x_um == pytest.approx(11 * 0.2) and m.extension_y_um == pytest.approx(0.8)
    assert m.x_px == pytest.approx((44 * 100 * 25.0 + 100 * 25.0) / 4500.0)
    assert m.angle_rad == pytest.approx(0.0, abs=1e-12)
    assert m.length_major_um == pytest.approx(11 * 0.2)
    assert m.background == 10.0 and m.threshold == 50.0 and not m.touches_edge


def test_all_dark_saturated_and_edge_frames():
    dark = np.full((64, 64), 100, dtype=np.uint16)
    m = track_frame(dark, (32.0, 32.0), PIXEL_UM, auto_threshold(dark))
    assert m == Measurement.empty(m.background, m.threshold) and not m.found
    assert math.isnan(m.x_um) and m.n_pixels == 0
    zeros = np.zeros((64, 64), dtype=np.uint8)
    assert not track_frame(zeros, (32.0, 32.0), PIXEL_UM, 0.0).found
    saturated = np.full((64, 64), 65535, dtype=np.uint16)
    assert not track_frame(saturated, (32.0, 32.0), PIXEL_UM, auto_threshold(saturated)).found
    m = track_frame(saturated, (32.0, 32.0), PIXEL_UM, 1000.0)
    assert m.found and m.n_pixels == 64 * 64 and m.touches_edge
    assert m.x_um == pytest.approx(-0.5 * PIXEL_UM)  # centre of pixels 0..63 is 31.5


def test_nan_and_inf_pixels_are_never_bright():
    rng = np.random.default_rng(16)
    frame = camera(gaussian_spot((64, 64), 32.0, 32.0, 1.5, 6000.0), rng).astype(np.float32)
    clean = track_frame(frame, (32.0, 32.0), PIXEL_UM, 160.0, background=120.0)
    dirty = frame.copy()
    dirty[::7, ::5] = np.nan
    dirty[3, 3] = np.inf
    dirty[60, 2] = -np.inf
    m = track_frame(dirty, (32.0, 32.0), PIXEL_UM, 160.0)
    assert m.found and math.isfinite(m.x_um) and math.isfinite(m.background)
    assert abs(m.x_px - clean.x_px) < 0.2 and abs(m.y_px - clean.y_px) < 0.2
    assert not track_frame(np.full((16, 16), np.nan), (8.0, 8.0), PIXEL_UM, 0.0).found


def test_integer_dtypes_and_byte_order():
    frame = np.zeros((32, 32), dtype=np.int32)
    frame[10:15, 10:20] = 50
    want = track_frame(frame, (15.0, 12.0), 0.1, 10.0, background=0.0)
    for dtype in (np.uint8, np.int16, np.uint16, ">u2", np.float64):
        m = track_frame(frame.astype(dtype), (15.0, 12.0), 0.1, 10.0, background=0.0)
        assert m == want


@pytest.mark.parametrize(
    ("frame", "kwargs", "exc", "match"),
    [
        ([[1, 2], [3, 4]], {}, TypeError, "numpy.ndarray"),
        (np.zeros((8, 8), dtype=bool), {}, TypeError, "integer or floating"),
        (np.zeros((8, 8), dtype=complex), {}, TypeError, "integer or floating"),
        (np.zeros((2, 8, 8)), {}, ValueError, "2-D"),
        (np.zeros((0, 8)), {}, ValueError, "empty"),
        (np.zeros((8, 8)), {"pixel_um": 0.0}, ValueError, "pixel_um"),
        (np.zeros((8, 8)), {"pixel_um": math.nan}, ValueError, "pixel_um"),
        (np.zeros((8, 8)), {"threshold": math.nan}, ValueError, "threshold"),
        (np.zeros((8, 8)), {"stagnation_px": (math.inf, 1.0)}, ValueError, "stagnation_px"),
        (np.zeros((8, 8)), {"start_px": (1.0, math.nan)}, ValueError, "start_px"),
        (np.zeros((8, 8)), {"background": math.nan}, ValueError, "background"),
        (np.zeros((8, 8)), {"neighborhood": 6}, ValueError, "odd"),
    ],
)
def test_track_frame_bad_input(frame, kwargs, exc, match):
    args = {"stagnation_px": (4.0, 4.0), "pixel_um": PIXEL_UM, "threshold": 1.0}
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        track_frame(frame, **args)


def test_measure_cluster_bad_pixels():
    with pytest.raises(ValueError, match="outside"):
        measure_cluster(np.zeros((4, 4)), np.array([[0, 4]]), (0.0, 0.0), 1.0, 0.0)
    with pytest.raises(ValueError, match=r"\(n, 2\)"):
        measure_cluster(np.zeros((4, 4)), np.array([0, 1]), (0.0, 0.0), 1.0, 0.0)
