"""Object search over a large frame: ranking, band exclusion, screens."""

from __future__ import annotations

import numpy as np
import pytest

from ekstretch.tracking.search import best_candidate, find_candidates

from .synthetic import add_hot_pixels, camera, gaussian_spot, stretched_line

PIXEL_UM = 0.2
SHAPE = (300, 400)
STAG = (200.0, 150.0)


def _scene(rng):
    photons = gaussian_spot(SHAPE, 210.0, 152.0, 1.5, 3000.0)  # 2 µm away, in the band
    photons += gaussian_spot(SHAPE, 260.0, 100.0, 1.5, 8000.0)  # ~15.6 µm
    photons += stretched_line(SHAPE, (100.0, 220.0), (150.0, 222.0), 1.3, 500.0)  # ~25 µm
    frame = camera(photons, rng)
    frame, _ = add_hot_pixels(frame, 30, 5000, rng)
    return frame


def test_candidates_ranked_by_distance_with_hot_pixels_rejected():
    rng = np.random.default_rng(41)
    cands = find_candidates(_scene(rng), STAG, PIXEL_UM)
    assert len(cands) == 3
    assert [round(c.x_px) for c in cands] == [210, 260, 125]
    d = [c.distance_um for c in cands]
    assert d == sorted(d)
    assert cands[0].x_um == pytest.approx(2.0, abs=0.05)
    assert cands[0].y_um == pytest.approx(0.4, abs=0.05)
    assert cands[2].n_pixels > 200 and cands[2].bbox[2] > 50
    assert all(c.passed_intensity for c in cands)
    # lowering min_pixels lets the (isolated) hot pixels through
    assert (
        len(find_candidates(_scene(np.random.default_rng(41)), STAG, PIXEL_UM, min_pixels=1)) > 20
    )


def test_band_exclusion_is_optional():
    rng = np.random.default_rng(42)
    frame = _scene(rng)
    banded = find_candidates(frame, STAG, PIXEL_UM, exclude_band_um=3.0)
    assert [round(c.x_px) for c in banded] == [260, 125]
    assert all(abs(c.y_um) >= 3.0 for c in banded)
    assert len(find_candidates(frame, STAG, PIXEL_UM, exclude_band_um=None)) == 3


def test_intensity_screen_is_reported_per_candidate():
    rng = np.random.default_rng(43)
    frame = _scene(rng)
    cands = find_candidates(frame, STAG, PIXEL_UM, min_intensity=5000.0)
    passed = [c.passed_intensity for c in cands]
    assert passed == [False, True, True]
    assert best_candidate(cands) is cands[1]
    assert best_candidate(find_candidates(frame, STAG, PIXEL_UM, min_intensity=1e9)) is None


def test_empty_dark_and_nan_frames():
    assert find_candidates(np.full((64, 64), 100, dtype=np.uint16), (32, 32), 0.2) == []
    frame = np.full((64, 64), 10.0)
    frame[20:26, 20:26] = 100.0
    frame[::3, ::3] = np.nan  # 4 of them inside the object
    cands = find_candidates(frame, (32.0, 32.0), 0.2, threshold=50.0)
    assert len(cands) == 1 and cands[0].n_pixels == 36 - 4


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"pixel_um": 0.0}, "pixel_um"),
        ({"min_pixels": 0}, "min_pixels"),
        ({"exclude_band_um": -1.0}, "exclude_band_um"),
        ({"connectivity": 3}, "connectivity"),
    ],
)
def test_bad_arguments(kwargs, match):
    args = {"pixel_um": 0.2}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        find_candidates(np.zeros((8, 8)), (4.0, 4.0), **args)
