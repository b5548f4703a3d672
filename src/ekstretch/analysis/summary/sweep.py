"""The gain sweep (Fig. 4): its summary.json fields and the full sweep analysis.

:func:`sweep_rows` / :func:`sweep_summary_fields` (summary.json, sweep.parquet): per (timing,
gain) segment the hold statistics and the ringing frequency, the best gain per timing.
:func:`sweep_summary` (``ekstretch analyze``, the report): σ_x, σ_y per gain; Welch PSD of x per
gain; the paper's fit (:func:`ekstretch.analysis.spectra.fit_gain_sweep`) → ``γ_eff(g)``, its
line and x-intercept.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pandas as pd

from ekstretch.analysis import spectra, theory, trap_stats
from ekstretch.analysis.datasets import Trajectory
from ekstretch.analysis.summary.common import common_fields
from ekstretch.analysis.summary.common import json_float as _f
from ekstretch.analysis.summary.trap import hold_fields
from ekstretch.data.reader import RunData

__all__ = ["GainPoint", "SweepSummary", "longest_finite_run", "sweep_rows", "sweep_summary",
           "sweep_summary_fields"]



def longest_finite_run(x: npt.ArrayLike) -> tuple[int, int]:
    """``(start, stop)`` of the longest run of consecutive finite samples (stop exclusive)."""
    ok = np.concatenate([[False], np.isfinite(np.asarray(x, dtype=float)), [False]])
    d = np.diff(ok.astype(np.int8))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    if starts.size == 0:
        return 0, 0
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])


@dataclass(frozen=True, eq=False)
class GainPoint:
    """One gain of a sweep.

    Attributes:
        gain_V_per_um: proportional gain.
        sigma_x_um, sigma_y_um: positional RMS about the mean (µm).
        stiffness_x_nN_per_m: ``k_B T/σ_x²``.
        n_samples: finite x samples held.
        ringing_hz: PSD peak frequency (NaN without ringing; see
            :func:`~ekstretch.analysis.spectra.ringing_frequency_hz`).
        spectrum: Welch PSD of x over the longest gap-free stretch (None if < 8 samples).
    """

    gain_V_per_um: float
    sigma_x_um: float
    sigma_y_um: float
    stiffness_x_nN_per_m: float
    n_samples: int
    ringing_hz: float
    spectrum: spectra.PowerSpectrum | None


@dataclass(frozen=True, eq=False)
class SweepSummary:
    """A gain sweep (Fig. 4).

    Attributes:
        points: per gain, ascending.
        fit: the paper's gain-sweep fit over the gains with a spectrum (None if < 2).
        fit_error: why there is no fit.
        voltage_V: stretching voltage of the sweep (NaN if unknown).
        nperseg: Welch segment length (samples).
    """

    points: tuple[GainPoint, ...]
    fit: spectra.GainSweepFit | None
    fit_error: str | None
    voltage_V: float
    nperseg: int

    @property
    def fitted_points(self) -> tuple[GainPoint, ...]:
        """The points that entered the fit (those with a spectrum), in fit order."""
        return tuple(p for p in self.points if p.spectrum is not None)

    def to_dict(self) -> dict[str, Any]:
        """Per-gain table plus the fit (units in the keys)."""
        rows = []
        fitted = {p.gain_V_per_um: i for i, p in enumerate(self.fitted_points)}
        for p in self.points:
            row: dict[str, Any] = {
                "gain_V_per_um": _f(p.gain_V_per_um),
                "sigma_x_um": _f(p.sigma_x_um),
                "sigma_y_um": _f(p.sigma_y_um),
                "stiffness_x_nN_per_m": _f(p.stiffness_x_nN_per_m),
                "n_samples": p.n_samples,
                "ringing_hz": _f(p.ringing_hz),
                "gamma_eff_per_s": None,
                "gamma_eff_err_per_s": None,
                "omega0_rad_per_s": None,
            }
            if self.fit is not None and p.gain_V_per_um in fitted:
                i = fitted[p.gain_V_per_um]
                row.update(gamma_eff_per_s=_f(self.fit.gamma_eff_per_s[i]),
                           gamma_eff_err_per_s=_f(self.fit.gamma_eff_err_per_s[i]),
                           omega0_rad_per_s=_f(self.fit.omega0_rad_per_s[i]))
            rows.append(row)
        good = [p for p in self.points if math.isfinite(p.sigma_x_um)]
        best = min(good, key=lambda p: p.sigma_x_um) if good else None
        out: dict[str, Any] = {
            "kind": "sweep",
            "voltage_V": _f(self.voltage_V),
            "n_gains": len(self.points),
            "best_gain_V_per_um": None if best is None else _f(best.gain_V_per_um),
            "best_sigma_x_um": None if best is None else _f(best.sigma_x_um),
            "gains": rows,
            "fit_error": self.fit_error,
        }
        f = self.fit
        out.update(
            instability_gain_V_per_um=None if f is None else _f(f.instability_gain_V_per_um),
            instability_gain_err_V_per_um=None if f is None
            else _f(f.instability_gain_err_V_per_um),
            gamma_eff_slope_per_s_per_V_per_um=None if f is None
            else _f(f.slope_per_s_per_V_per_um),
            gamma_eff_intercept_per_s=None if f is None else _f(f.intercept_per_s),
            reference_gain_V_per_um=None if f is None
            else _f(f.gains_V_per_um[f.reference_index]),
            reference_amplitude=None if f is None else _f(f.reference.amplitude),
            reference_natural_frequency_hz=None if f is None
            else _f(f.reference.natural_frequency_hz),
        )
        return out


def sweep_summary(
    held: Mapping[float, Trajectory],
    nperseg: int = 256,
    f_min_hz: float | None = None,
    f_max_hz: float | None = None,
    voltage_V: float = math.nan,
    temperature_K: float = theory.DEFAULT_TEMPERATURE_K,
) -> SweepSummary:
    """Per-gain statistics and the paper's fit of the x spectra.

    Args:
        held: gain (V/µm) → trapped trajectory.
        nperseg: Welch segment length (capped at each gap-free stretch's length).
        f_min_hz, f_max_hz: frequency band of the oscillator fits (default all bins > 0).
        voltage_V: recorded with the result.
        temperature_K: for the stiffness.
    """
    points = []
    for g in sorted(held):
        tr = held[g]
        x = tr.x_um
        n = int(np.isfinite(x).sum())
        a, b = longest_finite_run(x)
        seg = x[a:b]
        spec = spectra.psd_welch(seg, tr.frame_s, nperseg) if seg.size >= 8 else None
        sx = trap_stats.positional_rms_um(x)
        try:
            ring = spectra.ringing_frequency_hz(seg, tr.frame_s, min(nperseg, seg.size)) \
                if seg.size >= 64 else math.nan
        except ValueError:
            ring = math.nan
        points.append(GainPoint(
            gain_V_per_um=float(g), sigma_x_um=sx,
            sigma_y_um=trap_stats.positional_rms_um(tr.y_um) if tr.has_y else math.nan,
            stiffness_x_nN_per_m=float(trap_stats.stiffness_nN_per_m(sx, temperature_K)),
            n_samples=n, ringing_hz=ring, spectrum=spec,
        ))
    fit_pts = [p for p in points if p.spectrum is not None and p.gain_V_per_um > 0]
    fit, err = None, None
    if len({p.gain_V_per_um for p in fit_pts}) < 2:
        err = "need spectra at two or more distinct positive gains"
    else:
        try:
            fit = spectra.fit_gain_sweep([p.spectrum for p in fit_pts],  # type: ignore[misc]
                                         [p.gain_V_per_um for p in fit_pts], f_min_hz, f_max_hz)
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
            err = f"gain-sweep fit failed: {exc}"
    return SweepSummary(tuple(points), fit, err, float(voltage_V), int(nperseg))


def sweep_rows(run: RunData) -> pd.DataFrame:
    """One row per (timing, gain) segment of a sweep: its hold statistics and ringing."""
    from ekstretch.analysis.spectra import ringing_frequency_hz

    plan = run.meta.get("plan") or {}
    starts = {d["data"]["segment"]: d["data"] for d in run.of_kind("event", "segment_start")}
    ends = {d["data"]["segment"]: d["data"] for d in run.of_kind("event", "segment_end")}
    rows = []
    frame_s = float(run.settings["timing"]["frame_s"])
    for seg, info in sorted(starts.items()):
        if seg not in ends:
            continue
        fr = run.frames[run.frames["segment"] == seg] if len(run.frames) else run.frames
        seg_plan = {**plan, "gain_V_per_um": info["gain_V_per_um"], "timing": info["timing"]}
        r = hold_fields(run, fr, seg_plan)
        hold = fr[fr["state"] == "hold"] if len(fr) else fr
        x = hold["x_um"].to_numpy(float) if len(hold) else np.zeros(0)
        x = x[np.isfinite(x)]
        r["ringing_hz"] = _f(ringing_frequency_hz(x, frame_s)) if x.size >= 256 else None
        r.update(segment=int(seg), stop_reason=ends[seg].get("stop_reason"),
                 error=ends[seg].get("error"))
        rows.append(r)
    return pd.DataFrame(rows)


def sweep_summary_fields(run: RunData) -> dict[str, Any]:
    """summary.json of a sweep run (the table of rows is sweep.parquet)."""
    out = common_fields(run)
    plan = run.meta.get("plan") or {}
    df = sweep_rows(run)
    out.update(voltage_V=_f(plan.get("voltage_V")), timings=plan.get("timings"),
               gains_V_per_um=plan.get("gains_V_per_um"), hold_s_per_gain=_f(plan.get("hold_s")),
               segments_done=int(len(df)))
    for tm in plan.get("timings") or []:
        sub = df[(df["timing"] == tm) & (df["stop_reason"] == "completed")] if len(df) else df
        sub = sub[sub["sigma_x_um"].notna()] if len(sub) else sub
        best = (sub.iloc[int(np.argmin(sub["sigma_x_um"].to_numpy(float)))] if len(sub)
                else None)
        out[f"best_gain_V_per_um_{tm}"] = None if best is None else _f(best["gain_V_per_um"])
        out[f"best_sigma_x_um_{tm}"] = None if best is None else _f(best["sigma_x_um"])
    return out
