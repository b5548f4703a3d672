"""The dashboard's web server: what it serves, what it refuses, the token, the rate limit, and
that slow, silent, stalled or vanished clients are dropped (loopback only; a fake engine)."""

from __future__ import annotations

import http.client
import json
import socket
import time

import pytest

from ekstretch.dashboard import server as server_mod
from ekstretch.dashboard.hub import LiveHub
from ekstretch.dashboard.server import DashboardServer, RateLimiter


def _request(server, method, path, body=None, headers=None, conn=None):
    own = conn is None
    conn = conn or http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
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
        if own:
            conn.close()


def _wait(predicate, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


@pytest.fixture
def live(fake_engine, request):
    """A fake run (50 frames/s) with its hub and a server (mode from the param)."""
    mode = getattr(request, "param", "thread")
    hub = LiveHub("fake run")
    server = DashboardServer(hub, port=0, mode=mode).start()
    eng = fake_engine([hub], frame_s=0.02)
    hub.bind(eng)
    eng.start()
    _wait(lambda: json.loads(_request(server, "GET", "/api/state")[2])["image_seq"] >= 2)
    yield eng, hub, server
    server.close()


@pytest.mark.parametrize("live", ["process", "thread"], indirect=True)
def test_page_state_image_and_controls(live):
    eng, hub, server = live
    status, headers, body = _request(server, "GET", "/")
    assert status == 200 and b"/static/app.js" in body
    assert "default-src 'self'" in headers["content-security-policy"]
    for name in ("app.js", "style.css"):
        assert _request(server, "GET", f"/static/{name}")[0] == 200
    assert _request(server, "GET", "/static/../hub.py")[0] == 404
    status, headers, body = _request(server, "GET", "/api/state")
    st = json.loads(body)  # strict JSON: NaN would not parse in a browser
    assert status == 200 and st["running"] and st["frames"] > 0
    assert len(st["trace"]["t_s"]) == st["frames"]
    assert st["limits"] == {"v_max_V": 200.0, "gain_max_V_per_um": 100.0, "has_gain": True,
                            "voltage_name": "Vs"}
    assert "default-src 'self'" in headers["content-security-policy"]
    status, headers, png = _request(server, "GET", "/api/image.png")
    assert status == 200 and png.startswith(b"\x89PNG")
    meta = json.loads(headers["x-image-meta"])
    assert meta["width"] == 64 and meta["roi"] == [100, 50, 64, 64]
    # controls: through the hub to the engine, and its refusals back
    status, _, body = _request(server, "POST", "/api/control", {"action": "gain", "value": 2.5})
    assert status == 200 and json.loads(body)["applied"] is True and eng.gain == 2.5
    status, _, body = _request(server, "POST", "/api/control", {"action": "voltage", "value": 900})
    assert status == 400 and "outside [0, 200] V" in json.loads(body)["error"]
    assert eng.vs == 20.0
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
    assert eng.stop_reason is None  # none of the refused requests stopped the run
    status, _, _ = _request(server, "POST", "/api/control", {"action": "stop"})
    assert status == 200
    eng.join()
    assert eng.stop_reason == "stopped by user"
    _wait(lambda: json.loads(_request(server, "GET", "/api/state")[2])["finished"])
    status, _, body = _request(server, "POST", "/api/control", {"action": "pause"})
    assert status == 409 and "no run in progress" in json.loads(body)["error"]


def test_off_loopback_reads_and_controls_need_the_token(fake_engine):
    hub = LiveHub("secret run")
    server = DashboardServer(hub, port=0, mode="thread", require_token=True,
                             token="s3cret-token").start()
    eng = fake_engine([hub], frame_s=0.02)
    hub.bind(eng)
    eng.start()
    try:
        assert server.url.endswith("#token=s3cret-token")
        _wait(lambda: hub.frames > 5)
        assert _request(server, "GET", "/")[0] == 200  # the page itself: it reads the fragment
        info = json.loads(_request(server, "GET", "/api/info")[2])
        assert info == {"mode": "live", "token_required": True}  # no title without the token
        for path in ("/api/state", "/api/image.png", "/api/stream"):
            for headers in ({}, {"X-Ekstretch-Token": "wrong"}):
                status, _, body = _request(server, "GET", path, headers=headers)
                assert status == 401 and "token" in json.loads(body)["error"], path
        ok = {"X-Ekstretch-Token": "s3cret-token"}
        assert _request(server, "GET", "/api/state", headers=ok)[0] == 200
        assert _request(server, "GET", "/api/state?token=s3cret-token")[0] == 200
        assert json.loads(_request(server, "GET", "/api/info", headers=ok)[2])["title"] \
            == "secret run"
        status, _, body = _request(server, "POST", "/api/control", {"action": "stop"})
        assert status == 401 and eng.stop_reason is None
        status, _, _ = _request(server, "POST", "/api/control", {"action": "stop"}, ok)
        assert status == 200
        eng.join()
        assert eng.stop_reason == "stopped by user"
    finally:
        server.close()


def test_the_rate_limiter_is_a_token_bucket_per_client():
    now = [0.0]
    lim = RateLimiter(rate_per_s=10.0, burst=5.0, max_wait_s=1.0, clock=lambda: now[0])
    assert [lim.reserve("a") for _ in range(5)] == [0.0] * 5  # the burst
    assert lim.reserve("a") == pytest.approx(0.1)  # then one every 1/rate
    assert lim.reserve("a") == pytest.approx(0.2)
    assert lim.reserve("b") == 0.0  # another client has its own bucket
    for _ in range(8):
        lim.reserve("a")
    assert lim.reserve("a") is None  # the queue would exceed max_wait_s: nothing taken
    now[0] = 2.0  # 20 tokens' worth later: back to a full burst, no more
    assert [lim.reserve("a") for _ in range(5)] == [0.0] * 5
    assert lim.reserve("a") == pytest.approx(0.1)
    lim.refund("a")
    assert lim.reserve("a") == pytest.approx(0.1)


def test_a_client_over_its_rate_is_slowed_down_not_refused(fake_engine):
    hub = LiveHub("t")
    server = DashboardServer(hub, port=0, mode="thread", rate=(10.0, 5.0, 2.0)).start()
    try:
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
        t0 = time.monotonic()
        statuses = [_request(server, "GET", "/api/state", conn=conn)[0] for _ in range(25)]
        elapsed = time.monotonic() - t0
        conn.close()
        assert statuses == [200] * 25  # every one answered …
        assert elapsed >= (25 - 5) / 10.0 - 0.1  # … at the client's rate after its burst
        assert server.stats()["delayed"] >= 15
    finally:
        server.close()


def test_silent_and_slow_connections_are_closed(fake_engine):
    hub = LiveHub("t")
    server = DashboardServer(hub, port=0, mode="thread", request_timeout_s=0.5).start()
    socks = []
    try:
        silent = socket.create_connection(("127.0.0.1", server.port))
        slow = socket.create_connection(("127.0.0.1", server.port))
        slow.sendall(b"GET /api/state HTTP/1.1\r\nHo")  # … and never the rest
        socks = [silent, slow]
        for s in socks:
            s.settimeout(5.0)
        t0 = time.monotonic()
        assert silent.recv(1024) == b"" and slow.recv(1024) == b""  # closed by the server
        assert time.monotonic() - t0 < 3.0
        assert _request(server, "GET", "/api/info")[0] == 200  # others still served
        assert server.stats()["timed_out"] == 2
    finally:
        for s in socks:
            s.close()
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


def test_stream_starts_with_the_history_then_sends_increments_and_an_end(fake_engine):
    hub = LiveHub("t", publish_hz=20.0)
    server = DashboardServer(hub, port=0, mode="thread").start()
    eng = fake_engine([hub], frame_s=0.01)
    hub.bind(eng)
    eng.start()
    try:
        _wait(lambda: hub.frames > 50)
        msgs = _stream_messages(server, 3)
        assert [k for k, _ in msgs] == ["state"] * 3
        first = msgs[0][1]
        assert len(first["trace"]["t_s"]) >= 30 and len(first["events"]) == 1  # the history
        later = [t for _, m in msgs[1:] for t in m["trace"]["t_s"]]
        assert later and min(later) > max(first["trace"]["t_s"])  # then only what is new
        assert all(m["events"] == [] for _, m in msgs[1:])
        eng.request("stop")
        eng.join()
        _wait(lambda: server.stats()["updates"] > 0 and hub.finished)
        time.sleep(0.1)
        msgs = _stream_messages(server, 5)
        assert len(msgs) == 1 and msgs[0][0] == "end"  # … and the stream closes
        assert msgs[0][1]["stop_reason"] == "stopped by user"
        assert msgs[0][1]["state"] == "finished"
    finally:
        server.close()


def test_a_stalled_or_vanished_stream_client_is_dropped(fake_engine, monkeypatch):
    """A client that opens the stream and never reads and one that vanishes are dropped
    within the write timeout; the run goes on undisturbed."""
    monkeypatch.setattr(server_mod, "SNDBUF", 4096)
    hub = LiveHub("t", publish_hz=20.0)
    server = DashboardServer(hub, port=0, mode="thread", write_timeout_s=0.5).start()
    eng = fake_engine([hub], frame_s=0.002)
    hub.bind(eng)
    eng.start()
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    try:
        _wait(lambda: hub.frames > 1500)  # a history of ~200 kB: more than the buffers hold
        stalled.connect(("127.0.0.1", server.port))
        stalled.sendall(f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n"
                        .encode())  # … and never read
        with socket.create_connection(("127.0.0.1", server.port)) as gone:
            gone.sendall(f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n"
                         .encode())
            gone.recv(64)  # the stream has started: now vanish
        _wait(lambda: server.stats()["streams_dropped"] >= 2, timeout_s=10)
        assert server.stats()["streams_dropped"] == 2
        _wait(lambda: server.stats()["streams_open"] == 0, timeout_s=5)
        assert _request(server, "GET", "/api/state")[0] == 200
        eng.request("stop")
        eng.join()
    finally:
        stalled.close()
        server.close()


def test_a_server_process_that_cannot_start_is_an_error_at_once(monkeypatch):
    monkeypatch.setattr(server_mod.sys, "executable", "/bin/false")  # exits at once
    hub = LiveHub("t")
    with pytest.raises(OSError, match="did not start"):
        DashboardServer(hub, port=0).start()
    assert hub._publish is None  # nothing will be published into a dead pipe


@pytest.mark.parametrize("host, loopback", [
    ("127.0.0.1", True), ("127.3.2.1", True), ("::1", True), ("localhost", True),
    ("0.0.0.0", False), ("::", False), ("192.168.1.20", False), ("dashboard.lab", False),
])
def test_only_loopback_addresses_go_without_the_token(host, loopback):
    assert server_mod.is_loopback(host) is loopback  # token_required = not loopback
