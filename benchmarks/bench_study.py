"""A study of 8 trap cells on a local Dask cluster: 2 worker processes against 1, same run.

    python benchmarks/bench_study.py [--cells 8] [--hold 2s] [--out DIR] [--json]

The cells are a gain sweep run as a study (:func:`ekstretch.study.run_sweep_study`, what
``ekstretch sweep --gains … --workers N`` runs): bead190, asap timing, Vs = 20 V, gains
1.0, 1.25, … V/µm, hold ``--hold`` each, the twin's exact calibration shared by every cell,
seed 1. The study runs first with ``--workers 1`` and then with ``--workers 2`` into separate
folders (each a fresh LocalCluster, whose start-up is counted). Reported: wall time of each,
the speed-up, and whether every cell's summary is identical between the two (all keys but the
host's wall-clock ones). Target: speed-up ≥ 1.7 with identical summaries. On a shared,
loaded machine the speed-up is bounded by the free cores: the load average before and after
is printed beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from ekstretch.protocols.calibrate import write_truth_calibration  # noqa: E402
from ekstretch.study import run_sweep_study  # noqa: E402
from test_determinism import strip_wall_clock  # noqa: E402 - the determinism test's rule


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=8)
    ap.add_argument("--hold", default="2s")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_study_"))
    out.mkdir(parents=True, exist_ok=True)
    cal = write_truth_calibration(out / "calibration.json", "bead190", seed=1)
    gains = [round(1.0 + 0.25 * i, 4) for i in range(args.cells)]
    segments = [("asap", g) for g in gains]
    options = {"preset": "bead190", "calibration": str(cal)}
    res: dict = {"cells": args.cells, "hold": args.hold, "gains_V_per_um": gains,
                 "cpu_count": os.cpu_count(), "load_before": os.getloadavg()}
    tables = {}
    for workers in (1, 2):
        t0 = time.perf_counter()
        df, study = run_sweep_study(out / f"workers{workers}", segments, voltage_V=20.0,
                                    hold=args.hold, options=options, seed=1, workers=workers)
        res[f"wall_s_workers{workers}"] = time.perf_counter() - t0
        res[f"failed_workers{workers}"] = study.failed
        tables[workers] = [strip_wall_clock(json.loads(
            (out / f"workers{workers}" / "cells" / c / "summary.json").read_text()))
            for c in df["cell"]]
    res["load_after"] = os.getloadavg()
    res["speedup"] = res["wall_s_workers1"] / res["wall_s_workers2"]
    res["identical_summaries"] = tables[1] == tables[2]
    res["out"] = str(out)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{args.cells} trap cells ({args.hold} hold each) on {os.cpu_count()} cores, load "
              f"{res['load_before'][0]:.1f} → {res['load_after'][0]:.1f}: 1 worker "
              f"{res['wall_s_workers1']:.1f} s, 2 workers {res['wall_s_workers2']:.1f} s, "
              f"speed-up ×{res['speedup']:.2f}; identical per-cell summaries: "
              f"{res['identical_summaries']}; failed cells {res['failed_workers1']}, "
              f"{res['failed_workers2']}")
    return 0 if res["identical_summaries"] and not res["failed_workers2"] else 1


if __name__ == "__main__":
    sys.exit(main())
