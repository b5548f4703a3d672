"""Classifiers on synthetic features: thresholds, defaults from the presets, user functions."""

from __future__ import annotations

import math

import pytest

from ekstretch.config import load_settings, preset_names, settings_for_preset
from ekstretch.protocols.classify import (
    ClassificationError,
    ClassifierError,
    ThresholdClassifier,
    UserFunctionClassifier,
    expected_extension_um,
    make_classifier,
    plan_for_mixture,
)
from ekstretch.protocols.sort import parse_mixture

EPS_50V = 0.016 * 50  # the twin's strain rate at 50 V, 1/s

LAMBDA = {"max_extension_um": 8.0, "intensity": 18000.0, "aspect_ratio": 4.0}
T4 = {"max_extension_um": 61.0, "intensity": 62000.0, "aspect_ratio": 32.0}


@pytest.fixture(scope="module")
def plan():
    s = load_settings("t4", overrides={"sample": {"mixture": {"lambda": 1, "t4": 1}}})
    return plan_for_mixture(s.sample.mixture, s, EPS_50V)


def test_expected_extension_matches_the_twin_and_the_coil_limit():
    lam, t4 = settings_for_preset("lambda", None), settings_for_preset("t4", None)
    assert 6.5 < expected_extension_um(lam, EPS_50V) < 9.0  # twin: ≈ 8 µm
    assert 58.0 < expected_extension_um(t4, EPS_50V) < 66.0  # twin: ≈ 62 µm
    # below the coil–stretch transition (Wi < 1/2): the coil size √(2PL/3)
    coil = math.sqrt(2 * lam.persistence_length_um * lam.contour_length_um / 3)
    assert expected_extension_um(lam, 0.1) == pytest.approx(coil)


@pytest.mark.parametrize("kind, feature", [("extension", "max_extension_um"),
                                           ("intensity", "intensity"),
                                           ("shape", "aspect_ratio")])
def test_builtin_default_threshold_is_the_geometric_mean_and_separates(plan, kind, feature):
    clf = make_classifier(kind, plan)
    lo, hi = plan.expected["lambda"][feature], plan.expected["t4"][feature]
    assert clf.threshold == pytest.approx(math.sqrt(lo * hi))
    assert clf.uses == (feature,)
    a, b = clf.classify(LAMBDA), clf.classify(T4)
    assert (a.side, a.label) == ("left", "lambda")
    assert (b.side, b.label) == ("right", "t4")
    assert feature in a.reason


def test_extension_threshold_default_is_about_21_um(plan):
    assert 18.0 < make_classifier("extension", plan).threshold < 25.0


def test_explicit_threshold_and_long_side_left():
    s = load_settings("t4")
    plan = plan_for_mixture({"lambda": 1, "t4": 1}, s, EPS_50V, long_side="left")
    clf = make_classifier("extension", plan, threshold=70.0)
    assert clf.classify(T4).side == "right"  # 61 < 70: the 'below' class, lambda → right
    assert clf.classify({"max_extension_um": 75.0}).side == "left"


def test_threshold_edge_missing_feature_and_bad_config():
    clf = ThresholdClassifier("max_extension_um", 20.0)
    assert clf.classify({"max_extension_um": 20.0}).side == "right"  # ≥ threshold
    assert clf.classify({"max_extension_um": 19.99}).side == "left"
    with pytest.raises(ClassificationError, match="not measured"):
        clf.classify({"max_extension_um": math.nan})
    with pytest.raises(ClassificationError, match="not measured"):
        clf.classify({})
    with pytest.raises(ClassifierError, match="finite"):
        ThresholdClassifier("x", math.inf)
    with pytest.raises(ClassifierError, match="left"):
        ThresholdClassifier("x", 1.0, "left", "left")
    with pytest.raises(ClassifierError, match="needs a threshold"):
        make_classifier("extension", None)
    with pytest.raises(ClassifierError, match="unknown classifier"):
        make_classifier("size", None)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_user_function_from_a_py_file(tmp_path):
    p = _write(tmp_path, "mine.py",
               "def decide(f):\n"
               "    f['intensity'] = -1  # must not leak into the protocol's copy\n"
               "    return 'right' if f['max_extension_um'] > 30 else 'left'\n"
               "def labelled(f):\n"
               "    return ('left', 'short') if f['aspect_ratio'] < 10 else ('right', 'long')\n")
    clf = make_classifier(f"{p}:decide")
    assert isinstance(clf, UserFunctionClassifier) and clf.uses == ()
    feats = dict(T4)
    assert clf.classify(feats).side == "right" and feats["intensity"] == 62000.0
    d = clf.classify(LAMBDA)
    assert (d.side, d.label) == ("left", "left")
    d2 = make_classifier(f"{p}:labelled").classify(T4)
    assert (d2.side, d2.label) == ("right", "long")


def test_user_function_from_an_importable_module(tmp_path, monkeypatch):
    _write(tmp_path, "my_sorter_mod.py", "def by_intensity(f):\n"
           "    return 'left' if f['intensity'] < 40000 else 'right'\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    clf = make_classifier("my_sorter_mod:by_intensity")
    assert clf.classify(LAMBDA).side == "left" and clf.classify(T4).side == "right"


def test_broken_user_functions_fail_clearly(tmp_path):
    p = _write(tmp_path, "bad.py",
               "def boom(f):\n    return 1 / 0\n"
               "def up(f):\n    return 'up'\n"
               "NOT_A_FUNCTION = 3\n")
    with pytest.raises(ClassificationError, match=r"bad\.py:boom raised ZeroDivisionError"):
        make_classifier(f"{p}:boom").classify(T4)
    with pytest.raises(ClassificationError, match="returned 'up'; expected 'left' or 'right'"):
        make_classifier(f"{p}:up").classify(T4)
    with pytest.raises(ClassifierError, match="no function 'missing'"):
        make_classifier(f"{p}:missing")
    with pytest.raises(ClassifierError, match="not callable"):
        make_classifier(f"{p}:NOT_A_FUNCTION")
    with pytest.raises(ClassifierError, match="not found"):
        make_classifier(f"{tmp_path}/nope.py:f")
    syn = _write(tmp_path, "syntax.py", "def f(x:\n")
    with pytest.raises(ClassifierError, match="importing .*syntax.py failed: SyntaxError"):
        make_classifier(f"{syn}:f")
    with pytest.raises(ClassifierError, match="cannot import module 'no_such_module_xyz'"):
        make_classifier("no_such_module_xyz:f")
    with pytest.raises(ClassifierError, match="built-in name"):
        UserFunctionClassifier.load("justaname:")


def test_parse_mixture_good_and_bad():
    known = preset_names()
    assert parse_mixture("lambda:t4=1:1", known) == {"lambda": 1.0, "t4": 1.0}
    assert parse_mixture(" lambda : t4 = 2 : 0.5 ", known) == {"lambda": 2.0, "t4": 0.5}
    assert parse_mixture("lambda:t4", known) == {"lambda": 1.0, "t4": 1.0}
    for bad, msg in [("lambda:t5=1:1", "unknown preset 't5'; known: bead190"),
                     ("lambda:t4=1", "2 presets but 1 ratios"),
                     ("lambda:t4=1:-1", "ratio '-1' is not a positive number"),
                     ("lambda:t4=1:0", "ratios must be > 0"),
                     ("lambda:lambda=1:1", "named twice"),
                     ("lambda::t4=1:1:1", "empty preset name"),
                     ("", "empty mixture")]:
        with pytest.raises(ValueError, match=msg):
            parse_mixture(bad, known)
