"""The dashboard cannot starve the loop: 200 local clients polling /api/state as fast as they
can, for 5 s, against a trap on the wall clock (the twin through pymmcore-plus), drop ≤ 1 %
of the frames held meanwhile. The clients run in another process (as a hostile local client
would), from benchmarks/bench_dashboard_flood.py; loopback only, bounded in count and time."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ekstretch.dashboard.hub import LiveHub
from ekstretch.dashboard.server import DashboardServer

FLOOD = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_dashboard_flood.py"


def test_a_200_client_flood_drops_at_most_one_percent_of_the_frames(trap_rig):
    rig = trap_rig(hold_s=6.5, backend="micromanager")
    hub = LiveHub("flooded trap")
    server = DashboardServer(hub, port=0).start()  # the default: a process of its own
    # the clients' process is started (and its 200 threads) before the run, so that neither
    # forking it nor its start-up lands in the hold; it floods when told to
    flood = subprocess.Popen([sys.executable, str(FLOOD), "--port", str(server.port),
                              "--clients", "200", "--flood-s", "5", "--wait-stdin"],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert flood.stdout.readline().strip() == "ready"
        rig.start(hub)
        deadline = time.monotonic() + 60
        while hub.state != "hold" and rig.thread.is_alive():
            assert time.monotonic() < deadline, "never reached hold"
            time.sleep(0.05)
        time.sleep(0.3)
        flood.stdin.write("go\n")
        flood.stdin.flush()
        counts = json.loads(flood.stdout.readline())
        assert flood.wait(30) == 0
        res = rig.join(60)
        stats = server.stats()
    finally:
        if flood.poll() is None:
            flood.kill()
            flood.wait()
        flood.stdin.close()
        flood.stdout.close()
        server.close()
    assert res.stop_reason == "completed"
    rec = rig.records()
    frames = rec["frame"][rec["state"].astype(str) == "hold"].astype(np.int64)
    dropped = int((np.diff(frames) - 1).clip(min=0).sum())
    print(f"hold: {dropped} of {frames.size + dropped} frames dropped under the flood; "
          f"clients: {counts}; server: {stats}")
    assert frames.size > 150
    assert dropped <= 0.01 * (frames.size + dropped)
    assert stats["requests"] > 50  # the flood reached the server …
    assert stats["delayed"] + stats["refused"] > 100  # … and was held back
