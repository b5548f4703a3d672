"""The one summary of a run, computed from its dataset (protocols compute no numbers).

:func:`summarize_run` reads a run folder (:func:`ekstretch.data.reader.open_run`) and returns the
flat ``summary.json`` dict for its kind — the same names in summary.json, the report and the
dashboard, units in every name that has one, integers as integers, None for "not defined".
Common keys (every kind): ``run_kind``, ``object``, ``seed``, ``backend``, ``software_version``,
``stop_reason``, ``error``, ``frames``, ``dropped_frames``, ``overruns``, ``camera_rearms``,
``paused_s``, ``control_path_median_ms``, ``control_path_p999_ms``, ``control_path_max_ms``,
``wall_s``, ``sessions``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from ekstretch.data.reader import RunData, open_run
from ekstretch.engine.documents import json_safe


def _f(v: Any) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def common_fields(run: RunData) -> dict[str, Any]:
    """The keys every run kind's summary has."""
    m = run.meta
    s = run.settings
    stops = run.of_kind("stop")
    out: dict[str, Any] = {
        "run_kind": run.run_kind,
        "object": (s.get("object") or {}).get("name"),
        "seed": m.get("seed"),
        "backend": m.get("backend"),
        "hardware_profile": m.get("hardware_profile"),
        "software_version": m.get("software_version"),
        "sessions": int(m.get("sessions", 1)),
        "frame_time_s": (s.get("timing") or {}).get("frame_s"),
        "exposure_s": (s.get("timing") or {}).get("exposure_s"),
    }
    if stops:
        last = stops[-1]
        out.update(
            stop_reason=last.get("stop_reason"), error=last.get("error"),
            frames=int(sum(d.get("frames", 0) for d in stops)),
            dropped_frames=int(sum(d.get("dropped_frames", 0) for d in stops)),
            overruns=int(sum(d.get("overruns", 0) for d in stops)),
            camera_rearms=int(sum(d.get("rearms", 0) for d in stops)),
            paused_s=float(sum(d.get("paused_s", 0.0) for d in stops)),
            wall_s=float(sum(d.get("wall_s", 0.0) for d in stops)),
        )
    else:
        out.update(stop_reason="killed", error="the run has no stop record (killed?)",
                   frames=int(len(run.frames)))
    if "track_flags" in run.frames:
        fl = run.frames["track_flags"].astype(str)
        st = run.frames["track_status"].astype(str)
        out.update(frames_merged=int(fl.str.contains("merged").sum()),
                   frames_jumped=int(fl.str.contains("jumped").sum()),
                   frames_recovered=int(fl.str.contains("recovered").sum()),
                   frames_lost_merged=int((st == "lost_merged").sum()))
    ctl = run.of_kind("control")
    out.update(controls=len(ctl), controls_refused=sum(1 for d in ctl if not d.get("accepted")))
    cp = run.frames["control_path_us"].to_numpy(float) if "control_path_us" in run.frames \
        else np.zeros(0)
    out.update(control_path_median_ms=_f(np.median(cp) / 1e3) if cp.size else None,
               control_path_p999_ms=_f(np.percentile(cp, 99.9) / 1e3) if cp.size else None,
               control_path_max_ms=_f(cp.max() / 1e3) if cp.size else None)
    return out


