"""Same command, same seed → the same dataset, bit for bit (issue 13, item 5).

Helpers for the lead to extend to every run kind:

* :func:`run_cli_twice` runs one CLI command into two fresh folders (in two processes by
  default, so anything that depends on the process — string hashing, object addresses, the
  field cache being written by the first run and read by the second — shows up);
* :func:`dataset_differences` compares two run folders file by file and returns a list of
  readable differences (empty = identical): Parquet tables column by column and bit for bit
  (NaN payloads included, schema metadata included), JSON / JSON-lines with wall-clock keys
  removed, TIFF pixels, any other file byte for byte.

Wall-clock fields (what the host's speed, not the seed, decides) are left out of the
comparison: :data:`WALL_CLOCK_KEYS`, any key containing one of :data:`WALL_CLOCK_PARTS`, and
everything under a key of :data:`WALL_CLOCK_SECTIONS`.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from ekstretch.data.writer import frame_files

#: keys whose values are wall-clock times or durations of the host
WALL_CLOCK_KEYS = frozenset({
    "wall_s", "start_time", "wall_time_iso", "processing_us", "control_path_us", "timestamp",
    "realtime_factor", "control_path_median_ms", "control_path_p999_ms", "control_path_max_ms",
    "max_backlog_documents", "overruns",
})
#: keys whose whole value is timing statistics of the host (dropped with everything in them)
WALL_CLOCK_SECTIONS = frozenset({"timing_stats", "processing_stats", "control_path_stats"})
#: parts of keys of wall-clock quantities (``mean_processing_us``, ``median_loop_overhead_us``,
#: ``control_path_p999_ms``, …)
WALL_CLOCK_PARTS = ("processing_us", "overhead_us", "control_path_")

SRC = Path(__file__).resolve().parents[1] / "src"


def is_wall_clock_key(key: str) -> bool:
    """Whether a JSON key or Parquet column holds a wall-clock value."""
    return (key in WALL_CLOCK_KEYS or key in WALL_CLOCK_SECTIONS
            or any(part in key for part in WALL_CLOCK_PARTS))


def strip_wall_clock(value: Any) -> Any:
    """A JSON value with every wall-clock key (at any depth) removed."""
    if isinstance(value, dict):
        return {k: strip_wall_clock(v) for k, v in value.items() if not is_wall_clock_key(k)}
    if isinstance(value, list):
        return [strip_wall_clock(v) for v in value]
    return value


def _json_differences(a: Any, b: Any, where: str, out: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{where}.{k}: only in {'b' if k not in a else 'a'}")
            else:
                _json_differences(a[k], b[k], f"{where}.{k}", out)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{where}: length {len(a)} vs {len(b)}")
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            _json_differences(x, y, f"{where}[{i}]", out)
    elif isinstance(a, float) and isinstance(b, float):
        same = (math.isnan(a) and math.isnan(b)) or a == b and math.copysign(1, a) == \
            math.copysign(1, b)
        if not same:
            out.append(f"{where}: {a!r} vs {b!r} (Δ {a - b:.3g})")
    elif type(a) is not type(b) or a != b:
        out.append(f"{where}: {a!r} vs {b!r}")


def _bits(arr: np.ndarray) -> np.ndarray:
    """The array as raw bytes per element (floats compared by bit pattern)."""
    arr = np.ascontiguousarray(arr)
    return arr.view(np.uint8).reshape(arr.shape[0], -1) if arr.ndim else arr


def _column_differences(name: str, a: Any, b: Any, where: str, out: list[str]) -> None:
    if a.type != b.type:
        out.append(f"{where}:{name}: type {a.type} vs {b.type}")
        return
    if a.null_count != b.null_count or not a.is_null().equals(b.is_null()):
        out.append(f"{where}:{name}: null positions differ")
        return
    try:
        xa = a.to_numpy(zero_copy_only=False)
        xb = b.to_numpy(zero_copy_only=False)
    except Exception:  # noqa: BLE001 - nested types: compare through Python values
        if a.to_pylist() != b.to_pylist():
            out.append(f"{where}:{name}: values differ")
        return
    if xa.dtype.kind in "fiub" and xa.dtype == xb.dtype:
        diff = np.any(_bits(xa) != _bits(xb), axis=-1) if xa.size else np.zeros(0, bool)
        if diff.any():
            i = int(np.argmax(diff))
            extra = ""
            if xa.dtype.kind == "f":
                extra = f", max |Δ| {np.nanmax(np.abs(xa - xb)):.3g}"
            out.append(f"{where}:{name}: {int(diff.sum())} of {diff.size} values differ "
                       f"(first row {i}: {xa[i]!r} vs {xb[i]!r}{extra})")
    elif a.to_pylist() != b.to_pylist():
        out.append(f"{where}:{name}: values differ")


def frame_record_differences(parts_a: list[Path], parts_b: list[Path]) -> list[str]:
    """Differences between two runs' per-frame records (each a list of chunk files)."""
    import pyarrow as pa

    if not parts_a or not parts_b:
        return ["frames/: only in one run"]
    ta = pa.concat_tables([pq.read_table(p) for p in parts_a])
    tb = pa.concat_tables([pq.read_table(p) for p in parts_b])
    return table_differences(ta, tb, "frames/")


