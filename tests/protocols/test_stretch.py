"""The automated stretch protocol in the twin, and surviving a SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from ekstretch.analysis.run_summary import summarize_run
from ekstretch.commands.experiment import parse_duration
from ekstretch.commands.stretch import stretch
from ekstretch.control.controllers import ProportionalController
from ekstretch.protocols.calibrate import write_truth_calibration
from ekstretch.protocols.stretch import (
    CAPTURE,
    EQUILIBRATE,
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
    assert sm["time_in_state_s"]["stretch"]["total_s"] > 0


@pytest.mark.parametrize(("text", "seconds"), [("4h", 14400), ("30min", 1800), ("90s", 90),
                                               ("1h30m", 5400), ("12.5", 12.5)])
def test_parse_duration(text, seconds):
    assert parse_duration(text) == seconds


def test_bad_duration_and_missing_out():
    r = CliRunner().invoke(stretch, ["--duration", "soon", "--out", "x"])
    assert r.exit_code != 0 and "5min" in r.output
    r = CliRunner().invoke(stretch, ["--duration", "1min"])
    assert r.exit_code != 0 and "--resume" in r.output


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
