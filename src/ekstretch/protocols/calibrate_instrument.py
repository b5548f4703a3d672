"""Calibration on the instrument, with the sample that is in it: two run-engine protocols.

No tracer sample is needed, and one object at a time is enough (the paper's dilute
concentration, an object every ~30 s). A calibration run has two segments:

0. :class:`StreakProtocol` — the paper's long exposure: V1 = V2 = Vs on the full search frame
   with continuous exposure; the frames are summed for ``streak_s``. Objects passing through
   trace the hyperbolic streamlines; :func:`ekstretch.calibration.streak.fit_streak_stagnation`
   fits the centre of the streak orientation field (between the segments, off the loop). It
   gives the provisional stagnation point for segment 1 and an independent estimate.
1. :class:`HeldCalibrationProtocol` — search → capture → hold one object by proportional
   feedback about the provisional point, then cycles of: hold at set-point +X, an open-loop
   step V1 = Vs + d, V2 = Vs − d (feedback paused) that carries it to −X, hold at −X, step
   −d back to +X, … The regression of :mod:`ekstretch.calibration.held` on every tracked frame
   gives ε̇, the stagnation point and the drift per volt c, with standard errors. After every
   hold the protocol updates the fit from its normal equations (O(1) per frame) and emits a
   ``calibration_progress`` event (what is collected, what is still needed); it stops
   ``completed`` once every uncertainty is below its target. A lost object sends it back to
   search (the data so far are kept); the run's ``until_s`` is the ``--max-duration``.

The protocol computes its own proportional voltages (it must know every written voltage for
the regression), so a calibration run never calls the engine's controller.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ekstretch.calibration.held import (
    Accumulator,
    HeldFit,
    combine_axes,
    fit_axis,
    fit_held,
    regular,
)
from ekstretch.calibration.record import Calibration, CalibrationError
from ekstretch.control.controllers import proportional_voltages
from ekstretch.engine import documents
from ekstretch.engine.commands import Command, Observation
from ekstretch.engine.machine import Machine
from ekstretch.hardware.base import Frame
from ekstretch.protocols.follow import Follower, FollowingMachine, TrappedTest
from ekstretch.tracking.roi import TrackStatus

__all__ = [
    "CalibrationProgressBar",
    "HeldCalibrationProtocol",
    "HeldState",
    "InstrumentPlan",
    "StreakProtocol",
    "StreakState",
    "analyse_instrument",
    "calibrate_instrument",
    "calibration_from_run",
    "default_voltage_V",
    "run_instrument_calibration",
]


def default_voltage_V(settings: Any) -> float:
    """The calibration's Vs: 100 V for beads (ε̇ ≈ 1.6 s⁻¹ on the default device: the held
    bead's Brownian noise averages out fast), 50 V for DNA (less stretching); never above
    half the amplifier limit."""
    v = 100.0 if settings.object.kind == "bead" else 50.0
    return min(v, 0.5 * settings.device.electronics.v_max_V)


@dataclass(frozen=True)
class InstrumentPlan:
    """What the instrument calibration does (V, s, µm).

    Attributes:
        voltage_V: Vs = (V1 + V2)/2 of the whole calibration, V.
        streak_s: long exposure of segment 0, s (0: no streak image).
        gain_V_per_um: P gain of the holds, V/µm.
        step_V: d of the open-loop steps, V.
        offset_um: the hold set-points ±X, µm.
        hold_s: each hold at ±X, s.
        step_max_s: longest open-loop step, s (then feedback resumes wherever it is).
        escape_um: an open-loop step ends when |x| exceeds this, µm.
        target_sigma_um: stop once the stagnation point's standard errors are below this, µm.
        target_rel: … and those of ε̇ and c below this fraction.
        min_cycles: … and at least this many steps each way were made.
        search_px, roi_px, min_intensity, max_jump_um: search and tracking (settings.tracking).
        trapped_rms_um, trapped_rms_y_um, history_s: capture → hold (running RMS over history).
        lost_frames: consecutive untracked frames that count as lost (→ search again).
        search_timeout_s, capture_timeout_s: give up searching / re-search after this long.
    """

    voltage_V: float
    gain_V_per_um: float
    step_V: float
    streak_s: float = 30.0
    offset_um: float = 12.0
    hold_s: float = 2.0
    step_max_s: float = 3.0
    escape_um: float = 30.0
    target_sigma_um: float = 0.15
    target_rel: float = 0.015
    min_cycles: int = 3
    search_px: int = 600
    roi_px: int = 128
    min_intensity: float = 0.0
    max_jump_um: float = 8.0
    trapped_rms_um: float = 1.5
    trapped_rms_y_um: float = 5.0
    history_s: float = 1.0
    lost_frames: int = 10
    search_timeout_s: float = 180.0
    capture_timeout_s: float = 20.0

    @classmethod
    def for_settings(cls, settings: Any, voltage_V: float | None = None,
                     step_V: float | None = None, gain_V_per_um: float | None = None,
                     **kw: Any) -> InstrumentPlan:
        """Defaults from the settings: Vs from :func:`default_voltage_V`; the gain scaled
        with Vs from the configured one (G·max(1, Vs/(2·Vs_configured)), keeping c·G above
        ε̇); d = 0.3·Vs within the amplifier range."""
        vs = default_voltage_V(settings) if voltage_V is None else float(voltage_V)
        c = settings.control
        g = gain_V_per_um
        if g is None:
            g = c.gain_V_per_um * max(1.0, vs / (2.0 * max(c.stretch_voltage_V, 1e-9)))
        vmax = settings.device.electronics.v_max_V
        d = min(0.3 * vs, vmax - vs, vs) if step_V is None else float(step_V)
        t = settings.tracking
        offset = float(kw.get("offset_um", cls.offset_um))
        extent = settings.object.contour_length_um if settings.object.kind == "dna" else 0.0
        roi = calibration_roi_px(t.roi_px, t.search_px, offset, settings.device.optics.pixel_um,
                                 extent)
        return cls(voltage_V=vs, gain_V_per_um=float(g), step_V=float(d),
                   search_px=t.search_px, roi_px=roi, min_intensity=t.min_intensity,
                   max_jump_um=t.jump_um, **kw)

    def check(self, v_max_V: float) -> None:
        """ValueError for voltages outside [0, v_max_V] or bad durations (before any write)."""
        vs, d = self.voltage_V, self.step_V
        if not (math.isfinite(vs) and vs > 0):
            raise ValueError(f"voltage_V must be > 0, got {vs!r}")
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"step_V must be > 0, got {d!r}")
        if vs + d > v_max_V or vs - d < 0:
            raise ValueError(f"Vs={vs:g} V with steps of ±{d:g} V needs electrode voltages "
                             f"{vs - d:g}…{vs + d:g} V inside [0, {v_max_V:g}] V")
        if not (math.isfinite(self.gain_V_per_um) and self.gain_V_per_um > 0):
            raise ValueError(f"gain_V_per_um must be > 0, got {self.gain_V_per_um!r}")
        if not self.streak_s >= 0:
            raise ValueError(f"streak_s must be >= 0, got {self.streak_s!r}")
        for name in ("offset_um", "hold_s", "step_max_s", "target_sigma_um", "target_rel"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")


def calibration_roi_px(roi_px: int, search_px: int, offset_um: float, pixel_um: float,
                       extent_um: float = 0.0) -> int:
    """Tracking ROI side for the calibration: large enough that an object held at ±(X + 4 µm)
    stays inside the quarter of the ROI where the tracker does not re-centre it (every ROI
    move restarts the camera sequence and breaks the regular frame spacing) and that an object
    of length ``extent_um`` (a stretched DNA, centred there) stays inside the ROI; at least the
    experiment's ROI, at most the search frame; a multiple of 8 px."""
    half = max(2 * (offset_um + 4.0), offset_um + 4.0 + extent_um / 2)
    need = int(math.ceil(2 * half / pixel_um / 8.0)) * 8
    return int(min(max(roi_px, need), search_px))


