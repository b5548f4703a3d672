"""The report of a calibration run (``ekstretch calibrate``): what the calibration measured.

Same page as every report (:mod:`ekstretch.analysis.report`): the conditions table first, then
the calibration's results (stagnation point, strain rate and drift per volt with their
uncertainties, from ``summary.json`` and ``calibration.json``), the streak image with the
stagnation point (±σ) and a labelled scale bar, the held object's x, y and applied V1 − V2
through the open-loop steps, the running estimates against the number of steps
(``calibration_progress`` events), and the twin's errors against its truth in their own section.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ekstretch.analysis import figures
from ekstretch.analysis.report import (
    Page,
    Report,
    _kv_table,
    conditions_section,
    intro_html,
    render_html,
    truth_section,
)
from ekstretch.analysis.report_conditions import conditions, split_truth

__all__ = ["build_calibrate_report"]

_RESULT_KEYS = ("calibrated", "method", "stagnation_x_px", "stagnation_y_px",
                "stagnation_sigma_x_um", "stagnation_sigma_y_um", "strain_rate_per_s_per_V",
                "strain_rate_sigma_per_s_per_V", "drift_um_per_s_per_V",
                "drift_sigma_um_per_s_per_V", "objects_held", "frame_pairs",
                "experiment_time_s", "segment_stop_reasons")


def build_calibrate_report(path: str | Path, figures_dir: str = "report_figures",
                           svg: bool = True) -> Report:
    """The report of the calibration run folder ``path`` (ValueError if it is not one)."""
    from ekstretch.data.reader import open_run
    from ekstretch.data.runfolder import RunFolderError

    p = Path(path)
    try:
        run = open_run(p)
    except RunFolderError as exc:
        raise ValueError(str(exc)) from None
    if run.run_kind != "calibrate":
        raise ValueError(f"{p}: run kind {run.run_kind!r} is not a calibration")
    summary: dict[str, Any] = {}
    if (p / "summary.json").exists():
        summary = json.loads((p / "summary.json").read_text())
    cal: dict[str, Any] = {}
    if (p / "calibration.json").exists():
        cal = json.loads((p / "calibration.json").read_text())
    page = Page(figures_dir, svg=svg)
    measured, truth = split_truth(summary)
    results = {k: measured[k] for k in _RESULT_KEYS if k in measured}
    extra = cal.get("extra") or {}
    for k in ("strain_rate_per_s", "diffusion_um2_per_s", "gain_V_per_um", "offset_um"):
        if k in extra:
            results[f"calibration.extra.{k}"] = extra[k]
    figs = []
    pixel_um = float(cal.get("pixel_um") or (run.meta.get("calibration") or {}).get("pixel_um")
                     or (run.meta.get("plan") or {}).get("pixel_um") or 1.0)
    streak_path = p / "streak.npy"
    if streak_path.exists():
        img = np.load(streak_path)
        roi = cal.get("roi") or [0, 0, 0, 0]
        x0, y0 = (float(roi[0]), float(roi[1])) if roi[2] and roi[3] else (0.0, 0.0)
        stag = cal.get("stagnation_px")
        sig = cal.get("stagnation_sigma_px")
        point = None if stag is None else (float(stag[0]) - x0, float(stag[1]) - y0)
        figs.append(page.figure(
            figures.image_with_point(img, pixel_um, point, None if sig is None else
                                     (float(sig[0]), float(sig[1])),
                                     title="streak image (long exposure) with the stagnation "
                                     "point"),
            "Streak image of the sample in the flow (its region of the sensor) with the "
            "calibrated stagnation point (+, ±σ ellipse); scale bar in µm.",
            "fig-calibration-streak", narrow=True))
    else:
        figs.append('<p class="note" id="fig-calibration-streak">No streak image in this run '
                    "(tracer velocimetry or an older run).</p>")
    fr = run.frames
    held = fr[fr["state"].isin(["hold", "step"])] if len(fr) and "state" in fr else fr
    if len(held):
        figs.append(page.figure(
            figures.calibration_steps(held["t_s"], held["x_um"], held["y_um"],
                                      held["V1_V"] - held["V2_V"], held["state"]),
            "The held object: x, y and the applied V1 − V2 vs time; the open-loop steps "
            "(shaded) give the strain rate and the drift per volt.", "fig-calibration-steps"))
    progress = [d["data"] for d in run.of_kind("event", "calibration_progress")]
    if progress:
        figs.append(page.figure(figures.calibration_convergence(progress),
                                "Running estimates after each open-loop step "
                                "(calibration_progress events).",
                                "fig-calibration-convergence"))
    sections = [conditions_section(conditions(run.meta, summary)),
                ("calibration", "Calibration: what was measured",
                 _kv_table(results, table_id="calibration-results") + "".join(figs)),
                ("run-summary", "Run summary (summary.json)", _kv_table(measured)),
                truth_section(truth),
                page.files_section()]
    text = render_html(f"ekstretch report — calibrate: {p.name}", intro_html(p), sections)
    return Report(text, tuple(page.figures), figures_dir)
