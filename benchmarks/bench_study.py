"""A study of 8 trap cells on a local Dask cluster: 2 worker processes against 1, same run.

    python benchmarks/bench_study.py [--cells 8] [--hold 2s] [--repeats 1] [--out DIR] [--json]

The cells are a gain sweep run as a study (:func:`ekstretch.study.run_sweep_study`, what
``ekstretch sweep --gains … --workers N`` runs): bead190, asap timing, Vs = 20 V, gains
1.0, 1.25, … V/µm, hold ``--hold`` each, the twin's exact calibration shared by every cell,
seed 1. Each study runs into its own folder on a fresh LocalCluster, whose start-up is counted.

Order bias: the first study to run pays the numba compile (the cells' on-disk cache) and the
twin's field solve (``EKSTRETCH_CACHE_DIR``), which made a cold ``workers 1`` look 3.8× slower
than ``workers 2``. So one untimed warm-up cell runs first (a 1-cell study, its wall printed),
and every repeat times both studies, alternating the order (repeat 1: 1 then 2 workers,
repeat 2: 2 then 1, …). Reported: each study's wall, each repeat's speed-up, their median,
and whether every cell's summary is identical between all the studies (all keys but the
host's wall-clock ones). Target: speed-up ≥ 1.7 with identical summaries. On a shared, loaded
machine the speed-up is bounded by the free cores: the load average before and after is
printed beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from ekstretch.protocols.calibrate import write_truth_calibration  # noqa: E402
from ekstretch.study import run_sweep_study  # noqa: E402
from test_determinism import strip_wall_clock  # noqa: E402 - the determinism test's rule


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=8)
    ap.add_argument("--hold", default="2s")
    ap.add_argument("--repeats", type=int, default=1,
                    help="timed pairs; the order alternates (1→2, 2→1, …)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_study_"))
    out.mkdir(parents=True, exist_ok=True)
    cal = write_truth_calibration(out / "calibration.json", "bead190", seed=1)
    gains = [round(1.0 + 0.25 * i, 4) for i in range(args.cells)]
    options = {"preset": "bead190", "calibration": str(cal)}
    res: dict[str, Any] = {"cells": args.cells, "hold": args.hold, "gains_V_per_um": gains,
                           "cpu_count": os.cpu_count(), "load_before": os.getloadavg()}

    def study(folder: Path, segments: list[tuple[str, float]], workers: int
              ) -> tuple[float, list[Any], int]:
        t0 = time.perf_counter()
        df, st = run_sweep_study(folder, segments, voltage_V=20.0, hold=args.hold,
                                 options=options, seed=1, workers=workers)
        wall = time.perf_counter() - t0
        summaries = [strip_wall_clock(json.loads(
            (folder / "cells" / c / "summary.json").read_text())) for c in df["cell"]]
        return wall, summaries, st.failed

    # warm-up: one cell compiles the numba kernels and solves the field (cached on disk)
    res["warmup_wall_s"], _, _ = study(out / "warmup", [("asap", gains[-1])], 1)
    runs: list[dict[str, Any]] = []
    summaries: list[list[Any]] = []
    for r in range(args.repeats):
        order = (1, 2) if r % 2 == 0 else (2, 1)
        walls: dict[int, float] = {}
        for workers in order:
            wall, sm, failed = study(out / f"r{r + 1}_workers{workers}",
                                     [("asap", g) for g in gains], workers)
            walls[workers] = wall
            summaries.append(sm)
            runs.append({"repeat": r + 1, "workers": workers, "wall_s": wall,
                         "failed": failed})
        res.setdefault("speedups", []).append(walls[1] / walls[2])
        res.setdefault("orders", []).append(list(order))
    res["runs"] = runs
    res["load_after"] = os.getloadavg()
    res["speedup_median"] = statistics.median(res["speedups"])
    res["identical_summaries"] = all(s == summaries[0] for s in summaries)
    res["failed"] = sum(r["failed"] for r in runs)
    res["out"] = str(out)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{args.cells} trap cells ({args.hold} hold each) on {os.cpu_count()} cores, load "
              f"{res['load_before'][0]:.1f} → {res['load_after'][0]:.1f}; warm-up cell "
              f"{res['warmup_wall_s']:.1f} s")
        for r in runs:
            print(f"  repeat {r['repeat']}: {r['workers']} worker(s) {r['wall_s']:.1f} s"
                  f" (failed {r['failed']})")
        print(f"speed-up per repeat {', '.join(f'×{s:.2f}' for s in res['speedups'])} "
              f"(orders {res['orders']}), median ×{res['speedup_median']:.2f}; identical "
              f"per-cell summaries: {res['identical_summaries']}")
    return 0 if res["identical_summaries"] and not res["failed"] else 1


if __name__ == "__main__":
    sys.exit(main())