def parquet_differences(a: Path, b: Path, where: str = "") -> list[str]:
    """Differences between two Parquet files (wall-clock columns ignored)."""
    return table_differences(pq.read_table(a), pq.read_table(b), where)


def table_differences(ta: Any, tb: Any, where: str = "") -> list[str]:
    """Differences between two Arrow tables (wall-clock columns ignored)."""
    out: list[str] = []
    if ta.num_rows != tb.num_rows:
        return [f"{where}: {ta.num_rows} vs {tb.num_rows} rows"]
    cols_a = [c for c in ta.column_names if not is_wall_clock_key(c)]
    cols_b = [c for c in tb.column_names if not is_wall_clock_key(c)]
    if cols_a != cols_b:
        return [f"{where}: columns {cols_a} vs {cols_b}"]
    meta_a = {k: v for k, v in (ta.schema.metadata or {}).items() if k != b"pandas"}
    meta_b = {k: v for k, v in (tb.schema.metadata or {}).items() if k != b"pandas"}
    if meta_a != meta_b:
        out.append(f"{where}: schema metadata differs")
    for c in cols_a:
        _column_differences(c, ta.column(c), tb.column(c), where, out)
    return out


def _load_json_lines(path: Path) -> list[Any]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def tiff_differences(a: Path, b: Path, where: str = "") -> list[str]:
    """Differences between the pixels (and pixel types) of two TIFF files."""
    import tifffile

    xa, xb = tifffile.imread(a), tifffile.imread(b)
    if xa.shape != xb.shape or xa.dtype != xb.dtype:
        return [f"{where}: {xa.shape} {xa.dtype} vs {xb.shape} {xb.dtype}"]
    n = int(np.count_nonzero(xa != xb))
    return [f"{where}: {n} of {xa.size} pixels differ"] if n else []


def zarr_differences(a: Path, b: Path, where: str = "") -> list[str]:
    """Differences between the pixels (shape, type) and attributes of two OME-Zarr videos."""
    import zarr

    ga, gb = zarr.open_group(a, mode="r"), zarr.open_group(b, mode="r")
    out = [f"{where}: attributes differ"] if dict(ga.attrs) != dict(gb.attrs) else []
    xa, xb = ga["0"][:], gb["0"][:]
    if xa.shape != xb.shape or xa.dtype != xb.dtype:
        return [*out, f"{where}: {xa.shape} {xa.dtype} vs {xb.shape} {xb.dtype}"]
    n = int(np.count_nonzero(xa != xb))
    return [*out, f"{where}: {n} of {xa.size} pixels differ"] if n else out


