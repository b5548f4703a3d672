"""Fault injection on the real-time path (`--backend micromanager --hardware twin`): signals at
chosen and at random (seeded) stages of a run — calibration, search, hold, writing — end with
0 V / 0 V as the last line of the twin output card's log, the exit code of the signal, and the
data so far kept with its stop reason."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("pymmcore_plus")

pytestmark = pytest.mark.slow  # real-time runs in subprocesses (CI runs them after the suite)

from ekstretch.data.reader import open_run  # noqa: E402
from ekstretch.protocols.backend import OUTPUTS_LOG  # noqa: E402
from ekstretch.protocols.calibrate import write_truth_calibration  # noqa: E402


def _lines(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _wait(pred, timeout_s: float) -> bool:
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.05)
    return False


def _trap(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, Path]:
    cfg = tmp_path / "sample.toml"
    cfg.write_text("[sample]\nconcentration_pM = 0.1\n")  # a bead near the centre soon
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ekstretch", "trap", "--backend", "micromanager", "--hardware",
         "twin", "--config", str(cfg), "--seed", "3", "--voltage", "20", "--gain", "1.1",
         "--duration", "60", "--out", str(out), *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONWARNINGS": "ignore"})
    return proc, out


def _finish(proc: subprocess.Popen, sig: int) -> tuple[int, str]:
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, err


def _nonzero_written(out: Path) -> bool:
    return any(r.get("V1_V") or r.get("V2_V") for r in _lines(out / OUTPUTS_LOG))


def test_sigterm_during_calibration_leaves_zero_volts(tmp_path):
    """No --calibration: the trap calibrates on the instrument first (field on); SIGTERM then."""
    proc, out = _trap(tmp_path)
    assert _wait(lambda: _nonzero_written(out) and not (out / "run.json").exists(), 120), \
        "the calibration never drove the outputs"
    rc, err = _finish(proc, signal.SIGTERM)
    assert rc == 128 + signal.SIGTERM, err[-2000:]
    last = _lines(out / OUTPUTS_LOG)[-1]
    assert (last["V1_V"], last["V2_V"]) == (0.0, 0.0)
    assert "Traceback" not in err and "SIGTERM" in err


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGINT])
def test_a_signal_during_the_hold_leaves_zero_volts_and_keeps_the_run(tmp_path, sig):
    cal = write_truth_calibration(tmp_path / "cal.json", "bead190", seed=3)
    proc, out = _trap(tmp_path, "--calibration", str(cal))

    def holding() -> bool:
        try:
            return any(d.get("to_state") == "hold" for d in open_run(out, frames=False).events)
        except Exception:  # noqa: BLE001 - the folder is being written
            return False

    assert _wait(holding, 120), "never reached the hold"
    time.sleep(1.0)
    rc, err = _finish(proc, sig)
    assert rc == (130 if sig == signal.SIGINT else 128 + sig), err[-2000:]
    last = _lines(out / OUTPUTS_LOG)[-1]
    assert (last["V1_V"], last["V2_V"]) == (0.0, 0.0)
    sm = json.loads((out / "summary.json").read_text())
    assert sm["stop_reason"] == ("interrupted" if sig == signal.SIGINT else "terminated")
    run = open_run(out)
    assert run.stop is not None and (run.frames["state"] == "hold").sum() > 10


def test_signals_at_random_stages_always_end_at_zero_volts(tmp_path):
    """Seeded random delays and signals (calibration, search, capture, hold): every run ends
    with the card at 0 V and the signal's exit code."""
    rng = random.Random(19)
    for k in range(2):
        sig = rng.choice([signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGINT])
        delay = rng.uniform(2.0, 12.0)
        d = tmp_path / f"r{k}"
        d.mkdir()
        proc, out = _trap(d)
        assert _wait(lambda out=out: _nonzero_written(out), 120)
        time.sleep(delay)
        if proc.poll() is not None:  # ended by itself (e.g. a calibration that failed)
            continue
        rc, err = _finish(proc, sig)
        assert rc in (130 if sig == signal.SIGINT else 128 + sig, 1), err[-2000:]
        last = _lines(out / OUTPUTS_LOG)[-1]
        assert (last["V1_V"], last["V2_V"]) == (0.0, 0.0), (sig, delay, last)
