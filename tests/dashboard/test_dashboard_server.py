"""The dashboard's HTTP server: what it serves, what it refuses, and that slow or vanished
clients cannot slow the control loop (loopback only)."""

from __future__ import annotations

import http.client
import json
import socket
import time

import numpy as np
import pytest

from ekstretch.dashboard.hub import LiveHub
from ekstretch.dashboard.pacing import pace_instrument
from ekstretch.dashboard.server import DashboardServer


def _request(server, method, path, body=None, headers=None):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    try:
        data = None if body is None else (body if isinstance(body, bytes)
                                          else json.dumps(body).encode())
        hdrs = {"Content-Type": "application/json"} if data is not None else {}
        hdrs.update(headers or {})
        conn.request(method, path, body=data, headers=hdrs)
        r = conn.getresponse()
        payload = r.read()
        return r.status, dict(r.getheaders()), payload
    finally:
        conn.close()


@pytest.fixture
def live(trap_rig):
    """A paced twin trap (long hold) with its hub and server; stopped at teardown."""
    rig = trap_rig(hold_s=60.0)
    pace_instrument(rig.instrument, speed=2.0)
    hub = LiveHub("trap test")
    server = DashboardServer(hub, port=0, stream_period_s=0.05).start()
    rig.start(hub)
    deadline = time.monotonic() + 30
    while hub.snapshot()["image_seq"] < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    yield rig, hub, server
    if hub.running:
        hub.request("stop")
    rig.join(30)
    server.close()


def test_page_state_and_image_are_served(live):
    rig, hub, server = live
    status, headers, body = _request(server, "GET", "/")
    assert status == 200 and b"/static/app.js" in body
    assert "default-src 'self'" in headers["Content-Security-Policy"]
    for name in ("app.js", "style.css"):
        assert _request(server, "GET", f"/static/{name}")[0] == 200
    assert _request(server, "GET", "/static/../hub.py")[0] == 404
    status, _, body = _request(server, "GET", "/api/state")
    st = json.loads(body)  # strict JSON: NaN would not parse in a browser
    assert status == 200 and st["running"] and st["frames"] > 0
    assert len(st["trace"]["t_s"]) == st["frames"] or st["frames"] > len(st["trace"]["t_s"]) - 5
    assert st["limits"] == {"v_max_V": 200.0, "gain_max_V_per_um": 100.0, "has_gain": True,
                            "voltage_name": "Vs"}
    status, headers, png = _request(server, "GET", "/api/image.png")
    assert status == 200 and png.startswith(b"\x89PNG")
    meta = json.loads(headers["X-Image-Meta"])
    assert meta["width"] > 0 and len(meta["roi"]) == 4


def test_controls_are_validated_and_applied(live):
    rig, hub, server = live
    status, _, body = _request(server, "POST", "/api/control", {"action": "gain", "value": 2.5})
    assert status == 200 and json.loads(body)["applied"] is True
    assert rig.controller.gain_V_per_um == 2.5
    status, _, body = _request(server, "POST", "/api/control", {"action": "voltage", "value": 900})
    assert status == 400 and "outside [0, 200] V" in json.loads(body)["error"]
    assert rig.controller.vs_V == 20.0
    bad = [({"action": "gain", "value": "2; rm -rf"}, 400, "must be a number"),
           ({"action": "gain", "value": 2, "extra": 1}, 400, "expected"),
           (b"{not json", 400, "not valid JSON"),
           ([1, 2], 400, "expected"),
           (b"x" * 5000, 413, "bytes")]
    for payload, code, text in bad:
        status, _, body = _request(server, "POST", "/api/control", payload)
        assert status == code and text in json.loads(body)["error"], payload
    status, _, _ = _request(server, "POST", "/api/control", b'{"action": "stop"}',
                            {"Content-Type": "text/plain"})
    assert status == 415
    status, _, _ = _request(server, "POST", "/api/control", {"action": "stop"},
                            {"Origin": "http://attacker.invalid"})
    assert status == 403
    status, _, _ = _request(server, "GET", "/api/state", headers={"Host": "attacker.invalid"})
    assert status == 403
    assert hub.running  # none of the refused requests stopped the run
    status, _, _ = _request(server, "POST", "/api/control", {"action": "stop"})
    assert status == 200
    run = rig.join(10)
    assert run.summary["stop_reason"] == "stopped by user"
    assert rig.instrument.output.v == (0.0, 0.0)