# ============================================================================ segment 0
class StreakState(enum.StrEnum):
    """States of the streak segment."""

    STREAK = "streak"


class StreakProtocol(Machine):
    """The long exposure: V1 = V2 = Vs on ``roi`` for ``duration_s``; ``image`` is the sum.

    The sum is a float64 array of the ROI's shape (ADU, offset included); ``frames`` counts
    the frames in it (frames of another shape, e.g. before the ROI took effect, are skipped).
    """

    State = StreakState
    TRANSITIONS = {StreakState.STREAK: frozenset()}
    initial = StreakState.STREAK
    IDLE_STATES = frozenset({StreakState.STREAK})

    def __init__(self, roi: tuple[int, int, int, int], vs_V: float, duration_s: float) -> None:
        super().__init__()
        self.roi = tuple(int(v) for v in roi)
        self.vs_V = float(vs_V)
        self.duration_s = float(duration_s)
        self.image = np.zeros((self.roi[3], self.roi[2]), np.float64)
        self.frames = 0
        self.t_first_s = math.nan

    def initial_roi(self) -> tuple[int, int, int, int]:
        """The search frame."""
        return self.roi  # type: ignore[return-value]

    def observe(self, frame: Frame) -> Observation:
        """Add the frame to the sum."""
        if frame.image.shape == self.image.shape:
            self.image += frame.image
            self.frames += 1
            if math.isnan(self.t_first_s):
                self.t_first_s = frame.t_exposure_end_s
        return Observation(False, status="streak")

    def decide(self, frame: Frame, obs: Observation) -> Command:
        """Field on until the exposure is long enough."""
        t = frame.t_exposure_end_s
        done = self.frames > 0 and t - self.t_first_s >= self.duration_s
        return Command(voltages=(self.vs_V, self.vs_V), stop=done,
                       reason="completed" if done else "",
                       record={"streak_frames": self.frames})


# ============================================================================ segment 1
class HeldState(enum.StrEnum):
    """States of the held-object calibration."""

    SEARCH = "search"
    CAPTURE = "capture"
    HOLD = "hold"
    STEP = "step"


SEARCH, CAPTURE, HOLD, STEP = HeldState.SEARCH, HeldState.CAPTURE, HeldState.HOLD, HeldState.STEP


