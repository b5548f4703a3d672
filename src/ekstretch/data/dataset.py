"""The experiment dataset: one folder per run, readable without ekstretch.

Layout::

    DIR/run.json                  settings, calibration, software version, seed, start time
    DIR/events.jsonl              append-only event log (one JSON object per line, fsync'd)
    DIR/molecules.parquet         one row per molecule (rewritten atomically after each)
    DIR/molecules/mol_00001/video.ome.tif        the recorded stretch (OME-TIFF, TYX)
    DIR/molecules/mol_00001/trajectory.parquet   per-frame records of that molecule
    DIR/summary.json              written at the end of each session

A molecule is *complete* once its trajectory.parquet exists. While it records, its frames
stream into ``frames.partial`` (raw uint16); on completion they become the OME-TIFF and the raw
file is removed. A SIGKILL therefore loses at most the molecule in progress; ``resume`` marks
it ``incomplete`` (its partial frames are kept) and continues the ids after the last one.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ekstretch.data.video import write_ome_tiff

MOLECULE_COLUMNS = (
    "molecule_id", "t_start_s", "t_end_s", "max_extension_um", "extension_time_s",
    "intensity", "outcome", "flags",
)
"""Contract columns of molecules.parquet (more may follow them)."""


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)


def _atomic_parquet(df: pd.DataFrame, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    df.to_parquet(tmp, index=False)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    tmp.replace(path)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "__dict__"):
        return {k: v for k, v in vars(o).items() if not k.startswith("_")}
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class DatasetError(RuntimeError):
    """The folder is not a usable dataset (missing, foreign or already complete)."""


@dataclass
class MoleculeRecording:
    """Frames and records of the molecule being recorded."""

    molecule_id: int
    folder: Path
    shape: tuple[int, int]
    pixel_um: float
    frame_s: float
    rows: list[dict[str, Any]] = field(default_factory=list)
    n_frames: int = 0

    def __post_init__(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        self._raw = open(self.folder / "frames.partial", "wb")  # noqa: SIM115 - kept open

    def add(self, image: np.ndarray, row: dict[str, Any]) -> None:
        """Append one frame (cropped/padded to the recording's shape) and its record."""
        h, w = self.shape
        img = np.zeros((h, w), np.uint16)
        ih, iw = min(h, image.shape[0]), min(w, image.shape[1])
        img[:ih, :iw] = image[:ih, :iw]
        self._raw.write(img.tobytes())
        self.rows.append(row)
        self.n_frames += 1

    def finish(self) -> pd.DataFrame:
        """Write video.ome.tif and trajectory.parquet; remove the raw partial file."""
        self._raw.close()
        raw = self.folder / "frames.partial"
        h, w = self.shape
        if self.n_frames:
            mm = np.memmap(raw, dtype=np.uint16, mode="r", shape=(self.n_frames, h, w))
            write_ome_tiff(self.folder / "video.ome.tif", (mm[i] for i in range(self.n_frames)),
                           self.n_frames, (h, w), self.pixel_um, self.frame_s)
            del mm
        traj = pd.DataFrame(self.rows)
        _atomic_parquet(traj, self.folder / "trajectory.parquet")
        raw.unlink(missing_ok=True)
        return traj

    def abandon(self) -> None:
        """Close the raw file, keeping it (an incomplete molecule)."""
        if not self._raw.closed:
            self._raw.close()


class RunDataset:
    """Writer (and resumer) of a run folder."""

    def __init__(self, root: Path, meta: dict[str, Any], molecules: pd.DataFrame) -> None:
        self.root = root
        self.meta = meta
        self._molecules = molecules
        self._events = open(root / "events.jsonl", "a")  # noqa: SIM115 - append log
        (root / "molecules").mkdir(exist_ok=True)

    # ------------------------------------------------------------------ open
    @classmethod
    def create(cls, root: str | Path, meta: dict[str, Any]) -> RunDataset:
        """A new run folder (refuses one that already holds a run)."""
        root = Path(root)
        if (root / "run.json").exists():
            raise DatasetError(f"{root} already holds a run (run.json); use --resume {root}")
        root.mkdir(parents=True, exist_ok=True)
        meta = {**meta, "start_time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "sessions": 1}
        _atomic_write_text(root / "run.json", json.dumps(meta, indent=2, default=_json_default))
        ds = cls(root, meta, pd.DataFrame(columns=list(MOLECULE_COLUMNS)))
        ds.log("run_started", t_s=0.0)
        return ds

    @classmethod
    def resume(cls, root: str | Path) -> RunDataset:
        """Reopen a run: molecules without a trajectory become ``incomplete`` rows."""
        root = Path(root)
        try:
            meta = json.loads((root / "run.json").read_text())
        except FileNotFoundError:
            raise DatasetError(f"{root} holds no run (run.json missing)") from None
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{root}/run.json is not valid JSON: {exc}") from None
        mp = root / "molecules.parquet"
        mols = pd.read_parquet(mp) if mp.exists() else pd.DataFrame(
            columns=list(MOLECULE_COLUMNS))
        known = set(int(i) for i in mols["molecule_id"]) if len(mols) else set()
        extra = []
        for folder in sorted((root / "molecules").glob("mol_*")):
            mid = int(folder.name.split("_")[1])
            if mid in known or (folder / "trajectory.parquet").exists():
                continue
            extra.append({"molecule_id": mid, "t_start_s": np.nan, "t_end_s": np.nan,
                          "max_extension_um": np.nan, "extension_time_s": np.nan,
                          "intensity": np.nan, "outcome": "incomplete",
                          "flags": "incomplete"})
        if extra:
            mols = pd.concat([mols, pd.DataFrame(extra)], ignore_index=True)
        meta["sessions"] = int(meta.get("sessions", 1)) + 1
        _atomic_write_text(root / "run.json", json.dumps(meta, indent=2, default=_json_default))
        ds = cls(root, meta, mols)
        ds._write_molecules()
        ds.log("run_resumed", t_s=ds.elapsed_s, incomplete=[e["molecule_id"] for e in extra])
        return ds

    # ------------------------------------------------------------------ state
    @property
    def molecules(self) -> pd.DataFrame:
        """The molecules table so far (a copy)."""
        return self._molecules.copy()

    @property
    def next_molecule_id(self) -> int:
        """The id the next molecule gets (ids continue across sessions)."""
        ids = [int(i) for i in self._molecules["molecule_id"]] if len(self._molecules) else []
        folders = [int(f.name.split("_")[1]) for f in (self.root / "molecules").glob("mol_*")]
        return max(ids + folders, default=0) + 1

    @property
    def elapsed_s(self) -> float:
        """Experiment time already run in earlier sessions (from the event log), s."""
        t = 0.0
        try:
            with open(self.root / "events.jsonl") as fh:
                for line in fh:
                    try:
                        t = max(t, float(json.loads(line).get("t_s", 0.0)))
                    except (json.JSONDecodeError, TypeError, ValueError):
                        continue  # a line cut by a kill
        except FileNotFoundError:
            pass
        return t

    # ------------------------------------------------------------------ writing
    def log(self, kind: str, **data: Any) -> None:
        """Append one event and force it to disk."""
        self._events.write(json.dumps({"event": kind, **data}, default=_json_default) + "\n")
        self._events.flush()
        os.fsync(self._events.fileno())

    def start_molecule(self, molecule_id: int, shape: tuple[int, int], pixel_um: float,
                       frame_s: float) -> MoleculeRecording:
        """Begin recording a molecule's video and trajectory."""
        folder = self.root / "molecules" / f"mol_{molecule_id:05d}"
        return MoleculeRecording(molecule_id, folder, shape, pixel_um, frame_s)

    def finish_molecule(self, rec: MoleculeRecording, row: dict[str, Any]) -> None:
        """Complete a molecule: its files, then its row in molecules.parquet."""
        rec.finish()
        self._molecules = pd.concat([self._molecules, pd.DataFrame([row])], ignore_index=True)
        self._write_molecules()

    def update_flags(self, flags: dict[int, str]) -> None:
        """Replace the flags of molecules by id (e.g. after a run-wide re-evaluation)."""
        if not len(self._molecules):
            return
        ids = self._molecules["molecule_id"].astype(int)
        self._molecules["flags"] = [flags.get(int(i), f) for i, f in
                                    zip(ids, self._molecules["flags"], strict=True)]
        self._write_molecules()

    def _write_molecules(self) -> None:
        df = self._molecules
        cols = list(MOLECULE_COLUMNS) + [c for c in df.columns if c not in MOLECULE_COLUMNS]
        df = df.reindex(columns=cols)
        df["molecule_id"] = df["molecule_id"].astype("int64")
        _atomic_parquet(df, self.root / "molecules.parquet")

    def write_summary(self, summary: dict[str, Any]) -> None:
        """summary.json (atomic)."""
        _atomic_write_text(self.root / "summary.json",
                           json.dumps(summary, indent=2, sort_keys=True, default=_json_default))

    def close(self) -> None:
        """Close the event log."""
        if not self._events.closed:
            self._events.close()