def test_controls_need_the_token_when_required(trap_rig):
    rig = trap_rig(hold_s=1.0)
    hub = LiveHub("t")
    server = DashboardServer(hub, port=0, require_token=True, token="s3cret-token").start()
    try:
        assert server.url.endswith("#token=s3cret-token")
        rig.start(hub)
        while not hub.running:
            time.sleep(0.01)
        for headers in ({}, {"X-Ekstretch-Token": "wrong"}):
            status, _, body = _request(server, "POST", "/api/control", {"action": "stop"},
                                       headers)
            assert status == 401 and "token" in json.loads(body)["error"]
        assert _request(server, "GET", "/api/state")[0] == 200  # reads stay open
        status, _, _ = _request(server, "POST", "/api/control", {"action": "pause"},
                                {"X-Ekstretch-Token": "s3cret-token"})
        assert status == 200
        hub.request("stop")
        assert rig.join(30).summary["stop_reason"] == "stopped by user"
    finally:
        server.close()


def _stream_messages(server, n):
    """Read n Server-Sent Events."""
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    f = sock.makefile("rb")
    try:
        sock.sendall(f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n"
                     .encode())
        while f.readline() not in (b"\r\n", b""):
            pass  # headers
        out, kind = [], None
        while len(out) < n:
            line = f.readline()
            if not line:
                break
            if line.startswith(b"event: "):
                kind = line[7:].strip().decode()
            elif line.startswith(b"data: "):
                out.append((kind, json.loads(line[6:])))
        return out
    finally:
        f.close()
        sock.close()


def test_stream_starts_with_the_history_then_sends_increments_and_an_end(trap_rig):
    rig = trap_rig(hold_s=1.0)
    hub = LiveHub("t")
    server = DashboardServer(hub, port=0, stream_period_s=0.02).start()
    try:
        run = rig.run(hub)
        msgs = _stream_messages(server, 3)
        assert [k for k, _ in msgs] == ["state"] * 3
        assert len(msgs[0][1]["trace"]["t_s"]) == run.summary["frames"]  # the history
        assert msgs[1][1]["trace"]["t_s"] == []  # then only what is new
        assert len(msgs[0][1]["events"]) >= 3 and msgs[1][1]["events"] == []
        hub.run_finished(run.summary["stop_reason"])
        msgs = _stream_messages(server, 5)
        assert len(msgs) == 1 and msgs[0][0] == "end"  # …and the stream closes
        assert msgs[0][1]["stop_reason"] == "completed" and msgs[0][1]["state"] == "finished"
    finally:
        server.close()


def test_a_stalled_or_vanished_client_does_not_slow_the_loop(trap_rig):
    """A client that opens the stream and never reads, one that vanishes, and one polling
    hard: the paced run still ends on time and the hub's per-frame cost stays small."""
    rig = trap_rig(hold_s=2.0)
    pace_instrument(rig.instrument, speed=2.0)
    hub = LiveHub("t")
    server = DashboardServer(hub, port=0, stream_period_s=0.01, write_timeout_s=0.5).start()
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    try:
        t0 = time.perf_counter()
        rig.start(hub)
        stalled.connect(("127.0.0.1", server.port))
        stalled.sendall(f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n"
                        .encode())  # … and never read
        with socket.create_connection(("127.0.0.1", server.port)) as gone:
            gone.sendall(f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n"
                         .encode())
            gone.recv(64)  # the stream has started: now vanish
        polls = 0
        while rig.thread.is_alive() and polls < 2000:
            _request(server, "GET", "/api/image.png")
            _request(server, "GET", "/api/state")
            polls += 1
        run = rig.join(30)
        wall_s = time.perf_counter() - t0
        virtual_s = float(run.records["t_s"][-1])
        assert run.summary["stop_reason"] == "completed"
        print(f"wall {wall_s:.2f} s for {virtual_s:.2f} s of twin time at 2x")
        assert wall_s < virtual_s / 2 + 1.5, (wall_s, virtual_s)  # paced, never held up
        ov = hub.overhead_us
        assert np.median(ov) < 100.0 and np.percentile(ov, 99) < 2000.0
        assert polls > 10
        deadline = time.monotonic() + 5
        while server.streams_dropped < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.streams_dropped == 2  # the vanished and the stalled client were dropped
        assert server.streams_open == 0
    finally:
        stalled.close()
        server.close()