def dataset_differences(a: str | Path, b: str | Path) -> list[str]:
    """Every difference between run folders ``a`` and ``b`` that is not a wall-clock field.

    Both folders must hold the same files; ``*.parquet`` compare as tables, ``*.json`` and
    ``*.jsonl`` as JSON without wall-clock keys, ``*.tif``/``*.tiff`` and ``*.zarr`` videos by
    pixels, anything else byte for byte. Returns [] when the datasets are identical."""
    a, b = Path(a), Path(b)

    def files(root: Path) -> set[Path]:
        # the lock names the writing process; the frame records are compared as one table
        # (their chunking follows the host's speed on the twin)
        # an OME-Zarr video is one entry (compared by pixels, not by its chunk files)
        zarrs = {p for p in root.rglob("*.zarr") if p.is_dir()}
        return {p.relative_to(root) for p in root.rglob("*") if (p.is_file() or p in zarrs)
                and p.name != ".lock" and p.parent.name != "frames"
                and not any(z in p.parents for z in zarrs)}

    files_a, files_b = files(a), files(b)
    out = [f"{p}: only in {a if p in files_a else b}" for p in sorted(files_a ^ files_b)]
    parts_a = frame_files(a / "frames")
    parts_b = frame_files(b / "frames")
    if parts_a or parts_b:
        out += frame_record_differences(parts_a, parts_b)
    for rel in sorted(files_a & files_b):
        pa, pb, where = a / rel, b / rel, str(rel)
        name = rel.name.lower()
        if name.endswith(".parquet"):
            out += parquet_differences(pa, pb, where)
        elif name.endswith(".jsonl"):
            la, lb = _load_json_lines(pa), _load_json_lines(pb)
            _json_differences(strip_wall_clock(la), strip_wall_clock(lb), where, out)
        elif name.endswith(".json"):
            ja, jb = json.loads(pa.read_text()), json.loads(pb.read_text())
            _json_differences(strip_wall_clock(ja), strip_wall_clock(jb), where, out)
        elif name.endswith((".tif", ".tiff")):
            out += tiff_differences(pa, pb, where)
        elif name.endswith(".zarr"):
            out += zarr_differences(pa, pb, where)
        elif pa.read_bytes() != pb.read_bytes():
            out.append(f"{where}: bytes differ")
    return out


def run_cli(args: Sequence[str], *, subprocess_run: bool = True, timeout_s: float = 600) -> str:
    """Run ``ekstretch ARGS`` and return its stdout; raises if it fails.

    In a subprocess by default (a fresh interpreter with this checkout's ``src`` first on the
    path and a random string-hash seed); ``subprocess_run=False`` uses click's runner in this
    process (faster, but blind to per-process effects)."""
    if not subprocess_run:
        from click.testing import CliRunner

        from ekstretch.cli import main

        res = CliRunner().invoke(main, list(args), catch_exceptions=False)
        if res.exit_code != 0:
            raise AssertionError(f"ekstretch {' '.join(args)} → exit {res.exit_code}\n"
                                 f"{res.output}")
        return res.output
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(SRC), *filter(None, [env.get("PYTHONPATH")])])
    env["PYTHONHASHSEED"] = "random"
    proc = subprocess.run(
        [sys.executable, "-c", "from ekstretch.cli import main; main()", *args],
        capture_output=True, text=True, env=env, timeout=timeout_s, check=False,
    )
    if proc.returncode != 0:
        raise AssertionError(f"ekstretch {' '.join(args)} → exit {proc.returncode}\n"
                             f"{proc.stdout}\n{proc.stderr}")
    return proc.stdout


def run_cli_twice(args: Sequence[str], folder: str | Path, *, out_option: str = "--out",
                  subprocess_run: bool = True) -> tuple[Path, Path]:
    """Run ``ekstretch ARGS OUT_OPTION folder/a`` and then ``… folder/b``; returns (a, b).

    For commands that write a single file rather than a folder, pass ``out_option`` and
    compare the two files' folders."""
    folder = Path(folder)
    runs = (folder / "a", folder / "b")
    for out in runs:
        run_cli([*args, out_option, str(out)], subprocess_run=subprocess_run)
    return runs


def assert_same_datasets(a: str | Path, b: str | Path) -> None:
    """Fail with the list of differences if the two run folders differ."""
    diffs = dataset_differences(a, b)
    assert not diffs, "runs differ:\n  " + "\n  ".join(diffs[:40])


# ============================================================================ the comparer
def _write_table(path: Path, **cols: Any) -> None:
    import pyarrow as pa

    pq.write_table(pa.table(cols), path)


