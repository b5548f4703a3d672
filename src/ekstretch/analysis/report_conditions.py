"""The experimental conditions of a run, and which of its numbers only the twin can know.

:func:`conditions` reads a run's start document (``run.json``, via
:func:`ekstretch.data.reader.open_run`'s ``meta``) and its ``summary.json`` and returns the rows
of the conditions table every report starts with: object, seed, voltages and gain, frame and
exposure timing, controller, strain rate and Weissenberg number where defined, calibration
(method, when, values with their uncertainties), backend, hardware profile, software version.
Each row names its quantity once, as summary.json does (``voltage_V``, ``strain_rate_per_s``,
…); a quantity summary.json does not carry is named by its path in run.json
(``settings.object.relaxation_time_s``, ``calibration.pixel_um``).

:func:`is_truth_key` tells the twin's ground truth (``true_*``, ``truth_*``, the flag scores
and the sort purity/recovery measured against the true classes) from measured numbers, so
reports keep it out of their main tables. Pure; no I/O.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

__all__ = ["Condition", "conditions", "is_truth_key", "split_truth", "weissenberg_number"]

_TRUTH = re.compile(r"^(true_|truth_)|_true_count$|_flag_(precision|recall|agreement)$|"
                    r"^(purity|recovery|misclassified)(_|$)|^diffusion_configured_")


def is_truth_key(key: str) -> bool:
    """Whether a summary key is known only from the twin's ground truth."""
    return bool(_TRUTH.search(key))


