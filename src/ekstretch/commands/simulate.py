"""``ekstretch simulate``: run the twin at constant voltages and record what it sees."""

from __future__ import annotations

import math
import time
from pathlib import Path

import click
import numpy as np
import pandas as pd
from tqdm import tqdm

from ekstretch import __version__
from ekstretch.commands.common import (
    build_settings,
    prepare_out_dir,
    settings_options,
    write_json,
)
from ekstretch.data.video import write_ome_tiff


@click.command()
@settings_options
@click.option("--voltage", type=float, default=20.0, show_default=True,
              help="Stretching voltage Vs = V1 = V2, V.")
@click.option("--dv", type=float, default=0.0, show_default=True,
              help="Offset (V1 − V2)/2, V (drift along x).")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=10.0,
              show_default=True, help="Simulated time, s.")
@click.option("--frame-ms", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Frame period, ms (default: preset).")
@click.option("--exposure-ms", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Exposure, ms (≤ frame; default: preset).")
@click.option("--roi", "roi_px", type=click.IntRange(16, 1200), default=None,
              help="Square camera ROI side centred on the sensor, px (default: search size).")
@click.option("--place", type=click.IntRange(0, 20), default=1, show_default=True,
              help="Objects placed near the stagnation point at t=0 (plus inflow).")
@click.option("--no-inflow", is_flag=True, help="No molecules arriving from the inlets.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def simulate(preset, config_path, seed, voltage, dv, duration, frame_ms, exposure_ms, roi_px,
             place, no_inflow, out, as_json) -> None:
    """Simulate the device at constant voltages; write an OME-TIFF stack, the ground truth
    (truth.parquet) and summary.json into --out."""
    from ekstretch.physics.microscope import SimulatedMicroscope

    s = build_settings(
        preset, config_path, seed,
        **{"timing.frame_s": None if frame_ms is None else frame_ms / 1e3,
           "timing.exposure_s": None if exposure_ms is None else exposure_ms / 1e3,
           "tracking.search_px": roi_px},
    )
    if exposure_ms is None and frame_ms is not None and s.timing.exposure_s > s.timing.frame_s:
        s = build_settings(preset, config_path, seed,
                           **{"timing.frame_s": frame_ms / 1e3,
                              "timing.exposure_s": frame_ms / 1e3,
                              "tracking.search_px": roi_px})
    v1, v2 = voltage + dv, voltage - dv
    vmax = s.device.electronics.v_max_V
    if not (0 <= v1 <= vmax and 0 <= v2 <= vmax):
        raise click.UsageError(
            f"--voltage {voltage} with --dv {dv} gives V1={v1}, V2={v2}: both must lie in "
            f"[0, {vmax}] V (device.electronics.v_max_V)"
        )
    out_dir = prepare_out_dir(out)
    mic = SimulatedMicroscope(s, inflow=not no_inflow)
    rng = np.random.default_rng(s.seed + 1)
    for _ in range(place):
        mic.add_object(*rng.normal(0.0, 1.0, 2))
    mic.write_voltages(v1, v2)
    n_frames = max(1, math.floor(duration / s.timing.frame_s + 1e-9))
    _, _, w, h = mic.roi
    rows: list[dict] = []
    t_wall = time.perf_counter()

    def frames():
        with tqdm(total=n_frames, unit="frame", desc="simulate", disable=as_json,
                  leave=False) as bar:
            for _ in range(n_frames):
                fr = mic.next_frame()
                tr = fr.truth
                t_mid = 0.5 * (fr.t_start_s + fr.t_end_s)
                for k in range(len(tr.object_id)):
                    rows.append({
                        "frame": fr.frame_number, "t_s": t_mid,
                        "object_id": int(tr.object_id[k]), "kind": str(tr.kind[k]),
                        "preset": str(tr.preset[k]), "broken": bool(tr.broken[k]),
                        "x_um": float(tr.x_um[k]), "y_um": float(tr.y_um[k]),
                        "extension_um": float(tr.extension_um[k]),
                        "V1": tr.v1_V, "V2": tr.v2_V,
                    })
                bar.update()
                yield fr.image

    stack = out_dir / "stack.ome.tif"
    write_ome_tiff(stack, frames(), n_frames, (h, w), mic.pixel_um, s.timing.frame_s)
    wall = time.perf_counter() - t_wall
    cols = ["frame", "t_s", "object_id", "kind", "preset", "broken", "x_um", "y_um",
            "extension_um", "V1", "V2"]
    pd.DataFrame(rows, columns=cols).to_parquet(out_dir / "truth.parquet", index=False)
    coeff = mic.field_coefficients
    mu = abs(s.object.mobility_um2_per_V_s)
    summary = {
        "software_version": __version__,
        "preset": s.object.name,
        "seed": s.seed,
        "duration_s": n_frames * s.timing.frame_s,
        "frames": n_frames,
        "frame_time_s": s.timing.frame_s,
        "exposure_s": s.timing.exposure_s,
        "roi_px": list(mic.roi),
        "pixel_um": mic.pixel_um,
        "V1": v1,
        "V2": v2,
        "strain_rate_per_s": coeff.strain_rate_per_V * mu * voltage,
        "strain_rate_per_s_per_V": coeff.strain_rate_per_V * mu,
        "drift_um_per_s_per_V": coeff.drift_per_V * mu,
        "stagnation_point_um": list(mic.stagnation_um),
        "stagnation_point_px": list(mic.stagnation_px),
        "latency_asap_s": mic.readout_s + mic.transfer_s,
        "objects_seen": int(len({r["object_id"] for r in rows})),
        "wall_s": wall,
        "realtime_factor": n_frames * s.timing.frame_s / wall,
        "settings": s.model_dump(mode="json"),
    }
    write_json(out_dir / "summary.json", summary)
    if as_json:
        import json

        click.echo(json.dumps({k: v for k, v in summary.items() if k != "settings"}, indent=2))
    else:
        click.echo(
            f"simulated {summary['duration_s']:.3g} s ({n_frames} frames, {w}×{h} px) of "
            f"{s.object.name} at V1={v1:g} V, V2={v2:g} V in {wall:.1f} s "
            f"({summary['realtime_factor']:.1f}× real time)\n"
            f"strain rate {summary['strain_rate_per_s']:.3g} 1/s; "
            f"{summary['objects_seen']} objects seen\n"
            f"wrote {Path(stack)}, truth.parquet, summary.json"
        )