def test_dataset_differences_finds_one_flipped_bit_and_ignores_wall_clock(tmp_path):
    """The comparer itself: equal folders → []; one ulp in a float column, one pixel, an
    extra file and a changed JSON value are all reported; wall-clock keys are not."""
    import tifffile

    from ekstretch.data.zarr_video import write_zarr_video

    rng = np.random.default_rng(0)
    x = rng.normal(size=50)
    video = rng.integers(0, 4000, size=(3, 8, 8), dtype=np.uint16)
    for name, wall in (("a", 1.5), ("b", 7.25)):
        d = tmp_path / name
        (d / "molecules" / "mol_00001").mkdir(parents=True)
        _write_table(d / "molecules.parquet", x_um=x, frame=np.arange(50), processing_us=x * wall)
        tifffile.imwrite(d / "molecules" / "mol_00001" / "video.ome.tif", video)
        write_zarr_video(d / "molecules" / "mol_00001" / "video.ome.zarr", video, 0.2, 0.1)
        (d / "summary.json").write_text(json.dumps(
            {"molecules": 3, "wall_s": wall, "stats": {"start_time": str(wall), "f": 0.1},
             "loop_overhead_us": [wall], "mean_processing_us": wall,
             "control_path_p999_ms": wall}))
        (d / "events.jsonl").write_text(
            json.dumps({"event": "a", "t_s": 0.5, "wall_time_iso": str(wall)}) + "\n")
    assert dataset_differences(tmp_path / "a", tmp_path / "b") == []

    b = tmp_path / "b"
    _write_table(b / "molecules.parquet", x_um=np.nextafter(x, np.inf), frame=np.arange(50),
                 processing_us=x)
    v2 = video.copy()
    v2[1, 2, 3] += 1
    tifffile.imwrite(b / "molecules" / "mol_00001" / "video.ome.tif", v2)
    v3 = video.copy()
    v3[2, 7, 7] -= 1
    write_zarr_video(b / "molecules" / "mol_00001" / "video.ome.zarr", v3, 0.2, 0.1)
    (b / "summary.json").write_text(json.dumps(
        {"molecules": 3, "wall_s": 0.0, "stats": {"f": 0.1 + 1e-17 + 2e-17}}))
    (b / "extra.txt").write_text("x")
    diffs = dataset_differences(tmp_path / "a", b)
    text = "\n".join(diffs)
    assert "molecules.parquet:x_um: 50 of 50 values differ" in text
    assert "video.ome.tif: 1 of 192 pixels differ" in text
    assert "video.ome.zarr: 1 of 192 pixels differ" in text
    assert "extra.txt: only in" in text
    assert "summary.json.stats.f" in text
    assert "processing_us" not in text and "wall_s" not in text
    assert len(diffs) == 5


# ============================================================================ the runs
@pytest.fixture(scope="module")
def numba_warm():
    """Compile/load the twin's kernels once in this process (the in-process runs share it)."""
    from ekstretch.config import load_settings
    from ekstretch.physics.microscope import SimulatedMicroscope

    mic = SimulatedMicroscope(load_settings("bead190", overrides={"seed": 1}), inflow=False)
    mic.add_object(0.0, 0.0)
    mic.next_frame()


def test_simulate_here_and_in_a_fresh_process_gives_identical_output(tmp_path, numba_warm):
    """``ekstretch simulate`` (no feedback: the twin alone) in this process and in a fresh
    one (other string hashes, other addresses): the same stack, truth and summary."""
    args = ["simulate", "--preset", "t4", "--duration", "1", "--seed", "5", "--place", "2",
            "--roi", "256", "--out"]
    run_cli([*args, str(tmp_path / "a")], subprocess_run=False)
    run_cli([*args, str(tmp_path / "b")])
    assert_same_datasets(tmp_path / "a", tmp_path / "b")


def test_calibration_twice_gives_identical_records(numba_warm):
    """The twin's calibration (streak + velocimetry) twice in one process: every field
    bit for bit, the wall-clock timestamp aside. Before the track labels were made
    canonical the velocimetry differed at ~1e-9 from run to run."""
    import dataclasses

    from ekstretch.config import load_settings
    from ekstretch.protocols.backend import make_instrument
    from ekstretch.protocols.calibrate import CalibrationPlan, run_calibration, tracer_settings_for

    settings = tracer_settings_for(load_settings("t4", overrides={"seed": 2}))
    plan = CalibrationPlan(fill_s=0.5, streak_s=0.5, movie_s=1.5, step_s=1.0, roi_px=300,
                           min_tracks=5, max_sigma_um=50.0)
    records = []
    for _ in range(2):
        ins = make_instrument(settings, "sim")
        try:
            cal = run_calibration(ins.camera, ins.output, ins.clock, settings, plan=plan)
        finally:
            ins.close()
        records.append(strip_wall_clock(json.loads(json.dumps(
            dataclasses.asdict(cal), default=list))))
    out: list[str] = []
    _json_differences(records[0], records[1], "calibration", out)
    assert out == []
    assert records[0]["n_tracks"] >= 5


