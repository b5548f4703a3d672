"""The shipped conformation model: gradient-boosted trees stored as plain arrays (no pickle).

A scikit-learn :class:`~sklearn.ensemble.HistGradientBoostingClassifier` is exported
(:func:`export_trees`) into flat node arrays — split feature, threshold, where missing values
go, children, leaf values — plus the baseline score, the class and feature names and a
softmax temperature. The file is an ``.npz`` read with ``allow_pickle=False`` (nothing in it
can run code); its SHA-256 is recorded in the JSON card beside it and checked on load
(:class:`ModelError` on a mismatch), so a modified or truncated model is refused. Prediction
(:meth:`TreeModel.predict_proba`) walks the trees in a numba kernel and equals
scikit-learn's ``predict_proba`` (the export checks it to 1e-9 on the training features).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

MODEL_FORMAT = "ekstretch-conformation-trees"
MODEL_VERSION = 1
PACKAGE_MODEL = "conformations.npz"


class ModelError(ValueError):
    """A model file is missing, corrupt, of another format or does not match its card."""


def sha256_of(path: str | Path) -> str:
    """Hex SHA-256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class TreeModel:
    """Boosted trees as arrays (see the module docstring).

    Attributes:
        feature, threshold, missing_left, left, right, is_leaf, value: per node (all trees
            concatenated; children are global node indices).
        roots: (n_iter, n_classes) root node of each tree.
        baseline: (n_classes,) initial raw score.
        classes: class names (probability columns); features: feature names (input columns).
        card: the model's data card (training runs, metrics, version).
    """

    feature: np.ndarray
    threshold: np.ndarray
    missing_left: np.ndarray
    left: np.ndarray
    right: np.ndarray
    is_leaf: np.ndarray
    value: np.ndarray
    roots: np.ndarray
    baseline: np.ndarray
    classes: tuple[str, ...]
    features: tuple[str, ...]
    max_depth: int
    card: dict[str, Any]
    temperature: float = 1.0

    def raw_scores(self, X: np.ndarray) -> np.ndarray:
        """(n, n_classes) summed leaf values plus the baseline."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != len(self.features):
            raise ValueError(f"X must be (n, {len(self.features)}), got {X.shape}")
        out = np.zeros((X.shape[0], self.roots.shape[1]))
        _sum_trees(np.ascontiguousarray(X), self.roots, self.feature, self.threshold,
                   self.missing_left, self.left, self.right, self.is_leaf, self.value, out)
        return out + self.baseline[None, :]

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(n, n_classes) class probabilities: softmax of the raw scores / temperature (fitted
        on out-of-fold scores of the training runs, see ``fit.fit_temperature``)."""
        z = self.raw_scores(X) / self.temperature
        z = z - z.max(axis=1, keepdims=True)
        e = np.exp(z)
        return e / e.sum(axis=1, keepdims=True)

    def predict(self, X: np.ndarray) -> list[str]:
        """Most probable class per row."""
        return [self.classes[i] for i in np.argmax(self.predict_proba(X), axis=1)]


@njit(cache=True)
def _sum_trees(X, roots, feature, threshold, missing_left, left, right, is_leaf, value, out):
    """out[i, k] += leaf value of every tree of class k for row i (sklearn's traversal: left
    when x ≤ threshold, NaN to the side learned for missing values)."""
    n_iter, n_cls = roots.shape
    for i in range(X.shape[0]):
        for t in range(n_iter):
            for k in range(n_cls):
                node = roots[t, k]
                while not is_leaf[node]:
                    x = X[i, feature[node]]
                    if np.isnan(x):
                        node = left[node] if missing_left[node] else right[node]
                    elif x <= threshold[node]:
                        node = left[node]
                    else:
                        node = right[node]
                out[i, k] += value[node]


