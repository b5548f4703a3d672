"""The automated stretch protocol in the twin, and surviving a SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import click
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from ekstretch.analysis.summary import summarize_run
from ekstretch.commands.experiment import parse_duration
from ekstretch.commands.stretch import stretch
from ekstretch.control.controllers import ProportionalController
from ekstretch.protocols.calibrate import write_truth_calibration
from ekstretch.protocols.stretch import (
    CAPTURE,
    EQUILIBRATE,
    RELAX,
    RELEASE,
    SCREEN,
    SEARCH,
    STRETCH,
    StretchParams,
    StretchProtocol,
    expected_intensity_adu,
)


def test_state_machine_records_stretched_molecules(twin, tmp_path, run_machine):
    s, ins, cal = twin("t4", seed=5)
    p = StretchParams(min_intensity=0.5 * expected_intensity_adu(s), equilibrate_s=2.0,
                      min_extension_um=0.4 * s.object.contour_length_um)
    m = StretchProtocol(ins.camera.sensor_shape, tuple(cal.stagnation_px), ins.camera.pixel_um,
                        p, s.timing.frame_s, 200.0)
    res, data = run_machine(tmp_path / "run", "stretch", s, ins, cal,
                            ProportionalController(2.2, 20.0, 200.0), m, until_s=120.0,
                            plan={"duration_s": 120.0})
    assert res.stop_reason == "duration"
    assert ins.output.v == (0.0, 0.0)
    mols = pd.read_parquet(tmp_path / "run" / "molecules.parquet")
    assert mols["molecule_id"].dtype == np.int64 and mols["n_frames"].dtype == np.int64
    done = mols[mols["outcome"] == "stretched"]
    assert len(done) >= 3
    assert list(mols["molecule_id"]) == list(range(1, len(mols) + 1))
    # each stretched molecule reached the minimum extension and is the molecule the twin had
    assert (done["max_extension_um"] > p.min_extension_um).all()
    assert not done["true_switched"].any()
    for mid in done["molecule_id"]:
        traj = pd.read_parquet(tmp_path / "run" / "molecules" / f"mol_{mid:05d}" /
                               "trajectory.parquet")
        # the first recorded frame is the coil when the field goes on (taken in equilibrate)
        assert traj["state"].iloc[0] == EQUILIBRATE and set(traj["state"][1:]) == {STRETCH}
        assert np.all(np.diff(traj["t_s"]) > 0)
        # the video holds exactly the recorded frames
        from ekstretch.data.zarr_video import video_frame_count

        assert video_frame_count(tmp_path / "run" / "molecules" / f"mol_{mid:05d}" /
                                 "video.ome.zarr") == len(traj)
    # the event log shows the protocol's path with reasons
    states = [e["to_state"] for e in data.of_kind("transition")]
    first = states.index(STRETCH)
    assert states[first - 4:first + 2] == [SEARCH, SCREEN, CAPTURE, EQUILIBRATE, STRETCH,
                                           RELEASE][: len(states[first - 4:first + 2])]
    assert all(e["reason"] for e in data.of_kind("transition"))
    # every frame is in the run's frame records, with its state
    assert len(data.frames) == res.frames and set(data.frames["state"]) <= set(states)
    sm = summarize_run(tmp_path / "run")
    assert sm["molecules"] == len(done)
    assert 0.0 <= sm["intact_unperturbed_fraction"] <= 1.0
    tis = sm["time_in_state_s"]
    assert tis["stretch"]["total_s"] > 0
    # the time budget adds up to the run: every state's time, from the first transition on
    assert sum(v["total_s"] for v in tis.values()) == pytest.approx(120.0, abs=0.2)
    for v in tis.values():
        assert v["per_visit_s"] * v["visits"] == pytest.approx(v["total_s"])
        assert v["per_molecule_s"] == pytest.approx(v["total_s"] / len(done))
    # an equilibration that ran to its end lasted equilibrate_s (to the frame)
    eq = [(a, b) for a, b in zip(data.of_kind("transition"), data.of_kind("transition")[1:],
                                 strict=False) if a["to_state"] == EQUILIBRATE
          and b["to_state"] == STRETCH]
    assert eq and all(2.0 <= b["t_s"] - a["t_s"] < 2.0 + 1.5 * s.timing.frame_s for a, b in eq)


@pytest.mark.parametrize(("text", "seconds"), [("4h", 14400), ("30min", 1800), ("90s", 90),
                                               ("1h30m", 5400), ("12.5", 12.5)])
def test_parse_duration(text, seconds):
    assert parse_duration(text) == seconds


def test_a_phase_duration_may_be_zero_but_the_run_not():
    assert parse_duration("0", allow_zero=True) == 0.0
    assert parse_duration("3s", allow_zero=True) == 3.0
    with pytest.raises(click.BadParameter, match="> 0"):
        parse_duration("0")
    with pytest.raises(click.BadParameter, match="≥ 0"):
        parse_duration("-1", allow_zero=True)
    r = CliRunner().invoke(stretch, ["--relax", "soon", "--out", "x"])
    assert r.exit_code != 0 and "--relax" in r.output


def test_relax_records_the_relaxation_with_the_field_off(twin, tmp_path, run_machine):
    """One T4 molecule: stretched, then recorded for relax_s with Vs = 0 and the feedback
    holding x at 0; it recoils (the field no longer holds it out), then is released."""
    s, ins, cal = twin("t4", seed=11, sample={"concentration_pM": 0.0})
    ins.microscope.add_object(5.0, 12.0)
    p = StretchParams(min_intensity=0.5 * expected_intensity_adu(s), equilibrate_s=2.0,
                      min_extension_um=0.4 * s.object.contour_length_um, relax_s=3.0)
    m = StretchProtocol(ins.camera.sensor_shape, tuple(cal.stagnation_px), ins.camera.pixel_um,
                        p, s.timing.frame_s, 200.0)
    try:
        res, data = run_machine(tmp_path / "run", "stretch", s, ins, cal,
                                ProportionalController(2.2, 20.0, 200.0), m, until_s=40.0,
                                plan={"duration_s": 40.0})
    finally:
        ins.close()
    assert res.error is None
    row = pd.read_parquet(tmp_path / "run" / "molecules.parquet").iloc[0]
    assert row["outcome"] == "stretched"
    traj = pd.read_parquet(tmp_path / "run" / "molecules" / "mol_00001" / "trajectory.parquet")
    relax = traj[traj["state"] == RELAX]
    stretched = traj[traj["state"] == STRETCH]
    # the relaxation is recorded for relax_s (to the frame) at Vs = 0: the feedback's push
    # G·x on one electrode, the other at 0 V; the molecule held near x = 0
    dt = s.timing.frame_s
    assert row["relax_s"] == pytest.approx(3.0, abs=1.01 * dt)
    assert len(relax) == pytest.approx(3.0 / dt, abs=1.5)
    assert np.all((relax["V1_V"] == 0) | (relax["V2_V"] == 0))
    assert np.abs(relax["x_um"]).max() < 3.0
    # the chain recoils: a T4 (τ ≈ 6 s) relaxes well below its stretched extension in 3 s
    ext_end = stretched["extension_um"].iloc[-5:].median()
    assert relax["extension_um"].iloc[-5:].median() < 0.8 * ext_end
    # the stretch numbers come from the stretch frames only; the video holds every frame
    assert row["max_extension_um"] == pytest.approx(stretched["extension_um"].max())
    assert row["n_frames"] == len(traj)
    states = [e["to_state"] for e in data.of_kind("transition")]
    i = states.index(RELAX)
    assert states[i - 1:i + 2] == [STRETCH, RELAX, RELEASE]


def test_bad_duration_and_missing_out():
    r = CliRunner().invoke(stretch, ["--duration", "soon", "--out", "x"])
    assert r.exit_code != 0 and "5min" in r.output
    r = CliRunner().invoke(stretch, ["--duration", "1min"])
    assert r.exit_code != 0 and "--resume" in r.output
    for bad in ("soon", "-1"):
        r = CliRunner().invoke(stretch, ["--equilibrate", bad, "--out", "x"])
        assert r.exit_code == 2 and "--equilibrate" in r.output and bad in r.output


def _event_kinds(path) -> list[str]:
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    return [json.loads(x)["doc"] for x in lines if x.strip().endswith("}")]


def _wait_for(pred, timeout_s: float) -> bool:
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.2)
    return False


@pytest.mark.slow
def test_sigkill_loses_at_most_the_molecule_in_progress_and_resume_continues(tmp_path):
    cal = write_truth_calibration(tmp_path / "cal.json", "t4", seed=7)
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "ekstretch.cli", "stretch", "--preset", "t4", "--seed", "7",
           "--duration", "20min", "--equilibrate", "1", "--calibration", str(cal),
           "--out", str(run_dir)]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        events = run_dir / "events.jsonl"

        def recording_after_one_molecule() -> bool:
            kinds = _event_kinds(events)
            return "molecule_end" in kinds and kinds[-1] == "molecule_start"

        assert _wait_for(recording_after_one_molecule, 240), "no molecule recorded in time"
        # a second writer of the same folder is refused, naming the one that holds it
        second = subprocess.run([sys.executable, "-m", "ekstretch", "stretch", "--resume",
                                 str(run_dir)], capture_output=True, text=True, env=env,
                                timeout=120)
        assert second.returncode == 2 and f"in use by pid {proc.pid}" in second.stderr
        proc.send_signal(signal.SIGKILL)  # mid-recording (checked from the log below)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    log = [json.loads(x) for x in events.read_text().splitlines() if x.strip().endswith("}")]
    starts = [e["molecule_id"] for e in log if e["doc"] == "molecule_start"]
    finished = [e["molecule_id"] for e in log if e["doc"] == "molecule_end"]
    in_progress = [m for m in starts if m not in finished]
    print("in progress at the kill:", in_progress)
    before = pd.read_parquet(run_dir / "molecules.parquet")
    n_before = len(before)
    assert n_before >= 1 and (before["outcome"] == "stretched").all()
    assert list(before["molecule_id"]) == finished  # every finished molecule is kept
    # resume for a short while: ids continue, the killed molecule is marked incomplete
    r = subprocess.run([sys.executable, "-m", "ekstretch.cli", "stretch", "--resume",
                        str(run_dir), "--duration", "4min"], capture_output=True, text=True,
                       env=env, timeout=400)
    # every finished molecule's video is intact: as many frames as its trajectory
    from ekstretch.data.zarr_video import video_frame_count

    for mid in finished:
        folder = run_dir / "molecules" / f"mol_{mid:05d}"
        assert video_frame_count(folder / "video.ome.zarr") == len(
            pd.read_parquet(folder / "trajectory.parquet"))
    assert r.returncode == 0, r.stderr[-2000:]
    after = pd.read_parquet(run_dir / "molecules.parquet")
    ids = list(after["molecule_id"])
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    assert list(after["molecule_id"][:n_before]) == list(before["molecule_id"])
    incomplete = after[after["outcome"] == "incomplete"]
    assert list(incomplete["molecule_id"]) == in_progress  # the killed molecule, if any
    assert all("incomplete" in f for f in incomplete["flags"])
    assert len(after) > n_before + 1  # new molecules after the resume
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["sessions"] == 2
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["sessions"] == 2


# ---------------------------------------------------------------------------------------------
# Fast capture, fast release and look-ahead (issue 15): synthetic frames, no twin
# ---------------------------------------------------------------------------------------------

PIXEL_UM = 11.0 / 60.0
SENSOR = (1200, 1200)
STAG = (600.0, 600.0)  # continuous convention: index centre (599.5, 599.5)


def _protocol(**kw) -> StretchProtocol:
    m = StretchProtocol(SENSOR, STAG, PIXEL_UM, StretchParams(**kw), 0.05, 200.0,
                        threshold=200.0)
    m.start(0.0)
    return m


def _frame(roi, blobs, t_s=1.0):
    """A frame of ROI ``roi`` (sensor px) with bright rectangles at (x_um, y_um, half-length
    along x µm) relative to the stagnation point, on a flat background of 100 ADU."""
    x0, y0, w, h = roi
    img = np.full((h, w), 100, np.uint16)
    for x_um, y_um, half_um in blobs:
        cx = STAG[0] - 0.5 + x_um / PIXEL_UM - x0
        cy = STAG[1] - 0.5 + y_um / PIXEL_UM - y0
        hx = max(half_um / PIXEL_UM, 2)
        img[int(cy - 2):int(cy + 3), int(cx - hx):int(cx + hx + 1)] = 1000
    from ekstretch.hardware.base import Frame

    return Frame(img, 1, t_s, t_s, roi, 0.05)


def _in_stretch(m: StretchProtocol) -> None:
    """Walk the declared path to STRETCH with a molecule (no frames needed)."""
    from ekstretch.protocols.stretch import MoleculeState

    m.ctx.molecule = MoleculeState(1, 0.0)
    for st in (SCREEN, CAPTURE, EQUILIBRATE, STRETCH):
        m.go(st, 0.0, "test")
    m.ctx.molecule.t_stretch_s = 0.0
    m.molecule_id = 1


def _fully_stretched(m: StretchProtocol, frame):
    """The stretch phase's decision for a molecule fully stretched in ``frame`` at t = 1 s."""
    from ekstretch.engine.commands import Observation

    return m.phases[STRETCH].done(frame, Observation(True, 0.0, 0.0, 50.0, 1e5), 1.0,
                                  "stretched", "fully")