def hold_statistics(frames: pd.DataFrame, frame_s: float, exposure_s: float,
                    strain_rate_per_s: float, drift_um_per_s_per_V: float,
                    temperature_K: float, delay_frames: int) -> dict[str, Any]:
    """Trap statistics of the ``hold`` frames (µm, s, nN/m).

    ``diffusion_um2_per_s`` (± ``diffusion_err_um2_per_s``) comes from the x increments with the
    applied motion taken out — strain flow and the commanded drift from the recorded V1 − V2,
    acting after each frame's recorded delay — corrected for exposure averaging
    (:func:`ekstretch.analysis.trap_stats.diffusion_from_increments`).
    ``delay_frames``: 0 when the voltages recorded with frame n act from frame n on (``asap``),
    1 when they act one frame later (``frame`` timing).
    """
    from ekstretch.analysis.trap_stats import positional_rms_um, stiffness_nN_per_m

    hold = frames[frames["state"] == "hold"] if len(frames) else frames
    x = hold["x_um"].to_numpy(float) if len(hold) else np.zeros(0)
    y = hold["y_um"].to_numpy(float) if len(hold) else np.zeros(0)
    t = hold["t_s"].to_numpy(float) if len(hold) else np.zeros(0)
    ok = np.isfinite(x)
    out: dict[str, Any] = {
        "hold_frames": int(len(hold)),
        "trapped_s": float(t[-1] - t[0] + frame_s) if len(hold) else 0.0,
        "sigma_x_um": positional_rms_um(x[ok]) if ok.sum() > 1 else None,
        "sigma_y_um": positional_rms_um(y[ok]) if ok.sum() > 1 else None,
        "mean_x_um": float(np.mean(x[ok])) if ok.any() else None,
        "mean_y_um": float(np.mean(y[ok])) if ok.any() else None,
    }
    sx = out["sigma_x_um"]
    out["stiffness_x_nN_per_m"] = (float(stiffness_nN_per_m(sx, temperature_K))
                                   if sx else None)
    out["diffusion_um2_per_s"] = None
    if not (math.isfinite(strain_rate_per_s) and math.isfinite(drift_um_per_s_per_V)):
        out["diffusion_method"] = "not computed: no calibrated strain rate and drift per volt"
    elif len(hold) > 10:
        from ekstretch.analysis.trap_stats import diffusion_from_increments

        if "delay_s" in hold and np.isfinite(hold["delay_s"]).any():
            delay = float(np.nanmedian(hold["delay_s"].to_numpy(float))) / frame_s
        else:
            delay = float(delay_frames)
        dv = (hold["V1_V"].to_numpy(float) - hold["V2_V"].to_numpy(float)) / 2
        fit = diffusion_from_increments(t, x, dv, strain_rate_per_s, drift_um_per_s_per_V,
                                        frame_s, exposure_s, delay)
        d = fit.to_dict()
        out["diffusion_um2_per_s"] = d.get("diffusion_um2_per_s")
        out["diffusion_err_um2_per_s"] = d.get("diffusion_um2_per_s_err")
        out["diffusion_method"] = fit.method if fit.ok else f"failed: {fit.reason}"
    return out


def _trap_like(run: RunData, frames: pd.DataFrame, plan: dict[str, Any]) -> dict[str, Any]:
    s = run.settings
    cal = run.meta.get("calibration") or {}
    vs = float(plan.get("voltage_V", (s.get("control") or {}).get("stretch_voltage_V", 0.0)))
    timing = plan.get("timing", (s.get("control") or {}).get("timing", "asap"))
    strain = float(cal.get("strain_rate_per_s_per_V", math.nan)) * vs
    drift = float(cal.get("drift_um_per_s_per_V", math.nan))
    ts = s.get("timing") or {}
    out = hold_statistics(frames, float(ts["frame_s"]), float(ts["exposure_s"]), strain, drift,
                          float((s.get("device") or {}).get("temperature_K", 293.15)),
                          1 if timing == "frame" else 0)
    out.update(timing=timing, voltage_V=vs, gain_V_per_um=_f(plan.get("gain_V_per_um")),
               frame_time_s=float(ts["frame_s"]), exposure_s=float(ts["exposure_s"]),
               strain_rate_per_s=_f(strain), drift_um_per_s_per_V=_f(drift),
               reached_hold=bool(out["hold_frames"] > 0),
               diffusion_configured_um2_per_s=_f((s.get("object") or {}).get(
                   "diffusion_um2_per_s")))
    return out


