"""Training and evaluation sets from labelled twin runs; fitting; metrics.

A *set* is every tracked frame of every molecule of some runs that has a truth label:
features (:func:`ekstretch.conformations.features.molecule_features`), the true label, and
per frame the run, molecule, frame number, the rule-based label and whether it is one of the
*moments* — the first frames at which the true extension reaches 30, 50 and 70 % of the
molecule's final one (median over its last 1 s), where docs/analysis.md measured the rules.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ekstretch.conformations.features import (
    feature_names,
    field_on_times,
    load_molecule,
    molecule_features,
    run_meta,
)
from ekstretch.conformations.labels import CLASSES, COARSE, COARSE_CLASSES, as_labels
from ekstretch.conformations.truth import truth_labels

MOMENT_FRACTIONS = (0.3, 0.5, 0.7)
_CACHE = "conformation_features.npz"


@dataclass
class LabelledSet:
    """Features ``X`` (n, f), labels ``y`` (n,) and per-row info (a DataFrame)."""

    X: np.ndarray
    y: np.ndarray
    info: pd.DataFrame

    def subset(self, mask: np.ndarray) -> LabelledSet:
        """Rows where ``mask``."""
        return LabelledSet(self.X[mask], self.y[mask], self.info[mask].reset_index(drop=True))


def moment_frames(t_s: np.ndarray, true_extension_um: np.ndarray,
                  fractions: tuple[float, ...] = MOMENT_FRACTIONS) -> dict[float, int]:
    """Index of the first frame whose true extension reaches ``f`` × final (median of the
    last 1 s) for each fraction (missing if never)."""
    t = np.asarray(t_s, float)
    e = np.asarray(true_extension_um, float)
    if not e.size:
        return {}
    final = float(np.median(e[t >= t[-1] - 1.0]))
    out = {}
    for f in fractions:
        hits = np.flatnonzero(e >= f * final)
        if hits.size:
            out[f] = int(hits[0])
    return out


def run_set(run_dir: Path, use_cache: bool = True) -> LabelledSet:
    """The labelled frames of one run (cached in the run folder by feature names)."""
    run_dir = Path(run_dir)
    names = feature_names()
    cache = run_dir / _CACHE
    if use_cache and cache.exists():
        with np.load(cache, allow_pickle=False) as z:
            if list(z["names"]) == names:
                info = pd.read_json(run_dir / (_CACHE + ".info.json"), orient="records")
                return LabelledSet(z["X"], z["y"].astype(str), info)
    meta = run_meta(run_dir)
    mols = pd.read_parquet(run_dir / "molecules.parquet").set_index("molecule_id")
    t_on = field_on_times(run_dir)
    Xs, ys, infos = [], [], []
    for folder in sorted((run_dir / "molecules").glob("mol_*")):
        tl = truth_labels(folder)
        if tl is None or not (folder / "trajectory.parquet").exists():
            continue
        mid = int(folder.name.split("_")[1])
        mol, traj = load_molecule(folder, meta, t_on.get(mid))
        if len(traj) < 3:
            continue
        X = molecule_features(mol)
        truth = traj[["frame", "t_s"]].merge(tl, on="frame", how="left")
        ok = truth["label"].notna().to_numpy()
        names_idx = [names.index(f"rule_is_{c}") for c in CLASSES]
        oh = X[:, names_idx]
        rule = np.where(oh.max(axis=1) > 0, np.array(CLASSES)[oh.argmax(axis=1)],
                        "unclassified")
        moments = moment_frames(truth["t_s"].to_numpy(float)[ok],
                                truth["true_extension_um"].to_numpy(float)[ok])
        moment = np.full(ok.sum(), np.nan)
        for f, k in moments.items():
            moment[k] = f
        info = pd.DataFrame({
            "run": run_dir.name, "molecule_id": mid, "frame": traj["frame"].to_numpy()[ok],
            "t_s": mol.t_s[ok], "rule": rule[ok], "moment": moment,
            "outcome": str(mols.loc[mid, "outcome"]) if mid in mols.index else "",
            "flags": str(mols.loc[mid, "flags"] or "") if mid in mols.index else "",
        })
        Xs.append(X[ok])
        ys.append(as_labels(truth["label"])[ok])
        infos.append(info)
    if Xs:
        out = LabelledSet(np.concatenate(Xs), np.concatenate(ys),
                          pd.concat(infos, ignore_index=True))
    else:
        out = LabelledSet(np.zeros((0, len(names))), np.zeros(0, str),
                          pd.DataFrame(columns=["run", "molecule_id", "frame", "t_s", "rule",
                                                "moment", "outcome", "flags"]))
    if use_cache:
        np.savez(cache, X=out.X, y=out.y.astype("U16"), names=np.array(names))
        out.info.to_json(run_dir / (_CACHE + ".info.json"), orient="records")
    return out


def combine(sets: list[LabelledSet]) -> LabelledSet:
    """Concatenate sets."""
    sets = [s for s in sets if len(s.y)]
    return LabelledSet(np.concatenate([s.X for s in sets]), np.concatenate([s.y for s in sets]),
                       pd.concat([s.info for s in sets], ignore_index=True))


def plan_runs(data: Path, split: str, condition: str | None = None) -> list[Path]:
    """Folders of the plan's finished runs of a split (and condition)."""
    plan = json.loads((data / "plan.json").read_text())
    out = []
    for r in plan:
        if r["split"] != split or (condition is not None and r["condition"] != condition):
            continue
        p = data / r["name"]
        if (p / "summary.json").exists():
            out.append(p)
    return out


