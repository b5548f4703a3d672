"""Calibration on the twin with its own dilute sample (the instrument method) against the twin's
exact calibration, and the tracer-sample velocimetry beside it.

    python benchmarks/bench_calibration.py [--presets bead190 t4] [--seeds 1 2 3] [--tracer]

Per run: stagnation-point error (µm) and reported σ, strain-rate and drift errors (relative)
and reported σ, experiment time and wall time. Numbers go in docs/calibration.md.
"""

from __future__ import annotations

import argparse
import json
import time

from ekstretch.config import load_settings
from ekstretch.protocols.backend import make_instrument
from ekstretch.protocols.calibrate import calibrate_twin, truth_calibration
from ekstretch.protocols.calibrate_instrument import InstrumentPlan, calibrate_instrument


def errors(cal, truth) -> dict:
    pu = cal.pixel_um
    return {
        "err_x_um": (cal.stagnation_px[0] - truth.stagnation_px[0]) * pu,
        "err_y_um": (cal.stagnation_px[1] - truth.stagnation_px[1]) * pu,
        "sigma_x_um": cal.stagnation_sigma_px[0] * pu,
        "sigma_y_um": cal.stagnation_sigma_px[1] * pu,
        "err_strain_rel": cal.strain_rate_per_s_per_V / truth.strain_rate_per_s_per_V - 1,
        "sigma_strain_rel": cal.strain_rate_sigma_per_s_per_V / cal.strain_rate_per_s_per_V,
        "err_drift_rel": cal.drift_um_per_s_per_V / truth.drift_um_per_s_per_V - 1,
        "sigma_drift_rel": cal.drift_sigma_um_per_s_per_V / cal.drift_um_per_s_per_V,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", nargs="+", default=["bead190", "t4"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--tracer", action="store_true", help="also the tracer velocimetry")
    args = ap.parse_args()
    for preset in args.presets:
        for seed in args.seeds:
            s = load_settings(preset, overrides={"seed": seed})
            ins = make_instrument(s, "sim")
            truth = truth_calibration(ins.microscope)
            t0 = time.perf_counter()
            row = {"preset": preset, "seed": seed, "method": "instrument"}
            try:
                cal = calibrate_instrument(ins, s, InstrumentPlan.for_settings(s), 240.0)
                row.update(errors(cal, truth), objects=cal.n_tracks, pairs=cal.n_vectors)
            except Exception as exc:  # noqa: BLE001 - a benchmark reports failures
                row["error"] = str(exc)
            finally:
                ins.close()
            row.update(experiment_s=ins.clock.now(), wall_s=time.perf_counter() - t0)
            print(json.dumps(row), flush=True)
            if args.tracer:
                t0 = time.perf_counter()
                cal = calibrate_twin(s)
                print(json.dumps({"preset": preset, "seed": seed, "method": "tracer",
                                  **errors(cal, truth), "experiment_s": 29.0,
                                  "wall_s": time.perf_counter() - t0}), flush=True)


if __name__ == "__main__":
    main()
