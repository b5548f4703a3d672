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
import pytest

from ekstretch.dashboard.hub import LiveHub
from ekstretch.dashboard.server import DashboardServer

FLOOD = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_dashboard_flood.py"


@pytest.mark.slow
def test_a_200_client_flood_drops_at_most_one_percent_of_the_frames(trap_rig):
    rig = trap_rig(hold_s=9.0, backend="micromanager")  # the flood: 5 s of the 9 s hold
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
        clock = rig.instrument.clock  # the frames' clock
        t_go = clock.now()
        flood.stdin.write("go\n")
        flood.stdin.flush()
        counts = json.loads(flood.stdout.readline())
        t_end = clock.now()  # the clients have all finished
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
    hold = rec["state"].astype(str) == "hold"
    frames, t = rec["frame"][hold].astype(np.int64), rec["t_s"][hold].astype(float)
    gaps = (np.diff(frames) - 1).clip(min=0)
    during = (t[1:] > t_go) & (t[1:] <= t_end)  # frames that arrived while it flooded
    dropped, seen = int(gaps[during].sum()), int(during.sum())
    print(f"flood of {t_end - t_go:.1f} s: {dropped} of {seen + dropped} frames dropped; "
          f"rest of the hold: {int(gaps[~during].sum())} of {int((~during).sum())}; "
          f"clients: {counts}; server: {stats}")
    assert seen > 0.9 * (t_end - t_go) / rig.settings.timing.frame_s
    assert dropped <= 0.01 * (seen + dropped)
    assert stats["requests"] > 50  # the flood reached the server …
    assert stats["delayed"] + stats["refused"] > 100  # … and was held back
