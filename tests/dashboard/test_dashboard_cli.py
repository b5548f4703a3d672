"""--dashboard on the experiment commands: the server runs beside the run, a client steers it,
and what it did ends up in the run's files."""

from __future__ import annotations

import datetime
import json
import re
import threading
import time
import urllib.error
import urllib.request

from click.testing import CliRunner

from ekstretch import __version__
from ekstretch.commands.stretch import stretch
from ekstretch.commands.trap import trap
from ekstretch.config import load_settings
from ekstretch.physics.microscope import SimulatedMicroscope
from ekstretch.tracking.calibration import Calibration


def _truth_calibration_file(path, preset):
    s = load_settings(preset, overrides={"seed": 1})
    mic = SimulatedMicroscope(s, inflow=False)
    mu = abs(s.object.mobility_um2_per_V_s)
    c = mic.field_coefficients
    Calibration(
        stagnation_px=mic.stagnation_px, stagnation_sigma_px=(0.0, 0.0), pixel_um=mic.pixel_um,
        strain_rate_per_s_per_V=c.strain_rate_per_V * mu,
        drift_um_per_s_per_V=c.drift_per_V * mu, voltage_V=0.0, method="truth", n_tracks=0,
        timestamp=datetime.datetime.now(datetime.UTC).isoformat(), software_version=__version__,
    ).to_json(path)
    return str(path)


class _Client(threading.Thread):
    """Finds the dashboard URL in the command's stderr stream, then sends controls."""

    def __init__(self, stream, actions):
        super().__init__(daemon=True)
        self.stream, self.actions, self.replies, self.url = stream, actions, [], None

    def run(self):
        deadline = time.monotonic() + 60
        while self.url is None and time.monotonic() < deadline:
            m = re.search(r"dashboard: (http://127\.0\.0\.1:\d+/)", self.stream.getvalue())
            self.url = m.group(1) if m else None
            time.sleep(0.05)
        for wait_state, body in self.actions:
            while time.monotonic() < deadline:
                with urllib.request.urlopen(self.url + "api/state", timeout=10) as r:
                    if json.load(r)["protocol_state"] == wait_state:
                        break
                time.sleep(0.05)
            req = urllib.request.Request(self.url + "api/control", json.dumps(body).encode(),
                                         {"Content-Type": "application/json"})
            try:
                with urllib.request.urlopen(req, timeout=10) as r:
                    self.replies.append(json.load(r))
            except urllib.error.HTTPError as exc:  # the test fails on the missing reply
                self.replies.append({"ok": False, "status": exc.code, "body": exc.read()})


class _Tee:
    """A text sink whose content can be read while the command runs."""

    def __init__(self):
        self.parts, self.lock = [], threading.Lock()

    def write(self, s):
        with self.lock:
            self.parts.append(s)
        return len(s)

    def flush(self):
        pass

    def getvalue(self):
        with self.lock:
            return "".join(self.parts)


def _invoke(cmd, args, actions, monkeypatch):
    import click

    sink = _Tee()
    real_echo = click.echo

    def echo(message=None, file=None, nl=True, err=False, color=None):
        if err and message is not None and "dashboard:" in str(message):
            sink.write(str(message) + "\n")
        return real_echo(message, file=file, nl=nl, err=err, color=color)

    monkeypatch.setattr("ekstretch.dashboard.session.click.echo", echo)
    client = _Client(sink, actions)
    client.start()
    res = CliRunner().invoke(cmd, args)
    client.join(10)
    return res, client


def _controls(out):
    lines = (out / "events.jsonl").read_text().splitlines()
    docs = [json.loads(line) for line in lines]
    return docs, [(d["action"], d["value"], d["accepted"]) for d in docs
                  if d["doc"] == "control"]


def test_trap_dashboard_gain_and_stop_reach_the_run_files(tmp_path, monkeypatch):
    cal = _truth_calibration_file(tmp_path / "cal.json", "bead190")
    out = tmp_path / "trap"
    res, client = _invoke(trap, [
        "--object", "bead190", "--seed", "1", "--calibration", cal, "--gain", "1.1",
        "--duration", "60", "--dashboard", "--port", "0", "--realtime", "--out", str(out),
    ], [("hold", {"action": "gain", "value": 2.0}), ("hold", {"action": "stop"})], monkeypatch)
    assert res.exit_code == 0, res.output
    assert [r["ok"] for r in client.replies] == [True, True], client.replies
    sm = json.loads((out / "summary.json").read_text())
    assert sm["stop_reason"] == "stopped by user"
    docs, controls = _controls(out)
    assert controls == [("gain", 2.0, True), ("stop", None, True)]
    assert docs[-1]["doc"] == "stop" and docs[-1]["stop_reason"] == "stopped by user"


def test_stretch_dashboard_voltage_change_is_logged(tmp_path, monkeypatch):
    cal = _truth_calibration_file(tmp_path / "cal.json", "t4")
    out = tmp_path / "run"
    res, client = _invoke(stretch, [
        "--seed", "1", "--calibration", cal, "--duration", "30s", "--dashboard", "--port", "0",
        "--realtime", "--out", str(out),
    ], [("search", {"action": "voltage", "value": 60.0}), ("search", {"action": "stop"})],
        monkeypatch)
    assert res.exit_code == 0, res.output
    assert [r["ok"] for r in client.replies] == [True, True], client.replies
    docs, controls = _controls(out)
    assert controls == [("voltage", 60.0, True), ("stop", None, True)]
    assert docs[-1]["doc"] == "stop" and docs[-1]["stop_reason"] == "stopped by user"