def test_release_pushes_at_the_highest_safe_voltage():
    m = _protocol()
    assert m.ctx.release_voltages() == (100.0, 100.0)  # one electrode at 0 V, the other at v_max
    m.ctx.push_sign = 1.0
    assert m.ctx.release_command().voltages == (0.0, 200.0)  # V2 > V1 pushes towards +x
    m.ctx.push_sign = -1.0
    assert m.ctx.release_command().voltages == (200.0, 0.0)
    # an explicit release Vs limits the push to what keeps both electrodes in [0, v_max]
    m = _protocol(release_V=150.0)
    assert m.ctx.release_voltages() == (150.0, 50.0)
    m = _protocol(release_V=20.0, release_push_V=10.0)  # the paper's release
    m.ctx.push_sign = 1.0
    assert m.ctx.release_command().voltages == (10.0, 30.0)


def test_capture_uses_its_voltage_and_limits_the_push_for_far_candidates():
    from ekstretch.engine.commands import Observation

    m = _protocol(capture_V=120.0, capture_gain_V_per_um=4.4, capture_max_push_V=40.0)
    near = m.ctx.capture_fb(Observation(True, 2.0, 30.0)).feedback
    assert near.vs_V == 120.0 and near.gain_V_per_um == 4.4
    far = m.ctx.capture_fb(Observation(True, -50.0, 30.0)).feedback
    assert far.gain_V_per_um == pytest.approx(40.0 / 50.0)  # |ΔV|/2 = 0.8 × 50 = 40 V
    # the defaults of the paper's capture: search voltage and gain
    m = _protocol(capture_V=None, capture_gain_V_per_um=None, capture_max_push_V=None)
    fb = m.ctx.capture_fb(Observation(True, -50.0, 30.0)).feedback
    assert (fb.vs_V, fb.gain_V_per_um) == (20.0, 2.2)


