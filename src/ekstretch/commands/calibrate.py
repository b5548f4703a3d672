"""``ekstretch calibrate``: stagnation point, strain rate and drift per volt → calibration.json.

The default method runs on the instrument with the sample in it (no tracer sample; one object
is enough): a long-exposure streak image, then one held object stepped between two set-points
(:mod:`ekstretch.protocols.calibrate_instrument`). The run is a dataset like every other run
(run.json, events.jsonl, frames/, streak.npy) plus calibration.json and summary.json.
``--check C.json`` re-measures quickly about C's stagnation point and says whether anything
moved beyond the uncertainties. ``--tracer`` (twin only) is the tracer-sample velocimetry.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import click

from ekstretch.commands.common import build_settings, settings_options
from ekstretch.commands.experiment import (
    DURATION,
    _load_hardware_profile,
    finish,
    new_run_folder,
)


@click.command()
@settings_options
@click.option("--backend", type=click.Choice(["sim", "micromanager"]), default="sim",
              show_default=True,
              help="Instrument: the digital twin on virtual time (sim) or Micro-Manager camera + "
                   "outputs (micromanager, with --hardware).")
@click.option("--hardware", type=str, default=None, callback=_load_hardware_profile,
              metavar="PROFILE", help="Hardware profile for --backend micromanager (a TOML "
                                      "file or a built-in name such as twin).")
@click.option("--voltage", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stretching voltage Vs = (V1+V2)/2 of the calibration, V [default: 100 for "
                   "beads, 50 for DNA].")
@click.option("--step-voltage", "step_V", type=click.FloatRange(min=0, min_open=True),
              default=None, help="d of the open-loop steps V1 = Vs ± d, V [default: 0.3·Vs].")
@click.option("--gain", type=click.FloatRange(min=0, min_open=True), default=None,
              help="P gain of the calibration holds, V/µm [default: the preset's, scaled with "
                   "Vs].")
@click.option("--max-duration", type=DURATION, default="4min", show_default=True,
              help="Give up after this much experiment time (30s, 4min, …; a bare number is "
                   "seconds); the default --check takes at most 2min.")
@click.option("--streak", "streak_s", type=DURATION, default="30s", show_default=True,
              help="Length of the long exposure (streak image) before the held object.")
@click.option("--check", "check_path", type=click.Path(exists=True, dir_okay=False),
              default=None, help="Re-measure quickly and compare with this calibration.json "
                                 "(exit 1 if something moved beyond its uncertainty).")
@click.option("--tracer", is_flag=True,
              help="Twin only: the tracer-sample velocimetry instead (a separate dense sample).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--force", is_flag=True, help="Replace the run files in a non-empty --out.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def calibrate(preset, config_path, seed, backend, hardware, voltage, step_V, gain, max_duration,
              streak_s, check_path, tracer, out, force, as_json) -> None:
    """Calibrate the stagnation point, the strain rate per volt and the x-drift per volt with
    the sample in the device: a streak image, then one held object stepped between two
    set-points. Writes --out as a run folder with calibration.json and summary.json."""
    from ekstretch.calibration import Calibration, CalibrationError

    s = build_settings(preset, config_path, seed)
    if tracer:
        if backend != "sim" or check_path:
            raise click.UsageError("--tracer is the twin's tracer-sample method: --backend sim, "
                                   "without --check")
        _tracer(s, voltage, out, force, as_json)
        return
    ref = None
    if check_path is not None:
        try:
            ref = Calibration.load(check_path)
        except CalibrationError as exc:
            raise click.UsageError(f"--check: {exc}") from None
    src = click.get_current_context().get_parameter_source("max_duration")
    if ref is not None and src == click.core.ParameterSource.DEFAULT:
        max_duration = 120.0
    _instrument(s, backend, hardware, voltage, step_V, gain, max_duration, streak_s, ref,
                check_path, out, force, as_json)


def _plan(s: Any, voltage, step_V, gain, streak_s, ref) -> Any:
    from ekstretch.protocols.calibrate_instrument import InstrumentPlan

    kw: dict[str, Any] = {"streak_s": streak_s}
    if ref is not None:  # quick: no streak, about the reference point, looser targets
        kw.update(streak_s=0.0, target_sigma_um=0.25, target_rel=0.025, min_cycles=2)
        voltage = ref.voltage_V if voltage is None and ref.voltage_V > 0 else voltage
    plan = InstrumentPlan.for_settings(s, voltage, step_V, gain, **kw)
    try:
        plan.check(s.device.electronics.v_max_V)
    except ValueError as exc:
        raise click.UsageError(f"calibration plan: {exc}") from None
    return plan


def _instrument(s, backend, hardware, voltage, step_V, gain, max_duration, streak_s, ref,
                check_path, out, force, as_json) -> None:
    import numpy as np

    from ekstretch.analysis.summary import summarize_run
    from ekstretch.calibration import CalibrationError, compare_calibrations
    from ekstretch.control.controllers import ProportionalController
    from ekstretch.engine.run import ExperimentRun
    from ekstretch.protocols.calibrate_instrument import (
        STREAK_FILE,
        CalibrationProgressBar,
        _check_result,
        calibration_from_run,
        run_instrument_calibration,
    )

    plan = _plan(s, voltage, step_V, gain, streak_s, ref)
    out_dir, ins = new_run_folder(out, force, s, backend, hardware)
    truth = None
    if ins.microscope is not None:
        from ekstretch.protocols.calibrate import truth_calibration

        truth = truth_calibration(ins.microscope)
    wall0 = time.perf_counter()
    ctrl = ProportionalController(plan.gain_V_per_um, plan.voltage_V,
                                  s.device.electronics.v_max_V)
    run_plan = {"instrument_plan": dataclasses.asdict(plan), "pixel_um": ins.camera.pixel_um,
                "max_duration_s": max_duration, "check": check_path,
                "voltage_V": plan.voltage_V}
    t_start = ins.clock.now()
    try:
        with ExperimentRun.new(out_dir, "calibrate", s, ref, ins, ctrl, run_plan, backend,
                               hardware, [CalibrationProgressBar(max_duration, as_json)],
                               force=True) as run:
            res = run_instrument_calibration(
                run, ins, s, plan, max_duration,
                provisional_px=None if ref is None else tuple(ref.stagnation_px),
                on_streak=lambda img, roi: np.save(out_dir / STREAK_FILE, img))
    finally:
        ins.close()
    experiment_s = ins.clock.now() - t_start
    wall = time.perf_counter() - wall0
    summary = summarize_run(out_dir)
    summary.update(experiment_time_s=experiment_s)
    if res.stop_reason in ("interrupted", "terminated"):
        summary.update(calibrated=False, stop_reason=res.stop_reason,
                       error=res.results[-1].error)
        finish(summary, out_dir, as_json, "calibration stopped by a signal")  # exits 130/143
    cal, failure = None, None
    try:
        _check_result(res)
        cal = calibration_from_run(out_dir)
    except CalibrationError as exc:
        failure = str(exc)
    if cal is None:
        summary.update(calibrated=False, error=failure)
        _write_summary(out_dir, summary)
        if as_json:
            click.echo(json.dumps(_safe(summary), indent=2, sort_keys=True))
        raise click.ClickException(f"calibration failed: {failure} (outputs at 0 V; the run so "
                                   f"far is in {out_dir})")
    cal.to_json(out_dir / "calibration.json")
    # the calibration succeeded: a segment the camera ended (and that was started again) is
    # reported per segment, not as the run's failure
    summary.update(calibrated=True, stop_reason="completed", error=None,
                   segment_stop_reasons=[r.stop_reason for r in res.results], **_cal_fields(cal))
    if truth is not None:
        summary.update(_truth_fields(cal, truth))
    lines = [_describe(cal, experiment_s, wall)]
    moved = False
    if ref is not None:
        rows = compare_calibrations(ref, cal)
        moved = any(r.moved for r in rows)
        summary["check"] = [dataclasses.asdict(r) | {"pull": r.pull} for r in rows]
        summary["moved"] = moved
        lines.append(_table(rows, check_path))
    lines.append(f"wrote {out_dir}/calibration.json (run: run.json, events.jsonl, frames/"
                 f"{', ' + STREAK_FILE if (out_dir / STREAK_FILE).exists() else ''}; "
                 "summary.json)")
    finish(summary, out_dir, as_json, "\n".join(lines))
    if moved:
        click.echo("error: the calibration moved beyond its uncertainty (see the table); "
                   "recalibrate", err=True)
        raise SystemExit(1)


def _safe(d: dict[str, Any]) -> dict[str, Any]:
    from ekstretch.engine.documents import json_safe

    return json_safe(d)


def _write_summary(out_dir: Path, summary: dict[str, Any]) -> None:
    from ekstretch.commands.common import write_json

    write_json(out_dir / "summary.json", _safe(summary))


def _cal_fields(cal: Any) -> dict[str, Any]:
    pu = cal.pixel_um
    return {
        "method": cal.method,
        "stagnation_x_px": cal.stagnation_px[0], "stagnation_y_px": cal.stagnation_px[1],
        "stagnation_sigma_x_um": cal.stagnation_sigma_px[0] * pu,
        "stagnation_sigma_y_um": cal.stagnation_sigma_px[1] * pu,
        "strain_rate_per_s_per_V": cal.strain_rate_per_s_per_V,
        "strain_rate_sigma_per_s_per_V": cal.strain_rate_sigma_per_s_per_V,
        "drift_um_per_s_per_V": cal.drift_um_per_s_per_V,
        "drift_sigma_um_per_s_per_V": cal.drift_sigma_um_per_s_per_V,
        "voltage_V": cal.voltage_V, "objects_held": cal.n_tracks, "frame_pairs": cal.n_vectors,
    }


def _truth_fields(cal: Any, truth: Any) -> dict[str, Any]:
    """Errors against the twin's exact calibration (sim backend only)."""
    pu = cal.pixel_um
    ex = (cal.stagnation_px[0] - truth.stagnation_px[0]) * pu
    ey = (cal.stagnation_px[1] - truth.stagnation_px[1]) * pu
    return {"truth_stagnation_error_x_um": ex, "truth_stagnation_error_y_um": ey,
            "truth_strain_rate_error_rel": cal.strain_rate_per_s_per_V
            / truth.strain_rate_per_s_per_V - 1,
            "truth_drift_error_rel": cal.drift_um_per_s_per_V / truth.drift_um_per_s_per_V - 1}


