"""The output guardian, with real processes: kills, crashes, a clean close, a dead guardian.

A writer process opens the twin output card and a guardian and writes nonzero voltages; the
test kills it the ways nothing inside it can catch and reads the card's log
(``twin_outputs.jsonl``): the last line must be the guardian's 0 V, written within 100 ms of
the kill on the card's clock (the clock every process shares).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ekstretch.hardware.guardian import ZEROERS, Guardian, resolve
from ekstretch.hardware.twin_card import TwinCard, child_env

DEADLINE_S = 0.100

WRITER = r"""
import ctypes, json, os, resource, sys, time
resource.setrlimit(resource.RLIMIT_CORE, (0, 0))  # no core dump delaying the death
from ekstretch.hardware.twin_card import TwinCard
from ekstretch.hardware.guardian import Guardian
run, mode = sys.argv[1], sys.argv[2]
t0 = time.perf_counter()
card = TwinCard.start(os.path.join(run, "twin_outputs.jsonl"), t0, 200.0)
events = []
g = Guardian([card.guardian_spec()], os.path.join(run, "guardian.jsonl"), t0,
             on_event=lambda name, data: print("event", name, json.dumps(data), flush=True))
g.start()
print(json.dumps({"t0": t0, "card": card.pid, "guardian": g.pid}), flush=True)
n = 0
while True:
    card.write(20.0 + n % 50, 10.0)
    n += 1
    if n == 20:
        print("writing", flush=True)
    if mode == "crash" and n == 60:
        ctypes.string_at(0)  # segfault
    if mode == "close" and n == 60:
        card.write(0.0, 0.0)
        card.close()
        g.stop()
        print("closed", flush=True)
        sys.exit(0)
    time.sleep(0.005)
"""


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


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


class Writer:
    """The writer process of WRITER in a run folder."""

    def __init__(self, run: Path, mode: str = "loop") -> None:
        run.mkdir(parents=True, exist_ok=True)
        self.run = run
        self.proc = subprocess.Popen([sys.executable, "-c", WRITER, str(run), mode],
                                     stdout=subprocess.PIPE, text=True, env=child_env())
        self._info: dict | None = None

    def _ready(self) -> dict:
        if self._info is None:
            self._info = json.loads(self.proc.stdout.readline())
        return self._info

    @property
    def t0(self) -> float:
        return self._ready()["t0"]

    @property
    def card_pid(self) -> int:
        return self._ready()["card"]

    @property
    def guardian_pid(self) -> int:
        return self._ready().get("guardian_now", self._ready()["guardian"])

    @guardian_pid.setter
    def guardian_pid(self, pid: int) -> None:
        self._ready()["guardian_now"] = pid

    def line(self) -> str:
        self._ready()
        return self.proc.stdout.readline().strip()

    def wait_for(self, text: str) -> list[str]:
        seen = []
        while (ln := self.line()) != text:
            assert ln, f"writer ended before {text!r}: {seen}"
            seen.append(ln)
        return seen

    def now(self) -> float:
        """The card's clock."""
        return time.perf_counter() - self.t0

    def kill(self, sig: int) -> float:
        """Send sig; the card-clock time just before (the latency is counted from it)."""
        t = self.now()
        self.proc.send_signal(sig)
        self.t_sent = self.now()
        return t

    def finish(self) -> tuple[list[dict], list[dict]]:
        """Wait for the writer, the guardian and the card to end; the two logs."""
        self.proc.wait(timeout=10)
        self.proc.stdout.close()
        assert gone(self.guardian_pid) and gone(self.card_pid)
        return (read_jsonl(self.run / "twin_outputs.jsonl"),
                read_jsonl(self.run / "guardian.jsonl"))


def check_zeroed_by_guardian(rows: list[dict], glog: list[dict], t_kill: float,
                             t_sent: float | None = None) -> float:
    """The guardian's 0 V is the last line, after the writer's last nonzero write (made
    before the signal was sent, at t_sent); returns its latency after t_kill."""
    last = rows[-1]
    assert (last["writer"], last["V1_V"], last["V2_V"]) == ("guardian", 0.0, 0.0)
    before = rows[-2]
    assert before["writer"] == "ekstretch" and before["V1_V"] > 0
    assert before["t_s"] < (t_kill if t_sent is None else t_sent)
    assert [r["writer"] for r in rows].count("guardian") == 1
    died = glog[-1]
    assert died["event"] == "parent_died" and died["ok"] and died["outputs"][0]["ok"]
    assert died["how"] in ("exiting", "pidfd", "pipe_eof")
    assert glog[0]["event"] == "armed"
    return last["t_s"] - t_kill


