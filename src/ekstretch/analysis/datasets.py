"""Load anything the analysis can work on: an ekstretch run folder or a plain trajectory table.

Kinds (:func:`detect_kind`):

* run folders — every experiment command writes one layout (:mod:`ekstretch.data.writer`,
  read by :func:`ekstretch.data.reader.open_run`); its ``run_kind`` decides the loader:
  ``trap`` (the ``hold`` frames are the trapped part), ``sweep`` (one segment per gain and
  timing), ``stretch`` and ``sort`` (``molecules.parquet``, ``molecules/mol_NNNNN/``);
* ``table`` — a CSV/TSV/Parquet file with columns ``t_s, x_um[, y_um]`` from any setup
  (``t_s`` may be missing when the frame time is given). A ``phase`` column, if present, selects
  the ``hold`` rows; ``frame`` (integer frame numbers) marks lost frames.

Trajectories are put on a regular frame grid (:class:`Trajectory`): lost frames become NaN
samples so the lag structure needed by autocorrelations and spectra is kept. Units follow
``DESIGN.md``: µm, s; the frame time and exposure are in s here (the CLI takes ms).

Errors are :class:`AnalysisInputError` (a ``ValueError``) with a message naming the file and
what is missing. This module does I/O only; the numbers are in
:mod:`ekstretch.analysis.summary`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import pandas as pd

__all__ = [
    "AnalysisInputError",
    "Dataset",
    "DatasetKind",
    "MoleculeData",
    "StretchDataset",
    "SweepDataset",
    "TableDataset",
    "TrapDataset",
    "Trajectory",
    "detect_kind",
    "load_dataset",
    "read_table",
    "regular_trajectory",
]

FloatArray = npt.NDArray[np.float64]
DatasetKind = Literal["trap", "sweep", "stretch", "table"]
TABLE_SUFFIXES = (".csv", ".tsv", ".txt", ".parquet", ".pq")
_IRREGULAR_TOLERANCE = 0.05  # relative spread of frame intervals still called regular


class AnalysisInputError(ValueError):
    """Input that cannot be analysed (unknown layout, missing file or column, bad timing)."""


# ---------------------------------------------------------------------------------------------
# Trajectories on a regular frame grid
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Positions sampled every ``frame_s`` (NaN where the object was not localised or the
    frame was lost).

    Attributes:
        t_s: sample times (s), ``t_s[0] + k·frame_s``.
        x_um, y_um: positions (µm); ``y_um`` is all-NaN when the source has no y.
        frame_s: frame interval (s).
        n_lost: frames inserted as NaN because they were missing from the source.
    """

    t_s: FloatArray
    x_um: FloatArray
    y_um: FloatArray
    frame_s: float
    n_lost: int = 0

    @property
    def has_y(self) -> bool:
        """Whether any y sample is finite."""
        return bool(np.isfinite(self.y_um).any())

    @property
    def duration_s(self) -> float:
        """Span of the grid (s)."""
        return float(self.t_s[-1] - self.t_s[0]) if self.t_s.size else 0.0


def _frame_interval(t: FloatArray, source: str) -> float:
    dt = np.diff(t)
    if dt.size == 0:
        raise AnalysisInputError(f"{source}: need at least 2 samples to infer the frame time")
    if np.any(dt <= 0):
        raise AnalysisInputError(f"{source}: t_s is not strictly increasing")
    step = float(np.median(dt))
    ratio = dt / step
    # integer multiples of the median are lost frames, anything else is irregular sampling
    if np.any(np.abs(ratio - np.round(ratio)) > _IRREGULAR_TOLERANCE) or np.any(ratio < 0.5):
        raise AnalysisInputError(
            f"{source}: t_s is irregular (frame intervals {dt.min():.4g}–{dt.max():.4g} s are "
            "not multiples of one frame time); pass the frame time (--frame-ms) to place the "
            "samples on a regular grid"
        )
    return step