def _describe(cal: Any, experiment_s: float, wall_s: float) -> str:
    sx, sy = cal.stagnation_px
    ex, ey = cal.stagnation_sigma_px
    pu = cal.pixel_um
    streak = ""
    if cal.streak_px is not None:
        streak = f"; streak image ({cal.streak_px[0]:.1f}, {cal.streak_px[1]:.1f}) px"
    return (
        f"stagnation point ({sx:.1f} ± {ex:.1f}, {sy:.1f} ± {ey:.1f}) px = ± ({ex * pu:.2f}, "
        f"{ey * pu:.2f}) µm [{cal.method}{streak}]\n"
        f"strain rate {cal.strain_rate_per_s_per_V:.5g} ± "
        f"{cal.strain_rate_sigma_per_s_per_V:.2g} 1/(s·V) "
        f"({cal.strain_rate_per_s(cal.voltage_V):.3g} 1/s at {cal.voltage_V:g} V)\n"
        f"drift {cal.drift_um_per_s_per_V:.4g} ± {cal.drift_sigma_um_per_s_per_V:.2g} "
        f"µm/(s·V) per volt of (V1−V2)/2 (V1 > V2 → −x)\n"
        f"{cal.n_tracks} object(s) held, {cal.n_vectors} frame pairs; {experiment_s:.0f} s "
        f"experiment time in {wall_s:.1f} s"
    )


