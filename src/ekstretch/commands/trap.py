"""``ekstretch trap``: calibrate → search → capture → hold one object."""

from __future__ import annotations

from dataclasses import asdict

import click

from ekstretch.commands.common import (
    build_settings,
    prepare_out_dir,
    settings_options,
    write_json,
)
from ekstretch.commands.experiment import (
    HoldProgress,
    dashboard_options,
    experiment_options,
    finish,
    fit_time_step,
    obtain_calibration,
    open_instrument,
    save_trajectory,
    timing_overrides,
)


@click.command()
@settings_options
@click.option("--voltage", type=click.FloatRange(min=0), default=None,
              help="Stretching voltage Vs = (V1+V2)/2, V (default: settings, 20 V).")
@click.option("--gain", type=click.FloatRange(min=0), default=None,
              help="Proportional gain, V/µm (default: preset). 0 shows the escape.")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=60.0,
              show_default=True, help="Hold time once trapped, s.")
@experiment_options
@dashboard_options
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
def trap(preset, config_path, seed, voltage, gain, duration, as_json, hardware, backend,
         calibration_path, controller, exposure_ms, frame_ms, timing, out, dashboard) -> None:
    """Trap one object at the stagnation point and hold it; writes summary.json and
    trajectory.parquet (one row per frame) into --out."""
    from ekstretch.control.controllers import controller_params, make_controller
    from ekstretch.control.tuning import tuned_gain_V_per_um
    from ekstretch.dashboard.session import dashboard_session
    from ekstretch.protocols.trap import TrapParams, run_trap

    base = build_settings(preset, config_path, seed)
    ov = fit_time_step(timing_overrides(frame_ms, exposure_ms), base)
    ov.update({"control.stretch_voltage_V": voltage, "control.gain_V_per_um": gain,
               "control.timing": timing, "control.controller": controller})
    s = build_settings(preset, config_path, seed, **ov)
    out_dir = prepare_out_dir(out)
    ins = open_instrument(s, backend, hardware, run_dir=out_dir)
    try:
        cal = obtain_calibration(ins, s, calibration_path, as_json)
        cal.to_json(out_dir / "calibration.json")
        tuned = None if gain is not None else tuned_gain_V_per_um(
            cal, s, s.control.stretch_voltage_V, s.control.timing)
        ctrl = make_controller(s.control.controller, tuned or s.control.gain_V_per_um,
                               s.control.stretch_voltage_V, s.device.electronics.v_max_V,
                               **controller_params(s.control.controller, s, cal))
        params = TrapParams(
            vs_V=s.control.stretch_voltage_V, hold_s=duration, search_px=s.tracking.search_px,
            roi_px=s.tracking.roi_px, min_intensity=s.tracking.min_intensity,
            max_jump_um=s.tracking.jump_um,
        )
        controls: list[dict] = []
        with dashboard_session(dashboard, f"trap {s.object.name}", ins) as hub:
            bar = HoldProgress(duration, disable=as_json)
            try:
                run = run_trap(ins, s, cal, params, ctrl, s.control.timing, bar, observer=hub)
            finally:
                bar.close()
            if hub is not None:
                hub.run_finished(run.summary["stop_reason"])
                run.summary.update(hub.summary_fields())
                controls = hub.actions
    finally:
        ins.close()
    save_trajectory(run.records, out_dir / "trajectory.parquet")
    write_json(out_dir / "events.json", {"events": [asdict(e) for e in run.events],
                                         "controls": controls})
    sm = run.summary
    sm.update(object=s.object.name, seed=s.seed, backend=backend,
              diffusion_configured_um2_per_s=s.object.diffusion_um2_per_s)
    write_json(out_dir / "settings.json", s.model_dump(mode="json"))
    human = (
        f"{s.object.name}: {sm['stop_reason']} after {sm['trapped_s']:.1f} s held at "
        f"Vs={sm['voltage_V']:g} V, G={sm['gain_V_per_um']:g} V/µm ({sm['timing']} timing, "
        f"{sm['frame_time_s'] * 1e3:.0f} ms frames)\n"
        f"σx = {sm['sigma_x_um']:.3f} µm, σy = {sm['sigma_y_um']:.3f} µm, "
        f"k = {sm['stiffness_x_nN_per_m']:.2f} nN/m, escape: {sm['escape_s']:.3g} s\n"
        f"wrote {out_dir}/summary.json, trajectory.parquet"
    )
    finish(sm, out_dir, as_json, human)