@dataclass
class _Last:
    frame: int
    t: float
    x: float
    y: float
    d: float
    usable: bool
    obj: int


@dataclass
class Progress:
    """What the held-object calibration has collected and still needs (a progress event)."""

    objects: int = 0
    pairs: int = 0
    steps: dict[str, int] = field(default_factory=lambda: {"+": 0, "-": 0})
    sigmas: dict[str, float | None] = field(default_factory=dict)
    estimates: dict[str, float | None] = field(default_factory=dict)


class HeldCalibrationProtocol(FollowingMachine):
    """Hold one object, step it between ±X, and regress (see the module docstring).

    Args:
        sensor_shape: (height, width) of the sensor, px.
        provisional_px: stagnation point to hold about, sensor px (col, row).
        pixel_um: sample-plane pixel size, µm.
        plan: the calibration plan.
        frame_s: frame period, s.
        v_max_V: amplifier limit, V.
        threshold, neighborhood, min_density: tracking parameters.
        resume: the machine of a segment that ended on a camera fault: its normal equations,
            counters and object numbers carry on (the provisional point must be the same).
    """

    State = HeldState
    TRANSITIONS = {
        SEARCH: frozenset({CAPTURE}),
        CAPTURE: frozenset({HOLD, SEARCH}),
        HOLD: frozenset({STEP, SEARCH}),
        STEP: frozenset({HOLD, SEARCH}),
    }
    initial = SEARCH
    IDLE_STATES = frozenset({SEARCH})

    def __init__(self, sensor_shape: tuple[int, int], provisional_px: tuple[float, float],
                 pixel_um: float, plan: InstrumentPlan, frame_s: float, v_max_V: float,
                 threshold: float | None = None, neighborhood: int = 5,
                 min_density: int = 6, resume: HeldCalibrationProtocol | None = None) -> None:
        super().__init__()
        self.plan = p = plan
        self.frame_s = float(frame_s)
        self.v_max_V = float(v_max_V)
        prov = (float(provisional_px[0]), float(provisional_px[1]))
        self.follower = Follower(sensor_shape, prov, pixel_um, p.search_px,
                                 p.roi_px, threshold, neighborhood, min_density, p.max_jump_um,
                                 None, p.min_intensity)
        self.trapped = TrappedTest(max(2, round(p.history_s / frame_s)), p.trapped_rms_um,
                                   p.trapped_rms_y_um)
        self.acc_x, self.acc_y = Accumulator(), Accumulator()
        self._last: deque[_Last] = deque(maxlen=3)
        self.setpoint_um = 0.0
        self.step_sign = 0
        self.progress = Progress()
        self.fit: HeldFit | None = None
        self.fit_error: str | None = None
        self._misses = 0
        self._t_step_start = math.nan
        self._x_step_start = math.nan
        if resume is not None:  # continue a segment the camera ended (same provisional point)
            self.acc_x, self.acc_y = resume.acc_x, resume.acc_y
            self.progress = resume.progress
            self.molecule_id = resume.molecule_id
        self.follower.to_search()

    def on_enter(self, state: HeldState, t_s: float) -> None:
        """Counters reset; search forgets the object."""
        self._misses = 0
        self.trapped.clear()
        if state == SEARCH:
            self.follower.to_search()
            self.setpoint_um = 0.0

    def shift_timers(self, dt_s: float) -> None:
        """Leave a pause out of the step timer too."""
        super().shift_timers(dt_s)
        if not math.isnan(self._t_step_start):
            self._t_step_start += dt_s

    def observe(self, frame: Frame) -> Observation:
        """Find (SEARCH) or follow the object."""
        return self.follower.observe(frame, self.state == SEARCH)

    def hold(self, frame: Frame, obs: Observation) -> Command:
        """Paused: P feedback about the current set-point (no recording of pairs)."""
        return self._cmd(self._p(obs, self.setpoint_um))

    # ------------------------------------------------------------------ helpers
    def _p(self, obs: Observation, sp: float) -> tuple[float, float]:
        vs = self.plan.voltage_V
        if not obs.found or not math.isfinite(obs.x_um):
            return vs, vs
        return proportional_voltages(obs.x_um, sp, vs, self.plan.gain_V_per_um, self.v_max_V)

    def _cmd(self, v: tuple[float, float], stop: bool = False, reason: str = "",
             docs: tuple[dict[str, Any], ...] = ()) -> Command:
        return Command(voltages=v, roi=self.follower.take_roi(), stop=stop, reason=reason,
                       record={"setpoint_um": self.setpoint_um, "step_sign": self.step_sign},
                       docs=docs)

    def _record_pair(self, frame: Frame, obs: Observation, v: tuple[float, float]) -> None:
        """Add the pair that ends with this frame to the normal equations, remember it."""
        usable = (self.state in (CAPTURE, HOLD, STEP) and obs.status == TrackStatus.OK.value
                  and math.isfinite(obs.x_um) and math.isfinite(obs.y_um))
        cur = _Last(int(frame.frame_number), frame.t_exposure_end_s, obs.x_um, obs.y_um,
                    0.5 * (v[0] - v[1]), usable, self.molecule_id)
        last = self._last
        if (usable and len(last) == 3 and all(q.usable for q in last)
                and cur.frame - last[0].frame == 3 and last[0].obj == cur.obj
                and regular(last[0].t, last[1].t, self.frame_s)
                and regular(last[1].t, last[2].t, self.frame_s)
                and regular(last[2].t, cur.t, self.frame_s)):
            q1, q2, q3 = last[2], last[1], last[0]  # frames n−1, n−2, n−3
            taps = (q1.d, q2.d, q3.d)
            self.acc_x.add((q1.x, 1.0, *taps), cur.x)
            self.acc_y.add((q1.y, 1.0, *taps), cur.y)
        last.append(cur)

    def _update_fit(self, t_s: float) -> dict[str, Any]:
        pr = self.progress
        pr.pairs = self.acc_x.n
        try:
            self.fit = combine_axes(fit_axis(self.acc_x, self.frame_s, 1.0),
                                    fit_axis(self.acc_y, self.frame_s, -1.0), self.frame_s)
            self.fit_error = None
            s = self.fit.sigmas()
            pr.sigmas = {k: (v if math.isfinite(v) else None) for k, v in s.items()}
            f = self.fit
            pr.estimates = {"x_um": f.x.centre_um, "y_um": f.y.centre_um,
                            "strain_rate_per_s": f.strain_rate_per_s,
                            "drift_um_per_s_per_V": f.x.drift_um_per_s_per_V}
        except (CalibrationError, np.linalg.LinAlgError, ValueError) as exc:
            self.fit, self.fit_error = None, str(exc)
            pr.sigmas = {}
        p = self.plan
        return documents.make(
            "event", t_s, name="calibration_progress",
            data=documents.json_safe({
                "objects": pr.objects, "pairs": pr.pairs, "steps": dict(pr.steps),
                "min_steps_each_way": p.min_cycles, "sigmas": pr.sigmas,
                "targets": {"x_um": p.target_sigma_um, "y_um": p.target_sigma_um,
                            "strain_rate_rel": p.target_rel, "drift_rel": p.target_rel},
                "estimates": pr.estimates, "fit_error": self.fit_error}))

    def done(self) -> bool:
        """Every uncertainty below its target and enough steps each way."""
        p, pr = self.plan, self.progress
        if self.fit is None or min(pr.steps.values()) < p.min_cycles:
            return False
        s = self.fit.sigmas()
        return (max(s["x_um"], s["y_um"]) <= p.target_sigma_um
                and max(s["strain_rate_rel"], s["drift_rel"]) <= p.target_rel)

    # ------------------------------------------------------------------ per frame
    def decide(self, frame: Frame, obs: Observation) -> Command:
        """Voltages and transitions for this frame."""
        cmd = self._decide(frame, obs)
        self._record_pair(frame, obs, cmd.voltages)  # type: ignore[arg-type]
        return cmd

    def _decide(self, frame: Frame, obs: Observation) -> Command:
        t = frame.t_exposure_end_s
        p = self.plan
        vs = p.voltage_V
        if self.state == SEARCH:
            if obs.status == "found":
                self.molecule_id += 1
                self.progress.objects += 1
                self.go(CAPTURE, t, f"object at x={obs.x_um:.1f} µm, y={obs.y_um:.1f} µm")
                return self._cmd(self._p(obs, 0.0))
            if t - self.t_state_s > p.search_timeout_s:
                return self._cmd((0.0, 0.0), stop=True, reason="no_object")
            return self._cmd((vs, vs))
        # cut off by the ROI edge still steers (not a miss), but is no regression data
        self._misses = 0 if obs.status in (TrackStatus.OK.value, TrackStatus.LOST_EDGE.value) \
            else self._misses + 1
        if self._misses >= p.lost_frames:
            self.go(SEARCH, t, f"object lost in {self.state} ({obs.status}); data kept")
            self.step_sign = 0
            return self._cmd((vs, vs))
        if self.state == CAPTURE:
            rms = self.trapped.add(obs)
            if rms is not None:
                rx, ry = rms
                self.setpoint_um = p.offset_um
                self.go(HOLD, t, f"trapped (RMS x {rx:.2f} µm, y {ry:.2f} µm); hold at "
                        f"{self.setpoint_um:+g} µm")
                return self._cmd(self._p(obs, self.setpoint_um))
            if t - self.t_state_s > p.capture_timeout_s:
                self.go(SEARCH, t, "capture timeout")
                return self._cmd((vs, vs))
            return self._cmd(self._p(obs, 0.0))
        if self.state == HOLD:
            if t - self.t_state_s >= p.hold_s:
                ev = self._update_fit(t)
                if self.done():
                    return self._cmd(self._p(obs, self.setpoint_um), stop=True,
                                     reason="completed", docs=(ev,))
                self.step_sign = 1 if self.setpoint_um > 0 else -1
                self._t_step_start, self._x_step_start = t, obs.x_um
                self.go(STEP, t, f"open-loop step d = {self.step_sign * p.step_V:+g} V")
                return self._cmd(self._step_voltages(), docs=(ev,))
            return self._cmd(self._p(obs, self.setpoint_um))
        # STEP: open loop until the object has crossed to the other set-point
        sgn = self.step_sign
        x = obs.x_um
        if obs.found and math.isfinite(x):
            if sgn * (x - self._x_step_start) > 0.5 * p.offset_um:
                # the feedback traps, so the sign is right: d does not overcome ε̇·X
                return self._cmd((0.0, 0.0), stop=True, reason="step_too_weak")
            crossed = sgn * x < -p.offset_um
            if crossed or abs(x) > p.escape_um or t - self._t_step_start > p.step_max_s:
                self.progress.steps["+" if sgn > 0 else "-"] += 1 if crossed else 0
                self.setpoint_um = -sgn * p.offset_um if crossed else math.copysign(
                    p.offset_um, x)
                self.step_sign = 0
                self.go(HOLD, t, ("crossed" if crossed else "step ended") +
                        f" at x = {x:+.1f} µm; hold at {self.setpoint_um:+g} µm")
                return self._cmd(self._p(obs, self.setpoint_um))
        return self._cmd(self._step_voltages())

    def _step_voltages(self) -> tuple[float, float]:
        d = self.step_sign * self.plan.step_V
        vs = self.plan.voltage_V
        return vs + d, vs - d


