"""A local flood of the live dashboard against a wall-clock trap: does the loop drop frames?

Runs ``ekstretch trap --backend micromanager --hardware twin --dashboard`` (the twin through
the real pymmcore-plus camera path, on the wall clock) in a subprocess and, once the dashboard
URL is printed, starts N client threads in *this* process that poll ``/api/state`` as fast as
they can (keep-alive connections, reconnecting on any error) for ``--flood-s`` seconds. The
run's ``dropped_frames`` and ``frames`` come from its summary.json.

Each ``--src DIR`` is one case (the ``src`` folder of an ekstretch checkout, e.g. an old one
exported with ``git archive``); ``--no-flood`` adds the same run without clients first. All
cases run back to back in one invocation, so they see the same machine load.

    python benchmarks/bench_dashboard_flood.py --src /tmp/old/src --src src --no-flood

Loopback only; bounded in clients, time and per-request timeouts.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

CAL_CODE = """
import datetime, sys
from ekstretch import __version__
from ekstretch.config import load_settings
from ekstretch.physics.microscope import SimulatedMicroscope
from ekstretch.tracking.calibration import Calibration
s = load_settings("bead190", overrides={"seed": 1})
mic = SimulatedMicroscope(s, inflow=False)
mu = abs(s.object.mobility_um2_per_V_s)
c = mic.field_coefficients
Calibration(stagnation_px=mic.stagnation_px, stagnation_sigma_px=(0.0, 0.0),
            pixel_um=mic.pixel_um, strain_rate_per_s_per_V=c.strain_rate_per_V * mu,
            drift_um_per_s_per_V=c.drift_per_V * mu, voltage_V=0.0, method="truth", n_tracks=0,
            timestamp=datetime.datetime.now(datetime.UTC).isoformat(),
            software_version=__version__).to_json(sys.argv[1])
"""


def flood(host: str, port: int, n_clients: int, seconds: float, stop: threading.Event,
          path: str = "/api/state", go: threading.Event | None = None) -> dict[str, int]:
    """N threads polling ``path`` as fast as they can for ``seconds`` or until ``stop``. With
    ``go``, the threads are started first and the window opens when ``go`` is set."""
    counts: dict[str, int] = {"ok": 0, "limited": 0, "errors": 0}
    lock = threading.Lock()
    begin = threading.Event()
    window = {"end": 0.0}

    def worker() -> None:
        begin.wait()
        conn = None
        ok = limited = errors = 0
        statuses: dict[str, int] = {}
        while time.monotonic() < window["end"] and not stop.is_set():
            try:
                if conn is None:
                    conn = http.client.HTTPConnection(host, port, timeout=2.0)
                conn.request("GET", path, headers={"Host": f"{host}:{port}"})
                r = conn.getresponse()
                r.read()
                if r.status == 200:
                    ok += 1
                else:
                    limited += 1
                    statuses[str(r.status)] = statuses.get(str(r.status), 0) + 1
                if r.getheader("Connection", "").lower() == "close":
                    conn.close()
                    conn = None
            except (OSError, http.client.HTTPException):
                errors += 1
                if conn is not None:
                    conn.close()
                conn = None
                time.sleep(0.001)
        if conn is not None:
            conn.close()
        with lock:
            counts["ok"] += ok
            counts["limited"] += limited
            counts["errors"] += errors
            for k, v in statuses.items():
                counts[f"status_{k}"] = counts.get(f"status_{k}", 0) + v

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(n_clients)]
    for t in threads:
        t.start()
    if go is not None:
        go.wait()
    window["end"] = time.monotonic() + seconds
    begin.set()
    for t in threads:
        t.join(seconds + 10.0)
    return counts


def wait_for_state(port: int, state: str, proc: subprocess.Popen, timeout_s: float) -> None:
    """Poll /api/state (10 Hz) until the protocol is in ``state`` or the run ends."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2.0)
            conn.request("GET", "/api/state")
            r = conn.getresponse()
            body = r.read()
            conn.close()
            if r.status == 200 and json.loads(body).get("protocol_state") == state:
                return
        except (OSError, http.client.HTTPException, ValueError):
            pass
        time.sleep(0.1)


def hold_drops(out: Path) -> tuple[int, int]:
    """Frames recorded in the hold phase and frames dropped between them (frame-number gaps),
    from the run's per-frame records (trajectory.parquet, or the dataset's frames/)."""
    import numpy as np
    import pandas as pd

    if (out / "trajectory.parquet").exists():
        df = pd.read_parquet(out / "trajectory.parquet")
    else:
        df = pd.concat([pd.read_parquet(p) for p in sorted((out / "frames").glob("*.parquet"))])
    phase = df["phase"] if "phase" in df.columns else df["state"]
    frames = np.asarray(df["frame"][phase.astype(str) == "hold"], np.int64)
    if frames.size < 2:
        return int(frames.size), 0
    return int(frames.size), int((np.diff(frames) - 1).clip(min=0).sum())