def split_truth(d: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(measured, truth)`` parts of a flat summary dict."""
    measured = {k: v for k, v in d.items() if not is_truth_key(k)}
    truth = {k: v for k, v in d.items() if is_truth_key(k)}
    return measured, truth


@dataclass(frozen=True)
class Condition:
    """One row of the conditions table: ``key`` (summary.json's name, or the run.json path),
    ``value``, ``meaning`` (plain words) and ``source`` (``summary.json`` / ``run.json``)."""

    key: str
    value: Any
    meaning: str
    source: str


def _num(v: Any) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def weissenberg_number(strain_rate_per_s: float | None,
                       relaxation_time_s: float | None) -> float | None:
    """``Wi = ε̇·τ`` (None unless both are known and τ > 0)."""
    e, tau = _num(strain_rate_per_s), _num(relaxation_time_s)
    if e is None or tau is None or not tau > 0:
        return None
    return e * tau


def _plus_minus(v: Any, err: Any) -> Any:
    e = _num(err)
    return v if e is None or _num(v) is None else f"{float(v):.4g} ± {e:.2g}"


def conditions(meta: dict[str, Any], summary: dict[str, Any] | None) -> list[Condition]:
    """The conditions table of a run (``meta``: run.json; ``summary``: summary.json)."""
    s = summary or {}
    settings = meta.get("settings") or {}
    plan = meta.get("plan") or {}
    obj = settings.get("object") or {}
    timing = settings.get("timing") or {}
    control = settings.get("control") or {}
    device = settings.get("device") or {}
    cal = meta.get("calibration") or {}
    kind = meta.get("run_kind") or s.get("run_kind")
    rows: list[Condition] = []

    def add(key: str, value: Any, meaning: str, source: str = "summary.json") -> None:
        if value is not None and value != "" and value != {}:
            rows.append(Condition(key, value, meaning, source))

    def summ(key: str, meaning: str, fallback: Any = None, source: str = "run.json") -> None:
        if s.get(key) is not None:
            add(key, s[key], meaning)
        else:
            add(key, fallback, meaning, source)

    summ("run_kind", "protocol", kind)
    summ("object", "object preset", obj.get("name"))
    if kind == "sort":
        summ("mixture", "sample: presets and abundances", plan.get("mixture"))
    summ("seed", "random seed (same command + seed → same run)", meta.get("seed"))
    add("wall_time_iso", meta.get("wall_time_iso"), "started (wall clock)", "run.json")
    summ("sessions", "sessions (a resumed run has several)", meta.get("sessions"))
    # voltages, gain, controller
    if kind in ("trap", "calibrate"):
        summ("voltage_V", "stretching voltage Vs = (V1 + V2)/2, V", plan.get("voltage_V"))
    if kind == "sweep":
        summ("voltage_V", "stretching voltage Vs, V", plan.get("voltage_V"))
        summ("gains_V_per_um", "gains swept, V/µm", plan.get("gains_V_per_um"))
        summ("timings", "loop timings swept", plan.get("timings"))
        summ("hold_s_per_gain", "hold per gain, s", plan.get("hold_s"))
    if kind in ("stretch", "sort"):
        summ("search_voltage_V", "Vs while searching and capturing, V", plan.get("search_V"))
        summ("stretch_voltage_V", "Vs while stretching, V", plan.get("stretch_V"))
        summ("equilibrate_s", "field-off equilibration before stretching, s",
             plan.get("equilibrate_s"))
        summ("duration_s", "planned experiment time, s", plan.get("duration_s"))
    if kind == "sort":
        summ("classifier", "sorting classifier", (plan.get("classifier") or {}).get("name"))
        summ("threshold", "classifier threshold (in its feature's units)",
             (plan.get("classifier") or {}).get("threshold"))
        sort = plan.get("sort") or {}
        add("plan.sort.relax_s", sort.get("relax_s"), "field-off relaxation after the "
            "decision, s", "run.json")
    inst = plan.get("instrument_plan") or {}  # a calibration's own protocol settings
    if kind == "calibrate":
        add("plan.instrument_plan.step_V", inst.get("step_V"), "open-loop step d of "
            "V1 = Vs ± d, V", "run.json")
        add("plan.instrument_plan.streak_s", inst.get("streak_s"), "streak (long exposure) "
            "length, s", "run.json")
        add("plan.max_duration_s", plan.get("max_duration_s"), "give up after, s", "run.json")
    if kind != "sweep":
        summ("gain_V_per_um", "proportional gain, V/µm",
             inst.get("gain_V_per_um", plan.get("gain_V_per_um",
                                                control.get("gain_V_per_um"))))
    summ("controller", "feedback law", plan.get("controller", control.get("controller")))
    summ("timing", "loop timing (asap: act right after tracking; frame: one-frame latency)",
         plan.get("timing", control.get("timing")))
    summ("frame_time_s", "camera frame period, s", timing.get("frame_s"))
    summ("exposure_s", "camera exposure per frame, s", timing.get("exposure_s"))
    add("settings.device.temperature_K", device.get("temperature_K"), "temperature, K",
        "run.json")
    add("settings.device.viscosity_Pa_s", device.get("viscosity_Pa_s"), "viscosity, Pa·s",
        "run.json")
    # flow: strain rate and Weissenberg number
    v_stretch = _num(plan.get("stretch_V") if kind in ("stretch", "sort")
                     else plan.get("voltage_V"))
    rate_per_V = _num(cal.get("strain_rate_per_s_per_V"))
    strain = (rate_per_V * v_stretch if rate_per_V is not None and v_stretch is not None
              else None)
    if kind != "sweep":
        summ("strain_rate_per_s", "strain rate ε̇ at the stretching voltage (calibrated "
             "ε̇ per volt × Vs), 1/s", strain)
    tau = _num(obj.get("relaxation_time_s"))
    if tau and kind != "sort":  # a sort mixture has one τ per preset
        add("settings.object.relaxation_time_s", tau, "longest relaxation time τ of the "
            "object (its settings), s", "run.json")
        add("settings.object.contour_length_um", obj.get("contour_length_um"),
            "stained contour length, µm", "run.json")
        summ("weissenberg_number", "Wi = ε̇·τ while stretching",
             weissenberg_number(s.get("strain_rate_per_s", strain), tau))
    add("settings.object.diameter_um", obj.get("diameter_um") if obj.get("kind") != "dna"
        else None, "bead diameter, µm", "run.json")
    # calibration
    if cal:
        add("calibration.method", cal.get("method"), "how the calibration was obtained "
            "(truth: the twin's exact values)", "run.json")
        add("calibration.timestamp", cal.get("timestamp"), "when it was measured", "run.json")
        add("calibration.strain_rate_per_s_per_V",
            _plus_minus(cal.get("strain_rate_per_s_per_V"),
                        cal.get("strain_rate_sigma_per_s_per_V")),
            "strain rate per volt of Vs, 1/(s·V)", "run.json")
        add("calibration.drift_um_per_s_per_V",
            _plus_minus(cal.get("drift_um_per_s_per_V"), cal.get("drift_sigma_um_per_s_per_V")),
            "x drift per volt of (V1 − V2)/2, µm/(s·V)", "run.json")
        stag = cal.get("stagnation_px")
        if stag is not None:
            sig = cal.get("stagnation_sigma_px") or [None, None]
            add("calibration.stagnation_px",
                ", ".join(str(_plus_minus(v, e)) for v, e in zip(stag, sig, strict=False)),
                "stagnation point on the sensor (col, row), px", "run.json")
        add("calibration.pixel_um", cal.get("pixel_um"), "pixel size in the sample, µm",
            "run.json")
        add("calibration.software_version", cal.get("software_version"),
            "software that measured it", "run.json")
    # instrument and software
    summ("backend", "instrument (sim: the digital twin on virtual time)", meta.get("backend"))
    summ("hardware_profile", "hardware profile (none: the twin)", meta.get("hardware_profile")
         or "none")
    summ("software_version", "ekstretch version that recorded the run",
         meta.get("software_version"))
    return rows
