"""``ekstretch tune``: measure the trap's response on a held object and pick the controller's
best gain (proportional) or model parameters (predictive); the result goes into the
calibration file (``extra["tuning"]``) and ``tuning.json``. The holds are trap protocols on
the run engine, one segment of the run per hold (a run folder like ``ekstretch sweep``'s), on
the twin or on hardware (``--backend micromanager --hardware PROFILE``)."""

from __future__ import annotations

import click

from ekstretch.commands.common import (
    build_settings,
    settings_options,
    write_json,
)
from ekstretch.commands.experiment import (
    _load_hardware_profile,
    finish,
    fit_time_step,
    new_run_folder,
    obtain_calibration,
    timing_overrides,
)


@click.command()
@settings_options
@click.option("--voltage", type=click.FloatRange(min=0), default=50.0, show_default=True,
              help="Stretching voltage Vs = (V1+V2)/2 to tune at, V.")
@click.option("--controller", type=click.Choice(["proportional", "predictive"]),
              default="proportional", show_default=True, help="Controller to tune.")
@click.option("--timing", type=click.Choice(["asap", "frame"]), default="asap",
              show_default=True,
              help="asap: act right after tracking; frame: the paper's one-frame latency.")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Hold per measurement, s (default: 15 per gain for proportional, 30 for "
                   "predictive).")
@click.option("--frame-ms", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Frame period, ms (default: preset).")
@click.option("--exposure-ms", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Exposure, ms (≤ frame; strobed). Default: preset.")
@click.option("--calibration", "calibration_path",
              type=click.Path(exists=True, dir_okay=False), default=None,
              help="calibration.json to start from (default: calibrate first).")
@click.option("--backend", type=click.Choice(["sim", "micromanager"]), default="sim",
              show_default=True,
              help="Instrument: the digital twin (sim) or Micro-Manager camera + outputs "
                   "(micromanager, with --hardware).")
@click.option("--hardware", type=str, default=None, callback=_load_hardware_profile,
              metavar="PROFILE", help="Hardware profile for --backend micromanager.")
@click.option("--force", is_flag=True, help="Replace the run files in a non-empty --out.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
def tune(preset, config_path, seed, voltage, controller, timing, duration, frame_ms,
         exposure_ms, calibration_path, backend, hardware, force, as_json, out) -> None:
    """Tune the trap controller on a held object. Writes the run's dataset (one segment per
    hold: run.json, events.jsonl, frames/), DIR/tuning.json, DIR/calibration.json (the
    calibration with the result in extra["tuning"]; pass it to `trap --calibration` and the
    tuned gain or model is used) and DIR/summary.json."""
    from ekstretch.analysis.summary import summarize_run
    from ekstretch.control.controllers import ProportionalController
    from ekstretch.control.tuning import (
        SegmentCollector,
        SegmentedHolds,
        tune_predictive,
        tune_proportional,
        with_tuning,
    )
    from ekstretch.data.runfolder import abandon_new
    from ekstretch.engine.run import ExperimentRun

    base = build_settings(preset, config_path, seed)
    ov = fit_time_step(timing_overrides(frame_ms, None), base)
    if exposure_ms is not None:
        ov["timing.exposure_s"] = exposure_ms / 1e3
    ov.update({"control.stretch_voltage_V": voltage, "control.timing": timing,
               "control.controller": controller})
    s = build_settings(preset, config_path, seed, **ov)
    out_dir, ins = new_run_folder(out, force, s, backend, hardware)

    def say(msg: str) -> None:
        if not as_json:
            click.echo(f"tune: {msg}", err=True)

    res = None
    failure = None
    try:
        try:
            cal = obtain_calibration(ins, s, calibration_path, as_json)
        except BaseException:
            abandon_new(out_dir)
            raise
        collector = SegmentCollector()
        plan = {"voltage_V": voltage, "controller": controller, "timing": timing,
                "hold_s": duration or (15.0 if controller == "proportional" else 30.0)}
        ctrl0 = ProportionalController(s.control.gain_V_per_um, voltage,
                                       s.device.electronics.v_max_V)
        with ExperimentRun.new(out_dir, "tune", s, cal, ins, ctrl0, plan, backend, hardware,
                               [collector], force=True) as run:
            holds = SegmentedHolds(run, ins, s, cal, collector)
            try:
                if controller == "proportional":
                    res = tune_proportional(ins, s, cal, voltage, timing, plan["hold_s"],
                                            progress=say, hold=holds)
                else:
                    res = tune_predictive(ins, s, cal, voltage, timing, plan["hold_s"],
                                          progress=say, hold=holds)
            except RuntimeError as exc:
                failure = str(exc)
    finally:
        ins.close()
    if res is None:
        raise click.ClickException(f"tuning failed: {failure} (outputs at 0 V; the holds so "
                                   f"far are in {out_dir})")
    tuned_cal = with_tuning(cal, controller, res)
    tuned_cal.to_json(out_dir / "calibration.json")
    write_json(out_dir / "tuning.json", res)
    write_json(out_dir / "settings.json", s.model_dump(mode="json"))
    summary = summarize_run(out_dir)
    summary.update({k: v for k, v in res.items() if k != "scan"})
    summary.update(stop_reason="completed", error=None, holds=holds.segment)
    if controller == "proportional":
        lines = [f"tuned P gain for {s.object.name} at {voltage:g} V ({timing} timing, "
                 f"{s.timing.frame_s * 1e3:g} ms frames):",
                 "  G (V/µm)  σx meas. (µm)  σx theory (µm)"]
        for r in res["scan"]:
            lines.append(f"  {r['gain_V_per_um']:8.2f}  {r['sigma_x_um']:13.3f}  "
                         f"{r['theory_sigma_x_um']:14.3f}")
        lines.append(f"best G = {res['gain_V_per_um']:.2f} V/µm (theory "
                     f"{res['theory_gain_V_per_um']:.2f} V/µm)")
    else:
        lines = [f"tuned predictive model for {s.object.name} at {voltage:g} V ({timing}):",
                 f"  drift {res['drift_um_per_s_per_V']:.4g} µm/(s·V) (calibrated "
                 f"{res['calibrated_drift_um_per_s_per_V']:.4g}), strain rate "
                 f"{res['strain_rate_per_s_per_V']:.4g} 1/(s·V) (calibrated "
                 f"{res['calibrated_strain_rate_per_s_per_V']:.4g})",
                 f"  D {res['diffusion_um2_per_s']:.3g} µm²/s (configured "
                 f"{res['configured_diffusion_um2_per_s']:.3g}); σx "
                 f"{res['identification_sigma_x_um']:.3f} → "
                 f"{res['verification_sigma_x_um']:.3f} µm"]
    lines.append(f"wrote {out_dir}/calibration.json, tuning.json (run: run.json, events.jsonl, "
                 f"frames/, one segment per hold)")
    finish(summary, out_dir, as_json, "\n".join(lines))