def export_trees(clf: Any, feature_names: list[str], X_check: np.ndarray | None = None
                 ) -> dict[str, np.ndarray]:
    """Arrays of a fitted multi-class HistGradientBoostingClassifier (numeric features only).
    With ``X_check`` the exported model's probabilities are compared with ``clf``'s."""
    preds = clf._predictors  # noqa: SLF001 - list (n_iter) of lists (n_classes) of predictors
    n_iter, n_cls = len(preds), len(preds[0])
    if n_cls < 3:
        raise ValueError("export_trees handles multi-class models (≥ 3 classes)")
    cols: dict[str, list[np.ndarray]] = {k: [] for k in
                                         ("feature", "threshold", "missing_left", "left",
                                          "right", "is_leaf", "value")}
    roots = np.zeros((n_iter, n_cls), dtype=np.int64)
    offset = 0
    depth = 0
    for i in range(n_iter):
        for k in range(n_cls):
            nodes = preds[i][k].nodes
            if np.any(nodes["is_categorical"]):
                raise ValueError("categorical splits are not supported")
            roots[i, k] = offset
            cols["feature"].append(nodes["feature_idx"].astype(np.int64))
            cols["threshold"].append(nodes["num_threshold"].astype(np.float64))
            cols["missing_left"].append(nodes["missing_go_to_left"].astype(bool))
            cols["left"].append(nodes["left"].astype(np.int64) + offset)
            cols["right"].append(nodes["right"].astype(np.int64) + offset)
            cols["is_leaf"].append(nodes["is_leaf"].astype(bool))
            cols["value"].append(nodes["value"].astype(np.float64))
            depth = max(depth, int(nodes["depth"].max()))
            offset += len(nodes)
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    arrays["roots"] = roots
    arrays["baseline"] = np.asarray(clf._baseline_prediction, dtype=np.float64).ravel()  # noqa: SLF001
    arrays["classes"] = np.array([str(c) for c in clf.classes_])
    arrays["features"] = np.array(feature_names)
    arrays["max_depth"] = np.array(depth)
    arrays["format"] = np.array(MODEL_FORMAT)
    arrays["version"] = np.array(MODEL_VERSION)
    if X_check is not None:
        m = _from_arrays(arrays, {})
        diff = np.max(np.abs(m.predict_proba(X_check) - clf.predict_proba(X_check)))
        if not diff < 1e-9:
            raise ValueError(f"exported trees differ from the classifier by {diff:.3g}")
    return arrays


def _from_arrays(a: Any, card: dict[str, Any]) -> TreeModel:
    return TreeModel(
        feature=np.asarray(a["feature"]), threshold=np.asarray(a["threshold"]),
        missing_left=np.asarray(a["missing_left"]), left=np.asarray(a["left"]),
        right=np.asarray(a["right"]), is_leaf=np.asarray(a["is_leaf"]),
        value=np.asarray(a["value"]), roots=np.asarray(a["roots"]),
        baseline=np.asarray(a["baseline"]),
        classes=tuple(str(c) for c in a["classes"]),
        features=tuple(str(f) for f in a["features"]),
        max_depth=int(a["max_depth"]), card=card,
        temperature=float(a["temperature"]) if "temperature" in a else 1.0,
    )


def save_model(path: str | Path, arrays: dict[str, np.ndarray], card: dict[str, Any]) -> Path:
    """Write ``path`` (.npz, compressed) and ``path.with_suffix('.json')`` (the card with the
    file's SHA-256)."""
    path = Path(path)
    named: dict[str, Any] = dict(arrays)  # (not savez's allow_pickle keyword)
    np.savez_compressed(path, **named)
    card = {**card, "format": MODEL_FORMAT, "version": MODEL_VERSION,
            "sha256": sha256_of(path), "bytes": path.stat().st_size}
    path.with_suffix(".json").write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
    return path


def package_model_path() -> Path:
    """The model shipped in the package."""
    return Path(str(resources.files("ekstretch.conformations") / "model" / PACKAGE_MODEL))


def load_model(path: str | Path | None = None) -> TreeModel:
    """Load a model (default: the package's), checking its card's SHA-256 and format.

    Raises:
        ModelError: missing file or card, hash mismatch, other format or version.
    """
    path = Path(path) if path is not None else package_model_path()
    card_path = path.with_suffix(".json")
    try:
        card = json.loads(card_path.read_text())
    except (OSError, ValueError) as exc:
        raise ModelError(f"model card {card_path} unreadable: {exc}") from None
    if not path.is_file():
        raise ModelError(f"model file {path} not found")
    digest = sha256_of(path)
    if digest != card.get("sha256"):
        raise ModelError(f"{path}: SHA-256 {digest[:12]}… does not match its card "
                         f"({str(card.get('sha256'))[:12]}…); refusing to load it")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path}: not a readable model ({exc})") from None
    if str(arrays.get("format", "")) != MODEL_FORMAT or int(arrays.get("version", -1)) != \
            MODEL_VERSION:
        raise ModelError(f"{path}: format {arrays.get('format')!r} v{arrays.get('version')}, "
                         f"expected {MODEL_FORMAT} v{MODEL_VERSION}")
    return _from_arrays(arrays, card)
