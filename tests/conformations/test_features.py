"""Profiles and shape features on synthetic frames of known geometry."""

import numpy as np

from ekstretch.conformations.features import (
    N_BINS,
    feature_names,
    frame_profile,
)


def strand_image(rng, x0_px, x1_px, row, amp=60.0, blob_px=None, h=96, w=300, bg=110.0):
    """A horizontal strand (Gaussian σ 1.6 px across), optional blobs, Poisson noise."""
    yy, xx = np.mgrid[0:h, 0:w]
    inside = ((xx >= x0_px) & (xx < x1_px)).astype(float)
    img = amp * inside * np.exp(-0.5 * ((yy - row) / 1.6) ** 2)
    for bx in blob_px or []:
        img += 8 * amp * np.exp(-0.5 * (((yy - row) / 2.0) ** 2 + ((xx - bx) / 2.0) ** 2))
    return rng.poisson(img + bg).astype(np.uint16)


def test_profile_of_a_strand_has_its_length_and_total():
    rng = np.random.default_rng(3)
    img = strand_image(rng, 50, 250, 48)
    prof, c0 = frame_profile(img, (150.0, 48.0))
    cols = c0 + np.flatnonzero(prof > 0.5 * np.median(prof[prof > 0]))
    assert abs(cols[0] - 50) <= 2 and abs(cols[-1] - 249) <= 2
    expected = 60.0 * 1.6 * np.sqrt(2 * np.pi) * 200
    assert abs(prof.sum() / expected - 1) < 0.05


def test_other_molecule_in_the_band_is_left_out():
    rng = np.random.default_rng(4)
    a = strand_image(rng, 20, 120, 48, bg=0.0).astype(float)
    b = strand_image(rng, 180, 280, 60, bg=0.0).astype(float)  # separate, 12 rows lower
    img = rng.poisson(110.0, a.shape) + a + b
    prof, c0 = frame_profile(img, (70.0, 48.0))
    assert c0 + prof.size < 150  # only the first strand


def test_feature_vector_is_mirror_symmetric():
    from ekstretch.conformations.features import _shape_vector

    rng = np.random.default_rng(5)
    img = strand_image(rng, 50, 250, 48, blob_px=[55])
    prof, _ = frame_profile(img, (150.0, 48.0))
    f1 = _shape_vector(prof, 0.18, 73.2, prof.sum())
    f2 = _shape_vector(prof[::-1], 0.18, 73.2, prof.sum())
    np.testing.assert_allclose(f1, f2, atol=1e-9)
    # the blob is on the left after canonical orientation: first bin well above the mean
    assert f1[0] > 2.0 and f1[N_BINS - 1] < 1.5
    names = feature_names()
    assert len(set(names)) == len(names)
    assert f1[names.index("rule_is_half-dumbbell")] == 1.0


def test_no_molecule_gives_an_empty_profile():
    rng = np.random.default_rng(6)
    prof, _ = frame_profile(rng.poisson(110.0, (64, 200)), (100.0, 32.0))
    assert prof.size == 0


def test_asymmetry_features_tell_one_coiled_end_from_two():
    """On imaged strands (noise, PSF): a blob at one end gives a positive end-excess
    difference, a small min/max end ratio and a positive skewness; blobs at both ends
    (a dumbbell) give ≈ 0, ≈ 1 and ≈ 0."""
    from ekstretch.conformations.features import _shape_vector

    rng = np.random.default_rng(7)
    names = feature_names()

    def feats(blobs):
        prof, _ = frame_profile(strand_image(rng, 50, 250, 48, blob_px=blobs), (150.0, 48.0))
        v = _shape_vector(prof, 0.18, 73.2, prof.sum())
        return {k: v[names.index(k)] for k in ("end_excess_diff_1.5um", "end_excess_ratio_1.5um",
                                               "end_peak_ratio", "profile_skewness")}

    half, dumb = feats([55]), feats([55, 244])
    assert half["end_excess_diff_1.5um"] > 0.02 and half["end_excess_ratio_1.5um"] < 0.5
    assert half["end_peak_ratio"] < 0.5 and half["profile_skewness"] > 0.15
    assert abs(dumb["end_excess_diff_1.5um"]) < 0.01 and dumb["end_excess_ratio_1.5um"] > 0.8
    assert dumb["end_peak_ratio"] > 0.8 and abs(dumb["profile_skewness"]) < 0.1