def regular_trajectory(
    x_um: npt.ArrayLike,
    y_um: npt.ArrayLike | None = None,
    t_s: npt.ArrayLike | None = None,
    frame: npt.ArrayLike | None = None,
    frame_s: float | None = None,
    source: str = "trajectory",
) -> Trajectory:
    """Place samples on a regular frame grid.

    The grid index of each sample comes from ``frame`` (integer frame numbers) if given,
    else from ``round((t − t₀)/frame_s)``. ``frame_s`` defaults to the median interval of
    ``t_s`` (which must then be regular up to lost frames); without ``t_s`` it is required.
    Missing grid points become NaN (counted in ``n_lost``); two samples on one grid point are
    an error (the frame time is too long for the data).
    """
    x = np.asarray(x_um, dtype=float)
    y = np.full_like(x, np.nan) if y_um is None else np.asarray(y_um, dtype=float)
    if x.ndim != 1 or y.shape != x.shape:
        raise AnalysisInputError(f"{source}: x_um and y_um must be 1-D of the same length")
    if x.size < 2:
        raise AnalysisInputError(f"{source}: need at least 2 samples, got {x.size}")
    if frame_s is not None and not (math.isfinite(frame_s) and frame_s > 0):
        raise AnalysisInputError(f"{source}: the frame time must be > 0 s, got {frame_s}")
    t = None if t_s is None else np.asarray(t_s, dtype=float)
    if t is not None and not np.all(np.isfinite(t)):
        raise AnalysisInputError(f"{source}: t_s contains NaN/inf")
    if frame is not None:
        idx = np.asarray(frame, dtype=np.int64)
        if frame_s is None:
            if t is None:
                raise AnalysisInputError(f"{source}: need t_s or a frame time")
            di = np.diff(idx)
            if np.any(di <= 0):
                raise AnalysisInputError(f"{source}: frame numbers are not increasing")
            frame_s = float(np.median(np.diff(t) / di))
        t0 = float(t[0]) if t is not None else 0.0
    elif t is not None:
        if frame_s is None:
            frame_s = _frame_interval(t, source)
        t0 = float(t[0])
        idx = np.round((t - t0) / frame_s).astype(np.int64)
    else:
        if frame_s is None:
            raise AnalysisInputError(
                f"{source}: no t_s column; pass the frame time (--frame-ms) to analyse it"
            )
        t0 = 0.0
        idx = np.arange(x.size, dtype=np.int64)
    idx = idx - idx[0]
    if np.any(np.diff(idx) <= 0):
        raise AnalysisInputError(
            f"{source}: two samples fall in one frame of {frame_s:g} s; the frame time is "
            "longer than the sampling interval"
        )
    n = int(idx[-1]) + 1
    gx = np.full(n, np.nan)
    gy = np.full(n, np.nan)
    gx[idx] = x
    gy[idx] = y
    grid_t = t0 + frame_s * np.arange(n, dtype=float)
    return Trajectory(grid_t, gx, gy, float(frame_s), n_lost=n - x.size)


# ---------------------------------------------------------------------------------------------
# Dataset kinds
# ---------------------------------------------------------------------------------------------


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except json.JSONDecodeError as exc:
        raise AnalysisInputError(f"{path} is not valid JSON: {exc}") from None
    return data if isinstance(data, dict) else {}


def _require(df: pd.DataFrame, columns: tuple[str, ...], source: str) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise AnalysisInputError(
            f"{source}: missing column(s) {', '.join(missing)}; found "
            f"{', '.join(map(str, df.columns)) or 'none'}"
        )


def _timing(settings: dict[str, Any], summary: dict[str, Any]) -> tuple[float | None, float | None]:
    timing = settings.get("timing", {}) if isinstance(settings.get("timing"), dict) else {}
    frame_s = timing.get("frame_s", summary.get("frame_time_s"))
    exposure_s = timing.get("exposure_s", summary.get("exposure_s"))
    return (None if frame_s is None else float(frame_s),
            None if exposure_s is None else float(exposure_s))


