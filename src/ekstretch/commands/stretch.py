"""``ekstretch stretch``: automated high-throughput stretching into a dataset folder."""

from __future__ import annotations

import click

from ekstretch.commands.common import build_settings, settings_options
from ekstretch.commands.experiment import (
    DURATION,
    DURATION_OR_ZERO,
    dashboard_options,
    experiment_options,
    finish,
    fit_time_step,
    timing_overrides,
)


class _Equilibrate(click.ParamType):
    """A number of seconds ≥ 0, or 'auto' (returned as None)."""

    name = "SECONDS|auto"

    def convert(self, value, param, ctx):
        if value is None or (isinstance(value, str) and value.strip().lower() == "auto"):
            return None
        try:
            v = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is neither a number of seconds nor 'auto'", param, ctx)
        if not v >= 0:
            self.fail(f"{value!r} must be ≥ 0 s", param, ctx)
        return v


EQUILIBRATE = _Equilibrate()


@click.command()
@settings_options
@click.option("--duration", type=DURATION, default=None,
              help="Experiment time: 30s, 30min, 4h, … (a bare number is seconds; default "
                   "10min; with --resume: the run's planned total, or a new total).")
@click.option("--search-voltage", type=click.FloatRange(min=0), default=20.0,
              show_default=True, help="Vs while searching, V (the paper's; molecules flow in "
              "at a rate proportional to it, so a higher value finds them sooner).")
@click.option("--stretch-voltage", type=click.FloatRange(min=0), default=50.0,
              show_default=True, help="Vs while stretching, V.")
@click.option("--gain", type=click.FloatRange(min=0), default=None,
              help="Proportional gain, V/µm (default: preset).")
@click.option("--equilibrate", "equilibrate_s", type=EQUILIBRATE, default="10",
              show_default=True, help="Field-off equilibration before stretching, s; or 'auto': "
              "until the molecule has relaxed (its measured extension and profile back in the "
              "coil's equilibrium range, and held there for 2 s), at least 3 s and at most 10 s "
              "(docs/stretch.md).")
@click.option("--relax", "relax_s", type=DURATION_OR_ZERO, default="0", show_default=True,
              help="After the full stretch, field off (feedback holding x at 0) and keep "
                   "recording the relaxation this long before the release: 3s, 10s, … (a bare "
                   "number is seconds; 0: off). Each second costs ≈ 5 % of the throughput.")
@click.option("--min-intensity", type=click.FloatRange(min=0), default=None,
              help="Screen: minimum total intensity, ADU (default: half the expected "
                   "intensity of an intact molecule).")
@click.option("--min-extension", type=click.FloatRange(min=0), default=None,
              help="Fully stretched needs at least this extension, µm (default: 0.4 × contour).")
@click.option("--resume", "resume_dir", type=click.Path(file_okay=False, exists=True),
              default=None, help="Continue an interrupted run in this folder.")
@experiment_options
@dashboard_options
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Output folder (a new run).")
def stretch(preset, config_path, seed, duration, search_voltage, stretch_voltage, gain,
            equilibrate_s, relax_s, min_intensity, min_extension, resume_dir, as_json, force,
            hardware, backend, calibration_path, controller, exposure_ms, frame_ms, timing, out,
            dashboard) -> None:
    """Trap, equilibrate, stretch, record (with --relax: the relaxation too) and release
    molecule after molecule; writes a dataset (run.json, events.jsonl, frames/,
    molecules.parquet, one video + trajectory per molecule) and summary.json."""
    from ekstretch.commands.dataset_run import resume_run, run_session, start_run
    from ekstretch.control.controllers import controller_params, make_controller
    from ekstretch.protocols.stretch import StretchParams, StretchProtocol, expected_intensity_adu

    if (out is None) == (resume_dir is None):
        raise click.UsageError("give either --out DIR (a new run) or --resume DIR")
    if resume_dir is not None:
        run = resume_run(resume_dir, hardware, "stretch", duration)
        p = StretchParams(**run.plan["params"])
    else:
        base = build_settings(preset or "t4", config_path, seed)
        ov = fit_time_step(timing_overrides(frame_ms, exposure_ms), base)
        ov.update({"control.gain_V_per_um": gain, "control.timing": timing,
                   "control.controller": controller})
        s = build_settings(preset or "t4", config_path, seed, **ov)
        for v, name in ((search_voltage, "--search-voltage"),
                        (stretch_voltage, "--stretch-voltage")):
            if v > s.device.electronics.v_max_V:
                raise click.UsageError(f"{name} {v} V exceeds the amplifier limit "
                                       f"{s.device.electronics.v_max_V} V")
        contour = s.object.contour_length_um or 5.0
        relaxed: dict = {}
        if equilibrate_s is None:  # auto: the coil's equilibrium, measured on the twin
            from ekstretch.protocols.relaxation import twin_coil_reference

            ref = twin_coil_reference(s)
            relaxed = {"relaxed_extension_um": ref.max_extension_um,
                       "relaxed_sigma_um": ref.max_sigma_um}
            equilibrate_s = 10.0
        p = StretchParams(
            search_V=search_voltage, stretch_V=stretch_voltage,
            gain_V_per_um=s.control.gain_V_per_um,
            min_intensity=(0.5 * expected_intensity_adu(s) if min_intensity is None
                           else min_intensity),
            min_extension_um=0.4 * contour if min_extension is None else min_extension,
            equilibrate_s=equilibrate_s, relax_s=relax_s,
            exclude_band_um=s.tracking.exclude_band_um or None,
            search_px=s.tracking.search_px, roi_px=s.tracking.roi_px,
            max_jump_um=s.tracking.jump_um, **relaxed,
        )
        plan = {"params": p.__dict__, "duration_s": duration or 600.0,
                "search_V": p.search_V, "stretch_V": p.stretch_V,
                "gain_V_per_um": p.gain_V_per_um, "equilibrate_s": p.equilibrate_s,
                "relax_s": p.relax_s, "equilibrate_auto": bool(relaxed)}
        run = start_run(out, s, backend, hardware, calibration_path, as_json, force, plan)
    s, cal = run.settings, run.calibration
    ctrl = make_controller(s.control.controller, p.gain_V_per_um, p.search_V,
                           s.device.electronics.v_max_V,
                           **controller_params(s.control.controller, s, cal))

    def machine(r) -> StretchProtocol:
        t = s.tracking
        return StretchProtocol(
            r.instrument.camera.sensor_shape, tuple(cal.stagnation_px),
            r.instrument.camera.pixel_um, p, s.timing.frame_s, s.device.electronics.v_max_V,
            t.threshold_adu, t.neighborhood, t.min_density, r.next_molecule_id, r.t_offset_s)

    sm = run_session(run, "stretch", dashboard, as_json, ctrl, machine)

    def num(v, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)

    human = (
        f"{sm['molecules']} molecules stretched in {sm['elapsed_s'] / 60:.1f} min "
        f"({num(sm['molecules_per_hour'], '.0f')}/h); intact & unperturbed "
        f"{num(sm['intact_unperturbed_fraction'], '.0%')}; median extension time "
        f"{num(sm['median_extension_time_s'], '.2f')} s; stop: {sm['stop_reason']}\n"
        f"wrote {run.root}/ (molecules.parquet, molecules/, frames/, events.jsonl, summary.json)"
    )
    finish(sm, run.root, as_json, human)
