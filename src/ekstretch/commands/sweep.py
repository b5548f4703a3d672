"""``ekstretch sweep``: the paper's gain sweep (Fig. 4a), one trap run per gain."""

from __future__ import annotations

import math

import click
import numpy as np
import pandas as pd
from tqdm import tqdm

from ekstretch.commands.common import (
    build_settings,
    prepare_out_dir,
    settings_options,
    write_json,
)
from ekstretch.commands.experiment import (
    experiment_options,
    finish,
    fit_time_step,
    obtain_calibration,
    open_instrument,
    save_trajectory,
    timing_overrides,
)


def parse_gains(text: str) -> list[float]:
    """'1:11:1' (start:stop:step, stop included) or '1,2,5.5' → gains in V/µm."""
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3 or parts[2] <= 0 or parts[1] < parts[0]:
                raise ValueError
            n = int(math.floor((parts[1] - parts[0]) / parts[2] + 1e-9)) + 1
            gains = [parts[0] + i * parts[2] for i in range(n)]
        else:
            gains = [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise click.BadParameter(
            f"{text!r}: use start:stop:step (e.g. 1:11:1) or a list (e.g. 1,2,5.5)"
        ) from None
    if not gains or min(gains) < 0 or len(gains) > 200:
        raise click.BadParameter(f"{text!r}: need 1–200 gains, all ≥ 0 V/µm")
    return [round(g, 10) for g in gains]


@click.command()
@settings_options
@click.option("--voltage", type=click.FloatRange(min=0), default=50.0, show_default=True,
              help="Stretching voltage Vs, V.")
@click.option("--gains", default="1:11:1", show_default=True,
              help="Gains in V/µm: start:stop:step or a comma list.")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=60.0,
              show_default=True, help="Hold time per gain, s.")
@experiment_options
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
def sweep(preset, config_path, seed, voltage, gains, duration, as_json, hardware, backend,
          calibration_path, controller, exposure_ms, frame_ms, timing, out) -> None:
    """Trap and hold at each gain in turn; writes sweep.parquet (one row per gain and timing:
    the trap summary keys plus gain_V_per_um and ringing_hz) and per-gain trajectories.

    Without --timing the sweep runs the paper's `frame` timing and then `asap` beside it."""
    from ekstretch.analysis.spectra import ringing_frequency_hz
    from ekstretch.control.controllers import controller_params, make_controller
    from ekstretch.protocols.trap import TrapParams, run_trap

    gain_list = parse_gains(gains)
    base = build_settings(preset, config_path, seed)
    ov = fit_time_step(timing_overrides(frame_ms, exposure_ms), base)
    timings = [timing] if timing else ["frame", "asap"]
    ov.update({"control.stretch_voltage_V": voltage, "control.timing": timings[0],
               "control.controller": controller})
    s = build_settings(preset, config_path, seed, **ov)
    out_dir = prepare_out_dir(out)
    (out_dir / "trajectories").mkdir(exist_ok=True)
    ins = open_instrument(s, backend, hardware)
    rows = []
    stop_reason = "completed"
    error = None
    try:
        cal = obtain_calibration(ins, s, calibration_path, as_json)
        cal.to_json(out_dir / "calibration.json")
        plan = [(tm, g) for tm in timings for g in gain_list]
        bar = tqdm(plan, unit="gain", desc="sweep", disable=as_json, leave=False)
        for tm, g in bar:
            bar.set_postfix_str(f"{tm}, G={g:g} V/µm")
            ctrl = make_controller(s.control.controller, g, voltage,
                                   s.device.electronics.v_max_V,
                                   **controller_params(s.control.controller, s, cal))
            params = TrapParams(
                vs_V=voltage, hold_s=duration, search_px=s.tracking.search_px,
                roi_px=s.tracking.roi_px, min_intensity=s.tracking.min_intensity,
                max_jump_um=s.tracking.jump_um,
                capture_gain_V_per_um=s.control.gain_V_per_um,
            )
            run = run_trap(ins, s, cal, params, ctrl, tm)
            name = f"gain_{g:g}.parquet" if len(timings) == 1 else f"{tm}_gain_{g:g}.parquet"
            save_trajectory(run.records, out_dir / "trajectories" / name)
            sm = dict(run.summary)
            hold = run.records["phase"] == "hold"
            x = run.records["x_um"][hold]
            x = x[np.isfinite(x)]
            sm["ringing_hz"] = (ringing_frequency_hz(x, s.timing.frame_s)
                                if x.size >= 256 else math.nan)
            sm["gain_V_per_um"] = g
            rows.append(sm)
            if sm["stop_reason"] in ("error", "camera_timeout", "voltage_limit",
                                     "processing_overrun", "interrupted", "terminated"):
                stop_reason, error = sm["stop_reason"], sm["error"]
                break
        bar.close()
    finally:
        ins.close()
    df = pd.DataFrame(rows)
    if len(df):
        df.to_parquet(out_dir / "sweep.parquet", index=False)
    summary = {
        "object": s.object.name, "seed": s.seed, "voltage_V": voltage,
        "timings": timings, "frame_time_s": s.timing.frame_s,
        "exposure_s": s.timing.exposure_s, "gains_V_per_um": gain_list,
        "hold_s_per_gain": duration, "stop_reason": stop_reason, "error": error,
    }
    for tm in timings:
        sub = df[df["timing"] == tm] if len(df) else df
        ok = sub[sub["stop_reason"] == "completed"] if len(sub) else sub
        best = ok.loc[ok["sigma_x_um"].idxmin()] if len(ok) and ok["sigma_x_um"].notna().any() \
            else None
        summary[f"best_gain_V_per_um_{tm}"] = None if best is None else float(
            best["gain_V_per_um"])
        summary[f"best_sigma_x_um_{tm}"] = None if best is None else float(best["sigma_x_um"])
    write_json(out_dir / "settings.json", s.model_dump(mode="json"))
    lines = [f"gain sweep of {s.object.name} at {voltage:g} V "
             f"({s.timing.frame_s * 1e3:g} ms frames, {s.timing.exposure_s * 1e3:g} ms exposure):",
             "  timing  G (V/µm)  σx (µm)  σy (µm)  ringing (Hz)  stop"]
    for r in rows:
        lines.append(f"  {r['timing']:6s}  {r['gain_V_per_um']:8.2f}  {r['sigma_x_um']:7.3f}  "
                     f"{r['sigma_y_um']:7.3f}  {r['ringing_hz']:12.2f}  {r['stop_reason']}")
    lines.append(f"wrote {out_dir}/sweep.parquet")
    finish(summary, out_dir, as_json, "\n".join(lines))