def test_full_extension_window_spans_history_s():
    m = _protocol(history_s=1.0)
    assert m.ctx.ext_hist.maxlen == 21  # 21 samples at 50 ms span 1.00 s
    m = _protocol(capture_history_s=0.5)
    assert m.ctx.capture_test.positions.maxlen == 11


def test_lookahead_screens_the_next_candidate_instead_of_releasing():

    m = _protocol()
    _in_stretch(m)
    m.ctx.recording = True
    roi = (376, 376, 448, 448)
    # stretched molecule on the x axis (in the excluded band) and a candidate at (25, 20) µm
    frame = _frame(roi, [(0.0, 0.0, 25.0), (25.0, 20.0, 1.0)])
    cmd = _fully_stretched(m, frame)
    assert m.state == SCREEN
    assert cmd.feedback is not None and cmd.feedback.vs_V == m.ctx.capture_V
    assert not m.ctx.recording
    # the molecule's row and molecule_end follow after the frame's voltage write
    assert m.ctx.rows == [] and m.ctx.pending_end is not None
    m.after_write()
    assert m.ctx.rows[-1]["outcome"] == "stretched"
    taken = m.take_documents()
    docs = [d["doc"] for d in taken]
    # in the frame's order: the molecule ends, then the look-ahead's transition
    assert docs.index("molecule_end") < len(docs) - 1 and docs[-1] == "transition"
    reason = taken[-1]["reason"]
    assert "look-ahead candidate at x=2" in reason and reason.startswith("fully")
    # this frame still belongs to the finished molecule; the next one to no molecule
    assert m.molecule_id == 1
    x0, y0, w, h = cmd.roi  # the tracking ROI moves onto the candidate
    cx = STAG[0] - 0.5 + 25.0 / PIXEL_UM
    assert abs(x0 + w / 2 - cx) < 2
    nxt = _frame(cmd.roi, [(25.0, 19.5, 1.0)], t_s=1.05)
    m.decide(nxt, m.observe(nxt))
    assert m.molecule_id == -1 and m.state == SCREEN
    m.after_write()
    assert len(m.ctx.rows) == 1


