"""Stretching trajectories and the conformation classifier on synthetic data of known shape."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from ekstretch.analysis import stretching as st

PIXEL_UM = 0.183
PSF_UM = 0.25


# --- trajectories ------------------------------------------------------------------------------


def exponential_stretch(tau: float, final: float, noise: float, seed: int):
    rng = np.random.default_rng(seed)
    t = np.arange(-2.0, 20.0, 0.037)
    ext = np.where(t < 0, 1.0, 1.0 + (final - 1.0) * -np.expm1(-np.clip(t, 0, None) / tau))
    return t, ext + rng.normal(0, noise, t.size)


@pytest.mark.parametrize("tau", [0.5, 1.5, 3.0])
def test_extension_time_exponential(tau: float) -> None:
    t, ext = exponential_stretch(tau, 40.0, 0.0, seed=0)
    final_exact = float(np.median(ext[t >= t[-1] - 1.0]))  # noise-free: the curve itself
    assert st.final_extension_um(t, ext) == pytest.approx(final_exact, rel=1e-12)
    assert final_exact == pytest.approx(40.0, rel=3e-3)
    # ext = 1 + 39 (1 − e^{−t/τ}) reaches 0.9·F at t = −τ ln(1 − (0.9 F − 1)/39)
    expected = -tau * math.log(1 - (0.9 * final_exact - 1.0) / 39.0)
    assert st.extension_time_s(t, ext) == pytest.approx(expected, rel=0.01)
    t_noisy, ext_noisy = exponential_stretch(tau, 40.0, 0.2, seed=1)
    assert st.extension_time_s(t_noisy, ext_noisy) == pytest.approx(expected, abs=0.1 + 0.05 * tau)


def test_extension_time_sigmoid_and_fraction() -> None:
    t = np.linspace(-1, 30, 3101)
    t0, w = 6.0, 1.2
    ext = 20.0 / (1 + np.exp(-(t - t0) / w))
    assert st.extension_time_s(t, ext, fraction=0.9) == pytest.approx(
        t0 + w * math.log(9), abs=1e-3
    )
    assert st.extension_time_s(t, ext, fraction=0.5) == pytest.approx(t0, abs=1e-3)


def test_extension_time_never_reached_is_nan() -> None:
    t, ext = exponential_stretch(1.0, 40.0, 0.0, seed=0)
    assert math.isnan(st.extension_time_s(t, ext, fraction=1.2))
    t_before = np.linspace(-3, -0.1, 50)
    assert math.isnan(st.extension_time_s(t_before, np.full(50, 5.0)))
    assert math.isnan(st.final_extension_um(t_before, np.full(50, 5.0)))


def test_final_extension_window_and_nan() -> None:
    t = np.arange(0, 10, 0.1)
    ext = np.where(t < 8.9, 10.0, 30.0)
    ext[-3] = np.nan
    assert st.final_extension_um(t, ext, window_s=1.0) == 30.0
    assert st.final_extension_um(t, ext, window_s=5.0) == 10.0


def test_align_at_field_on() -> None:
    t = np.arange(10) * 0.5 + 100.0
    phase = np.array(["screen"] * 3 + ["relax"] * 3 + ["stretch"] * 4)
    aligned = st.align_at_field_on(t, np.arange(10.0), phase)
    assert aligned.field_on_index == 6
    assert aligned.t_s[6] == 0.0 and aligned.t_s[0] == pytest.approx(-3.0)
    on = st.align_at_field_on(t, np.arange(10.0), phase == "stretch", on=True)
    np.testing.assert_array_equal(on.t_s, aligned.t_s)
    with pytest.raises(ValueError):
        st.align_at_field_on(t, np.arange(10.0), phase, on="sort")


def test_histogram_drops_nan() -> None:
    h = st.histogram([1.0, 2.0, np.nan, 2.5, 9.0], bins=4, range_=(0, 10))
    assert h.n_used == 4 and h.n_dropped == 1
    np.testing.assert_array_equal(h.counts, [2, 1, 0, 1])
    np.testing.assert_allclose(h.centres, [1.25, 3.75, 6.25, 8.75])


# --- synthetic chains --------------------------------------------------------------------------


def blob_nodes(x_end: float, mass_um: float, size_um: float, rng, y0: float = 0.0) -> list:
    """A coiled end: a staircase of 30 point-like pieces of contour at x ~ N(x_end, size)."""
    k = 30
    xs = x_end + rng.normal(0, size_um, k)
    nodes, y = [], y0
    for xk in xs:
        nodes += [(xk, y), (xk, y + mass_um / k)]
        y += mass_um / k
    return nodes


def make_chain(kind: str, rng) -> np.ndarray:
    contour = rng.uniform(20, 60)
    shift = rng.uniform(0, PIXEL_UM)
    if kind == "extended":
        x = np.linspace(0, contour, 40)
        nodes = np.column_stack([x, rng.normal(0, 0.05, x.size)])
    elif kind == "dumbbell":
        m1, m2 = rng.uniform(0.12, 0.3, 2) * contour
        s1, s2 = rng.uniform(0.2, 0.6, 2)
        x_len = contour - m1 - m2
        nodes = np.array(
            blob_nodes(0.0, m1, s1, rng)[::-1]
            + [(0.0, 0.0), (x_len, 0.0)]
            + blob_nodes(x_len, m2, s2, rng)
        )
    elif kind == "half-dumbbell":
        m = rng.uniform(0.12, 0.3) * contour
        x_len = contour - m
        nodes = np.array(
            [(0.0, 0.0), (x_len, 0.0)] + blob_nodes(x_len, m, rng.uniform(0.2, 0.6), rng)
        )
    elif kind == "folded":
        s = rng.uniform(max(0.15 * contour, 4.0), 0.3 * contour)
        x_len = contour - s
        nodes = np.array([(0.0, 0.0), (x_len, 0.0), (x_len, 0.05), (x_len - s, 0.05)])
    elif kind == "kinked":
        s = rng.uniform(0.12, 0.2) * contour
        x_len = contour - 2 * s
        a = x_len / 2 + rng.uniform(-0.04, 0.04) * x_len
        nodes = np.array(
            [
                (0.0, 0.0),
                (a + s / 2, 0.0),
                (a + s / 2, 0.05),
                (a - s / 2, 0.05),
                (a - s / 2, 0.1),
                (x_len, 0.1),
            ]
        )
    elif kind == "coiled":
        nodes = np.array(blob_nodes(0.0, contour, rng.uniform(0.2, 0.4), rng))
    else:
        raise ValueError(kind)
    nodes = np.asarray(nodes, dtype=float)
    nodes[:, 0] += shift
    if rng.random() < 0.5:
        nodes[:, 0] *= -1  # orientation must not matter
    return nodes


def render(nodes: np.ndarray, rng, noise: float = 0.03) -> np.ndarray:
    p = st.render_chain_profile(nodes, PIXEL_UM, PSF_UM)
    level = PIXEL_UM  # single-strand intensity per pixel (1 per µm of contour)
    # background noise ~ noise × single-strand level, plus shot-like noise ~ noise/3 × signal
    return p + rng.normal(0, noise * level, p.size) + rng.normal(0, noise / 3, p.size) * p


def test_render_conserves_intensity_and_shape() -> None:
    nodes = np.array([(0.0, 0.0), (10.0, 0.0), (10.0, 0.1), (6.0, 0.1)])
    p = st.render_chain_profile(nodes, PIXEL_UM, PSF_UM, pad_um=2.0)
    assert p.sum() == pytest.approx(14.1, rel=1e-9)  # contour 10 + 0.1 + 4
    x = (np.arange(p.size) + 0.5) * PIXEL_UM - 2.0
    assert np.median(p[(x > 1) & (x < 5)]) == pytest.approx(PIXEL_UM, rel=1e-6)
    assert np.median(p[(x > 7) & (x < 9.5)]) == pytest.approx(2 * PIXEL_UM, rel=1e-6)
    point = st.render_chain_profile(np.array([(2.0, 0.0), (2.0, 3.0)]), PIXEL_UM, PSF_UM, 1, 2)
    assert point.sum() == pytest.approx(3.0, rel=1e-9)


KINDS = ("extended", "dumbbell", "half-dumbbell", "folded", "kinked", "coiled")


def test_classifier_accuracy_on_synthetic_profiles() -> None:
    rng = np.random.default_rng(2024)
    confusion: dict[str, Counter] = {k: Counter() for k in KINDS}
    n_each = 40
    for kind in KINDS:
        for _ in range(n_each):
            prof = render(make_chain(kind, rng), rng, noise=0.06)
            res = st.classify_conformation(prof, PIXEL_UM, contour_um_per_intensity=1.0)
            confusion[kind][res.label] += 1
    for kind in KINDS:
        accuracy = confusion[kind][kind] / n_each
        assert accuracy >= 0.95, (kind, dict(confusion[kind]))


def test_classifier_features_of_ideal_shapes() -> None:
    rng = np.random.default_rng(5)
    ext = st.classify_conformation(render(np.array([(0.0, 0.0), (30.0, 0.0)]), rng, 0.0), PIXEL_UM)
    f = ext.features
    assert ext.label == "extended"
    assert f.fraction_left == pytest.approx(1 / 3, abs=0.01)
    assert f.end_asymmetry < 0.02
    assert f.extension_um == pytest.approx(30.0, abs=0.05)
    assert math.isnan(f.extension_over_contour)
    folded = np.array([(0.0, 0.0), (24.0, 0.0), (24.0, 0.05), (16.0, 0.05)])
    res = st.classify_conformation(render(folded, rng, 0.0), PIXEL_UM, contour_um_per_intensity=1)
    assert res.label == "folded"
    assert res.features.excess_width_right_um == pytest.approx(8.0, rel=0.1)
    assert res.features.extension_over_contour == pytest.approx(24.0 / 32.05, rel=0.03)
    assert res.features.fraction_right > res.features.fraction_left + 0.15
    # thresholds are configurable: a wide fold counts as a coiled end if folds must be wider
    strict = st.ConformationThresholds(fold_min_width_um=10.0)
    relabel = st.classify_conformation(render(folded, rng, 0.0), PIXEL_UM, thresholds=strict)
    assert relabel.label == "half-dumbbell"


def test_classifier_input_validation() -> None:
    with pytest.raises(ValueError):
        st.classify_conformation(np.zeros(10), PIXEL_UM)
    with pytest.raises(ValueError):
        st.classify_conformation(np.array([1.0, np.nan]), PIXEL_UM)
