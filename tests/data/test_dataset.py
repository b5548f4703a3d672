"""The one dataset layout: the writer sink, the reader, and run folders that cannot be
corrupted (lock, --force, journal first, torn lines)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import zarr

from ekstretch.data.reader import open_run, read_events, read_frames
from ekstretch.data.runfolder import RunFolderError, acquire_lock, prepare_new, release_lock
from ekstretch.data.writer import (
    MOLECULE_COLUMNS,
    DatasetWriter,
    compact_frames,
    frame_files,
    repair_log,
)
from ekstretch.engine import documents


def _frame(n, mid=-1, recording=False, seed=0):
    rng = np.random.default_rng(seed + n)
    return {"doc": "frame", "schema_version": 1, "seq": n, "t_s": 0.1 * n, "frame": n,
            "segment": 0, "state": "stretch" if recording else "search", "found": True,
            "track_status": "ok", "track_flags": "", "x_um": 0.1 * n, "y_um": -0.1 * n,
            "extension_um": float(n), "intensity_adu": 1000.0 + n, "V1_V": 20.0, "V2_V": 21.0,
            "molecule_id": mid, "roi_x0_px": 10, "roi_y0_px": 12, "roi_w_px": 8, "roi_h_px": 6,
            "processing_us": 50.0, "control_path_us": 60.0, "true_id": -1,
            "true_x_um": float("nan"), "true_y_um": float("nan"),
            "true_extension_um": float("nan"), "recording": recording, "exposure_s": 0.1,
            "image": rng.integers(0, 4000, (6, 8), dtype=np.uint16), "measurement": None}


def _start():
    return documents.make("start", 0.0, run_kind="stretch", settings={"a": 1},
                          calibration=None, software_version="x", seed=3, backend="sim",
                          hardware_profile=None, plan={}, session=1, wall_time_iso="now")


def _write_run(root):
    root.mkdir()
    w = DatasetWriter(root, pixel_um=0.2, frame_s=0.1, chunk_s=0.5)
    w(_start())
    images = []
    for n in range(12):
        rec = 3 <= n < 9
        d = _frame(n, mid=1 if rec else -1, recording=rec)
        if rec:
            images.append(d["image"])
        w(d)
        if n == 3:
            w(documents.make("molecule_start", d["t_s"], molecule_id=1))
    row = {"molecule_id": 1, "t_start_s": 0.3, "t_end_s": 0.8, "max_extension_um": 8.0,
           "extension_time_s": 0.4, "intensity_adu": 1003.0, "outcome": "stretched",
           "flags": "", "n_frames": 6}
    w(documents.make("molecule_end", 0.8, molecule_id=1, row=row))
    w(documents.make("stop", 1.2, stop_reason="duration", error=None, frames=12))
    w.close()
    return images


def test_a_run_reads_back_with_pandas_pyarrow_and_zarr(tmp_path):
    root = tmp_path / "run"
    images = _write_run(root)
    # per-frame records: chunks of ≤ chunk_s compacted into one file when the writer closed,
    # integers as integers, units in the schema
    parts = sorted((root / "frames").iterdir())
    assert [p.name for p in parts] == ["frames-00001-00003.parquet"]
    frames = pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)
    assert len(frames) == 12 and frames["frame"].tolist() == list(range(12))
    assert frames["frame"].dtype == np.int64 and frames["roi_x0_px"].dtype == np.int64
    units = json.loads(pq.read_schema(parts[0]).metadata[b"units"])
    assert units["x_um"] == "um" and units["V1_V"] == "V" and units["t_s"] == "s"
    assert "image" not in frames.columns and "measurement" not in frames.columns
    # the molecule: its video holds exactly its frames, its trajectory its records
    mol = root / "molecules" / "mol_00001"
    video = zarr.open_group(mol / "video.ome.zarr", mode="r")
    assert video.attrs["ome"]["multiscales"][0]["datasets"][0]["coordinateTransformations"][0][
        "scale"] == [0.1, 0.2, 0.2]
    np.testing.assert_array_equal(video["0"][:], np.stack(images))
    traj = pd.read_parquet(mol / "trajectory.parquet")
    assert traj["frame"].tolist() == list(range(3, 9))
    mols = pd.read_parquet(root / "molecules.parquet")
    assert list(mols.columns[: len(MOLECULE_COLUMNS)]) == list(MOLECULE_COLUMNS)
    assert mols["molecule_id"].dtype == np.int64
    # the log: every document but frames, valid JSON (NaN → null)
    text = (root / "events.jsonl").read_text()
    assert "NaN" not in text
    docs, bad = read_events(root / "events.jsonl")
    assert bad == 0 and [d["doc"] for d in docs] == ["start", "molecule_start", "molecule_end",
                                                     "stop"]
    run = open_run(root)
    assert run.run_kind == "stretch" and len(run.frames) == 12 and len(run.molecules) == 1
    assert json.loads((root / "run.json").read_text())["seed"] == 3


def test_molecules_are_rebuilt_from_the_journal(tmp_path):
    root = tmp_path / "run"
    _write_run(root)
    (root / "molecules.parquet").unlink()  # a kill between journal and table
    assert open_run(root).molecules["molecule_id"].tolist() == [1]
    (root / "molecules.parquet").write_bytes(b"PAR1 not really")  # a corrupt table
    run = open_run(root)
    assert run.molecules["molecule_id"].tolist() == [1] and "journal" in run.notes[0]


def test_a_torn_last_line_is_tolerated_and_repaired(tmp_path):
    root = tmp_path / "run"
    _write_run(root)
    log = root / "events.jsonl"
    with open(log, "ab") as fh:
        fh.write(b'{"doc": "event", "t_s": 1.3, "na')  # cut by a kill
    docs, bad = read_events(log)
    assert bad == 1 and docs[-1]["doc"] == "stop"
    assert repair_log(log) > 0
    w = DatasetWriter(root, pixel_um=0.2, frame_s=0.1)
    w(documents.make("event", 1.4, name="resumed", data={}))
    w.close()
    docs, bad = read_events(log)
    assert bad == 0 and docs[-1]["name"] == "resumed"


def test_corrupt_or_foreign_run_files_give_clear_errors(tmp_path):
    with pytest.raises(RunFolderError, match="run.json is missing"):
        open_run(tmp_path)
    (tmp_path / "run.json").write_bytes(b"\xff\xfe not json")
    with pytest.raises(RunFolderError, match="not valid JSON"):
        open_run(tmp_path)
    (tmp_path / "run.json").write_text('{"seed": 1}')
    with pytest.raises(RunFolderError, match="not an ekstretch run"):
        open_run(tmp_path)


def test_new_runs_refuse_a_non_empty_folder_unless_forced_and_force_keeps_user_files(tmp_path):
    root = tmp_path / "run"
    _write_run(root)
    (root / "calibration.json").write_text("{}")
    with pytest.raises(RunFolderError, match="not empty"):
        prepare_new(root)
    prepare_new(root, force=True)
    release_lock(root)
    assert sorted(p.name for p in root.iterdir()) == [".lock", "calibration.json"]


def test_a_second_writer_is_refused_with_who_holds_the_folder(tmp_path):
    root = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from ekstretch.data.runfolder import acquire_lock
        acquire_lock({str(root)!r})
        print("locked", flush=True)
        time.sleep(30)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RunFolderError, match=f"in use by pid {holder.pid}"):
            acquire_lock(root)
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    acquire_lock(root)  # the kernel dropped the dead holder's lock
    release_lock(root)


def _session(root, frames, chunk_s=0.5, close=True):
    """One writer session of ``frames`` frame documents (numbers ``frames``)."""
    w = DatasetWriter(root, pixel_um=0.2, frame_s=0.1, chunk_s=chunk_s)
    w(_start())
    for n in frames:
        w(_frame(n))
    if close:
        w.close()
    else:
        w._flush_frames()  # what a kill leaves: the chunks written so far, no compaction
        w._log.close()
    return w


def test_frame_chunks_are_compacted_on_close_and_every_crash_state_reads_the_same(tmp_path):
    root = tmp_path / "run"
    root.mkdir()
    _session(root, range(40), close=False)  # 8 chunks of 5 frames, not compacted (a kill)
    frames = root / "frames"
    parts = sorted(frames.glob("part-*.parquet"))
    assert len(parts) == 8
    expected = pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)
    assert expected["frame"].tolist() == list(range(40))
    saved = tmp_path / "parts"
    shutil.copytree(frames, saved)

    out = compact_frames(frames)
    assert out is not None and sorted(p.name for p in frames.iterdir()) == [
        "frames-00001-00008.parquet"]
    compacted = read_frames(root)
    pd.testing.assert_frame_equal(compacted, expected)
    # zstd, the state strings dictionary-encoded, the units kept
    col = pq.ParquetFile(out).metadata.row_group(0)
    names = pq.ParquetFile(out).schema_arrow.names
    state = col.column(names.index("state"))
    assert state.compression == "ZSTD" and "RLE_DICTIONARY" in state.encodings
    assert json.loads(pq.read_schema(out).metadata[b"units"])["x_um"] == "um"

    # a kill after the rename, before every part was removed: both, read once
    for p in sorted(saved.glob("part-*.parquet"))[3:]:
        shutil.copy(p, frames / p.name)
    assert [p.name for p in frame_files(frames)] == ["frames-00001-00008.parquet"]
    pd.testing.assert_frame_equal(read_frames(root), expected)
    # a kill while the compacted file was written: parts and a half-written temporary file
    head = out.read_bytes()[:100]
    shutil.rmtree(frames)
    shutil.copytree(saved, frames)
    (frames / "frames-00001-00008.parquet.tmp").write_bytes(head)
    pd.testing.assert_frame_equal(read_frames(root), expected)
    # parts only, after that kill: the next close compacts them and removes the temporary
    assert compact_frames(frames) is not None
    assert [p.name for p in frames.iterdir()] == ["frames-00001-00008.parquet"]
    pd.testing.assert_frame_equal(read_frames(root), expected)
    # a single chunk compacted but not removed: the same range twice, read once
    one = tmp_path / "one"
    one.mkdir()
    _session(one, range(3), close=False)
    shutil.copy(one / "frames" / "part-00001.parquet", tmp_path / "p1")
    compact_frames(one / "frames")
    shutil.copy(tmp_path / "p1", one / "frames" / "part-00001.parquet")
    assert [p.name for p in frame_files(one / "frames")] == ["frames-00001-00001.parquet"]
    assert read_frames(one)["frame"].tolist() == [0, 1, 2]


def test_a_resumed_run_appends_after_the_compacted_file_and_is_compacted_into_one(tmp_path):
    root = tmp_path / "run"
    root.mkdir()
    _session(root, range(20))
    assert [p.name for p in (root / "frames").iterdir()] == ["frames-00001-00004.parquet"]
    _session(root, range(20, 33), close=False)  # the resumed session, killed
    assert sorted(p.name for p in (root / "frames").iterdir()) == [
        "frames-00001-00004.parquet", "part-00005.parquet", "part-00006.parquet",
        "part-00007.parquet"]
    assert read_frames(root)["frame"].tolist() == list(range(33))
    _session(root, range(33, 35))  # resumed again, closed: everything in one file
    assert [p.name for p in (root / "frames").iterdir()] == ["frames-00001-00008.parquet"]
    assert read_frames(root)["frame"].tolist() == list(range(35))


def test_a_damaged_chunk_is_not_compacted_away(tmp_path):
    root = tmp_path / "run"
    root.mkdir()
    _session(root, range(15), close=False)
    bad = root / "frames" / "part-00002.parquet"
    bad.write_bytes(bad.read_bytes()[:50])
    before = sorted(p.name for p in (root / "frames").iterdir())
    assert compact_frames(root / "frames") is None
    assert sorted(p.name for p in (root / "frames").iterdir()) == before
    notes: list[str] = []
    assert read_frames(root, notes)["frame"].tolist() == [*range(5), *range(10, 15)]
    assert "part-00002.parquet" in notes[0]


def test_records_table_types_rows_as_pandas_from_records_does():
    """The writer's tables are built a column at a time (with checkpoints for the control-path
    gate); the result equals pandas' ``DataFrame.from_records`` → ``Table.from_pandas`` of the
    same rows: missing keys, None, NaN, integers with gaps, strings, booleans, the contract
    dtypes, column order of first appearance, and the units in the schema."""
    import pyarrow as pa

    from ekstretch.data.writer import (
        MOLECULE_COLUMNS,
        _coerce_frame,
        _coerce_molecule,
        records_table,
        table_with_units,
    )

    rng = np.random.default_rng(7)
    rows = []
    for i in range(300):
        r = {"t_s": 0.05 * i, "frame": i, "state": ["search", "stretch"][i % 2],
             "found": bool(i % 3), "x_um": float(rng.normal()) if i % 5 else None,
             "V1_V": np.float64(rng.normal())}
        if i % 7 == 0:
            r["perturbed_checks"] = i // 7  # a protocol column, only on some frames
        if i % 11 == 0:
            r["note"] = "x" * (i % 4)
        if i == 13:
            r["x_um"] = float("nan")
        rows.append(r)

    def reference(rows, coerce, first=()):
        df = pd.DataFrame.from_records(rows)
        cols = list(first) + [c for c in df.columns if c not in first]
        df = df.reindex(columns=cols)
        for c in df.columns:  # (an all-missing column as objects: pandas 4 won't fill a float)
            df[c] = coerce(c, df[c].astype(object) if df[c].isna().all() else df[c])
        return table_with_units(df)

    got = records_table(rows, _coerce_frame)
    want = reference(rows, _coerce_frame)
    assert got.column_names == want.column_names
    assert got.equals(want)  # values and types (schema metadata aside)
    assert got.schema.metadata[b"units"] == want.schema.metadata[b"units"]
    assert got.schema.field("frame").type == pa.int64()
    assert got.column("x_um").null_count == want.column("x_um").null_count == 61
    mols = [{"molecule_id": 3, "outcome": "stretched", "max_extension_um": 50.5},
            {"molecule_id": 4, "flags": None, "extra_s": 1.5}]
    got = records_table(mols, _coerce_molecule, first=tuple(MOLECULE_COLUMNS))
    want = reference(mols, _coerce_molecule, first=tuple(MOLECULE_COLUMNS))
    assert got.equals(want) and got.column_names[:len(MOLECULE_COLUMNS)] == list(MOLECULE_COLUMNS)
    assert got.column("n_frames").to_pylist() == [-1, -1]
    assert got.column("flags").to_pylist() == ["", ""]