def _temperature(settings: dict[str, Any]) -> float:
    dev = settings.get("device", {})
    return float(dev.get("temperature_K", 293.15)) if isinstance(dev, dict) else 293.15


def _viscosity(settings: dict[str, Any]) -> float:
    dev = settings.get("device", {})
    return float(dev.get("viscosity_Pa_s", 1.0e-3)) if isinstance(dev, dict) else 1.0e-3


@dataclass(frozen=True, eq=False)
class TrapDataset:
    """A trap run (``ekstretch trap``) or a table with a ``phase`` column.

    Attributes:
        path: the folder (or table file).
        records: all per-frame rows (every phase).
        held: the trapped part on a regular grid (phase ``hold``; all rows if no phase).
        frame_s, exposure_s: camera timing (s); ``exposure_s`` None if unknown.
        temperature_K, viscosity_Pa_s: from the settings (defaults 293.15 K, 1 mPa·s).
        summary, settings, calibration: the run's JSON files ({} when absent).
        events: protocol events (state changes) with ``t_s``.
    """

    path: Path
    records: pd.DataFrame
    held: Trajectory
    frame_s: float
    exposure_s: float | None
    temperature_K: float = 293.15
    viscosity_Pa_s: float = 1.0e-3
    summary: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    calibration: dict[str, Any] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    kind: DatasetKind = "trap"


@dataclass(frozen=True, eq=False)
class TableDataset:
    """A plain trajectory table from any setup.

    Attributes:
        path: the file.
        trajectory: positions on a regular grid.
        exposure_s: camera exposure (s), None if not given (no blur correction).
        columns: the table's columns.
    """

    path: Path
    trajectory: Trajectory
    exposure_s: float | None
    columns: tuple[str, ...]
    temperature_K: float = 293.15
    viscosity_Pa_s: float = 1.0e-3
    kind: DatasetKind = "table"


@dataclass(frozen=True, eq=False)
class SweepDataset:
    """A gain sweep (``ekstretch sweep``).

    Attributes:
        path: the folder.
        table: ``sweep.parquet`` (one row per gain; ``gain_V_per_um``, ``sigma_x_um``, …).
        held: per gain (V/µm, in table order) the trapped trajectory; gains whose trajectory
            file is missing are absent.
        records: per gain the full per-frame rows.
        frame_s, exposure_s, voltage_V: run settings.
        timing: the loop timing of these gains ('frame' or 'asap').
        others: the same sweep's other timings (a default sweep runs both).
    """

    path: Path
    table: pd.DataFrame
    held: dict[float, Trajectory]
    records: dict[float, pd.DataFrame]
    frame_s: float
    exposure_s: float | None
    voltage_V: float
    temperature_K: float = 293.15
    summary: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    timing: str = "asap"
    others: dict[str, SweepDataset] = field(default_factory=dict)
    kind: DatasetKind = "sweep"


@dataclass(frozen=True, eq=False)
class MoleculeData:
    """One recorded molecule of a stretch run (trajectory loaded, video opened lazily).

    Attributes:
        molecule_id: id in ``molecules.parquet``.
        row: its row of ``molecules.parquet`` (as a dict).
        trajectory: per-frame records (``t_s`` absolute, ``x_um``, ``extension_um``, …,
            ``roi_x0_px``, ``roi_y0_px``).
        folder: ``molecules/mol_NNNNN``.
    """

    molecule_id: int
    row: dict[str, Any]
    trajectory: pd.DataFrame
    folder: Path

    @property
    def video_path(self) -> Path:
        """The recorded stretch, ``video.ome.zarr`` (TYX; ``video.ome.tif`` in older runs)."""
        from ekstretch.data.zarr_video import VIDEO_NAME, video_path

        return video_path(self.folder) or self.folder / VIDEO_NAME

    def frames(self, indices: list[int]) -> list[np.ndarray]:
        """Video frames by index (uint16 images); raises AnalysisInputError if unreadable."""
        from ekstretch.data.zarr_video import read_video_frames

        if not self.video_path.exists():
            raise AnalysisInputError(f"{self.video_path} is missing")
        try:
            return read_video_frames(self.video_path, indices)
        except IndexError as exc:
            raise AnalysisInputError(str(exc)) from None


