"""``ekstretch analyze`` (the numbers) and ``ekstretch report`` (one self-contained HTML file)
of a run folder (trap, sweep, stretch) or a plain trajectory table (CSV/Parquet with
``t_s, x_um[, y_um]``)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click


def _analysis_options(f: Callable) -> Callable:
    """Options shared by analyze and report."""
    opts = [
        click.option("--conformation-fraction", type=click.FloatRange(0, 1, min_open=True),
                     default=0.5, show_default=True,
                     help="Stretch runs: classify the conformation when the extension first "
                          "reaches this fraction of its final value."),
        click.option("--no-conformations", is_flag=True,
                     help="Stretch runs: skip reading the videos (no conformation classes)."),
        click.option("--nperseg", type=click.IntRange(min=8), default=256, show_default=True,
                     help="Sweeps: Welch segment length, frames."),
        click.option("--latency-ms", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="Latency of the confinement estimate, ms [default: one frame]."),
        click.option("--radius-um", type=click.FloatRange(min=0, min_open=True), default=0.5,
                     show_default=True, help="Radius of the confinement estimate, µm."),
        click.option("--frame-ms", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="Frame time, ms: needed for tables without t_s or with irregular "
                          "t_s; overrides a run's settings."),
        click.option("--exposure-ms", type=click.FloatRange(min=0), default=None,
                     help="Camera exposure per frame, ms, for the motion-blur correction of "
                          "the stiffness [default: the run's settings; none for tables]."),
    ]
    for o in opts:
        f = o(f)
    return f


def _load_and_analyze(path: str, exposure_ms: float | None, frame_ms: float | None,
                      radius_um: float, latency_ms: float | None, nperseg: int,
                      no_conformations: bool, conformation_fraction: float,
                      progress: bool) -> tuple[Any, Any]:
    from ekstretch.analysis.datasets import AnalysisInputError, load_dataset
    from ekstretch.analysis.summary import analyze as run_analysis

    try:
        ds = load_dataset(path, exposure_s=None if exposure_ms is None else exposure_ms / 1e3,
                          frame_s=None if frame_ms is None else frame_ms / 1e3)
        summary = run_analysis(
            ds, confinement_radius_um=radius_um,
            latency_s=None if latency_ms is None else latency_ms / 1e3, nperseg=nperseg,
            conformation_fraction=conformation_fraction, classify=not no_conformations,
            progress=progress)
    except AnalysisInputError as exc:
        raise click.ClickException(str(exc)) from None
    except ValueError as exc:
        raise click.ClickException(f"{path}: cannot analyse: {exc}") from None
    return ds, summary


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else "–"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items() if x)
    return str(v)


def _human(d: dict[str, Any]) -> str:
    lines = []
    gains = d.get("gains")
    for k, v in d.items():
        if k == "gains":
            continue
        lines.append(f"  {k:<42} {_fmt(v)}")
    if gains:
        lines.append("  G (V/µm)  σx (µm)  σy (µm)  ringing (Hz)  γ_eff (1/s)  ω0 (rad/s)")
        for r in gains:
            lines.append(f"  {_fmt(r['gain_V_per_um']):>8}  {_fmt(r['sigma_x_um']):>7}  "
                         f"{_fmt(r['sigma_y_um']):>7}  {_fmt(r['ringing_hz']):>12}  "
                         f"{_fmt(r['gamma_eff_per_s']):>11}  {_fmt(r['omega0_rad_per_s']):>10}")
    return "\n".join(lines)


def _fit_line(name: str, fit: dict[str, Any], keys: tuple[tuple[str, str, str], ...]) -> str:
    if not fit.get("ok"):
        return f"  {name:<34} failed: {fit.get('reason')}"
    parts = []
    for key, label, unit in keys:
        v, e = fit.get(key), fit.get(f"{key}_err")
        if v is not None:
            parts.append(f"{label} {_fmt(v)} ± {_fmt(e)} {unit}".rstrip())
    return f"  {name:<34} " + ", ".join(parts)


def _trace_human(d: dict[str, Any]) -> str:
    ts = d["timestamps"]
    lines = [f"trace: {d['source']} ({d['n_samples']} samples, {d['frame_s'] * 1e3:.4g} ms "
             f"steps, {_fmt(d['duration_s'])} s, {d['temperature_K']:.5g} K)"]
    for note in d["notes"]:
        lines.append(f"  warning: {note}")
    lines.append(f"  time stamps: {ts['method']} — {ts['reason']}")
    if ts.get("n_interpolated_in_gaps"):
        lines.append(f"  warning: {ts['n_interpolated_in_gaps']} grid points interpolated "
                     "across gaps longer than 1.5 steps")
    lines.append(f"  blur correction: {d['blur_correction']}")
    psd_keys = (("corner_frequency_hz", "f_c", "Hz"), ("diffusion_um2_per_s", "D", "µm²/s"),
                ("stiffness_nN_per_m", "k", "nN/m"))
    for axis in ("x", "y"):
        a = d.get(axis)
        if a is None:
            continue
        lines.append(f" {axis}: σ = {_fmt(a['sigma_um'])} µm, mean {_fmt(a['mean_um'])} µm")
        lines.append(_fit_line("stiffness, equipartition", a["equipartition"],
                               (("stiffness_nN_per_m", "k", "nN/m"),)))
        if "equipartition_blur_corrected" in a:
            e = a["equipartition_blur_corrected"]
            lines.append(f"  {'  blur-corrected':<34} k {_fmt(e.get('stiffness_nN_per_m'))} "
                         f"nN/m (S = {_fmt(e.get('blur_factor'))})" if e["ok"] else
                         f"  {'  blur-corrected':<34} failed: {e['reason']}")
        lines.append(_fit_line("PSD fit, no blur correction", a["psd_fit"], psd_keys))
        if "psd_fit_blur_corrected" in a:
            lines.append(_fit_line("PSD fit, blur-corrected", a["psd_fit_blur_corrected"],
                                   psd_keys))
    r = d["recommended"]
    lines.append(f"  use: {r['method']}: k = {_fmt(r['stiffness_x_nN_per_m'])} nN/m, "
                 f"f_c = {_fmt(r['corner_frequency_x_hz'])} Hz, "
                 f"D = {_fmt(r['diffusion_x_um2_per_s'])} µm²/s"
                 + (f" (failed: {r['reason']})" if r["reason"] else ""))
    return "\n".join(lines)


def _analyze_table(path: str, exposure_ms: float | None, frame_ms: float | None,
                   temperature_K: float, radius_um: float, latency_ms: float | None,
                   nperseg: int) -> dict[str, Any]:
    from ekstretch.analysis.traces import analyze_trace, check_temperature_K, read_trace

    try:
        check_temperature_K(temperature_K, Path(path).name)
        trace = read_trace(path, frame_ms=frame_ms)
        return analyze_trace(trace, temperature_K=temperature_K,
                             exposure_s=None if exposure_ms is None else exposure_ms / 1e3,
                             nperseg=nperseg, confinement_radius_um=radius_um,
                             latency_s=None if latency_ms is None else latency_ms / 1e3)
    except ValueError as exc:  # TraceInputError and any invalid argument
        raise click.ClickException(str(exc)) from None


@click.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path(exists=True))
@_analysis_options
@click.option("--temperature-K", "temperature_K", type=float, default=None,
              help="Tables: temperature for k_BT, K (0 < T ≤ 1000) [default: 293.15]. Run "
                   "folders use their settings.")
@click.option("--json", "as_json", is_flag=True, help="Print the numbers as JSON.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Several run folders: write the combined tables here (runs.parquet, "
                   "molecules.parquet).")
@click.option("--report", "report_file", type=click.Path(dir_okay=False), default=None,
              help="Several run folders: write the combined HTML report here [default: "
                   "OUT/report.html with --out].")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Several run folders: analyse them on a local Dask cluster of N processes.")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Several run folders: analyse them on an existing Dask cluster.")
def analyze(paths, exposure_ms, frame_ms, radius_um, latency_ms, nperseg, no_conformations,
            conformation_fraction, temperature_K, as_json, out_dir, report_file, workers,
            scheduler) -> None:
    """Analyse a run folder (trap, sweep, stretch) or a trajectory table (CSV/TSV/Parquet with
    t_s, x_um[, y_um], or one column of x_um with --frame-ms): positional RMS, stiffness
    (equipartition and from the PSD fit, with the motion-blur correction), corner frequency,
    diffusion coefficient, confinement estimate; gain-sweep spectra, γ_eff fit and
    instability gain; extension times and conformations.

    Several run folders (or --out/--workers/--scheduler/--report) are a batch: one row per run
    and one per recorded molecule of every run, as Dask tasks with --workers/--scheduler (the
    same numbers as one after another), and a combined HTML report (OUT/report.html with
    --out, or --report FILE)."""
    if len(paths) > 1 or out_dir or workers or scheduler or report_file:
        return _batch(paths, exposure_ms, frame_ms, radius_um, latency_ms, nperseg,
                      no_conformations, conformation_fraction, as_json, out_dir, workers,
                      scheduler, report_file)
    path = paths[0]
    if Path(path).is_file():
        from ekstretch.analysis.theory import DEFAULT_TEMPERATURE_K

        d = _analyze_table(path, exposure_ms, frame_ms,
                           DEFAULT_TEMPERATURE_K if temperature_K is None else temperature_K,
                           radius_um, latency_ms, nperseg)
        d = {"path": str(Path(path)), **d}
        click.echo(json.dumps(d, indent=2, allow_nan=False) if as_json else _trace_human(d))
        return
    if temperature_K is not None:
        raise click.ClickException("--temperature-K applies to trace tables; a run folder "
                                   "uses the temperature in its settings.json")
    ds, summary = _load_and_analyze(path, exposure_ms, frame_ms, radius_um, latency_ms, nperseg,
                                    no_conformations, conformation_fraction,
                                    progress=not as_json)
    d = {"path": str(Path(path)), **summary.to_dict()}
    if as_json:
        click.echo(json.dumps(d, indent=2, default=str))
    else:
        click.echo(f"{ds.kind}: {path}")
        click.echo(_human({k: v for k, v in d.items() if k not in ("path", "kind")}))


def _batch(paths, exposure_ms, frame_ms, radius_um, latency_ms, nperseg, no_conformations,
           conformation_fraction, as_json, out_dir, workers, scheduler,
           report_file=None) -> None:
    """``ekstretch analyze DIR DIR …``: the combined tables of many run folders."""
    from ekstretch.batch import batch_analyze

    if workers is not None and scheduler is not None:
        raise click.UsageError("give --workers (a local cluster) or --scheduler, not both")
    files = [p for p in paths if Path(p).is_file()]
    if files:
        raise click.UsageError(f"{files[0]}: a batch analyses run folders, not tables")
    options = {"confinement_radius_um": radius_um, "nperseg": nperseg,
               "latency_s": None if latency_ms is None else latency_ms / 1e3,
               "conformation_fraction": conformation_fraction, "classify": not no_conformations,
               "exposure_s": None if exposure_ms is None else exposure_ms / 1e3,
               "frame_s": None if frame_ms is None else frame_ms / 1e3}
    client = None
    if workers or scheduler:
        from ekstretch.study import open_client

        client = open_client(workers, scheduler)
        if not as_json:
            click.echo(f"Dask dashboard: {client.dashboard_link}", err=True)
    try:
        runs, mols = batch_analyze(list(paths), options, client)
    finally:
        if client is not None:
            cluster = getattr(client, "cluster", None)
            client.close()
            if cluster is not None and scheduler is None:
                cluster.close()
    if out_dir:
        from ekstretch.data.writer import write_parquet_atomic

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        write_parquet_atomic(runs, Path(out_dir) / "runs.parquet")
        write_parquet_atomic(mols, Path(out_dir) / "molecules.parquet")
    report_path = Path(report_file) if report_file else (Path(out_dir) / "report.html"
                                                         if out_dir else None)
    if report_path is not None:
        from ekstretch.analysis.report import figures_dir_for
        from ekstretch.analysis.report_batch import build_batch_report

        try:
            build_batch_report(runs, mols, figures_dir_for(report_path)).write(report_path)
        except OSError as exc:
            raise click.ClickException(f"cannot write {report_path}: {exc}") from None
    if as_json:
        for row in runs.to_dict("records"):
            click.echo(json.dumps({k: (None if isinstance(v, float) and v != v else v)
                                   for k, v in row.items()}, allow_nan=False, default=str))
    else:
        cols = [c for c in ("path", "kind", "error") if c in runs.columns]
        click.echo(runs[cols].to_string(index=False))
        click.echo(f"{len(runs)} runs, {len(mols)} molecules"
                   + (f"; wrote {out_dir}/runs.parquet and molecules.parquet" if out_dir else "")
                   + (f"; report {report_path}" if report_path else ""))
    bad = runs[runs["error"].notna()] if "error" in runs.columns else runs.iloc[:0]
    for r in bad.to_dict("records"):
        click.echo(f"{r['path']}: {r['error']}", err=True)
    if len(bad):
        raise SystemExit(1)


@click.command()
@click.argument("path", type=click.Path(exists=True))
@_analysis_options
@click.option("--out", "out_file", type=click.Path(dir_okay=False), default=None,
              help="HTML file to write [default: DIR/report.html, or TABLE.report.html].")
def report(path, exposure_ms, frame_ms, radius_um, latency_ms, nperseg, no_conformations,
           conformation_fraction, out_file) -> None:
    """Write one HTML report (figures embedded; every figure also as PNG and SVG in
    report_figures/ beside it): the run's conditions first, then the paper's figures for what
    the run holds — trap (Fig. 3), gain sweep (Fig. 4), stretching (Fig. 5), sorting (Fig. 6),
    calibration — and the twin's ground truth in its own section."""
    from ekstretch.analysis.report import build_report, figures_dir_for

    t0 = time.perf_counter()
    p = Path(path)
    out = Path(out_file) if out_file else (p / "report.html" if p.is_dir()
                                           else p.with_name(p.name + ".report.html"))
    if p.is_dir() and _run_kind(p) == "calibrate":
        from ekstretch.analysis.report_calibrate import build_calibrate_report

        try:
            rep = build_calibrate_report(p, figures_dir_for(out))
        except ValueError as exc:
            raise click.ClickException(f"{path}: cannot report: {exc}") from None
        kind = "calibrate"
    else:
        ds, summary = _load_and_analyze(path, exposure_ms, frame_ms, radius_um, latency_ms,
                                        nperseg, no_conformations, conformation_fraction,
                                        progress=True)
        rep = build_report(ds, summary, figures_dir_for(out), nperseg=nperseg)
        kind = ds.kind
    try:
        rep.write(out)
    except OSError as exc:
        raise click.ClickException(f"cannot write {out}: {exc}") from None
    click.echo(f"wrote {out} ({len(rep.html) / 1e6:.2f} MB, {kind}, {len(rep.figures)} "
               f"figures as PNG + SVG in {out.parent / rep.figures_dir}/, "
               f"{time.perf_counter() - t0:.1f} s)")


def _run_kind(p: Path) -> str | None:
    try:
        return json.loads((p / "run.json").read_text()).get("run_kind")
    except (OSError, ValueError, AttributeError):
        return None
