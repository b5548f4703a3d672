"""The automated stretch run in the twin, end to end: wall time, memory and what it records.

    python benchmarks/bench_stretch.py [--duration 4h] [--calibration C] [--out DIR] [--json]

Runs ``ekstretch stretch --preset t4 --duration D --out DIR --calibration C --json`` in a
child process, exactly as a user would (make C once with ``ekstretch calibrate --preset t4
--out /tmp/calt4``; without ``--calibration`` one is made first, in DIR's parent, and its
time is reported separately). Reports:

* wall time of the run, real-time factor (experiment s per wall s), peak RSS of the child
  (``resource.getrusage(RUSAGE_CHILDREN).ru_maxrss``);
* molecules (fully stretched), molecules/hour, time to 10 molecules (experiment time, from
  summary.json, and wall time, from polling events.jsonl while the run goes),
  intact_unperturbed_fraction and the broken/perturbed flag precision/recall against the
  twin's ground truth (summary.json);
* a baseline measured in the same run, before and after it: ``ref`` = one
  ``Generator.standard_normal`` fill of a 600×600 float64 frame (a fixed NumPy workload no
  change to the package can speed up), and ``wall/ref`` = wall time per frame of the run in
  units of it, which moves much less than the absolute numbers on a shared machine.

Targets (4 h): wall ≤ 20 min, peak RSS ≤ 1.5 GB, ≥ 400 molecules, first 10 within ~8 min.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGETS = {"wall_s": 20 * 60.0, "peak_rss_mb": 1536.0, "molecules": 400}


def parse_duration(text: str) -> float:
    from ekstretch.commands.experiment import parse_duration as parse

    return parse(text)


def ref_ms(repeats: int = 60) -> float:
    """Median time of one standard_normal fill of a 600×600 float64 frame, ms."""
    rng = np.random.default_rng(0)
    buf = np.empty((600, 600))
    rng.standard_normal(out=buf)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        rng.standard_normal(out=buf)
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def _cli() -> list[str]:
    exe = shutil.which("ekstretch", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "ekstretch.cli"]


def make_calibration(out: Path) -> tuple[Path, float]:
    t = time.perf_counter()
    subprocess.run([*_cli(), "calibrate", "--preset", "t4", "--out", str(out)], check=True,
                   stdout=subprocess.DEVNULL)
    return out / "calibration.json", time.perf_counter() - t


def _molecule_events(path: Path, pos: int) -> tuple[int, int]:
    """Count 'molecule' events (fully stretched) appended to events.jsonl since byte pos."""
    if not path.exists():
        return 0, pos
    with path.open("rb") as f:
        f.seek(pos)
        chunk = f.read()
    end = chunk.rfind(b"\n") + 1  # whole lines only
    n = 0
    for line in chunk[:end].splitlines():
        if b'"event": "molecule"' in line and b'"outcome": "stretched"' in line:
            n += 1
    return n, pos + end


def run(duration_s: float, calibration: Path, out: Path, seed: int | None = None,
        poll_s: float = 2.0) -> dict:
    """One stretch run in a child process; returns the measured numbers."""
    cmd = [*_cli(), "stretch", "--preset", "t4", "--duration", f"{duration_s:g}s", "--out",
           str(out), "--calibration", str(calibration), "--json"]
    if seed is not None:
        cmd += ["--seed", str(seed)]
    ref_before = ref_ms()
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    n_done, pos, wall_10 = 0, 0, None
    while proc.poll() is None:
        time.sleep(poll_s)
        n, pos = _molecule_events(out / "events.jsonl", pos)
        n_done += n
        if wall_10 is None and n_done >= 10:
            wall_10 = time.perf_counter() - t0
    stdout, stderr = proc.communicate()
    wall = time.perf_counter() - t0
    if wall_10 is None:
        n, pos = _molecule_events(out / "events.jsonl", pos)
        if n_done + n >= 10:
            wall_10 = wall  # reached between the last poll and the end
    ref_after = ref_ms()
    if proc.returncode != 0:
        raise RuntimeError(f"stretch run failed ({proc.returncode}): {stderr.decode()[-2000:]}")
    peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    sm = json.loads((out / "summary.json").read_text())
    frames = sm.get("frames") or 0
    ref = 0.5 * (ref_before + ref_after)
    keys = ("molecules", "molecules_per_hour", "time_to_10_molecules_s",
            "intact_unperturbed_fraction", "broken_flag_precision", "broken_flag_recall",
            "broken_true_count", "perturbed_flag_precision", "perturbed_flag_recall",
            "perturbed_true_count", "median_extension_time_s", "screened_out", "outcomes",
            "stop_reason", "dropped_frames")
    return {
        "command": " ".join(cmd),
        "duration_s": duration_s,
        "wall_s": wall,
        "run_wall_s": sm.get("wall_s"),
        "realtime_factor": duration_s / wall,
        "peak_rss_mb": peak_kb / 1024.0,
        "frames": frames,
        "wall_ms_per_frame": wall / frames * 1e3 if frames else float("nan"),
        "wall_to_10_molecules_s": wall_10,
        "ref_ms_before": ref_before,
        "ref_ms_after": ref_after,
        "wall_per_frame_over_ref": (wall / frames * 1e3 / ref) if frames else float("nan"),
        **{k: sm.get(k) for k in keys},
    }


def _fmt(v, spec: str = ".3g") -> str:
    return "-" if v is None else format(v, spec)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", default="4h", help="experiment time (4h, 30min, 300s…)")
    ap.add_argument("--calibration", type=Path, default=None, help="calibration.json")
    ap.add_argument("--out", type=Path, default=None,
                    help="run folder (must not exist; default: a temporary one, removed)")
    ap.add_argument("--seed", type=int, default=None, help="seed (default: the preset's)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    duration_s = parse_duration(args.duration)
    tmp = None
    if args.out is None:
        tmp = Path(tempfile.mkdtemp(prefix="bench_stretch_"))
        out = tmp / "run"
    else:
        out = args.out
    cal_s = None
    try:
        cal = args.calibration
        if cal is None:
            cal, cal_s = make_calibration(out.parent / (out.name + "_calibration"))
        res = run(duration_s, cal, out, args.seed)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    res["calibration_wall_s"] = cal_s
    res["machine"] = f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"
    res["python"] = platform.python_version()
    res["targets"] = TARGETS
    if args.json:
        print(json.dumps(res, indent=2, default=str))
        return res
    h = duration_s / 3600
    print(f"stretch run, {h:g} h of experiment time ({res['frames']} frames)")
    print(f"  wall {res['wall_s']:.0f} s ({res['wall_s'] / 60:.1f} min, target ≤ 20 min for 4 h)"
          f"; real-time factor {res['realtime_factor']:.1f}x; "
          f"{res['wall_ms_per_frame']:.2f} ms/frame")
    print(f"  ref (600x600 standard_normal) {res['ref_ms_before']:.2f} / "
          f"{res['ref_ms_after']:.2f} ms before/after; wall per frame / ref "
          f"{res['wall_per_frame_over_ref']:.2f}")
    print(f"  peak RSS {res['peak_rss_mb']:.0f} MB (target ≤ 1536 MB)")
    print(f"  molecules {res['molecules']} ({_fmt(res['molecules_per_hour'], '.0f')}/h); "
          f"10th at {_fmt(res['time_to_10_molecules_s'], '.0f')} s experiment time, "
          f"{_fmt(res['wall_to_10_molecules_s'], '.0f')} s wall")
    print(f"  intact & unperturbed {_fmt(res['intact_unperturbed_fraction'], '.2f')}; "
          f"broken flag precision/recall {_fmt(res['broken_flag_precision'], '.2f')}/"
          f"{_fmt(res['broken_flag_recall'], '.2f')} (true {res['broken_true_count']}); "
          f"perturbed {_fmt(res['perturbed_flag_precision'], '.2f')}/"
          f"{_fmt(res['perturbed_flag_recall'], '.2f')} (true {res['perturbed_true_count']})")
    print(f"  outcomes {res['outcomes']}; screened out {res['screened_out']}; "
          f"stop {res['stop_reason']}; dropped frames {res['dropped_frames']}")
    return res


if __name__ == "__main__":
    main()
