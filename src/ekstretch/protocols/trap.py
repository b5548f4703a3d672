"""The trap protocol: search → capture → hold, as a declared state machine on the run engine.

States (every transition is a ``transition`` document with its reason)::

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

import enum
import math
from dataclasses import dataclass
from typing import Any

from ekstretch.engine.commands import Command, Feedback, Observation
from ekstretch.engine.machine import ControlError
from ekstretch.hardware.base import Frame
from ekstretch.protocols.follow import Follower, FollowingMachine, TrappedTest
from ekstretch.tracking.roi import TrackStatus

MAX_GAIN_V_PER_UM = 100.0
"""Upper limit of a live gain change, V/µm."""


class TrapState(enum.StrEnum):
    """States of the trap protocol."""

    SEARCH = "search"
    CAPTURE = "capture"
    HOLD = "hold"


SEARCH, CAPTURE, HOLD = TrapState.SEARCH, TrapState.CAPTURE, TrapState.HOLD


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


class TrapProtocol(FollowingMachine):
    """Search, capture and hold one object (a :class:`~ekstretch.engine.machine.Machine`).

    Args:
        sensor_shape: (height, width) of the camera sensor, px.
        stagnation_px: calibrated stagnation point, sensor px (col, row).
        pixel_um: sample-plane pixel size, µm.
        params: protocol parameters.
        frame_s: frame period, s.
        hold_gain_V_per_um: the hold gain (None: a controller without a gain, e.g. predictive).
        v_max_V: amplifier limit (live voltage changes are validated against it), V.
        threshold, neighborhood, min_density: tracking parameters.
    """

    State = TrapState
    TRANSITIONS = {
        SEARCH: frozenset({CAPTURE}),
        CAPTURE: frozenset({HOLD, SEARCH}),
        HOLD: frozenset(),
    }
    initial = SEARCH
    IDLE_STATES = frozenset({SEARCH})

    def __init__(self, sensor_shape: tuple[int, int], stagnation_px: tuple[float, float],
                 pixel_um: float, params: TrapParams, frame_s: float,
                 hold_gain_V_per_um: float | None, v_max_V: float,
                 threshold: float | None = None, neighborhood: int = 5,
                 min_density: int = 6) -> None:
        super().__init__()
        p = self.params = params
        self.frame_s = frame_s
        self.v_max_V = v_max_V
        self.vs_V = p.vs_V
        self.follower = Follower(
            sensor_shape, stagnation_px, pixel_um, p.search_px, p.roi_px, threshold,
            neighborhood, min_density, p.max_jump_um, p.exclude_band_um, p.min_intensity,
        )
        self.trapped = TrappedTest(max(2, round(p.history_s / frame_s)), p.trapped_rms_um,
                                   p.trapped_rms_y_um)
        self.hold_gain = hold_gain_V_per_um
        cg = p.capture_gain_V_per_um
        self.capture_gain = (cg if cg is not None else (hold_gain_V_per_um or 1.0)) \
            if hold_gain_V_per_um is not None else None
        self.t_hold_start_s = math.nan
        self.escape_s = math.nan
        self.lost = False
        self._misses = 0
        self.follower.to_search()

    # ------------------------------------------------------------------ transitions
    def on_enter(self, state: TrapState, t_s: float) -> None:
        """Reset the counters; search forgets the object, hold starts its clock."""
        self._misses = 0
        self.trapped.clear()
        if state == SEARCH:
            self.follower.to_search()
        if state == HOLD:
            self.t_hold_start_s = t_s

    def shift_timers(self, dt_s: float) -> None:
        """Leave a pause out of the hold time and the timeouts."""
        super().shift_timers(dt_s)
        if not math.isnan(self.t_hold_start_s):
            self.t_hold_start_s += dt_s

    # ------------------------------------------------------------------ live control
    def apply_control(self, action: str, value: float) -> str:
        """``gain`` (V/µm, capture and hold) or ``voltage`` (Vs, V) from the next frame."""
        v = _finite(value, action)
        if action == "gain":
            if self.hold_gain is None:
                raise ControlError("this controller has no gain (predictive)")
            if not 0 <= v <= MAX_GAIN_V_PER_UM:
                raise ControlError(f"gain {v:g} V/µm is outside [0, {MAX_GAIN_V_PER_UM:g}] V/µm")
            self.hold_gain = self.capture_gain = v
            return f"gain {v:g} V/µm"
        if action == "voltage":
            if not 0 <= v <= self.v_max_V:
                raise ControlError(f"voltage {v:g} V is outside [0, {self.v_max_V:g}] V "
                                   "(the amplifier limit)")
            self.vs_V = v
            return f"Vs {v:g} V"
        raise ControlError(f"unknown control {action!r} (gain, voltage)")

    def limits(self) -> dict[str, Any]:
        """Limits of the live controls."""
        return {"v_max_V": self.v_max_V, "gain_max_V_per_um": MAX_GAIN_V_PER_UM,
                "has_gain": self.hold_gain is not None, "voltage_name": "Vs"}

    # ------------------------------------------------------------------ per frame
    def observe(self, frame: Frame) -> Observation:
        """Find (SEARCH) or follow (CAPTURE/HOLD) the object in this frame."""
        return self.follower.observe(frame, self.state == SEARCH)

    def _cmd(self, voltages: tuple[float, float] | None = None, gain: float | None = None,
             stop: bool = False, reason: str = "") -> Command:
        fb = None if voltages is not None else Feedback(self.vs_V, 0.0, gain)
        return Command(voltages=voltages, feedback=fb, roi=self.follower.take_roi(),
                       stop=stop, reason=reason)

    def hold(self, frame: Frame, obs: Observation) -> Command:
        """Paused: keep the feedback on the held object."""
        return self._cmd(gain=self.hold_gain if self.state == HOLD else self.capture_gain)

    def decide(self, frame: Frame, obs: Observation) -> Command:
        """Voltages and transitions for this frame."""
        t = frame.t_exposure_end_s
        p = self.params
        vs = self.vs_V
        if self.state == SEARCH:
            if obs.status == "found":
                self.go(CAPTURE, t, f"object at x={obs.x_um:.1f} µm, y={obs.y_um:.1f} µm")
                return self._cmd(gain=self.capture_gain)
            if t - self.t_state_s > p.search_timeout_s:
                return self._cmd((0.0, 0.0), stop=True, reason="no_object")
            return self._cmd((vs, vs))
        # CAPTURE or HOLD
        self._misses = 0 if obs.status == TrackStatus.OK.value else self._misses + 1
        if self._misses >= p.lost_frames:
            if self.state == HOLD:
                self.lost = True
                return self._cmd((0.0, 0.0), stop=True, reason="lost")
            self.go(SEARCH, t, f"lost during capture ({obs.status})")
            return self._cmd((vs, vs))
        if self.state == CAPTURE:
            rms = self.trapped.add(obs)
            if rms is not None:
                rx, ry = rms
                self.go(HOLD, t, f"running RMS x {rx:.2f} µm < {p.trapped_rms_um}, "
                        f"y {ry:.2f} µm < {p.trapped_rms_y_um}")
                return self._cmd(gain=self.hold_gain)
            if t - self.t_state_s > p.capture_timeout_s:
                self.go(SEARCH, t, "capture timeout")
                return self._cmd((vs, vs))
            return self._cmd(gain=self.capture_gain)
        # HOLD
        if obs.found and abs(obs.x_um) > p.escape_um and math.isnan(self.escape_s):
            self.escape_s = t - self.t_hold_start_s
            return self._cmd((0.0, 0.0), stop=True, reason="escaped")
        if t - self.t_hold_start_s >= p.hold_s:
            return self._cmd(gain=self.hold_gain, stop=True, reason="completed")
        return self._cmd(gain=self.hold_gain)


def _finite(value: Any, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ControlError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ControlError(f"{name} must be finite, got {value!r}")
    return v
