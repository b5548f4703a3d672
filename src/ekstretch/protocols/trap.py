"""The trap protocol: search → capture → hold, as a state machine driving the frame loop.

States (every transition is recorded in ``TrapProtocol.events`` with its reason)::

    SEARCH ──object found──► CAPTURE ──running RMS of x < threshold──► HOLD ──hold_s──► done
      ▲  (field on, search     │  (P feedback towards x = 0,             │ lost → "lost"
      │   frame)               │   ROI follows)                          │ |x| > escape_um
      └── lost / timeout ──────┘                                         │   → "escaped"
    search timeout → stop "no_object"

Search uses the full search frame with V1 = V2 = Vs; the first candidate nearest the stagnation
point (optionally outside a central band, and above a minimum intensity) is taken; the camera
ROI then shrinks to the tracking ROI around it, and follows it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ekstretch.control.controllers import Controller
from ekstretch.control.loop import Command, Observation
from ekstretch.hardware.base import Camera, Frame
from ekstretch.protocols.follow import Follower, control_input
from ekstretch.tracking.roi import TrackStatus

SEARCH, CAPTURE, HOLD = "search", "capture", "hold"


@dataclass(frozen=True)
class TrapParams:
    """Protocol parameters (µm, s, V).

    Attributes:
        vs_V: stretching voltage (V1+V2)/2.
        hold_s: how long to hold once trapped.
        capture_gain_V_per_um: gain while bringing the object in (None: the hold gain, or
            1 V/µm if the hold gain is 0).
        trapped_rms_um: capture ends when the running RMS of x over ``history_s`` is below
            this and the running RMS of y below ``trapped_rms_y_um`` (the compressional well
            is soft at low voltage, so y gets its own, looser threshold).
        history_s: length of the running history.
        escape_um: |x| beyond this during HOLD counts as an escape.
        lost_frames: this many consecutive frames without the object = lost.
        search_timeout_s, capture_timeout_s: give up searching / re-search after this long.
        search_px, roi_px: search frame and tracking ROI sides, px.
        exclude_band_um: central band excluded from search (None: off).
        min_intensity: search screen, ADU.
        max_jump_um: tracker jump limit between frames.
    """

    vs_V: float
    hold_s: float
    capture_gain_V_per_um: float | None = None
    trapped_rms_um: float = 1.5
    trapped_rms_y_um: float = 5.0
    history_s: float = 1.0
    escape_um: float = 10.0
    lost_frames: int = 10
    search_timeout_s: float = 120.0
    capture_timeout_s: float = 20.0
    search_px: int = 600
    roi_px: int = 128
    exclude_band_um: float | None = None
    min_intensity: float = 0.0
    max_jump_um: float = 8.0


@dataclass
class TrapEvent:
    """A state transition."""

    t_s: float
    state: str
    reason: str


@dataclass
class TrapProtocol:
    """Tracker and policy for :class:`~ekstretch.control.loop.FrameLoop`.

    Args:
        camera: to move the ROI between the search frame and the tracking ROI.
        stagnation_px: calibrated stagnation point, sensor px (col, row).
        pixel_um: sample-plane pixel size, µm.
        controller: the hold controller (its vs_V and setpoint are used).
        params: protocol parameters.
        frame_s: frame period, s.
        threshold: fixed threshold (ADU) or None for automatic.
        neighborhood, min_density: clustering parameters.
        timing, processing_s: the loop's timing mode and charged processing time, so the
            controller knows when its voltages will act.
    """

    camera: Camera
    stagnation_px: tuple[float, float]
    pixel_um: float
    controller: Controller
    params: TrapParams
    frame_s: float
    threshold: float | None = None
    neighborhood: int = 5
    min_density: int = 6
    timing: str = "asap"
    processing_s: float = 0.0
    state: str = SEARCH
    events: list[TrapEvent] = field(default_factory=list)
    t_hold_start_s: float = math.nan
    escape_s: float = math.nan
    lost: bool = False
    _t_state: float = math.nan
    _misses: int = 0

    def __post_init__(self) -> None:
        p = self.params
        self.follower = Follower(
            self.camera, self.stagnation_px, self.pixel_um, p.search_px, p.roi_px,
            self.threshold, self.neighborhood, self.min_density, p.max_jump_um,
            p.exclude_band_um, p.min_intensity,
        )
        self._history: deque[tuple[float, float]] = deque(
            maxlen=max(2, round(p.history_s / self.frame_s))
        )
        self._hold_gain = getattr(self.controller, "gain_V_per_um", None)
        self._capture_gain = p.capture_gain_V_per_um
        if self._capture_gain is None:
            self._capture_gain = self._hold_gain if self._hold_gain else 1.0
        self.follower.to_search()

    # ------------------------------------------------------------------ transitions
    def _enter(self, state: str, t_s: float, reason: str) -> None:
        self.state = state
        self._t_state = t_s
        self.events.append(TrapEvent(t_s, state, reason))
        self._misses = 0
        self._history.clear()
        if state == SEARCH:
            self.follower.to_search()
            self.controller.reset()
        if state == HOLD:
            self.t_hold_start_s = t_s
            self._set_gain(self._hold_gain)
        if state == CAPTURE:
            self._set_gain(self._capture_gain)

    def _set_gain(self, gain: float | None) -> None:
        if gain is not None and hasattr(self.controller, "gain_V_per_um"):
            self.controller.gain_V_per_um = gain  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ external control
    def set_gain(self, gain_V_per_um: float) -> None:
        """Use this proportional gain from now on, in capture and hold (live control)."""
        self._hold_gain = self._capture_gain = gain_V_per_um
        self._set_gain(gain_V_per_um)

    def shift_timers(self, dt_s: float) -> None:
        """Leave ``dt_s`` out of the state timers (hold time, timeouts), e.g. after a pause."""
        self._t_state += dt_s
        if not math.isnan(self.t_hold_start_s):
            self.t_hold_start_s += dt_s

    # ------------------------------------------------------------------ tracker
    def track(self, frame: Frame) -> Observation:
        """Find (SEARCH) or follow (CAPTURE/HOLD) the object in this frame."""
        if math.isnan(self._t_state):
            self._enter(SEARCH, frame.t_exposure_end_s, "start")
        return self.follower.observe(frame, self.state == SEARCH)

    # ------------------------------------------------------------------ policy
    def policy(self, frame: Frame, obs: Observation) -> Command:
        """Voltages and transitions for this frame."""
        t = frame.t_exposure_end_s
        p = self.params
        vs = self.controller.vs_V
        inp = control_input(frame, obs, self.frame_s, self.timing, self.processing_s)
        if self.state == SEARCH:
            if obs.status == "found":
                self._enter(CAPTURE, t, f"object at x={obs.x_um:.1f} µm, y={obs.y_um:.1f} µm")
                v1, v2 = self.controller.update(inp)
                return Command(v1, v2, CAPTURE)
            if t - self._t_state > p.search_timeout_s:
                return Command(0.0, 0.0, SEARCH, stop=True, reason="no_object")
            return Command(vs, vs, SEARCH)
        # CAPTURE or HOLD
        if obs.status == TrackStatus.OK.value:
            self._misses = 0
        else:
            self._misses += 1
        if self._misses >= p.lost_frames:
            if self.state == HOLD:
                self.lost = True
                return Command(0.0, 0.0, HOLD, stop=True, reason="lost")
            self._enter(SEARCH, t, f"lost during capture ({obs.status})")
            return Command(vs, vs, SEARCH)
        v1, v2 = self.controller.update(inp)
        if self.state == CAPTURE:
            if obs.found:
                self._history.append((obs.x_um, obs.y_um))
            if len(self._history) == self._history.maxlen:
                rx, ry = np.sqrt(np.mean(np.square(self._history), axis=0))
                if rx < p.trapped_rms_um and ry < p.trapped_rms_y_um:
                    self._enter(HOLD, t, f"running RMS x {rx:.2f} µm < {p.trapped_rms_um}, "
                                f"y {ry:.2f} µm < {p.trapped_rms_y_um}")
                    return Command(*self.controller.update(inp), HOLD)
            if t - self._t_state > p.capture_timeout_s:
                self._enter(SEARCH, t, "capture timeout")
                return Command(vs, vs, SEARCH)
            return Command(v1, v2, CAPTURE)
        # HOLD
        if obs.found and abs(obs.x_um) > p.escape_um and math.isnan(self.escape_s):
            self.escape_s = t - self.t_hold_start_s
            return Command(0.0, 0.0, HOLD, stop=True, reason="escaped")
        if t - self.t_hold_start_s >= p.hold_s:
            return Command(v1, v2, HOLD, stop=True, reason="completed")
        return Command(v1, v2, HOLD)


def summarize_hold(
    records: dict[str, np.ndarray],
    frame_s: float,
    exposure_s: float,
    strain_rate_per_s: float,
    drift_um_per_s_per_V: float,
    temperature_K: float,
    delay_frames: int = 0,
) -> dict[str, Any]:
    """Trap statistics of the HOLD phase (µm, s, nN/m).

    ``diffusion_um2_per_s`` is estimated from the x increments after removing the modelled
    deterministic motion (strain flow and commanded drift), corrected for exposure averaging
    (the increments of blurred Brownian positions have variance 2D(tₛ − tₑ/3)).
    ``delay_frames``: 0 when the voltages recorded with frame n act from frame n on (``asap``),
    1 when they act one frame later (``frame`` timing).
    """
    from ekstretch.analysis.trap_stats import positional_rms_um, stiffness_nN_per_m

    hold = records["phase"] == HOLD
    x = records["x_um"][hold]
    y = records["y_um"][hold]
    t = records["t_s"][hold]
    ok = np.isfinite(x)
    out: dict[str, Any] = {
        "hold_frames": int(hold.sum()),
        "trapped_s": float(t[-1] - t[0] + frame_s) if hold.any() else 0.0,
        "sigma_x_um": positional_rms_um(x[ok]) if ok.sum() > 1 else math.nan,
        "sigma_y_um": positional_rms_um(y[ok]) if ok.sum() > 1 else math.nan,
        "mean_x_um": float(np.mean(x[ok])) if ok.any() else math.nan,
        "mean_y_um": float(np.mean(y[ok])) if ok.any() else math.nan,
    }
    out["stiffness_x_nN_per_m"] = float(stiffness_nN_per_m(out["sigma_x_um"], temperature_K))
    out["diffusion_um2_per_s"] = math.nan
    if ok.sum() > 10:
        v1 = records["V1"][hold]
        v2 = records["V2"][hold]
        d = int(delay_frames)
        dv = (v1 - v2) / 2
        dx = np.diff(x)[d:]
        dv = dv[: dv.size - 1 - d] if d else dv[:-1]
        pred = (strain_rate_per_s * x[d:-1] - drift_um_per_s_per_V * dv) * frame_s
        r = dx - pred
        r = r[np.isfinite(r)]
        if r.size > 10:
            eff = max(frame_s - exposure_s / 3.0, 1e-12)
            out["diffusion_um2_per_s"] = float(np.var(r) / (2 * eff))
    return out


@dataclass
class TrapRun:
    """Everything a trap run leaves: per-frame records, summary, state events."""

    records: dict[str, np.ndarray]
    summary: dict[str, Any]
    events: list[TrapEvent]
    error: str | None


def run_trap(
    instrument: Any,
    settings: Any,
    calibration: Any,
    params: TrapParams,
    controller: Controller,
    timing: str = "asap",
    progress: Any = None,
    observer: Any = None,
) -> TrapRun:
    """Run search → capture → hold on an instrument; outputs at 0 V on every exit.

    Args:
        instrument: :class:`~ekstretch.protocols.backend.Instrument`.
        settings: validated :class:`~ekstretch.config.Settings`.
        calibration: object with ``stagnation_px``, ``strain_rate_per_s_per_V``,
            ``drift_um_per_s_per_V`` (a :class:`~ekstretch.tracking.calibration.Calibration`).
        params: protocol parameters.
        controller: the hold controller.
        timing: 'asap' or 'frame'.
        progress: optional callable (state, t_s) called once per frame.
        observer: optional live observer (a dashboard, :class:`ekstretch.dashboard.LiveHub`):
            ``observer.attach(loop, protocol, controller)`` is called once before the run and
            returns the policy to run; it may wrap ``loop.tracker`` and ``loop.on_frame``.
    """
    from ekstretch.control.loop import FrameLoop, LoopSettings

    ts = settings.timing
    proto = TrapProtocol(
        instrument.camera, tuple(calibration.stagnation_px), instrument.camera.pixel_um,
        controller, params, ts.frame_s, settings.tracking.threshold_adu,
        settings.tracking.neighborhood, settings.tracking.min_density, timing,
        settings.control.processing_s,
    )
    loop_settings = LoopSettings(
        frame_s=ts.frame_s, timing=timing, processing_s=settings.control.processing_s,
        watchdog_frames=settings.control.watchdog_frames,
    )

    def on_frame(frame: Frame, obs: Observation, cmd: Command) -> None:
        if progress is not None:
            progress(proto.state, frame.t_exposure_end_s)

    loop = FrameLoop(instrument.camera, instrument.output, instrument.clock, loop_settings,
                     proto.track, on_frame)
    instrument.camera.set_exposure(ts.exposure_s, ts.frame_s)
    policy = proto.policy if observer is None else observer.attach(loop, proto, controller)
    res = loop.run(policy)
    rec = res.records.columns()
    vs = params.vs_V
    strain = calibration.strain_rate_per_s_per_V * vs
    drift = calibration.drift_um_per_s_per_V
    summary = summarize_hold(rec, ts.frame_s, ts.exposure_s, strain, drift,
                             settings.device.temperature_K, 1 if timing == "frame" else 0)
    proc = rec["processing_us"]
    summary.update(
        lost=bool(proto.lost),
        escape_s=float(proto.escape_s),
        frame_time_s=ts.frame_s,
        exposure_s=ts.exposure_s,
        timing=timing,
        strain_rate_per_s=strain,
        drift_um_per_s_per_V=drift,
        gain_V_per_um=float(getattr(controller, "gain_V_per_um", math.nan)),
        voltage_V=vs,
        mean_processing_us=float(np.mean(proc)) if proc.size else math.nan,
        median_loop_overhead_us=float(np.median(res.overhead_us)) if res.overhead_us else math.nan,
        dropped_frames=res.dropped_frames,
        frames=res.frames,
        stop_reason=res.stop_reason,
        error=res.error,
        reached_hold=not math.isnan(proto.t_hold_start_s),
    )
    return TrapRun(rec, summary, proto.events, res.error)
