"""The trap and sweep commands end to end on the twin (with a calibration file)."""

from __future__ import annotations

import json

import pandas as pd
from click.testing import CliRunner

from ekstretch.cli import main
from ekstretch.data.reader import open_run
from ekstretch.protocols.calibrate import write_truth_calibration

TRAP_KEYS = {
    "trapped_s", "sigma_x_um", "sigma_y_um", "stiffness_x_nN_per_m", "frame_time_s",
    "strain_rate_per_s", "drift_um_per_s_per_V", "diffusion_um2_per_s", "stop_reason",
}
RUN_KEYS = {"run_kind", "object", "seed", "software_version", "frames", "dropped_frames",
            "control_path_p999_ms", "control_path_max_ms", "camera_rearms", "escaped", "lost"}


def test_trap_command_writes_summary_and_trajectory(tmp_path):
    cal = write_truth_calibration(tmp_path / "cal.json", "bead190")
    out = tmp_path / "trap"
    r = CliRunner().invoke(main, ["trap", "--object", "bead190", "--voltage", "20", "--gain",
                                  "1.1", "--duration", "20", "--calibration", str(cal),
                                  "--seed", "2", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    assert TRAP_KEYS | RUN_KEYS <= set(summary)
    assert summary["stop_reason"] == "completed" and summary["sigma_x_um"] < 1.2
    assert json.loads(r.output) == summary  # --json prints valid JSON: the summary
    traj = open_run(out).frames
    assert {"t_s", "frame", "x_um", "y_um", "extension_um", "intensity_adu", "V1_V", "V2_V",
            "state", "control_path_us"} <= set(traj.columns)
    assert traj["frame"].dtype == "int64" and traj["roi_x0_px"].dtype == "int64"
    assert (traj["V1_V"] >= 0).all() and (traj["V2_V"] >= 0).all()
    assert len(traj) == summary["frames"]
    # the same folder is not overwritten without --force, and --force keeps a user's file
    (out / "calibration.json").write_text(cal.read_text())
    r2 = CliRunner().invoke(main, ["trap", "--duration", "1", "--calibration", str(cal),
                                   "--out", str(out)])
    assert r2.exit_code != 0 and "not empty" in r2.output and "--force" in r2.output
    r3 = CliRunner().invoke(main, ["trap", "--object", "bead190", "--duration", "2",
                                   "--calibration", str(cal), "--out", str(out), "--force"])
    assert r3.exit_code == 0, r3.output
    assert (out / "calibration.json").read_text() == cal.read_text()
    assert json.loads((out / "run.json").read_text())["plan"]["hold_s"] == 2.0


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
    # analyze reads the sweep for both timings
    r = CliRunner().invoke(main, ["report", str(out)])
    assert r.exit_code == 0, r.output
    html = (out / "report.html").read_text()
    assert "Gain sweep (Fig. 4), frame timing" in html
    assert "Gain sweep (Fig. 4), asap timing" in html


def test_bad_gain_list(tmp_path):
    r = CliRunner().invoke(main, ["sweep", "--gains", "5:1:1", "--out", str(tmp_path / "s")])
    assert r.exit_code != 0 and "start:stop:step" in r.output


def test_sweep_resume_runs_the_next_gain_only(tmp_path):
    """A sweep killed during its second gain (its log cut there, as a SIGKILL leaves it):
    --resume redoes that gain in full and leaves the finished one alone."""
    cal = write_truth_calibration(tmp_path / "cal.json", "bead190")
    out = tmp_path / "sweep"
    args = ["sweep", "--object", "bead190", "--voltage", "50", "--gains", "3,6", "--timing",
            "asap", "--duration", "4", "--calibration", str(cal), "--seed", "1"]
    r = CliRunner().invoke(main, [*args, "--out", str(out)])
    assert r.exit_code == 0, r.output
    log = (out / "events.jsonl").read_text().splitlines()
    cut = next(i for i, line in enumerate(log)
               if '"segment_end"' in line and '"plan_index": 1' in line)
    (out / "events.jsonl").write_text("\n".join(log[:cut]) + "\n")
    r = CliRunner().invoke(main, ["sweep", "--resume", str(out)])
    assert r.exit_code == 0, r.output
    df = pd.read_parquet(out / "sweep.parquet")
    assert sorted(df["gain_V_per_um"]) == [3.0, 6.0] and (df["stop_reason"] == "completed").all()
    assert sorted(df["segment"]) == [0, 1001]  # the second gain redone in session 2
    r = CliRunner().invoke(main, ["sweep", "--resume", str(out)])
    assert r.exit_code == 2 and "every gain of this sweep is done" in r.output
