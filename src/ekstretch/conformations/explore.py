"""Unsupervised view of a run's stretching dynamics: clusters nobody defined.

Each molecule is described by what it did, not by a class: its extension-time curve (tracked
extension over the final one, on a common grid of times since field-on) and, optionally, the
kymograph of its shape (the mirror-canonical normalised profile of
:mod:`ekstretch.conformations.features`, averaged over the same time bins). The descriptors
are standardised, projected by PCA (SVD) and grouped by k-means (numpy, k-means++ starts; k
given, or the k in 2…6 of best silhouette). Pure functions of arrays (:func:`cluster_dynamics`)
and a matplotlib figure (:func:`figure_dynamics`); :func:`run_dynamics` reads a run folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pandas as pd


@dataclass(frozen=True)
class DynamicsClusters:
    """Result of :func:`cluster_dynamics`.

    Attributes:
        scores: (n, 2) first two principal components of the standardised descriptors.
        explained: (2,) fraction of the variance they explain.
        labels: (n,) cluster of each molecule (0 … k − 1, by decreasing size).
        k: number of clusters; silhouette: its mean silhouette (NaN for k = 1).
        centroid_curves: (k, n_t) mean extension curve of each cluster.
    """

    scores: np.ndarray
    explained: np.ndarray
    labels: np.ndarray
    k: int
    silhouette: float
    centroid_curves: np.ndarray


def resample_curve(t_s: npt.ArrayLike, values: npt.ArrayLike, t_grid: npt.ArrayLike
                   ) -> np.ndarray:
    """Values on ``t_grid`` (linear interpolation of the finite samples; held constant
    beyond the last one, NaN if there is none)."""
    t = np.asarray(t_s, float)
    v = np.asarray(values, float)
    ok = np.isfinite(t) & np.isfinite(v)
    if not ok.any():
        return np.full(np.size(t_grid), np.nan)
    return np.interp(np.asarray(t_grid, float), t[ok], v[ok])


def kmeans(P: npt.ArrayLike, k: int, seed: int = 0, n_init: int = 10, n_iter: int = 100
           ) -> np.ndarray:
    """Lloyd's k-means with k-means++ starts (``n_init`` seeded restarts, the lowest
    within-cluster sum of squares wins); returns the cluster of each row."""
    X = np.asarray(P, float)
    n = X.shape[0]
    rng = np.random.default_rng(seed)
    best, best_sse = np.zeros(n, int), np.inf
    for _ in range(n_init):
        cent = [X[rng.integers(n)]]
        for _ in range(1, k):
            d2 = np.min(((X[:, None, :] - np.array(cent)[None]) ** 2).sum(-1), axis=1)
            cent.append(X[rng.choice(n, p=d2 / d2.sum())] if d2.sum() > 0 else X[rng.integers(n)])
        C = np.array(cent)
        lab = np.zeros(n, int)
        for _ in range(n_iter):
            lab_new = ((X[:, None, :] - C[None]) ** 2).sum(-1).argmin(axis=1)
            if np.array_equal(lab_new, lab) and _ > 0:
                break
            lab = lab_new
            C = np.array([X[lab == j].mean(axis=0) if np.any(lab == j) else C[j]
                          for j in range(k)])
        sse = float(((X - C[lab]) ** 2).sum())
        if sse < best_sse:
            best, best_sse = lab, sse
    return best


def silhouette(P: npt.ArrayLike, labels: npt.ArrayLike) -> float:
    """Mean silhouette (Rousseeuw 1987) with Euclidean distances; 0 for singleton clusters."""
    X = np.asarray(P, float)
    lab = np.asarray(labels)
    D = np.sqrt(((X[:, None, :] - X[None]) ** 2).sum(-1))
    ks = np.unique(lab)
    s = np.zeros(X.shape[0])
    for i in range(X.shape[0]):
        own = lab == lab[i]
        if own.sum() <= 1:
            continue
        a = D[i, own].sum() / (own.sum() - 1)
        b = min(D[i, lab == k].mean() for k in ks if k != lab[i])
        s[i] = (b - a) / max(a, b) if max(a, b) > 0 else 0.0
    return float(s.mean())


def cluster_dynamics(curves: npt.ArrayLike, shapes: npt.ArrayLike | None = None,
                     k: int | None = None, seed: int = 0) -> DynamicsClusters:
    """PCA + k-means of molecules' dynamics.

    Args:
        curves: (n, n_t) extension curves (e.g. extension / final on a time grid).
        shapes: optional (n, m) further descriptors (e.g. the flattened shape kymograph).
        k: clusters; None → best silhouette for k = 2 … min(6, n − 1).
        seed: k-means seed.
    """
    c = np.asarray(curves, float)
    if c.ndim != 2 or c.shape[0] < 2:
        raise ValueError("curves must be (n >= 2, n_t)")
    D = c if shapes is None else np.column_stack([c, np.asarray(shapes, float)])
    D = np.where(np.isfinite(D), D, np.nanmean(np.where(np.isfinite(D), D, np.nan), axis=0))
    D = np.nan_to_num(D)
    sd = D.std(axis=0)
    Z = (D - D.mean(axis=0)) / np.where(sd > 0, sd, 1.0)
    u, s, vt = np.linalg.svd(Z, full_matrices=False)
    var = s ** 2
    explained = var[:2] / var.sum() if var.sum() > 0 else np.zeros(2)
    scores = u[:, :2] * s[:2]
    if scores.shape[1] < 2:
        scores = np.column_stack([scores, np.zeros(len(scores))])
        explained = np.concatenate([explained, [0.0]])
    n = Z.shape[0]
    n_comp = int(min(10, Z.shape[1], n))
    P = u[:, :n_comp] * s[:n_comp]
    candidates = [k] if k is not None else list(range(2, max(3, min(6, n - 1) + 1)))
    best = None
    for kk in candidates:
        kk = int(min(kk, n))
        lab = kmeans(P, kk, seed)
        sil = silhouette(P, lab) if 1 < len(set(lab)) < n else float("nan")
        if best is None or (np.isfinite(sil) and not sil <= best[1]):
            best = (lab, sil, kk)
    assert best is not None  # candidates is never empty
    lab, sil, kk = best
    order = np.argsort(-np.bincount(lab, minlength=kk), kind="stable")
    remap = np.empty(kk, int)
    remap[order] = np.arange(kk)
    lab = remap[lab]
    cent = np.stack([np.nanmean(c[lab == j], axis=0) for j in range(kk)])
    return DynamicsClusters(scores, np.asarray(explained[:2]), lab, kk, sil, cent)


def run_dynamics(run_dir: str | Path, t_max_s: float = 8.0, n_t: int = 33,
                 with_shapes: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                     np.ndarray | None]:
    """A run's descriptors: ``(molecule_ids, t_grid, curves, shapes)``; curves are the tracked
    extension over its final value (median of the last 1 s) on ``t_grid`` (0 … t_max_s);
    shapes (with_shapes) the mean normalised profile bins in 4 time bins, flattened."""
    from ekstretch.conformations.features import (
        N_BINS,
        field_on_times,
        load_molecule,
        molecule_features,
        run_meta,
    )

    run_dir = Path(run_dir)
    meta = run_meta(run_dir)
    starts = field_on_times(run_dir)
    t_grid = np.linspace(0.0, t_max_s, n_t)
    ids, curves, shapes = [], [], []
    for folder in sorted((run_dir / "molecules").glob("mol_*")):
        if not (folder / "trajectory.parquet").exists():
            continue
        mid = int(folder.name.split("_")[1])
        t_on = starts.get(mid)
        if with_shapes:
            mol, traj = load_molecule(folder, meta, t_on)
            t, ext = mol.t_s, mol.extension_um
        else:
            traj = pd.read_parquet(folder / "trajectory.parquet")
            t = traj["t_s"].to_numpy(float)
            t = t - (t_on if t_on is not None and np.isfinite(t_on) else t[0])
            ext = traj["extension_um"].to_numpy(float)
        if len(t) < 3 or not np.any(np.isfinite(ext)):
            continue
        last = (t >= t[-1] - 1.0) & np.isfinite(ext)
        final = float(np.median(ext[last])) if last.any() else float(np.nanmax(ext))
        ids.append(mid)
        curves.append(resample_curve(t, ext / (final if final > 0 else 1.0), t_grid))
        if with_shapes:
            X = molecule_features(mol)[:, :N_BINS]
            edges = np.linspace(0.0, t_max_s, 5)
            row = []
            for a, b in zip(edges[:-1], edges[1:], strict=True):
                m = (t >= a) & (t < b) & np.isfinite(X).all(axis=1)
                row.append(X[m].mean(axis=0) if m.any() else
                           (X[np.isfinite(X).all(axis=1)][-1:].mean(axis=0)
                            if np.isfinite(X).all(axis=1).any() else np.zeros(N_BINS)))
            shapes.append(np.concatenate(row))
    return (np.array(ids, int), t_grid, np.array(curves).reshape(len(ids), n_t),
            np.array(shapes) if with_shapes and shapes else None)


def figure_dynamics(t_grid: npt.ArrayLike, curves: npt.ArrayLike, result: DynamicsClusters,
                    title: str = "Stretching dynamics, unsupervised"):
    """Matplotlib Figure (no pyplot): PCA scatter by cluster, and each cluster's extension
    curves (thin) with their mean (thick)."""
    from matplotlib.figure import Figure

    c = np.asarray(curves, float)
    t = np.asarray(t_grid, float)
    fig = Figure(figsize=(9.0, 3.6), layout="constrained")
    a1, a2 = fig.subplots(1, 2)
    colors = [f"C{j % 10}" for j in range(result.k)]
    for j in range(result.k):
        m = result.labels == j
        a1.scatter(result.scores[m, 0], result.scores[m, 1], s=18, color=colors[j],
                   label=f"cluster {j + 1} ({int(m.sum())})")
        for row in c[m]:
            a2.plot(t, row, color=colors[j], lw=0.6, alpha=0.35)
        a2.plot(t, result.centroid_curves[j], color=colors[j], lw=2.2)
    a1.set_xlabel(f"PC1 ({result.explained[0]:.0%})")
    a1.set_ylabel(f"PC2 ({result.explained[1]:.0%})")
    a1.legend(fontsize=7, frameon=False)
    a2.set_xlabel("time since field-on (s)")
    a2.set_ylabel("extension / final")
    sil = "" if not np.isfinite(result.silhouette) else f", silhouette {result.silhouette:.2f}"
    fig.suptitle(f"{title} (k = {result.k}{sil})", fontsize=10)
    return fig