def run_case(src: str, n_clients: int, flood_s: float, hold_s: float, py: str,
             cal: Path, work: Path) -> dict:
    """One trap run (with ``src`` first on the path) and, if n_clients, the flood."""
    out = work / f"run-{time.monotonic_ns()}"
    env = {**os.environ, "PYTHONPATH": os.path.abspath(src), "PYTHONUNBUFFERED": "1"}
    cmd = [py, "-c", "from ekstretch.cli import main; main()", "trap", "--object", "bead190",
           "--seed", "1", "--calibration", str(cal), "--gain", "1.1", "--duration", str(hold_s),
           "--backend", "micromanager", "--hardware", "twin", "--dashboard", "--port", "0",
           "--json", "--out", str(out)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    url: list[str] = []
    got_url = threading.Event()

    def read_err() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            m = re.search(r"dashboard: (http://127\.0\.0\.1:(\d+)/)", line)
            if m and not url:
                url.append(m.group(2))
                got_url.set()

    reader = threading.Thread(target=read_err, daemon=True)
    reader.start()
    counts = None
    t0 = time.monotonic()
    if got_url.wait(120):
        port = int(url[0])
        wait_for_state(port, "hold", proc, 120.0)
        time.sleep(0.5)
    if n_clients and url and proc.poll() is None:
        stop = threading.Event()
        watcher = threading.Thread(target=lambda: (proc.wait(), stop.set()), daemon=True)
        watcher.start()
        counts = flood("127.0.0.1", port, n_clients, flood_s, stop)
    stdout, _ = proc.communicate(timeout=300)
    reader.join(5)
    if proc.returncode != 0:
        raise RuntimeError(f"trap exited {proc.returncode}")
    sm = json.loads((out / "summary.json").read_text())
    held, dropped = hold_drops(out)
    return {"hold_frames": held, "hold_dropped_frames": dropped,
            "hold_dropped_percent": 100.0 * dropped / max(held + dropped, 1), "src": src,
            "clients": n_clients, "flood_s": flood_s if n_clients else 0.0,
            "frames": sm["frames"], "dropped_frames": sm["dropped_frames"],
            "dropped_percent": 100.0 * sm["dropped_frames"] / max(sm["frames"]
                                                                  + sm["dropped_frames"], 1),
            "stop_reason": sm["stop_reason"], "wall_s": time.monotonic() - t0,
            "responses": counts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--src", action="append", default=None,
                    help="ekstretch src folder of one case (repeat; default: ./src)")
    ap.add_argument("--clients", type=int, default=200)
    ap.add_argument("--flood-s", type=float, default=5.0)
    ap.add_argument("--hold-s", type=float, default=7.0)
    ap.add_argument("--no-flood", action="store_true", help="first run without clients")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--wait-stdin", action="store_true",
                    help="with --port: start the client threads, print 'ready', and flood once "
                         "a line arrives on stdin")
    ap.add_argument("--port", type=int, default=None,
                    help="only flood the dashboard already serving on 127.0.0.1:PORT and print "
                         "the response counts as JSON (the tests use this)")
    args = ap.parse_args()
    if not 0 < args.clients <= 500 or not 0 < args.flood_s <= 30:
        ap.error("bounded: 1…500 clients, ≤ 30 s")
    if args.port is not None:
        go = threading.Event()
        if args.wait_stdin:  # start the threads now, flood when a line arrives on stdin
            window_s = args.flood_s

            def wait_line() -> None:
                sys.stdin.readline()
                go.set()

            threading.Thread(target=wait_line, daemon=True).start()
            print("ready", flush=True)
            out = flood("127.0.0.1", args.port, args.clients, window_s, threading.Event(),
                        go=go)
        else:
            out = flood("127.0.0.1", args.port, args.clients, args.flood_s, threading.Event())
        print(json.dumps(out), flush=True)
        return
    srcs = args.src or ["src"]
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        cal = work / "cal.json"
        subprocess.run([py, "-c", CAL_CODE, str(cal)], check=True,
                       env={**os.environ, "PYTHONPATH": os.path.abspath(srcs[-1])})
        results = []
        if args.no_flood:
            results.append(run_case(srcs[-1], 0, 0.0, args.hold_s, py, cal, work))
        for src in srcs:
            results.append(run_case(src, args.clients, args.flood_s, args.hold_s, py, cal, work))
    if args.json:
        print(json.dumps(results, indent=1))
        return
    for r in results:
        c = r["responses"] or {}
        print(f"{r['src']:<28} clients {r['clients']:>3}: hold {r['hold_dropped_frames']:>4} of "
              f"{r['hold_frames'] + r['hold_dropped_frames']:>4} frames dropped "
              f"({r['hold_dropped_percent']:.1f} %); whole run {r['dropped_frames']} of "
              f"{r['frames'] + r['dropped_frames']}; stop {r['stop_reason']}; responses "
              f"200: {c.get('ok', 0)}, refused/limited: {c.get('limited', 0)}, "
              f"errors: {c.get('errors', 0)}")


if __name__ == "__main__":
    main()
