"""The calibration record: ``calibration.json`` (stagnation point, strain rate, drift per volt,
each with its standard error), its reading and writing, and the comparison of two records.

:class:`Calibration` stores the stagnation point in *sensor* pixels with the twin's convention
(pixel (i, j) covers [i, i+1) × [j, j+1), centre at i + 0.5). :func:`combine_estimates` is the
inverse-variance mean (Birge-inflated) used to join independent estimates of one quantity;
:func:`compare_calibrations` says whether a re-measurement moved beyond the uncertainties.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "Calibration",
    "CalibrationError",
    "Comparison",
    "combine_estimates",
    "compare_calibrations",
]

FORMAT_NAME = "ekstretch.calibration"
FORMAT_VERSION = 1


class CalibrationError(ValueError):
    """A calibration could not be computed, or a calibration file is missing or malformed."""


def combine_estimates(
    estimates: Iterable[tuple[float, float]],
) -> tuple[float, float, float]:
    """Inverse-variance mean of ``(value, sigma)`` pairs (non-finite ones skipped).

    Returns ``(mean, sigma, birge)``; when the estimates disagree by more than their errors
    allow (Birge ratio √(χ²/dof) > 1) the returned sigma is inflated by that ratio.
    """
    vals = [(float(v), float(s)) for v, s in estimates
            if math.isfinite(v) and math.isfinite(s) and s > 0]
    if not vals:
        raise CalibrationError("no estimate with a finite uncertainty to combine")
    w = np.array([1.0 / s**2 for _, s in vals])
    x = np.array([v for v, _ in vals])
    mean = float(np.sum(w * x) / np.sum(w))
    sigma = float(1.0 / math.sqrt(np.sum(w)))
    birge = 1.0
    if len(vals) > 1:
        chi2 = float(np.sum(w * (x - mean) ** 2))
        birge = math.sqrt(chi2 / (len(vals) - 1))
        sigma *= max(1.0, birge)
    return mean, sigma, birge


@dataclass(frozen=True)
class Calibration:
    """A calibration of the cross-slot as seen by the camera (``calibration.json``).

    Attributes:
        stagnation_px: stagnation point (x = column, y = row) in sensor px, pixel (i, j)
            covering [i, i+1) × [j, j+1).
        stagnation_sigma_px: its standard errors, px.
        pixel_um: pixel size in the sample plane, µm.
        strain_rate_per_s_per_V: ε̇ per volt of Vs = (V1 + V2)/2, 1/(s·V).
        drift_um_per_s_per_V: x-drift speed per volt of (V1 − V2)/2, µm/(s·V), > 0; V1 > V2
            moves objects towards −x.
        voltage_V: Vs used for the streak image and velocimetry, V.
        method: how the numbers were obtained: "streak+held" / "held" (the instrument
            method of :mod:`ekstretch.calibration.held`: streak image and one held object),
            "streak+velocimetry" / "velocimetry" (tracer velocimetry), "truth" (the twin's
            exact values).
        n_tracks: tracks used by the velocimetry fit (objects held, for "held").
        timestamp: when the calibration was made (ISO 8601, UTC).
        software_version: ekstretch version that made it.
        strain_rate_sigma_per_s_per_V, drift_sigma_um_per_s_per_V: standard errors.
        step_V: d of the drift step test, V.
        n_vectors: velocity vectors used.
        roi: camera ROI (x0, y0, width, height) of the calibration images, sensor px.
        frame_s, exposure_s: camera timing of the movies, s.
        streak_px, streak_sigma_px: the streak-image estimate, sensor px (None if it failed).
        velocimetry_px, velocimetry_sigma_px: the velocimetry estimate, sensor px.
    """

    stagnation_px: tuple[float, float]
    stagnation_sigma_px: tuple[float, float]
    pixel_um: float
    strain_rate_per_s_per_V: float
    drift_um_per_s_per_V: float
    voltage_V: float
    method: str
    n_tracks: int
    timestamp: str
    software_version: str
    strain_rate_sigma_per_s_per_V: float = float("nan")
    drift_sigma_um_per_s_per_V: float = float("nan")
    step_V: float = 0.0
    n_vectors: int = 0
    roi: tuple[int, int, int, int] = (0, 0, 0, 0)
    frame_s: float = float("nan")
    exposure_s: float = float("nan")
    streak_px: tuple[float, float] | None = None
    streak_sigma_px: tuple[float, float] | None = None
    velocimetry_px: tuple[float, float] | None = None
    velocimetry_sigma_px: tuple[float, float] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    # ------------------------------------------------------------------ coordinates
    def sensor_px_to_um(self, col: Any, row: Any) -> tuple[Any, Any]:
        """Sensor px (continuous) → sample µm relative to the stagnation point."""
        return ((np.asarray(col) - self.stagnation_px[0]) * self.pixel_um,
                (np.asarray(row) - self.stagnation_px[1]) * self.pixel_um)

    def um_to_sensor_px(self, x_um: Any, y_um: Any) -> tuple[Any, Any]:
        """Sample µm relative to the stagnation point → sensor px (continuous)."""
        return (np.asarray(x_um) / self.pixel_um + self.stagnation_px[0],
                np.asarray(y_um) / self.pixel_um + self.stagnation_px[1])

    def stagnation_in_frame(self, roi: tuple[int, int, int, int]) -> tuple[float, float]:
        """Stagnation point in the index coordinates of a frame of ``roi`` (pixel centre at
        integer index), e.g. for :func:`ekstretch.tracking.search.find_candidates`."""
        return (self.stagnation_px[0] - roi[0] - 0.5, self.stagnation_px[1] - roi[1] - 0.5)

    def strain_rate_per_s(self, stretch_voltage_V: float) -> float:
        """Strain rate at Vs = ``stretch_voltage_V``, 1/s."""
        return self.strain_rate_per_s_per_V * stretch_voltage_V

    # ------------------------------------------------------------------ storage
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists, NaN as null), with format name and version."""
        d = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION}
        for k, v in asdict(self).items():
            d[k] = _to_json_value(v)
        return d

    def to_json(self, path: str | Path) -> Path:
        """Write the calibration as JSON (atomically: temp file + rename); returns the path."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")
        os.replace(tmp, path)
        return path

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "calibration") -> Calibration:
        """Build from a dict as written by :meth:`to_dict`.

        Raises:
            CalibrationError: wrong format name/version, missing or ill-typed fields.
        """
        if not isinstance(data, Mapping):
            raise CalibrationError(f"{source}: expected a JSON object, got {type(data).__name__}")
        if data.get("format") != FORMAT_NAME:
            raise CalibrationError(
                f"{source}: not an ekstretch calibration (format={data.get('format')!r})"
            )
        if data.get("format_version") != FORMAT_VERSION:
            raise CalibrationError(
                f"{source}: unsupported format_version {data.get('format_version')!r} "
                f"(this version reads {FORMAT_VERSION})"
            )
        kw = {f.name: data[f.name] for f in fields(cls) if f.name in data}
        missing = [f.name for f in fields(cls) if f.name not in data and _is_required(f)]
        if missing:
            raise CalibrationError(f"{source}: missing field(s) {', '.join(missing)}")
        try:
            out = cls(**{k: _from_json_value(k, v) for k, v in kw.items()})
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: malformed field: {exc}") from None
        out._validate(source)
        return out

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read ``calibration.json``.

        Raises:
            CalibrationError: the file is missing, unreadable, not JSON, or not a valid
                calibration.
        """
        path = Path(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise CalibrationError(
                f"calibration file not found: {path} (run `ekstretch calibrate --out DIR`)"
            ) from None
        except OSError as exc:
            raise CalibrationError(f"cannot read calibration file {path}: {exc}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path}: malformed JSON: {exc}") from None
        return cls.from_dict(data, source=str(path))

    def _validate(self, source: str) -> None:
        def finite(name: str, v: Any, positive: bool = False) -> None:
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise CalibrationError(f"{source}: {name} must be a finite number, got {v!r}")
            if positive and not v > 0:
                raise CalibrationError(f"{source}: {name} must be > 0, got {v!r}")

        for i, v in enumerate(self.stagnation_px):
            finite(f"stagnation_px[{i}]", v)
        finite("pixel_um", self.pixel_um, positive=True)
        finite("strain_rate_per_s_per_V", self.strain_rate_per_s_per_V, positive=True)
        finite("drift_um_per_s_per_V", self.drift_um_per_s_per_V, positive=True)
        finite("voltage_V", self.voltage_V)
        if not isinstance(self.method, str) or not isinstance(self.timestamp, str):
            raise CalibrationError(f"{source}: method and timestamp must be strings")


def _is_required(f: Any) -> bool:
    return f.default is MISSING and f.default_factory is MISSING


_PAIR_FIELDS = {"stagnation_px", "stagnation_sigma_px", "streak_px", "streak_sigma_px",
                "velocimetry_px", "velocimetry_sigma_px"}


def _to_json_value(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, tuple | list):
        return [_to_json_value(e) for e in v]
    if isinstance(v, dict):
        return {str(k): _to_json_value(e) for k, e in v.items()}
    if isinstance(v, np.generic):
        return _to_json_value(v.item())
    return v


def _from_json_value(name: str, v: Any) -> Any:
    def num(e: Any) -> float:
        if e is None:
            return float("nan")
        if isinstance(e, bool) or not isinstance(e, int | float):
            raise ValueError(f"{name} must hold numbers, got {e!r}")
        return float(e)

    if name in _PAIR_FIELDS:
        if v is None and name not in ("stagnation_px", "stagnation_sigma_px"):
            return None
        if not isinstance(v, list) or len(v) != 2:
            raise ValueError(f"{name} must be a list of two numbers, got {v!r}")
        return (num(v[0]), num(v[1]))
    if name == "roi":
        if not isinstance(v, list) or len(v) != 4 or not all(
                isinstance(e, int) and not isinstance(e, bool) for e in v):
            raise ValueError(f"roi must be a list of four integers, got {v!r}")
        return tuple(v)
    if name in ("n_tracks", "n_vectors"):
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{name} must be an integer, got {v!r}")
        return v
    if name in ("method", "timestamp", "software_version"):
        if not isinstance(v, str):
            raise ValueError(f"{name} must be a string, got {v!r}")
        return v
    if name == "extra":
        if not isinstance(v, dict):
            raise ValueError(f"extra must be an object, got {v!r}")
        return v
    return num(v)


@dataclass(frozen=True)
class Comparison:
    """One quantity of :func:`compare_calibrations` (``unit`` applies to all numbers)."""

    name: str
    unit: str
    reference: float
    measured: float
    difference: float
    sigma: float
    moved: bool

    @property
    def pull(self) -> float:
        """difference / sigma (inf when sigma is 0)."""
        return abs(self.difference) / self.sigma if self.sigma > 0 else math.inf


def _sig(v: float) -> float:
    return float(v) if math.isfinite(v) and v >= 0 else math.nan


def compare_calibrations(reference: Calibration, measured: Calibration,
                         n_sigma: float = 3.0) -> list[Comparison]:
    """Whether ``measured`` moved from ``reference``: per quantity (stagnation x and y in µm,
    strain rate per volt, drift per volt), the difference and its standard error √(σ_ref² +
    σ_meas²); ``moved`` when |difference| > ``n_sigma`` × that. A quantity without a finite
    uncertainty on either side is compared against the other side's alone."""
    px = measured.pixel_um
    rows = []
    for i, axis in enumerate("xy"):
        a, b = reference.stagnation_px[i] * reference.pixel_um, measured.stagnation_px[i] * px
        sa = _sig(reference.stagnation_sigma_px[i]) * reference.pixel_um
        sb = _sig(measured.stagnation_sigma_px[i]) * px
        rows.append((f"stagnation_{axis}_um", "µm", a, b, sa, sb))
    rows.append(("strain_rate_per_s_per_V", "1/(s·V)", reference.strain_rate_per_s_per_V,
                 measured.strain_rate_per_s_per_V,
                 _sig(reference.strain_rate_sigma_per_s_per_V),
                 _sig(measured.strain_rate_sigma_per_s_per_V)))
    rows.append(("drift_um_per_s_per_V", "µm/(s·V)", reference.drift_um_per_s_per_V,
                 measured.drift_um_per_s_per_V, _sig(reference.drift_sigma_um_per_s_per_V),
                 _sig(measured.drift_sigma_um_per_s_per_V)))
    out = []
    for name, unit, a, b, sa, sb in rows:
        parts = [v for v in (sa, sb) if math.isfinite(v)]
        sigma = math.sqrt(sum(v * v for v in parts)) if parts else math.nan
        diff = b - a
        moved = bool(math.isfinite(sigma) and abs(diff) > n_sigma * sigma)
        out.append(Comparison(name, unit, a, b, diff, sigma, moved))
    return out
