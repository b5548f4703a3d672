"""Sorting λ from T4 in the twin: purity, recovery, rate and wall time of a long run.

    python benchmarks/bench_sort.py [--duration 30min] [--seed 1] [--calibration FILE]
                                    [--mixture lambda:t4=1:1] [--out DIR] [--json]

Runs ``ekstretch sort`` (the click command, so exactly what a user runs) on the twin: the
calibration is measured first (about 70 s of wall time) unless ``--calibration`` is given, then
``--duration`` of experiment time is sorted by maximum extension with the default threshold.
Prints the summary's purity, recovery, sorting rate, move rms error and the wall time, and
checks the target purity ≥ 95 % (exit status 1 if missed).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

from ekstretch.commands.sort import sort

KEYS = ("sorted", "sent_left", "sent_right", "classified", "purity", "purity_left",
        "purity_right", "recovery", "recovery_lambda", "recovery_t4", "misclassified",
        "molecules_per_hour", "move_rms_error_um_median", "move_rms_error_um_max", "unsorted",
        "lost", "move_timeouts", "screened_out", "threshold", "stop_reason", "wall_s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", default="30min")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--mixture", default="lambda:t4=1:1")
    ap.add_argument("--calibration", default=None)
    ap.add_argument("--out", default=None, help="run folder (default: a temporary one)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench_sort_")) / "run"
    args = ["--mixture", a.mixture, "--duration", a.duration, "--seed", str(a.seed),
            "--out", str(out), "--json"]
    if a.calibration:
        args += ["--calibration", a.calibration]
    t0 = time.perf_counter()
    try:
        sort.main(args, standalone_mode=False)
    except SystemExit as exc:  # finish() exits non-zero on a failed run
        if exc.code:
            print(f"sort run failed (exit {exc.code}); see {out}", file=sys.stderr)
            return 1
    wall_total = time.perf_counter() - t0
    sm = json.loads((out / "summary.json").read_text())
    res = {k: sm.get(k) for k in KEYS}
    res.update(wall_total_s=wall_total, calibrated=a.calibration is None, out=str(out),
               command="ekstretch sort " + " ".join(args), python=platform.python_version(),
               machine=platform.machine())
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:28s} {v:.3f}" if isinstance(v, float) else f"{k:28s} {v}")
    ok = isinstance(res["purity"], float) and res["purity"] >= 0.95
    print(f"target purity ≥ 95 %: {'met' if ok else 'MISSED'}", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