@pytest.mark.parametrize("others", [[], [(5.0, 20.0, 1.0)], [(25.0, 3.0, 1.0)]],
                         ids=["none", "too close in x", "in the band"])
def test_lookahead_without_a_usable_candidate_releases(others):

    m = _protocol()
    _in_stretch(m)
    m.ctx.recording = True
    frame = _frame((376, 376, 448, 448), [(0.0, 0.0, 25.0), *others])
    cmd = _fully_stretched(m, frame)
    assert m.state == RELEASE and cmd.voltages is not None


def test_no_lookahead_when_off():

    m = _protocol(lookahead=False)
    _in_stretch(m)
    m.ctx.recording = True
    frame = _frame((376, 376, 448, 448), [(0.0, 0.0, 25.0), (25.0, 20.0, 1.0)])
    _fully_stretched(m, frame)
    assert m.state == RELEASE


def test_time_budget_bar_shows_the_mean_time_per_molecule_of_each_state():
    from ekstretch.analysis.figures import time_budget

    tis = {"equilibrate": {"total_s": 100.0, "per_molecule_s": 10.0},
           "search": {"total_s": 30.0, "per_molecule_s": 3.0},
           "release": {"total_s": 0.0, "per_molecule_s": None}}
    ax = time_budget(tis).axes[0]
    bars = {t.get_text(): p.get_width() for t, p in zip(ax.get_yticklabels(), ax.patches,
                                                        strict=True)}
    assert list(bars.items()) == [("search", 3.0), ("equilibrate", 10.0)]  # protocol order
    assert ax.get_title() == "13.0 s per molecule"


