"""High-throughput stretching: search → screen → capture → equilibrate → stretch → release.

The paper's automated protocol (section "High-throughput stretching", Supplementary Fig. S1)
as a declared state machine (:class:`~ekstretch.engine.machine.Machine`) on the run engine.
Every transition is a ``transition`` document with its reason, and every wait has a timeout
that recovers to SEARCH::

            ┌──────────────────────────────────────────────────────────────────┐
            ▼                                                                  │
        SEARCH ──candidate (outside the central band)──► SCREEN               │
          field on (search V)                              │ mean intensity    │
                                        < min ─────────────┤ over N frames     │
                                        (rejected)         ▼ ≥ min (intact)    │
                                        RELEASE ◄──── CAPTURE ── timeout ──────┤
                                           ▲            │ running RMS < thr    │
                                           │            ▼                      │
                                           │      EQUILIBRATE  field off (Vs=0), feedback on
                                           │            │ equilibrate_s        │
                                           │            ▼                      │
                                           ├───── STRETCH  recording, stretch V, feedback on
                                           │   fully stretched (range of the last history_s
                                           │   of extension < thr and extension > min)
                                           │   or stretch timeout              │
                                           │   (look-ahead: a candidate in the last frame
                                           │    → SCREEN it at once, no release)
                                           └── |x| > release_um, out of view or timeout
                                                                               ┘
    lost (any tracking state) → SEARCH (a molecule being recorded ends as "lost")

Release pushes the molecule out along its side of x with a drift offset (feedback off; by
default the highest safe one: one electrode at 0 V, the other at v_max), so it leaves along the
x axis — the band the search ignores. Screen and capture run at their own voltage and gain
(``capture_V``, ``capture_gain_V_per_um``); see docs/stretch.md for the time budget.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ekstretch.engine import documents
from ekstretch.engine.commands import Command, Feedback, Observation
from ekstretch.engine.machine import ControlError
from ekstretch.hardware.base import Frame
from ekstretch.protocols.follow import Follower, FollowingMachine
from ekstretch.tracking.roi import TrackStatus
from ekstretch.tracking.search import find_candidates


class StretchState(enum.StrEnum):
    """States of the stretch protocol."""

    SEARCH = "search"
    SCREEN = "screen"
    CAPTURE = "capture"
    EQUILIBRATE = "equilibrate"
    STRETCH = "stretch"
    RELEASE = "release"


SEARCH, SCREEN, CAPTURE, EQUILIBRATE, STRETCH, RELEASE = tuple(StretchState)
STATES = tuple(StretchState)


@dataclass(frozen=True)
class StretchParams:
    """Protocol parameters (V, µm, s, ADU).

    Attributes:
        search_V: Vs while searching (molecules flow in).
        stretch_V: Vs while stretching.
        gain_V_per_um: proportional gain in the equilibrate and stretch states.
        capture_V: Vs while screening and capturing (None: search_V). Higher than the paper's
            20 V: the compressional approach along y goes as exp(−ε̇t) with ε̇ ∝ Vs, so the
            capture is shorter. Not much higher: the molecule stretches on its way in, and
            10 s of equilibration (τ ≈ 6 s for T4) must still undo it (docs/stretch.md).
        capture_gain_V_per_um: proportional gain while screening and capturing (None:
            gain_V_per_um); raised with capture_V so that the loop stays well above ε̇.
        capture_max_push_V: while screening and capturing, the gain is lowered for a
            candidate far out in x so that |V1 − V2|/2 stays below this (None: no limit): the
            drift per frame must stay within the tracker's jump limit (≈ 2.5 µm/(s·V) × 40 V ×
            50 ms ≈ 5 µm < 8 µm on the t4 twin).
        min_intensity: screen: mean total intensity of an intact molecule must reach this.
        screen_frames: frames averaged by the screen.
        trapped_rms_um, trapped_rms_y_um, capture_history_s: trapped when the running RMS
            (about the stagnation point) of x (y) over the last capture_history_s is below these.
        history_s: the full-extension test's window, s.
        equilibrate_s: field-off time before stretching.
        stretched_range_um, min_extension_um: fully stretched when the range of extension over
            the last history_s is below stretched_range_um and the extension exceeds
            min_extension_um.
        release_V: Vs while releasing (None: the highest the push allows, v_max/2).
        release_push_V: (V2−V1)/2 magnitude used to push the molecule out (None: the highest
            safe one, min(release Vs, v_max − release Vs): one electrode at 0 V, the other at
            v_max with the default release_V).
        release_um: release ends when |x| exceeds this.
        capture_timeout_s, stretch_timeout_s, release_timeout_s: timeouts.
        lost_frames: consecutive frames without the molecule that count as lost.
        release_lost_frames: in RELEASE, consecutive frames without the molecule after which
            it has left (a fast push moves it further than the tracker's jump limit per frame).
        lookahead: when a molecule is done, look in its last frame for the next candidate
            (outside the central band, at least lookahead_min_dx_um away along x from the
            finished molecule) and screen it at once instead of releasing and searching: the
            capture feedback centres the new candidate and the strain flow carries the
            finished molecule out (their separation along x grows as exp(ε̇t)).
        lookahead_min_dx_um: minimum x separation of a look-ahead candidate from the finished
            molecule, µm.
        exclude_band_um: the search ignores |y| below this.
        search_px, roi_px, max_jump_um: see Follower.
        perturb_check_every: frames between checks for another molecule in the ROI.
        perturb_distance_um, perturb_min_sightings: a molecule is 'perturbed' when another
            bright region comes within this distance of it in at least this many checks.
    """

    search_V: float = 20.0
    stretch_V: float = 50.0
    gain_V_per_um: float = 2.2
    capture_V: float | None = 60.0
    capture_gain_V_per_um: float | None = 3.3
    capture_max_push_V: float | None = 40.0
    min_intensity: float = 0.0
    screen_frames: int = 3
    trapped_rms_um: float = 1.5
    trapped_rms_y_um: float = 8.0
    capture_history_s: float = 0.5
    history_s: float = 1.0
    equilibrate_s: float = 10.0
    stretched_range_um: float = 1.5
    min_extension_um: float = 20.0
    release_V: float | None = None
    release_push_V: float | None = None
    release_um: float = 30.0
    capture_timeout_s: float = 20.0
    stretch_timeout_s: float = 40.0
    release_timeout_s: float = 8.0
    lost_frames: int = 10
    release_lost_frames: int = 3
    lookahead: bool = True
    lookahead_min_dx_um: float = 12.0
    exclude_band_um: float | None = 6.0
    search_px: int = 600
    roi_px: int = 448
    max_jump_um: float = 8.0
    perturb_check_every: int = 4
    perturb_distance_um: float = 3.0
    perturb_min_sightings: int = 2


@dataclass
class MoleculeState:
    """Book-keeping of the molecule in progress."""

    molecule_id: int
    t_screen_s: float
    screen_intensity: list[float] = field(default_factory=list)
    t_stretch_s: float = math.nan
    extension: list[float] = field(default_factory=list)
    t: list[float] = field(default_factory=list)
    intensity: list[float] = field(default_factory=list)
    others_seen: int = 0
    true_ids: list[int] = field(default_factory=list)
    true_broken: bool | None = None
    true_perturbed: bool = False


class StretchProtocol(FollowingMachine):
    """The automated stretching protocol (see the module docstring).

    Args:
        sensor_shape: (height, width) of the camera sensor, px.
        stagnation_px: calibrated stagnation point, sensor px (col, row).
        pixel_um: sample-plane pixel size, µm.
        params: protocol parameters.
        frame_s: frame period, s.
        v_max_V: amplifier limit, V.
        threshold, neighborhood, min_density: tracking parameters.
        first_molecule_id: id of the first molecule (ids continue across sessions).
        t_offset_s: experiment time of earlier sessions, s (added to molecule times).

    Each recorded molecule goes out as a ``molecule_start`` and a ``molecule_end`` document
    (``row``: its molecules-table row); the frames it is recorded in carry ``recording``.
    """

    State = StretchState
    TRANSITIONS = {
        SEARCH: frozenset({SCREEN}),
        SCREEN: frozenset({CAPTURE, RELEASE, SEARCH}),
        CAPTURE: frozenset({EQUILIBRATE, RELEASE, SEARCH}),
        EQUILIBRATE: frozenset({STRETCH, SEARCH}),
        STRETCH: frozenset({RELEASE, SCREEN, SEARCH}),
        RELEASE: frozenset({SEARCH}),
    }
    initial = SEARCH
    IDLE_STATES = frozenset({SEARCH, RELEASE})

    def __init__(self, sensor_shape: tuple[int, int], stagnation_px: tuple[float, float],
                 pixel_um: float, params: StretchParams, frame_s: float, v_max_V: float,
                 threshold: float | None = None, neighborhood: int = 5, min_density: int = 6,
                 first_molecule_id: int = 1, t_offset_s: float = 0.0) -> None:
        super().__init__()
        self.params = p = params
        self.pixel_um, self.frame_s, self.v_max_V = pixel_um, frame_s, v_max_V
        self.threshold = threshold
        self.t_offset_s = t_offset_s
        self.follower = Follower(
            sensor_shape, stagnation_px, pixel_um, p.search_px, p.roi_px, threshold,
            neighborhood, min_density, p.max_jump_um, p.exclude_band_um, 0.0,
        )
        # the full-extension window spans history_s: n samples cover (n − 1) frame periods
        n = max(2, round(p.history_s / frame_s) + 1)
        nc = max(2, round(p.capture_history_s / frame_s) + 1)
        self._pos_hist: deque[tuple[float, float]] = deque(maxlen=nc)
        self._ext_hist: deque[float] = deque(maxlen=n)
        self._next_id = first_molecule_id
        self.molecule: MoleculeState | None = None
        self.screened_out = 0
        self.rows: list[dict[str, Any]] = []
        self.recording = False
        self._recorded_now = False
        self._misses = 0
        self._frame_in_state = 0
        self._push_sign = 1.0
        self._forget_id = False
        self.follower.to_search()

    # ------------------------------------------------------------------ transitions
    def on_enter(self, state: StretchState, t_s: float) -> None:
        """Reset the counters; search forgets the molecule."""
        self._misses = 0
        self._frame_in_state = 0
        self._pos_hist.clear()
        self._ext_hist.clear()
        if state == SEARCH:
            self.follower.to_search()
            self.molecule = None
            self.molecule_id = -1

    @property
    def capture_V(self) -> float:
        """Vs while screening and capturing, V."""
        p = self.params
        v = p.search_V if p.capture_V is None else p.capture_V
        return min(max(v, 0.0), self.v_max_V)

    @property
    def capture_gain_V_per_um(self) -> float:
        """Gain while screening and capturing, V/µm."""
        p = self.params
        return p.gain_V_per_um if p.capture_gain_V_per_um is None else p.capture_gain_V_per_um

    def _end_recording(self, outcome: str, t_s: float) -> None:
        m = self.molecule
        if m is None or math.isnan(m.t_stretch_s) or not self.recording:
            return
        self.recording = False
        row = self.molecule_row(m, outcome, t_s + self.t_offset_s)
        self.rows.append(row)
        self.emit(documents.make("molecule_end", t_s + self.t_offset_s,
                                 molecule_id=m.molecule_id, row=row))

    def molecule_row(self, m: MoleculeState, outcome: str, t_end_s: float) -> dict[str, Any]:
        """The molecules-table row of a finished molecule."""
        from ekstretch.analysis.stretching import extension_time_s

        t = np.asarray(m.t) - m.t_stretch_s
        ext = np.asarray(m.extension, dtype=float)
        ok = np.isfinite(ext)
        row: dict[str, Any] = {
            "molecule_id": m.molecule_id,
            "t_start_s": m.t_stretch_s + self.t_offset_s,
            "t_end_s": t_end_s,
            "max_extension_um": float(np.max(ext[ok])) if ok.any() else math.nan,
            "extension_time_s": (extension_time_s(t[ok], ext[ok]) if ok.sum() > 3
                                 else math.nan),
            "intensity_adu": float(np.mean(m.screen_intensity)) if m.screen_intensity
            else math.nan,
            "outcome": outcome,
            "flags": "",
            "n_frames": len(m.t),
            "others_seen": m.others_seen,
        }
        if m.true_ids:
            ids, counts = np.unique(m.true_ids, return_counts=True)
            row.update(true_object_id=int(ids[np.argmax(counts)]),
                       true_broken=bool(m.true_broken), true_perturbed=bool(m.true_perturbed),
                       true_switched=bool(len(ids) > 1))
        row.update(self.extra_row(m))
        row["flags"] = self.flag_rows(self.rows + [row])[m.molecule_id]
        return row

    def flag_rows(self, rows: list[dict[str, Any]]) -> dict[int, str]:
        """Quality flags of molecules-table rows (see :func:`molecule_flags`)."""
        return molecule_flags(rows, min_sightings=self.params.perturb_min_sightings)

    def shift_timers(self, dt_s: float) -> None:
        """Leave a pause out of the timeouts and the equilibration."""
        super().shift_timers(dt_s)

    # ------------------------------------------------------------------ live control
    def apply_control(self, action: str, value: float) -> str:
        """``gain`` (V/µm) or ``voltage`` (the stretching voltage, V) from the next frame."""
        from dataclasses import replace

        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ControlError(f"{action} must be a number, got {value!r}") from None
        if not math.isfinite(v):
            raise ControlError(f"{action} must be finite, got {value!r}")
        if action == "gain":
            if not 0 <= v <= 100.0:
                raise ControlError(f"gain {v:g} V/µm is outside [0, 100] V/µm")
            self.params = replace(self.params, gain_V_per_um=v)
            return f"gain {v:g} V/µm"
        if action == "voltage":
            if not 0 <= v <= self.v_max_V:
                raise ControlError(f"voltage {v:g} V is outside [0, {self.v_max_V:g}] V "
                                   "(the amplifier limit)")
            self.params = replace(self.params, stretch_V=v)
            return f"stretch voltage {v:g} V"
        raise ControlError(f"unknown control {action!r} (gain, voltage)")

    def limits(self) -> dict[str, Any]:
        """Limits of the live controls."""
        return {"v_max_V": self.v_max_V, "gain_max_V_per_um": 100.0, "has_gain": True,
                "voltage_name": "stretch_V"}

    # ------------------------------------------------------------------ extension points
    # (the defaults are the stretch protocol; the sort protocol overrides them)
    def _screen(self, level: float) -> tuple[bool, str]:
        """Whether a molecule of mean screen intensity ``level`` (ADU) is accepted, and why."""
        p = self.params
        if level >= p.min_intensity:
            return True, f"intensity {level:.0f} ≥ {p.min_intensity:.0f}"
        return False, f"intensity {level:.0f} < {p.min_intensity:.0f}"

    def _on_stretched(self, frame: Frame, obs: Observation, t: float, reason: str,
                      cmd: Command) -> Command:
        """Fully stretched: end the recording; screen the next candidate (look-ahead) or
        release."""
        self._end_recording("stretched", t)
        nxt = self._lookahead(frame, obs, t, reason)
        if nxt is not None:
            return nxt
        self._start_release(obs, t, reason)
        return self._release_command()

    def _on_stretch_timeout(self, frame: Frame, obs: Observation, t: float,
                            cmd: Command) -> Command:
        """Stretch timeout: end the recording; screen the next candidate or release."""
        self._end_recording("timeout", t)
        nxt = self._lookahead(frame, obs, t, "stretch timeout")
        if nxt is not None:
            return nxt
        self._start_release(obs, t, "stretch timeout")
        return self._release_command()

    def _lookahead(self, frame: Frame, obs: Observation, t: float, why: str) -> Command | None:
        """The next candidate in this (tracking-ROI) frame, screened at once: SCREEN on it with
        the capture feedback, or None (no usable candidate: release and search)."""
        p = self.params
        if not p.lookahead:
            return None
        x0, y0 = frame.roi[:2]
        sx, sy = self.follower.stagnation_index_px
        cands = find_candidates(frame.image, (sx - x0, sy - y0), self.pixel_um, self.threshold,
                                min_intensity=self.follower.min_intensity,
                                exclude_band_um=p.exclude_band_um)
        x_old = obs.x_um if np.isfinite(obs.x_um) else 0.0
        ok = [c for c in cands if c.passed_intensity
              and abs(c.x_um - x_old) >= p.lookahead_min_dx_um]
        if not ok:
            return None
        c = ok[0]  # nearest the stagnation point
        f = self.follower
        f.tracker.reset((c.x_um, c.y_um))
        f.roi_request = f.roi_policy.centred_on(c.x_px + x0, c.y_px + y0).as_tuple()
        self.molecule = MoleculeState(self._next_id, t)
        self._forget_id = True  # this frame still belongs to the finished molecule
        self.go(SCREEN, t, f"{why}; look-ahead candidate at x={c.x_um:.1f}, "
                f"y={c.y_um:.1f} µm")
        return self._capture_fb(Observation(True, c.x_um, c.y_um))

    def _policy_other(self, frame: Frame, obs: Observation, dt_state: float) -> Command | None:
        """Command for states a subclass adds (after loss handling); None: not one of them."""
        return None

    def extra_row(self, m: MoleculeState) -> dict[str, Any]:
        """Extra molecules.parquet columns for a finished molecule (none here)."""
        return {}

    # ------------------------------------------------------------------ commands
    def _fb(self, vs: float, setpoint_um: float = 0.0, velocity_um_per_s: float = 0.0,
            feedforward: tuple[float, float] | None = None,
            gain_V_per_um: float | None = None) -> Command:
        g = self.params.gain_V_per_um if gain_V_per_um is None else gain_V_per_um
        fb = Feedback(vs, setpoint_um, g, velocity_um_per_s, feedforward)
        return Command(feedback=fb, roi=self.follower.take_roi(), record=self._rec_cols())

    def _v(self, v1: float, v2: float) -> Command:
        return Command(voltages=(v1, v2), roi=self.follower.take_roi(),
                       record=self._rec_cols())

    def _rec_cols(self) -> dict[str, Any]:
        return {"recording": True} if self._recorded_now else {}

    # ------------------------------------------------------------------ per frame
    def observe(self, frame: Frame) -> Observation:
        """Search in SEARCH, follow the molecule otherwise."""
        return self.follower.observe(frame, self.state == SEARCH)

    def hold(self, frame: Frame, obs: Observation) -> Command:
        """Paused: keep the feedback on the held molecule (no recording, no transitions)."""
        self._recorded_now = False
        if self.state in (SCREEN, CAPTURE):
            return self._fb(self.capture_V, gain_V_per_um=self.capture_gain_V_per_um)
        vs = {EQUILIBRATE: 0.0, STRETCH: self.params.stretch_V}.get(self.state, 0.0)
        return self._fb(vs)

    def decide(self, frame: Frame, obs: Observation) -> Command:
        """Voltages and transitions for this frame."""
        self._recorded_now = False
        if self._forget_id:
            self._forget_id = False
            self.molecule_id = -1
        t = frame.t_exposure_end_s
        p = self.params
        self._frame_in_state += 1
        dt_state = t - self.t_state_s
        if self.state == SEARCH:
            if obs.status == "found":
                self.molecule = MoleculeState(self._next_id, t)
                self.go(SCREEN, t, f"candidate at x={obs.x_um:.1f}, y={obs.y_um:.1f} µm")
                return self._capture_fb(obs)
            return self._v(p.search_V, p.search_V)

        # tracking states: count losses
        self._misses = 0 if obs.status == TrackStatus.OK.value else self._misses + 1
        if self.state == RELEASE and self._misses >= p.release_lost_frames:
            self.go(SEARCH, t, "released molecule out of view")
            return self._v(p.search_V, p.search_V)
        if self._misses >= p.lost_frames:
            if self.state == RELEASE:
                self.go(SEARCH, t, "released molecule out of view")
            else:
                self._end_recording("lost", t)
                self.go(SEARCH, t, f"lost in {self.state} ({obs.status})")
            return self._v(p.search_V, p.search_V)
        m = self.molecule
        other = self._policy_other(frame, obs, dt_state)
        if other is not None:
            return other

        if self.state == SCREEN:
            if obs.status == TrackStatus.OK.value and np.isfinite(obs.intensity_adu):
                m.screen_intensity.append(obs.intensity_adu)
            if len(m.screen_intensity) >= p.screen_frames:
                level = float(np.mean(m.screen_intensity))
                accepted, why = self._screen(level)
                if accepted:
                    self.go(CAPTURE, t, f"intact: {why}")
                else:
                    self.screened_out += 1
                    self._start_release(obs, t, f"screened out: {why}")
                    return self._release_command()
            elif dt_state > p.capture_timeout_s:
                self._start_release(obs, t, "screen timeout")
                return self._release_command()
            return self._capture_fb(obs)

        if self.state == CAPTURE:
            if obs.found:
                self._pos_hist.append((obs.x_um, obs.y_um))
            if len(self._pos_hist) == self._pos_hist.maxlen:
                rx, ry = np.sqrt(np.mean(np.square(self._pos_hist), axis=0))
                if rx < p.trapped_rms_um and ry < p.trapped_rms_y_um:
                    self.go(EQUILIBRATE, t, f"trapped: running RMS x {rx:.2f}, y {ry:.2f} "
                            f"µm over {p.capture_history_s:g} s; field off")
                    return self._fb(0.0)
            if dt_state > p.capture_timeout_s:
                self._start_release(obs, t, "capture timeout")
                return self._release_command()
            return self._capture_fb(obs)

        if self.state == EQUILIBRATE:
            if dt_state >= p.equilibrate_s:
                self.go(STRETCH, t, f"equilibrated {p.equilibrate_s:g} s; recording, "
                        f"stretching at {p.stretch_V:g} V")
                m.t_stretch_s = t
                self._next_id += 1
                self.molecule_id = m.molecule_id
                self.recording = True
                self.emit(documents.make("molecule_start", t + self.t_offset_s,
                                         molecule_id=m.molecule_id))
                self._record(frame, obs)
                return self._fb(p.stretch_V)
            return self._fb(0.0)

        if self.state == STRETCH:
            self._record(frame, obs)
            cmd = self._fb(p.stretch_V)
            if obs.found and np.isfinite(obs.extension_um):
                self._ext_hist.append(obs.extension_um)
            if len(self._ext_hist) == self._ext_hist.maxlen:
                rng = max(self._ext_hist) - min(self._ext_hist)
                if rng < p.stretched_range_um and self._ext_hist[-1] > p.min_extension_um:
                    return self._on_stretched(
                        frame, obs, t, f"fully stretched: {self._ext_hist[-1]:.1f} µm "
                        f"(range {rng:.2f} µm over {p.history_s:g} s)", cmd)
            if dt_state > p.stretch_timeout_s:
                return self._on_stretch_timeout(frame, obs, t, cmd)
            return cmd

        # RELEASE
        if (obs.found and abs(obs.x_um) > p.release_um) or dt_state > p.release_timeout_s:
            self.go(SEARCH, t, "released" if dt_state <= p.release_timeout_s
                    else "release timeout")
            return self._v(p.search_V, p.search_V)
        return self._release_command()

    def _start_release(self, obs: Observation, t: float, reason: str) -> None:
        x = obs.x_um if np.isfinite(obs.x_um) else 1.0
        self._push_sign = 1.0 if x >= 0 else -1.0
        self.go(RELEASE, t, reason)

    def _capture_fb(self, obs: Observation | None = None) -> Command:
        g = self.capture_gain_V_per_um
        lim = self.params.capture_max_push_V
        if lim is not None and obs is not None and np.isfinite(obs.x_um) and obs.x_um != 0:
            g = min(g, lim / abs(obs.x_um))
        return self._fb(self.capture_V, gain_V_per_um=g)

    def release_voltages(self) -> tuple[float, float]:
        """(Vs, push) of the release, V: by default the highest safe push, one electrode at
        0 V and the other at v_max (Vs = v_max/2)."""
        p = self.params
        vs = 0.5 * self.v_max_V if p.release_V is None else p.release_V
        vs = min(max(vs, 0.0), self.v_max_V)
        room = min(vs, self.v_max_V - vs)
        push = room if p.release_push_V is None else min(abs(p.release_push_V), room)
        return vs, push

    def _release_command(self) -> Command:
        # drift along x is −c·(V1 − V2)/2: to push towards +x make V2 > V1
        vs, push = self.release_voltages()
        d = push * self._push_sign
        v1 = min(max(vs - d, 0.0), self.v_max_V)
        v2 = min(max(vs + d, 0.0), self.v_max_V)
        return self._v(v1, v2)

    def _record(self, frame: Frame, obs: Observation) -> None:
        m = self.molecule
        self._recorded_now = True
        m.t.append(frame.t_exposure_end_s)
        m.extension.append(obs.extension_um)
        m.intensity.append(obs.intensity_adu)
        if (self._frame_in_state % self.params.perturb_check_every == 0
                and obs.found and self._another_molecule_in_roi(frame, obs)):
            m.others_seen += 1
        if frame.truth is not None:
            self._truth(frame, obs, m)

    def _another_molecule_in_roi(self, frame: Frame, obs: Observation) -> bool:
        """Another bright region (≥ 15 % of the molecule's intensity) whose bounding box comes
        within ``perturb_distance_um`` of the tracked cluster's bounding box."""
        res = obs.measurement
        if res is None or not getattr(res, "measurement", None):
            return False
        x0, y0 = frame.roi[:2]
        sx, sy = self.follower.stagnation_index_px
        cands = find_candidates(frame.image, (sx - x0, sy - y0), self.pixel_um, self.threshold,
                                min_pixels=20)
        if len(cands) < 2:
            return False
        bx, by, bw, bh = res.measurement.bbox  # sensor px
        gap_px = self.params.perturb_distance_um / self.pixel_um
        for c in cands:
            cx0, cy0, cw, ch = c.bbox
            cx0 += x0
            cy0 += y0
            overlaps_cluster = (cx0 >= bx and cy0 >= by and cx0 + cw <= bx + bw
                                and cy0 + ch <= by + bh)
            if overlaps_cluster or c.intensity < 0.15 * max(obs.intensity_adu, 1.0):
                continue
            dx = max(bx - (cx0 + cw), cx0 - (bx + bw), 0)
            dy = max(by - (cy0 + ch), cy0 - (by + bh), 0)
            if dx < gap_px and dy < gap_px:
                return True
        return False

    def _truth(self, frame: Frame, obs: Observation, m: MoleculeState) -> None:
        tr = frame.truth
        if not len(tr.object_id) or not obs.found:
            return
        d2 = (tr.x_um - obs.x_um) ** 2 + (tr.y_um - obs.y_um) ** 2
        k = int(np.argmin(d2))
        m.true_ids.append(int(tr.object_id[k]))
        m.true_broken = bool(tr.broken[k])
        # another object whose centre comes within reach of the stretched molecule
        half = 0.5 * (tr.extension_um[k] + tr.extension_um)
        reach = self.params.perturb_distance_um + 2.0
        dx = np.abs(tr.x_um - tr.x_um[k]) - half
        dy = np.abs(tr.y_um - tr.y_um[k])
        near = (dx < reach) & (dy < reach)
        near[k] = False
        if np.any(near):
            m.true_perturbed = True


def molecule_flags(
    rows: list[dict[str, Any]], broken_fraction: float = 0.9, min_sightings: int = 2
) -> dict[int, str]:
    """Quality flags from the data alone: 'broken' (intensity below broken_fraction of the run's
    median), 'perturbed' (another molecule seen in the ROI while stretching), 'lost'."""
    levels = [r["intensity_adu"] for r in rows
              if r.get("outcome") == "stretched" and np.isfinite(r.get("intensity_adu", np.nan))]
    ref = float(np.median(levels)) if levels else math.nan
    out = {}
    for r in rows:
        f = []
        if np.isfinite(ref) and np.isfinite(r.get("intensity_adu", np.nan)) and \
                r["intensity_adu"] < broken_fraction * ref:
            f.append("broken")
        if r.get("others_seen", 0) >= min_sightings:
            f.append("perturbed")
        if r.get("outcome") == "lost":
            f.append("lost")
        if r.get("outcome") == "incomplete":
            f.append("incomplete")
        out[int(r["molecule_id"])] = ",".join(f)
    return out


def expected_intensity_adu(settings: Any) -> float:
    """Total background-subtracted intensity of an intact molecule in one exposure, ADU."""
    cam = settings.device.camera
    return (settings.object.brightness_photons_per_s * settings.timing.exposure_s * cam.qe
            / cam.gain_e_per_adu)


