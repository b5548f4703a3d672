"""Versioned run documents: the only output of a run (bluesky event-model style).

Every document is a plain dict with ``doc`` (its kind), ``schema_version``, ``seq`` (its number in
the run) and ``t_s`` (experiment time). Kinds: ``start``, ``descriptor``, ``frame``,
``transition``, ``molecule_start``, ``molecule_end``, ``control``, ``event``, ``stop`` — their
fields are listed in docs/engine.md. ``frame`` documents also carry the frame's ``image``, the
tracker's ``measurement`` and, on the twin, the frame's ``truth`` (not serialised).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

SCHEMA_VERSION = 1

KINDS = ("start", "descriptor", "frame", "transition", "molecule_start", "molecule_end",
         "control", "event", "stop")

NOT_SERIALISED = ("image", "measurement", "truth")
"""Keys of frame documents that stay in memory (sinks use them; the log does not)."""

WALL_CLOCK_KEYS = frozenset({"wall_time_iso", "wall_s", "processing_us", "control_path_us",
                             "control_path_p999_ms", "control_path_max_ms",
                             "control_path_median_ms", "start_time", "overruns",
                             "clock_origin_monotonic_s",
                             "max_backlog_documents"})
"""Fields that depend on the host's speed or the date: left out when runs are compared."""

FRAME_COLUMNS: dict[str, tuple[str, str | None]] = {
    "t_s": ("float64", "s"),
    "t_available_s": ("float64", "s"),
    "t_written_s": ("float64", "s"),
    "frame": ("int64", None),
    "segment": ("int64", None),
    "state": ("str", None),
    "found": ("bool", None),
    "track_status": ("str", None),
    "track_flags": ("str", None),
    "x_um": ("float64", "um"),
    "y_um": ("float64", "um"),
    "extension_um": ("float64", "um"),
    "intensity_adu": ("float64", "ADU"),
    "V1_V": ("float64", "V"),
    "V2_V": ("float64", "V"),
    "molecule_id": ("int64", None),
    "roi_x0_px": ("int64", "px"),
    "roi_y0_px": ("int64", "px"),
    "roi_w_px": ("int64", "px"),
    "roi_h_px": ("int64", "px"),
    "delay_s": ("float64", "s"),
    "processing_us": ("float64", "us"),
    "control_path_us": ("float64", "us"),
    "true_id": ("int64", None),
    "true_x_um": ("float64", "um"),
    "true_y_um": ("float64", "um"),
    "true_extension_um": ("float64", "um"),
}
"""Per-frame record columns every run writes: (dtype, unit). ``t_s`` is the end of the frame's
exposure, ``t_available_s`` when it reached the host, ``t_written_s`` when its voltages were
written (on the run's clock). ``state`` is the protocol state the
frame was taken in (its decision may move to the next state; V1_V/V2_V are the voltages that
decision wrote). ``track_flags`` is the tracker's identity check
("merged", "jumped", "recovered", joined by "|"; "" when clean). ``true_*`` hold the twin's
ground truth of the object nearest to the measurement (−1 / NaN on hardware)."""


def json_safe(value: Any) -> Any:
    """``value`` with NaN/±inf → None, numpy scalars → Python, tuples → lists (valid JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if hasattr(value, "__fspath__"):
        return str(value)
    return value


def serialisable(doc: dict[str, Any]) -> dict[str, Any]:
    """The document as it goes into a log: in-memory keys dropped, JSON-safe values."""
    return json_safe({k: v for k, v in doc.items() if k not in NOT_SERIALISED})


def make(kind: str, t_s: float, **fields: Any) -> dict[str, Any]:
    """A document of ``kind`` (``seq`` is set by the engine when it is emitted)."""
    if kind not in KINDS:
        raise ValueError(f"unknown document kind {kind!r}; known: {', '.join(KINDS)}")
    return {"doc": kind, "schema_version": SCHEMA_VERSION, "t_s": float(t_s), **fields}
