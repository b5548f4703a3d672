"""How fast the output guardian zeroes the twin output card after the run process dies.

Two scenes, each killed N times at a random (seeded) moment, latency = the guardian's 0 V
record on the card's clock − the kill time on the same clock (CLOCK_MONOTONIC):

* ``writer``: a small process with the card and a guardian, writing every 5 ms (SIGKILL,
  or SIGSEGV with ``--signal SEGV``);
* ``trap``: ``ekstretch trap --backend micromanager --hardware twin`` killed ~1 s into its
  hold.

Also the card's write time (``TwinCard.write``, µs) over 20 000 writes.

    python benchmarks/bench_guardian.py [--kills 30] [--traps 5] [--signal KILL|SEGV] [--json]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "hardware"))

from test_guardian import Writer, check_zeroed_by_guardian  # noqa: E402

from ekstretch.hardware.twin_card import TwinCard, child_env  # noqa: E402


def stats_ms(x: list[float]) -> dict:
    a = np.asarray(x) * 1e3
    return {"n": int(a.size), "min_ms": float(a.min()), "median_ms": float(np.median(a)),
            "p90_ms": float(np.percentile(a, 90)), "max_ms": float(a.max())}


def writer_kills(root: Path, n: int, sig: int, rng: np.random.Generator
                 ) -> tuple[list[float], list[float]]:
    """Latencies from just before the kill() call and from just after it returned."""
    before, after = [], []
    for i in range(n):
        w = Writer(root / f"w{i}")
        w.wait_for("writing")
        time.sleep(rng.uniform(0.0, 0.2))
        t_kill = w.kill(sig)
        rows, glog = w.finish()
        lat = check_zeroed_by_guardian(rows, glog, t_kill, w.t_sent)
        before.append(lat)
        after.append(lat - (w.t_sent - t_kill))
    return before, after


def trap_kills(root: Path, n: int, rng: np.random.Generator) -> list[float]:
    from ekstretch.protocols.calibrate import write_truth_calibration

    cal = write_truth_calibration(root / "cal.json", "bead190", seed=3)
    cfg = root / "sample.toml"
    cfg.write_text("[sample]\nconcentration_pM = 0.1\n")
    out = []
    for i in range(n):
        run = root / f"trap{i}"
        err = open(root / f"trap{i}.stderr", "w")  # noqa: SIM115
        proc = subprocess.Popen(
            [sys.executable, "-m", "ekstretch.cli", "trap", "--backend", "micromanager",
             "--hardware", "twin", "--config", str(cfg), "--seed", str(3 + i),
             "--duration", "60", "--calibration", str(cal), "--out", str(run), "--json"],
            stdout=subprocess.DEVNULL, stderr=err, env=child_env())
        err.close()
        log = run / "twin_outputs.jsonl"
        hold_after = rng.uniform(10, 40)  # feedback writes before the kill
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"trap {i} ended by itself before the kill: "
                                   f"{(root / f'trap{i}.stderr').read_text()[-2000:]}")
            rows = [json.loads(x) for x in log.read_text().splitlines()] if log.exists() else []
            held = [r for r in rows if r["writer"] == "ekstretch" and r["V1_V"] != r["V2_V"]]
            if len(held) >= hold_after:
                break
            time.sleep(0.02)
        t0 = rows[0]["t0_monotonic_s"]
        t_kill = time.perf_counter() - t0
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        deadline = time.perf_counter() + 5
        while (rows := [json.loads(x) for x in log.read_text().splitlines()])[-1]["writer"] \
                != "guardian":
            if time.perf_counter() > deadline:
                raise RuntimeError(f"trap {i}: no guardian line: {rows[-2:]}")
            time.sleep(0.01)
        out.append(rows[-1]["t_s"] - t_kill)
    return out


def write_times(n: int) -> dict:
    card = TwinCard.start(None, time.perf_counter(), 100.0)
    dts = np.empty(n)
    try:
        for i in range(n):
            a = time.perf_counter()
            card.write(float(i % 100), 1.0)
            dts[i] = time.perf_counter() - a
            if i % 50 == 0:
                time.sleep(1e-3)  # let the card process keep up, as a frame loop does
    finally:
        card.close()
    us = dts * 1e6
    return {"n": n, "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--kills", type=int, default=30)
    p.add_argument("--traps", type=int, default=5)
    p.add_argument("--signal", choices=["KILL", "SEGV"], default="KILL")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    rng = np.random.default_rng(a.seed)
    sig = getattr(signal, f"SIG{a.signal}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        before, after = writer_kills(root, a.kills, sig, rng)
        res = {"signal": a.signal, "write": write_times(20000), "writer": stats_ms(before),
               "writer_from_sent": stats_ms(after)}
        if a.traps:
            res["trap"] = stats_ms(trap_kills(root, a.traps, rng))
    if a.json:
        print(json.dumps(res, indent=2))
        return
    print(f"card write: median {res['write']['median_us']:.1f} µs, p99 "
          f"{res['write']['p99_us']:.1f} µs, max {res['write']['max_us']:.0f} µs")
    for k in ("writer", "writer_from_sent", "trap"):
        if k in res:
            r = res[k]
            sig_name = "SIGKILL" if k == "trap" else f"SIG{a.signal}"
            print(f"{k:16s} {sig_name} → guardian 0 V (n={r['n']}): min {r['min_ms']:.2f} "
                  f"median {r['median_ms']:.2f} p90 {r['p90_ms']:.2f} max {r['max_ms']:.2f} ms")


if __name__ == "__main__":
    main()
