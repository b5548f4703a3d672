"""The truth rule on hand-built chains whose conformation is known by construction."""

import numpy as np
import pandas as pd
import pytest

from ekstretch.conformations.labels import (
    CLASSES,
    COARSE,
    as_labels,
    chain_label,
    chain_labels,
    class_index,
    coarse,
)

L = 73.2  # T4 contour, µm; 30 springs of 2.44 µm
N = 31


def straight(x0: float, x1: float, n: int) -> np.ndarray:
    return np.column_stack([np.linspace(x0, x1, n), np.zeros(n)])


def blob(x: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """n beads within 0.4 µm of x (a coiled end: 2.44 µm of contour per spring)."""
    return np.column_stack([x + rng.uniform(-0.4, 0.4, n), rng.uniform(-0.4, 0.4, n)])


@pytest.fixture
def rng():
    return np.random.default_rng(18)


def test_straight_chain_is_extended():
    assert chain_label(straight(0, 60, N), L) == "extended"


def test_two_end_blobs_make_a_dumbbell(rng):
    # 4 beads (3 springs = 7.3 µm of contour) near each tip: excess 7.3 − 1.5 ≥ 0.05 L
    nodes = np.concatenate([blob(0.4, 4, rng), straight(2.0, 40.0, N - 8), blob(41.6, 4, rng)])
    nodes[:4, 0].sort()
    nodes[-4:, 0].sort()
    assert chain_label(nodes, L) == "dumbbell"


def test_one_end_blob_makes_a_half_dumbbell(rng):
    nodes = np.concatenate([blob(0.4, 4, rng), straight(2.0, 60.0, N - 4)])
    nodes[:4, 0].sort()
    assert chain_label(nodes, L) == "half-dumbbell"
    assert chain_label(nodes[::-1], L) == "half-dumbbell"  # orientation does not matter


def test_small_end_excess_is_not_a_blob():
    # one spring compressed at the tip, the next reaching 1.6 µm: contour in the 1.5 µm window
    # 2.44 + 2.44 × 1.2/1.3 = 4.69 µm, excess 3.19 µm < 0.05 L = 3.66 µm
    nodes = np.concatenate([[[0.0, 0.0], [0.3, 0.1]], straight(1.6, 58.0, N - 2)])
    assert chain_label(nodes, L) == "extended"


def test_hairpin_with_both_ends_on_one_side_is_folded():
    # out 0 → 40 µm and back to 10 µm: both ends left of the centre of mass
    out = straight(0.0, 40.0, 16)
    back = np.column_stack([np.linspace(38.0, 10.0, N - 16), np.full(N - 16, 0.5)])
    nodes = np.concatenate([out, back])
    assert chain_label(nodes, L) == "folded"


def test_end_inside_the_extent_is_folded():
    # ends at opposite sides of the CoM, but the right end folds back 5 µm from the tip
    a = straight(0.0, 50.0, 25)
    b = np.column_stack([np.linspace(49.0, 45.0, N - 25), np.full(N - 25, 0.5)])
    assert chain_label(np.concatenate([a, b]), L) == "folded"


def test_backward_run_in_the_middle_is_kinked():
    # 0 → 30, back to 26 (4 µm ≥ 2.5), forward to 55: ends at the tips
    a = straight(0.0, 30.0, 12)
    b = np.column_stack([np.linspace(29.0, 26.0, 4), np.full(4, 0.5)])
    c = np.column_stack([np.linspace(27.0, 55.0, N - 16), np.full(N - 16, 1.0)])
    nodes = np.concatenate([a, b, c])
    assert chain_label(nodes, L) == "kinked"


def test_compact_chain_is_coiled(rng):
    assert chain_label(rng.normal(0.0, 0.8, (N, 2)), L) == "coiled"
    # extent 9 µm is below 0.15 L = 11 µm
    assert chain_label(straight(0.0, 9.0, N), L) == "coiled"


def test_helpers():
    assert chain_labels([straight(0, 60, N), straight(0, 1, N)], L) == ["extended", "coiled"]
    assert coarse(["dumbbell", "kinked", "coiled", "unclassified"]) == [
        "unfolded", "folded", "coiled", "unclassified"]
    assert set(COARSE) == set(CLASSES)
    assert list(class_index(["coiled", "dumbbell"])) == [5, 0]
    with pytest.raises(ValueError, match="unknown conformation"):
        class_index(["banana"])
    # a pandas string column with a missing value keeps whole labels
    col = pd.DataFrame({"frame": [1, 2, 3]}).merge(
        pd.DataFrame({"frame": [1, 3], "label": ["dumbbell", "coiled"]}), how="left")["label"]
    assert list(as_labels(col)) == ["dumbbell", "nan", "coiled"]
