"""The dataset writer: a sink that turns a run's documents into one crash-safe folder layout.

Every run kind (trap, sweep, calibrate, tune, stretch, sort) writes::

    DIR/run.json              the start document of the first session (+ ``sessions``)
    DIR/events.jsonl          every document but frames, one JSON line each, fsync'd in batches
                              (start/molecule_end/stop at once); a torn last line is repaired
    DIR/frames/part-NNNNN.parquet   the per-frame records of a running session in chunks of
                              ≤ 0.5 s (written whole, then renamed: a kill loses at most the
                              chunk being filled)
    DIR/frames/frames-AAAAA-BBBBB.parquet   the chunks A…B compacted into one file when the
                              session closes (zstd, strings dictionary-encoded); see
                              :func:`compact_frames` and :func:`frame_files`
    DIR/molecules.parquet     one row per finished molecule (stretch, sort)
    DIR/molecules/mol_NNNNN/  video.ome.zarr (OME-Zarr, one compressed chunk per frame, 32 per
                              shard file, written as the frames arrive) + trajectory.parquet of
                              each recorded molecule
                              (+ truth_chain.parquet on the twin: the true chain of each frame)

A molecule is journalled first (its ``molecule_end`` line, fsync'd, after its files are complete)
and tabled second (molecules.parquet rewritten atomically), so a kill between the two loses
nothing: the reader rebuilds the table from the journal. It runs on its own thread
(:class:`~ekstretch.engine.sinks.SinkRunner`), never on the control path.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ekstretch.data.zarr_video import VIDEO_NAME, ZarrVideoWriter, repair_video
from ekstretch.engine.documents import FRAME_COLUMNS, serialisable
from ekstretch.engine.sinks import checkpoint

MOLECULE_COLUMNS: dict[str, tuple[str, str | None]] = {
    "molecule_id": ("int64", None),
    "t_start_s": ("float64", "s"),
    "t_end_s": ("float64", "s"),
    "max_extension_um": ("float64", "um"),
    "extension_time_s": ("float64", "s"),
    "intensity_adu": ("float64", "ADU"),
    "outcome": ("str", None),
    "flags": ("str", None),
    "n_frames": ("int64", None),
}
"""Contract columns of molecules.parquet (protocols may add more after them)."""

TRUTH_CHAIN = "truth_chain.parquet"
"""Twin runs: per recorded frame the true chain of the frame's ``true_id`` (the simulated
object nearest the measurement) at the end of the exposure — one row per bead: ``frame``,
``object_id``, ``contour_um``, ``bead`` (contour order), ``x_um``, ``y_um`` (relative to the true
stagnation point). Frames whose ``true_id`` is not a DNA chain (nothing tracked, a bead) have no
rows. Conformation labels are derived from it (:mod:`ekstretch.conformations.truth`)."""

TRAJECTORY_COLUMNS = ("t_s", "frame", "state", "x_um", "y_um", "extension_um",
                      "intensity_adu", "V1_V", "V2_V", "roi_x0_px", "roi_y0_px", "found",
                      "track_status", "true_id", "true_x_um", "true_y_um", "true_extension_um")
"""Columns of a molecule's trajectory.parquet (a subset of the frame records)."""

UNITS: dict[str, str] = {k: u for k, (_, u) in {**FRAME_COLUMNS, **MOLECULE_COLUMNS}.items()
                         if u}


def unit_of(column: str) -> str | None:
    """The unit of a column (from the tables or from its name's suffix)."""
    if column in UNITS:
        return UNITS[column]
    for suffix, unit in (("_um", "um"), ("_s", "s"), ("_V", "V"), ("_adu", "ADU"),
                         ("_px", "px"), ("_us", "us"), ("_ms", "ms"), ("_hz", "Hz"),
                         ("_V_per_um", "V/um"), ("_um2_per_s", "um^2/s"),
                         ("_nN_per_m", "nN/m"), ("_per_s", "1/s")):
        if column.endswith(suffix):
            return unit
    return None


def table_with_units(df: pd.DataFrame) -> pa.Table:
    """An Arrow table whose schema metadata gives each column's unit (``units`` JSON)."""
    return _with_units(pa.Table.from_pandas(df, preserve_index=False))