def _table(rows: list[Any], path: str) -> str:
    lines = [f"check against {path} (moved = |difference| > 3 σ):",
             f"  {'quantity':26s} {'reference':>12s} {'now':>12s} {'difference':>12s} "
             f"{'σ':>10s}  moved"]
    for r in rows:
        sig = "—" if not math.isfinite(r.sigma) else f"{r.sigma:.4g}"
        lines.append(f"  {r.name:26s} {r.reference:12.5g} {r.measured:12.5g} "
                     f"{r.difference:+12.4g} {sig:>10s}  {'YES' if r.moved else 'no'}")
    return "\n".join(lines)


def _tracer(s, voltage, out, force, as_json) -> None:
    """The twin's tracer-sample velocimetry (writes calibration.json only)."""
    from tqdm import tqdm

    from ekstretch.calibration import CalibrationError
    from ekstretch.hardware.sim import SimCamera, SimVoltageOutput
    from ekstretch.physics.microscope import SimulatedMicroscope
    from ekstretch.protocols.calibrate import (
        CalibrationPlan,
        run_calibration,
        twin_tracer_settings,
    )

    plan = CalibrationPlan() if voltage is None else CalibrationPlan(
        voltage_V=voltage, step_V=voltage / 10.0)
    try:
        plan.check(s.device.electronics.v_max_V)
    except ValueError as exc:
        raise click.UsageError(f"--voltage: {exc}") from None
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise click.UsageError(f"--out {out_dir} exists and is not a folder")
    target = out_dir / "calibration.json"
    if target.exists() and not force:
        raise click.UsageError(f"{target} exists; use --force to overwrite it")
    out_dir.mkdir(parents=True, exist_ok=True)
    s = twin_tracer_settings(s)
    mic = SimulatedMicroscope(s)
    camera, output = SimCamera(mic), SimVoltageOutput(mic)
    stages = ["fill", "streak", "movie 0", "movie +d", "movie -d", "analysis", "done"]
    bar = tqdm(total=len(stages) - 1, desc="calibrate", disable=as_json, leave=False,
               bar_format="{desc}: {n_fmt}/{total_fmt} {postfix}")
    seen: set[str] = set()

    def progress(stage: str, frac: float) -> None:
        if stage not in seen:
            seen.add(stage)
            bar.set_postfix_str(stage)
            if stage != "fill":
                bar.update()

    t0 = time.perf_counter()
    try:
        cal = run_calibration(camera, output, mic.clock, s, plan=plan, progress=progress)
    except CalibrationError as exc:
        raise click.ClickException(f"calibration failed: {exc}") from None
    finally:
        bar.close()
        output.close()
    wall = time.perf_counter() - t0
    cal.to_json(target)
    if as_json:
        click.echo(json.dumps(cal.to_dict(), indent=2, sort_keys=True))
        return
    click.echo(_describe(cal, mic.clock.now(), wall) + f"\nwrote {target}")
