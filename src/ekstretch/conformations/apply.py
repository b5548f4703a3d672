"""Label a stretch run's molecules with the shipped model (``ekstretch classify``).

Per molecule, every recorded frame gets the model's label and class probabilities, plus the
rule-based label (:func:`ekstretch.analysis.stretching.classify_conformation`, the baseline).
The molecule's conformation is the label at the frame where the *tracked* extension first
reaches ``fraction`` (0.5) of its final value (median over the last 1 s) — the moment the
analysis classifies (docs/analysis.md, Stretch) — and its dominant one the most frequent label
among the frames that are not ``coiled``.

Written into the dataset::

    molecules/mol_NNNNN/conformations.parquet   frame, t_s, label, probability, p_<class>…,
                                                coarse, rule_label[, true_label]
    conformations.parquet                       one row per molecule: molecule_id,
                                                conformation, conformation_probability,
                                                conformation_frame, conformation_t_s,
                                                dominant_conformation, frames_<class>…,
                                                rule_conformation[, true_conformation]

When the twin's truth is there (``truth_chain.parquet``, recorded by a twin run; labels by
:mod:`ekstretch.conformations.truth`) the accuracy against it is computed too.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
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
from ekstretch.conformations.fit import full_proba, metrics
from ekstretch.conformations.labels import CLASSES, COARSE, as_labels
from ekstretch.conformations.model import TreeModel, load_model
from ekstretch.conformations.truth import truth_labels
from ekstretch.data.zarr_video import video_path

PER_MOLECULE = "conformations.parquet"


class ClassifyError(ValueError):
    """The folder is not a stretch dataset with recorded molecules."""


@dataclass
class MoleculeLabels:
    """One molecule's per-frame labels and its summary row."""

    molecule_id: int
    frames: pd.DataFrame
    row: dict[str, Any]


@dataclass
class RunLabels:
    """Labels of a run; ``truth`` metrics when the twin's truth was found."""

    molecules: list[MoleculeLabels] = field(default_factory=list)
    truth: dict[str, Any] | None = None
    preset: str = ""

    def table(self) -> pd.DataFrame:
        """The per-run table (one row per molecule)."""
        return pd.DataFrame([m.row for m in self.molecules])


def conformation_moment(t_s: np.ndarray, extension_um: np.ndarray, fraction: float = 0.5
                        ) -> int | None:
    """First frame whose extension (NaN: not tracked) reaches ``fraction`` × the final one
    (median over the last 1 s); None if never."""
    t = np.asarray(t_s, float)
    e = np.asarray(extension_um, float)
    good = np.isfinite(e)
    if not good.any():
        return None
    final = float(np.nanmedian(e[(t >= t[-1] - 1.0) & good])) if np.any(
        (t >= t[-1] - 1.0) & good) else float(np.nanmax(e))
    hits = np.flatnonzero(good & (e >= fraction * final))
    return int(hits[0]) if hits.size else None


def label_molecule(model: TreeModel, folder: Path, meta: dict[str, Any],
                   t_start_s: float | None = None, fraction: float = 0.5) -> MoleculeLabels:
    """Per-frame labels and the summary row of one molecule folder."""
    mid = int(folder.name.split("_")[1])
    mol, traj = load_molecule(folder, meta, t_start_s)
    X = molecule_features(mol)
    proba = full_proba(model, X)
    names = feature_names()
    oh = X[:, [names.index(f"rule_is_{c}") for c in CLASSES]]
    rule = np.where(oh.max(axis=1) > 0, np.array(CLASSES)[oh.argmax(axis=1)], "unclassified")
    lab = np.array(CLASSES)[proba.argmax(axis=1)]
    df = pd.DataFrame({"frame": traj["frame"].to_numpy(), "t_s": mol.t_s, "label": lab,
                       "probability": proba.max(axis=1)})
    for j, c in enumerate(CLASSES):
        df[f"p_{c}"] = proba[:, j]
    df["coarse"] = [COARSE[v] for v in lab]
    df["rule_label"] = rule
    truth = truth_labels(folder)
    if truth is not None:
        tl = truth[["frame", "label"]].rename(columns={"label": "true_label"})
        df = df.merge(tl, on="frame", how="left")
    k = conformation_moment(mol.t_s, mol.extension_um, fraction)
    counts = df["label"].value_counts()
    stretched = df.loc[df["label"] != "coiled", "label"]
    row: dict[str, Any] = {
        "molecule_id": mid,
        "conformation": str(lab[k]) if k is not None else None,
        "conformation_probability": float(proba[k].max()) if k is not None else math.nan,
        "conformation_frame": int(df["frame"].iloc[k]) if k is not None else -1,
        "conformation_t_s": float(mol.t_s[k]) if k is not None else math.nan,
        "dominant_conformation": str(stretched.mode().iloc[0]) if len(stretched) else "coiled",
        "rule_conformation": str(rule[k]) if k is not None else None,
        "n_frames": int(len(df)),
    }
    for c in CLASSES:
        row[f"frames_{c}"] = int(counts.get(c, 0))
    if "true_label" in df.columns:
        tv = df["true_label"].iloc[k] if k is not None else None
        row["true_conformation"] = None if tv is None or pd.isna(tv) else str(tv)
    return MoleculeLabels(mid, df, row)