def _with_units(table: pa.Table) -> pa.Table:
    units = {c: u for c in table.column_names if (u := unit_of(c))}
    meta = dict(table.schema.metadata or {})
    meta[b"units"] = json.dumps(units).encode()
    return table.replace_schema_metadata(meta)


PARQUET_OPTIONS: dict[str, Any] = {"compression": "zstd", "use_dictionary": True}
"""How every table of a run folder is written: zstd (≈ 10 % smaller than snappy on the frame
records, as fast), dictionary-encoded columns (the state and status strings repeat)."""


def write_parquet_atomic(df: pd.DataFrame | pa.Table, path: Path) -> None:
    """Parquet with units (a DataFrame's from :func:`table_with_units`), written to a
    temporary name, fsync'd, then renamed."""
    tmp = path.with_name(path.name + ".tmp")
    table = df if isinstance(df, pa.Table) else table_with_units(df)
    pq.write_table(table, tmp, **PARQUET_OPTIONS)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    tmp.replace(path)


# ---------------------------------------------------------------- per-frame record files
def _frame_range(path: Path) -> tuple[int, int] | None:
    """The chunk numbers a frame-record file holds: ``part-N`` → (N, N), ``frames-A-B`` →
    (A, B); None for any other name."""
    parts = path.name.removesuffix(".parquet").split("-")
    try:
        if parts[0] == "part" and len(parts) == 2:
            return int(parts[1]), int(parts[1])
        if parts[0] == "frames" and len(parts) == 3:
            return int(parts[1]), int(parts[2])
    except ValueError:
        return None
    return None


def frame_files(folder: Path) -> list[Path]:
    """The frame-record files of ``DIR/frames`` to read, in order.

    A file whose chunks another file also holds is left out (a chunk compacted but not yet
    removed when the run was killed, or an older compacted file merged into a newer one), so
    parts only, the compacted file only, and both give the same records."""
    ranged = [(r, p) for p in folder.glob("*.parquet") if (r := _frame_range(p)) is not None]

    def covered(r: tuple[int, int], p: Path) -> bool:
        return any(q != p and o[0] <= r[0] and r[1] <= o[1]
                   and (o != r or (p.name.startswith("part-") and q.name.startswith("frames-")))
                   for o, q in ranged)

    return [p for r, p in sorted(ranged, key=lambda rp: rp[0]) if not covered(r, p)]


def compact_frames(folder: Path) -> Path | None:
    """Merge every frame-record file of ``folder`` into one ``frames-A-B.parquet``.

    Crash-safe: the merged table is written under a temporary name, fsync'd, renamed and the
    folder fsync'd before the files it covers are removed; :func:`frame_files` reads any state
    a kill leaves. Nothing is merged (and nothing removed) when a file cannot be read — its
    records stay where they are — or when there is one file already. Returns the file."""
    for tmp in folder.glob("*.tmp"):
        tmp.unlink()
    files = frame_files(folder)
    ranges = [_frame_range(p) for p in files]
    if len(files) < 2 and not any(p.name.startswith("part-") for p in files):
        return None
    try:
        # one thread, no pre-buffering: ≈ 1 ms of CPU per small chunk (read_table: ≈ 2.5)
        tables = [pq.ParquetFile(p, pre_buffer=False).read(use_threads=False) for p in files]
    except Exception:  # noqa: BLE001 - a damaged chunk: keep the chunks as they are
        return None
    first = min(r[0] for r in ranges if r is not None)
    last = max(r[1] for r in ranges if r is not None)
    out = folder / f"frames-{first:05d}-{last:05d}.parquet"
    units: dict[str, str] = {}
    for t in tables:
        units.update(json.loads((t.schema.metadata or {}).get(b"units", b"{}")))
    same = all(t.schema.equals(tables[0].schema, check_metadata=False) for t in tables)
    meta = dict(tables[0].schema.metadata or {}) if same else {}  # pandas' only if it fits all
    meta[b"units"] = json.dumps(units).encode()
    table = pa.concat_tables([t.replace_schema_metadata(None) for t in tables],
                             promote_options="permissive").replace_schema_metadata(meta)
    tmp = out.with_name(out.name + ".tmp")
    pq.write_table(table, tmp, row_group_size=1 << 16, **PARQUET_OPTIONS)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    tmp.replace(out)
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    for p in folder.glob("*.parquet"):
        r = _frame_range(p)
        if p != out and r is not None and first <= r[0] and r[1] <= last:
            p.unlink()
    return out