# ------------------------------------------------------------------------------ metrics
def metrics(y_true: np.ndarray, y_pred: np.ndarray, proba: np.ndarray | None = None,
            classes: tuple[str, ...] = CLASSES, n_bins: int = 10) -> dict[str, Any]:
    """Exact and coarse accuracy, per-class recall, confusion counts (rows truth, columns
    prediction); with ``proba`` (columns ``classes``) the multi-class Brier score (mean over
    rows of Σ_k (p_k − 1[y = k])²) and the reliability table of the top probability."""
    yt = np.asarray(y_true, str)
    yp = np.asarray(y_pred, str)
    n = int(yt.size)
    out: dict[str, Any] = {"n": n}
    if not n:
        return out
    out["accuracy"] = float(np.mean(yt == yp))
    ct = np.array([COARSE.get(v, v) for v in yt])
    cp = np.array([COARSE.get(v, v) for v in yp])
    out["accuracy_coarse"] = float(np.mean(ct == cp))
    out["recall"] = {c: (float(np.mean(yp[yt == c] == c)) if np.any(yt == c) else None)
                     for c in classes}
    out["precision"] = {c: (float(np.mean(yt[yp == c] == c)) if np.any(yp == c) else None)
                        for c in classes}
    out["recall_coarse"] = {c: (float(np.mean(cp[ct == c] == c)) if np.any(ct == c) else None)
                            for c in COARSE_CLASSES}
    out["support"] = {c: int(np.sum(yt == c)) for c in classes}
    cols = list(classes) + sorted(set(yp) - set(classes))
    out["confusion"] = {c: {p: int(np.sum((yt == c) & (yp == p))) for p in cols}
                        for c in classes if np.any(yt == c)}
    if proba is not None:
        onehot = (yt[:, None] == np.array(classes)[None, :]).astype(float)
        out["brier"] = float(np.mean(np.sum((proba - onehot) ** 2, axis=1)))
        top = proba.max(axis=1)
        correct = np.array(classes)[proba.argmax(axis=1)] == yt
        edges = np.linspace(0.0, 1.0, n_bins + 1)
        rel = []
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            m = (top > a) & (top <= b) if a > 0 else (top >= a) & (top <= b)
            if m.any():
                rel.append({"p_lo": float(a), "p_hi": float(b), "n": int(m.sum()),
                            "mean_p": float(top[m].mean()), "accuracy": float(correct[m].mean())})
        out["reliability"] = rel
        out["ece"] = float(sum(r["n"] * abs(r["mean_p"] - r["accuracy"]) for r in rel) / n)
    return out


