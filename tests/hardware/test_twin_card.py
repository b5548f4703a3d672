"""The twin's output card: a process of its own that logs every write and keeps its value."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ekstretch.hardware.twin_card import WRITERS, CardBusy, CardError, TwinCard, child_env


def read_log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def gone(pid: int, timeout_s: float = 5.0) -> bool:
    """Whether process pid (not a child of ours) has ended within timeout_s; a zombie
    waiting for its new parent to reap it has ended."""
    deadline = time.perf_counter() + timeout_s
    while time.perf_counter() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X"):
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.005)
    return False


def test_every_write_logged_in_order_with_its_time_and_writer(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    log = tmp_path / "twin_outputs.jsonl"
    t0 = time.perf_counter()
    card = TwinCard.start(log, t0, 200.0)
    folder = Path(card.address["dir"])
    assert folder.is_dir()
    sent = []
    for v1, v2 in rng.uniform(0, 200, size=(500, 2)):
        t = card.write(float(v1), float(v2))
        sent.append((t, float(v1), float(v2)))
    assert card.current()[1:] == (sent[-1][1], sent[-1][2], "ekstretch")
    t_end = time.perf_counter() - t0
    card.write(0.0, 0.0)
    card.close()
    assert card._proc.returncode == 0 and not folder.exists()  # files removed at exit
    rows = read_log(log)
    # power-on line: 0 V by the card, with the clock epoch
    assert rows[0]["writer"] == "card" and rows[0]["V1_V"] == rows[0]["V2_V"] == 0.0
    assert rows[0]["t0_monotonic_s"] == t0 and rows[0]["v_max_V"] == 200.0
    body = rows[1:-1]
    assert [(r["V1_V"], r["V2_V"]) for r in body] == [(a, b) for _, a, b in sent]
    assert [r["t_s"] for r in body] == pytest.approx([t for t, _, _ in sent], abs=1e-6)
    assert all(r["writer"] == "ekstretch" for r in body)
    ts = [r["t_s"] for r in rows]
    assert ts == sorted(ts) and 0 <= ts[1] and ts[-2] <= t_end
    assert rows[-1] == {"t_s": rows[-1]["t_s"], "V1_V": 0.0, "V2_V": 0.0,
                        "writer": "ekstretch"}
    with pytest.raises(CardError, match="closed"):
        card.write(1.0, 1.0)


def test_ring_lapping_is_counted_not_hidden(tmp_path: Path) -> None:
    card = TwinCard.start(tmp_path / "log.jsonl", time.perf_counter(), 10.0, slots=64)
    try:
        index = card.count
        for i in range(200):
            card.write(i % 10, 1.0)
        n, recs, lost = card.records_since(index)
        assert n == index + 200 and len(recs) == 63 and lost == 200 - 63
        assert [r[1] for r in recs] == [float(i % 10) for i in range(137, 200)]
    finally:
        card.close()
    # a tight loop outruns the card process on a 64-record ring: the log says how many
    # records it lost, and where
    rows = read_log(tmp_path / "log.jsonl")
    lost = sum(r.get("records_lost_before", 0) for r in rows)
    assert len(rows) + lost == 201
    assert rows[-1]["V1_V"] == 199 % 10  # the last value is always logged


def test_one_writer_at_a_time_and_the_lock_dies_with_it(tmp_path: Path) -> None:
    """Like a DAQ task holding its channels: a second writer is refused, naming the holder;
    when the holder's process dies the kernel frees the lock."""
    code = (
        "import sys, time\n"
        "from ekstretch.hardware.twin_card import TwinCard\n"
        "c = TwinCard.start(sys.argv[1], time.perf_counter(), 100.0)\n"
        "c.write(42.0, 17.0)\n"
        "print(repr(c.address), c.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    log = tmp_path / "twin_outputs.jsonl"
    proc = subprocess.Popen([sys.executable, "-c", code, str(log)], stdout=subprocess.PIPE,
                            text=True, env=child_env())
    try:
        addr_s, card_pid = proc.stdout.readline().rsplit(" ", 1)
        addr = eval(addr_s)  # a dict of three paths, printed by repr
        with pytest.raises(CardBusy, match=f"in use by another writer \\(pid {proc.pid}\\)"):
            TwinCard.connect(addr, writer="test")
        probe = TwinCard.connect(addr, writer="test", lock=False)  # keeps the card open
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        # the card keeps its last value when its writer dies
        assert probe.current()[1:] == (42.0, 17.0, "ekstretch")
        writer = TwinCard.connect(addr, writer="test")  # the lock is free again
        probe.detach()
        assert not writer.lock_forced
        writer.write(0.0, 0.0)
        writer.close()
        assert gone(int(card_pid))
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.wait()
    rows = read_log(log)
    assert [(r["V1_V"], r["V2_V"], r["writer"]) for r in rows] == [
        (0.0, 0.0, "card"), (42.0, 17.0, "ekstretch"), (0.0, 0.0, "test")]


def test_card_without_connections_goes_away(tmp_path: Path) -> None:
    """A writer that dies without a guardian: the card logs its last value and exits."""
    card = TwinCard.start(tmp_path / "log.jsonl", time.perf_counter(), 100.0)
    card.write(5.0, 6.0)
    proc = card._proc
    card.detach()
    proc.wait(timeout=5)
    assert read_log(tmp_path / "log.jsonl")[-1]["V1_V"] == 5.0
    assert WRITERS.index("ekstretch") == 1


def test_write_is_fast(tmp_path: Path) -> None:
    card = TwinCard.start(None, time.perf_counter(), 100.0)
    try:
        dts = []
        for i in range(3000):
            a = time.perf_counter()
            card.write(float(i % 100), 1.0)
            dts.append(time.perf_counter() - a)
    finally:
        card.close()
    # typically ~10 µs; generous for a loaded 2-core machine
    assert np.median(dts) < 100e-6


def test_the_twin_physics_follows_the_card(tmp_path: Path) -> None:
    """Whatever reaches the card — here a write by another connection, not by the output
    object — is what the twin's electrodes get, at the time it was written."""
    pytest.importorskip("pymmcore_plus")
    from ekstretch.clock import WallClock
    from ekstretch.config import load_settings
    from ekstretch.hardware.twin_device import open_twin

    s = load_settings("bead190", overrides={"seed": 2})
    clock = WallClock()
    _, device, out = open_twin(s, clock, outputs_log=tmp_path / "twin_outputs.jsonl")
    try:
        out.write(30.0, 10.0)
        poke = TwinCard.connect(out.card.address, writer="test", lock=False)
        t_poke = poke.write(55.0, 5.0)
        poke.detach()
        device._apply_writes()
        sched = device.microscope.voltages
        assert sched.at(t_poke - 1e-4) == (30.0, 10.0)
        assert sched.at(t_poke + 1e-3) == (55.0, 5.0)
        assert device.card_records_lost == 0
    finally:
        out.close()
    rows = read_log(tmp_path / "twin_outputs.jsonl")
    assert [(r["V1_V"], r["V2_V"], r["writer"]) for r in rows] == [
        (0.0, 0.0, "card"), (0.0, 0.0, "ekstretch"), (30.0, 10.0, "ekstretch"),
        (55.0, 5.0, "test"), (0.0, 0.0, "ekstretch")]
    assert rows[3]["t_s"] == pytest.approx(t_poke, abs=1e-6)
