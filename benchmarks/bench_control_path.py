"""The control path (frame in hand → voltages written) of every run kind on the twin.

    python benchmarks/bench_control_path.py [--out DIR] [--stretch 10min] [--json]

Runs trap (60 s hold), sweep (gains 3, 6 V/µm, both timings, 20 s each), stretch (10 min by
default: the issue's run) and sort (3 min) with truth calibrations, and prints each run's
``control_path_median_ms``, ``control_path_p999_ms`` and ``control_path_max_ms`` from its
summary.json, with the frames whose control path was longest (state, ms). Target (issue 13):
p99.9 ≤ 1 ms and max ≤ 5 ms over the 10-min stretch, the frames that complete a molecule's
video included. Absolute times: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="/tmp/ekstretch-bench-control-path")
    ap.add_argument("--stretch", default="10min")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from ekstretch.data.reader import open_run
    from ekstretch.protocols.calibrate import write_truth_calibration

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cal_b = write_truth_calibration(out / "cal_b.json", "bead190", seed=5)
    cal_t = write_truth_calibration(out / "cal_t.json", "t4", seed=5)
    cal_s = write_truth_calibration(out / "cal_s.json", "t4", seed=5,
                                    sample={"mixture": {"lambda": 1.0, "t4": 1.0}})
    runs = {
        "trap": ["trap", "--object", "bead190", "--duration", "60s", "--calibration", str(cal_b)],
        "sweep": ["sweep", "--object", "bead190", "--gains", "3,6", "--duration", "20s",
                  "--calibration", str(cal_b)],
        "stretch": ["stretch", "--preset", "t4", "--duration", args.stretch, "--calibration",
                    str(cal_t)],
        "sort": ["sort", "--mixture", "lambda:t4=1:1", "--duration", "3min", "--calibration",
                 str(cal_s)],
    }
    res = {}
    for kind, cmd in runs.items():
        d = out / kind
        subprocess.run([sys.executable, "-m", "ekstretch", *cmd, "--seed", "5", "--out",
                        str(d), "--force", "--json"], check=True, capture_output=True)
        sm = json.loads((d / "summary.json").read_text())
        fr = open_run(d).frames
        worst = fr.nlargest(5, "control_path_us")[["state", "control_path_us"]]
        res[kind] = {k: sm.get(k) for k in ("frames", "control_path_median_ms",
                                            "control_path_p999_ms", "control_path_max_ms",
                                            "molecules")}
        res[kind]["worst"] = [(r.state, round(r.control_path_us / 1e3, 3))
                              for r in worst.itertuples()]
    if args.json:
        print(json.dumps(res, indent=2))
        return res
    print(f"{'run':8} {'frames':>7} {'median ms':>10} {'p99.9 ms':>9} {'max ms':>7}  worst")
    for k, r in res.items():
        print(f"{k:8} {r['frames']:7d} {r['control_path_median_ms']:10.3f} "
              f"{r['control_path_p999_ms']:9.3f} {r['control_path_max_ms']:7.3f}  {r['worst']}")
    return res


if __name__ == "__main__":
    main()
