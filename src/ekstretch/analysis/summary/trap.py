"""The trap run (Fig. 3): its summary.json fields and the full trap analysis.

:func:`trap_summary_fields` (summary.json): the hold statistics of the ``hold`` frames
(:func:`hold_statistics`: RMS, stiffness, the diffusion coefficient with the applied motion
taken out) and the run's conditions. :func:`trap_summary` (``ekstretch analyze``, the report):
positional RMS, Gaussian fits of the displacement histograms, stiffness ``k = k_B T/σ²`` from
the RMS (and from the Gaussian width, the paper's wording), the motion-blur correction for the
camera exposure, and the paper's confinement estimate ``√(2Dτ) = R`` → ``D_max``, ``r_min`` at
the run's latency (one frame) or a given one. Plain trace tables are analysed the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from ekstretch.analysis import theory, trap_stats
from ekstretch.analysis.datasets import Trajectory
from ekstretch.analysis.summary.common import FloatArray, common_fields
from ekstretch.analysis.summary.common import json_float as _f
from ekstretch.data.reader import RunData

__all__ = ["ConfinementEstimate", "TrapSummary", "confinement_estimate", "hold_fields",
           "hold_statistics", "trap_summary", "trap_summary_fields"]



@dataclass(frozen=True)
class ConfinementEstimate:
    """The paper's estimate: an object is held within ``radius_um`` at ``latency_s`` while its
    RMS step per feedback cycle ``√(2Dτ)`` is at most the radius.

    Attributes:
        radius_um, latency_s: the criterion's inputs.
        max_diffusion_um2_per_s: ``D_max = R²/(2τ)``.
        min_radius_nm: smallest Stokes–Einstein radius ``k_B T/(6π η D_max)``.
    """

    radius_um: float
    latency_s: float
    max_diffusion_um2_per_s: float
    min_radius_nm: float


def confinement_estimate(
    radius_um: float,
    latency_s: float,
    temperature_K: float = theory.DEFAULT_TEMPERATURE_K,
    viscosity_Pa_s: float = theory.DEFAULT_VISCOSITY_PA_S,
) -> ConfinementEstimate:
    """:class:`ConfinementEstimate` for a radius (µm) and latency (s); τ = 10 ms, R = 0.5 µm
    give 12.5 µm²/s and 17.2 nm (the paper's "r ≈ 20 nm")."""
    if not (radius_um > 0 and latency_s > 0):
        raise ValueError("radius_um and latency_s must be > 0")
    return ConfinementEstimate(
        radius_um=float(radius_um),
        latency_s=float(latency_s),
        max_diffusion_um2_per_s=float(theory.max_confinable_diffusion_um2_per_s(radius_um,
                                                                               latency_s)),
        min_radius_nm=float(theory.smallest_confinable_radius_nm(
            radius_um, latency_s, temperature_K, viscosity_Pa_s)),
    )


@dataclass(frozen=True, eq=False)
class TrapSummary:
    """Statistics of the trapped part of a trajectory (Fig. 3).

    Attributes:
        stats: :class:`~ekstretch.analysis.trap_stats.TrapStatistics` (RMS about the mean,
            stiffness, blur correction).
        fit_x, fit_y: Gaussian fits of the displacement histograms (None if not fittable).
        confinement: the paper's confinement estimate at ``latency_s``.
        duration_s, n_lost: span of the trapped part (s) and frames missing in it.
        blur_corrected: whether an exposure was known (else the "corrected" values equal the
            measured ones).
    """

    stats: trap_stats.TrapStatistics
    fit_x: trap_stats.GaussianFit | None
    fit_y: trap_stats.GaussianFit | None
    confinement: ConfinementEstimate
    duration_s: float
    n_lost: int
    blur_corrected: bool

    def to_dict(self) -> dict[str, Any]:
        """Flat numbers (units in the keys; None for unavailable)."""
        s = self.stats
        out: dict[str, Any] = {
            "kind": "trap",
            "n_samples": s.n_samples,
            "n_lost_frames": self.n_lost,
            "duration_s": _f(self.duration_s),
            "frame_s": _f(s.frame_s),
            "exposure_s": _f(s.exposure_s),
            "temperature_K": _f(s.temperature_K),
            "mean_x_um": _f(s.mean_x_um),
            "mean_y_um": _f(s.mean_y_um),
            "sigma_x_um": _f(s.sigma_x_um),
            "sigma_y_um": _f(s.sigma_y_um),
            "stiffness_x_nN_per_m": _f(s.stiffness_x_nN_per_m),
            "stiffness_y_nN_per_m": _f(s.stiffness_y_nN_per_m),
            "blur_corrected": self.blur_corrected,
            "relaxation_time_x_s": _f(s.relaxation_time_x_s),
            "relaxation_time_y_s": _f(s.relaxation_time_y_s),
            "blur_factor_x": _f(s.blur_factor_x),
            "blur_factor_y": _f(s.blur_factor_y),
            "sigma_x_blur_corrected_um": _f(s.sigma_x_blur_corrected_um),
            "sigma_y_blur_corrected_um": _f(s.sigma_y_blur_corrected_um),
            "stiffness_x_blur_corrected_nN_per_m": _f(s.stiffness_x_blur_corrected_nN_per_m),
            "stiffness_y_blur_corrected_nN_per_m": _f(s.stiffness_y_blur_corrected_nN_per_m),
        }
        for axis, fit in (("x", self.fit_x), ("y", self.fit_y)):
            out[f"gaussian_sigma_{axis}_um"] = None if fit is None else _f(fit.sigma_um)
            out[f"gaussian_sigma_{axis}_err_um"] = None if fit is None else _f(fit.sigma_err_um)
            out[f"gaussian_centre_{axis}_um"] = None if fit is None else _f(fit.centre_um)
            out[f"stiffness_{axis}_gaussian_nN_per_m"] = (
                None if fit is None else _f(trap_stats.stiffness_nN_per_m(fit.sigma_um,
                                                                            s.temperature_K)))
        c = self.confinement
        out.update(
            confinement_radius_um=_f(c.radius_um),
            confinement_latency_s=_f(c.latency_s),
            confinement_max_diffusion_um2_per_s=_f(c.max_diffusion_um2_per_s),
            confinement_min_radius_nm=_f(c.min_radius_nm),
        )
        return out


def _gaussian_fit(x: FloatArray) -> trap_stats.GaussianFit | None:
    x = x[np.isfinite(x)]
    if x.size < 20 or not np.ptp(x) > 0:
        return None
    try:
        return trap_stats.fit_displacement_histogram(x, bins="auto")
    except (RuntimeError, ValueError):
        return None


def trap_summary(
    trajectory: Trajectory,
    exposure_s: float | None,
    temperature_K: float = theory.DEFAULT_TEMPERATURE_K,
    viscosity_Pa_s: float = theory.DEFAULT_VISCOSITY_PA_S,
    confinement_radius_um: float = 0.5,
    latency_s: float | None = None,
) -> TrapSummary:
    """Trap statistics of a trapped trajectory.

    Args:
        trajectory: positions on a regular grid (µm; y may be all-NaN for 1-D data).
        exposure_s: camera exposure (s) for the blur correction; None or 0 disables it.
        temperature_K, viscosity_Pa_s: for ``k_B T`` and the Stokes–Einstein radius.
        confinement_radius_um: radius of the confinement estimate (µm, paper: 0.5).
        latency_s: feedback latency of the estimate (s); default one frame (the loop's
            latency is exactly one frame).
    """
    x, y = trajectory.x_um, trajectory.y_um
    if not np.isfinite(x).sum() >= 3:
        raise ValueError("need at least 3 finite x samples")
    frame_s = trajectory.frame_s
    exp = 0.0 if exposure_s is None else float(exposure_s)
    if exp > frame_s * (1 + 1e-9):
        raise ValueError(f"exposure {exp:g} s is longer than the frame time {frame_s:g} s")
    exp = min(exp, frame_s)
    y_eff = y if trajectory.has_y else np.zeros_like(x)
    stats = trap_stats.trap_statistics(x, np.where(np.isfinite(x), y_eff, np.nan), frame_s,
                                       exposure_s=exp, temperature_K=temperature_K)
    if not trajectory.has_y:  # a 1-D table: no y statistics
        nan = math.nan
        stats = trap_stats.TrapStatistics(**{
            **stats.__dict__, "mean_y_um": nan, "sigma_y_um": nan, "stiffness_y_nN_per_m": nan,
            "relaxation_time_y_s": nan, "blur_factor_y": nan, "sigma_y_blur_corrected_um": nan,
            "stiffness_y_blur_corrected_nN_per_m": nan})
    return TrapSummary(
        stats=stats,
        fit_x=_gaussian_fit(x),
        fit_y=_gaussian_fit(y) if trajectory.has_y else None,
        confinement=confinement_estimate(confinement_radius_um, latency_s or frame_s,
                                         temperature_K, viscosity_Pa_s),
        duration_s=trajectory.duration_s,
        n_lost=trajectory.n_lost,
        blur_corrected=exp > 0,
    )


def hold_statistics(frames: pd.DataFrame, frame_s: float, exposure_s: float,
                    strain_rate_per_s: float, drift_um_per_s_per_V: float,
                    temperature_K: float, delay_frames: int) -> dict[str, Any]:
    """Trap statistics of the ``hold`` frames (µm, s, nN/m).

    ``diffusion_um2_per_s`` (± ``diffusion_err_um2_per_s``) comes from the x increments with the
    applied motion taken out — strain flow and the commanded drift from the recorded V1 − V2,
    acting after each frame's recorded delay — corrected for exposure averaging
    (:func:`ekstretch.analysis.trap_stats.diffusion_from_increments`).
    ``delay_frames``: 0 when the voltages recorded with frame n act from frame n on (``asap``),
    1 when they act one frame later (``frame`` timing).
    """
    from ekstretch.analysis.trap_stats import positional_rms_um, stiffness_nN_per_m

    hold = frames[frames["state"] == "hold"] if len(frames) else frames
    x = hold["x_um"].to_numpy(float) if len(hold) else np.zeros(0)
    y = hold["y_um"].to_numpy(float) if len(hold) else np.zeros(0)
    t = hold["t_s"].to_numpy(float) if len(hold) else np.zeros(0)
    ok = np.isfinite(x)
    out: dict[str, Any] = {
        "hold_frames": int(len(hold)),
        "trapped_s": float(t[-1] - t[0] + frame_s) if len(hold) else 0.0,
        "sigma_x_um": positional_rms_um(x[ok]) if ok.sum() > 1 else None,
        "sigma_y_um": positional_rms_um(y[ok]) if ok.sum() > 1 else None,
        "mean_x_um": float(np.mean(x[ok])) if ok.any() else None,
        "mean_y_um": float(np.mean(y[ok])) if ok.any() else None,
    }
    sx = out["sigma_x_um"]
    out["stiffness_x_nN_per_m"] = (float(stiffness_nN_per_m(sx, temperature_K))
                                   if sx else None)
    out["diffusion_um2_per_s"] = None
    if not (math.isfinite(strain_rate_per_s) and math.isfinite(drift_um_per_s_per_V)):
        out["diffusion_method"] = "not computed: no calibrated strain rate and drift per volt"
    elif len(hold) > 10:
        from ekstretch.analysis.trap_stats import diffusion_from_increments

        if "delay_s" in hold and np.isfinite(hold["delay_s"]).any():
            delay = float(np.nanmedian(hold["delay_s"].to_numpy(float))) / frame_s
        else:
            delay = float(delay_frames)
        dv = (hold["V1_V"].to_numpy(float) - hold["V2_V"].to_numpy(float)) / 2
        fit = diffusion_from_increments(t, x, dv, strain_rate_per_s, drift_um_per_s_per_V,
                                        frame_s, exposure_s, delay)
        d = fit.to_dict()
        out["diffusion_um2_per_s"] = d.get("diffusion_um2_per_s")
        out["diffusion_err_um2_per_s"] = d.get("diffusion_um2_per_s_err")
        out["diffusion_method"] = fit.method if fit.ok else f"failed: {fit.reason}"
    return out


def hold_fields(run: RunData, frames: pd.DataFrame, plan: dict[str, Any]) -> dict[str, Any]:
    s = run.settings
    cal = run.meta.get("calibration") or {}
    vs = float(plan.get("voltage_V", (s.get("control") or {}).get("stretch_voltage_V", 0.0)))
    timing = plan.get("timing", (s.get("control") or {}).get("timing", "asap"))
    strain = float(cal.get("strain_rate_per_s_per_V", math.nan)) * vs
    drift = float(cal.get("drift_um_per_s_per_V", math.nan))
    ts = s.get("timing") or {}
    out = hold_statistics(frames, float(ts["frame_s"]), float(ts["exposure_s"]), strain, drift,
                          float((s.get("device") or {}).get("temperature_K", 293.15)),
                          1 if timing == "frame" else 0)
    out.update(timing=timing, voltage_V=vs, gain_V_per_um=_f(plan.get("gain_V_per_um")),
               frame_time_s=float(ts["frame_s"]), exposure_s=float(ts["exposure_s"]),
               strain_rate_per_s=_f(strain), drift_um_per_s_per_V=_f(drift),
               reached_hold=bool(out["hold_frames"] > 0),
               diffusion_configured_um2_per_s=_f((s.get("object") or {}).get(
                   "diffusion_um2_per_s")))
    return out


def trap_summary_fields(run: RunData) -> dict[str, Any]:
    """summary.json of a trap run."""
    out = common_fields(run)
    out.update(hold_fields(run, run.frames, run.meta.get("plan") or {}))
    ends = run.of_kind("event", "segment_end")
    if ends:
        out["outcome"] = ends[-1]["data"].get("stop_reason")
    out["escaped"] = out.get("outcome") == "escaped"
    out["lost"] = out.get("outcome") == "lost"
    return out
