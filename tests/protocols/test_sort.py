"""Sort protocol in the twin: moving set-point, classifier failures, a λ/T4 run and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from ekstretch.commands.sort import sort
from ekstretch.control.controllers import make_controller
from ekstretch.protocols.calibrate import write_truth_calibration
from ekstretch.protocols.classify import make_classifier
from ekstretch.protocols.sort import (
    MOVE,
    RELAX,
    Ramp,
    SortParams,
    SortProtocol,
    sort_stretch_params,
)

MIX = {"lambda": 1.0, "t4": 1.0}


def test_ramp_setpoint_and_velocity():
    r = Ramp(0.0, -30.0, 10.0, t0_s=5.0)
    assert r.duration_s == pytest.approx(3.0)
    assert r.setpoint_um(4.0) == 0.0 and r.setpoint_um(6.5) == pytest.approx(-15.0)
    assert r.setpoint_um(100.0) == -30.0
    assert r.velocity_um_per_s(6.0) == -10.0 and r.velocity_um_per_s(8.5) == 0.0


def _one_molecule_sort(twin, run_machine, tmp_path, preset, classifier, sort_params,
                       duration_s=30.0, controller="proportional", data_out=None):
    """One molecule placed off the central band in an empty twin, sorted for duration_s."""
    from ekstretch.control.controllers import controller_params

    s, ins, cal = twin("t4", seed=11, sample={"concentration_pM": 0.0, "mixture": MIX})
    ins.microscope.add_object(5.0, 12.0, preset=preset)
    p = sort_stretch_params(gain_V_per_um=2.2, roi_px=s.tracking.roi_px)
    ctrl = make_controller(controller, 2.2, p.search_V, s.device.electronics.v_max_V,
                           **controller_params(controller, s, cal))
    m = SortProtocol(ins.camera.sensor_shape, tuple(cal.stagnation_px), ins.camera.pixel_um, p,
                     s.timing.frame_s, s.device.electronics.v_max_V, classifier=classifier,
                     sort=sort_params, strain_rate_per_s_per_V=cal.strain_rate_per_s_per_V,
                     drift_um_per_s_per_V=cal.drift_um_per_s_per_V,
                     side_of_class={"lambda": "left", "t4": "right"})
    try:
        res, data = run_machine(tmp_path / "run", "sort", s, ins, cal, ctrl, m,
                                until_s=duration_s)
    finally:
        ins.close()
    assert res.error is None
    if data_out is not None:
        data_out.append(data)
    return pd.read_parquet(tmp_path / "run" / "molecules.parquet"), data.events


@pytest.mark.parametrize("feedforward", [True, False])
def test_moving_setpoint_follower_in_the_twin(twin, run_machine, tmp_path, feedforward):
    speed = 20.0
    clf = make_classifier("extension", threshold=21.0)
    mols, events = _one_molecule_sort(
        twin, run_machine, tmp_path, "t4", clf, SortParams(move_speed_um_per_s=speed, relax_s=1.0,
                                              feedforward=feedforward))
    row = mols.iloc[0]
    assert row["outcome"] == "sorted" and row["side"] == "right"
    traj = pd.read_parquet(tmp_path / "run" / "molecules" / "mol_00001" / "trajectory.parquet")
    mv = traj[traj["state"] == MOVE]
    assert mv["x_um"].iloc[-1] == pytest.approx(40.0, abs=2.0)
    assert (traj["state"] == RELAX).any()
    # P feedback alone lags a ramp by v/(c·G) ≈ 20/(2.46·2.2) ≈ 3.7 µm; the calibrated
    # feed-forward removes the lag, leaving the trap's own noise
    if feedforward:
        assert row["move_rms_error_um"] < 0.05 * speed  # < 1 µm at 20 µm/s
        assert abs(row["move_mean_error_um"]) < 0.3
    else:
        assert row["move_rms_error_um"] > 0.1 * speed
        assert row["move_mean_error_um"] < -1.5  # behind the set-point (moving to +x)
    states = [e for e in events if e["doc"] == "transition"]
    assert all(e["reason"] for e in states)
    assert [e["to_state"] for e in states][-3:] == ["move", "release", "search"]


@pytest.mark.parametrize("controller", ["proportional", "predictive"])
def test_the_frame_that_classifies_already_has_the_field_off(twin, run_machine, tmp_path,
                                                             controller):
    """Issue 13: at CLASSIFY → RELAX the controller must not return the stretch voltages for
    the frame that decides: the voltages written for it are the relaxation's (Vs = 0, feedback
    holding x at 0: one electrode at 0 V, the other at most the P push), the frame before it
    still the stretch's (common mode 50 V)."""
    clf = make_classifier("extension", threshold=21.0)
    got: list = []
    _one_molecule_sort(twin, run_machine, tmp_path, "t4", clf, SortParams(relax_s=1.0), 20.0,
                       controller=controller, data_out=got)
    data = got[0]
    fr = data.frames.reset_index(drop=True)
    to_relax = [e for e in data.of_kind("transition") if e["to_state"] == RELAX]
    assert len(to_relax) == 1
    i = int(np.flatnonzero(fr["t_s"].to_numpy() == to_relax[0]["t_s"])[0])
    decide, before, after = fr.iloc[i], fr.iloc[i - 1], fr.iloc[i + 1]
    assert decide["state"] == "stretch" and after["state"] == RELAX  # taken in stretch
    assert (before["V1_V"] + before["V2_V"]) / 2 == pytest.approx(50.0, abs=1e-6)
    for r in (decide, after):
        v1, v2 = r["V1_V"], r["V2_V"]
        assert min(v1, v2) == 0.0, (v1, v2)
        if controller == "proportional":  # |V1 − V2| = G·|x| about x = 0 at Vs = 0
            assert max(v1, v2) == pytest.approx(2.2 * abs(r["x_um"]), rel=1e-9)
        else:
            assert max(v1, v2) < 20.0