# ============================================================================ analysis
STREAK_FILE = "streak.npy"
"""The long exposure of segment 0 in a calibration run folder (float64 ADU, ROI shape)."""

TRACKED_STATES = ("capture", "hold", "step")


def _frame_interval_s(t_s: np.ndarray, frame: np.ndarray, nominal_s: float) -> float:
    """Median time between consecutive frame numbers (the nominal period if too few)."""
    if t_s.size > 10:
        cons = np.diff(frame) == 1
        dt = np.diff(t_s)[cons]
        if dt.size > 10 and np.all(np.isfinite(dt)):
            return float(np.median(dt))
    return float(nominal_s)


def analyse_instrument(frames: Any, streak_image: np.ndarray | None,
                       streak_roi: tuple[int, int, int, int], provisional_px: tuple[float, float],
                       plan: InstrumentPlan, pixel_um: float, frame_s: float, exposure_s: float,
                       max_sigma_um: float = 0.5, max_rel: float = 0.05,
                       software_version: str = "") -> Calibration:
    """The :class:`~ekstretch.calibration.record.Calibration` from the recorded frames of the
    held-object segment (a DataFrame with ``frame``, ``t_s``, ``x_um``, ``y_um``, ``V1_V``,
    ``V2_V``, ``state``, ``track_status``, ``molecule_id``) and the streak image.

    The stagnation point is the held object's estimate; the streak estimate (the provisional
    point) is stored beside it (``streak_px``, ``extra.streak_pull_xy``). Refused
    (CalibrationError) when a standard error exceeds ``max_sigma_um`` or a relative error
    ``max_rel``.
    """
    import datetime as _dt

    from ekstretch import __version__
    from ekstretch.calibration.streak import fit_streak_stagnation

    if frames is None or len(frames) == 0:
        raise CalibrationError("no frames of a held object were recorded (no object found?)")
    fr = frames.sort_values("frame") if "frame" in frames else frames
    frame = fr["frame"].to_numpy(np.int64)
    t = fr["t_s"].to_numpy(float)
    usable = (fr["state"].astype(str).isin(TRACKED_STATES)
              & (fr["track_status"].astype(str) == TrackStatus.OK.value)).to_numpy()
    d = 0.5 * (fr["V1_V"].to_numpy(float) - fr["V2_V"].to_numpy(float))
    dt = _frame_interval_s(t, frame, frame_s)
    fit = fit_held(frame, fr["x_um"].to_numpy(float), fr["y_um"].to_numpy(float), d, usable,
                   dt, fr["molecule_id"].to_numpy(np.int64), t)
    held_px = (provisional_px[0] + fit.x.centre_um / pixel_um,
               provisional_px[1] + fit.y.centre_um / pixel_um)
    held_sig = (fit.x.sigma_centre_um / pixel_um, fit.y.sigma_centre_um / pixel_um)
    notes: dict[str, Any] = {}
    streak_px = streak_sig = None
    if streak_image is not None and streak_image.size:
        try:
            sf = fit_streak_stagnation(streak_image)
            streak_px = (sf.x_px + streak_roi[0] + 0.5, sf.y_px + streak_roi[1] + 0.5)
            streak_sig = (sf.sigma_x_px, sf.sigma_y_px)
            notes["streak_pixels"] = sf.n_pixels
            notes["streak_rms_angle_rad"] = sf.rms_angle_rad
        except CalibrationError as exc:
            notes["streak_error"] = str(exc)
    # the held object's estimate is the result; the streak's (σ from a jackknife that
    # underestimates its scatter, biased by the field's nonlinearity over the whole frame)
    # gave the provisional point and is reported beside it, with its pull
    x, y = held_px
    sx, sy = held_sig
    method = "held"
    if streak_px is not None and streak_sig is not None:
        method = "streak+held"
        notes["streak_pull_xy"] = [
            (streak_px[i] - held_px[i]) / math.hypot(streak_sig[i], held_sig[i])
            if math.isfinite(streak_sig[i]) else None for i in range(2)]
    vs = plan.voltage_V
    eps, s_eps = fit.strain_rate_per_s, fit.sigma_strain_rate_per_s
    c, s_c = fit.x.drift_um_per_s_per_V, fit.x.sigma_drift_um_per_s_per_V
    problems = []
    if max(sx, sy) * pixel_um > max_sigma_um:
        problems.append(f"stagnation point ±({sx * pixel_um:.2g}, {sy * pixel_um:.2g}) µm "
                        f"(limit {max_sigma_um:g} µm)")
    if s_eps / eps > max_rel:
        problems.append(f"strain rate ±{100 * s_eps / eps:.1f} % (limit {100 * max_rel:g} %)")
    if not c > 0:
        problems.append(f"drift {c:.3g} µm/(s·V) is not > 0 (check the electrode wiring)")
    elif s_c / c > max_rel:
        problems.append(f"drift per volt ±{100 * s_c / c:.1f} % (limit {100 * max_rel:g} %)")
    if problems:
        raise CalibrationError(
            "not precise enough: " + "; ".join(problems) + f" after {fit.x.n_pairs} tracked "
            f"frame pairs of {int(fr['molecule_id'].max()) + 1 if len(fr) else 0} object(s) "
            "(a longer --max-duration, or more objects in the field)")
    return Calibration(
        stagnation_px=(float(x), float(y)), stagnation_sigma_px=(float(sx), float(sy)),
        pixel_um=float(pixel_um), strain_rate_per_s_per_V=eps / vs,
        drift_um_per_s_per_V=float(c), voltage_V=float(vs), method=method,
        n_tracks=int(np.unique(fr["molecule_id"].to_numpy()[usable]).size),
        timestamp=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        software_version=software_version or __version__,
        strain_rate_sigma_per_s_per_V=s_eps / vs, drift_sigma_um_per_s_per_V=float(s_c),
        step_V=float(plan.step_V), n_vectors=int(fit.x.n_pairs),
        roi=(int(streak_roi[0]), int(streak_roi[1]), int(streak_roi[2]), int(streak_roi[3])),
        frame_s=float(dt), exposure_s=float(exposure_s),
        streak_px=streak_px, streak_sigma_px=streak_sig,
        extra={
            "held_px": list(held_px), "held_sigma_px": list(held_sig),
            "provisional_px": list(provisional_px),
            "strain_rate_per_s": eps,
            "strain_rate_x_per_s": [fit.x.rate_per_s, fit.x.sigma_rate_per_s],
            "strain_rate_y_per_s": [fit.y.rate_per_s, fit.y.sigma_rate_per_s],
            "strain_rate_birge": fit.birge,
            "diffusion_um2_per_s": fit.diffusion_um2_per_s,
            "y_drift_um_per_s_per_V": [fit.y.drift_um_per_s_per_V,
                                       fit.y.sigma_drift_um_per_s_per_V],
            "error_inflation_xy": [fit.x.inflation, fit.y.inflation],
            "gain_V_per_um": plan.gain_V_per_um, "offset_um": plan.offset_um, **notes,
        },
    )


