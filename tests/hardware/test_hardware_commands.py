"""`hardware check twin` and `trap --backend micromanager --hardware twin`, in real time."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from ekstretch.data.reader import open_run

pytest.importorskip("pymmcore_plus")

from ekstretch.commands.hardware import hardware  # noqa: E402
from ekstretch.commands.trap import trap  # noqa: E402


def test_hardware_check_twin() -> None:
    res = CliRunner().invoke(hardware, ["check", "twin", "--duration", "1.5", "--roi-changes",
                                        "2", "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert r["ok"] and r["outputs_zeroed"] and r["stop_reason"] == "duration"
    assert r["frames"] >= 15  # 35 ms frames for 1.5 s: ~43 on an idle machine
    assert r["frame_period_measured_s"] == pytest.approx(0.035, rel=0.25)
    assert 0 <= r["latency_median_ms"] <= r["latency_p99_ms"] <= r["latency_max_ms"]
    assert r["latency_median_ms"] < 35.0
    assert sum(r["latency_histogram_counts"]) == r["frames"]
    rc = r["roi_change"]
    assert rc["mode"] == "hardware"  # the twin renders only its ROI
    # a software crop neither blocks nor costs a frame; a hardware ROI restarts the sequence
    assert rc["software"]["call_ms"] < rc["hardware"]["call_ms"]  # a crop, not a restart
    assert rc["software"]["gap_periods"] < 1.6  # the next frame already has the new ROI
    human = CliRunner().invoke(hardware, ["check", "twin", "--duration", "0.5",
                                          "--roi-changes", "0"])
    assert human.exit_code == 0, human.output
    assert "loop latency" in human.output and "p99" in human.output
    assert "ROI change" not in human.output


def test_hardware_check_demo_on_the_real_core(mm_demo_dir: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MICROMANAGER_PATH", str(mm_demo_dir))
    res = CliRunner().invoke(hardware, ["check", "demo", "--duration", "0.6",
                                        "--roi-changes", "3", "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert r["ok"] and r["outputs_zeroed"] and r["camera"] == "Camera"
    assert r["outputs_read_back_V"] == [0.0, 0.0]  # from D-DA/D-DA2 themselves
    assert r["sensor_px"] == [512, 512] and r["frames"] >= 5
    assert r["dropped_frames"] >= 0 and r["buffer_overflows"] == 0
    assert r["frame_period_measured_s"] >= r["exposure_s"] * 0.95  # DCam waits each exposure
    assert 0 <= r["latency_median_ms"] <= r["latency_p99_ms"]
    rc = r["roi_change"]
    assert rc["mode"] == "software" and rc["software"]["hardware_roi"] == [0, 0, 512, 512]
    assert rc["hardware"]["hardware_roi"] in rc["rois"]  # the camera itself was set
    assert rc["software"]["call_ms"] < rc["hardware"]["call_ms"]  # a crop, not a restart
    assert rc["software"]["gap_periods"] < 2.0  # no frame lost to the change
    human = CliRunner().invoke(hardware, ["check", "demo", "--duration", "0.3",
                                          "--roi-changes", "1"])
    assert human.exit_code == 0, human.output
    assert "frame gap" in human.output and "software: set_roi blocks" in human.output
    monkeypatch.setenv("MICROMANAGER_PATH", str(mm_demo_dir / "nothing-here"))
    res = CliRunner().invoke(hardware, ["check", "demo", "--json"])
    assert res.exit_code == 1 and "MICROMANAGER_PATH" in json.loads(res.output)["error"]


def test_hardware_check_reports_bad_profile(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[camera]\nkind = "micromanager"\nconfig = "missing.cfg"\n'
                   'pixel_um = 0.2\n[output]\nv1_channel = "Dev1/ao0"\n'
                   'v2_channel = "Dev1/ao1"\n')
    res = CliRunner().invoke(hardware, ["check", str(bad), "--json"])
    assert res.exit_code == 1
    err = json.loads(res.output)["error"]
    assert "nidaqmx" in err or "NI-DAQmx" in err or "missing.cfg" in err
    res = CliRunner().invoke(hardware, ["check", str(tmp_path / "none.toml")])
    assert res.exit_code == 2 and "not found" in res.output


def truth_calibration(path: Path, seed: int) -> Path:
    """calibration.json from the twin's true field (tests of the loop, not of calibration)."""
    from ekstretch.protocols.calibrate import write_truth_calibration

    return write_truth_calibration(path, "bead190", seed=seed)


def test_trap_holds_a_bead_in_real_time_through_pymmcore_plus(tmp_path: Path) -> None:
    cal = truth_calibration(tmp_path / "cal.json", seed=3)
    cfg = tmp_path / "sample.toml"
    cfg.write_text("[sample]\nconcentration_pM = 0.1\n")  # a bead near the centre soon
    out = tmp_path / "run"
    res = CliRunner().invoke(trap, [
        "--backend", "micromanager", "--hardware", "twin", "--config", str(cfg),
        "--seed", "3", "--duration", "3", "--calibration", str(cal), "--out", str(out),
        "--json",
    ])
    assert res.exit_code == 0, res.output
    sm = json.loads((out / "summary.json").read_text())
    assert sm["backend"] == "micromanager"
    assert sm["stop_reason"] == "completed" and sm["reached_hold"] and not sm["lost"]
    assert sm["trapped_s"] >= 2.9
    assert sm["sigma_x_um"] < 1.5  # held: free diffusion would spread far more in 3 s
    frames = open_run(out).frames
    assert len(frames) == sm["frames"] and (frames["state"] == "hold").sum() == sm["hold_frames"]


def test_micromanager_backend_needs_a_profile(tmp_path: Path) -> None:
    res = CliRunner().invoke(trap, ["--backend", "micromanager", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "--hardware PROFILE" in res.output
    res = CliRunner().invoke(trap, ["--hardware", "twin", "--out", str(tmp_path / "r2")])
    assert res.exit_code == 2 and "--backend micromanager" in res.output
    res = CliRunner().invoke(trap, ["--backend", "micromanager", "--hardware", "nope.toml",
                                    "--out", str(tmp_path / "r3")])
    assert res.exit_code == 2 and "not found" in res.output
    assert not (tmp_path / "r3").exists()  # failed before anything ran


@pytest.mark.slow
def test_sigkill_of_a_real_time_trap_keeps_records_up_to_a_second_before(tmp_path: Path):
    """A trap over the pymmcore-plus twin (wall clock) SIGKILLed mid-hold: the dataset reads
    back with frame records up to at least 1 s before the kill."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cal = truth_calibration(tmp_path / "cal.json", seed=3)
    cfg = tmp_path / "sample.toml"
    cfg.write_text("[sample]\nconcentration_pM = 0.1\n")
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ekstretch", "trap", "--backend", "micromanager", "--hardware",
         "twin", "--config", str(cfg), "--seed", "3", "--duration", "60", "--calibration",
         str(cal), "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONWARNINGS": "ignore"})
    try:
        deadline = time.time() + 120
        while time.time() < deadline and len(list((out / "frames").glob("part-*"))) < 4:
            time.sleep(0.1)
        assert len(list((out / "frames").glob("part-*"))) >= 4, "no records written in time"
        t_kill = time.perf_counter()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    run = open_run(out)
    assert run.stop is None  # killed: no stop document
    origin = run.meta["clock_origin_monotonic_s"]
    last = float(run.frames["t_written_s"].max()) + origin
    assert last >= t_kill - 1.0, f"records end {t_kill - last:.2f} s before the kill"
