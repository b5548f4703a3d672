"""Density clustering: numba kernel vs the pure-Python transcription, and hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from ekstretch.tracking.cluster import (
    ClusterWorkspace,
    _grow,
    cluster_frame,
    cluster_from_seed,
    cluster_mask,
    workspace_for,
)
from ekstretch.tracking.reference import reference_cluster


def _as_list(pixels: np.ndarray) -> list[tuple[int, int]]:
    return [tuple(p) for p in pixels.tolist()]


def _block(shape, r0, c0, h, w):
    img = np.zeros(shape, dtype=bool)
    img[r0 : r0 + h, c0 : c0 + w] = True
    return img


def test_numba_equals_pure_python_reference_on_random_images():
    rng = np.random.default_rng(20240601)
    for _ in range(400):
        ny, nx = (int(v) for v in rng.integers(1, 36, 2))
        binary = rng.random((ny, nx)) < rng.uniform(0.0, 0.7)
        nb = int(rng.choice([3, 5, 5, 7]))
        md = int(rng.integers(0, nb * nb))
        start = (float(rng.uniform(-4, nx + 4)), float(rng.uniform(-4, ny + 4)))
        if rng.random() < 0.3:  # half-pixel starts produce exact distance ties
            start = (round(start[0] * 2) / 2, round(start[1] * 2) / 2)
        tries = int(rng.integers(1, 12))
        radius = None if rng.random() < 0.5 else float(rng.uniform(0, 15))
        got = cluster_from_seed(binary, start, nb, md, tries, radius)
        want = reference_cluster(binary, start, nb, md, tries, radius)
        assert _as_list(got) == want  # same pixels, same (breadth-first) order


def test_reference_matches_on_clustered_images_with_default_parameters():
    rng = np.random.default_rng(7)
    for _ in range(60):
        binary = rng.random((48, 64)) < 0.05
        for _ in range(3):  # a few blobs
            r, c = rng.integers(0, 48), rng.integers(0, 64)
            binary[max(r - 3, 0) : r + 3, max(c - 5, 0) : c + 5] |= rng.random() < 0.9
        start = (float(rng.uniform(0, 64)), float(rng.uniform(0, 48)))
        assert _as_list(cluster_from_seed(binary, start)) == reference_cluster(binary, start)


def test_isolated_noise_pixels_are_excluded():
    img = _block((40, 40), 15, 15, 8, 8)
    noise = [(2, 3), (30, 35), (14, 30), (25, 10), (5, 20)]
    for r, c in noise:
        img[r, c] = True
    got = cluster_from_seed(img, (18.0, 18.0))
    mask = cluster_mask(img.shape, got)
    assert mask.sum() == 64
    assert np.array_equal(mask, _block((40, 40), 15, 15, 8, 8))


def test_two_clusters_only_the_nearest_is_returned():
    img = _block((40, 60), 10, 5, 6, 6) | _block((40, 60), 10, 40, 6, 6)
    near_left = cluster_mask(img.shape, cluster_from_seed(img, (12.0, 12.0)))
    assert near_left[10:16, 5:11].all() and not near_left[:, 30:].any()
    near_right = cluster_mask(img.shape, cluster_from_seed(img, (35.0, 12.0)))
    assert near_right[10:16, 40:46].all() and not near_right[:, :30].any()


def test_ineligible_start_pixel_then_next_nearest_is_tried():
    img = _block((40, 40), 20, 20, 6, 6)
    img[5, 5] = True  # isolated bright pixel right at the start
    got = cluster_from_seed(img, (5.0, 5.0))
    assert len(got) == 36 and (5, 5) not in _as_list(got)
    # only one try allowed: the isolated pixel fails, no object
    assert len(cluster_from_seed(img, (5.0, 5.0), max_start_tries=1)) == 0
    # the block lies beyond the start radius: no object
    assert len(cluster_from_seed(img, (5.0, 5.0), max_start_radius_px=10.0)) == 0
    assert len(cluster_from_seed(img, (5.0, 5.0), max_start_radius_px=25.0)) == 36


def test_distance_tie_is_broken_by_lower_row():
    # blocks on rows 1-5 and 16-20; from row 10.5, rows 5 and 16 are both 5.5 px away
    img = _block((31, 21), 1, 8, 5, 5) | _block((31, 21), 16, 8, 5, 5)
    got = cluster_mask(img.shape, cluster_from_seed(img, (10.0, 10.5)))
    assert got[1:6].any() and not got[16:].any()


def test_empty_and_all_bright_images():
    empty = np.zeros((64, 64), dtype=bool)
    got = cluster_from_seed(empty, (32.0, 32.0))
    assert got.shape == (0, 2)
    full = np.ones((20, 30), dtype=bool)
    assert len(cluster_from_seed(full, (3.0, 4.0))) == 600


def test_start_outside_the_image_and_non_contiguous_views():
    img = _block((30, 30), 10, 0, 5, 5)
    assert len(cluster_from_seed(img, (-20.0, 12.0))) == 25
    big = np.zeros((60, 60), dtype=bool)
    big[::2, ::2] = img  # strided view below
    view = big[::2, ::2]
    assert not view.flags.c_contiguous
    assert len(cluster_from_seed(view, (2.0, 12.0))) == 25


def test_cluster_frame_thresholds_lazily_and_ignores_nan_inf():
    frame = np.full((30, 30), 10.0)
    frame[10:16, 10:16] = 100.0
    frame[12, 12] = np.nan
    frame[13, 13] = np.inf
    got = _as_list(cluster_frame(frame, 50.0, (12.0, 12.0)))
    assert len(got) == 34 and (12, 12) not in got and (13, 13) not in got
    assert len(cluster_frame(np.full((10, 10), np.inf), 0.0, (5.0, 5.0))) == 0
    assert len(cluster_frame(np.full((10, 10), np.nan), 0.0, (5.0, 5.0))) == 0


def test_matches_dbscan_core_points():
    sklearn = pytest.importorskip("sklearn.cluster")
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(30):
        binary = rng.random((40, 40)) < 0.25
        coords = np.argwhere(binary)
        db = sklearn.DBSCAN(eps=2.0, min_samples=7, metric="chebyshev").fit(coords)
        core = np.zeros(len(coords), dtype=bool)
        core[db.core_sample_indices_] = True
        start = (20.0, 20.0)
        d2 = (coords[:, 1] - start[0]) ** 2 + (coords[:, 0] - start[1]) ** 2
        order = np.lexsort((coords[:, 1], coords[:, 0], d2))
        if not core[order[0]]:
            continue
        want = {tuple(p) for p in coords[(db.labels_ == db.labels_[order[0]]) & core].tolist()}
        assert set(_as_list(cluster_from_seed(binary, start, 5, 6, max_start_tries=1))) == want
        checked += 1
    assert checked >= 5


def test_cost_scales_with_cluster_not_image():
    img = np.zeros((512, 512), dtype=np.uint8)
    img[250:258, 220:290] = 1
    ws = ClusterWorkspace(img.shape)
    n_out, n_tested, tries = _grow(
        img, 0.5, 254.0, 256.0, 2, 6, 64, np.inf, ws.stamp, ws.next_gen(), ws.ibuf, ws.fbuf
    )
    assert n_out == 8 * 70 and n_tested == n_out and tries == 1


def test_generation_wraparound_keeps_results_correct():
    img = _block((20, 20), 5, 5, 5, 5)
    ws = workspace_for(img.shape)
    ws.gen = ClusterWorkspace._GEN_LIMIT - 2
    for _ in range(4):
        assert len(cluster_from_seed(img, (7.0, 7.0))) == 25


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"binary": np.zeros((5, 5), dtype=np.uint8)}, TypeError, "bool"),
        ({"binary": [[True]]}, TypeError, "bool"),
        ({"binary": np.zeros((2, 5, 5), dtype=bool)}, ValueError, "2-D"),
        ({"binary": np.zeros((0, 5), dtype=bool)}, ValueError, "empty"),
        ({"start_xy_px": (np.nan, 1.0)}, ValueError, "finite"),
        ({"start_xy_px": (1.0,)}, ValueError, "pair"),
        ({"neighborhood": 4}, ValueError, "odd"),
        ({"neighborhood": 1}, ValueError, "odd"),
        ({"min_density": 25}, ValueError, "min_density"),
        ({"min_density": -1}, ValueError, "min_density"),
        ({"max_start_tries": 0}, ValueError, "max_start_tries"),
        ({"max_start_radius_px": -1.0}, ValueError, "max_start_radius_px"),
    ],
)
def test_bad_input_raises_clear_errors(kwargs, exc, match):
    args = {"binary": np.zeros((8, 8), dtype=bool), "start_xy_px": (4.0, 4.0)}
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        cluster_from_seed(**args)
