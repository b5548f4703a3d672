"""Unsupervised dynamics: planted groups of extension curves are found again."""

import numpy as np
from matplotlib.figure import Figure

from ekstretch.conformations.explore import (
    cluster_dynamics,
    figure_dynamics,
    resample_curve,
    silhouette,
)


def test_planted_fast_and_slow_stretchers_are_separated():
    rng = np.random.default_rng(11)
    t = np.linspace(0, 8, 33)
    fast = 1 / (1 + np.exp(-(t[None] - rng.uniform(1.5, 2.5, (15, 1))) * 2.0))
    slow = 0.4 / (1 + np.exp(-(t[None] - rng.uniform(5.5, 6.5, (8, 1))) * 1.0))
    curves = np.concatenate([fast, slow]) + rng.normal(0, 0.02, (23, t.size))
    res = cluster_dynamics(curves)
    truth = np.r_[np.zeros(15, int), np.ones(8, int)]
    assert res.k == 2 and np.array_equal(res.labels, truth)  # clusters ordered by size
    assert res.silhouette > 0.5 and res.scores.shape == (23, 2)
    np.testing.assert_allclose(res.centroid_curves[1], curves[15:].mean(axis=0))
    assert isinstance(figure_dynamics(t, curves, res), Figure)


def test_silhouette_and_resampling():
    X = np.array([[0.0], [0.1], [10.0], [10.1]])
    # a = 0.1, b ≈ 9.95 for every point
    assert abs(silhouette(X, np.array([0, 0, 1, 1])) - (1 - 0.1 / 9.95)) < 1e-3
    out = resample_curve([0, 1, 2, np.nan], [0, 2, 4, 5], [0.5, 1.5, 3.0])
    np.testing.assert_allclose(out, [1.0, 3.0, 4.0])
