"""A sink in a child process (the dataset writer runs as one): documents arrive whole and in
order, its errors and its death reach the run, and a run's folder is the same as with the
writer on a thread."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
import zarr

from ekstretch.data.reader import open_run
from ekstretch.data.writer import DatasetWriter
from ekstretch.data.zarr_video import VIDEO_NAME
from ekstretch.engine import documents
from ekstretch.engine.sinks import ProcessSink, SinkProcessError


def _frame(n: int, mid: int = -1, recording: bool = False) -> dict:
    rng = np.random.default_rng(100 + n)
    return {"doc": "frame", "schema_version": 1, "t_s": 0.1 * n, "frame": n, "segment": 0,
            "state": "stretch" if recording else "search", "found": True,
            "track_status": "ok", "track_flags": "", "x_um": 0.1 * n, "y_um": -0.1 * n,
            "extension_um": float(n), "intensity_adu": 1000.0 + n, "V1_V": 20.0, "V2_V": 21.0,
            "molecule_id": mid, "roi_x0_px": 10, "roi_y0_px": 12, "roi_w_px": 16,
            "roi_h_px": 12, "processing_us": 50.0, "control_path_us": 60.0, "true_id": -1,
            "true_x_um": float("nan"), "true_y_um": float("nan"),
            "true_extension_um": float("nan"), "recording": recording, "exposure_s": 0.1,
            "image": rng.integers(0, 4000, (12, 16), dtype=np.uint16), "measurement": None}


def _docs() -> list[dict]:
    out = [documents.make("start", 0.0, run_kind="stretch", settings={"a": 1},
                          calibration=None, software_version="x", seed=3, backend="sim",
                          hardware_profile=None, plan={}, session=1, wall_time_iso="now")]
    for n in range(40):
        rec = 10 <= n < 30
        out.append(_frame(n, mid=1 if rec else -1, recording=rec))
        if n == 10:
            out.append(documents.make("molecule_start", 1.0, molecule_id=1))
    row = {"molecule_id": 1, "t_start_s": 1.0, "t_end_s": 2.9, "max_extension_um": 29.0,
           "extension_time_s": 0.4, "intensity_adu": 1010.0, "outcome": "stretched",
           "flags": "", "n_frames": 20}
    out.append(documents.make("molecule_end", 2.9, molecule_id=1, row=row))
    out.append(documents.make("stop", 4.0, stop_reason="duration", error=None, frames=40))
    return out


def test_a_dataset_written_in_a_child_process_equals_the_one_written_here(tmp_path):
    """The same documents through ProcessSink(DatasetWriter) and through a DatasetWriter in
    this process: the folders read back identical (records, molecules, video pixels)."""
    here, there = tmp_path / "here", tmp_path / "there"
    here.mkdir()
    there.mkdir()
    w = DatasetWriter(here, 0.2, 0.1)
    p = ProcessSink(DatasetWriter, there, 0.2, 0.1, name="dataset", wire=DatasetWriter.wire)
    assert p._proc.pid != os.getpid() and p._proc.is_alive()
    for d in _docs():
        w(d)
        p(d)
    w.close()
    p.close()
    assert not p._proc.is_alive()
    a, b = open_run(here), open_run(there)
    cols = [c for c in a.frames.columns]
    assert len(a.frames) == 40
    assert a.frames[cols].equals(b.frames[cols])
    assert a.molecules.equals(b.molecules)
    va = zarr.open_array(a.molecule_folder(1) / VIDEO_NAME / "0", mode="r")[:]
    vb = zarr.open_array(b.molecule_folder(1) / VIDEO_NAME / "0", mode="r")[:]
    assert vb.shape[0] == 20 and vb.shape[-2:] == (12, 16)
    np.testing.assert_array_equal(va, vb)
    np.testing.assert_array_equal(vb[0].reshape(12, 16), _frame(10, 1, True)["image"])


def test_a_sink_that_cannot_start_in_its_process_is_an_error_at_once(tmp_path):
    """The child builds the sink: its failure (here: the run folder is a file) is raised by
    the constructor, with the child's reason."""
    f = tmp_path / "not-a-folder"
    f.write_text("x")
    with pytest.raises(SinkProcessError, match="did not start"):
        ProcessSink(DatasetWriter, f, 0.2, 0.1, name="dataset")


def test_an_error_in_the_child_is_raised_by_the_next_call_and_by_close(tmp_path):
    """A document the child's sink refuses is reported by a later call (the runner records
    it: a critical sink's error stops the run with writer_error), and again by close()."""
    p = ProcessSink(DatasetWriter, tmp_path, 0.2, 0.1, name="dataset")
    p({"doc": "frame"})  # no columns, no image: the child's writer raises
    deadline = time.monotonic() + 10
    with pytest.raises(SinkProcessError, match="Error: "):
        while time.monotonic() < deadline:
            p(_frame(1))
            time.sleep(0.01)
    with pytest.raises(SinkProcessError, match="Error: "):
        p.close()


def test_a_child_that_dies_is_reported_not_waited_for(tmp_path):
    """SIGKILL of the writer's process: the next document raises (its process is gone), and
    close() reports it instead of hanging."""
    p = ProcessSink(DatasetWriter, tmp_path, 0.2, 0.1, name="dataset")
    os.kill(p._proc.pid, signal.SIGKILL)
    p._proc.join(10)
    t0 = time.monotonic()
    with pytest.raises(SinkProcessError, match="gone|ended"):
        for n in range(200):  # the pipe's buffer may take a few before the error shows
            p(_frame(n))
    with pytest.raises(SinkProcessError, match="ended|gone"):
        p.close()
    assert time.monotonic() - t0 < 10


def test_ctrl_c_to_the_process_group_keeps_the_writer_until_the_run_has_stopped(tmp_path):
    """A terminal's Ctrl-C (SIGINT to the whole process group, the writer's process too): the
    run stops as interrupted and its folder is complete (summary, stop document, frames),
    and no writer process is left behind."""
    import json
    import subprocess
    import sys

    from ekstretch.protocols.calibrate import write_truth_calibration

    cal = write_truth_calibration(tmp_path / "cal.json", "bead190", seed=3)
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ekstretch", "trap", "--object", "bead190", "--duration", "30min",
         "--seed", "3", "--calibration", str(cal), "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not list((out / "frames").glob("part-*")):
            time.sleep(0.1)
        assert list((out / "frames").glob("part-*")), "the run never wrote a frame chunk"
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err[-2000:]
    sm = json.loads((out / "summary.json").read_text())
    assert sm["stop_reason"] == "interrupted" and sm["frames"] > 0
    run = open_run(out)
    assert run.stop is not None and len(run.frames) == sm["frames"]
    # the writer, and multiprocessing's fork server, end with the run's process
    deadline = time.monotonic() + 10
    while True:
        left = subprocess.run(["pgrep", "-g", str(proc.pid)], capture_output=True, text=True)
        if not left.stdout.strip() or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert left.stdout.strip() == "", f"processes left in the group: {left.stdout}"