def test_broken_user_classifier_releases_unsorted_and_logs(twin, run_machine, tmp_path):
    f = tmp_path / "broken.py"
    f.write_text("def decide(features):\n    raise RuntimeError('no idea')\n")
    clf = make_classifier(f"{f}:decide")
    mols, events = _one_molecule_sort(twin, run_machine, tmp_path, "lambda", clf, SortParams(),
                                      20.0)
    row = mols.iloc[0]
    assert row["outcome"] == "unsorted" and row["side"] == "" and "unsorted" in row["flags"]
    assert "RuntimeError: no idea" in row["classifier_error"]
    err = [e["data"] for e in events if e.get("name") == "classify_error"]
    assert len(err) == 1 and "no idea" in err[0]["error"]
    assert err[0]["features"]["max_extension_um"] > 0
    assert not any(e["doc"] == "transition" and e["to_state"] == MOVE for e in events)


@pytest.fixture(scope="module")
def sort_run(tmp_path_factory):
    """A short λ/T4 sort run through the CLI with a truth calibration file."""
    tmp = tmp_path_factory.mktemp("sort")
    cal = write_truth_calibration(tmp / "cal.json", "t4", seed=5, sample={"mixture": MIX})
    out = tmp / "run"
    res = CliRunner().invoke(sort, ["--mixture", "lambda:t4=1:1", "--duration", "200s",
                                    "--seed", "5", "--calibration", str(cal), "--out", str(out),
                                    "--json"])
    return res, out, cal


