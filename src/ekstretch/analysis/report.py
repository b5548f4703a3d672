"""One HTML report of a run, reproducing the paper's figures for what it holds.

Every report has the same page (:class:`Page`, :func:`render_html`): the **conditions table
first** (:func:`ekstretch.analysis.report_conditions.conditions`: object, seed, voltages,
gain, timing, controller, strain rate and Weissenberg number, calibration, backend, hardware
profile, software version, named as in summary.json), then the results of the run's kind,
the measured numbers, the twin's ground truth in its own section (never in the main tables),
the list of figure files and the numbers as JSON. Figures are full width and embedded as
base64 PNG, so the HTML opens offline anywhere; :meth:`Report.write` also writes every figure
as PNG and SVG into ``<name>_figures/`` beside the HTML (``report.html`` →
``report_figures/``), linked under each figure. Sections by kind:

* trap / table — x(t), y(t) (trapped black, not trapped red), the x–y scatter, displacement
  histograms with Gaussian fits, the PSD of x and y with the fitted exposure-averaged, aliased
  Lorentzian and its corner frequency (:func:`ekstretch.analysis.traces.analyze_trace`: a
  failed fit is shown as failed with its reason), one stiffness with its method named (every
  estimate in a details table) and the confinement estimate (Fig. 3);
* sweep — σ_x, σ_y vs gain, PSDs with the delayed-oscillator fits, γ_eff vs gain with its line
  and x-intercept (Fig. 4);
* stretch — the first ten molecules in series, all aligned trajectories, extension vs
  accumulated strain and vs Weissenberg number, the extension-time histogram (integer
  counts), conformation counts, the relaxation after field-off (frames in state ``relax``; "not
  recorded" otherwise), example dumbbell/folded trajectories and snapshots with a labelled
  scale bar (Fig. 5), the learned classes after ``ekstretch classify``; a sorting section
  (Fig. 6: per-molecule x and extension, the relaxation, the decisions) when
  ``molecules.parquet`` has a ``class`` (sort protocol) or ``sort_class`` column;
* calibrate — :mod:`ekstretch.analysis.report_calibrate`; a batch of runs —
  :mod:`ekstretch.analysis.report_batch`.
"""

from __future__ import annotations

import base64
import html
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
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
from ekstretch.analysis.report_conditions import Condition, conditions, is_truth_key, split_truth
from ekstretch.analysis.summary import (
    MoleculeAnalysis,
    StretchSummary,
    SweepSummary,
    TrapSummary,
)

__all__ = ["SORT_COLUMNS", "Page", "Report", "ReportFigure", "build_report", "figures_dir_for",
           "pick_examples", "render_html"]

SORT_COLUMNS = ("class", "sort_class")
"""Columns of molecules.parquet whose presence marks a sorting run (the sort protocol writes
``class`` and ``side``)."""

_STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;
max-width:1200px;color:#222;line-height:1.4;padding:0 1em}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;
margin-top:2em}h3{font-size:1em;margin-top:1.5em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}
td,th{border:1px solid #ddd;padding:.2em .6em;text-align:right}
th{background:#f4f4f4}td.k,td.t{text-align:left}td.k{font-family:monospace}
figure{display:block;margin:1em 0;width:100%}
figure img{display:block;width:100%;height:auto}figure.narrow img{width:60%}
figcaption{font-size:.85em;color:#444}figcaption .files{color:#777;white-space:nowrap}
.note{color:#555;font-size:.85em}.failed{color:#b00}
section.truth{background:#fff8e6;border:1px solid #e8d9a8;padding:0 1em 1em}
"""


def figures_dir_for(out_html: str | Path) -> str:
    """Name of the folder beside ``out_html`` holding its figures: ``report.html`` →
    ``report_figures``."""
    return Path(out_html).stem + "_figures"


@dataclass(frozen=True)
class ReportFigure:
    """One figure of a report: its id (file name), caption, PNG and SVG bytes."""

    fig_id: str
    caption: str
    png: bytes
    svg: bytes


@dataclass
class Page:
    """Collects a report's figures while its sections are built (:meth:`figure` returns the
    HTML of one, PNG embedded, links to the PNG/SVG files in ``figures_dir``)."""

    figures_dir: str = "report_figures"
    figures: list[ReportFigure] = field(default_factory=list)
    svg: bool = True

    def figure(self, fig: Any, caption: str, fig_id: str, narrow: bool = False) -> str:
        """The HTML of one figure (``narrow``: an image shown at 60 % of the page width)."""
        png = figures.to_png(fig)
        svg = figures.to_svg(fig) if self.svg else b""
        self.figures.append(ReportFigure(fig_id, caption, png, svg))
        data = base64.b64encode(png).decode("ascii")
        fid = html.escape(fig_id)
        base = f"{html.escape(self.figures_dir)}/{fid}"
        files = (f' <span class="files">[<a href="{base}.png">PNG</a> · '
                 f'<a href="{base}.svg">SVG</a>]</span>') if self.svg else ""
        cls = ' class="narrow"' if narrow else ""
        return (f'<figure id="{fid}"{cls}><img alt="{fid}" src="data:image/png;base64,{data}">'
                f"<figcaption>{html.escape(caption)}{files}</figcaption></figure>")

    def files_section(self) -> tuple[str, str, str]:
        """The section listing every figure file."""
        rows = "".join(
            f'<tr><td class="k">{html.escape(f.fig_id)}</td><td class="t">'
            f"{html.escape(f.caption)}</td><td>"
            f'<a href="{html.escape(self.figures_dir)}/{html.escape(f.fig_id)}.png">PNG</a> · '
            f'<a href="{html.escape(self.figures_dir)}/{html.escape(f.fig_id)}.svg">SVG</a>'
            "</td></tr>" for f in self.figures)
        inner = (f"<p class=\"note\">Every figure as PNG and SVG in <code>"
                 f"{html.escape(self.figures_dir)}/</code> beside this file.</p>"
                 f"<table><tr><th>figure</th><th>caption</th><th>files</th></tr>{rows}</table>")
        return ("figure-files", "Figure files", inner)


@dataclass(frozen=True)
class Report:
    """A built report: the HTML text and its figures (written by :meth:`write`)."""

    html: str
    figures: tuple[ReportFigure, ...]
    figures_dir: str

    def write(self, out_html: str | Path) -> Path:
        """Write the figures (PNG + SVG) into ``figures_dir`` beside ``out_html``, then the
        HTML (atomically: a temporary file renamed). Returns the HTML path."""
        out = Path(out_html)
        fdir = out.parent / self.figures_dir
        fdir.mkdir(exist_ok=True)  # the HTML's folder must exist: no folders made up
        for f in self.figures:
            (fdir / f"{f.fig_id}.png").write_bytes(f.png)
            if f.svg:
                (fdir / f"{f.fig_id}.svg").write_bytes(f.svg)
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(self.html, encoding="utf-8")
        tmp.replace(out)
        return out


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float | np.floating):
        if not math.isfinite(v):
            return "–"
        return f"{float(v):.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items())
    if isinstance(v, list | tuple):
        return ", ".join(_fmt(x) for x in v)
    return html.escape(str(v))


def _kv_table(d: dict[str, Any], skip: Sequence[str] = (), table_id: str = "") -> str:
    rows = "".join(f'<tr><td class="k">{html.escape(k)}</td><td>{_fmt(v)}</td></tr>'
                   for k, v in d.items() if k not in skip)
    tid = f' id="{html.escape(table_id)}"' if table_id else ""
    return (f'<table class="summary"{tid}><tr><th>quantity</th><th>value</th></tr>{rows}'
            "</table>")


def _row_table(rows: Sequence[dict[str, Any]], table_id: str = "") -> str:
    if not rows:
        return ""
    cols = list(dict.fromkeys(c for r in rows for c in r))
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c))}</td>" for c in cols) + "</tr>"
                   for r in rows)
    tid = f' id="{html.escape(table_id)}"' if table_id else ""
    return f"<table{tid}><tr>{head}</tr>{body}</table>"


def conditions_section(rows: Sequence[Condition], section_id: str = "conditions",
                       heading: str = "Conditions") -> tuple[str, str, str]:
    """The conditions table (``rows`` of :func:`~ekstretch.analysis.report_conditions.
    conditions`)."""
    body = "".join(f'<tr><td class="k">{html.escape(c.key)}</td><td>{_fmt(c.value)}</td>'
                   f'<td class="t">{html.escape(c.meaning)}</td><td class="t">'
                   f"{html.escape(c.source)}</td></tr>" for c in rows)
    tid = "conditions-table" if section_id == "conditions" else f"{section_id}-table"
    inner = (f'<table class="conditions" id="{html.escape(tid)}"><tr><th>quantity</th>'
             f"<th>value</th><th>meaning</th><th>from</th></tr>{body}</table>")
    if not rows:
        inner = ('<p class="note" id="conditions-table">Not an ekstretch run folder: the '
                 "conditions are unknown beyond the options given.</p>")
    return (section_id, heading, inner)


def truth_section(truth: dict[str, Any], extra_html: str = "") -> tuple[str, str, str]:
    """The twin's ground truth, in its own section."""
    if not truth and not extra_html:
        inner = '<p class="note">No ground truth in this run (not recorded on the twin).</p>'
    else:
        inner = ('<p class="note">Known only to the digital twin (true objects, classes, '
                 "configured coefficients): a check of the measurement, not part of it.</p>"
                 + (_kv_table(truth) if truth else "") + extra_html)
    return ("truth", "Twin ground truth (not measured)", inner)


def render_html(title: str, intro: str, sections: Sequence[tuple[str, str, str]]) -> str:
    """The page: ``sections`` are ``(id, heading, inner html)``."""
    truth_class = ' class="truth"'
    body = "".join(
        f'<section id="{html.escape(i)}"{truth_class if i == "truth" else ""}>'
        f"<h2>{html.escape(h)}</h2>{inner}</section>" for i, h, inner in sections)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>"
            f"<h1>{html.escape(title)}</h1>{intro}{body}</body></html>\n")


def intro_html(path: str | Path) -> str:
    """The source line under a report's title."""
    return (f'<p class="note">Source: {html.escape(str(Path(path).resolve()))}; generated '
            f"{time.strftime('%Y-%m-%d %H:%M:%S')} by ekstretch {__version__}.</p>")


# ---------------------------------------------------------------------------------------------
# Trap
# ---------------------------------------------------------------------------------------------


def _held_trace_analysis(ds: TrapDataset | TableDataset, exposure_s: float | None,
                         temperature_K: float, nperseg: int
                         ) -> tuple[dict[str, Any] | None, list[Any], str]:
    """``analyze_trace`` of the trapped samples (PSD fits, corner frequency, D, every
    stiffness estimate) and the Welch spectra it fitted; ``(None, [], reason)`` if too short."""
    from ekstretch.analysis import spectra
    from ekstretch.analysis.traces import MIN_SAMPLES, Trace, analyze_trace, regular_samples

    traj = ds.trajectory if isinstance(ds, TableDataset) else ds.held
    ok = np.isfinite(traj.x_um) & (np.isfinite(traj.y_um) if traj.has_y else True)
    if ok.sum() < MIN_SAMPLES:
        return None, [], (f"{int(ok.sum())} trapped samples: the PSD fit needs at least "
                          f"{MIN_SAMPLES}")
    t = traj.t_s[ok]
    trace = Trace(t_s=t, x_um=traj.x_um[ok], y_um=traj.y_um[ok] if traj.has_y else None,
                  source=str(ds.path), n_rows=int(ok.sum()), n_dropped=int((~ok).sum()),
                  frame_s=traj.frame_s, time_source="run frame records")
    try:
        d = analyze_trace(trace, temperature_K=temperature_K, exposure_s=exposure_s,
                          nperseg=nperseg)
    except ValueError as exc:
        return None, [], str(exc)
    cols = {"x_um": trace.x_um} | ({"y_um": trace.y_um} if trace.y_um is not None else {})
    reg, step, _ = regular_samples(t, cols, traj.frame_s)
    specs = []
    for axis in ("x", "y"):
        a = d.get(axis)
        v = reg.get(f"{axis}_um")
        if a is None or v is None or not np.ptp(v) > 0:
            continue
        fit = a.get("psd_fit_blur_corrected") or a["psd_fit"]
        specs.append((axis, spectra.psd_welch(v, step, min(nperseg, v.size)), fit))
    return d, specs, ""


def _fit_cells(fit: dict[str, Any] | None, key: str) -> tuple[str, str, str]:
    """(value, ±, status) cells of a fit dict's ``key``; failed fits say so with the reason."""
    if fit is None:
        return "–", "–", "not computed"
    if not fit.get("ok"):
        return ("–", "–", f'<span class="failed">failed: {html.escape(str(fit.get("reason")))}'
                "</span>")
    return _fmt(fit.get(key)), _fmt(fit.get(f"{key}_err")), "ok"


def stiffness_estimates(d: dict[str, Any] | None, s: TrapSummary
                        ) -> list[tuple[str, str, dict[str, Any] | None, str]]:
    """Every stiffness estimate of x: ``(name, method, fit dict, key)`` in the order of
    preference (the first that succeeded is the one the report names)."""
    a = (d or {}).get("x") or {}
    sd = s.to_dict()
    gauss = {"ok": sd["stiffness_x_gaussian_nN_per_m"] is not None,
             "reason": "too few samples or no spread for a histogram fit",
             "stiffness_nN_per_m": sd["stiffness_x_gaussian_nN_per_m"]}
    out = []
    if "psd_fit_blur_corrected" in a:
        out.append(("x.psd_fit_blur_corrected.stiffness_nN_per_m", "k_BT·2πf_c/D from the "
                    "PSD fit of the exposure-averaged, aliased Lorentzian",
                    a["psd_fit_blur_corrected"], "stiffness_nN_per_m"))
    if "equipartition_blur_corrected" in a:
        out.append(("x.equipartition_blur_corrected.stiffness_nN_per_m", "k_BT/σ², σ² "
                    "corrected for the exposure with f_c from the PSD fit",
                    a["equipartition_blur_corrected"], "stiffness_nN_per_m"))
    out.append(("x.psd_fit.stiffness_nN_per_m", "k_BT·2πf_c/D from the PSD fit of the "
                "aliased Lorentzian (no blur correction)", a.get("psd_fit"),
                "stiffness_nN_per_m"))
    out.append(("stiffness_x_nN_per_m", "equipartition k_BT/σx² of the measured positions "
                "(no blur correction; summary.json)",
                {"ok": sd["stiffness_x_nN_per_m"] is not None, "reason": "no σx",
                 "stiffness_nN_per_m": sd["stiffness_x_nN_per_m"]}, "stiffness_nN_per_m"))
    out.append(("stiffness_x_blur_corrected_nN_per_m", "equipartition, blur-corrected with "
                "the relaxation time from the autocorrelation",
                {"ok": s.blur_corrected and sd["stiffness_x_blur_corrected_nN_per_m"]
                 is not None, "reason": "no exposure given",
                 "stiffness_nN_per_m": sd["stiffness_x_blur_corrected_nN_per_m"]},
                "stiffness_nN_per_m"))
    out.append(("stiffness_x_gaussian_nN_per_m", "k_BT/σ² of the Gaussian fit of the "
                "histogram (the paper's wording)", gauss, "stiffness_nN_per_m"))
    return out


def _trap_sections(ds: TrapDataset | TableDataset, s: TrapSummary, page: Page,
                   nperseg: int = 256) -> list[tuple[str, str, str]]:
    d = s.to_dict()
    rec = ds.records if isinstance(ds, TrapDataset) else None
    traj = ds.trajectory if isinstance(ds, TableDataset) else ds.held
    if rec is not None and "x_um" in rec.columns and "t_s" in rec:
        held = (rec["state"] == "hold").to_numpy() if "state" in rec.columns \
            else np.ones(len(rec), bool)
        traj_fig = figures.trap_trajectories(
            rec["t_s"].to_numpy(float), rec["x_um"].to_numpy(float),
            rec["y_um"].to_numpy(float) if "y_um" in rec.columns else None, held)
    else:
        traj_fig = figures.held_trajectory_figure(traj)
    exposure = s.stats.exposure_s if s.blur_corrected else None
    tr, specs, why = _held_trace_analysis(ds, exposure, s.stats.temperature_K, nperseg)
    figs = [page.figure(traj_fig, "x(t) and y(t) along the elongational (x) and "
                        "compressional (y) axes: trapped (black) and not trapped (red).",
                        "fig-trap-trajectories")]
    if traj.has_y:
        figs.append(page.figure(figures.trap_xy_scatter(traj.x_um, traj.y_um),
                                "Trapped positions in the x–y plane (equal axes).",
                                "fig-trap-xy"))
    figs.append(page.figure(figures.trap_histograms(s), "Histograms of the displacements "
                            "from the trap centre with Gaussian fits.", "fig-trap-histograms"))
    if specs:
        figs.append(page.figure(
            figures.trap_psd(specs, exposure or 0.0),
            "Welch PSD of x and y with the fitted " + ("exposure-averaged, " if exposure
                                                       else "") + "aliased Lorentzian and "
            "its corner frequency f_c (dashed); a failed fit is marked with its reason.",
            "fig-trap-psd"))
    else:
        figs.append(f'<p class="note failed" id="fig-trap-psd">No power spectrum: '
                    f"{html.escape(why)}</p>")
    # one stiffness, its method named; every estimate in the details table
    est = stiffness_estimates(tr, s)
    chosen = next(((n, m, f, k) for n, m, f, k in est if f is not None and f.get("ok")), None)
    x = (tr or {}).get("x") or {}
    best_psd = x.get("psd_fit_blur_corrected") or x.get("psd_fit")
    main = [("sigma_x_um", _fmt(d["sigma_x_um"]), "", "RMS about the mean, elongational"),
            ("sigma_y_um", _fmt(d["sigma_y_um"]), "", "RMS about the mean, compressional")]
    if chosen is not None:
        name, method, fit, key = chosen
        main.append((f"stiffness k_x ({name})", _fmt(fit.get(key)), _fmt(fit.get(f"{key}_err")),
                     method))
    else:
        main.append(("stiffness k_x", "–", "–", "every estimate failed (details below)"))
    v, e, st = _fit_cells(best_psd, "corner_frequency_hz")
    main.append(("corner_frequency_x_hz", v, e, "corner frequency of the PSD fit" if st == "ok"
                 else st))
    v, e, st = _fit_cells(best_psd, "diffusion_um2_per_s")
    main.append(("diffusion_x_um2_per_s (PSD)", v, e, "diffusion coefficient of the PSD fit"
                 if st == "ok" else st))
    run_sum = getattr(ds, "summary", None) or {}
    if run_sum.get("diffusion_um2_per_s") is not None or run_sum.get("diffusion_method"):
        main.append(("diffusion_um2_per_s", _fmt(run_sum.get("diffusion_um2_per_s")),
                     _fmt(run_sum.get("diffusion_err_um2_per_s")),
                     "from the frame increments with the applied drift taken out "
                     f"(summary.json): {html.escape(str(run_sum.get('diffusion_method')))}"))
    c = s.confinement
    main.append(("confinement_max_diffusion_um2_per_s", _fmt(c.max_diffusion_um2_per_s), "",
                 f"√(2Dτ) = R at τ = {1e3 * c.latency_s:g} ms, R = {c.radius_um:g} µm "
                 f"(radius ≥ {c.min_radius_nm:.3g} nm)"))
    head = "<tr><th>quantity</th><th>value</th><th>±</th><th>method</th></tr>"
    main_html = ('<table id="trap-main"><caption>Trap results</caption>' + head + "".join(
        f'<tr><td class="k">{html.escape(n)}</td><td>{v}</td><td>{e}</td><td class="t">{m}'
        "</td></tr>" for n, v, e, m in main) + "</table>")
    det = []
    for name, method, est_fit, key in est:
        v, e, st = _fit_cells(est_fit, key)
        det.append(f'<tr><td class="k">{html.escape(name)}</td><td>{v}</td><td>{e}</td>'
                   f'<td class="t">{html.escape(method)}</td><td class="t">{st}</td></tr>')
    for axis in ("x", "y"):
        a = (tr or {}).get(axis) or {}
        for fname in ("psd_fit", "psd_fit_blur_corrected"):
            if fname in a:
                for key in ("corner_frequency_hz", "diffusion_um2_per_s"):
                    v, e, st = _fit_cells(a[fname], key)
                    det.append(f'<tr><td class="k">{axis}.{fname}.{key}</td><td>{v}</td><td>'
                               f'{e}</td><td class="t">{html.escape(a[fname].get("method") or "")}'
                               f'</td><td class="t">{st}</td></tr>')
    details = ('<h3>Every estimate</h3><table id="trap-details"><tr><th>quantity</th><th>value'
               "</th><th>±</th><th>method</th><th>status</th></tr>" + "".join(det) + "</table>")
    if tr is not None:
        ts = tr["timestamps"]
        details += (f'<p class="note">PSD: {html.escape(tr["blur_correction"])}; time stamps '
                    f'{html.escape(ts["method"])}.</p>')
    return [("trap", "Trapping (Fig. 3)", main_html + "".join(figs) + details)]


def _sweep_sections(ds: SweepDataset, s: SweepSummary, page: Page, timing: str = ""
                    ) -> list[tuple[str, str, str]]:
    d = s.to_dict()
    figs = [
        page.figure(figures.sweep_rms(s), "Positional RMS in both axes vs gain.",
                    f"fig-{timing}-sweep-rms"),
        page.figure(figures.sweep_psd(s), "Frequency response (Welch PSD of x) per gain with "
                    "the delayed damped-oscillator fit; ω0 marked with +; displaced by a decade "
                    "per gain.", f"fig-{timing}-sweep-psd"),
        page.figure(figures.sweep_gamma_eff(s), "Fitted γ_eff vs gain with its linear fit; the "
                    "x-intercept predicts the instability gain.", f"fig-{timing}-sweep-gamma"),
    ]
    g = d["instability_gain_V_per_um"]
    text = (f"<p>Stretching voltage {_fmt(d['voltage_V'])} V. Smallest σx "
            f"{_fmt(d['best_sigma_x_um'])} µm at {_fmt(d['best_gain_V_per_um'])} V/µm. "
            + (f"γ_eff changes sign at {_fmt(g)} ± "
               f"{_fmt(d['instability_gain_err_V_per_um'])} V/µm (predicted instability)."
               if g is not None else '<span class="failed">instability gain: '
               + html.escape(d["fit_error"] or "no fit") + "</span>") + "</p>")
    return [(f"sweep-{timing}", f"Gain sweep (Fig. 4), {timing} timing",
             text + _row_table(d["gains"]) + "".join(figs))]


# ---------------------------------------------------------------------------------------------
# Stretch and sort
# ---------------------------------------------------------------------------------------------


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




def _learned_conformations(ds: StretchDataset, page: Page | None = None) -> str:
    """Labels of ``ekstretch classify`` (DIR/conformations.parquet): counts and extension time
    per class, example trajectories per class, and the unsupervised view of the dynamics."""
    page = page or Page()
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
        html_out += page.figure(figures.extension_by_class(curves), "Extension vs time since "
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
            html_out += page.figure(figure_dynamics(t_grid, cv, res), "Unsupervised view of "
                                    "the stretching dynamics: PCA of the normalised extension "
                                    "curves and profiles, k-means clusters (classes nobody "
                                    "defined).", "fig-dynamics-clusters")
    except (ValueError, OSError) as exc:
        html_out += f"<p class=\"note\">No unsupervised view: {html.escape(str(exc))}</p>"
    return html_out



def _frames_of(ds: StretchDataset) -> Any:
    """All frame records of the run (``frames/``; a damaged chunk is left out)."""
    from ekstretch.data.reader import read_frames

    return read_frames(Path(ds.path), notes=[])


def relaxation_curves(frames: Any) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Extension vs time after field-off of every molecule with frame records in state
    ``relax``: ``(label, t since its first relax frame, extension_um)`` per visit."""
    if not len(frames) or "state" not in frames or "extension_um" not in frames:
        return []
    rel = frames[frames["state"] == "relax"].sort_values("t_s")
    if not len(rel):
        return []
    mid = rel["molecule_id"] if "molecule_id" in rel else np.full(len(rel), -1)
    out = []
    for m, grp in rel.groupby(np.asarray(mid), sort=False):
        t = grp["t_s"].to_numpy(float)
        e = grp["extension_um"].to_numpy(float)
        label = f"#{int(m)}" if int(m) >= 0 else "relax"
        out.append((label, t - t[0], e))
    return out


def _relaxation_html(frames: Any, page: Page, fig_id: str) -> str:
    curves = relaxation_curves(frames)
    if not curves:
        return (f'<p class="note" id="{fig_id}">Relaxation after field-off: not recorded '
                "(no frame records in state <code>relax</code> in this run).</p>")
    return page.figure(figures.relaxation_curves(curves), "Relaxation after field-off: "
                       "extension vs time since the field went off (frame records in state "
                       f"relax), {len(curves)} molecules.", fig_id)


def _stretch_flow(ds: StretchDataset) -> tuple[float | None, float | None]:
    """(strain_rate_per_s, relaxation_time_s) of the stretch phase (summary.json or run.json)."""
    from ekstretch.analysis.report_conditions import _num

    sm = ds.summary or {}
    cal = ds.run.get("calibration") or {}
    plan = ds.run.get("plan") or {}
    rate = _num(sm.get("strain_rate_per_s"))
    if rate is None:
        per_v, vs = _num(cal.get("strain_rate_per_s_per_V")), _num(plan.get("stretch_V"))
        rate = per_v * vs if per_v is not None and vs is not None else None
    tau = _num(((ds.run.get("settings") or {}).get("object") or {}).get("relaxation_time_s"))
    return rate, tau


def _wi_points(ds: StretchDataset, s: StretchSummary, frames: Any, name: str
               ) -> list[tuple[str, float, float]]:
    """Per clean molecule ``(name, Wi, final extension)``; Wi from the recorded Vs of its
    stretch frames × the calibrated strain rate per volt × τ."""
    from ekstretch.analysis.report_conditions import _num

    _, tau = _stretch_flow(ds)
    per_v = _num((ds.run.get("calibration") or {}).get("strain_rate_per_s_per_V"))
    if tau is None or per_v is None or not len(frames) or "molecule_id" not in frames:
        return []
    st = frames[(frames["state"] == "stretch")]
    vs = ((st["V1_V"] + st["V2_V"]) / 2).groupby(st["molecule_id"]).mean()
    pts = []
    for m in s.clean:
        if m.molecule_id in vs.index and math.isfinite(m.final_extension_um):
            pts.append((name, float(vs[m.molecule_id]) * per_v * tau, m.final_extension_um))
    return pts


def _stretch_sections(ds: StretchDataset, s: StretchSummary, page: Page,
                      frames: Any) -> list[tuple[str, str, str]]:
    d = s.to_dict()
    rate, tau = _stretch_flow(ds)
    obj = (ds.run.get("settings") or {}).get("object") or {}
    figs = [
        page.figure(figures.first_molecules(s), "The first ten molecules trapped and stretched "
                    "in series.", "fig-stretch-series"),
        page.figure(figures.stretch_aligned(s), "Extension vs time since field-on (intact, "
                    "unperturbed molecules); the first ten in black.", "fig-stretch-aligned"),
    ]
    if rate is not None:
        figs.append(page.figure(figures.extension_vs_strain(s, rate), "Extension vs "
                                "accumulated strain ε = ε̇·t since field-on.",
                                "fig-stretch-strain"))
    else:
        figs.append('<p class="note" id="fig-stretch-strain">Extension vs strain: no calibrated '
                    "strain rate in run.json.</p>")
    pts = _wi_points(ds, s, frames, Path(ds.path).name)
    if pts:
        figs.append(page.figure(figures.extension_vs_wi(pts, obj.get("contour_length_um")),
                                "Final extension vs Weissenberg number Wi = ε̇·τ (ε̇ from the "
                                "recorded Vs of each molecule's stretch; τ = "
                                f"{tau:.3g} s, the object's relaxation time); one strain rate "
                                "per run: ekstretch analyze RUN RUN … compares several.",
                                "fig-stretch-wi"))
    else:
        figs.append('<p class="note" id="fig-stretch-wi">Extension vs Wi: not defined (no '
                    "relaxation time for this object, or no calibrated strain rate).</p>")
    figs.append(page.figure(figures.extension_time_histogram(s), "Histogram of the extension "
                            "time (first reaching 90 % of the final extension); counts are "
                            "molecules.", "fig-extension-time"))
    counts = d["conformation_counts"]
    figs.append(page.figure(figures.counts_bar(counts, title="intact, unperturbed molecules, "
                                               f"classified at {100 * s.conformation_fraction:g}"
                                               " % of the final extension"),
                            "Conformation counts (intensity-profile classifier).",
                            "fig-conformation-counts"))
    figs.append(_relaxation_html(frames, page, "fig-stretch-relaxation"))
    budget = (ds.summary or {}).get("time_in_state_s") or {}
    if any((v or {}).get("per_molecule_s") is not None for v in budget.values()):
        figs.append(page.figure(figures.time_budget(budget), "Time budget: mean time per "
                                "finished molecule in each state of the protocol "
                                "(summary.json time_in_state_s).", "fig-time-budget"))
    examples = pick_examples(s)
    snaps = [(m, _snapshot_times(m)) for m in examples]
    if examples:
        figs.append(page.figure(figures.conformation_examples(snaps), "Selected trajectories "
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
            figs.append(page.figure(figures.conformation_snapshots(rows, ds.pixel_um),
                                    "Snapshots at the marked times (inverted intensity; "
                                    "scale bar 5 µm).", "fig-conformation-snapshots"))
    text = (f"<p>{d['molecules_recorded']} molecules recorded, {d['molecules_clean']} fully "
            f"stretched, intact and unperturbed; median extension time "
            f"{_fmt(d['median_extension_time_s'])} s; one molecule every "
            f"{_fmt(d['seconds_per_molecule'])} s; strain rate {_fmt(rate)} 1/s"
            + (f", Wi = {_fmt(rate * tau)}" if rate is not None and tau else "") + ".</p>"
            + _row_table([{"conformation": k, "molecules": v} for k, v in counts.items()],
                         "conformation-counts"))
    sections = [("stretch", "Stretching (Fig. 5)", text + "".join(figs))]
    learned = _learned_conformations(ds, page)
    if learned:
        sections.append(("conformations", "Conformations, learned (Fig. 5d–e)", learned))
    sort_col = next((c for c in SORT_COLUMNS if c in ds.molecules.columns), None)
    if sort_col is not None:
        sm = ds.summary or {}
        keys = [k for k in ("sorted", "sent_left", "sent_right", "classified", "unsorted",
                            "lost", "move_timeouts", "move_rms_error_um_median",
                            "molecules_per_hour") if k in sm]
        keys += sorted(k for k in sm if k.startswith(("sent_", "classified_"))
                       and k not in keys and not is_truth_key(k))
        table = _kv_table({k: sm[k] for k in keys}, table_id="sort-decisions") if keys else ""
        note = ('<p class="note">Purity, recovery and the confusion table are measured against '
                'the twin\'s true classes: see <a href="#truth">Twin ground truth</a>.</p>')
        sections.append(("sort", "Sorting (Fig. 6)", table + note + _sort_inner(ds, sort_col,
                                                                               page)
                         + _relaxation_html(frames, page, "fig-sort-relaxation")))
    return sections


def _sort_inner(ds: StretchDataset, sort_col: str, page: Page) -> str:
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
    return page.figure(figures.sort_trajectories(mols), "Per-molecule position along x (top) "
                       "and extension (bottom) through the sorting sequence (legend beside "
                       "the axes).", "fig-sort")


def confusion_rows(molecules: Any) -> list[dict[str, Any]]:
    """Sort confusion table: per true preset (twin) the molecules sent to each side."""
    if "true_preset" not in molecules or "side" not in molecules:
        return []
    df = molecules[molecules["side"].fillna("").astype(str) != ""]
    rows = []
    for preset, grp in df.groupby(df["true_preset"].fillna("?").astype(str)):
        side = grp["side"].astype(str)
        rows.append({"true_preset": preset, "true_side": str(grp["true_side"].iloc[0])
                     if "true_side" in grp else None,
                     "sent_left": int((side == "left").sum()),
                     "sent_right": int((side == "right").sum())})
    return rows


def _stretch_truth(ds: StretchDataset, s: StretchSummary) -> str:
    """The truth part of a stretch/sort report beyond the flat keys: per-molecule true
    columns counted, and the sort confusion table."""
    out = ""
    mols = ds.molecules
    true_cols = [c for c in mols.columns if str(c).startswith("true_")
                 and str(mols[c].dtype) in ("bool", "boolean", "object")]
    counts = {}
    for c in true_cols:
        v = mols[c]
        if str(v.dtype) in ("bool", "boolean"):
            counts[f"molecules_{c}"] = int(v.fillna(False).astype(bool).sum())
    if counts:
        out += "<h3>Molecules by their true state</h3>" + _kv_table(counts)
    conf = confusion_rows(mols)
    if conf:
        out += ("<h3>Sorting confusion table (true preset × side sent)</h3>"
                + _row_table(conf, "sort-confusion"))
    return out


# ---------------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------------


def _meta(ds: Dataset) -> dict[str, Any]:
    """run.json (the start document) of a run-folder dataset ({} for a table)."""
    if isinstance(ds, StretchDataset):
        return ds.run
    p = Path(ds.path)
    if p.is_dir() and (p / "run.json").exists():
        try:
            return dict(json.loads((p / "run.json").read_text()))
        except (OSError, ValueError):
            return {}
    return {}


def build_report(ds: Dataset, summary: TrapSummary | SweepSummary | StretchSummary,
                 figures_dir: str = "report_figures", nperseg: int = 256,
                 svg: bool = True) -> Report:
    """The report of ``ds`` with its ``summary``: HTML text and figures (see the module
    docstring); ``figures_dir`` is where :meth:`Report.write` puts the figure files, relative
    to the HTML."""
    page = Page(figures_dir, svg=svg)
    d = summary.to_dict()
    meta = _meta(ds)
    run_summary = dict(getattr(ds, "summary", None) or {})
    kind = meta.get("run_kind", ds.kind)
    title = f"ekstretch report — {kind}: {Path(ds.path).name}"
    truth_extra = ""
    if isinstance(ds, TrapDataset | TableDataset):
        assert isinstance(summary, TrapSummary)
        sections = _trap_sections(ds, summary, page, nperseg)
        skip: tuple[str, ...] = ()
    elif isinstance(ds, SweepDataset):
        assert isinstance(summary, SweepSummary)
        sections = _sweep_sections(ds, summary, page, ds.timing)
        for tm, other in ds.others.items():
            from ekstretch.analysis.summary import sweep_summary

            s2 = sweep_summary(other.held, nperseg, voltage_V=other.voltage_V,
                               temperature_K=other.temperature_K)
            sections += _sweep_sections(other, s2, page, tm)
        skip = ("gains",)
    elif isinstance(ds, StretchDataset):
        assert isinstance(summary, StretchSummary)
        sections = _stretch_sections(ds, summary, page, _frames_of(ds))
        truth_extra = _stretch_truth(ds, summary)
        skip = ()
    else:
        raise TypeError(f"not a dataset: {type(ds).__name__}")
    measured, truth = split_truth({k: v for k, v in d.items() if k not in skip})
    run_measured, run_truth = split_truth(run_summary)
    if isinstance(ds, TableDataset):
        cond = [Condition("source", str(ds.path), "trajectory table (not a run folder)",
                          "option"),
                Condition("frame_s", ds.trajectory.frame_s, "frame time, s", "table / "
                          "--frame-ms"),
                Condition("exposure_s", ds.exposure_s, "exposure, s (none: no blur "
                          "correction)", "--exposure-ms"),
                Condition("temperature_K", ds.temperature_K, "temperature, K", "default")]
    else:
        cond = conditions(meta, run_summary)
    out = [conditions_section(cond)]
    out += sections
    out.append(("summary", "Analysis", _kv_table(measured)))
    if run_measured:  # the run's one summary (summary.json), the same names everywhere
        out.append(("run-summary", "Run summary (summary.json)",
                    _kv_table({k: v for k, v in run_measured.items()
                               if k != "time_in_state_s"})))
    out.append(truth_section({**run_truth, **truth}, truth_extra))
    out.append(page.files_section())
    raw = json.dumps(d, indent=1, default=str)
    out.append(("numbers", "Numbers (JSON)", f"<pre>{html.escape(raw)}</pre>"))
    text = render_html(title, intro_html(ds.path), out)
    return Report(text, tuple(page.figures), figures_dir)
