"""The live hub as a run-engine sink: documents in, updates out, controls through
``engine.request`` — against a fake engine (the plumbing, exactly) and the real engine on the
twin (controls take effect in the loop, pause, stop, the protocol's refusals)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from ekstretch.dashboard.hub import ControlError, LiveHub, check_control, limits_from_start
from ekstretch.dashboard.live import LiveStore


class _Collect:
    """A publisher that keeps the updates (as the server's store would get them)."""

    def __init__(self):
        self.updates, self.times = [], []

    def __call__(self, update):
        self.updates.append(update)
        self.times.append(time.monotonic())


def test_documents_become_updates_at_a_bounded_rate(fake_engine):
    hub = LiveHub("fake", publish_hz=10.0, image_hz=4.0)
    pub = _Collect()
    hub.set_publisher(pub)
    eng = fake_engine([hub], frame_s=0.005, n_frames=300)  # 1.5 s at 200 frames/s
    hub.bind(eng)
    eng.start().join()
    assert hub.finished and hub.stop_reason == "completed"
    rows = [u["rows"] for u in pub.updates if u["rows"] is not None]
    t = np.concatenate([r["t_s"] for r in rows])
    assert t.size == 300 and np.all(np.diff(t) > 0)  # every frame once, in order
    v1 = np.concatenate([r["V1_V"] for r in rows])
    x = np.concatenate([r["x_um"] for r in rows])
    assert np.allclose(v1, 20.0 + 1.0 * x)  # the frame documents' values, unchanged
    # at most publish_hz frame-driven updates per second (+ one per non-frame document)
    frame_driven = len(pub.updates) - len(eng.docs_out)
    assert frame_driven <= 1.5 * 10 + 2
    images = [u["image"] for u in pub.updates if u["image"] is not None]
    assert 2 <= len(images) <= 1.5 * 4 + 2
    snap = images[-1]
    assert snap.image.shape == (64, 64) and snap.roi == (100, 50, 64, 64)
    cx, cy = snap.centroid_px  # the tracker's sensor px, moved into the ROI
    assert cy == pytest.approx(30.0) and 30 < cx < 34
    assert snap.stagnation_px == (32.0, 30.0)  # calibration (132.5, 80.5) → index − ROI
    last = pub.updates[-1]["scalars"]
    assert last["state"] == "finished" and last["frames"] == 300
    assert last["dropped_frames"] == eng.dropped_frames  # the stop document's count
    assert [e["state"] for u in pub.updates for e in u["events"]] == ["hold"]


def test_controls_go_through_the_engine_and_come_back(fake_engine):
    hub = LiveHub("fake")
    eng = fake_engine([hub], frame_s=0.01)
    with pytest.raises(ControlError, match="no run in progress") as err:
        hub.control("pause")
    assert err.value.status == 409
    hub.bind(eng)
    eng.start()
    reply = hub.control("gain", 2.5)
    assert reply == {"ok": True, "action": "gain", "value": 2.5, "applied": True,
                     "message": ""}
    assert eng.gain == 2.5
    with pytest.raises(ControlError, match=r"outside \[0, 200\] V"):
        hub.control("voltage", 500)  # refused by the (fake) protocol, its message
    assert eng.vs == 20.0
    assert hub.control("pause")["applied"] and eng.paused
    time.sleep(0.1)
    hub.control("resume")
    assert hub.control("stop")["applied"]
    eng.join()
    assert eng.stop_reason == "stopped by user"
    deadline = time.monotonic() + 5
    while not hub.finished and time.monotonic() < deadline:
        time.sleep(0.01)
    assert [a["action"] for a in hub.actions] == ["gain", "pause", "resume"]
    assert hub.gain_V_per_um == 2.5 and hub.voltage_V == 20.0
    assert 0.05 < hub.paused_s < 1.0 and not hub.paused
    with pytest.raises(ControlError, match="no run in progress"):
        hub.control("pause")  # the run has ended


@pytest.mark.parametrize("action, value, message", [
    ("gain", math.nan, "finite"),
    ("gain", "abc", "must be a number"),
    ("gain", True, "must be a number"),
    ("gain", None, "must be a number"),
    ("voltage", "inf", "finite"),
    ("voltage", [1], "must be a number"),
    ("reboot", None, "unknown action"),
    (3, None, "unknown action"),
])
def test_malformed_controls_never_reach_the_engine(action, value, message):
    with pytest.raises(ControlError, match=message):
        check_control(action, value)


def test_limits_and_settings_from_the_start_document():
    start = {"run_kind": "stretch", "settings": {
        "device": {"electronics": {"v_max_V": 150.0}, "optics": {"pixel_um": 2.0}},
        "control": {"controller": "proportional", "gain_V_per_um": 1.0,
                    "stretch_voltage_V": 20.0}},
        "calibration": {"pixel_um": 2.0}, "plan": {"stretch_V": 60.0, "gain_V_per_um": 2.2}}
    lim = limits_from_start(start)
    assert (lim.v_max_V, lim.gain_max_V_per_um, lim.voltage_name) == (150.0, 75.0, "stretch_V")
    hub = LiveHub("x")
    hub({"doc": "start", **start})
    assert (hub.gain_V_per_um, hub.voltage_V) == (2.2, 60.0)
    start["plan"] = {"controller": "predictive"}
    start["run_kind"] = "trap"
    assert not limits_from_start(start).has_gain
    assert limits_from_start({"settings": {}}) is None


def test_the_store_serves_what_the_hub_published(fake_engine):
    """Updates → LiveStore: /api/state's JSON has every frame's trace once, the events and
    the scalars; a stream's increments add up to the same."""
    import asyncio
    import json

    async def scenario():
        store = LiveStore("fake", capacity=100_000)
        hub = LiveHub("fake", publish_hz=20.0)
        loop = asyncio.get_running_loop()  # as the server does: applied on its event loop
        hub.set_publisher(lambda u: loop.call_soon_threadsafe(store.apply, u))
        eng = fake_engine([hub], frame_s=0.002, n_frames=400)
        hub.bind(eng)
        cursor, pieces = (0, 0, 0), []
        eng.start()
        while eng.loop_thread.is_alive() or not store.finished:
            await asyncio.sleep(0.01)
            body, cursor = store.message(*cursor)
            pieces.append(json.loads(body))
        return store, pieces, eng

    # in a thread of its own: the session's Playwright keeps an event loop in this one
    out = {}
    t = threading.Thread(target=lambda: out.update(r=asyncio.run(scenario())))
    t.start()
    t.join(30)
    store, pieces, eng = out["r"]
    full = json.loads(store.state_bytes)
    assert full["frames"] == 400 and full["finished"]
    assert len(full["trace"]["t_s"]) == 400
    streamed = [t for p in pieces for t in p["trace"]["t_s"]]
    assert streamed == full["trace"]["t_s"]  # increments: each row exactly once
    assert [e["state"] for p in pieces for e in p["events"]] == ["hold"]
    assert full["trace"]["extension_um"][0] is None  # NaN → null: strict JSON


# ------------------------------------------------------------------ on the real engine
def _feedback_gain(rec, mask):
    """(V1 − V2)/(2x) over frames with unclamped outputs: the gain that was applied."""
    x = rec["x_um"][mask].astype(float)
    dv = (rec["V1_V"][mask] - rec["V2_V"][mask]) / 2
    ok = np.isfinite(x) & (np.abs(x) > 0.05) & (rec["V1_V"][mask] > 0) & (rec["V2_V"][mask] > 0)
    return dv[ok] / x[ok]


class _Steer:
    """A sink that steers the run through the hub as a user would, from its own thread:
    gain 3 once held, pause 0.5 s later, resume after 2 s paused (experiment time)."""

    name, critical = "steer", True

    def __init__(self, hub):
        self.hub, self.marks, self.replies, self.errors = hub, {}, [], []

    def __call__(self, doc):
        if doc["doc"] != "frame":
            return
        t, st, m = doc["t_s"], doc["state"], self.marks
        try:
            if st == "hold" and "gain" not in m:
                m["gain"] = t
                self.replies.append(self.hub.control("gain", 3.0, wait_s=0))
            elif "gain" in m and "pause" not in m and t > m["gain"] + 0.5:
                m["pause"] = t
                self.replies.append(self.hub.control("pause", wait_s=0))
            elif "pause" in m and "resume" not in m and t > m["pause"] + 2.0:
                m["resume"] = t
                self.replies.append(self.hub.control("resume", wait_s=0))
            elif "resume" in m and "bad" not in m:
                m["bad"] = t
                self.hub.control("gain", 1000.0, wait_s=5.0)
        except ControlError as exc:
            self.errors.append(str(exc))

    def close(self):
        pass


def test_gain_pause_and_refusals_reach_the_loop(trap_rig):
    rig = trap_rig(hold_s=3.0, gain=1.1)
    hub = LiveHub("test")
    steer = _Steer(hub)
    res = rig.run(hub, steer)
    assert res.stop_reason == "completed"
    assert steer.errors == ["gain 1000 V/µm is outside [0, 100] V/µm"]  # the protocol's
    ctl = {d["action"]: d for d in rig.controls() if d["accepted"]}
    assert set(ctl) == {"gain", "pause", "resume"}
    rec = rig.records()
    t, state = rec["t_s"], rec["state"].astype(str)
    hold = state == "hold"
    assert np.allclose(_feedback_gain(rec, hold & (t < ctl["gain"]["t_s"])), 1.1)
    assert np.allclose(_feedback_gain(rec, hold & (t > ctl["gain"]["t_s"])), 3.0)
    paused = state == "paused"
    frame_s = rig.settings.timing.frame_s
    t_p = ctl["resume"]["t_s"] - ctl["pause"]["t_s"]
    assert paused.sum() == pytest.approx(t_p / frame_s, abs=2)
    assert np.allclose(_feedback_gain(rec, paused), 3.0)  # still held, with the new gain
    assert np.nanmax(np.abs(rec["x_um"][paused].astype(float))) < 3.0
    held_s = hold.sum() * frame_s  # the hold timer did not count the pause
    assert 3.0 - 2 * frame_s <= held_s <= 3.0 + 5 * frame_s
    assert hub.finished and hub.paused_s == pytest.approx(t_p, abs=frame_s)
    assert [a["action"] for a in hub.actions] == ["gain", "pause", "resume"]
    assert hub.gain_V_per_um == 3.0 and hub.limits.voltage_name == "Vs"


def test_stop_through_the_hub_ends_the_run_at_zero_volts(trap_rig):
    rig = trap_rig(hold_s=30.0)
    hub = LiveHub("test")

    class StopWhenHeld:
        name, critical = "stopper", True
        sent = False

        def __call__(self, doc):
            if doc["doc"] == "frame" and doc["state"] == "hold" and not self.sent:
                self.sent = True
                hub.control("stop", wait_s=0)

        def close(self):
            pass

    res = rig.run(hub, StopWhenHeld())
    assert res.stop_reason == "stopped by user"
    rec = rig.records()
    assert (rec["state"].astype(str) == "hold").sum() * rig.settings.timing.frame_s < 2.0
    assert rig.instrument.output.v == (0.0, 0.0)
    assert hub.finished and hub.stop_reason == "stopped by user"
