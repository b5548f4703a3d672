"""The combined report of a batch (``ekstretch analyze RUN_DIR RUN_DIR …``).

Same page as every report (:mod:`ekstretch.analysis.report`): first the conditions of every
run (one table per run, :func:`~ekstretch.analysis.report_conditions.conditions` of its
run.json and summary.json), then the runs table (one row per run, the names of
:func:`ekstretch.batch.batch_analyze`'s ``runs``), figures comparing the runs (key numbers of
each kind per run; for stretch runs the final extension of every molecule against its run's
Weissenberg number), the combined molecules × runs table, and the twin's ground truth in its
own section.
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from ekstretch.analysis import figures
from ekstretch.analysis.report import (
    Page,
    Report,
    _row_table,
    conditions_section,
    intro_html,
    render_html,
    truth_section,
)
from ekstretch.analysis.report_conditions import conditions, is_truth_key

__all__ = ["COMPARED", "build_batch_report"]

COMPARED: dict[str, tuple[tuple[str, str], ...]] = {
    "trap": (("sigma_x_um", "σx (µm)"), ("sigma_y_um", "σy (µm)"),
             ("stiffness_x_nN_per_m", "k_x, equipartition (nN/m)")),
    "sweep": (("best_sigma_x_um", "smallest σx (µm)"),
              ("instability_gain_V_per_um", "instability gain (V/µm)")),
    "stretch": (("molecules_recorded", "molecules recorded"),
                ("median_extension_time_s", "median extension time (s)"),
                ("median_final_extension_um", "median final extension (µm)")),
}
"""Per analysis kind, the numbers compared across runs (keys of the runs table)."""

MAX_MOLECULE_ROWS = 500
"""Molecules shown in the HTML table (the parquet table has them all)."""


def _read_json(path: Path) -> dict[str, Any]:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def _num(v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def build_batch_report(runs: pd.DataFrame, molecules: pd.DataFrame,
                       figures_dir: str = "report_figures", svg: bool = True) -> Report:
    """The combined report of a batch's tables (``runs``, ``molecules`` of
    :func:`ekstretch.batch.batch_analyze`); reads each run's run.json and summary.json for
    its conditions."""
    page = Page(figures_dir, svg=svg)
    paths = [str(p) for p in runs["path"]]
    names = _short_names(paths)
    cond_html = ""
    sums: list[dict[str, Any]] = []
    for i, (p, name) in enumerate(zip(paths, names, strict=True)):
        meta, summ = _read_json(Path(p) / "run.json"), _read_json(Path(p) / "summary.json")
        cond = conditions(meta, summ)
        sums.append({c.key: c.value for c in cond} | summ)
        _, head, inner = conditions_section(cond, f"conditions-{i + 1}",
                                            f"Run {i + 1}: {name}")
        cond_html += f"<h3>{html.escape(head)}</h3>" + inner.replace(
            f'id="conditions-{i + 1}-table"', f'id="conditions-table-{i + 1}"')
    rec: list[dict[str, Any]] = [{str(k): v for k, v in r.items()}
                                 for r in runs.to_dict("records")]
    for r, name in zip(rec, names, strict=True):
        r["name"] = name
    # the runs table: the compared numbers of each kind, errors
    cols = ["name", "kind", "error"]
    for kind_keys in COMPARED.values():
        cols += [k for k, _ in kind_keys if k in runs.columns and k not in cols]
    run_rows = [{c: r.get(c) for c in cols} for r in rec]
    figs = []
    for kind, keys in COMPARED.items():
        mine = [r for r in rec if r.get("kind") == kind]
        keys = tuple((k, lab) for k, lab in keys if any(not math.isnan(_num(r.get(k)))
                                                        for r in mine))
        if len(mine) >= 1 and keys:
            figs.append(page.figure(figures.batch_comparison(mine, keys), f"{kind} runs "
                                    "compared: " + ", ".join(lab for _, lab in keys) + ".",
                                    f"fig-batch-{kind}"))
    pts = _wi_points(paths, names, sums, molecules)
    if pts:
        figs.append(page.figure(figures.extension_vs_wi(pts), "Final extension of every "
                                "molecule vs its run's Weissenberg number Wi = ε̇·τ "
                                "(weissenberg_number of its conditions), one colour per run.",
                                "fig-batch-wi"))
    if not figs:
        figs.append('<p class="note">No number to compare (every run failed?).</p>')
    mol_measured = [c for c in molecules.columns if not is_truth_key(str(c))]
    mol_truth = [c for c in molecules.columns if is_truth_key(str(c))]
    shown = molecules.head(MAX_MOLECULE_ROWS).copy()
    if "path" in shown:
        shown.insert(0, "run", shown["path"].map(dict(zip(paths, names, strict=True))))
    mol_html = (f"<p>{len(molecules)} molecules in {len(paths)} runs"
                + (f" (the first {MAX_MOLECULE_ROWS} shown; all in molecules.parquet)"
                   if len(molecules) > MAX_MOLECULE_ROWS else "") + ".</p>"
                + _row_table(_records(shown, ["run", *[c for c in mol_measured
                                                       if c != "path"]]), "molecules-table"))
    truth_rows = [{"name": r["name"], **{k: v for k, v in r.items() if is_truth_key(str(k))}}
                  for r in rec]
    truth_rows = [t for t in truth_rows if len(t) > 1]
    truth_html = _row_table(truth_rows, "truth-runs") if truth_rows else ""
    if mol_truth and len(molecules):
        truth_html += ("<h3>Molecules: true columns</h3>"
                       + _row_table(_records(shown, ["run", "molecule_id", *mol_truth]),
                                    "truth-molecules"))
    sections = [("conditions", "Conditions of each run", cond_html),
                ("runs", "Runs", _row_table(run_rows, "runs-table")),
                ("compare", "Runs compared", "".join(figs)),
                ("molecules", "Molecules × runs", mol_html),
                truth_section({}, truth_html),
                page.files_section()]
    text = render_html(f"ekstretch batch report — {len(paths)} runs",
                       intro_html(Path(paths[0]).parent if paths else Path(".")), sections)
    return Report(text, tuple(page.figures), figures_dir)


def _records(df: pd.DataFrame, cols: Sequence[str]) -> list[dict[str, Any]]:
    cols = [c for c in cols if c in df.columns]
    return [{str(c): (None if isinstance(v, float) and math.isnan(v) else v)
             for c, v in r.items()} for r in df[cols].to_dict("records")]


def _short_names(paths: Sequence[str]) -> list[str]:
    """Folder names, with the parent added where two runs share a name."""
    names = [Path(p).name for p in paths]
    return [f"{Path(p).parent.name}/{n}" if names.count(n) > 1 else n
            for p, n in zip(paths, names, strict=True)]


def _wi_points(paths: Sequence[str], names: Sequence[str], sums: Sequence[dict[str, Any]],
               molecules: pd.DataFrame
               ) -> list[tuple[str, float, float]]:
    if not len(molecules) or "final_extension_um" not in molecules:
        return []
    pts = []
    for p, name, summ in zip(paths, names, sums, strict=True):
        wi = _num(summ.get("weissenberg_number"))
        if math.isnan(wi):
            continue
        mine = molecules[(molecules["path"] == p)]
        if "outcome" in mine:
            mine = mine[mine["outcome"] == "stretched"]
        for e in mine["final_extension_um"].astype(float):
            if math.isfinite(e):
                pts.append((name, wi, float(e)))
    return pts
