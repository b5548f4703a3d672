"""The stretch run (Fig. 5): its summary.json fields and the full per-molecule analysis.

:func:`stretch_summary_fields` (summary.json; also the base of a sort run's): molecules,
throughput, clean fraction, median extension time and maximum extension, the time budget per
state (:func:`time_in_state`), the flags against the twin's truth. :func:`analyze_stretch`
(``ekstretch analyze``, the report): per molecule the trajectory aligned at field-on, final
extension, extension time (90 % of final), and the conformation classified from the intensity
profile along x at the moment the extension first reaches ``conformation_fraction`` (50 %) of
its final value (one video frame read per molecule through the dataset: the only I/O here).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import pandas as pd

from ekstretch.analysis import stretching
from ekstretch.analysis.datasets import MoleculeData, StretchDataset
from ekstretch.analysis.summary.common import FloatArray, common_fields, experiment_time_s
from ekstretch.analysis.summary.common import json_float as _f
from ekstretch.data.reader import RunData

__all__ = ["MoleculeAnalysis", "StretchSummary", "analyze_molecule", "analyze_stretch",
           "chain_conformation", "molecule_profile", "stretch_summary", "stretch_summary_fields",
           "time_in_state"]



def molecule_profile(
    image: npt.ArrayLike,
    seed_xy_px: tuple[float, float] | None = None,
    threshold_sigma: float = 5.0,
    pad_px: int = 3,
    smooth_px: float = 1.0,
) -> tuple[FloatArray, tuple[int, int, int, int]]:
    """Intensity profile along x of the molecule in an ROI image.

    The background (median) is subtracted and the molecule found as the density cluster of
    pixels above ``median + threshold_sigma × robust σ`` of a lightly smoothed copy
    (Gaussian ``smooth_px``), grown from the bright pixel nearest ``seed_xy_px`` (col, row;
    default the image centre) — the tracker's own algorithm
    (:func:`ekstretch.tracking.cluster.cluster_frame`). The cluster's bounding box, padded by
    ``pad_px`` (to hold the PSF wings), is the crop; the profile is the sum over its rows of
    the background-subtracted image, per column.

    Returns:
        ``(profile, (col0, row0, width, height))``; an empty profile when no molecule is found.
    """
    from scipy.ndimage import gaussian_filter

    from ekstretch.tracking.cluster import cluster_frame
    from ekstretch.tracking.threshold import background_stats

    img = np.asarray(image, dtype=float)
    if img.ndim != 2:
        raise ValueError("image must be 2-D")
    bg = background_stats(img)
    sub = img - bg.median
    smooth = gaussian_filter(sub, smooth_px) if smooth_px > 0 else sub
    sm_stats = background_stats(smooth)
    thr = sm_stats.median + threshold_sigma * sm_stats.sigma
    h, w = img.shape
    seed = seed_xy_px if seed_xy_px is not None else (w / 2.0, h / 2.0)
    pix = cluster_frame(smooth, thr, seed)
    if len(pix) == 0:
        return np.zeros(0), (0, 0, 0, 0)
    r0 = max(int(pix[:, 0].min()) - pad_px, 0)
    r1 = min(int(pix[:, 0].max()) + pad_px + 1, h)
    c0 = max(int(pix[:, 1].min()) - pad_px, 0)
    c1 = min(int(pix[:, 1].max()) + pad_px + 1, w)
    return sub[r0:r1, c0:c1].sum(axis=0), (c0, r0, c1 - c0, r1 - r0)


def _contour_in_window(x: FloatArray, seg_len: FloatArray, lo: float, hi: float) -> float:
    """Contour (µm) of a polyline whose segments spread their length uniformly over their
    x-projection, lying in ``lo ≤ x ≤ hi``."""
    a, b = np.minimum(x[:-1], x[1:]), np.maximum(x[:-1], x[1:])
    span = b - a
    overlap = np.clip(np.minimum(b, hi) - np.maximum(a, lo), 0.0, None)
    point = span < 1e-9
    frac = np.where(point, ((a >= lo) & (a <= hi)).astype(float),
                    overlap / np.where(point, 1.0, span))
    return float(np.dot(frac, seg_len))


def chain_conformation(
    nodes_um: npt.ArrayLike,
    contour_um: float | None = None,
    coiled_max_extension_um: float = 3.0,
    coiled_max_fraction_of_contour: float = 0.15,
    fold_min_um: float = 2.5,
    end_window_um: float = 1.5,
    min_end_excess_fraction: float = 0.05,
) -> str:
    """Ground-truth conformation of a chain from its node positions (geometric rule).

    Used to check the image-based classifier against the twin. ``nodes_um`` (N, 2|3) are the
    chain's beads in contour order; x is the stretching axis. ``contour_um`` is the chain's
    contour ``L``, shared equally by its segments (a bead-spring chain: a compressed spring
    still holds ``L/(N − 1)`` of contour, coiled below the spring's resolution); None takes
    the polyline length (a chain resolved finely enough to be straight between nodes).
    In order:

    1. ``coiled``: projected extension ``E = max x − min x`` below ``coiled_max_extension_um``
       or below ``coiled_max_fraction_of_contour × L``;
    2. ``folded``: both ends on the same side of the centre of mass in x (the paper's
       definition), or, with the chain oriented so its first end is the left one, an end lying
       at least ``fold_min_um`` inside the extent (the contour runs past it and folds back);
    3. ``kinked``: both ends at the tips but the contour runs backwards by ≥ ``fold_min_um``
       somewhere (largest drawdown of x along the contour) — a fold in the middle;
    4. ends: the contour within ``end_window_um`` of a tip minus ``end_window_um`` (what a
       straight strand would hold there) is the end's stored excess; an end is coiled when the
       excess is ≥ ``min_end_excess_fraction × L``. Both ends → ``dumbbell``, one →
       ``half-dumbbell``, none → ``extended``.
    """
    nodes = np.asarray(nodes_um, dtype=float)
    if nodes.ndim != 2 or nodes.shape[0] < 3:
        raise ValueError("nodes_um must be (N >= 3, dims)")
    x = nodes[:, 0]
    seg = np.linalg.norm(np.diff(nodes, axis=0), axis=1)
    if contour_um is not None:
        if not contour_um > 0:
            raise ValueError("contour_um must be > 0")
        seg = np.full(seg.size, contour_um / seg.size)
    contour = float(seg.sum())
    lo, hi = float(x.min()), float(x.max())
    extent = hi - lo
    if extent < coiled_max_extension_um or extent < coiled_max_fraction_of_contour * contour:
        return "coiled"
    com = float(x.mean())
    if (x[0] - com) * (x[-1] - com) > 0:
        return "folded"
    if x[0] > x[-1]:
        x, seg = x[::-1].copy(), seg[::-1].copy()
    if x[0] - lo >= fold_min_um or hi - x[-1] >= fold_min_um:
        return "folded"
    if float(np.max(np.maximum.accumulate(x) - x)) >= fold_min_um:
        return "kinked"
    w = end_window_um
    n_coiled = sum(
        _contour_in_window(x, seg, a, b) - w >= min_end_excess_fraction * contour
        for a, b in ((lo, lo + w), (hi - w, hi))
    )
    return ("extended", "half-dumbbell", "dumbbell")[n_coiled]


@dataclass(frozen=True, eq=False)
class MoleculeAnalysis:
    """One stretched molecule.

    Attributes:
        molecule_id, outcome, flags: from ``molecules.parquet``.
        t_s: time since field-on (s); extension_um, x_um: per frame (µm).
        final_extension_um, max_extension_um: median of the last 1 s; maximum.
        extension_time_s: first time the extension reaches 90 % of the final one (NaN: never).
        conformation_index: frame at which the conformation was classified (first reaching
            ``conformation_fraction`` × final; None if never or no video).
        conformation: label (None if not classified); features: its features.
        profile: the profile classified (empty if none).
        truth: ``true_*`` columns of the molecule's row (twin only).
    """

    molecule_id: int
    outcome: str
    flags: str
    t_s: FloatArray
    extension_um: FloatArray
    x_um: FloatArray
    final_extension_um: float
    max_extension_um: float
    extension_time_s: float
    conformation_index: int | None
    conformation: str | None
    features: stretching.ConformationFeatures | None = field(default=None, repr=False)
    profile: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)
    truth: dict[str, Any] = field(default_factory=dict)

    @property
    def clean(self) -> bool:
        """Fully stretched, intact and unperturbed (outcome ``stretched``, no flags)."""
        return self.outcome == "stretched" and not self.flags


def first_reach_index(t_s: FloatArray, extension_um: FloatArray, level_um: float) -> int | None:
    """First index with ``t ≥ 0`` and extension ≥ ``level_um`` (None if never)."""
    ok = (t_s >= 0) & np.isfinite(extension_um) & (extension_um >= level_um)
    idx = np.flatnonzero(ok)
    return int(idx[0]) if idx.size else None


def analyze_molecule(
    t_s: npt.ArrayLike,
    extension_um: npt.ArrayLike,
    x_um: npt.ArrayLike | None = None,
    frame_at: Any = None,
    pixel_um: float = 0.183,
    seed_px_at: Any = None,
    conformation_fraction: float = 0.5,
    extension_fraction: float = 0.9,
    molecule_id: int = 0,
    outcome: str = "stretched",
    flags: str = "",
    truth: Mapping[str, Any] | None = None,
) -> MoleculeAnalysis:
    """Extension statistics and conformation of one molecule.

    Args:
        t_s: time since field-on (s), strictly increasing; extension_um: per sample (µm).
        x_um: centre-of-mass x (µm) per sample (kept for figures).
        frame_at: callable ``index → image`` (the ROI image of that sample), or None to skip
            the conformation.
        pixel_um: pixel size of the images (µm).
        seed_px_at: callable ``index → (col, row)`` of the molecule in that image (None: image
            centre).
        conformation_fraction: classify at the first sample reaching this fraction of the
            final extension.
        extension_fraction: threshold of the extension time (0.9 = the usual definition).
    """
    t = np.asarray(t_s, dtype=float)
    ext = np.asarray(extension_um, dtype=float)
    x = np.full_like(t, np.nan) if x_um is None else np.asarray(x_um, dtype=float)
    ok = np.isfinite(ext)
    final = stretching.final_extension_um(t, ext) if ok.any() else math.nan
    etime = stretching.extension_time_s(t[ok], ext[ok], extension_fraction) \
        if ok.sum() > 3 else math.nan
    k = first_reach_index(t, ext, conformation_fraction * final) \
        if math.isfinite(final) and final > 0 else None
    label, feats, prof = None, None, np.zeros(0)
    if k is not None and frame_at is not None:
        seed = seed_px_at(k) if seed_px_at is not None else None
        prof, _ = molecule_profile(frame_at(k), seed)
        if prof.size and prof.max() > 0:
            try:
                res = stretching.classify_conformation(prof, pixel_um)
                label, feats = res.label, res.features
            except ValueError:
                label = None
    return MoleculeAnalysis(
        molecule_id=int(molecule_id), outcome=str(outcome), flags=str(flags or ""),
        t_s=t, extension_um=ext, x_um=x, final_extension_um=final,
        max_extension_um=float(np.max(ext[ok])) if ok.any() else math.nan,
        extension_time_s=etime, conformation_index=k, conformation=label, features=feats,
        profile=prof, truth=dict(truth or {}),
    )


@dataclass(frozen=True, eq=False)
class StretchSummary:
    """A stretch run (Fig. 5).

    Attributes:
        molecules: per recorded molecule, in recording order.
        n_in_table: rows of ``molecules.parquet`` (incl. molecules without a recording).
        extension_time_histogram: of the clean molecules' extension times (s).
        run_duration_s: span from the first field-on to the last one (s; NaN for < 2).
        conformation_fraction: where the conformation was classified.
    """

    molecules: tuple[MoleculeAnalysis, ...]
    n_in_table: int
    extension_time_histogram: stretching.Histogram
    run_duration_s: float
    conformation_fraction: float
    t_start_s: tuple[float, ...] = ()

    @property
    def clean(self) -> tuple[MoleculeAnalysis, ...]:
        """Molecules fully stretched, intact and unperturbed."""
        return tuple(m for m in self.molecules if m.clean)

    def conformation_counts(self, clean_only: bool = True) -> dict[str, int]:
        """Counts per label (all labels of the classifier, plus ``unclassified``)."""
        mols = self.clean if clean_only else self.molecules
        counts: dict[str, int] = {c: 0 for c in stretching.CONFORMATIONS}
        counts["unclassified"] = 0
        for m in mols:
            counts[m.conformation or "unclassified"] += 1
        return counts

    def to_dict(self) -> dict[str, Any]:
        """Flat numbers (units in the keys)."""
        clean = self.clean
        et = np.array([m.extension_time_s for m in clean], dtype=float)
        fe = np.array([m.final_extension_um for m in clean], dtype=float)
        outcomes: dict[str, int] = {}
        for m in self.molecules:
            outcomes[m.outcome] = outcomes.get(m.outcome, 0) + 1
        done = [m for m in self.molecules if m.outcome == "stretched"]
        n_done = len(done)
        me = np.array([m.max_extension_um for m in done], dtype=float)
        out: dict[str, Any] = {
            "kind": "stretch",
            "molecules_in_table": self.n_in_table,
            "molecules_recorded": len(self.molecules),
            "molecules_clean": len(clean),
            "intact_unperturbed_fraction": _f(len(clean) / n_done) if n_done else None,
            "outcomes": outcomes,
            "median_extension_time_s": _f(np.nanmedian(et)) if np.isfinite(et).any() else None,
            "mean_extension_time_s": _f(np.nanmean(et)) if np.isfinite(et).any() else None,
            "extension_time_never_reached": int((~np.isfinite(et)).sum()),
            "median_final_extension_um": _f(np.nanmedian(fe)) if np.isfinite(fe).any()
            else None,
            "median_max_extension_um": _f(np.nanmedian(me)) if np.isfinite(me).any()
            else None,
            "run_duration_s": _f(self.run_duration_s),
            "seconds_per_molecule": _f(self.run_duration_s / (len(self.molecules) - 1))
            if len(self.molecules) > 1 else None,
            "conformation_fraction": self.conformation_fraction,
            "conformation_counts": self.conformation_counts(clean_only=True),
            "conformation_counts_all": self.conformation_counts(clean_only=False),
        }
        by_label: dict[str, float | None] = {}
        for label in stretching.CONFORMATIONS:
            v = [m.extension_time_s for m in clean if m.conformation == label]
            v = [x for x in v if math.isfinite(x)]
            by_label[label] = _f(np.median(v)) if v else None
        out["median_extension_time_by_conformation_s"] = by_label
        out.update(_truth_checks(self.molecules))
        return out


def _truth_checks(mols: Sequence[MoleculeAnalysis]) -> dict[str, Any]:
    """Flags against the twin's ground truth (``true_broken``, ``true_perturbed``)."""
    out: dict[str, Any] = {}
    for name, col in (("broken", "true_broken"), ("perturbed", "true_perturbed")):
        pairs = [(name in m.flags.split(","), bool(m.truth[col])) for m in mols
                 if col in m.truth and m.truth[col] is not None
                 and not (isinstance(m.truth[col], float) and math.isnan(m.truth[col]))]
        if pairs:
            out[f"{name}_true_count"] = sum(t for _, t in pairs)
            out[f"{name}_flagged_count"] = sum(f for f, _ in pairs)
            out[f"{name}_flag_agreement"] = _f(sum(f == t for f, t in pairs) / len(pairs))
    return out


def stretch_summary(
    molecules: Sequence[MoleculeAnalysis],
    n_in_table: int | None = None,
    t_start_s: Sequence[float] = (),
    conformation_fraction: float = 0.5,
) -> StretchSummary:
    """Combine per-molecule analyses (extension-time histogram over the clean molecules)."""
    clean_times = [m.extension_time_s for m in molecules if m.clean]
    hist = stretching.histogram(clean_times, bins="auto") if any(
        math.isfinite(v) for v in clean_times) else stretching.histogram([], bins=1)
    ts = np.array([v for v in t_start_s if math.isfinite(v)], dtype=float)
    duration = float(ts.max() - ts.min()) if ts.size > 1 else math.nan
    return StretchSummary(
        molecules=tuple(molecules),
        n_in_table=len(molecules) if n_in_table is None else int(n_in_table),
        extension_time_histogram=hist,
        run_duration_s=duration,
        conformation_fraction=float(conformation_fraction),
        t_start_s=tuple(float(v) for v in t_start_s),
    )


def _seed_function(ds: StretchDataset, traj: Any) -> Any:
    """index → (col, row) of the molecule in its ROI image, from x/y and the calibration."""
    if ds.stagnation_px is None or not {"roi_x0_px", "roi_y0_px", "y_um"} <= set(traj.columns):
        return None
    sx, sy = ds.stagnation_px
    x = traj["x_um"].to_numpy(float)
    y = traj["y_um"].to_numpy(float)
    x0 = traj["roi_x0_px"].to_numpy(float)
    y0 = traj["roi_y0_px"].to_numpy(float)

    def seed(k: int) -> tuple[float, float] | None:
        if not (math.isfinite(x[k]) and math.isfinite(y[k])):
            return None
        return (sx + x[k] / ds.pixel_um - x0[k], sy + y[k] / ds.pixel_um - y0[k])

    return seed


AFTER_STRETCH_STATES = ("relax", "move", "release")
"""States recorded after the stretch (the relaxation with the field off, a sort's move): not
part of the stretching trajectory the extension statistics are about."""


def _analyze_loaded(ds: StretchDataset, m: MoleculeData, conformation_fraction: float,
                    classify: bool) -> MoleculeAnalysis:
    traj = m.trajectory.sort_values("t_s")
    if "state" in traj.columns:  # the frames up to the end of the stretch (a prefix: the
        after = np.flatnonzero(traj["state"].isin(AFTER_STRETCH_STATES).to_numpy())
        if after.size:  # video frame k stays the trajectory's row k)
            traj = traj.iloc[: int(after[0])]
    t_abs = traj["t_s"].to_numpy(float)
    t_on = m.row.get("t_start_s")
    if t_on is None or not math.isfinite(float(t_on)):
        phase = traj["state"].to_numpy() if "state" in traj.columns else np.array(["stretch"])
        t_on = t_abs[int(np.flatnonzero(phase == "stretch")[0])] if (phase == "stretch").any() \
            else t_abs[0]
    t = t_abs - float(t_on)
    n_frames = len(traj)
    frame_at = None
    if classify and m.video_path.exists():
        def frame_at(k: int) -> np.ndarray:
            return m.frames([int(k)])[0]
    truth = {k: v for k, v in m.row.items() if str(k).startswith("true_")}
    flags = m.row.get("flags")
    return analyze_molecule(
        t, traj["extension_um"].to_numpy(float), traj["x_um"].to_numpy(float),
        frame_at=frame_at if n_frames else None, pixel_um=ds.pixel_um,
        seed_px_at=_seed_function(ds, traj.reset_index(drop=True)),
        conformation_fraction=conformation_fraction, molecule_id=m.molecule_id,
        outcome=str(m.row.get("outcome", "stretched")),
        flags=flags if isinstance(flags, str) else "",
        truth=truth,
    )


def analyze_stretch(
    ds: StretchDataset,
    conformation_fraction: float = 0.5,
    classify: bool = True,
    progress: bool = True,
) -> StretchSummary:
    """Analyse every recorded molecule of a stretch run (one video frame read per molecule).

    Args:
        ds: the loaded run.
        conformation_fraction: classify when the extension first reaches this fraction of
            its final value.
        classify: read the videos and classify conformations.
        progress: tqdm bar over the molecules.
    """
    mols = [_analyze_loaded(ds, m, conformation_fraction, classify)
            for m in ds.iter_molecules(progress)]
    t_start: np.ndarray | list[float] = (ds.molecules["t_start_s"].to_numpy(float)
                                         if "t_start_s" in ds.molecules else [])
    return stretch_summary(mols, len(ds.molecules), list(t_start), conformation_fraction)


def stretch_summary_fields(run: RunData, elapsed_s: float | None = None) -> dict[str, Any]:
    """summary.json of a stretch (or sort) run, from molecules.parquet and the event log."""
    out = common_fields(run)
    df = run.molecules
    plan = run.meta.get("plan") or {}
    if elapsed_s is None:
        elapsed_s = experiment_time_s(run)
    done = df[df["outcome"] == "stretched"] if len(df) else df
    if run.run_kind == "sort" and len(df):
        done = df[df["outcome"].isin(["sorted", "move_timeout", "unsorted"])]
    n = int(len(done))
    flags = done["flags"].fillna("") if n else pd.Series(dtype=str)
    clean = done[flags == ""] if n else done
    t_end = np.sort(done["t_end_s"].to_numpy(float)) if n else np.array([])
    out.update(
        molecules=n,
        molecules_recorded=int(len(df)),
        elapsed_s=float(elapsed_s),
        molecules_per_hour=_f(n / (elapsed_s / 3600.0)) if elapsed_s > 0 else None,
        intact_unperturbed_fraction=_f(len(clean) / n) if n else None,
        median_extension_time_s=_f(np.nanmedian(done["extension_time_s"].to_numpy(float)))
        if n and done["extension_time_s"].notna().any() else None,
        median_max_extension_um=_f(np.nanmedian(done["max_extension_um"].to_numpy(float)))
        if n and done["max_extension_um"].notna().any() else None,
        time_to_10_molecules_s=_f(t_end[9]) if n >= 10 else None,
        outcomes={str(k): int(v) for k, v in df["outcome"].value_counts().items()}
        if len(df) else {},
        screened_out=int(len([d for d in run.of_kind("transition")
                              if str(d.get("reason", "")).startswith("screened out")])),
        search_voltage_V=_f(plan.get("search_V")), stretch_voltage_V=_f(plan.get("stretch_V")),
        gain_V_per_um=_f(plan.get("gain_V_per_um")), equilibrate_s=_f(plan.get("equilibrate_s")),
        relax_s=_f(plan.get("relax_s", (plan.get("sort") or {}).get("relax_s"))),
        duration_s=_f(plan.get("duration_s")),
    )
    # the flow while stretching: ε̇ = calibrated strain rate per volt × Vs; Wi = ε̇·τ with the
    # object's longest relaxation time τ (its settings; None for beads and for a sort
    # mixture, which has one τ per preset)
    cal = run.meta.get("calibration") or {}
    strain = _f(float(cal.get("strain_rate_per_s_per_V", math.nan))
                * float(plan.get("stretch_V", math.nan)))
    tau = _f((run.settings.get("object") or {}).get("relaxation_time_s"))
    out.update(strain_rate_per_s=strain,
               weissenberg_number=strain * tau if strain is not None and tau
               and run.run_kind == "stretch" else None)
    out.update(time_in_state(run, n))
    if "true_broken" in df.columns and n:
        out.update(_flag_scores(done))
    return out


def time_in_state(run: RunData, n_molecules: int) -> dict[str, Any]:
    """``time_in_state_s``: per state, the total time (``total_s``, from each transition into
    the state to the next transition or the session's stop), the mean per finished molecule
    (``per_molecule_s`` = total / molecules: the time budget of one molecule, failures
    included), the number of times the state was entered (``visits``) and the mean time of
    one visit (``per_visit_s``)."""
    tr = [d for d in run.events if d["doc"] in ("transition", "stop")]
    total: dict[str, float] = {}
    visits: dict[str, int] = {}
    for a, b in zip(tr, tr[1:], strict=False):
        if a["doc"] != "transition":
            continue
        st = a["to_state"]
        total[st] = total.get(st, 0.0) + max(float(b["t_s"]) - float(a["t_s"]), 0.0)
        visits[st] = visits.get(st, 0) + 1
    return {"time_in_state_s": {k: {"total_s": v, "per_molecule_s": (v / n_molecules
                                                                        if n_molecules
                                                                        else None),
                                    "visits": visits[k], "per_visit_s": v / visits[k]}
                                for k, v in total.items()}}


def _flag_scores(done: pd.DataFrame) -> dict[str, Any]:
    """Precision and recall of the data-derived flags against the twin's ground truth."""
    out: dict[str, Any] = {}
    flags = done["flags"].fillna("")
    for name, truth_col in (("broken", "true_broken"), ("perturbed", "true_perturbed")):
        if truth_col not in done:
            continue
        pred = flags.str.contains(name).to_numpy()
        true = done[truth_col].astype("boolean").fillna(False).astype(bool).to_numpy()
        tp = int(np.sum(pred & true))
        out[f"{name}_flag_precision"] = _f(tp / pred.sum()) if pred.sum() else None
        out[f"{name}_flag_recall"] = _f(tp / true.sum()) if true.sum() else None
        out[f"{name}_true_count"] = int(true.sum())
    return out
