"""The trap and sweep commands end to end on the twin (with a calibration file)."""

from __future__ import annotations

import json

import pandas as pd
from click.testing import CliRunner

from ekstretch.cli import main
from ekstretch.protocols.calibrate import write_truth_calibration

TRAP_KEYS = {
    "trapped_s", "sigma_x_um", "sigma_y_um", "stiffness_x_nN_per_m", "lost", "escape_s",
    "frame_time_s", "strain_rate_per_s", "drift_um_per_s_per_V", "diffusion_um2_per_s",
    "mean_processing_us", "dropped_frames", "stop_reason",
}


def test_trap_command_writes_summary_and_trajectory(tmp_path):
    cal = write_truth_calibration(tmp_path / "cal.json", "bead190")
    out = tmp_path / "trap"
    r = CliRunner().invoke(main, ["trap", "--object", "bead190", "--voltage", "20", "--gain",
                                  "1.1", "--duration", "20", "--calibration", str(cal),
                                  "--seed", "2", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    assert TRAP_KEYS <= set(summary)
    assert summary["stop_reason"] == "completed" and summary["sigma_x_um"] < 1.2
    traj = pd.read_parquet(out / "trajectory.parquet")
    assert {"t_s", "frame", "x_um", "y_um", "extension_um", "intensity", "V1", "V2", "phase",
            "processing_us"} <= set(traj.columns)
    assert (traj["V1"] >= 0).all() and (traj["V2"] >= 0).all()
    # the same folder is not overwritten
    r2 = CliRunner().invoke(main, ["trap", "--duration", "1", "--calibration", str(cal),
                                   "--out", str(out)])
    assert r2.exit_code != 0 and "already holds a run" in r2.output


def test_trap_rejects_voltage_above_the_amplifier_limit(tmp_path):
    r = CliRunner().invoke(main, ["trap", "--voltage", "500", "--out", str(tmp_path / "x")])
    assert r.exit_code != 0
    assert "stretch_voltage_V" in r.output and "200" in r.output
    assert not (tmp_path / "x").exists()  # nothing ran, nothing written


def test_sweep_rows_per_gain_and_timing(tmp_path):
    cal = write_truth_calibration(tmp_path / "cal.json", "bead190")
    out = tmp_path / "sweep"
    r = CliRunner().invoke(main, ["sweep", "--object", "bead190", "--voltage", "50",
                                  "--gains", "3:6:3", "--duration", "10", "--calibration",
                                  str(cal), "--seed", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    df = pd.read_parquet(out / "sweep.parquet")
    assert len(df) == 4 and set(df["timing"]) == {"frame", "asap"}
    assert {"gain_V_per_um", "ringing_hz"} | TRAP_KEYS <= set(df.columns)
    assert sorted(df["gain_V_per_um"].unique()) == [3.0, 6.0]


def test_bad_gain_list(tmp_path):
    r = CliRunner().invoke(main, ["sweep", "--gains", "5:1:1", "--out", str(tmp_path / "s")])
    assert r.exit_code != 0 and "start:stop:step" in r.output
