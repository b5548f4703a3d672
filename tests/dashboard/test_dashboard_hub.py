"""The live hub inside a real twin trap run (virtual time): controls take effect in the loop,
pause semantics, stop, validation, traces."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from ekstretch.dashboard.hub import MAX_GAIN_V_PER_UM, ControlError, LiveHub


def _feedback_gain(rec, mask):
    """(V1 − V2)/(2x) over frames with unclamped outputs: the gain that was applied."""
    x = rec["x_um"][mask]
    dv = (rec["V1"][mask] - rec["V2"][mask]) / 2
    ok = np.isfinite(x) & (np.abs(x) > 0.05) & (rec["V1"][mask] > 0) & (rec["V2"][mask] > 0)
    return dv[ok] / x[ok]


def test_gain_change_takes_effect_in_the_loop(trap_rig):
    rig = trap_rig(hold_s=3.0, gain=1.1)
    hub = LiveHub("test")
    sent = {}

    def progress(state, t_s):
        if state == "hold" and "t" not in sent:
            sent["t"] = t_s
            hub.request("gain", 3.0, wait_s=0)  # from the loop thread: queued, not awaited

    run = rig.run(hub, progress)
    assert run.summary["stop_reason"] == "completed"
    assert run.summary["gain_V_per_um"] == 3.0 and rig.controller.gain_V_per_um == 3.0
    rec = run.records
    hold = rec["phase"] == "hold"
    before = hold & (rec["t_s"] <= sent["t"])
    after = hold & (rec["t_s"] > sent["t"] + 0.05)
    assert np.allclose(_feedback_gain(rec, before), 1.1)
    assert np.allclose(_feedback_gain(rec, after), 3.0)
    assert hub.actions == [{"t_s": pytest.approx(sent["t"], abs=0.1), "action": "gain",
                            "value": 3.0}]


def test_pause_holds_the_object_and_freezes_the_protocol(trap_rig):
    rig = trap_rig(hold_s=3.0, gain=1.1)
    hub = LiveHub("test")
    marks = {}

    def progress(state, t_s):
        if state == "hold" and "pause" not in marks:
            marks["pause"] = t_s
            hub.request("pause", wait_s=0)
        if "pause" in marks and "resume" not in marks and t_s > marks["pause"] + 2.0:
            marks["resume"] = t_s
            hub.request("resume", wait_s=0)

    run = rig.run(hub, progress)
    sm, rec = run.summary, run.records
    assert sm["stop_reason"] == "completed" and not sm["lost"]
    paused = rec["phase"] == "paused"
    frame_s = rig.settings.timing.frame_s
    assert paused.sum() == pytest.approx(2.0 / frame_s, abs=3)
    # feedback kept holding the bead while paused (same gain, object near the centre)
    assert np.allclose(_feedback_gain(rec, paused), 1.1)
    assert np.nanmax(np.abs(rec["x_um"][paused])) < 3.0
    # the hold timer did not count the pause: still hold_s of 'hold' frames
    # (without the shift only ~1 s of the 3 s hold would remain after a 2 s pause)
    held_s = (rec["phase"] == "hold").sum() * frame_s
    assert 3.0 - frame_s <= held_s <= 3.0 + 5 * frame_s
    assert hub.paused_s == pytest.approx(2.0, abs=2 * frame_s)
    assert [a["action"] for a in hub.actions] == ["pause", "resume"]


def test_pause_while_searching_puts_outputs_at_zero_and_does_not_search(trap_rig):
    rig = trap_rig(hold_s=1.0)
    hub = LiveHub("test")
    n = {"frames": 0}

    def progress(state, t_s):
        n["frames"] += 1
        if n["frames"] == 1:
            hub.request("pause", wait_s=0)
        if n["frames"] == 30:
            hub.request("resume", wait_s=0)

    run = rig.run(hub, progress)
    rec = run.records
    paused = rec["phase"] == "paused"
    assert paused.sum() == 29
    assert np.all(rec["V1"][paused] == 0) and np.all(rec["V2"][paused] == 0)
    assert np.all(np.isnan(rec["x_um"][paused]))  # the tracker did not search
    assert run.summary["stop_reason"] == "completed"


def test_stop_zeroes_the_outputs_and_ends_the_run(trap_rig):
    rig = trap_rig(hold_s=30.0)
    hub = LiveHub("test")
    seen = {"frames": 0, "at_stop": None}

    def progress(state, t_s):
        seen["frames"] += 1
        if state == "hold" and seen["at_stop"] is None:
            seen["at_stop"] = seen["frames"]
            hub.request("stop", wait_s=0)

    run = rig.run(hub, progress)
    assert run.summary["stop_reason"] == "stopped by user"
    assert run.summary["frames"] == seen["at_stop"]  # no frame after the one that stopped
    assert run.summary["trapped_s"] < 1.0
    assert rig.instrument.output.v == (0.0, 0.0)  # the loop's exit put the outputs at 0 V


def test_trace_ring_histogram_and_state_follow_the_run(trap_rig):
    rig = trap_rig(hold_s=2.0)
    hub = LiveHub("test", capacity=64)
    run = rig.run(hub)
    hub.run_finished(run.summary["stop_reason"])
    n, trace = hub.trace_since(0)
    assert n == run.summary["frames"]
    assert len(trace["t_s"]) == 64  # the ring keeps the newest rows
    assert trace["t_s"] == pytest.approx(list(run.records["t_s"][-64:]))
    assert trace["V1"] == pytest.approx(list(run.records["V1"][-64:]))
    assert hub.trace_since(n)[1]["t_s"] == []
    snap = hub.snapshot()
    assert sum(snap["hist_counts"]) == n
    assert snap["state"] == "finished" and snap["stop_reason"] == "completed"
    assert [e["state"] for e in hub.events_since(0)][:3] == ["search", "capture", "hold"]
    assert snap["image_seq"] >= 1 and hub.image().image.ndim == 2
    assert np.median(hub.overhead_us) < 100.0


def _fake_attached_hub(controller=None, params=None):
    """A hub attached to a stand-in loop/protocol (validation only)."""
    ctrl = controller or SimpleNamespace(gain_V_per_um=1.0, vs_V=20.0, v_max_V=150.0)
    loop = SimpleNamespace(tracker=lambda f: None, on_frame=None, request_stop=lambda r: None,
                           output=SimpleNamespace(v_max_V=150.0),
                           camera=SimpleNamespace(pixel_um=0.5))
    proto = SimpleNamespace(state="search", policy=lambda f, o: None, params=params)
    hub = LiveHub("test")
    hub.attach(loop, proto, ctrl)
    return hub


@pytest.mark.parametrize("action, value, message", [
    ("gain", -0.1, "outside [0, 100]"),
    ("gain", MAX_GAIN_V_PER_UM + 1, "outside [0, 100]"),
    ("gain", math.nan, "finite"),
    ("gain", "abc", "must be a number"),
    ("gain", True, "must be a number"),
    ("gain", None, "must be a number"),
    ("voltage", 150.5, "outside [0, 150] V"),
    ("voltage", -1, "outside [0, 150] V"),
    ("voltage", "inf", "finite"),
    ("reboot", None, "unknown action"),
])
def test_controls_outside_the_limits_are_refused(action, value, message):
    hub = _fake_attached_hub()
    with pytest.raises(ControlError, match=message.replace("[", r"\[")):
        hub.request(action, value)
    assert hub.actions == []


def test_limits_come_from_the_controller_and_the_pixel_size():
    hub = _fake_attached_hub(SimpleNamespace(gain_V_per_um=1.0, vs_V=1.0, v_max_V=20.0))
    assert hub.limits.v_max_V == 20.0
    assert hub.limits.gain_max_V_per_um == 40.0  # v_max / pixel: 1 px saturates
    no_gain = _fake_attached_hub(SimpleNamespace(vs_V=1.0, v_max_V=20.0))
    with pytest.raises(ControlError, match="no proportional gain"):
        no_gain.request("gain", 1.0)
    stretch = _fake_attached_hub(params=SimpleNamespace(stretch_V=50.0))
    assert stretch.limits.voltage_name == "stretch_V"


def test_controls_without_a_run_are_refused():
    with pytest.raises(ControlError, match="no run in progress"):
        LiveHub("idle").request("pause")