def test_sigkill_zeroed_within_100ms_over_ten_kills(tmp_path: Path) -> None:
    """Ten writers at once (the others keep writing while one is killed)."""
    rng = np.random.default_rng(19)
    writers = [Writer(tmp_path / f"run{i}") for i in range(10)]
    latencies = []
    try:
        for w in writers:
            w.wait_for("writing")
        for w in writers:
            time.sleep(rng.uniform(0.0, 0.05))
            t_kill = w.kill(signal.SIGKILL)
            rows, glog = w.finish()
            assert w.proc.returncode == -signal.SIGKILL
            latencies.append(check_zeroed_by_guardian(rows, glog, t_kill, w.t_sent))
    finally:
        for w in writers:
            if w.proc.poll() is None:
                w.proc.kill()
                w.finish()
    lat_ms = np.array(latencies) * 1e3
    print(f"\nSIGKILL → guardian 0 V, ms: min {lat_ms.min():.2f} median "
          f"{np.median(lat_ms):.2f} max {lat_ms.max():.2f} ({np.round(lat_ms, 2).tolist()})")
    assert np.all(lat_ms > 0) and np.all(lat_ms < DEADLINE_S * 1e3)


def test_segfault_from_outside_and_inside(tmp_path: Path) -> None:
    w = Writer(tmp_path / "sigsegv")
    w.wait_for("writing")
    t_kill = w.kill(signal.SIGSEGV)
    rows, glog = w.finish()
    assert w.proc.returncode == -signal.SIGSEGV
    assert 0 < check_zeroed_by_guardian(rows, glog, t_kill, w.t_sent) < DEADLINE_S

    w = Writer(tmp_path / "ctypes", mode="crash")
    w.wait_for("writing")
    rows, glog = w.finish()
    assert w.proc.returncode == -signal.SIGSEGV  # a real segfault
    t_last = rows[-2]["t_s"] + 1e-9  # the crash comes right after the writer's last write
    assert 0 < check_zeroed_by_guardian(rows, glog, t_last) < DEADLINE_S


def test_normal_close_no_guardian_write(tmp_path: Path) -> None:
    w = Writer(tmp_path / "run", mode="close")
    w.wait_for("closed")
    rows, glog = w.finish()
    assert w.proc.returncode == 0
    assert (rows[-1]["writer"], rows[-1]["V1_V"], rows[-1]["V2_V"]) == ("ekstretch", 0.0, 0.0)
    assert all(r["writer"] != "guardian" for r in rows)
    assert [g["event"] for g in glog] == ["armed", "stopped"]


def test_dead_guardian_noticed_replaced_and_the_new_one_guards(tmp_path: Path) -> None:
    w = Writer(tmp_path / "run")
    w.wait_for("writing")
    first = w.guardian_pid
    t_gkill = w.now()
    os.kill(first, signal.SIGKILL)
    died = w.line().split(" ", 2)
    assert died[:2] == ["event", "guardian_died"] and json.loads(died[2])["pid"] == first
    restarted = w.line().split(" ", 2)
    assert restarted[:2] == ["event", "guardian_restarted"]
    w.guardian_pid = json.loads(restarted[2])["pid"]
    assert w.guardian_pid != first and not gone(w.guardian_pid, 0.05)
    time.sleep(0.1)
    t_kill = w.kill(signal.SIGKILL)
    rows, glog = w.finish()
    # the writer kept writing after its guardian died
    assert any(r["writer"] == "ekstretch" and r["t_s"] > t_gkill + 0.05 for r in rows)
    assert 0 < check_zeroed_by_guardian(rows, glog, t_kill, w.t_sent) < DEADLINE_S
    assert [g["event"] for g in glog] == ["armed", "armed", "parent_died"]


def test_close_that_could_not_zero_asks_the_guardian(tmp_path: Path) -> None:
    t0 = time.perf_counter()
    card = TwinCard.start(tmp_path / "twin_outputs.jsonl", t0, 100.0)
    g = Guardian([card.guardian_spec()], tmp_path / "guardian.jsonl", t0).start()
    card.write(50.0, 50.0)
    card_proc = card._proc
    card.detach()  # as if the last 0 V had failed
    g.stop(zero=True)
    card_proc.wait(timeout=5)
    assert not g.alive and g.events == []
    rows = read_jsonl(tmp_path / "twin_outputs.jsonl")
    assert (rows[-1]["writer"], rows[-1]["V1_V"], rows[-1]["V2_V"]) == ("guardian", 0.0, 0.0)
    glog = read_jsonl(tmp_path / "guardian.jsonl")
    assert glog[-1]["event"] == "zeroed_on_request" and glog[-1]["ok"]


def test_specs_checked_before_anything_starts() -> None:
    with pytest.raises(ValueError, match="no guardian zeroer for output kind"):
        Guardian([{"kind": "laser"}])
    with pytest.raises(ValueError, match="at least one"):
        Guardian([])
    assert callable(resolve(ZEROERS["twin_card"])) and callable(resolve(ZEROERS["nidaqmx"]))
