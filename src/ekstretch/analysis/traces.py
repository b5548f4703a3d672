"""Any position trace from any setup: read and validate a table, then analyse it.

:func:`read_trace` (I/O) reads a CSV/TSV/whitespace text table or a Parquet file with columns
``t_s, x_um[, y_um]`` (a header line names them; extra columns are ignored; a ``phase`` column
selects the ``hold`` rows when it has any), or a headerless table of 1 column (``x_um``, needs
the frame time), 2 (``t_s, x_um``) or 3 (``t_s, x_um, y_um``) numbers per line. Blank lines
and lines starting with ``#`` are skipped. Rows with NaN/±inf (or an empty field) are dropped
and counted (refused when more than :data:`MAX_NONFINITE_FRACTION` of the rows); fewer than
:data:`MIN_SAMPLES` finite rows are refused. Every problem is a :class:`TraceInputError` (a
``ValueError``) with a one-line message naming the file and the line.

:func:`analyze_trace` (pure) puts the samples on a regular grid (:func:`regular_samples`:
regular time stamps are used as recorded; irregular ones are linearly interpolated onto the
median step or the given frame time, and the output says so and why), then per axis: the
equipartition stiffness ``k_BT/σ²`` (and blur-corrected with the fitted corner frequency), the
PSD fit of the exposure-averaged, aliased Lorentzian (:func:`~ekstretch.analysis.spectra.
fit_lorentzian_psd`: corner frequency, diffusion coefficient, stiffness from the spectrum
``k_BT·2πf_c/D``), with and without the blur correction, each with its uncertainty or its
reason for failing.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ekstretch.analysis import spectra, theory
from ekstretch.analysis.datasets import AnalysisInputError
from ekstretch.analysis.fitting import FitResult, checked, failed

__all__ = [
    "MAX_NONFINITE_FRACTION",
    "MIN_SAMPLES",
    "Trace",
    "TraceInputError",
    "analyze_trace",
    "check_temperature_K",
    "read_trace",
    "regular_samples",
]

FloatArray = npt.NDArray[np.float64]

MIN_SAMPLES = 64
"""Fewest finite samples analysed (a PSD fit needs a few Welch bins below the corner)."""
MAX_NONFINITE_FRACTION = 0.2
"""More rows than this fraction with NaN/inf: refused rather than silently thinned."""
REGULAR_TOLERANCE = 0.05
"""Time steps within ±5 % of the median step count as regular."""
MAX_ABS_POSITION_UM = 1e9
MIN_STEP_S, MAX_STEP_S = 1e-9, 1e6
PARQUET_SUFFIXES = (".parquet", ".pq")


class TraceInputError(AnalysisInputError):
    """A trace table that cannot be analysed (one-line message naming the file)."""


@dataclass(frozen=True, eq=False)
class Trace:
    """Finite samples of a position trace.

    Attributes:
        t_s: time stamps (s), strictly increasing (from the table, or ``row × frame_s``).
        x_um: positions (µm).
        y_um: second axis (µm) or None.
        source: file name (for messages).
        n_rows: data rows read (after the ``phase`` selection).
        n_dropped: rows dropped for NaN/±inf/empty values.
        frame_s: the frame time given by the user (s), or None.
        time_source: ``"t_s column"`` or ``"row number × frame time"``.
        notes: what was done on reading (dropped rows, phase selection).
    """

    t_s: FloatArray
    x_um: FloatArray
    y_um: FloatArray | None
    source: str
    n_rows: int
    n_dropped: int
    frame_s: float | None
    time_source: str
    notes: tuple[str, ...] = ()


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------

_EXPECTED = ("expected a header line naming t_s, x_um[, y_um], or one column of x_um "
             "with --frame-ms")


def _split(line: str, delim: str | None) -> list[str]:
    parts = line.split() if delim is None else line.split(delim)
    return [p.strip().strip('"').strip("'").strip() for p in parts]


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _parse_text(text: str, source: str) -> tuple[dict[str, FloatArray], list[str] | None]:
    """Columns (name → values) and the phase column (or None) of a text table."""
    rows: list[tuple[int, str]] = [
        (i + 1, ln.strip()) for i, ln in enumerate(text.splitlines())
        if ln.strip() and not ln.lstrip().startswith("#")
    ]
    if not rows:
        raise TraceInputError(f"{source}: no data rows; {_EXPECTED}")
    first = rows[0][1]
    delim = next((d for d in ("\t", ",", ";") if d in first), None)
    head = _split(first, delim)
    if all(_is_number(h) for h in head if h):
        n = len(head)
        if n > 3:
            raise TraceInputError(f"{source}: {n} unnamed columns; {_EXPECTED}")
        names = ["x_um"] if n == 1 else ["t_s", "x_um", "y_um"][:n]
        body = rows
    else:
        names = [h.lower() for h in head]
        body = rows[1:]
        if "x_um" not in names:
            found = ", ".join(repr(h) for h in head[:8])
            raise TraceInputError(f"{source}: missing column(s) x_um (header: {found}); "
                                  f"{_EXPECTED}")
        for want in ("t_s", "x_um", "y_um", "phase"):
            if names.count(want) > 1:
                raise TraceInputError(f"{source}: column {want} appears twice in the header")
    use = {name: k for k, name in enumerate(names) if name in ("t_s", "x_um", "y_um")}
    phase_k = names.index("phase") if "phase" in names else None
    cols: dict[str, list[float]] = {name: [] for name in use}
    phase: list[str] = []
    for lineno, ln in body:
        parts = _split(ln, delim)
        if len(parts) != len(names):
            raise TraceInputError(
                f"{source}: line {lineno} has {len(parts)} fields, expected {len(names)} "
                f"({', '.join(names[:6])}{', …' if len(names) > 6 else ''})")
        for name, k in use.items():
            field = parts[k]
            if field == "":
                cols[name].append(math.nan)
                continue
            try:
                cols[name].append(float(field))
            except ValueError:
                raise TraceInputError(f"{source}: line {lineno}: {name} = {field[:20]!r} is "
                                      "not a number") from None
        if phase_k is not None:
            phase.append(parts[phase_k])
    return ({k: np.asarray(v, dtype=float) for k, v in cols.items()},
            phase if phase_k is not None else None)


def _parse_parquet(path: Path, source: str) -> tuple[dict[str, FloatArray], list[str] | None]:
    import pandas as pd

    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # any reader error is a bad file here, not a crash
        msg = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise TraceInputError(f"{source}: not a readable Parquet file ({msg})") from None
    df.columns = [str(c).strip().lower() for c in df.columns]
    if "x_um" not in df.columns:
        found = ", ".join(list(df.columns)[:8]) or "none"
        raise TraceInputError(f"{source}: missing column(s) x_um (columns: {found}); "
                                  f"{_EXPECTED}")
    cols: dict[str, FloatArray] = {}
    for name in ("t_s", "x_um", "y_um"):
        if name in df.columns:
            try:
                cols[name] = pd.to_numeric(df[name], errors="raise").to_numpy(dtype=float)
            except (ValueError, TypeError):
                raise TraceInputError(f"{source}: column {name} is not numeric") from None
    phase = [str(p) for p in df["phase"]] if "phase" in df.columns else None
    return cols, phase


def read_trace(path: str | Path, frame_ms: float | None = None) -> Trace:
    """Read and validate a trace table (see the module docstring for the layouts).

    ``frame_ms``: the frame time (ms); needed without a ``t_s`` column (times are then
    ``row × frame``, counted before dropping non-finite rows, so dropped rows leave gaps);
    with ``t_s`` it sets the step of the regular grid in :func:`analyze_trace`.
    Raises :class:`TraceInputError` for anything that cannot be analysed.
    """
    p = Path(path)
    source = p.name
    frame_s = None
    if frame_ms is not None:
        if not (isinstance(frame_ms, int | float) and math.isfinite(frame_ms)
                and MIN_STEP_S <= frame_ms / 1e3 <= MAX_STEP_S):
            raise TraceInputError(f"{source}: the frame time must be within "
                                  f"[{MIN_STEP_S * 1e3:g}, {MAX_STEP_S * 1e3:g}] ms, got "
                                  f"{frame_ms}")
        frame_s = float(frame_ms) / 1e3
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise TraceInputError(f"{source}: cannot read ({exc.strerror or exc})") from None
    if p.suffix.lower() in PARQUET_SUFFIXES or raw[:4] == b"PAR1":
        cols, phase = _parse_parquet(p, source)
    else:
        if b"\x00" in raw:
            raise TraceInputError(f"{source}: binary data, not a text table; {_EXPECTED}")
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError:
            raise TraceInputError(f"{source}: not UTF-8 text; {_EXPECTED}") from None
        cols, phase = _parse_text(text, source)
    notes: list[str] = []
    n_all = len(cols["x_um"])
    if phase is not None:
        hold = np.array([str(v).strip().lower() == "hold" for v in phase], dtype=bool)
        if hold.any():
            cols = {k: v[hold] for k, v in cols.items()}
            notes.append(f"used the {int(hold.sum())} of {n_all} rows with phase 'hold'")
    x = cols["x_um"]
    y = cols.get("y_um")
    n_rows = x.size
    if "t_s" in cols:
        t = cols["t_s"]
        time_source = "t_s column"
    elif frame_s is not None:
        t = frame_s * np.arange(n_rows, dtype=float)
        time_source = "row number × frame time"
    else:
        raise TraceInputError(f"{source}: no t_s column; pass the frame time (--frame-ms)")
    bad = ~np.isfinite(t) | ~np.isfinite(x)
    if y is not None:
        bad |= ~np.isfinite(y)
    n_bad = int(bad.sum())
    if n_rows and n_bad > MAX_NONFINITE_FRACTION * n_rows:
        raise TraceInputError(
            f"{source}: {n_bad} of {n_rows} rows have NaN/inf or empty values (more than "
            f"{MAX_NONFINITE_FRACTION:.0%}); refusing to analyse what is left")
    if n_bad:
        notes.append(f"dropped {n_bad} of {n_rows} rows with NaN/inf or empty values")
    t, x = t[~bad], x[~bad]
    y = None if y is None else y[~bad]
    if t.size < MIN_SAMPLES:
        raise TraceInputError(f"{source}: only {t.size} finite samples; need at least "
                              f"{MIN_SAMPLES}")
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0])
        raise TraceInputError(f"{source}: t_s is not strictly increasing (sample {k + 2}: "
                              f"{t[k + 1]:g} s after {t[k]:g} s)")
    step = float(np.median(dt))
    if not MIN_STEP_S <= step <= MAX_STEP_S:
        raise TraceInputError(f"{source}: median time step {step:g} s is outside "
                              f"[{MIN_STEP_S:g}, {MAX_STEP_S:g}] s; is t_s in seconds?")
    if np.max(np.abs(t)) > 1e12:
        raise TraceInputError(f"{source}: t_s beyond 1e12 s; is t_s in seconds?")
    for name, arr in (("x_um", x), ("y_um", y)):
        if arr is not None and np.max(np.abs(arr)) > MAX_ABS_POSITION_UM:
            raise TraceInputError(f"{source}: {name} beyond {MAX_ABS_POSITION_UM:g} µm; is it "
                                  "in µm?")
    return Trace(t, x, y, source, n_rows, n_bad, frame_s, time_source, tuple(notes))


# ---------------------------------------------------------------------------------------------
# Analysis (pure)
# ---------------------------------------------------------------------------------------------


def regular_samples(
    t_s: npt.ArrayLike,
    columns: Mapping[str, npt.ArrayLike],
    frame_s: float | None = None,
) -> tuple[dict[str, FloatArray], float, dict[str, Any]]:
    """Samples on a regular grid: ``(columns, step_s, info)``.

    When every step is within ±5 % of ``frame_s`` (default: the median step) the samples are
    used as recorded. Otherwise they are linearly interpolated onto ``t₀ + k·step`` — a Welch
    PSD and the autocorrelation need uniform sampling; interpolation slightly low-passes the
    samples it moves. ``info``: ``resampled``, ``method``, ``reason``, ``n_irregular_steps``,
    ``n_interpolated_in_gaps`` (grid points inside intervals longer than 1.5 steps).
    """
    t = np.asarray(t_s, dtype=float)
    dt = np.diff(t)
    step = float(np.median(dt)) if frame_s is None else float(frame_s)
    what = "the median step" if frame_s is None else "the given frame time"
    off = np.abs(dt / step - 1.0) > REGULAR_TOLERANCE
    n_off = int(off.sum())
    if n_off == 0:
        return ({k: np.asarray(v, dtype=float) for k, v in columns.items()}, step,
                {"resampled": False, "method": "as recorded (regular time stamps)",
                 "reason": f"all {dt.size} steps within ±{REGULAR_TOLERANCE:.0%} of {what} "
                           f"{step * 1e3:.4g} ms",
                 "n_irregular_steps": 0, "n_interpolated_in_gaps": 0})
    n = int(math.floor((t[-1] - t[0]) / step * (1 + 1e-12))) + 1
    grid = t[0] + step * np.arange(n, dtype=float)
    out = {k: np.interp(grid, t, np.asarray(v, dtype=float)) for k, v in columns.items()}
    seg = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, dt.size - 1)
    in_gap = int(np.count_nonzero(dt[seg] > 1.5 * step))
    info = {
        "resampled": True,
        "method": f"linear interpolation onto a regular grid of {step * 1e3:.4g} ms ({what})",
        "reason": f"{n_off} of {dt.size} time steps deviate from {step * 1e3:.4g} ms by more "
                  f"than {REGULAR_TOLERANCE:.0%} (steps {dt.min() * 1e3:.4g}–"
                  f"{dt.max() * 1e3:.4g} ms); spectra need uniform sampling",
        "n_irregular_steps": n_off,
        "n_interpolated_in_gaps": in_gap,
    }
    return out, step, info


def _none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _stiffness_nN_per_m(variance_um2: float, temperature_K: float) -> float:
    if not (math.isfinite(variance_um2) and variance_um2 > 0):
        return math.nan
    return theory.thermal_energy_J(temperature_K) / (variance_um2 * 1e-12) * 1e9


def _variance_with_error(x: FloatArray, n_blocks: int = 20) -> tuple[float, float]:
    """Variance about the mean and its standard error from ``n_blocks`` contiguous blocks."""
    var = float(np.var(x))
    k = min(n_blocks, x.size // 3)
    if k < 2:
        return var, math.nan
    blocks = np.array_split(x - np.mean(x), k)
    bv = np.array([np.mean(b**2) for b in blocks])
    return var, float(np.std(bv, ddof=1) / math.sqrt(k))


def _equipartition(x: FloatArray, temperature_K: float) -> FitResult:
    var, err = _variance_with_error(x)
    k = _stiffness_nN_per_m(var, temperature_K)
    if not var > 0:
        return failed("the positions do not vary (variance 0)", "")
    return checked({"variance_um2": var, "stiffness_nN_per_m": k},
                   {"variance_um2": err, "stiffness_nN_per_m": k * err / var},
                   "standard error of the variance from 20 contiguous blocks",
                   positive=("variance_um2", "stiffness_nN_per_m"))


def _psd_fit(spec: spectra.PowerSpectrum | None, exposure_s: float, temperature_K: float,
             why_no_spectrum: str) -> dict[str, Any]:
    if spec is None:
        return failed(why_no_spectrum).to_dict()
    fit = spectra.fit_lorentzian_psd(spec, exposure_s)
    out = fit.to_dict()
    if fit.ok:
        var, var_err = fit.params["variance_um2"], fit.stderr["variance_um2"]
        k = _stiffness_nN_per_m(var, temperature_K)
        out["stiffness_nN_per_m"] = _none(k)
        out["stiffness_nN_per_m_err"] = _none(k * var_err / var)
        out["relaxation_time_s"] = _none(1.0 / (2 * math.pi * fit.params["corner_frequency_hz"]))
    out["exposure_s"] = exposure_s
    return out


def _axis(x: FloatArray, step: float, exposure_s: float | None, temperature_K: float,
          nperseg: int) -> dict[str, Any]:
    eq = _equipartition(x, temperature_K)
    out: dict[str, Any] = {
        "mean_um": _none(float(np.mean(x))),
        "sigma_um": _none(float(np.std(x))),
        "equipartition": eq.to_dict(),
    }
    spec = None
    why = ""
    if np.ptp(x) > 0:
        spec = spectra.psd_welch(x, step, min(nperseg, x.size))
        out["psd_segments"] = spec.n_segments
        out["psd_nperseg"] = min(nperseg, x.size)
    else:
        why = "the positions do not vary: no spectrum"
    out["psd_fit"] = _psd_fit(spec, 0.0, temperature_K, why)
    if exposure_s:
        blurred = _psd_fit(spec, exposure_s, temperature_K, why)
        out["psd_fit_blur_corrected"] = blurred
        fc = blurred.get("corner_frequency_hz")
        if eq.ok and blurred["ok"] and fc:
            s = float(theory.motion_blur_factor(exposure_s, 1.0 / (2 * math.pi * fc)))
            var = eq.params["variance_um2"] / s
            k = _stiffness_nN_per_m(var, temperature_K)
            out["equipartition_blur_corrected"] = {
                "ok": True, "reason": None, "blur_factor": s, "variance_um2": var,
                "stiffness_nN_per_m": _none(k),
                "method": "measured variance / S(2π f_c t_e), f_c from the blur-corrected PSD "
                          "fit (Wong & Halvorsen 2006)"}
        else:
            out["equipartition_blur_corrected"] = failed(
                "needs the equipartition variance and the blur-corrected PSD fit").to_dict()
    return out


def _json_safe(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def check_temperature_K(temperature_K: float, source: str = "trace") -> None:
    """``TraceInputError`` unless ``0 < T ≤ 1000`` K and finite."""
    if not (isinstance(temperature_K, int | float) and math.isfinite(temperature_K)
            and 0 < temperature_K <= 1000):
        raise TraceInputError(f"{source}: temperature must be within (0, 1000] K, got "
                              f"{temperature_K}")


def analyze_trace(
    trace: Trace,
    temperature_K: float = theory.DEFAULT_TEMPERATURE_K,
    exposure_s: float | None = None,
    nperseg: int = 256,
    confinement_radius_um: float = 0.5,
    latency_s: float | None = None,
) -> dict[str, Any]:
    """Analyse a trace: regular grid, equipartition and PSD stiffness, corner frequency, D.

    Args:
        trace: from :func:`read_trace`.
        temperature_K: for ``k_BT`` (finite, 0 < T ≤ 1000 K).
        exposure_s: camera exposure (s, ``0 ≤ t_e ≤`` step): adds the blur-corrected PSD fit
            and equipartition; None or 0: no blur correction (said in the output).
        nperseg: Welch segment length (capped at the series length).
        confinement_radius_um, latency_s: the paper's confinement estimate ``√(2Dτ) = R``
            (latency default one step).

    Returns a JSON-ready dict (None for unavailable numbers): per axis ``x`` (and ``y``)
    ``equipartition``, ``psd_fit`` and, with an exposure, ``psd_fit_blur_corrected`` and
    ``equipartition_blur_corrected`` — each with ``ok``, ``reason``, values, ``*_err`` and the
    uncertainty ``method``; ``timestamps`` says whether and why the samples were resampled.
    Raises :class:`TraceInputError` for invalid arguments.
    """
    src = trace.source
    check_temperature_K(temperature_K, src)
    if not (isinstance(nperseg, int) and nperseg >= 8):
        raise TraceInputError(f"{src}: nperseg must be an integer >= 8, got {nperseg}")
    cols = {"x_um": trace.x_um}
    if trace.y_um is not None:
        cols["y_um"] = trace.y_um
    reg, step, info = regular_samples(trace.t_s, cols, trace.frame_s)
    te = 0.0 if exposure_s is None else float(exposure_s)
    if not (math.isfinite(te) and 0 <= te <= step * (1 + 1e-9)):
        raise TraceInputError(f"{src}: the exposure must be within [0, frame {step * 1e3:.4g} "
                              f"ms], got {te * 1e3:g} ms")
    te = min(te, step)
    lat = step if latency_s is None else float(latency_s)
    out: dict[str, Any] = {
        "kind": "trace",
        "source": src,
        "n_rows": trace.n_rows,
        "n_dropped_rows": trace.n_dropped,
        "notes": list(trace.notes),
        "time_source": trace.time_source,
        "timestamps": info,
        "n_samples": int(reg["x_um"].size),
        "frame_s": step,
        "duration_s": float(step * (reg["x_um"].size - 1)),
        "temperature_K": float(temperature_K),
        "exposure_s": te if te > 0 else None,
        "blur_correction": (f"exposure {te * 1e3:.4g} ms: blur-corrected fits beside the "
                            "uncorrected ones") if te > 0 else
                           "none (no exposure given: instantaneous positions assumed)",
        "x": _axis(reg["x_um"], step, te, temperature_K, nperseg),
    }
    if "y_um" in reg:
        out["y"] = _axis(reg["y_um"], step, te, temperature_K, nperseg)
    if confinement_radius_um > 0 and lat > 0:
        out["confinement"] = {
            "radius_um": confinement_radius_um, "latency_s": lat,
            "max_diffusion_um2_per_s": _none(float(
                theory.max_confinable_diffusion_um2_per_s(confinement_radius_um, lat))),
            "min_radius_nm": _none(float(theory.smallest_confinable_radius_nm(
                confinement_radius_um, lat, temperature_K))),
        }
    # the recommended numbers, named with their method
    best = out["x"].get("psd_fit_blur_corrected") if te > 0 else out["x"]["psd_fit"]
    out["recommended"] = {
        "method": ("PSD fit of the blur-corrected, aliased Lorentzian" if te > 0 else
                   "PSD fit of the aliased Lorentzian (no exposure given)"),
        "stiffness_x_nN_per_m": best.get("stiffness_nN_per_m") if best["ok"] else None,
        "corner_frequency_x_hz": best.get("corner_frequency_hz") if best["ok"] else None,
        "diffusion_x_um2_per_s": best.get("diffusion_um2_per_s") if best["ok"] else None,
        "reason": best["reason"],
    }
    return _json_safe(out)
