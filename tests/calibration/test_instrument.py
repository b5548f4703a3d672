"""``ekstretch calibrate`` on the twin with its real dilute sample (no tracers): accuracy
against the twin's exact calibration, the run folder it writes, and ``--check``."""

from __future__ import annotations

import json
import math

import pytest
from click.testing import CliRunner

from ekstretch.calibration import Calibration
from ekstretch.commands.calibrate import calibrate
from ekstretch.config import load_settings
from ekstretch.data.reader import open_run
from ekstretch.physics.microscope import SimulatedMicroscope
from ekstretch.protocols.calibrate import truth_calibration
from ekstretch.protocols.calibrate_instrument import calibration_from_run


def _truth(seed: int, **overrides) -> Calibration:
    s = load_settings("bead190", overrides={"seed": seed, **overrides})
    return truth_calibration(SimulatedMicroscope(s, inflow=False))


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "run"
    r = CliRunner().invoke(calibrate, ["--out", str(out), "--seed", "1", "--streak", "10s",
                                       "--json"])
    return out, r


def test_instrument_calibration_matches_the_twin(calibrated):
    out, r = calibrated
    assert r.exit_code == 0, r.output
    cal = Calibration.load(out / "calibration.json")
    truth = _truth(1)
    pu = cal.pixel_um
    assert cal.method in ("held", "streak+held")
    for i in range(2):
        err = (cal.stagnation_px[i] - truth.stagnation_px[i]) * pu
        sig = cal.stagnation_sigma_px[i] * pu
        assert abs(err) < 0.5 and abs(err) < 4 * sig and 0 < sig <= 0.2
    for got, sig, true in ((cal.strain_rate_per_s_per_V, cal.strain_rate_sigma_per_s_per_V,
                            truth.strain_rate_per_s_per_V),
                           (cal.drift_um_per_s_per_V, cal.drift_sigma_um_per_s_per_V,
                            truth.drift_um_per_s_per_V)):
        assert abs(got / true - 1) < 0.05 and abs(got - true) < 4 * sig
    summary = json.loads((out / "summary.json").read_text())
    assert summary["calibrated"] and summary["stop_reason"] == "completed"
    assert summary["experiment_time_s"] <= 240.0
    assert abs(summary["truth_stagnation_error_x_um"]) < 0.5


def test_calibration_run_is_a_dataset(calibrated):
    out, _ = calibrated
    run = open_run(out)
    assert run.run_kind == "calibrate" and run.stop is not None
    assert set(run.frames["segment"]) == {0, 1}
    states = set(run.frames["state"])
    assert {"streak", "search", "hold", "step"} <= states
    assert run.of_kind("event", "calibration_progress")
    held = run.frames[run.frames["state"] == "step"]
    assert (held["V1_V"] != held["V2_V"]).all()  # open-loop steps at Vs ± d
    again = calibration_from_run(out)  # the numbers come from the dataset
    cal = Calibration.load(out / "calibration.json")
    assert again.stagnation_px == pytest.approx(cal.stagnation_px, abs=1e-9)
    assert again.drift_um_per_s_per_V == pytest.approx(cal.drift_um_per_s_per_V, rel=1e-12)


@pytest.mark.slow
def test_check_passes_unmoved_and_detects_a_moved_stagnation_point(tmp_path):
    ref = _truth(2).to_json(tmp_path / "ref.json")
    runner = CliRunner()
    r = runner.invoke(calibrate, ["--out", str(tmp_path / "same"), "--seed", "2", "--check",
                                  str(ref), "--json"])
    assert r.exit_code == 0, r.output
    same = json.loads((tmp_path / "same" / "summary.json").read_text())
    assert same["moved"] is False and same["experiment_time_s"] <= 120.0
    # the view moved by 2 µm (the device shifted under the objective): the stagnation point
    # moves by 2 µm in sensor coordinates
    cfg = tmp_path / "shifted.toml"
    cfg.write_text("[device.camera]\nview_offset_um = [2.0, 0.0]\n")
    r = runner.invoke(calibrate, ["--out", str(tmp_path / "moved"), "--seed", "2",
                                  "--config", str(cfg), "--check", str(ref)])
    assert r.exit_code == 1, r.output
    moved = json.loads((tmp_path / "moved" / "summary.json").read_text())
    rows = {row["name"]: row for row in moved["check"]}
    assert rows["stagnation_x_um"]["moved"] and not rows["stagnation_y_um"]["moved"]
    assert math.isclose(abs(rows["stagnation_x_um"]["difference"]), 2.0, abs_tol=0.5)
    assert not rows["drift_um_per_s_per_V"]["moved"]
    assert "YES" in r.output


def test_same_seed_same_calibration_run(tmp_path):
    """Two short calibration runs with one seed: identical documents and frame records
    (wall-clock fields aside), whatever their outcome."""
    from ekstretch.engine.documents import WALL_CLOCK_KEYS

    host = WALL_CLOCK_KEYS | {"sinks", "overruns"}  # backlogs and overruns follow the host
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        CliRunner().invoke(calibrate, ["--out", str(out), "--seed", "3", "--streak", "1s",
                                       "--max-duration", "12s", "--json"])
        run = open_run(out)
        docs = [{key: v for key, v in d.items() if key not in host} for d in run.events]
        frames = run.frames.drop(columns=[c for c in run.frames.columns
                                          if c in WALL_CLOCK_KEYS])
        runs.append((docs, frames))
    assert runs[0][0] == runs[1][0]
    assert runs[0][1].equals(runs[1][1])
    assert len(runs[0][1]) > 250 and "hold" in set(runs[0][1]["state"])
