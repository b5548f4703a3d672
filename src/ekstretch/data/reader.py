"""The one reader of run folders (every run kind writes the same layout; see
:mod:`ekstretch.data.writer`).

:func:`open_run` gives a :class:`RunData`: the start document (``meta``), every logged document
(``events``), the per-frame records (``frames``, a DataFrame), the molecules table (rebuilt from
the journal when molecules.parquet is missing, stale or unreadable) and each molecule's folder.
Corrupt or foreign files raise :class:`~ekstretch.data.runfolder.RunFolderError` naming the file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow.parquet as pq

from ekstretch.data.runfolder import RunFolderError, read_json
from ekstretch.data.writer import frame_files, molecule_table


def read_events(path: Path) -> tuple[list[dict[str, Any]], int]:
    """The documents of an events.jsonl and the number of unreadable lines skipped (a torn
    last line after a kill, or damage)."""
    docs: list[dict[str, Any]] = []
    bad = 0
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return docs, 0
    for line in raw.split(b"\n"):
        if not line.strip():
            continue
        try:
            d = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            bad += 1
            continue
        if isinstance(d, dict) and "doc" in d:
            docs.append(d)
        else:
            bad += 1
    return docs, bad


def read_parquet(path: Path) -> pd.DataFrame:
    """A Parquet table, or RunFolderError naming the file."""
    try:
        return pq.read_table(path).to_pandas()
    except FileNotFoundError:
        raise RunFolderError(f"{path} is missing") from None
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many kinds for a corrupt file
        why = " ".join(str(exc).split())
        raise RunFolderError(f"{path} is not a readable Parquet file ({why})") from None


def table_records(df: pd.DataFrame) -> list[dict[str, Any]]:
    """The rows of a table as dicts keyed by column name (``[]`` for an empty table)."""
    if not len(df):
        return []
    return [{str(k): v for k, v in r.items()} for r in df.to_dict("records")]


def parquet_units(path: Path) -> dict[str, str]:
    """The ``units`` of a Parquet file written by ekstretch (column → unit)."""
    meta = pq.read_schema(path).metadata or {}
    return json.loads(meta.get(b"units", b"{}"))


@dataclass
class RunData:
    """A run folder, read."""

    root: Path
    meta: dict[str, Any]
    events: list[dict[str, Any]]
    frames: pd.DataFrame
    molecules: pd.DataFrame
    skipped_lines: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def run_kind(self) -> str:
        """'trap', 'sweep', 'calibrate', 'tune', 'stretch' or 'sort'."""
        return str(self.meta.get("run_kind", "unknown"))

    @property
    def settings(self) -> dict[str, Any]:
        """The run's settings (as stored)."""
        return self.meta.get("settings") or {}

    @property
    def stop(self) -> dict[str, Any] | None:
        """The last stop document, or None (still running, or killed)."""
        stops = [d for d in self.events if d["doc"] == "stop"]
        return stops[-1] if stops else None

    def of_kind(self, kind: str, name: str | None = None) -> list[dict[str, Any]]:
        """Logged documents of one kind (``event`` documents by ``name`` too)."""
        return [d for d in self.events if d["doc"] == kind
                and (name is None or d.get("name") == name)]

    def molecule_folder(self, molecule_id: int) -> Path:
        """The folder of a molecule's video and trajectory."""
        return self.root / "molecules" / f"mol_{int(molecule_id):05d}"

    def trajectory(self, molecule_id: int) -> pd.DataFrame:
        """A molecule's trajectory.parquet."""
        return read_parquet(self.molecule_folder(molecule_id) / "trajectory.parquet")


def read_frames(root: Path, notes: list[str] | None = None) -> pd.DataFrame:
    """All per-frame records of a run (chunks and compacted files in order,
    :func:`~ekstretch.data.writer.frame_files`). A damaged chunk is left out and named in
    ``notes`` (its ≤ 0.5 s of records are lost, the rest of the run is not)."""
    parts = frame_files(root / "frames")
    tables = []
    for p in parts:
        try:
            tables.append(read_parquet(p))
        except RunFolderError as exc:
            if notes is None:
                raise
            notes.append(f"{exc}; its frame records are left out")
    if not tables:
        return pd.DataFrame()
    return pd.concat(tables, ignore_index=True)


def open_run(root: str | Path, frames: bool = True) -> RunData:
    """Read a run folder (``frames=False`` skips the per-frame records)."""
    root = Path(root)
    if not root.is_dir():
        raise RunFolderError(f"{root} is not a folder")
    meta = read_json(root / "run.json")
    if "run_kind" not in meta or "settings" not in meta:
        raise RunFolderError(f"{root}/run.json is not an ekstretch run (no run_kind/settings)")
    events, bad = read_events(root / "events.jsonl")
    notes = [f"{bad} unreadable line(s) in events.jsonl skipped"] if bad else []
    journal = [d["row"] for d in events if d["doc"] == "molecule_end"]
    mp = root / "molecules.parquet"
    mols: pd.DataFrame | None = None
    if mp.exists():
        try:
            mols = read_parquet(mp)
        except RunFolderError as exc:
            notes.append(f"{exc}; molecules rebuilt from the journal (events.jsonl)")
    if mols is None or len(mols) < len(journal):
        mols = molecule_table(journal) if journal else pd.DataFrame()
    table = read_frames(root, notes) if frames else pd.DataFrame()
    return RunData(root, meta, events, table, mols, bad, notes)