@dataclass(frozen=True, eq=False)
class StretchDataset:
    """A stretch or sort run (the layout of :mod:`ekstretch.data.writer`).

    Attributes:
        path: the run folder.
        run: ``run.json`` (settings, calibration, seed, …).
        molecules: ``molecules.parquet``.
        frame_s, pixel_um: camera frame time (s) and pixel size in the sample (µm).
        stagnation_px: calibrated stagnation point (col, row) on the sensor, continuous pixel
            convention (None if unknown).
        summary: ``summary.json``.
    """

    path: Path
    run: dict[str, Any]
    molecules: pd.DataFrame
    frame_s: float
    pixel_um: float
    stagnation_px: tuple[float, float] | None
    summary: dict[str, Any] = field(default_factory=dict)
    kind: DatasetKind = "stretch"

    def molecule_folder(self, molecule_id: int) -> Path:
        """``molecules/mol_NNNNN`` of a molecule."""
        return self.path / "molecules" / f"mol_{int(molecule_id):05d}"

    def recorded_ids(self) -> list[int]:
        """Ids of the molecules with a trajectory on disk, in table order."""
        ids = [int(i) for i in self.molecules["molecule_id"]]
        return [i for i in ids if (self.molecule_folder(i) / "trajectory.parquet").exists()]

    def molecule(self, molecule_id: int) -> MoleculeData:
        """Load one molecule's trajectory (the video stays on disk)."""
        folder = self.molecule_folder(molecule_id)
        traj_path = folder / "trajectory.parquet"
        if not traj_path.exists():
            raise AnalysisInputError(f"{traj_path} is missing")
        traj = pd.read_parquet(traj_path)
        _require(traj, ("t_s", "x_um", "extension_um"), str(traj_path))
        rows = self.molecules[self.molecules["molecule_id"] == molecule_id]
        row: dict[str, Any] = ({str(k): v for k, v in rows.iloc[0].to_dict().items()}
                               if len(rows) else {"molecule_id": molecule_id})
        return MoleculeData(int(molecule_id), row, traj, folder)

    def iter_molecules(self, progress: bool = True) -> Iterator[MoleculeData]:
        """All recorded molecules, with a tqdm progress bar when ``progress``."""
        from tqdm import tqdm

        ids = self.recorded_ids()
        for mid in tqdm(ids, desc="molecules", unit="mol", disable=not progress or len(ids) < 2,
                        leave=False):
            yield self.molecule(mid)


Dataset = TrapDataset | SweepDataset | StretchDataset | TableDataset


def detect_kind(path: str | Path) -> DatasetKind:
    """The kind of ``path`` (see the module docstring); AnalysisInputError if unknown."""
    p = Path(path)
    if not p.exists():
        raise AnalysisInputError(f"{p} does not exist")
    if p.is_file():
        if p.suffix.lower() in TABLE_SUFFIXES:
            return "table"
        raise AnalysisInputError(
            f"{p}: unknown file type {p.suffix!r}; expected a table ({', '.join(TABLE_SUFFIXES)})"
            " or a run folder"
        )
    if (p / "run.json").exists():
        kind = _read_json(p / "run.json").get("run_kind")
        if kind in ("trap", "sweep"):
            return kind
        if kind in ("stretch", "sort"):
            return "stretch"
        raise AnalysisInputError(f"{p}/run.json: run kind {kind!r} has no analysis "
                                 "(trap, sweep, stretch, sort)")
    raise AnalysisInputError(f"{p}: not an ekstretch run folder (no run.json)")


