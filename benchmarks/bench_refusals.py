"""Time the command line's refusal of bad settings (issue 19: "refused in under 2 s with a
one-line error").

Each case runs ``ekstretch trap …`` in a fresh process ``--repeats`` times and reports the wall
time (min / median), the CPU time (user + sys of the child, min), the exit code and the number
of lines on stderr, then the last stderr line. On a machine shared with other work, the CPU time
is the load-independent number; wall time ≈ CPU time on an idle machine.

    python benchmarks/bench_refusals.py [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _cases(folder: Path) -> list[tuple[str, list[str]]]:
    files = {
        "nan.toml": b"[object]\nmobility_um2_per_V_s = nan\n",
        "nonutf8.toml": b"[timing]\nframe_s = 0.1\n\xff\xfe bad\n",
        "vmax.toml": b"[device.electronics]\nv_max_V = inf\n",
        "watchdog.toml": b"[control]\nwatchdog_frames = inf\n",
    }
    for name, raw in files.items():
        (folder / name).write_bytes(raw)
    out = ["--duration", "1", "--out", str(folder / "run")]
    return [
        ("gain 1e9", ["trap", "--gain", "1e9", *out]),
        ("gain 100 (> 1.5 x instability)", ["trap", "--gain", "100", *out]),
        ("gain inf", ["trap", "--gain", "inf", *out]),
        ("mobility nan (TOML)", ["trap", "--config", str(folder / "nan.toml"), *out]),
        ("1-ns frame", ["trap", "--frame-ms", "1e-6", *out]),
        ("non-UTF-8 TOML", ["trap", "--config", str(folder / "nonutf8.toml"), *out]),
        ("v_max_V inf (TOML)", ["trap", "--config", str(folder / "vmax.toml"), *out]),
        ("watchdog_frames inf (TOML)", ["trap", "--config", str(folder / "watchdog.toml"), *out]),
        ("reference: --version (import only)", ["--version"]),
    ]


def _run(args: list[str]) -> tuple[float, float, int, str]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "ekstretch.cli", *args], capture_output=True,
                       text=True, timeout=120, env={**os.environ, "PYTHONPATH": os.pathsep.join(
                           p for p in sys.path if p)})
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, p.returncode, p.stderr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, cmd in _cases(Path(tmp)):
            runs = [_run(cmd) for _ in range(args.repeats)]
            walls = [r[0] for r in runs]
            err = runs[-1][3].strip()
            rows.append({"case": label, "wall_min_s": min(walls),
                         "wall_median_s": statistics.median(walls),
                         "cpu_min_s": min(r[1] for r in runs), "exit_code": runs[-1][2],
                         "stderr_lines": len(err.splitlines()),
                         "message": err.splitlines()[-1] if err else ""})
    load = os.getloadavg()[0]
    if args.json:
        print(json.dumps({"load_average_1min": load, "cases": rows}, indent=2))
        return
    print(f"load average (1 min): {load:.1f} on {os.cpu_count()} cores")
    for r in rows:
        print(f"{r['case']:36s} wall {r['wall_min_s']:.2f}/{r['wall_median_s']:.2f} s  "
              f"cpu {r['cpu_min_s']:.2f} s  exit {r['exit_code']}  lines {r['stderr_lines']}")
        if r["message"]:
            print(f"    {r['message']}")


if __name__ == "__main__":
    main()
