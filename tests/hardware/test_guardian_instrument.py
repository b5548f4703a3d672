"""The guardian on the instrument: started by make_instrument on the hardware path, stopped
by close(); and a real `ekstretch trap --backend micromanager --hardware twin` SIGKILLed in
the middle of its hold."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("pymmcore_plus")

from ekstretch.config import load_settings  # noqa: E402
from ekstretch.hardware.twin_card import child_env  # noqa: E402
from ekstretch.protocols.backend import GUARDIAN_LOG, OUTPUTS_LOG, make_instrument  # noqa: E402

from .test_guardian import gone, read_jsonl  # noqa: E402


def test_instrument_starts_the_guardian_and_close_stops_it_after_zero(tmp_path: Path) -> None:
    s = load_settings("bead190", overrides={"seed": 4})
    sim = make_instrument(s, "sim", run_dir=tmp_path / "sim")
    assert sim.guardian is None  # virtual time, no electrodes
    sim.close()
    ins = make_instrument(s, "micromanager", hardware="twin", run_dir=tmp_path / "run")
    g = ins.guardian
    pid = g.pid
    assert g.alive and not gone(pid, 0.05)
    ins.output.write(30.0, 12.0)
    ins.close()
    ins.close()  # idempotent
    assert not g.alive and gone(pid, 1.0) and g.events == []
    rows = read_jsonl(tmp_path / "run" / OUTPUTS_LOG)
    assert [(r["V1_V"], r["V2_V"], r["writer"]) for r in rows[-2:]] == [
        (30.0, 12.0, "ekstretch"), (0.0, 0.0, "ekstretch")]
    assert [e["event"] for e in read_jsonl(tmp_path / "run" / GUARDIAN_LOG)] == [
        "armed", "stopped"]


def held_trap(tmp_path: Path, attempt: int) -> tuple[subprocess.Popen, Path, float] | None:
    """A trap on the real-time twin, once it has held its bead for ~1 s: (process, run
    folder, t0 of the card's clock); None if the trap ended by itself first (on a machine
    too loaded for the real-time loop: the engine stops with ``processing_overrun``)."""
    from ekstretch.protocols.calibrate import write_truth_calibration

    cal = write_truth_calibration(tmp_path / "cal.json", "bead190", seed=3)
    cfg = tmp_path / "sample.toml"
    cfg.write_text("[sample]\nconcentration_pM = 0.1\n")  # a bead near the centre soon
    run = tmp_path / f"run{attempt}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ekstretch.cli", "trap", "--backend", "micromanager",
         "--hardware", "twin", "--config", str(cfg), "--seed", str(3 + attempt),
         "--frame-ms", "50", "--exposure-ms", "5", "--duration", "60",
         "--calibration", str(cal), "--out", str(run), "--json"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env())
    log = run / OUTPUTS_LOG
    deadline = time.perf_counter() + 60
    while proc.poll() is None:
        assert time.perf_counter() < deadline, "no hold within 60 s"
        rows = read_jsonl(log) if log.exists() else []
        # held: the feedback writes V1 ≠ V2 (the search writes V1 = V2 = Vs)
        feedback = [r for r in rows if r["writer"] == "ekstretch" and r["V1_V"] != r["V2_V"]]
        if len(feedback) >= 20:
            return proc, run, rows[0]["t0_monotonic_s"]
        time.sleep(0.05)
    return None


def test_trap_sigkilled_mid_hold_zeroed_by_the_guardian_within_100ms(tmp_path: Path) -> None:
    """Done-when of issue 19: SIGKILL during a hold → the guardian's 0 V line follows within
    100 ms in twin_outputs.jsonl."""
    for attempt in range(3):
        if (got := held_trap(tmp_path, attempt)) is not None:
            break
    else:
        pytest.fail("three traps in a row ended before holding (machine overloaded?)")
    proc, run, t0 = got
    log = run / OUTPUTS_LOG
    try:
        t_kill = time.perf_counter() - t0
        proc.send_signal(signal.SIGKILL)
        t_sent = time.perf_counter() - t0
        proc.wait()
        deadline = time.perf_counter() + 5
        while not (run / GUARDIAN_LOG).exists() or \
                "parent_died" not in (run / GUARDIAN_LOG).read_text():
            assert time.perf_counter() < deadline, "the guardian did not report"
            time.sleep(0.01)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    deadline = time.perf_counter() + 5
    while (rows := read_jsonl(log))[-1]["writer"] != "guardian":
        assert time.perf_counter() < deadline, rows[-3:]
        time.sleep(0.01)
    last, before = rows[-1], rows[-2]
    assert (last["V1_V"], last["V2_V"]) == (0.0, 0.0)
    assert before["writer"] == "ekstretch" and before["t_s"] < t_sent
    assert max(before["V1_V"], before["V2_V"]) > 0  # the hold's voltages were on
    latency = last["t_s"] - t_kill
    print(f"\ntrap SIGKILLed mid-hold: guardian 0 V {latency * 1e3:.2f} ms after the kill")
    assert 0 < latency < 0.100
    died = read_jsonl(run / GUARDIAN_LOG)[-1]
    assert died["event"] == "parent_died" and died["ok"] and died["parent_pid"] == proc.pid