def read_table(path: str | Path) -> pd.DataFrame:
    """Read a CSV/TSV/Parquet table (CSV/TSV: header row; ``#`` lines are comments)."""
    p = Path(path)
    suffix = p.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            return pd.read_parquet(p)
        if suffix == ".txt":  # delimiter sniffed (comma, tab, semicolon, space)
            return pd.read_csv(p, sep=None, engine="python", comment="#")
        return pd.read_csv(p, sep="\t" if suffix == ".tsv" else ",", comment="#")
    except (OSError, ValueError) as exc:
        raise AnalysisInputError(f"{p}: cannot read table: {exc}") from None


def _held_rows(df: pd.DataFrame) -> pd.DataFrame:
    for col in ("state", "phase"):
        if col in df.columns and (df[col] == "hold").any():
            return df[df[col] == "hold"]
    return df


def _trajectory_from_frame(
    df: pd.DataFrame, source: str, frame_s: float | None, use_frame_numbers: bool = True
) -> Trajectory:
    _require(df, ("x_um",), source)
    if "t_s" not in df.columns and frame_s is None:
        raise AnalysisInputError(
            f"{source}: no t_s column; pass the frame time (--frame-ms) to analyse it"
        )
    if len(df) < 2:
        raise AnalysisInputError(f"{source}: need at least 2 rows, got {len(df)}")
    for col in ("t_s", "x_um", "y_um"):
        if col in df.columns and not pd.api.types.is_numeric_dtype(df[col]):
            raise AnalysisInputError(f"{source}: column {col} is not numeric")
    frame = df["frame"].to_numpy() if use_frame_numbers and "frame" in df.columns else None
    return regular_trajectory(
        df["x_um"].to_numpy(float),
        df["y_um"].to_numpy(float) if "y_um" in df.columns else None,
        df["t_s"].to_numpy(float) if "t_s" in df.columns else None,
        frame=frame,
        frame_s=frame_s,
        source=source,
    )


def _run(p: Path) -> Any:
    from ekstretch.data.reader import open_run
    from ekstretch.data.runfolder import RunFolderError

    try:
        return open_run(p)
    except RunFolderError as exc:
        raise AnalysisInputError(str(exc)) from None


def _load_trap(p: Path, exposure_s: float | None, frame_s: float | None) -> TrapDataset:
    run = _run(p)
    settings = run.settings
    summary = _read_json(p / "summary.json")
    f_s, e_s = _timing(settings, summary)
    frame_s = frame_s or f_s
    records = run.frames
    if not len(records):
        raise AnalysisInputError(f"{p}: the run has no frame records (frames/)")
    held = _trajectory_from_frame(_held_rows(records), str(p / "frames"), frame_s)
    return TrapDataset(
        path=p, records=records, held=held, frame_s=held.frame_s,
        exposure_s=e_s if exposure_s is None else exposure_s,
        temperature_K=_temperature(settings), viscosity_Pa_s=_viscosity(settings),
        summary=summary, settings=settings, calibration=run.meta.get("calibration") or {},
        events=run.of_kind("transition"),
    )


def _load_sweep(p: Path, exposure_s: float | None, frame_s: float | None,
                timing: str | None = None) -> SweepDataset:
    from ekstretch.analysis.summary.sweep import sweep_rows

    run = _run(p)
    settings = run.settings
    summary = _read_json(p / "summary.json")
    table = sweep_rows(run)
    if not len(table):
        raise AnalysisInputError(f"{p}: the sweep has no finished gain yet")
    f_s, e_s = _timing(settings, summary)
    frame_s = frame_s or f_s
    timings = list(dict.fromkeys(table["timing"]))
    timing = timing or timings[0]
    sub = table[table["timing"] == timing]
    held: dict[float, Trajectory] = {}
    records: dict[float, pd.DataFrame] = {}
    for seg, g in zip(sub["segment"], sub["gain_V_per_um"].astype(float), strict=True):
        df = run.frames[run.frames["segment"] == seg]
        records[float(g)] = df
        rows = df[df["state"] == "hold"]
        if len(rows) >= 2:
            held[float(g)] = _trajectory_from_frame(rows, f"{p} segment {seg}", frame_s)
    if frame_s is None:
        frame_s = next(iter(held.values())).frame_s if held else math.nan
    voltage = (run.meta.get("plan") or {}).get("voltage_V", math.nan)
    others = {} if len(timings) == 1 or timing != timings[0] else {
        tm: _load_sweep(p, exposure_s, frame_s, tm) for tm in timings[1:]}
    return SweepDataset(
        path=p, table=sub.reset_index(drop=True), held=held, records=records,
        frame_s=float(frame_s), exposure_s=e_s if exposure_s is None else exposure_s,
        voltage_V=float(voltage), temperature_K=_temperature(settings), summary=summary,
        settings=settings, timing=timing, others=others,
    )


