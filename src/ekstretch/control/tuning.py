"""Automatic tuning of the trap controllers, and the exact theory of the P trap it starts from.

Units: µm, s, V. Two pieces:

* :func:`proportional_sigma_theory` — exact stationary σ of the proportional camera trap for
  *any* actuation delay in [0, tₛ] and exposure in [0, tₛ] (the AR(1)/AR(2) forms of
  :mod:`ekstretch.analysis.theory` are the special cases tₑ = 0 with delay 0 or tₛ). The state
  at the end of each exposure, ``[x, z, u_prev]`` (position, exposure-mean, drift velocity
  acting then), follows a linear map per frame, built from the exact constant-voltage
  transitions of :func:`ekstretch.control.predictive.segment_transition`; the variance is the
  solution of the discrete Lyapunov equation.
* :func:`tune_proportional` — measure σx on a trapped object at a few gains around the
  theoretical optimum (a short sweep) and fit the theoretical σ(G) curve, with a free
  loop-gain scale, to the measured σx; :func:`tune_predictive` — hold the object with the
  adaptive predictive controller and read back its converged strain-rate and drift
  coefficients, with D rescaled from the innovation variance.

Each hold is a trap protocol run on the run engine through a *hold function*
``hold(params, controller, timing, info) → summary``: :func:`memory_hold` keeps the records in
memory (:func:`run_trap`: tests, notebooks, benchmarks); :class:`SegmentedHolds` runs each
hold as one segment of an
:class:`~ekstretch.engine.run.ExperimentRun` (``ekstretch tune`` writes a run folder with one
segment per tuning hold, like ``ekstretch sweep``), and computes its summary from the
segment's frame records.

Results are stored in the calibration's ``extra["tuning"][controller]`` (see
:func:`with_tuning`), which the trap and sweep commands read back.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.linalg import solve_discrete_lyapunov
from scipy.optimize import minimize_scalar

from ekstretch.control.predictive import segment_transition

if TYPE_CHECKING:
    from ekstretch.protocols.trap import TrapParams

HoldFunction = Callable[[Any, Any, str, dict[str, Any]], dict[str, Any]]
"""``hold(trap_params, controller, timing, info) → summary`` of one tuning hold: the hold
statistics of :func:`ekstretch.analysis.summary.trap.hold_statistics` plus ``stop_reason``,
``error``, ``frames``; ``info`` names the hold (``label``, ``gain_V_per_um``)."""

__all__ = [
    "HoldFunction",
    "SegmentedHolds",
    "TrapRun",
    "asap_delay_s",
    "memory_hold",
    "proportional_optimum_theory",
    "proportional_sigma_theory",
    "run_trap",
    "tune_predictive",
    "tune_proportional",
    "tuned_gain_V_per_um",
    "with_tuning",
]


def proportional_sigma_theory(
    gain_V_per_um: float,
    drift_um_per_s_per_V: float,
    strain_rate_per_s: float,
    diffusion_um2_per_s: float,
    frame_s: float,
    exposure_s: float = 0.0,
    delay_s: float | None = None,
    meas_noise_um: float = 0.0,
) -> tuple[float, float]:
    """Stationary σ of the P trap: ``(true exposure-mean σ, measured σ)`` in µm.

    The voltages from frame n act from ``delay_s`` after the end of its exposure for one frame
    (``delay_s = frame_s``, the default, is the paper's one-frame latency; the ``asap`` timing
    is :func:`asap_delay_s`). The measurement is the exposure mean plus white localisation
    noise of RMS ``meas_noise_um``. Returns ``(inf, inf)`` when the loop is unstable.
    """
    ts, te = float(frame_s), float(exposure_s)
    dl = ts if delay_s is None else float(delay_s)
    if not (ts > 0 and 0 <= te <= ts and 0 <= dl <= ts):
        raise ValueError(f"need frame_s > 0, 0 ≤ exposure_s, delay_s ≤ frame_s; got "
                         f"{frame_s}, {exposure_s}, {delay_s}")
    kappa = gain_V_per_um * drift_um_per_s_per_V
    # Y = [x, I, u_prev, u_new, r] during the frame after the exposure of frame n ends
    m0 = np.zeros((5, 3))
    m0[0, 0] = 1.0
    m0[2, 2] = 1.0
    m0[3, 1] = -kappa
    n0 = np.zeros(5)
    n0[3] = -kappa
    a = np.eye(5)
    w = np.zeros((5, 5))
    cuts = sorted({0.0, min(dl, ts), ts - te, ts})
    for s, e in zip(cuts[:-1], cuts[1:], strict=True):
        if abs(s - (ts - te)) < 1e-12 * ts:  # the next exposure starts: I = 0
            reset = np.eye(5)
            reset[1, 1] = 0.0
            a, w = reset @ a, reset @ w @ reset.T
        h = e - s
        if h <= 0:
            continue
        tr = segment_transition(strain_rate_per_s, h, diffusion_um2_per_s)
        vel = 2 if s < dl - 1e-12 * ts else 3
        t = np.eye(5)
        t[:2, :2] = tr.phi
        t[:2, vel] = tr.gamma
        q = np.zeros((5, 5))
        q[:2, :2] = tr.q
        a, w = t @ a, t @ w @ t.T + q
    if te == 0:
        reset = np.eye(5)
        reset[1, 1] = 0.0
        a, w = reset @ a, reset @ w @ reset.T
    # S' = [x, z, u_new]
    out = np.zeros((3, 5))
    out[0, 0] = 1.0
    out[2, 3] = 1.0
    if te > 0:
        out[1, 1] = 1.0 / te
    else:
        out[1, 0] = 1.0
    big_a = out @ a @ m0
    big_w = out @ w @ out.T + np.outer(out @ a @ n0, out @ a @ n0) * meas_noise_um**2
    if np.max(np.abs(np.linalg.eigvals(big_a))) >= 1.0 - 1e-12:
        return math.inf, math.inf
    cov = solve_discrete_lyapunov(big_a, big_w)
    var = float(cov[1, 1])
    return math.sqrt(var), math.sqrt(var + meas_noise_um**2)


def proportional_optimum_theory(
    drift_um_per_s_per_V: float,
    strain_rate_per_s: float,
    diffusion_um2_per_s: float,
    frame_s: float,
    exposure_s: float = 0.0,
    delay_s: float | None = None,
    meas_noise_um: float = 0.0,
) -> tuple[float, float]:
    """``(gain V/µm, true σ µm)`` minimising :func:`proportional_sigma_theory`."""
    g_hi = 2.5 / (drift_um_per_s_per_V * frame_s)

    def f(g: float) -> float:
        s = proportional_sigma_theory(g, drift_um_per_s_per_V, strain_rate_per_s,
                                      diffusion_um2_per_s, frame_s, exposure_s, delay_s,
                                      meas_noise_um)[0]
        return s if math.isfinite(s) else 1e9

    grid = np.linspace(g_hi / 200, g_hi, 200)
    vals = [f(g) for g in grid]
    k = int(np.argmin(vals))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    res = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    return float(res.x), float(res.fun)


def asap_delay_s(settings: Any) -> float:
    """Expected actuation delay of the ``asap`` timing, s: readout and transfer of the
    tracking ROI plus the processing time charged by the loop (the twin's camera model)."""
    cam = settings.device.camera
    roi = settings.tracking.roi_px
    return cam.readout_s(roi) + cam.transfer_s(roi * roi) + settings.control.processing_s


def _delay_for(settings: Any, timing: str) -> float:
    return settings.timing.frame_s if timing == "frame" else asap_delay_s(settings)


def _parabola_vertex(x: Sequence[float], y: Sequence[float]) -> float:
    """Vertex of the parabola through the minimum and its neighbours (clipped to them)."""
    xs, ys = np.asarray(x, float), np.asarray(y, float)
    k = int(np.argmin(ys))
    if k == 0 or k == xs.size - 1:
        return float(xs[k])
    c = np.polyfit(xs[k - 1:k + 2], ys[k - 1:k + 2], 2)
    if not c[0] > 0:
        return float(xs[k])
    return float(np.clip(-c[1] / (2 * c[0]), xs[k - 1], xs[k + 1]))


def _trap_params(settings: Any, vs_V: float, hold_s: float, capture_gain: float | None) -> Any:
    from ekstretch.protocols.trap import TrapParams

    t = settings.tracking
    return TrapParams(vs_V=vs_V, hold_s=hold_s, search_px=t.search_px, roi_px=t.roi_px,
                      min_intensity=t.min_intensity, max_jump_um=t.jump_um,
                      capture_gain_V_per_um=capture_gain)


def _common(settings: Any, calibration: Any, vs_V: float, timing: str) -> dict[str, Any]:
    ts = settings.timing
    return {"object": settings.object.name, "voltage_V": float(vs_V), "timing": timing,
            "frame_s": float(ts.frame_s), "exposure_s": float(ts.exposure_s),
            "delay_s": _delay_for(settings, timing),
            "strain_rate_per_s": float(calibration.strain_rate_per_s_per_V * vs_V)}


def tune_proportional(
    instrument: Any,
    settings: Any,
    calibration: Any,
    vs_V: float,
    timing: str = "asap",
    hold_s: float = 15.0,
    factors: Sequence[float] = (0.55, 0.7, 0.85, 1.0, 1.15, 1.3),
    progress: Callable[[str], None] | None = None,
    hold: HoldFunction | None = None,
) -> dict[str, Any]:
    """Pick the P gain that minimises the measured σx on a trapped object.

    The gains scanned are ``factors`` × the theoretical optimum for the calibrated drift and
    strain rate, the configured D, exposure and expected delay; each is held for ``hold_s``
    (search and capture first, like ``ekstretch sweep``). The chosen gain comes from fitting the
    theoretical σ(G) curve, with a free amplitude and a free scale of the loop gain G·c, to all
    measured σx (robust to the noise of short holds); the vertex of the parabola through the
    lowest σx and its neighbours is reported as ``parabola_gain_V_per_um``. Returns a flat dict with
    ``gain_V_per_um``, ``theory_gain_V_per_um``, ``scan`` (one entry per gain) and the run
    conditions. ``hold`` runs each hold (default: :func:`memory_hold`).
    """
    from ekstretch.control.controllers import ProportionalController

    hold = hold or memory_hold(instrument, settings, calibration)
    base = _common(settings, calibration, vs_V, timing)
    c = float(calibration.drift_um_per_s_per_V)
    g0, s0 = proportional_optimum_theory(
        c, base["strain_rate_per_s"], settings.object.diffusion_um2_per_s, base["frame_s"],
        base["exposure_s"], base["delay_s"])
    lo, hi = _stable_gain_range(c, base, settings.object.diffusion_um2_per_s)
    gains = sorted({round(float(np.clip(f * g0, lo, hi)), 4) for f in factors})
    scan = []
    for g in gains:
        if progress is not None:
            progress(f"G = {g:g} V/µm")
        ctrl = ProportionalController(g, vs_V, settings.device.electronics.v_max_V)
        sm = hold(_trap_params(settings, vs_V, hold_s, g0), ctrl, timing,
                  {"label": f"gain {g:g} V/µm", "gain_V_per_um": g})
        scan.append({"gain_V_per_um": g, "sigma_x_um": _float(sm["sigma_x_um"]),
                     "hold_frames": int(sm["hold_frames"]), "stop_reason": sm["stop_reason"],
                     "theory_sigma_x_um": proportional_sigma_theory(
                         g, c, base["strain_rate_per_s"], settings.object.diffusion_um2_per_s,
                         base["frame_s"], base["exposure_s"], base["delay_s"])[0]})
        if sm["stop_reason"] in ("error", "camera_timeout", "voltage_limit",
                                 "processing_overrun", "interrupted", "terminated"):
            raise RuntimeError(f"tuning run at G={g:g} V/µm failed: {sm['stop_reason']} "
                               f"({sm['error']})")
    ok = [r for r in scan if r["stop_reason"] == "completed" and math.isfinite(r["sigma_x_um"])]
    if not ok:
        raise RuntimeError("no tuning run held the object to the end; check the calibration")
    gs = [r["gain_V_per_um"] for r in ok]
    var = [r["sigma_x_um"] ** 2 for r in ok]
    vertex = _parabola_vertex(gs, var)
    scale = _fit_loop_gain_scale(gs, var, c, base, settings.object.diffusion_um2_per_s)
    best = float(np.clip(g0 / scale, min(gs), max(gs))) if scale is not None else vertex
    return {**base, "controller": "proportional", "gain_V_per_um": best,
            "theory_gain_V_per_um": g0, "theory_sigma_x_um": s0,
            "parabola_gain_V_per_um": vertex,
            "loop_gain_scale": math.nan if scale is None else scale,
            "best_measured_sigma_x_um": min(r["sigma_x_um"] for r in ok),
            "hold_s_per_gain": hold_s, "scan": scan}


def _fit_loop_gain_scale(
    gains: Sequence[float], variances: Sequence[float], c: float, base: dict[str, Any], d: float
) -> float | None:
    """Scale s of the loop gain (G·c → s·G·c) that best explains the measured variances.

    Fits ``log σ²_meas(G) = log A + log σ²_theory(s·G)`` (A absorbs a wrong D, blur and
    localisation noise) over s ∈ [0.4, 2.5]; the measured optimum is then ``G*_theory / s``.
    Needs at least three gains; returns None when no s gives finite theory at all gains.
    """
    if len(gains) < 3:
        return None
    y = np.log(np.asarray(variances, float))
    best, best_sse = None, math.inf
    for sc in np.exp(np.linspace(math.log(0.4), math.log(2.5), 121)):
        th = [proportional_sigma_theory(sc * g, c, base["strain_rate_per_s"], d, base["frame_s"],
                                        base["exposure_s"], base["delay_s"])[0] for g in gains]
        if not all(math.isfinite(t) for t in th):
            continue
        r = y - 2.0 * np.log(th)
        sse = float(np.sum((r - r.mean()) ** 2))
        if sse < best_sse:
            best, best_sse = float(sc), sse
    return best


def _stable_gain_range(c: float, base: dict[str, Any], d: float) -> tuple[float, float]:
    """Gains (V/µm) with a finite theoretical σ, found on a grid up to 3/(c·tₛ)."""
    grid = np.linspace(0.01, 3.0, 300) / (c * base["frame_s"])
    ok = [g for g in grid if math.isfinite(proportional_sigma_theory(
        g, c, base["strain_rate_per_s"], d, base["frame_s"], base["exposure_s"],
        base["delay_s"])[0])]
    if not ok:
        raise RuntimeError("no stable proportional gain at this voltage and frame time")
    return 0.9 * ok[0] + 0.1 * ok[-1], 0.15 * ok[0] + 0.85 * ok[-1]


def tune_predictive(
    instrument: Any,
    settings: Any,
    calibration: Any,
    vs_V: float,
    timing: str = "asap",
    hold_s: float = 30.0,
    progress: Callable[[str], None] | None = None,
    hold: HoldFunction | None = None,
) -> dict[str, Any]:
    """Model parameters of the predictive controller from a hold on a trapped object.

    One hold with adaptation on gives the converged strain-rate and drift coefficients; the
    diffusion coefficient is rescaled so that the mean innovation variance matches the filter's
    prediction (``D ← D·(⟨ν²⟩ − R)/(⟨S⟩ − R)``, R the localisation variance, the first second
    of the hold skipped); a second hold with the tuned model verifies it. Returns a flat dict
    with the tuned ``drift_um_per_s_per_V``, ``strain_rate_per_s_per_V``,
    ``diffusion_um2_per_s``, ``meas_noise_um`` and the σx of both holds.
    """
    from ekstretch.control.predictive import PredictiveController, predictive_params

    hold = hold or memory_hold(instrument, settings, calibration)
    base = _common(settings, calibration, vs_V, timing)
    vmax = settings.device.electronics.v_max_V
    params = predictive_params(settings, calibration)
    params["adapt"] = True
    if progress is not None:
        progress("identification hold")
    ctrl = PredictiveController(vs_V, vmax, **params)
    sm1 = hold(_trap_params(settings, vs_V, hold_s, None), ctrl, timing,
               {"label": "identification", "gain_V_per_um": None})
    if sm1["stop_reason"] != "completed":
        raise RuntimeError(f"identification hold ended: {sm1['stop_reason']} "
                           f"({sm1['error']})")
    n_hold = int(sm1["hold_frames"])
    inn = list(ctrl.innovations)[-n_hold:]
    skip = min(len(inn) // 4, round(1.0 / settings.timing.frame_s))
    inn = inn[skip:]
    r2 = params["meas_noise_um"] ** 2
    d_model = params["diffusion_um2_per_s"]
    d_new = d_model
    if len(inn) > 20:
        nu2 = float(np.mean([v * v for v, _ in inn]))
        s_mean = float(np.mean([s for _, s in inn]))
        if nu2 > r2 and s_mean > r2:
            d_new = d_model * (nu2 - r2) / (s_mean - r2)
    tuned = {
        "drift_um_per_s_per_V": ctrl.drift_estimate_um_per_s_per_V,
        "strain_rate_per_s_per_V": ctrl.strain_rate_estimate_per_s_per_V,
        "diffusion_um2_per_s": float(d_new),
        "meas_noise_um": float(params["meas_noise_um"]),
    }
    if progress is not None:
        progress("verification hold")
    check = PredictiveController(vs_V, vmax, **{**params, **tuned})
    sm2 = hold(_trap_params(settings, vs_V, hold_s, None), check, timing,
               {"label": "verification", "gain_V_per_um": None})
    return {**base, "controller": "predictive", **tuned,
            "calibrated_drift_um_per_s_per_V": float(calibration.drift_um_per_s_per_V),
            "calibrated_strain_rate_per_s_per_V": float(calibration.strain_rate_per_s_per_V),
            "configured_diffusion_um2_per_s": float(d_model),
            "identification_sigma_x_um": _float(sm1["sigma_x_um"]),
            "verification_sigma_x_um": _float(sm2["sigma_x_um"]),
            "verification_stop_reason": sm2["stop_reason"],
            "hold_s": hold_s, "innovations_used": len(inn)}


def with_tuning(calibration: Any, controller: str, result: dict[str, Any]) -> Any:
    """A copy of the calibration with ``result`` stored in ``extra["tuning"][controller]``
    (the :class:`~ekstretch.calibration.Calibration` file format is unchanged)."""
    extra = dict(getattr(calibration, "extra", None) or {})
    tuning = dict(extra.get("tuning") or {})
    tuning[controller] = {k: v for k, v in result.items() if k != "scan"}
    extra["tuning"] = tuning
    return dataclasses.replace(calibration, extra=extra)


def tuned_gain_V_per_um(calibration: Any, settings: Any, vs_V: float, timing: str
                        ) -> float | None:
    """The P gain stored by ``ekstretch tune`` for this object, voltage, timing and frame time
    (None when the calibration holds no matching tuning)."""
    extra = getattr(calibration, "extra", None) or {}
    t = (extra.get("tuning") or {}).get("proportional") or {}
    g = t.get("gain_V_per_um")
    if not isinstance(g, int | float) or not math.isfinite(g) or g <= 0:
        return None
    same = (t.get("object") == settings.object.name and t.get("timing") == timing
            and math.isclose(float(t.get("voltage_V", math.nan)), vs_V, rel_tol=1e-6)
            and math.isclose(float(t.get("frame_s", math.nan)), settings.timing.frame_s,
                             rel_tol=1e-6))
    return float(g) if same else None


def _float(v: Any) -> float:
    return math.nan if v is None else float(v)


@dataclasses.dataclass
class TrapRun:
    """An in-memory trap run (tuning holds, benchmarks): per-frame records by column, the
    hold statistics and the stop."""

    records: dict[str, np.ndarray]
    summary: dict[str, Any]
    docs: list[dict[str, Any]] = dataclasses.field(default_factory=list)


def run_trap(instrument: Any, settings: Any, calibration: Any, params: TrapParams,
             controller: Any, timing: str = "asap") -> TrapRun:
    """Search → capture → hold on the run engine with the records kept in memory (no run
    folder); outputs at 0 V on every exit. ``summary`` has the hold statistics of
    :func:`ekstretch.analysis.summary.trap.hold_statistics` plus ``stop_reason``, ``error``,
    ``frames``, ``dropped_frames``."""
    import pandas as pd

    from ekstretch.analysis.summary.trap import hold_statistics
    from ekstretch.engine.engine import RunEngine
    from ekstretch.engine.run import engine_settings
    from ekstretch.engine.sinks import MemorySink, SinkRunner
    from ekstretch.protocols.trap import TrapProtocol

    sink = MemorySink()
    runner = SinkRunner([sink])
    eng = RunEngine(instrument.camera, instrument.output, instrument.clock,
                    engine_settings(settings, timing), controller, runner)
    t = settings.tracking
    gain = getattr(controller, "gain_V_per_um", None)
    machine = TrapProtocol(instrument.camera.sensor_shape, tuple(calibration.stagnation_px),
                           instrument.camera.pixel_um, params, settings.timing.frame_s, gain,
                           settings.device.electronics.v_max_V, t.threshold_adu,
                           t.neighborhood, t.min_density)
    instrument.camera.set_exposure(settings.timing.exposure_s, settings.timing.frame_s)
    try:
        res = eng.run(machine)
    finally:
        runner.close()
    rec = sink.columns()
    frames = pd.DataFrame(rec) if rec else pd.DataFrame(columns=["state"])
    ts = settings.timing
    strain = calibration.strain_rate_per_s_per_V * params.vs_V
    sm = hold_statistics(frames, ts.frame_s, ts.exposure_s, strain,
                         calibration.drift_um_per_s_per_V, settings.device.temperature_K,
                         1 if timing == "frame" else 0)
    sm.update(strain_rate_per_s=strain, drift_um_per_s_per_V=calibration.drift_um_per_s_per_V,
              timing=timing, voltage_V=params.vs_V)
    sm = {k: (math.nan if v is None else v) for k, v in sm.items()}
    sm.update(stop_reason=res.stop_reason, error=res.error, frames=res.frames,
              dropped_frames=res.dropped_frames, lost=machine.lost,
              escape_s=machine.escape_s, **res.timing_stats())
    return TrapRun(rec, sm, sink.docs)


def memory_hold(instrument: Any, settings: Any, calibration: Any) -> HoldFunction:
    """Holds run in memory (:func:`run_trap`, no run folder)."""
    def hold(params: Any, controller: Any, timing: str, info: dict[str, Any]) -> dict[str, Any]:
        return run_trap(instrument, settings, calibration, params, controller, timing).summary

    return hold


class SegmentCollector:
    """A critical sink keeping the frame records of each segment in memory (so a tuning hold's
    statistics come from the same records the dataset writer stores)."""

    name = "tuning"
    critical = True

    def __init__(self) -> None:
        import threading

        self.rows: dict[int, list[dict[str, Any]]] = {}
        self._ended: set[int] = set()
        self._cv = threading.Condition()

    def __call__(self, doc: dict[str, Any]) -> None:
        """Keep frames by segment; note segment ends."""
        if doc["doc"] == "frame":
            self.rows.setdefault(int(doc["segment"]), []).append(
                {k: doc[k] for k in ("t_s", "state", "x_um", "y_um", "V1_V", "V2_V", "delay_s")
                 if k in doc})
        elif doc["doc"] == "event" and doc.get("name") == "segment_end":
            with self._cv:
                self._ended.add(int(doc["data"]["segment"]))
                self._cv.notify_all()

    def wait(self, segment: int, timeout_s: float = 120.0) -> list[dict[str, Any]]:
        """The records of ``segment`` once its ``segment_end`` event was consumed."""
        with self._cv:
            if not self._cv.wait_for(lambda: segment in self._ended, timeout_s):
                raise RuntimeError(f"the records of tuning hold {segment} did not arrive in "
                                   f"{timeout_s:g} s")
        return self.rows.get(segment, [])

    def close(self) -> None:
        """Nothing to release."""


class SegmentedHolds:
    """Tuning holds as segments of one run (a :data:`HoldFunction`).

    Args:
        run: the :class:`~ekstretch.engine.run.ExperimentRun` (its sinks must include
            ``collector``).
        instrument, settings, calibration: what the holds run on.
        collector: the run's :class:`SegmentCollector`.
    """

    def __init__(self, run: Any, instrument: Any, settings: Any, calibration: Any,
                 collector: SegmentCollector) -> None:
        self.run, self.instrument, self.settings = run, instrument, settings
        self.calibration, self.collector = calibration, collector
        self.segment = 0

    def __call__(self, params: Any, controller: Any, timing: str,
                 info: dict[str, Any]) -> dict[str, Any]:
        """Run one hold as the next segment; its summary from its records."""
        import pandas as pd

        from ekstretch.analysis.summary.trap import hold_statistics
        from ekstretch.protocols.trap import TrapProtocol

        seg, run, s, cal = self.segment, self.run, self.settings, self.calibration
        self.segment += 1
        run.engine.controller = controller
        run.engine.settings = dataclasses.replace(run.engine.settings, timing=timing)
        t = s.tracking
        gain = getattr(controller, "gain_V_per_um", None)
        machine = TrapProtocol(self.instrument.camera.sensor_shape, tuple(cal.stagnation_px),
                               self.instrument.camera.pixel_um, params, s.timing.frame_s, gain,
                               s.device.electronics.v_max_V, t.threshold_adu, t.neighborhood,
                               t.min_density)
        run.event("segment_start", segment=seg, timing=timing,
                  gain_V_per_um=info.get("gain_V_per_um"), purpose=info.get("label", ""))
        res = run.run(machine, segment=seg)
        run.event("segment_end", segment=seg, stop_reason=res.stop_reason, error=res.error)
        rows = self.collector.wait(seg)
        frames = pd.DataFrame(rows) if rows else pd.DataFrame(columns=["state"])
        ts = s.timing
        sm = hold_statistics(frames, ts.frame_s, ts.exposure_s,
                             cal.strain_rate_per_s_per_V * params.vs_V,
                             cal.drift_um_per_s_per_V, s.device.temperature_K,
                             1 if timing == "frame" else 0)
        sm.update(strain_rate_per_s=cal.strain_rate_per_s_per_V * params.vs_V,
                  drift_um_per_s_per_V=cal.drift_um_per_s_per_V, timing=timing,
                  voltage_V=params.vs_V, stop_reason=res.stop_reason, error=res.error,
                  frames=res.frames, dropped_frames=res.dropped_frames, segment=seg)
        return sm
