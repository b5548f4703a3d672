"""The no-pickle tree model: export equals scikit-learn, the hash check refuses changes."""

import json

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingClassifier
from threadpoolctl import threadpool_limits

from ekstretch.conformations.model import (
    ModelError,
    _from_arrays,
    export_trees,
    load_model,
    package_model_path,
    save_model,
)


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(7)
    X = rng.normal(size=(400, 5))
    X[rng.random(X.shape) < 0.05] = np.nan  # missing values take the learned side
    score = np.nan_to_num(X[:, 0]) + 0.5 * np.nan_to_num(X[:, 1]) ** 2
    y = np.where(score < -0.3, "a", np.where(score < 0.8, "b", "c"))
    clf = HistGradientBoostingClassifier(max_iter=15, max_leaf_nodes=7, random_state=0)
    with threadpool_limits(1):  # OpenMP threads thrash on a loaded machine
        clf.fit(X, y)
    return clf, X


def test_exported_trees_equal_sklearn(fitted):
    clf, X = fitted
    arrays = export_trees(clf, [f"f{i}" for i in range(5)], X)
    m = _from_arrays(arrays, {})
    Xt = np.random.default_rng(8).normal(size=(300, 5))
    Xt[::7, 2] = np.nan
    np.testing.assert_allclose(m.predict_proba(Xt), clf.predict_proba(Xt), atol=1e-12)
    assert m.predict(Xt) == list(clf.predict(Xt))
    with pytest.raises(ValueError, match="X must be"):
        m.predict_proba(Xt[:, :4])


def test_save_load_and_hash_check(fitted, tmp_path):
    clf, X = fitted
    path = save_model(tmp_path / "m.npz", export_trees(clf, list("abcde")), {"note": "t"})
    m = load_model(path)
    assert m.classes == ("a", "b", "c") and m.card["note"] == "t"
    np.testing.assert_allclose(m.predict_proba(X[:20]), clf.predict_proba(X[:20]), atol=1e-12)
    card = json.loads(path.with_suffix(".json").read_text())
    card["sha256"] = "0" * 64
    path.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(ModelError, match="does not match"):
        load_model(path)
    with pytest.raises(ModelError, match="unreadable"):
        load_model(tmp_path / "missing.npz")


def test_shipped_model_loads_and_is_small():
    m = load_model()
    p = package_model_path()
    assert p.stat().st_size < 5e6
    assert m.card["sha256"] and m.card["trained_on"]["frames"] > 1000
    from ekstretch.conformations.features import feature_names

    assert list(m.features) == feature_names()
    assert m.predict_proba(np.zeros((3, len(m.features)))).shape == (3, len(m.classes))
