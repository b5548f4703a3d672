"""Read-only access to a recorded stretch dataset for ``ekstretch view`` (the layout of
:mod:`ekstretch.data.writer`): the molecule list, each molecule's trajectory and flags, and
single frames of its video, read page by page (a video is never loaded whole)."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ekstretch.data.zarr_video import VideoReader, video_path


class ViewerError(ValueError):
    """A request the viewer cannot answer; ``status`` is the HTTP status to send."""

    def __init__(self, message: str, status: int = 404) -> None:
        super().__init__(message)
        self.status = status


def _clean(v: Any) -> Any:
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if v is pd.NA or v is pd.NaT:
        return None
    return v


def _deep_clean(v: Any) -> Any:
    """JSON-ready copy: NaN → None, numpy scalars → Python."""
    if isinstance(v, dict):
        return {str(k): _deep_clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_deep_clean(x) for x in v]
    return _clean(v)


class DatasetViewer:
    """A dataset folder (``run.json``, ``molecules.parquet``, ``molecules/mol_NNNNN/``).

    Raises :class:`ViewerError` (status 400) when the folder holds no dataset.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        try:
            self.meta = json.loads((self.root / "run.json").read_text())
        except FileNotFoundError:
            raise ViewerError(f"{self.root} holds no dataset (run.json missing)", 400) from None
        except json.JSONDecodeError as exc:
            raise ViewerError(f"{self.root}/run.json is not valid JSON: {exc}", 400) from None
        cal = self.meta.get("calibration") or {}
        st = cal.get("stagnation_px")
        # the calibration's continuous convention → pixel-index coordinates (as the tracker)
        self.stagnation_index_px = (st[0] - 0.5, st[1] - 0.5) if st else None
        settings = self.meta.get("settings") or {}
        self.pixel_um = float(cal.get("pixel_um") or settings.get("device", {})
                              .get("optics", {}).get("pixel_um", math.nan))
        name = settings.get("object", {}).get("name", "")
        self.title = f"dataset {self.root.name}" + (f" ({name})" if name else "")
        self._lock = threading.Lock()
        self._tifs: dict[int, Any] = {}

    def run_info(self) -> dict[str, Any]:
        """run.json without the bulky settings, and summary.json if written."""
        info = {k: v for k, v in self.meta.items() if k not in ("settings", "calibration")}
        info["root"] = str(self.root)
        sp = self.root / "summary.json"
        if sp.exists():
            try:
                info["summary"] = json.loads(sp.read_text())
            except json.JSONDecodeError:
                info["summary"] = None
        return _deep_clean(info)

    def molecules(self) -> list[dict[str, Any]]:
        """Rows of molecules.parquet (plus ``has_video``), in id order."""
        mp = self.root / "molecules.parquet"
        if not mp.exists():
            return []
        df = pd.read_parquet(mp).sort_values("molecule_id")
        rows = []
        for r in df.to_dict("records"):
            row = {str(k): _clean(v) for k, v in r.items()}
            row["molecule_id"] = int(row["molecule_id"])
            row["has_video"] = video_path(self._folder(row["molecule_id"])) is not None
            rows.append(row)
        return rows

    def _folder(self, molecule_id: int) -> Path:
        return self.root / "molecules" / f"mol_{int(molecule_id):05d}"

    def _row(self, molecule_id: int) -> dict[str, Any]:
        for r in self.molecules():
            if r["molecule_id"] == molecule_id:
                return r
        raise ViewerError(f"no molecule {molecule_id} in {self.root}")

    def molecule(self, molecule_id: int) -> dict[str, Any]:
        """The molecule's row, flags, frame count and trajectory columns."""
        row = self._row(molecule_id)
        tp = self._folder(molecule_id) / "trajectory.parquet"
        traj: dict[str, list[Any]] = {}
        if tp.exists():
            df = pd.read_parquet(tp)
            traj = {c: [_clean(v) for v in df[c].tolist()] for c in df.columns}
        flags = [f for f in str(row.get("flags") or "").split(",") if f]
        return {"row": row, "flags": flags, "n_frames": self._n_frames(molecule_id),
                "trajectory": traj}

    def _tif(self, molecule_id: int) -> Any:
        with self._lock:
            tif = self._tifs.get(molecule_id)
            if tif is None:
                path = video_path(self._folder(molecule_id))
                if path is None:
                    raise ViewerError(f"molecule {molecule_id} has no video")
                tif = VideoReader(path)
                self._tifs[molecule_id] = tif
            return tif

    def _n_frames(self, molecule_id: int) -> int:
        try:
            return len(self._tif(molecule_id))
        except ViewerError:
            return 0

    def frame(self, molecule_id: int, k: int) -> tuple[np.ndarray, dict[str, Any]]:
        """Frame ``k`` of the molecule's video and its overlay (centroid in image px)."""
        tif = self._tif(molecule_id)
        n = len(tif)
        if not 0 <= k < n:
            raise ViewerError(f"frame {k} outside 0…{n - 1}", 400)
        with self._lock:
            img = tif.frame(k)
        meta: dict[str, Any] = {"molecule_id": molecule_id, "k": k, "n_frames": n,
                                "width": int(img.shape[1]), "height": int(img.shape[0]),
                                "centroid_px": None, "bbox_px": None, "stagnation_px": None}
        tp = self._folder(molecule_id) / "trajectory.parquet"
        if tp.exists() and self.stagnation_index_px and math.isfinite(self.pixel_um):
            df = pd.read_parquet(tp)
            if k < len(df) and {"x_um", "y_um", "roi_x0_px", "roi_y0_px"} <= set(df.columns):
                r = df.iloc[k]
                sx, sy = self.stagnation_index_px
                x0, y0 = float(r["roi_x0_px"]), float(r["roi_y0_px"])
                meta["stagnation_px"] = (sx - x0, sy - y0)
                if np.isfinite(r["x_um"]) and np.isfinite(r["y_um"]):
                    meta["centroid_px"] = (sx + r["x_um"] / self.pixel_um - x0,
                                           sy + r["y_um"] / self.pixel_um - y0)
                meta["t_s"] = _clean(float(r.get("t_s", math.nan)))
                meta["extension_um"] = _clean(float(r.get("extension_um", math.nan)))
        return img, {k2: _clean(v) if not isinstance(v, tuple) else tuple(map(float, v))
                     for k2, v in meta.items()}

    def close(self) -> None:
        """Close the open videos."""
        with self._lock:
            for tif in self._tifs.values():
                tif.close()
            self._tifs.clear()