@pytest.mark.slow
def test_a_second_resume_is_refused_and_the_first_completes_with_every_video_intact(tmp_path):
    from ekstretch.data.reader import open_run
    from ekstretch.data.zarr_video import video_frame_count, video_path

    cal = write_truth_calibration(tmp_path / "cal.json", "t4", seed=8)
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen([sys.executable, "-m", "ekstretch", "stretch", "--preset", "t4",
                             "--seed", "8", "--duration", "150s", "--calibration", str(cal),
                             "--out", str(run_dir)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env)
    try:
        assert _wait_for(lambda: "molecule_start" in _event_kinds(run_dir / "events.jsonl"),
                         240), "nothing recorded in time"
        second = subprocess.run([sys.executable, "-m", "ekstretch", "stretch", "--resume",
                                 str(run_dir)], capture_output=True, text=True, env=env,
                                timeout=120)
        assert second.returncode == 2 and f"in use by pid {proc.pid}" in second.stderr
        assert proc.wait(timeout=600) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    run = open_run(run_dir)
    assert run.stop["stop_reason"] == "duration" and len(run.molecules) >= 1
    for mid in run.molecules["molecule_id"]:
        folder = run.molecule_folder(int(mid))
        assert video_frame_count(video_path(folder)) == len(run.trajectory(int(mid)))


def _equilibrate_until_stretch(m: StretchProtocol, half_um_at) -> tuple[float, str]:
    """Frames every 50 ms in EQUILIBRATE (entered at t = 0) of a molecule at the stagnation
    point whose half-length along x at time t is ``half_um_at(t)``; (time, reason) of the move
    to STRETCH."""
    from ekstretch.protocols.stretch import MoleculeState

    m.ctx.molecule = MoleculeState(1, 0.0)
    for st in (SCREEN, CAPTURE, EQUILIBRATE):
        m.go(st, 0.0, "test")
    f = m.ctx.follower
    f.tracker.reset((0.0, 0.0))
    roi = f.roi_policy.centred_on(STAG[0] - 0.5, STAG[1] - 0.5).as_tuple()
    for k in range(1, 400):
        t = 0.05 * k
        frame = _frame(roi, [(0.0, 0.0, half_um_at(t))], t_s=t)
        m.decide(frame, m.observe(frame))
        if m.state == STRETCH:
            reasons = [d["reason"] for d in m.take_documents() if d["doc"] == "transition"]
            return t, reasons[-1]
    raise AssertionError("never stretched")


@pytest.mark.parametrize(("shrink_at_s", "hold_s", "expect_s", "why"),
                         [(0.0, 0.0, 2.0, "relaxed after 2.00 s"),  # coiled: the floor
                          (3.0, 0.0, 3.95, "relaxed after 3.95 s"),  # coiled at 3 s: a window
                          (0.0, 2.0, 3.0, "relaxed after 3.00 s"),  # 60 frames: window + hold
                          (3.0, 2.0, 5.95, "relaxed after 5.95 s"),  # a window, then 2 s held
                          (99.0, 2.0, 10.0, "equilibrated 10 s")])  # never: the 10-s ceiling
def test_auto_equilibration_ends_when_relaxed_never_before_the_floor_nor_after_the_ceiling(
        shrink_at_s, hold_s, expect_s, why):
    """--equilibrate auto on synthetic frames: a 60-µm molecule that becomes a 2-µm coil at
    ``shrink_at_s`` (limits 3 µm extension, 3 µm profile size — one 60-µm frame in the 1-s
    window of 20 frames is enough to miss them; within them for ``hold_s``; floor 2 s,
    ceiling 10 s)."""
    m = _protocol(relaxed_extension_um=3.0, relaxed_sigma_um=3.0, relaxed_window_s=1.0,
                  relaxed_hold_s=hold_s, equilibrate_floor_s=2.0, equilibrate_s=10.0)
    t, reason = _equilibrate_until_stretch(m, lambda t: 30.0 if t < shrink_at_s else 1.0)
    assert t == pytest.approx(expect_s, abs=0.051)
    assert reason.startswith(why) and "stretching at 50 V" in reason
    assert m.ctx.recording  # the stretch phase started the recording


def test_fixed_equilibration_ignores_the_relaxed_state():
    m = _protocol(equilibrate_s=3.0)
    t, reason = _equilibrate_until_stretch(m, lambda t: 1.0)
    assert t == pytest.approx(3.0, abs=0.051) and reason.startswith("equilibrated 3 s")


def test_may_end_is_true_on_every_frame_that_ends_the_stretch():
    """The frames on which the look-ahead's search is started beside the tracking: ``may_end``
    (known before the frame's extension) holds on every frame whose extension completes the
    full-extension test, on seeded random extension sequences that settle at full extension."""
    m = _protocol(history_s=0.5, stretched_range_um=1.0, min_extension_um=20.0)
    _in_stretch(m)
    phase = m.phases[STRETCH]
    h = m.ctx.ext_hist
    rng = np.random.default_rng(11)
    ends = 0
    for trial in range(200):
        h.clear()
        noise = rng.uniform(0.05, 0.6)
        ext = 30.0 + 20.0 * (1 - np.exp(-np.arange(120) / rng.uniform(5, 40)))
        ext += rng.normal(0, noise, ext.size)
        if trial % 7 == 0:
            ext[rng.integers(0, ext.size, 5)] = np.nan  # frames without a measurement
        for i, e in enumerate(ext):
            t = 0.05 * i
            possible = phase.may_end(t, t)
            if np.isfinite(e):
                h.append(float(e))
            done = (len(h) == h.maxlen and max(h) - min(h) < 1.0 and h[-1] > 20.0)
            if done:
                ends += 1
                assert possible, (trial, i)
                break
    assert ends > 150
    # the timeout: possible whatever the window holds
    h.clear()
    assert phase.may_end(100.0, m.ctx.params.stretch_timeout_s + 0.01)


def test_the_lookahead_search_beside_the_tracking_changes_nothing(twin, tmp_path, run_machine,
                                                                 monkeypatch):
    """A twin run with the look-ahead's search started on the worker thread (frames that may
    end the molecule) and one without it give identical records and molecules, and every
    molecule's end took the search started beside its tracking."""
    import ekstretch.protocols.phases as phases

    def run(root, speculate):
        s, ins, cal = twin("t4", seed=5)
        p = StretchParams(min_intensity=0.5 * expected_intensity_adu(s), equilibrate_s=2.0,
                          min_extension_um=0.4 * s.object.contour_length_um)
        m = StretchProtocol(ins.camera.sensor_shape, tuple(cal.stagnation_px),
                            ins.camera.pixel_um, p, s.timing.frame_s, 200.0)
        if not speculate:
            m._may_finish = lambda frame: False
        run_machine(root, "stretch", s, ins, cal, ProportionalController(2.2, 20.0, 200.0), m,
                    until_s=90.0, plan={"duration_s": 90.0})
        return m

    used = []
    real = phases.MoleculeContext.lookahead

    def lookahead(self, frame, *a):
        used.append(self._search is not None and self._search[0] == frame.frame_number)
        return real(self, frame, *a)

    monkeypatch.setattr(phases.MoleculeContext, "lookahead", lookahead)
    run(tmp_path / "on", True)
    on = list(used)
    used.clear()
    run(tmp_path / "off", False)
    assert len(on) >= 2 and all(on) and not any(used) and len(used) == len(on)
    from test_determinism import dataset_differences

    assert dataset_differences(tmp_path / "on", tmp_path / "off") == []
