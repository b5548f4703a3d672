"""The run dataset: atomic files, molecule completion, resume after a kill."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import tifffile

from ekstretch.data.dataset import MOLECULE_COLUMNS, DatasetError, RunDataset


def _row(mid: int, outcome: str = "stretched") -> dict:
    return {"molecule_id": mid, "t_start_s": 1.0 * mid, "t_end_s": 1.0 * mid + 0.5,
            "max_extension_um": 60.0, "extension_time_s": 2.0, "intensity": 1e4,
            "outcome": outcome, "flags": ""}


def test_create_record_finish_and_read_back_without_ekstretch(tmp_path):
    ds = RunDataset.create(tmp_path / "run", {"seed": 3, "settings": {"a": 1}})
    rec = ds.start_molecule(1, (16, 20), 0.183, 0.05)
    for i in range(5):
        rec.add(np.full((16, 20), i, np.uint16), {"t_s": 0.05 * i, "x_um": 0.1 * i})
    ds.finish_molecule(rec, _row(1))
    ds.log("note", t_s=1.5)
    ds.close()
    root = tmp_path / "run"
    meta = json.loads((root / "run.json").read_text())
    assert meta["seed"] == 3 and "start_time" in meta
    mols = pd.read_parquet(root / "molecules.parquet")
    assert list(mols.columns[: len(MOLECULE_COLUMNS)]) == list(MOLECULE_COLUMNS)
    video = tifffile.imread(root / "molecules" / "mol_00001" / "video.ome.tif")
    assert video.shape == (5, 16, 20) and video[3, 0, 0] == 3
    traj = pd.read_parquet(root / "molecules" / "mol_00001" / "trajectory.parquet")
    assert len(traj) == 5
    assert not (root / "molecules" / "mol_00001" / "frames.partial").exists()
    events = [json.loads(line) for line in (root / "events.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events] == ["run_started", "note"]


def test_refuses_to_overwrite_a_run(tmp_path):
    RunDataset.create(tmp_path, {}).close()
    with pytest.raises(DatasetError, match="resume"):
        RunDataset.create(tmp_path, {})


def test_resume_marks_unfinished_molecule_incomplete_and_continues_ids(tmp_path):
    ds = RunDataset.create(tmp_path, {})
    rec = ds.start_molecule(1, (8, 8), 0.2, 0.05)
    rec.add(np.zeros((8, 8), np.uint16), {"t_s": 0.0})
    ds.finish_molecule(rec, _row(1))
    rec2 = ds.start_molecule(2, (8, 8), 0.2, 0.05)
    rec2.add(np.zeros((8, 8), np.uint16), {"t_s": 1.0})
    ds.log("state", t_s=42.0)
    # simulate a kill: nothing is closed or finished
    again = RunDataset.resume(tmp_path)
    mols = again.molecules
    assert list(mols["molecule_id"]) == [1, 2]
    assert list(mols["outcome"]) == ["stretched", "incomplete"]
    assert again.next_molecule_id == 3
    assert again.elapsed_s == pytest.approx(42.0)
    assert (tmp_path / "molecules" / "mol_00002" / "frames.partial").exists()  # kept
    assert json.loads((tmp_path / "run.json").read_text())["sessions"] == 2
    for handle in (again, ds):
        handle.close()
    rec2.abandon()


def test_resume_survives_a_truncated_event_line(tmp_path):
    ds = RunDataset.create(tmp_path, {})
    ds.log("state", t_s=10.0)
    ds.close()
    with open(tmp_path / "events.jsonl", "a") as fh:
        fh.write('{"event": "state", "t_s": 1')  # cut mid-line by a kill
    again = RunDataset.resume(tmp_path)
    assert again.elapsed_s == pytest.approx(10.0)
    again.close()


def test_resume_of_a_folder_without_run(tmp_path):
    with pytest.raises(DatasetError, match="no run"):
        RunDataset.resume(tmp_path)