def classify_run(run_dir: str | Path, model: TreeModel | None = None, fraction: float = 0.5,
                 write: bool = True) -> RunLabels:
    """Label every recorded molecule of a stretch (or sort) run; write the tables (``write``).

    Raises:
        ClassifyError: no run.json, or no recorded molecule.
    """
    run_dir = Path(run_dir)
    try:
        meta = run_meta(run_dir)
    except (OSError, ValueError) as exc:
        raise ClassifyError(f"{run_dir}: not a run folder (run.json: {exc})") from None
    kind = meta.get("run_kind", meta.get("protocol"))
    if kind not in ("stretch", "sort"):
        raise ClassifyError(f"{run_dir}: a {kind!r} run; classify needs a stretch or sort run")
    model = model or load_model()
    t_on = field_on_times(run_dir)
    out = RunLabels(preset=str(meta.get("settings", {}).get("object", {}).get("name", "")))
    folders = [f for f in sorted((run_dir / "molecules").glob("mol_*"))
               if (f / "trajectory.parquet").exists() and video_path(f) is not None]
    if not folders:
        raise ClassifyError(f"{run_dir}: no recorded molecule (molecules/mol_*/ with a "
                            "trajectory and a video)")
    for folder in folders:
        mid = int(folder.name.split("_")[1])
        ml = label_molecule(model, folder, meta, t_on.get(mid), fraction)
        out.molecules.append(ml)
        if write:
            _atomic_parquet(ml.frames, folder / PER_MOLECULE)
    if write:
        _atomic_parquet(out.table(), run_dir / PER_MOLECULE)
    out.truth = truth_metrics(out)
    return out


def truth_metrics(labels: RunLabels) -> dict[str, Any] | None:
    """Accuracy of the model and of the rules against the twin's truth (None without it):
    every frame with a true label, and the molecules at their conformation moment."""
    frames = [m.frames for m in labels.molecules if "true_label" in m.frames.columns]
    if not frames:
        return None
    df = pd.concat(frames, ignore_index=True)
    df = df[df["true_label"].notna()]
    proba = df[[f"p_{c}" for c in CLASSES]].to_numpy()
    fr = metrics(as_labels(df["true_label"]), as_labels(df["label"]), proba)
    rules = metrics(as_labels(df["true_label"]), as_labels(df["rule_label"]))
    rows = [m.row for m in labels.molecules if m.row.get("true_conformation")]
    mol_true = np.array([r["true_conformation"] for r in rows], str)
    mol_pred = np.array([r["conformation"] for r in rows], str)
    mol_rule = np.array([r["rule_conformation"] for r in rows], str)
    mm = metrics(mol_true, mol_pred)
    mr = metrics(mol_true, mol_rule)
    return {
        "frames": int(fr["n"]), "accuracy": fr.get("accuracy"),
        "accuracy_coarse": fr.get("accuracy_coarse"), "brier": fr.get("brier"),
        "rules_accuracy": rules.get("accuracy"),
        "rules_accuracy_coarse": rules.get("accuracy_coarse"),
        "molecules": int(mm["n"]), "accuracy_molecules": mm.get("accuracy"),
        "rules_accuracy_molecules": mr.get("accuracy"),
        "recall": fr.get("recall"), "confusion": fr.get("confusion"),
    }


def _atomic_parquet(df: pd.DataFrame, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    df.to_parquet(tmp, index=False)
    os.replace(tmp, path)


def summary_dict(labels: RunLabels, model: TreeModel) -> dict[str, Any]:
    """The JSON ``ekstretch classify --json`` prints (null for missing numbers)."""
    table = labels.table()
    counts = table["conformation"].value_counts(dropna=True).to_dict() if len(table) else {}
    out: dict[str, Any] = {
        "molecules_labelled": int(len(table)),
        "frames_labelled": int(sum(len(m.frames) for m in labels.molecules)),
        "conformation_counts": {str(k): int(v) for k, v in counts.items()},
        "molecules": [{"molecule_id": int(r["molecule_id"]), "conformation": r["conformation"],
                       "probability": r["conformation_probability"],
                       "dominant": r["dominant_conformation"]}
                      for r in table.to_dict("records")],
        "model": {"version": model.card.get("version"), "release": model.card.get("release"),
                  "sha256": str(model.card.get("sha256", ""))[:16],
                  "trained_frames": model.card.get("trained_on", {}).get("frames")},
        "truth": labels.truth is not None,
        "warnings": [],
    }
    trained = model.card.get("trained_on", {}).get("presets")
    if trained and labels.preset not in trained:
        out["warnings"].append(f"the model was trained on {', '.join(trained)} runs only; "
                               f"labels of this {labels.preset or 'unknown'} run are "
                               "unvalidated")
    if labels.truth is not None:
        out.update(labels.truth)
    return json.loads(json.dumps(out, default=_clean), parse_constant=lambda c: None)


def _clean(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)
