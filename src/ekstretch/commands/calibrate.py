"""``ekstretch calibrate``: stagnation point, strain rate and drift per volt → calibration.json."""

from __future__ import annotations

import json
import time
from pathlib import Path

import click
from tqdm import tqdm

from ekstretch.commands.common import build_settings, settings_options


@click.command()
@settings_options
@click.option("--voltage", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stretching voltage Vs = (V1+V2)/2 of the calibration, V "
                   "[default: 100; the step test uses ±Vs/10].")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--force", is_flag=True, help="Overwrite an existing calibration.json.")
@click.option("--json", "as_json", is_flag=True, help="Print the calibration as JSON.")
def calibrate(preset, config_path, seed, voltage, out, force, as_json) -> None:
    """Calibrate the stagnation point (streak image + velocimetry), the strain rate per volt
    and the x-drift per volt (step test) on the twin; write --out/calibration.json."""
    from ekstretch.hardware.sim import SimCamera, SimVoltageOutput
    from ekstretch.physics.microscope import SimulatedMicroscope
    from ekstretch.protocols.calibrate import (
        CalibrationPlan,
        run_calibration,
        twin_tracer_settings,
    )
    from ekstretch.tracking.calibration import CalibrationError

    s = build_settings(preset, config_path, seed)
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
    sx, sy = cal.stagnation_px
    ex, ey = cal.stagnation_sigma_px
    click.echo(
        f"stagnation point ({sx:.1f} ± {ex:.1f}, {sy:.1f} ± {ey:.1f}) px [{cal.method}]\n"
        f"strain rate {cal.strain_rate_per_s_per_V:.4g} ± "
        f"{cal.strain_rate_sigma_per_s_per_V:.2g} 1/(s·V) "
        f"({cal.strain_rate_per_s(cal.voltage_V):.3g} 1/s at {cal.voltage_V:g} V)\n"
        f"drift {cal.drift_um_per_s_per_V:.4g} ± {cal.drift_sigma_um_per_s_per_V:.2g} "
        f"µm/(s·V) per volt of (V1−V2)/2 (V1 > V2 → −x)\n"
        f"{cal.n_tracks} tracks, {cal.n_vectors} vectors; "
        f"{mic.clock.now():.0f} s device time in {wall:.1f} s\n"
        f"wrote {target}"
    )