def trap_summary_fields(run: RunData) -> dict[str, Any]:
    """summary.json of a trap run."""
    out = common_fields(run)
    out.update(_trap_like(run, run.frames, run.meta.get("plan") or {}))
    ends = run.of_kind("event", "segment_end")
    if ends:
        out["outcome"] = ends[-1]["data"].get("stop_reason")
    out["escaped"] = out.get("outcome") == "escaped"
    out["lost"] = out.get("outcome") == "lost"
    return out


def sweep_rows(run: RunData) -> pd.DataFrame:
    """One row per (timing, gain) segment of a sweep: its hold statistics and ringing."""
    from ekstretch.analysis.spectra import ringing_frequency_hz

    plan = run.meta.get("plan") or {}
    starts = {d["data"]["segment"]: d["data"] for d in run.of_kind("event", "segment_start")}
    ends = {d["data"]["segment"]: d["data"] for d in run.of_kind("event", "segment_end")}
    rows = []
    frame_s = float(run.settings["timing"]["frame_s"])
    for seg, info in sorted(starts.items()):
        if seg not in ends:
            continue
        fr = run.frames[run.frames["segment"] == seg] if len(run.frames) else run.frames
        seg_plan = {**plan, "gain_V_per_um": info["gain_V_per_um"], "timing": info["timing"]}
        r = _trap_like(run, fr, seg_plan)
        hold = fr[fr["state"] == "hold"] if len(fr) else fr
        x = hold["x_um"].to_numpy(float) if len(hold) else np.zeros(0)
        x = x[np.isfinite(x)]
        r["ringing_hz"] = _f(ringing_frequency_hz(x, frame_s)) if x.size >= 256 else None
        r.update(segment=int(seg), stop_reason=ends[seg].get("stop_reason"),
                 error=ends[seg].get("error"))
        rows.append(r)
    return pd.DataFrame(rows)


def sweep_summary_fields(run: RunData) -> dict[str, Any]:
    """summary.json of a sweep run (the table of rows is sweep.parquet)."""
    out = common_fields(run)
    plan = run.meta.get("plan") or {}
    df = sweep_rows(run)
    out.update(voltage_V=_f(plan.get("voltage_V")), timings=plan.get("timings"),
               gains_V_per_um=plan.get("gains_V_per_um"), hold_s_per_gain=_f(plan.get("hold_s")),
               segments_done=int(len(df)))
    for tm in plan.get("timings") or []:
        sub = df[(df["timing"] == tm) & (df["stop_reason"] == "completed")] if len(df) else df
        sub = sub[sub["sigma_x_um"].notna()] if len(sub) else sub
        best = (sub.iloc[int(np.argmin(sub["sigma_x_um"].to_numpy(float)))] if len(sub)
                else None)
        out[f"best_gain_V_per_um_{tm}"] = None if best is None else _f(best["gain_V_per_um"])
        out[f"best_sigma_x_um_{tm}"] = None if best is None else _f(best["sigma_x_um"])
    return out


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
    out.update(time_in_state(run, n))
    if "true_broken" in df.columns and n:
        out.update(_flag_scores(done))
    return out


def experiment_time_s(run: RunData) -> float:
    """Experiment time covered by the run's sessions, s."""
    t = 0.0
    for d in run.events:
        t = max(t, float(d.get("t_s") or 0.0))
    return t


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


def summarize_run(root: Any) -> dict[str, Any]:
    """summary.json of any run folder (dispatch on its kind), valid JSON."""
    run = open_run(root)
    kind = run.run_kind
    if kind == "trap":
        out = trap_summary_fields(run)
    elif kind == "sweep":
        out = sweep_summary_fields(run)
    elif kind in ("stretch", "sort"):
        out = stretch_summary_fields(run)
        if kind == "sort":
            from ekstretch.protocols.sort import summarize_sort

            out.update(summarize_sort(run.molecules, out["elapsed_s"]))
    else:
        out = common_fields(run)
    return json_safe(out)