# ------------------------------------------------------------------------------ fitting
MODEL_RELEASE = 2
"""Release of the shipped model (its card's ``release``): 1 the first (133 features, 14
training runs), 2 with the asymmetry and intensity features, 18 runs and class weights."""

FIT_PARAMS: dict[str, Any] = {
    "learning_rate": 0.08, "max_iter": 250, "max_leaf_nodes": 31, "min_samples_leaf": 20,
    "l2_regularization": 1.0, "early_stopping": False, "random_state": 0,
}


def fit_trees(train: LabelledSet, params: dict[str, Any] | None = None) -> Any:
    """A HistGradientBoostingClassifier fitted on the set (classes in :data:`CLASSES` order
    as far as they occur); single-threaded. ``class_weight`` (in :data:`FIT_PARAMS` or
    ``params``): a weight per label (others 1), applied as sample weights."""
    from sklearn.ensemble import HistGradientBoostingClassifier
    from threadpoolctl import threadpool_limits

    kw = {**FIT_PARAMS, **(params or {})}
    weights = kw.pop("class_weight", None) or {}  # as sample weights: any subset of classes
    clf = HistGradientBoostingClassifier(**kw)
    w = np.array([float(weights.get(v, 1.0)) for v in train.y]) if weights else None
    with threadpool_limits(1):  # one core: OpenMP threads thrash on a shared machine
        clf.fit(train.X, train.y, sample_weight=w)
    return clf