@pytest.mark.slow
def test_short_twin_sort_run_sends_each_molecule_where_its_extension_says(sort_run):
    res, out, _ = sort_run
    assert res.exit_code == 0, res.output
    sm = json.loads((out / "summary.json").read_text())
    for k in ("sorted", "sent_left", "sent_right", "purity", "recovery", "molecules_per_hour",
              "move_rms_error_um_median"):
        assert k in sm
    assert sm["sent_left"] >= 1 and sm["sent_right"] >= 1
    assert sm["purity"] >= 0.95 and sm["recovery"] >= 0.8
    mols = pd.read_parquet(out / "molecules.parquet")
    done = mols[mols["outcome"] == "sorted"]
    assert len(done) == sm["sorted"] >= 3
    thr = sm["threshold"]
    for _, r in done.iterrows():
        want = "right" if r["feat_max_extension_um"] >= thr else "left"
        assert r["side"] == want
        assert r["class"] == {"left": "lambda", "right": "t4"}[want]
        traj = pd.read_parquet(out / "molecules" / f"mol_{int(r['molecule_id']):05d}"
                               / "trajectory.parquet")
        x_end = traj["x_um"].dropna().iloc[-1]
        assert x_end == pytest.approx(-30.0 if want == "left" else 40.0, abs=2.5)
        assert r["move_rms_error_um"] < 1.0
    assert (done["true_side"] == done["side"]).mean() >= 0.95
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    decided = [e["data"] for e in events if e.get("name") == "classified"]
    assert len(decided) >= len(done)
    assert all(e["features_used"] == ["max_extension_um"] and "max_extension_um" in e["features"]
               for e in decided)


@pytest.mark.slow
def test_cli_resume_continues_a_sort_run(sort_run):
    res, out, _ = sort_run
    assert res.exit_code == 0
    again = CliRunner().invoke(sort, ["--resume", str(out), "--duration", "260s", "--json"])
    assert again.exit_code == 0, again.output
    sm = json.loads((out / "summary.json").read_text())
    assert sm["sessions"] == 2 and sm["sorted"] >= 3


@pytest.mark.parametrize("mixture, msg", [
    ("lambda:t5=1:1", "unknown preset 't5'"),
    ("lambda:t4=1", "2 presets but 1 ratios"),
    ("lambda:t4=a:1", "not a positive number"),
    ("lambda", "at least two presets"),
])
def test_cli_rejects_bad_mixture(tmp_path, mixture, msg):
    res = CliRunner().invoke(sort, ["--mixture", mixture, "--out", str(tmp_path / "x")])
    assert res.exit_code == 2
    assert msg in res.output and "--mixture" in res.output
    assert not (tmp_path / "x").exists()


def test_cli_rejects_unloadable_classifier_before_running(tmp_path):
    cal = write_truth_calibration(tmp_path / "cal.json", "t4", seed=5, sample={"mixture": MIX})
    res = CliRunner().invoke(sort, ["--classifier", f"{tmp_path}/none.py:f", "--calibration",
                                    str(cal), "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "none.py" in res.output and "not found" in res.output
    assert not (tmp_path / "x").exists()


def test_sort_config_table_in_the_settings_toml(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sort]\nclassifier = "extension"\nmove_speed_um_per_s = -1\n')
    res = CliRunner().invoke(sort, ["--config", str(cfg), "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "sort.move_speed_um_per_s" in res.output


def test_summary_counts_purity_and_recovery_per_side():
    from ekstretch.analysis.summary.sort import summarize_sort

    rows = pd.DataFrame({
        "molecule_id": [1, 2, 3, 4, 5],
        "outcome": ["sorted", "sorted", "sorted", "lost", "sorted"],
        "side": ["left", "left", "right", "right", "right"],
        "class": ["lambda", "lambda", "t4", "t4", "t4"],
        "true_preset": ["lambda", "t4", "t4", "t4", "t4"],
        "true_side": ["left", "right", "right", "right", "right"],
        "move_rms_error_um": [0.3, 0.4, 0.2, np.nan, 0.5],
    })
    sm = summarize_sort(rows, 3600.0)
    assert (sm["sorted"], sm["sent_left"], sm["sent_right"]) == (4, 2, 2)
    assert sm["purity_left"] == 0.5 and sm["purity_right"] == 1.0 and sm["purity"] == 0.75
    # t4: 4 classified (incl. the lost one), 2 sent right
    assert sm["recovery_t4"] == 0.5 and sm["recovery_lambda"] == 1.0
    assert sm["molecules_per_hour"] == 4.0 and sm["misclassified"] == 1
