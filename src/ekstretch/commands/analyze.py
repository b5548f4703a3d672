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


@click.command()
@click.argument("path", type=click.Path(exists=True))
@_analysis_options
@click.option("--json", "as_json", is_flag=True, help="Print the numbers as JSON.")
def analyze(path, exposure_ms, frame_ms, radius_um, latency_ms, nperseg, no_conformations,
            conformation_fraction, as_json) -> None:
    """Analyse a run folder (trap, sweep, stretch) or a trajectory table (CSV/Parquet with
    t_s, x_um[, y_um]): positional RMS, stiffness (with the motion-blur correction),
    confinement estimate; gain-sweep spectra, γ_eff fit and instability gain; extension
    times and conformations."""
    ds, summary = _load_and_analyze(path, exposure_ms, frame_ms, radius_um, latency_ms, nperseg,
                                    no_conformations, conformation_fraction,
                                    progress=not as_json)
    d = {"path": str(Path(path)), **summary.to_dict()}
    if as_json:
        click.echo(json.dumps(d, indent=2, default=str))
    else:
        click.echo(f"{ds.kind}: {path}")
        click.echo(_human({k: v for k, v in d.items() if k not in ("path", "kind")}))


@click.command()
@click.argument("path", type=click.Path(exists=True))
@_analysis_options
@click.option("--out", "out_file", type=click.Path(dir_okay=False), default=None,
              help="HTML file to write [default: DIR/report.html, or TABLE.report.html].")
def report(path, exposure_ms, frame_ms, radius_um, latency_ms, nperseg, no_conformations,
           conformation_fraction, out_file) -> None:
    """Write one self-contained HTML report (figures embedded) reproducing the paper's
    figures for what the run holds: trap (Fig. 3), gain sweep (Fig. 4), stretching (Fig. 5),
    sorting (Fig. 6)."""
    from ekstretch.analysis.report import build_report

    t0 = time.perf_counter()
    ds, summary = _load_and_analyze(path, exposure_ms, frame_ms, radius_um, latency_ms, nperseg,
                                    no_conformations, conformation_fraction, progress=True)
    p = Path(path)
    out = Path(out_file) if out_file else (p / "report.html" if p.is_dir()
                                           else p.with_name(p.name + ".report.html"))
    text = build_report(ds, summary)
    try:
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(out)
    except OSError as exc:
        raise click.ClickException(f"cannot write {out}: {exc}") from None
    click.echo(f"wrote {out} ({len(text) / 1e6:.2f} MB, {ds.kind}, "
               f"{time.perf_counter() - t0:.1f} s)")
