"""The control path (frame in hand → voltages written) of every run kind on the twin.

    python benchmarks/bench_control_path.py [--out DIR] [--stretch 10min] [--realtime]
                                            [--kinds trap,sweep,stretch,sort] [--json]

Runs trap (60 s hold), sweep (gains 3, 6 V/µm, both timings, 20 s each), stretch (10 min by
default: the issue's run) and sort (3 min) with truth calibrations, and prints each run's
``control_path_median_ms``, ``control_path_p999_ms`` and ``control_path_max_ms`` from its
summary.json, with the frames whose control path was longest (state, ms). Target (issue 13):
p99.9 ≤ 1 ms and max ≤ 5 ms over the 10-min stretch, the frames that complete a molecule's
video included. Absolute times: run it on a quiet machine.

By default the twin runs on virtual time, as fast as the CPU allows: the loop's thread is busy
all the time (it also simulates), so the sinks compete with it for the two cores — a harder
case than an instrument, whose loop waits ≈ 49 ms of each 50-ms frame for the camera.
``--realtime`` paces the twin to wall time (as a microscope delivers frames; the 10-min stretch
then takes 10 min).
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
    ap.add_argument("--realtime", action="store_true",
                    help="pace the twin to wall time (frames as a camera delivers them)")
    ap.add_argument("--kinds", default="trap,sweep,stretch,sort",
                    help="comma-separated run kinds to measure")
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
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    unknown = sorted(set(kinds) - set(runs))
    if unknown:
        raise SystemExit(f"--kinds: unknown {unknown}; choose from {sorted(runs)}")
    if args.realtime and "sweep" in kinds:
        raise SystemExit("ekstretch sweep has no --realtime: leave it out (--kinds)")
    pace = ["--realtime"] if args.realtime else []
    res = {}
    for kind in kinds:
        cmd = runs[kind]
        d = out / kind
        r = subprocess.run([sys.executable, "-m", "ekstretch", *cmd, *pace, "--seed", "5",
                            "--out", str(d), "--force", "--json"], capture_output=True,
                           text=True)
        if r.returncode != 0:
            raise SystemExit(f"ekstretch {kind} failed (exit code {r.returncode}):\n"
                             f"{r.stderr[-3000:]}")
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