# ============================================================================ running
def _centred_roi(sensor_shape: tuple[int, int], side: int) -> tuple[int, int, int, int]:
    h, w = sensor_shape
    side = int(min(side, h, w))
    return ((w - side) // 2, (h - side) // 2, side, side)


@dataclass
class InstrumentRunResult:
    """What :func:`run_instrument_calibration` leaves: the streak image and its ROI, the
    provisional point segment 1 held about, and each segment's RunResult."""

    streak_image: np.ndarray | None
    streak_roi: tuple[int, int, int, int]
    provisional_px: tuple[float, float]
    provisional_source: str
    results: list[Any]
    pairs: int = 0

    @property
    def stop_reason(self) -> str:
        """The last segment's stop reason."""
        return self.results[-1].stop_reason if self.results else "error"


MAX_RESTARTS = 3
"""Held segments started again after a camera timeout ended one (the data so far are kept)."""


def run_instrument_calibration(run: Any, instrument: Any, settings: Any, plan: InstrumentPlan,
                               max_duration_s: float,
                               provisional_px: tuple[float, float] | None = None,
                               on_streak: Any = None) -> InstrumentRunResult:
    """Run both segments through ``run`` (an :class:`~ekstretch.engine.run.ExperimentRun`, or
    anything with ``run(machine, until_s=, segment=)``, ``event(name, **data)`` and
    ``engine.clock``). ``provisional_px`` is the fallback point to hold about when the streak
    fit fails (default: the sensor centre); ``on_streak(image, roi)`` is called between the
    segments (e.g. to save the image into the run folder)."""
    from ekstretch.calibration.streak import fit_streak_stagnation

    plan.check(instrument.output.v_max_V)
    cam = instrument.camera
    ts = settings.timing
    clock = run.engine.clock
    t_end = clock.now() + max_duration_s
    roi = _centred_roi(cam.sensor_shape, plan.search_px)
    results = []
    image = None
    h, w = cam.sensor_shape
    prov = provisional_px or (w / 2.0, h / 2.0)
    source = "given" if provisional_px is not None else "sensor centre"
    if plan.streak_s > 0:
        run.event("segment_start", segment=0, phase="streak", voltage_V=plan.voltage_V,
                  streak_s=plan.streak_s, roi=list(roi))
        cam.set_exposure(ts.frame_s, ts.frame_s)  # continuous exposure for the streaks
        streak = StreakProtocol(roi, plan.voltage_V, min(plan.streak_s, max_duration_s))
        try:
            res = run.run(streak, until_s=t_end, segment=0)
        finally:
            cam.set_exposure(ts.exposure_s, ts.frame_s)
        results.append(res)
        run.event("segment_end", segment=0, stop_reason=res.stop_reason, error=res.error,
                  streak_frames=streak.frames)
        if (res.failed and res.stop_reason != "camera_timeout") or res.stop_reason in (
                "interrupted", "terminated", "stopped by user"):
            return InstrumentRunResult(None, roi, prov, source, results)
        # a camera timeout only shortens the long exposure: fit what was summed
        image = streak.image if streak.frames else None
        if on_streak is not None and image is not None:
            on_streak(image, roi)
        if image is not None:
            try:
                sf = fit_streak_stagnation(image)
                prov = (sf.x_px + roi[0] + 0.5, sf.y_px + roi[1] + 0.5)
                source = "streak"
            except CalibrationError as exc:
                run.event("streak_fit_failed", error=str(exc))
    run.event("segment_start", segment=1, phase="held", provisional_px=list(prov),
              provisional_source=source)
    t = settings.tracking
    machine = HeldCalibrationProtocol(cam.sensor_shape, prov, cam.pixel_um, plan, ts.frame_s,
                                      settings.device.electronics.v_max_V, t.threshold_adu,
                                      t.neighborhood, t.min_density)
    seg, restarts = 1, 0
    while True:
        res = run.run(machine, until_s=t_end, segment=seg)
        results.append(res)
        run.event("segment_end", segment=seg, stop_reason=res.stop_reason, error=res.error,
                  objects=machine.progress.objects, pairs=machine.acc_x.n)
        if (res.stop_reason != "camera_timeout" or restarts >= MAX_RESTARTS
                or clock.now() > t_end - 5.0):
            break
        restarts += 1
        seg += 1
        run.event("segment_start", segment=seg, phase="held", provisional_px=list(prov),
                  provisional_source=source, resumed_after="camera_timeout")
        machine = HeldCalibrationProtocol(cam.sensor_shape, prov, cam.pixel_um, plan,
                                          ts.frame_s, settings.device.electronics.v_max_V,
                                          t.threshold_adu, t.neighborhood, t.min_density,
                                          resume=machine)
    return InstrumentRunResult(image, roi, prov, source, results, machine.acc_x.n)


class _MemoryRun:
    """An in-memory stand-in for ExperimentRun (no run folder): engine + memory sink."""

    def __init__(self, instrument: Any, settings: Any, controller: Any, sinks: list[Any]):
        from ekstretch.engine.engine import RunEngine
        from ekstretch.engine.run import engine_settings
        from ekstretch.engine.sinks import MemorySink, SinkRunner

        self.memory = MemorySink()
        self.sinks = SinkRunner([self.memory, *sinks])
        self.engine = RunEngine(instrument.camera, instrument.output, instrument.clock,
                                engine_settings(settings), controller, self.sinks)

    def run(self, machine: Machine, until_s: float | None = None, segment: int = 0) -> Any:
        self.engine.segment = segment
        return self.engine.run(machine, until_s=until_s)

    def event(self, name: str, **data: Any) -> None:
        self.engine.emit(documents.make("event", self.engine.clock.now(), name=name,
                                        data=documents.json_safe(data)), final=True)


def calibrate_instrument(instrument: Any, settings: Any, plan: InstrumentPlan | None = None,
                         max_duration_s: float = 240.0, sinks: list[Any] | None = None
                         ) -> Calibration:
    """Calibrate the instrument with the sample in it (both segments, records in memory, no
    run folder); outputs at 0 V on every exit. Used by experiment commands without
    ``--calibration`` on hardware.

    Raises:
        CalibrationError: no object, a failed segment, or not precise enough.
    """
    import pandas as pd

    from ekstretch.control.controllers import ProportionalController

    plan = plan or InstrumentPlan.for_settings(settings)
    ctrl = ProportionalController(plan.gain_V_per_um, plan.voltage_V,
                                  settings.device.electronics.v_max_V)
    mrun = _MemoryRun(instrument, settings, ctrl, list(sinks or []))
    try:
        out = run_instrument_calibration(mrun, instrument, settings, plan, max_duration_s)
    finally:
        mrun.sinks.close()
    _check_result(out)
    cols = mrun.memory.columns()
    frames = pd.DataFrame(cols) if cols else pd.DataFrame()
    if len(frames):
        frames = frames[frames["segment"] >= 1]
    return analyse_instrument(frames, out.streak_image, out.streak_roi, out.provisional_px,
                              plan, instrument.camera.pixel_um, settings.timing.frame_s,
                              settings.timing.exposure_s)


ANALYSABLE = frozenset({"completed", "duration", "camera_timeout", "no_object",
                        "stopped by user"})
"""Stop reasons of the held segment after which what was collected is analysed (and accepted
if precise enough)."""


def _check_result(out: InstrumentRunResult) -> None:
    """Raise CalibrationError when the run cannot give a calibration (KeyboardInterrupt or
    :class:`~ekstretch.engine.signals.Terminated` when a signal stopped it)."""
    reason = out.stop_reason
    res = out.results[-1] if out.results else None
    if reason == "step_too_weak":
        raise CalibrationError("an open-loop step did not overcome the flow at ±X: raise the "
                               "step voltage (--step-voltage) or lower Vs")
    if reason == "interrupted":
        raise KeyboardInterrupt
    if reason == "terminated":  # the program ends as for a signal anywhere else
        import signal

        from ekstretch.engine.signals import Terminated, received

        raise Terminated(received() or signal.SIGTERM)
    if reason not in ANALYSABLE or (res is not None and res.failed
                                    and reason != "camera_timeout"):
        raise CalibrationError(f"calibration run stopped: {reason} "
                               f"({res.error if res is not None else ''})")
    if out.pairs == 0:
        if reason == "no_object":
            raise CalibrationError("no object came into the field to hold (search timeout): "
                                   "check the sample and the field of view")
        raise CalibrationError(f"no tracked frames of a held object before the run stopped "
                               f"({reason}{': ' + res.error if res and res.error else ''})")


def calibration_from_run(root: Any) -> Calibration:
    """Recompute the calibration of a calibration run folder from its dataset (frames,
    streak.npy, run.json)."""
    from pathlib import Path

    from ekstretch.data.reader import open_run

    run = open_run(root)
    if run.run_kind != "calibrate":
        raise CalibrationError(f"{root} is a {run.run_kind} run, not a calibration")
    meta = run.meta["plan"]
    plan = InstrumentPlan(**meta["instrument_plan"])
    starts = {d["data"].get("segment"): d["data"] for d in run.of_kind("event", "segment_start")}
    seg1 = starts.get(1)
    if seg1 is None:
        raise CalibrationError(f"{root}: the held-object segment never started")
    sp = Path(root) / STREAK_FILE
    image = np.load(sp) if sp.exists() else None
    roi = tuple(starts[0]["roi"]) if 0 in starts else (0, 0, 0, 0)
    frames = run.frames[run.frames["segment"] >= 1] if len(run.frames) else run.frames
    ts = run.settings["timing"]
    return analyse_instrument(frames, image, roi, tuple(seg1["provisional_px"]), plan,
                              float(meta["pixel_um"]), float(ts["frame_s"]),
                              float(ts["exposure_s"]), software_version=str(
                                  run.meta.get("software_version", "")))


class CalibrationProgressBar:
    """A tqdm bar over ``--max-duration`` showing what the calibration has collected and what
    it still needs (a lossy sink)."""

    name = "progress"
    critical = False

    def __init__(self, max_duration_s: float, disable: bool = False) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=round(max_duration_s), unit="s", desc="calibrate",
                        disable=disable, leave=False, mininterval=0.5,
                        bar_format="{desc}: {n:.0f}/{total:.0f} s |{bar}|{postfix}")
        self._t0: float | None = None
        self._n = 0.0
        self._state = ""
        self._info = ""

    def __call__(self, doc: dict[str, Any]) -> None:
        """Follow the clock, the state and the progress events."""
        kind = doc["doc"]
        if kind == "event" and doc.get("name") == "calibration_progress":
            self._info = progress_text(doc["data"])
            self.bar.set_postfix_str(f"{self._state}; {self._info}")
            return
        if kind != "frame":
            return
        t = float(doc["t_s"])
        if self._t0 is None:
            self._t0 = t
        if doc["state"] != self._state:
            self._state = str(doc["state"])
            if self._state == "streak":
                self._info = "long exposure (stagnation point from the streaks)"
            self.bar.set_postfix_str(f"{self._state}; {self._info}")
        n = min(t - self._t0, float(self.bar.total or 0.0))
        if n - self._n >= 0.5:
            self.bar.update(n - self._n)
            self._n = n

    def close(self) -> None:
        """Close the bar."""
        self.bar.close()


def progress_text(data: dict[str, Any]) -> str:
    """'1 object, steps +3/−3 of 3; σ x 0.21/0.15 µm, y …, ε̇ 2.1/1.5 %, c 0.9/1.5 %'."""
    s, tg = data.get("sigmas") or {}, data.get("targets") or {}
    st = data.get("steps") or {}
    parts = [f"{data.get('objects', 0)} object(s), steps +{st.get('+', 0)}/−{st.get('-', 0)}"
             f" of {data.get('min_steps_each_way', 0)}"]
    if not s:
        parts.append("collecting")
    else:
        def um(k: str) -> str:
            v = s.get(k)
            return "—" if v is None else f"{v:.2f}/{tg.get(k, 0):.2f} µm"

        def pc(k: str) -> str:
            v = s.get(k)
            return "—" if v is None else f"{100 * v:.1f}/{100 * tg.get(k, 0):.1f} %"

        parts.append(f"σ x {um('x_um')}, y {um('y_um')}, ε̇ {pc('strain_rate_rel')}, "
                     f"c {pc('drift_rel')}")
    return "; ".join(parts)
