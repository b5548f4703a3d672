"""Automatic threshold and background statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ekstretch.tracking.threshold import (
    auto_threshold,
    background_stats,
    estimate_background,
    resolve_threshold,
)


def test_auto_threshold_on_gaussian_background():
    rng = np.random.default_rng(21)
    frame = rng.normal(100.0, 4.0, (256, 256))
    frame[100:110, 50:200] += 500.0  # an object does not move the robust statistics much
    stats = background_stats(frame)
    assert stats.n_samples <= 1024
    assert stats.median == pytest.approx(100.0, abs=0.5)
    assert stats.sigma == pytest.approx(4.0, rel=0.1)
    assert auto_threshold(frame, k_sigma=5.0) == pytest.approx(120.0, abs=2.5)
    assert resolve_threshold(frame, None) == auto_threshold(frame)
    assert resolve_threshold(frame, 333) == 333.0


def test_constant_and_quantised_frames():
    flat = np.full((64, 64), 100, dtype=np.uint16)
    assert auto_threshold(flat) == 100.0  # nothing is > threshold: no object
    quantised = np.full((64, 64), 100, dtype=np.uint16)
    quantised[np.random.default_rng(22).random((64, 64)) < 0.1] = 101  # MAD = 0: use std
    assert auto_threshold(quantised) > 100.0


def test_non_finite_pixels_are_ignored():
    frame = np.full((32, 32), 50.0)
    frame[::2] = np.nan
    frame[1, 1] = np.inf
    assert auto_threshold(frame) == 50.0
    assert estimate_background(frame, 60.0) == 50.0
    assert auto_threshold(np.full((8, 8), np.nan)) == math.inf
    assert estimate_background(np.full((8, 8), np.nan), 1.0) == 0.0


def test_estimate_background_uses_non_bright_pixels():
    frame = np.full((64, 64), 100.0)
    frame[:, :40] = 1000.0  # most of the frame bright
    assert estimate_background(frame, 500.0) == 100.0
    assert estimate_background(np.full((8, 8), 7.0), 1.0) == 7.0  # all bright: all samples


def test_bad_arguments():
    frame = np.zeros((8, 8))
    with pytest.raises(ValueError, match="k_sigma"):
        auto_threshold(frame, k_sigma=-1.0)
    with pytest.raises(ValueError, match="max_samples"):
        background_stats(frame, max_samples=0)
    with pytest.raises(ValueError, match="NaN"):
        resolve_threshold(frame, math.nan)
    with pytest.raises(TypeError, match="numpy.ndarray"):
        auto_threshold([[1.0]])