def _load_stretch(p: Path, frame_s: float | None) -> StretchDataset:
    run = _read_json(p / "run.json")
    mp = p / "molecules.parquet"
    molecules = _run(p).molecules
    if not len(molecules):
        raise AnalysisInputError(f"{mp}: no molecule recorded yet")
    _require(molecules, ("molecule_id",), str(mp))
    settings = run.get("settings", {}) if isinstance(run.get("settings"), dict) else {}
    cal = run.get("calibration", {}) if isinstance(run.get("calibration"), dict) else {}
    f_s, _ = _timing(settings, run)
    frame_s = frame_s or f_s or cal.get("frame_s")
    pixel_um = cal.get("pixel_um")
    if pixel_um is None:
        optics = settings.get("device", {}).get("optics", {}) if settings else {}
        if optics.get("camera_pixel_um") and optics.get("magnification"):
            pixel_um = optics["camera_pixel_um"] / optics["magnification"]
    if frame_s is None or pixel_um is None:
        raise AnalysisInputError(
            f"{p}/run.json: frame time or pixel size unknown (settings.timing.frame_s, "
            "calibration.pixel_um)"
        )
    stag = cal.get("stagnation_px")
    return StretchDataset(
        path=p, run=run, molecules=molecules, frame_s=float(frame_s), pixel_um=float(pixel_um),
        stagnation_px=None if stag is None else (float(stag[0]), float(stag[1])),
        summary=_read_json(p / "summary.json"),
    )


def _load_table(p: Path, exposure_s: float | None, frame_s: float | None) -> Dataset:
    df = read_table(p)
    src = str(p)
    _require(df, ("x_um",), src)
    if any(c in df.columns and (df[c] == "hold").any() for c in ("state", "phase")):
        held = _trajectory_from_frame(_held_rows(df), src, frame_s)
        return TrapDataset(path=p, records=df, held=held, frame_s=held.frame_s,
                           exposure_s=exposure_s)
    traj = _trajectory_from_frame(df, src, frame_s)
    return TableDataset(path=p, trajectory=traj, exposure_s=exposure_s,
                        columns=tuple(map(str, df.columns)))


def load_dataset(
    path: str | Path, exposure_s: float | None = None, frame_s: float | None = None
) -> Dataset:
    """Load a run folder or a trajectory table (kind from :func:`detect_kind`).

    Args:
        path: folder or table file.
        exposure_s: camera exposure (s), overriding the run's settings; for plain tables the
            only source (None: unknown, no blur correction).
        frame_s: frame time (s), overriding the run's settings; needed for tables without
            ``t_s`` or with irregular ``t_s``.
    """
    p = Path(path)
    kind = detect_kind(p)
    if exposure_s is not None and not (math.isfinite(exposure_s) and exposure_s >= 0):
        raise AnalysisInputError(f"the exposure must be >= 0 s, got {exposure_s}")
    if kind == "trap":
        return _load_trap(p, exposure_s, frame_s)
    if kind == "sweep":
        return _load_sweep(p, exposure_s, frame_s)
    if kind == "stretch":
        return _load_stretch(p, frame_s)
    return _load_table(p, exposure_s, frame_s)
