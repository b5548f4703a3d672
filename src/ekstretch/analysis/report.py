"""One self-contained HTML report of a run, reproducing the paper's figures for what it holds.

Figures are embedded as base64 PNG (``data:`` URIs) and the style is inline, so the file has no
external references and opens offline in any browser. Sections by dataset kind:

* trap / table — x, y trajectories (trapped black, not trapped red), displacement histograms
  with Gaussian fits, stiffness and confinement numbers (Fig. 3);
* sweep — σ_x, σ_y vs gain, PSDs with the delayed-oscillator fits, γ_eff vs gain with its line
  and x-intercept (Fig. 4);
* stretch — the first ten molecules in series, all aligned trajectories, the extension-time
  histogram, example dumbbell/folded trajectories and snapshots from their videos (Fig. 5);
  a sorting section (Fig. 6: per-molecule x and extension) when ``molecules.parquet`` has a
  ``class`` (sort protocol) or ``sort_class`` column.

Every report starts with a summary table of the numbers of
:meth:`ekstretch.analysis.summary.TrapSummary.to_dict` (and the sweep / stretch equivalents).
"""

from __future__ import annotations

import base64
import html
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ekstretch import __version__
from ekstretch.analysis import figures
from ekstretch.analysis.datasets import (
    Dataset,
    StretchDataset,
    SweepDataset,
    TableDataset,
    TrapDataset,
)
from ekstretch.analysis.summary import (
    MoleculeAnalysis,
    StretchSummary,
    SweepSummary,
    TrapSummary,
)

__all__ = ["SORT_COLUMNS", "build_report", "pick_examples", "render_html"]

SORT_COLUMNS = ("class", "sort_class")
"""Columns of molecules.parquet whose presence marks a sorting run (the sort protocol writes
``class`` and ``side``)."""

_STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;
max-width:1100px;color:#222;line-height:1.4;padding:0 1em}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;
margin-top:2em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}
td,th{border:1px solid #ddd;padding:.2em .6em;text-align:right}
th{background:#f4f4f4}td.k{text-align:left;font-family:monospace}
figure{display:inline-block;margin:.5em 1em .5em 0;vertical-align:top}
figcaption{font-size:.8em;color:#555;max-width:640px}
img{max-width:100%}.note{color:#555;font-size:.85em}
"""


def _png_figure(fig: Any, caption: str, fig_id: str) -> str:
    data = base64.b64encode(figures.to_png(fig)).decode("ascii")
    return (f'<figure id="{html.escape(fig_id)}"><img alt="{html.escape(fig_id)}" '
            f'src="data:image/png;base64,{data}"><figcaption>{html.escape(caption)}'
            "</figcaption></figure>")


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items())
    return html.escape(str(v))


def _kv_table(d: dict[str, Any], skip: Sequence[str] = ()) -> str:
    rows = "".join(f'<tr><td class="k">{html.escape(k)}</td><td>{_fmt(v)}</td></tr>'
                   for k, v in d.items() if k not in skip)
    return f'<table class="summary"><tr><th>quantity</th><th>value</th></tr>{rows}</table>'


def _row_table(rows: Sequence[dict[str, Any]]) -> str:
    if not rows:
        return ""
    cols = list(rows[0])
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c))}</td>" for c in cols) + "</tr>"
                   for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def render_html(title: str, intro: str, sections: Sequence[tuple[str, str, str]]) -> str:
    """The page: ``sections`` are ``(id, heading, inner html)``."""
    body = "".join(f'<section id="{html.escape(i)}"><h2>{html.escape(h)}</h2>{inner}</section>'
                   for i, h, inner in sections)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>"
            f"<h1>{html.escape(title)}</h1>{intro}{body}</body></html>\n")


# ---------------------------------------------------------------------------------------------
# Sections
# ---------------------------------------------------------------------------------------------


def _trap_sections(ds: TrapDataset | TableDataset, s: TrapSummary) -> list[tuple[str, str, str]]:
    d = s.to_dict()
    if isinstance(ds, TrapDataset) and "x_um" in ds.records.columns and "t_s" in ds.records:
        rec = ds.records
        held = (rec["state"] == "hold").to_numpy() if "state" in rec.columns \
            else np.ones(len(rec), bool)
        traj_fig = figures.trap_trajectories(
            rec["t_s"].to_numpy(float), rec["x_um"].to_numpy(float),
            rec["y_um"].to_numpy(float) if "y_um" in rec.columns else None, held)
    else:
        traj_fig = figures.held_trajectory_figure(ds.trajectory if isinstance(ds, TableDataset)
                                                  else ds.held)
    k = d["stiffness_x_nN_per_m"]
    kc = d["stiffness_x_blur_corrected_nN_per_m"]
    blur = (f"blur-corrected for a {1e3 * s.stats.exposure_s:g} ms exposure: {_fmt(kc)} nN/m"
            if s.blur_corrected else "no exposure given: no motion-blur correction")
    figs = [
        _png_figure(traj_fig, "Trajectories along the elongational (x) and compressional (y) "
                    "axes: trapped (black) and not trapped (red).", "fig-trap-trajectories"),
        _png_figure(figures.trap_histograms(s), "Histograms of the displacements from the trap "
                    "centre with Gaussian fits.", "fig-trap-histograms"),
    ]
    c = s.confinement
    text = (f"<p>σx = {_fmt(d['sigma_x_um'])} µm, σy = {_fmt(d['sigma_y_um'])} µm; stiffness "
            f"k = k<sub>B</sub>T/σx² = {_fmt(k)} nN/m ({blur}). Confinement estimate "
            f"(√(2Dτ) = R): at τ = {1e3 * c.latency_s:g} ms and R = {c.radius_um:g} µm, "
            f"D ≤ {c.max_diffusion_um2_per_s:.3g} µm²/s, i.e. radius ≥ {c.min_radius_nm:.3g} "
            "nm.</p>")
    return [("trap", "Trapping (Fig. 3)", text + "".join(figs))]


def _sweep_sections(ds: SweepDataset, s: SweepSummary, timing: str = ""
                    ) -> list[tuple[str, str, str]]:
    d = s.to_dict()
    figs = [
        _png_figure(figures.sweep_rms(s), "Positional RMS in both axes vs gain.",
                    "fig-sweep-rms"),
        _png_figure(figures.sweep_psd(s), "Frequency response (Welch PSD of x) per gain with "
                    "the delayed damped-oscillator fit; ω0 marked with +; displaced by a decade "
                    "per gain.", "fig-sweep-psd"),
        _png_figure(figures.sweep_gamma_eff(s), "Fitted γ_eff vs gain with its linear fit; the "
                    "x-intercept predicts the instability gain.", "fig-sweep-gamma"),
    ]
    g = d["instability_gain_V_per_um"]
    text = (f"<p>Stretching voltage {_fmt(d['voltage_V'])} V. Smallest σx "
            f"{_fmt(d['best_sigma_x_um'])} µm at {_fmt(d['best_gain_V_per_um'])} V/µm. "
            + (f"γ_eff changes sign at {_fmt(g)} ± "
               f"{_fmt(d['instability_gain_err_V_per_um'])} V/µm (predicted instability)."
               if g is not None else html.escape(d["fit_error"] or "no fit")) + "</p>")
    figs = [f.replace('id="fig-sweep', f'id="fig-{timing}-sweep') for f in figs]
    return [(f"sweep-{timing}", f"Gain sweep (Fig. 4), {timing} timing",
             text + _row_table(d["gains"]) + "".join(figs))]


def pick_examples(summary: StretchSummary) -> list[MoleculeAnalysis]:
    """A dumbbell and a folded molecule (median extension time within the class) among the
    clean ones; a half-dumbbell or kinked one stands in for a missing class."""
    clean = [m for m in summary.clean if m.conformation]
    out = []
    for wanted in (("dumbbell",), ("folded", "kinked", "half-dumbbell")):
        for label in wanted:
            cands = [m for m in clean if m.conformation == label
                     and math.isfinite(m.extension_time_s) and m not in out]
            if cands:
                cands.sort(key=lambda m: m.extension_time_s)
                out.append(cands[len(cands) // 2])
                break
    return out


def _snapshot_times(m: MoleculeAnalysis) -> list[float]:
    k = m.conformation_index
    ts = [0.0]
    if k is not None:
        ts.append(float(m.t_s[k]))
    if math.isfinite(m.extension_time_s):
        ts.append(float(m.extension_time_s))
    ts.append(float(m.t_s[-1]))
    return sorted(set(ts))


def _stretch_sections(ds: StretchDataset, s: StretchSummary) -> list[tuple[str, str, str]]:
    d = s.to_dict()
    figs = [
        _png_figure(figures.first_molecules(s), "The first ten molecules trapped and stretched "
                    "in series.", "fig-stretch-series"),
        _png_figure(figures.stretch_aligned(s), "Stretching trajectories aligned at field-on "
                    "(intact, unperturbed molecules); the first ten in black.",
                    "fig-stretch-aligned"),
        _png_figure(figures.extension_time_histogram(s), "Histogram of the extension time "
                    "(first reaching 90 % of the final extension).", "fig-extension-time"),
    ]
    budget = (ds.summary or {}).get("time_in_state_s") or {}
    if any((v or {}).get("per_molecule_s") is not None for v in budget.values()):
        figs.append(_png_figure(figures.time_budget(budget), "Time budget: mean time per "
                                "finished molecule in each state of the protocol "
                                "(summary.json time_in_state_s).", "fig-time-budget"))
    examples = pick_examples(s)
    snaps = [(m, _snapshot_times(m)) for m in examples]
    if examples:
        figs.append(_png_figure(figures.conformation_examples(snaps), "Selected trajectories "
                                "by conformation (dumbbell blue, folded red), markers at the "
                                "snapshot times.", "fig-conformation-examples"))
        rows = []
        for m, times in snaps:
            idx = [int(np.argmin(np.abs(m.t_s - t))) for t in times]
            try:
                imgs = ds.molecule(m.molecule_id).frames(idx)
            except (ValueError, OSError):
                continue
            rows.append((f"#{m.molecule_id} {m.conformation}",
                         [(float(m.t_s[i]), im) for i, im in zip(idx, imgs, strict=True)]))
        if rows:
            figs.append(_png_figure(figures.conformation_snapshots(rows, ds.pixel_um),
                                    "Snapshots at the marked times (inverted intensity; "
                                    "scale bar 5 µm).", "fig-conformation-snapshots"))
    text = (f"<p>{d['molecules_recorded']} molecules recorded, {d['molecules_clean']} fully "
            f"stretched, intact and unperturbed; median extension time "
            f"{_fmt(d['median_extension_time_s'])} s; one molecule every "
            f"{_fmt(d['seconds_per_molecule'])} s. Conformations (at "
            f"{100 * s.conformation_fraction:g} % of the final extension): "
            f"{_fmt(d['conformation_counts'])}.</p>")
    sections = [("stretch", "Stretching (Fig. 5)", text + "".join(figs))]
    learned = _learned_conformations(ds)
    if learned:
        sections.append(("conformations", "Conformations, learned (Fig. 5d–e)", learned))
    sort_col = next((c for c in SORT_COLUMNS if c in ds.molecules.columns), None)
    if sort_col is not None:
        sm = ds.summary or {}
        keys = [k for k in ("sorted", "sent_left", "sent_right", "purity", "purity_left",
                            "purity_right", "recovery", "misclassified", "unsorted",
                            "move_rms_error_um_median", "molecules_per_hour") if k in sm]
        recov = sorted(k for k in sm if k.startswith("recovery_"))
        table = _kv_table({k: sm[k] for k in keys + recov}) if keys else ""
        sections.append(("sort", "Sorting (Fig. 6)", table + _sort_inner(ds, sort_col)))
    return sections


def _learned_conformations(ds: StretchDataset) -> str:
    """Labels of ``ekstretch classify`` (DIR/conformations.parquet): counts and extension time
    per class, example trajectories per class, and the unsupervised view of the dynamics."""
    path = Path(ds.path) / "conformations.parquet"
    if not path.exists():
        return ""
    import pandas as pd

    conf = pd.read_parquet(path)
    if not len(conf) or "conformation" not in conf:
        return ""
    mols = ds.molecules.set_index("molecule_id")
    conf = conf.set_index("molecule_id")
    rows = []
    for label, grp in conf.groupby("conformation"):
        et = mols.reindex(grp.index)["extension_time_s"].astype(float)
        rows.append({"conformation": label, "molecules": int(len(grp)),
                     "mean_probability": float(grp["conformation_probability"].mean()),
                     "median_extension_time_s": float(et.median()) if et.notna().any()
                     else None})
    html_out = ("<p>Labels of the classifier learned on the twin's ground truth "
                "(<code>ekstretch classify</code>; docs/analysis.md §5), at 50 % of the final "
                "extension.</p>" + _row_table(rows))
    curves = []
    for mid, label in zip(conf.index.astype(int), conf["conformation"].astype(str),
                          strict=True):
        try:
            tr = ds.molecule(int(mid)).trajectory
        except ValueError:
            continue
        t = tr["t_s"].to_numpy(float)
        curves.append((label, t - t[0], tr["extension_um"].to_numpy(float)))
    if curves:
        html_out += _png_figure(figures.extension_by_class(curves), "Extension vs time since "
                                "field-on, one panel per learned class (Fig. 5d).",
                                "fig-conformation-classes")
    try:
        from ekstretch.conformations.explore import (
            cluster_dynamics,
            figure_dynamics,
            run_dynamics,
        )

        ids, t_grid, cv, shapes = run_dynamics(ds.path)
        if len(ids) >= 4:
            res = cluster_dynamics(cv, shapes, seed=0)
            html_out += _png_figure(figure_dynamics(t_grid, cv, res), "Unsupervised view of "
                                    "the stretching dynamics: PCA of the normalised extension "
                                    "curves and profiles, k-means clusters (classes nobody "
                                    "defined).", "fig-dynamics-clusters")
    except (ValueError, OSError) as exc:
        html_out += f"<p class=\"note\">No unsupervised view: {html.escape(str(exc))}</p>"
    return html_out


def _sort_inner(ds: StretchDataset, sort_col: str) -> str:
    mols = []
    for _, row in ds.molecules.iterrows():
        mid = int(row["molecule_id"])
        try:
            m = ds.molecule(mid)
        except ValueError:
            continue
        tr = m.trajectory.sort_values("t_s")
        side = f" → {row['side']}" if isinstance(row.get("side"), str) and row["side"] else ""
        mols.append((f"#{mid} {row[sort_col]}{side}", tr["t_s"].to_numpy(float),
                     tr["x_um"].to_numpy(float), tr["extension_um"].to_numpy(float)))
    return _png_figure(figures.sort_trajectories(mols), "Per-molecule position along x (top) "
                       "and extension (bottom) through the sorting sequence.", "fig-sort")


def build_report(ds: Dataset, summary: TrapSummary | SweepSummary | StretchSummary) -> str:
    """The HTML text of the report of ``ds`` with its ``summary``."""
    d = summary.to_dict()
    kind = (getattr(ds, "run", None) or {}).get("run_kind", ds.kind)
    title = f"ekstretch report — {kind}: {Path(ds.path).name}"
    intro = (f'<p class="note">Source: {html.escape(str(Path(ds.path).resolve()))}; generated '
             f"{time.strftime('%Y-%m-%d %H:%M:%S')} by ekstretch {__version__}.</p>")
    if isinstance(ds, TrapDataset | TableDataset):
        assert isinstance(summary, TrapSummary)
        sections = _trap_sections(ds, summary)
        table = _kv_table(d)
    elif isinstance(ds, SweepDataset):
        assert isinstance(summary, SweepSummary)
        sections = _sweep_sections(ds, summary, ds.timing)
        for tm, other in ds.others.items():
            from ekstretch.analysis.summary import sweep_summary

            s2 = sweep_summary(other.held, voltage_V=other.voltage_V,
                               temperature_K=other.temperature_K)
            sections += _sweep_sections(other, s2, tm)
        table = _kv_table(d, skip=("gains",))
    elif isinstance(ds, StretchDataset):
        assert isinstance(summary, StretchSummary)
        sections = _stretch_sections(ds, summary)
        table = _kv_table(d)
    else:
        raise TypeError(f"not a dataset: {type(ds).__name__}")
    sections.insert(0, ("summary", "Analysis", table))
    run_summary = getattr(ds, "summary", None)
    if run_summary:  # the run's one summary (summary.json), the same names everywhere
        sections.insert(0, ("run-summary", "Run summary (summary.json)",
                            _kv_table(run_summary)))
    raw = json.dumps(d, indent=1, default=str)
    sections.append(("numbers", "Numbers (JSON)", f"<pre>{html.escape(raw)}</pre>"))
    return render_html(title, intro, sections)
