"""Tests of the twin's optics: chain emitters, PSF rendering, motion blur, PSF width, bleaching."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import ndtr

from ekstretch.physics import optics

# --------------------------------------------------------------------------------------------
# render_expected


def _centroid_and_variance(img: np.ndarray) -> tuple[float, float, float, float]:
    """Intensity-weighted mean and variance of x (columns) and y (rows), pixel centres."""
    ny, nx = img.shape
    xc = np.arange(nx) + 0.5
    yc = np.arange(ny) + 0.5
    total = img.sum()
    px = img.sum(axis=0) / total
    py = img.sum(axis=1) / total
    mx = float(px @ xc)
    my = float(py @ yc)
    return mx, my, float(px @ (xc - mx) ** 2), float(py @ (yc - my) ** 2)


def test_total_photons_are_conserved_for_emitters_inside_the_image() -> None:
    rng = np.random.default_rng(1)
    k, m = 4, 300
    xy = rng.uniform(12.0, 88.0, size=(k, m, 2))
    photons = rng.uniform(10.0, 1e4, size=m)
    img = optics.render_expected(xy, photons, (100, 100), psf_sigma_px=2.0)
    assert img.dtype == np.float64 and img.shape == (100, 100)
    assert img.min() >= 0.0
    assert abs(img.sum() - photons.sum()) <= 1e-9 * photons.sum()


def test_emitter_at_the_edge_keeps_only_the_part_inside() -> None:
    sigma = 1.5
    for x in (0.3, -0.7):  # near the left edge, inside and just outside
        img = optics.render_expected(np.array([[[x, 20.0]]]), np.array([1000.0]), (40, 40), sigma)
        expected = 1000.0 * ndtr(x / sigma)  # Gaussian mass at column coordinate >= 0
        # ±4σ truncation (renormalised) changes this by < 1e-4 of the emitter's photons
        assert img.sum() == pytest.approx(expected, abs=0.1)
    far = optics.render_expected(np.array([[[-20.0, 20.0]]]), np.array([1000.0]), (40, 40), sigma)
    assert far.sum() == 0.0


@pytest.mark.parametrize("sigma", [1.0, 2.0])
def test_centroid_of_a_single_emitter_is_its_position(sigma: float) -> None:
    # pixel (i, j) covers [i, i+1) x [j, j+1): a point at (i + 0.5, j + 0.5) is the centre
    for fx in np.linspace(0.0, 0.99, 12):
        for fy in (0.0, 0.27, 0.5, 0.81):
            x, y = 30.0 + fx, 21.0 + fy
            img = optics.render_expected(np.array([[[x, y]]]), np.array([1.0]), (50, 60), sigma)
            mx, my, _, _ = _centroid_and_variance(img)
            assert abs(mx - x) < 1e-3 and abs(my - y) < 1e-3, (x, y, mx, my)


def test_pixel_centre_convention() -> None:
    img = optics.render_expected(np.array([[[7.5, 3.5]]]), np.array([1.0]), (10, 12), 0.6)
    assert np.unravel_index(np.argmax(img), img.shape) == (3, 7)  # (row, column)
    assert img[3, 6] == pytest.approx(img[3, 8], rel=1e-6)
    assert img[2, 7] == pytest.approx(img[4, 7], rel=1e-6)


def test_matches_direct_error_function_integration() -> None:
    """Tabulated profiles agree with the exact erf difference (window-renormalised)."""
    rng = np.random.default_rng(7)
    for sigma in (0.74, 1.64, 2.0):
        w = math.ceil(4 * sigma)
        for _ in range(5):
            x, y = rng.uniform(15, 25, size=2)
            img = optics.render_expected(np.array([[[x, y]]]), np.array([1.0]), (40, 40), sigma)
            ref = np.zeros((40, 40))
            ix, iy = int(math.floor(x)), int(math.floor(y))
            ex = ndtr((np.arange(ix - w, ix + w + 2) - x) / sigma)
            ey = ndtr((np.arange(iy - w, iy + w + 2) - y) / sigma)
            px = np.diff(ex) / (ex[-1] - ex[0])
            py = np.diff(ey) / (ey[-1] - ey[0])
            ref[iy - w : iy + w + 1, ix - w : ix + w + 1] = np.outer(py, px)
            assert np.abs(img - ref).max() < 2e-5


def test_motion_blur_streak_second_moment() -> None:
    sigma, length, k = 1.5, 12.0, 240
    t = (np.arange(k) + 0.5) / k
    x = 30.0 + length * (t - 0.5)
    xy = np.stack([x, np.full(k, 25.3)], axis=1)[:, None, :]  # (K, 1, 2)
    img = optics.render_expected(xy, np.array([5000.0]), (50, 60), sigma)
    mx, my, vx, vy = _centroid_and_variance(img)
    assert img.sum() == pytest.approx(5000.0, rel=1e-12)
    assert mx == pytest.approx(30.0, abs=1e-3)
    # pixelation adds 1/12 px² (Sheppard); K midpoint samples of uniform motion over L give
    # L²(1 − 1/K²)/12 (→ L²/12); truncation at ±4σ removes ~1e-3 of σ²
    assert vx == pytest.approx(sigma**2 + 1 / 12 + length**2 * (1 - 1 / k**2) / 12, rel=3e-3)
    assert vy == pytest.approx(sigma**2 + 1 / 12, rel=3e-3)
    # without motion the x variance is the static one
    still = optics.render_expected(np.array([[[30.0, 25.3]]]), np.array([1.0]), (50, 60), sigma)
    assert _centroid_and_variance(still)[2] == pytest.approx(sigma**2 + 1 / 12, rel=3e-3)


def test_each_sample_carries_its_share_of_photons() -> None:
    xy = np.array([[[10.5, 10.5]], [[30.5, 10.5]]])  # two samples, far apart
    img = optics.render_expected(xy, np.array([100.0]), (20, 40), 1.0)
    assert img[:, :20].sum() == pytest.approx(50.0, rel=1e-12)
    assert img[:, 20:].sum() == pytest.approx(50.0, rel=1e-12)


def test_out_is_overwritten_or_accumulated() -> None:
    xy = np.array([[[5.2, 6.7]]])
    first = optics.render_expected(xy, np.array([10.0]), (12, 12), 1.0)
    buf = np.full((12, 12), 3.0)
    res = optics.render_expected(xy, np.array([10.0]), (12, 12), 1.0, out=buf)
    assert res is buf
    np.testing.assert_array_equal(buf, first)
    optics.render_expected(xy, np.array([10.0]), (12, 12), 1.0, out=buf, accumulate=True)
    np.testing.assert_allclose(buf, 2 * first, rtol=0, atol=1e-12)


def test_render_validation() -> None:
    good = np.zeros((1, 2, 2)) + 5.0
    ph = np.ones(2)
    with pytest.raises(ValueError, match="xy_px_samples"):
        optics.render_expected(np.zeros((2, 2)), ph, (10, 10), 1.0)
    with pytest.raises(ValueError, match="photons"):
        optics.render_expected(good, np.ones(3), (10, 10), 1.0)
    with pytest.raises(ValueError, match="psf_sigma_px"):
        optics.render_expected(good, ph, (10, 10), 0.0)
    bad = good.copy()
    bad[0, 1, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        optics.render_expected(bad, ph, (10, 10), 1.0)
    with pytest.raises(ValueError, match="out"):
        optics.render_expected(good, ph, (10, 10), 1.0, out=np.zeros((10, 10), np.float32))
    with pytest.raises(ValueError, match="shape"):
        optics.render_expected(good, ph, (0, 10), 1.0)


# --------------------------------------------------------------------------------------------
# emitters_from_chains


def _chains() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    sizes = [31, 1, 12, 31, 2]
    beads = np.concatenate([np.cumsum(rng.normal(0, 0.5, (n, 2)), axis=0) for n in sizes])
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    photons = np.array([1e4, 300.0, 2.5e3, 8e3, 50.0])
    return beads, starts, photons


def test_photons_per_chain_are_preserved() -> None:
    beads, starts, photons = _chains()
    xy, ph = optics.emitters_from_chains(beads, starts, photons, spacing_um=0.09)
    assert ph.sum() == pytest.approx(photons.sum(), rel=1e-12)
    # chain by chain (emitters are emitted in chain order)
    offset = 0
    for c in range(len(photons)):
        one = np.array([0, starts[c + 1] - starts[c]], dtype=np.int64)
        cxy, cph = optics.emitters_from_chains(
            beads[starts[c] : starts[c + 1]], one, photons[c : c + 1], 0.09
        )
        assert cph.sum() == pytest.approx(photons[c], rel=1e-12)
        np.testing.assert_array_equal(xy[offset : offset + len(cph)], cxy)
        offset += len(cph)
    assert offset == len(ph)


def test_single_bead_chain_is_one_point() -> None:
    xy, ph = optics.emitters_from_chains(
        np.array([[1.5, -2.0]]), np.array([0, 1]), np.array([42.0]), 0.1
    )
    np.testing.assert_array_equal(xy, [[1.5, -2.0]])
    np.testing.assert_array_equal(ph, [42.0])


def test_straight_uniform_chain_has_uniform_line_density() -> None:
    n = 11
    beads = np.stack([np.linspace(0.0, 10.0, n), np.full(n, 3.0)], axis=1)
    xy, ph = optics.emitters_from_chains(beads, np.array([0, n]), np.array([1000.0]), 0.1)
    assert len(ph) == 100
    np.testing.assert_allclose(np.diff(xy[:, 0]), 0.1, atol=1e-12)
    np.testing.assert_allclose(xy[:, 1], 3.0)
    np.testing.assert_allclose(ph, 10.0, rtol=1e-12)
    assert xy[0, 0] == pytest.approx(0.05) and xy[-1, 0] == pytest.approx(9.95)


def test_compressed_segment_concentrates_photons() -> None:
    beads = np.array([[0.0, 0.0], [1.0, 0.0], [1.2, 0.0], [2.2, 0.0]])
    xy, ph = optics.emitters_from_chains(beads, np.array([0, 4]), np.array([300.0]), 0.05)
    x = xy[:, 0]
    seg = np.digitize(x, [1.0, 1.2])  # 0, 1, 2 for the three springs
    totals = np.bincount(seg, weights=ph)
    np.testing.assert_allclose(totals, 100.0, rtol=1e-12)  # equal share per spring
    density = totals / np.array([1.0, 0.2, 1.0])  # photons per µm of current length
    assert density[1] == pytest.approx(5 * density[0], rel=1e-12)
    # a fully collapsed spring is a single point carrying its share
    beads[2] = beads[1]
    xy, ph = optics.emitters_from_chains(beads, np.array([0, 4]), np.array([300.0]), 0.05)
    at_joint = np.isclose(xy[:, 0], 1.0)
    assert at_joint.sum() == 1 and ph[at_joint][0] == pytest.approx(100.0)


def test_chains_render_to_their_photons() -> None:
    beads, starts, photons = _chains()
    xy, ph = optics.emitters_from_chains(beads, starts, photons, 0.09)
    px = xy / 0.183 + 100.0
    img = optics.render_expected(px[None], ph, (200, 200), 0.74)
    assert img.sum() == pytest.approx(photons.sum(), rel=1e-9)


def test_chain_validation() -> None:
    beads = np.zeros((4, 2))
    with pytest.raises(ValueError, match="chain_start"):
        optics.emitters_from_chains(beads, np.array([0, 3]), np.array([1.0]), 0.1)
    with pytest.raises(ValueError, match="chain_start"):
        optics.emitters_from_chains(beads, np.array([0, 3, 2, 4]), np.ones(3), 0.1)
    with pytest.raises(ValueError, match="photons_per_chain"):
        optics.emitters_from_chains(beads, np.array([0, 4]), np.ones(2), 0.1)
    with pytest.raises(ValueError, match="spacing_um"):
        optics.emitters_from_chains(beads, np.array([0, 4]), np.ones(1), 0.0)
    with pytest.raises(ValueError, match="bead_xy_um"):
        optics.emitters_from_chains(np.zeros((4, 3)), np.array([0, 4]), np.ones(1), 0.1)


# --------------------------------------------------------------------------------------------
# PSF width and bleaching


def test_psf_sigma() -> None:
    assert optics.psf_sigma_um(0.509, 1.4) == pytest.approx(0.21 * 0.509 / 1.4, rel=1e-12)
    assert optics.psf_sigma_um(0.5, 1.0, defocus_rms_um=0.4) == pytest.approx(
        math.hypot(0.105, 0.4), rel=1e-12
    )
    # default: 60X/1.4 oil, YOYO-1, 2 µm slit
    sigma0 = 0.21 * 0.509 / 1.4
    extra = sigma0 * (2.0 / math.sqrt(12)) / (0.509 * 1.515 / 1.4**2)
    assert optics.DEFAULT_PSF_SIGMA_UM == pytest.approx(math.hypot(sigma0, extra), rel=1e-12)
    assert 0.12 < optics.DEFAULT_PSF_SIGMA_UM < 0.15
    assert optics.slit_defocus_rms_um(0.0, 0.509, 1.4) == 0.0
    with pytest.raises(ValueError, match="numerical_aperture"):
        optics.psf_sigma_um(0.5, -1.0)
    with pytest.raises(ValueError, match="defocus_rms_um"):
        optics.psf_sigma_um(0.5, 1.4, defocus_rms_um=-0.1)


def test_photobleach() -> None:
    assert optics.photobleach(1000.0, 0.5, 2.0) == pytest.approx(1000.0 * math.exp(-1.0))
    assert optics.photobleach(7.0, 0.0, 5.0) == 7.0
    b = np.array([1.0, 2.0])
    np.testing.assert_allclose(optics.photobleach(b, 0.1, 1.0), b * math.exp(-0.1))
    # two exposures compose like one of the summed time
    two = optics.photobleach(optics.photobleach(5.0, 0.3, 0.02), 0.3, 0.03)
    assert two == pytest.approx(optics.photobleach(5.0, 0.3, 0.05), rel=1e-12)
    with pytest.raises(ValueError, match="rate_per_s"):
        optics.photobleach(1.0, -0.1, 1.0)
    with pytest.raises(ValueError, match="exposure_s"):
        optics.photobleach(1.0, 0.1, -1.0)
