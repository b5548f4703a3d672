"""``ekstretch trap``: calibrate → search → capture → hold one object."""

from __future__ import annotations

import click

from ekstretch.commands.common import build_settings, settings_options
from ekstretch.commands.experiment import (
    DURATION,
    HoldProgress,
    dashboard_options,
    experiment_options,
    finish,
    fit_time_step,
    new_run_folder,
    obtain_calibration,
    timing_overrides,
)


def trap_machine(instrument, settings, calibration, params, gain):
    """The trap protocol for an instrument and a calibration."""
    from ekstretch.protocols.trap import TrapProtocol

    t = settings.tracking
    return TrapProtocol(instrument.camera.sensor_shape, tuple(calibration.stagnation_px),
                        instrument.camera.pixel_um, params, settings.timing.frame_s, gain,
                        settings.device.electronics.v_max_V, t.threshold_adu, t.neighborhood,
                        t.min_density)


def trap_params(settings, vs_V: float, hold_s: float, capture_gain=None):
    """TrapParams from the settings."""
    from ekstretch.protocols.trap import TrapParams

    t = settings.tracking
    return TrapParams(vs_V=vs_V, hold_s=hold_s, search_px=t.search_px, roi_px=t.roi_px,
                      min_intensity=t.min_intensity, max_jump_um=t.jump_um,
                      capture_gain_V_per_um=capture_gain)


@click.command()
@settings_options
@click.option("--voltage", type=click.FloatRange(min=0), default=None,
              help="Stretching voltage Vs = (V1+V2)/2, V (default: settings, 20 V).")
@click.option("--gain", type=click.FloatRange(min=0), default=None,
              help="Proportional gain, V/µm (default: preset). 0 shows the escape.")
@click.option("--duration", type=DURATION, default="60s", show_default=True,
              help="Hold time once trapped: 30s, 5min, … (a bare number is seconds).")
@experiment_options
@dashboard_options
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
def trap(preset, config_path, seed, voltage, gain, duration, as_json, force, hardware, backend,
         calibration_path, controller, exposure_ms, frame_ms, timing, out, dashboard) -> None:
    """Trap one object at the stagnation point and hold it; writes the run's dataset (run.json,
    events.jsonl, frames/) and summary.json into --out."""
    base = build_settings(preset, config_path, seed)
    ov = fit_time_step(timing_overrides(frame_ms, exposure_ms), base)
    ov.update({"control.stretch_voltage_V": voltage, "control.gain_V_per_um": gain,
               "control.timing": timing, "control.controller": controller})
    s = build_settings(preset, config_path, seed, **ov)
    # the heavy modules only once the settings passed
    from ekstretch.analysis.summary import summarize_run
    from ekstretch.control.controllers import controller_params, make_controller
    from ekstretch.control.tuning import tuned_gain_V_per_um
    from ekstretch.dashboard.session import dashboard_session
    from ekstretch.data.runfolder import abandon_new
    from ekstretch.engine.run import ExperimentRun

    out_dir, ins = new_run_folder(out, force, s, backend, hardware)
    try:
        try:
            cal = obtain_calibration(ins, s, calibration_path, as_json)
        except BaseException:
            abandon_new(out_dir)
            raise
        tuned = None if gain is not None else tuned_gain_V_per_um(
            cal, s, s.control.stretch_voltage_V, s.control.timing)
        g = tuned or s.control.gain_V_per_um
        if tuned is not None:
            _check_tuned(s, tuned, cal)
        ctrl = make_controller(s.control.controller, g, s.control.stretch_voltage_V,
                               s.device.electronics.v_max_V,
                               **controller_params(s.control.controller, s, cal))
        hold_gain = g if s.control.controller == "proportional" else None
        params = trap_params(s, s.control.stretch_voltage_V, duration)
        plan = {"voltage_V": s.control.stretch_voltage_V, "gain_V_per_um": hold_gain,
                "hold_s": duration, "timing": s.control.timing,
                "controller": s.control.controller}
        with dashboard_session(dashboard, f"trap {s.object.name}", ins) as hub:
            sinks = [HoldProgress(duration, disable=as_json)] + ([hub] if hub else [])
            with ExperimentRun.new(out_dir, "trap", s, cal, ins, ctrl, plan, backend, hardware,
                                   sinks, force=True) as run:
                if hub is not None:
                    hub.bind(run.engine)
                machine = trap_machine(ins, s, cal, params, hold_gain)
                res = run.run(machine)
                run.event("segment_end", segment=0, stop_reason=res.stop_reason,
                          error=res.error)
    finally:
        ins.close()
    sm = summarize_run(out_dir)
    human = (
        f"{s.object.name}: {sm['stop_reason']} after {sm['trapped_s']:.1f} s held at "
        f"Vs={sm['voltage_V']:g} V, G={_g(sm['gain_V_per_um'])} V/µm ({sm['timing']} timing, "
        f"{sm['frame_time_s'] * 1e3:.0f} ms frames)\n"
        f"σx = {_g(sm['sigma_x_um'])} µm, σy = {_g(sm['sigma_y_um'])} µm, "
        f"k = {_g(sm['stiffness_x_nN_per_m'])} nN/m\n"
        f"wrote {out_dir}/ (run.json, events.jsonl, frames/, summary.json)"
    )
    finish(sm, out_dir, as_json, human)


def _check_tuned(s, gain: float, cal) -> None:
    """A tuned gain from the calibration against the predicted instability gain."""
    from ekstretch.commands.common import settings_refused
    from ekstretch.config import ConfigError, check_gain

    try:
        check_gain(s, gain, drift_um_per_s_per_V=cal.drift_um_per_s_per_V,
                   strain_rate_per_s_per_V=cal.strain_rate_per_s_per_V)
    except ConfigError as exc:
        raise settings_refused(exc) from None


def _g(v) -> str:
    return "—" if v is None else f"{v:.3g}"