def write_text_atomic(path: Path, text: str) -> None:
    """Text written to a temporary name, fsync'd, then renamed."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)


def repair_log(path: Path) -> int:
    """Cut a torn last line off a JSON-lines log (a kill mid-write); returns bytes removed."""
    if not path.exists():
        return 0
    with open(path, "rb+") as fh:
        data = fh.read()
        if not data or data.endswith(b"\n"):
            return 0
        keep = data.rfind(b"\n") + 1
        fh.truncate(keep)
        return len(data) - keep


class MoleculeRecording:
    """Frames and records of the molecule being recorded: each frame is compressed and written
    as the next chunk of its OME-Zarr video as it arrives (:mod:`ekstretch.data.zarr_video`)."""

    def __init__(self, molecule_id: int, folder: Path, shape: tuple[int, int], pixel_um: float,
                 frame_s: float) -> None:
        self.molecule_id, self.folder, self.shape = molecule_id, folder, shape
        self.pixel_um, self.frame_s = pixel_um, frame_s
        self.rows: list[dict[str, Any]] = []
        self.truth: list[tuple[int, int, float, np.ndarray]] = []
        self.n_frames = 0
        folder.mkdir(parents=True, exist_ok=True)
        self._video: ZarrVideoWriter | None = ZarrVideoWriter(
            folder / VIDEO_NAME, shape, pixel_um, frame_s)

    def add(self, image: np.ndarray, row: dict[str, Any], truth: Any = None) -> None:
        """Append one frame (cropped/padded to the recording's shape) and its record; on the
        twin (``truth``: the frame's :class:`~ekstretch.physics.scene.FrameTruth`) also the
        true chain of the record's ``true_id``."""
        assert self._video is not None, "add() after finish() or abandon()"
        h, w = self.shape
        if image.shape == (h, w) and image.dtype == np.uint16:
            self._video.add(image)
        else:
            img = np.zeros((h, w), np.uint16)
            ih, iw = min(h, image.shape[0]), min(w, image.shape[1])
            img[:ih, :iw] = image[:ih, :iw]
            self._video.add(img)
        self.rows.append(row)
        self.n_frames += 1
        tid = row.get("true_id")
        if truth is not None and tid is not None and tid >= 0:
            chain = truth.chain_of(int(tid))
            if chain is not None:
                self.truth.append((int(row["frame"]), int(tid), chain[1], chain[0]))

    def finish(self) -> None:
        """Complete the video (its shape covers every frame), write the truth (twin) and then
        trajectory.parquet (last: its presence marks a complete molecule)."""
        if self._video is not None:
            self._video.close()
            self._video = None
        if self.truth:
            checkpoint()
            write_parquet_atomic(truth_chain_table(self.truth), self.folder / TRUTH_CHAIN)
        checkpoint()
        write_parquet_atomic(records_table(self.rows, _coerce_frame, TRAJECTORY_COLUMNS),
                             self.folder / "trajectory.parquet")

    def abandon(self) -> None:
        """Close the video, keeping its frames (an incomplete molecule: no trajectory)."""
        if self._video is not None:
            self._video.close()
            self._video = None


def truth_chain_table(chains: list[tuple[int, int, float, np.ndarray]]) -> pd.DataFrame:
    """The :data:`TRUTH_CHAIN` table of ``(frame, object_id, contour_um, beads (N+1, 2) µm)``
    per frame."""
    n = np.array([len(c[3]) for c in chains])
    xy = np.concatenate([c[3] for c in chains])
    return pd.DataFrame({
        "frame": np.repeat(np.array([c[0] for c in chains], np.int64), n),
        "object_id": np.repeat(np.array([c[1] for c in chains], np.int64), n),
        "contour_um": np.repeat(np.array([c[2] for c in chains], float), n),
        "bead": np.concatenate([np.arange(k, dtype=np.int64) for k in n]),
        "x_um": xy[:, 0], "y_um": xy[:, 1]})


def _coerce_frame(name: str, s: pd.Series) -> pd.Series:
    """A frame-record column as its contract dtype (:data:`FRAME_COLUMNS`)."""
    dtype = FRAME_COLUMNS.get(name, (None,))[0]
    if dtype == "int64":
        return s.astype("int64")
    if dtype == "bool":
        return s.astype(bool)
    if dtype == "str":
        return s.astype(str)
    return s


def _coerce_molecule(name: str, s: pd.Series) -> pd.Series:
    """A molecules.parquet column as its contract dtype (absent integers −1, strings "")."""
    dtype = MOLECULE_COLUMNS.get(name, (None,))[0]
    if dtype == "int64":
        return pd.to_numeric(s, errors="coerce").fillna(-1).astype("int64")
    if dtype == "str":
        return s.fillna("").astype(str)
    return s


def records_table(rows: list[dict[str, Any]], coerce: Callable[[str, pd.Series], pd.Series],
                  columns: Sequence[str] | None = None, first: Sequence[str] = ()
                  ) -> pa.Table:
    """An Arrow table (with units, :func:`table_with_units`) of record dicts, as
    ``pandas.DataFrame.from_records`` would type them (a key missing from a record is NaN),
    each column passed through ``coerce(name, series)``.

    Columns: the keys in order of first appearance, only ``columns`` (in that order) if given,
    and ``first`` always, at the front (absent: all NaN). It is built a column at a time, with
    a :func:`~ekstretch.engine.sinks.checkpoint` between columns: on a sink's thread it then
    never holds the interpreter's lock for long while a frame is on the control path."""
    keys: dict[str, None] = dict.fromkeys(first)
    last: Any = None
    for i, r in enumerate(rows):
        kv = r.keys()
        if kv != last:
            for k in kv:
                if k not in keys:
                    keys[k] = None
            last = kv
        if i % 256 == 255:
            checkpoint()
    names = list(keys) if columns is None else [c for c in columns if c in keys]
    arrays = []
    for name in names:
        s = pd.Series([r.get(name) for r in rows], dtype=None if rows else float)
        arrays.append(pa.Array.from_pandas(coerce(name, s)))
        checkpoint()
    return _with_units(pa.Table.from_arrays(arrays, names=names))


def molecule_table(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """molecules.parquet from rows: contract columns first, integers as integers."""
    return records_table(rows, _coerce_molecule, first=tuple(MOLECULE_COLUMNS)).to_pandas()


class DatasetWriter:
    """The critical sink that writes a run folder (see the module docstring).

    Args:
        root: the run folder (locked by the command; see :mod:`ekstretch.data.runfolder`).
        pixel_um, frame_s: for the molecule videos' metadata.
        molecules: rows already finished (a resumed run).
        chunk_s: a chunk of frame records is written once its frames span this much time of
            the run's clock (``realtime``: a run on wall time) or this much wall time has
            passed since its first frame (the twin, faster than real time), or it holds
            ``chunk_rows`` frames — whichever comes first.
    """

    name = "dataset"
    critical = True

    def __init__(self, root: str | Path, pixel_um: float, frame_s: float,
                 molecules: list[dict[str, Any]] | None = None, chunk_s: float = 0.5,
                 realtime: bool = True, chunk_rows: int = 8192) -> None:
        self.root = Path(root)
        self.pixel_um, self.frame_s = pixel_um, frame_s
        self.chunk_frames = (max(1, int(round(chunk_s / frame_s))) if realtime
                             else int(chunk_rows))
        self.chunk_wall_s = chunk_s
        self._t_first = 0.0
        (self.root / "frames").mkdir(parents=True, exist_ok=True)
        (self.root / "molecules").mkdir(exist_ok=True)
        self._part = 1 + max((r[1] for p in (self.root / "frames").glob("*.parquet")
                              if (r := _frame_range(p)) is not None), default=0)
        repair_log(self.root / "events.jsonl")
        for video in (self.root / "molecules").glob(f"mol_*/{VIDEO_NAME}"):
            if not (video.parent / "trajectory.parquet").exists():  # cut by a kill
                repair_video(video)
        self._log = open(self.root / "events.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._rows: list[dict[str, Any]] = []
        self._molecules = list(molecules or [])
        self._rec: MoleculeRecording | None = None
        self._last_sync = time.monotonic()
        self.frames_written = 0

    # ------------------------------------------------------------------ documents
    def __call__(self, doc: dict[str, Any]) -> None:
        """Consume one document."""
        kind = doc["doc"]
        if kind == "frame":
            self._frame(doc)
            return
        self._write_line(doc, sync=kind in ("start", "molecule_end", "stop"))
        if kind == "start":
            self._start(doc)
        elif kind == "stop":
            self._flush_frames()
            if self._rec is not None:
                self._rec.abandon()
                self._rec = None

    def _start(self, doc: dict[str, Any]) -> None:
        path = self.root / "run.json"
        if path.exists():
            meta = json.loads(path.read_text(encoding="utf-8"))
            meta["sessions"] = int(doc.get("session", meta.get("sessions", 1)))
        else:
            meta = {**serialisable(doc), "sessions": int(doc.get("session", 1))}
        write_text_atomic(path, json.dumps(meta, indent=2, sort_keys=True))

    def _frame(self, doc: dict[str, Any]) -> None:
        row = {k: doc[k] for k in FRAME_COLUMNS if k in doc}
        for k, v in doc.items():  # protocol columns
            if k not in row and k not in _FRAME_SKIP:
                row[k] = v
        if not self._rows:
            self._t_first = time.monotonic()
        self._rows.append(row)
        if doc.get("recording"):
            mid = int(doc["molecule_id"])
            if self._rec is None or self._rec.molecule_id != mid:
                if self._rec is not None:
                    self._rec.abandon()
                img = doc["image"]
                self._rec = MoleculeRecording(
                    mid, self.root / "molecules" / f"mol_{mid:05d}", img.shape, self.pixel_um,
                    self.frame_s)
            checkpoint()
            self._rec.add(doc["image"], row, doc.get("truth"))
        if len(self._rows) >= self.chunk_frames or \
                time.monotonic() - self._t_first >= self.chunk_wall_s:
            self._flush_frames()

    def _flush_frames(self) -> None:
        if not self._rows:
            return
        table = records_table(self._rows, _coerce_frame)
        path = self.root / "frames" / f"part-{self._part:05d}.parquet"
        tmp = path.with_name(path.name + ".tmp")
        pq.write_table(table, tmp, **PARQUET_OPTIONS)
        tmp.replace(path)
        self._part += 1
        self.frames_written += len(self._rows)
        self._rows = []

    def _write_line(self, doc: dict[str, Any], sync: bool) -> None:
        if doc["doc"] == "molecule_end":
            self._finish_molecule(doc)
        self._log.write(json.dumps(serialisable(doc), allow_nan=False) + "\n")
        self._log.flush()
        now = time.monotonic()
        if sync or now - self._last_sync > 0.5:
            os.fsync(self._log.fileno())
            self._last_sync = now
        if doc["doc"] == "molecule_end":
            # journal first (the line above, fsync'd), table second
            self._molecules.append(serialisable(doc["row"]))
            write_parquet_atomic(records_table(self._molecules, _coerce_molecule,
                                               first=tuple(MOLECULE_COLUMNS)),
                                 self.root / "molecules.parquet")

    def _finish_molecule(self, doc: dict[str, Any]) -> None:
        mid = int(doc["molecule_id"])
        if self._rec is not None and self._rec.molecule_id == mid:
            self._rec.finish()
            self._rec = None

    def close(self) -> None:
        """Write what is buffered, close the log, compact the frame records into one file
        (last: if it fails, the chunks stay and read the same)."""
        self._flush_frames()
        if self._rec is not None:
            self._rec.abandon()
            self._rec = None
        if not self._log.closed:
            self._log.flush()
            os.fsync(self._log.fileno())
            self._log.close()
        compact_frames(self.root / "frames")


_FRAME_SKIP = frozenset({"doc", "schema_version", "seq", "image", "measurement", "truth",
                         "recording", "exposure_s"})