def out_of_fold_scores(train: LabelledSet, n_folds: int = 3,
                       params: dict[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Raw scores (n, len(CLASSES); −50 for a class a fold never saw) of every training row
    by a model fitted without its run (folds by run), and the rows' labels (same order)."""
    from ekstretch.conformations.model import _from_arrays, export_trees

    runs = np.array(sorted(set(train.info["run"])))
    folds = np.arange(runs.size) % n_folds
    scores, ys = [], []
    for k in range(n_folds):
        test_runs = set(runs[folds == k])
        te = train.info["run"].isin(test_runs).to_numpy()
        clf = fit_trees(train.subset(~te), params)
        m = _from_arrays(export_trees(clf, feature_names()), {})
        z = np.full((int(te.sum()), len(CLASSES)), -50.0)
        raw = m.raw_scores(train.X[te])
        for j, c in enumerate(m.classes):
            z[:, CLASSES.index(c)] = raw[:, j]
        scores.append(z)
        ys.append(train.y[te])
    return np.concatenate(scores), np.concatenate(ys)


def fit_temperature(train: LabelledSet, n_folds: int = 3,
                    params: dict[str, Any] | None = None) -> float:
    """Softmax temperature minimising the log loss of out-of-fold raw scores (folds by run, so
    no run is scored by a model trained on it); 1 = the trees' own probabilities."""
    from scipy.optimize import minimize_scalar

    z, y = out_of_fold_scores(train, n_folds, params)
    idx = np.array([CLASSES.index(v) for v in y])

    def nll(log_t: float) -> float:
        zz = z / np.exp(log_t)
        zz = zz - zz.max(axis=1, keepdims=True)
        return float(np.mean(np.log(np.exp(zz).sum(axis=1)) - zz[np.arange(idx.size), idx]))

    res = minimize_scalar(nll, bounds=(np.log(0.3), np.log(10.0)), method="bounded")
    return float(np.exp(res.x))


def evaluate_model(model: Any, s: LabelledSet) -> dict[str, Any]:
    """Metrics of a :class:`~ekstretch.conformations.model.TreeModel` on a set: all frames,
    the moments, and the rule-based labels on the same rows."""
    if not len(s.y):
        return {"n": 0}
    proba = full_proba(model, s.X)
    pred = np.array(CLASSES)[proba.argmax(axis=1)]
    mom = s.info["moment"].notna().to_numpy()
    return {
        "frames": metrics(s.y, pred, proba),
        "moments": metrics(s.y[mom], pred[mom], proba[mom]),
        "rules_frames": metrics(s.y, as_labels(s.info["rule"])),
        "rules_moments": metrics(s.y[mom], as_labels(s.info["rule"])[mom]),
        "molecules": int(s.info.groupby(["run", "molecule_id"]).ngroups),
    }


def full_proba(model: Any, X: np.ndarray) -> np.ndarray:
    """Probabilities over all of :data:`CLASSES` (classes the model never saw get 0)."""
    p = model.predict_proba(X)
    out = np.zeros((p.shape[0], len(CLASSES)))
    for j, c in enumerate(model.classes):
        out[:, CLASSES.index(c)] = p[:, j]
    return out


def fit_and_save(data: Path, out: Path | None = None) -> dict[str, Any]:
    """Fit on the plan's training runs, evaluate on its test runs, save model + card."""
    from ekstretch.conformations.model import export_trees, package_model_path, save_model

    t0 = time.perf_counter()
    train_runs = plan_runs(data, "train")
    train = combine([run_set(r) for r in train_runs])
    t_feat = time.perf_counter() - t0
    clf = fit_trees(train)
    t_fit = time.perf_counter() - t0 - t_feat
    arrays = export_trees(clf, feature_names(), train.X[:2000])
    arrays["temperature"] = np.array(fit_temperature(train, params=FIT_PARAMS))
    t_cal = time.perf_counter() - t0 - t_feat - t_fit
    out = out or package_model_path()
    out.parent.mkdir(parents=True, exist_ok=True)
    from ekstretch.conformations.model import _from_arrays

    model = _from_arrays(arrays, {})
    presets = sorted({run_meta(r)["settings"]["object"]["name"] for r in train_runs})
    test = combine([run_set(r) for r in plan_runs(data, "test")])
    ev = evaluate_model(model, test)
    counts = pd.Series(train.y).value_counts().to_dict()
    card = {
        "release": MODEL_RELEASE,
        "trained_on": {"runs": [r.name for r in train_runs], "frames": int(len(train.y)),
                       "molecules": int(train.info.groupby(["run", "molecule_id"]).ngroups),
                       "presets": presets,
                       "label_counts": {str(k): int(v) for k, v in counts.items()}},
        "fit_params": FIT_PARAMS,
        "features": feature_names(),
        "classes": list(model.classes),
        "held_out": {"runs": sorted(set(test.info["run"])) if len(test.y) else [],
                     "accuracy_frames": ev.get("frames", {}).get("accuracy"),
                     "accuracy_coarse_frames": ev.get("frames", {}).get("accuracy_coarse"),
                     "accuracy_moments": ev.get("moments", {}).get("accuracy"),
                     "accuracy_coarse_moments": ev.get("moments", {}).get("accuracy_coarse"),
                     "rules_accuracy_moments": ev.get("rules_moments", {}).get("accuracy"),
                     "recall_frames": ev.get("frames", {}).get("recall"),
                     "precision_frames": ev.get("frames", {}).get("precision"),
                     "support_frames": ev.get("frames", {}).get("support")},
        "temperature": float(arrays["temperature"]),
        "held_out_brier_frames": ev.get("frames", {}).get("brier"),
        "held_out_ece_frames": ev.get("frames", {}).get("ece"),
        "feature_s": t_feat, "fit_s": t_fit, "calibration_s": t_cal,
        "command": f"python -m ekstretch.conformations.train fit --data {data}",
    }
    save_model(out, arrays, card)
    return json.loads(out.with_suffix(".json").read_text())