def _dense_brownian_detections(seed: int, n: int = 100, frames: int = 15,
                               step_px: float = 6.0, half_px: float = 150.0):
    """Centroids of n Brownian particles in a square, dense enough (mean spacing ≈ 2 search
    ranges) that trackpy has to resolve subnetworks; particles that leave are replaced."""
    import pandas as pd

    rng = np.random.default_rng(seed)
    pos = rng.uniform(-half_px, half_px, (n, 2))
    rows = []
    for f in range(frames):
        rows.append(pd.DataFrame({"x": pos[:, 0], "y": pos[:, 1], "frame": f}))
        pos = pos + rng.normal(0.0, step_px, pos.shape)
        out = np.abs(pos).max(axis=1) > half_px
        pos[out] = rng.uniform(-half_px, half_px, (int(out.sum()), 2))
    return pd.concat(rows, ignore_index=True)


def test_link_tracks_labels_are_the_same_every_time():
    """trackpy numbers new tracks in the iteration order of sets of address-hashed objects,
    so repeated linking of the same detections gave the same tracks under other numbers
    (which then ordered the flow fit's float sums). The labels must be 0, 1, … in the order
    of each track's first detection, and identical on every call."""
    from ekstretch.tracking.calibration import link_tracks

    det = _dense_brownian_detections(seed=7)
    runs = [link_tracks(det, 15.0, min_length=1) for _ in range(3)]
    for r in runs[1:]:
        assert r.equals(runs[0])
    tr = runs[0]
    assert tr["particle"].nunique() > 100  # replacements start tracks: many labels to order
    # recover each row's position in the input to check the numbering against first rows
    key = {(x, y, f): i for i, (x, y, f) in enumerate(zip(det.x, det.y, det.frame, strict=True))}
    first_row = (tr.assign(row=[key[(x, y, f)] for x, y, f in zip(tr.x, tr.y, tr.frame,
                                                                   strict=True)])
                 .groupby("particle")["row"].min())
    assert (first_row.index.to_numpy() == np.arange(len(first_row))).all()
    assert (np.diff(first_row.to_numpy()) > 0).all()


# ============================================================================ every run kind
@pytest.fixture(scope="module")
def cal_files(tmp_path_factory):
    """Truth calibrations (no calibration run: the runs compared are the experiments)."""
    from ekstretch.protocols.calibrate import write_truth_calibration

    d = tmp_path_factory.mktemp("cal")
    return {"bead190": write_truth_calibration(d / "b.json", "bead190", seed=4),
            "t4": write_truth_calibration(d / "t.json", "t4", seed=3),
            "sort": write_truth_calibration(d / "s.json", "t4", seed=5,
                                            sample={"mixture": {"lambda": 1.0, "t4": 1.0}})}


@pytest.mark.parametrize("kind", ["trap", "sweep", pytest.param("stretch", marks=pytest.mark.slow),
                                  pytest.param("sort", marks=pytest.mark.slow)])
def test_every_run_kind_twice_gives_the_same_dataset(kind, cal_files, tmp_path):
    """trap, sweep, stretch and sort, each run twice with the same seed: the same events,
    frame records, molecule tables, trajectories and video pixels (wall-clock fields aside)."""
    args = {
        "trap": ["trap", "--object", "bead190", "--duration", "8s", "--seed", "4",
                 "--calibration", str(cal_files["bead190"])],
        "sweep": ["sweep", "--object", "bead190", "--gains", "3,6", "--duration", "4s",
                  "--seed", "4", "--calibration", str(cal_files["bead190"])],
        "stretch": ["stretch", "--preset", "t4", "--duration", "100s", "--equilibrate", "2",
                    "--seed", "3", "--calibration", str(cal_files["t4"])],
        "sort": ["sort", "--mixture", "lambda:t4=1:1", "--duration", "100s", "--seed", "5",
                 "--calibration", str(cal_files["sort"])],
    }[kind]
    a, b = run_cli_twice(args, tmp_path, subprocess_run=kind == "stretch")
    assert_same_datasets(a, b)
    if kind in ("stretch", "sort"):
        assert (a / "molecules.parquet").exists()
        # the twin's truth recorded at run time is part of the compared dataset
        assert list(a.glob("molecules/mol_*/truth_chain.parquet"))
