"""High-throughput stretching: search → screen → capture → equilibrate → stretch → release.

The paper's automated protocol (section "High-throughput stretching", Supplementary Fig. S1)
as an explicit state machine driving the frame loop. Every transition is logged with its
reason, and every wait has a timeout that recovers to SEARCH::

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
                                           └── |x| > release_um or timeout ────┘
    lost (any tracking state) → SEARCH (a molecule being recorded ends as "lost")

Release pushes the molecule out along its side of x with a drift offset (feedback off), so it
leaves along the x axis — the band the search ignores.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ekstretch.control.controllers import Controller
from ekstretch.control.loop import Command, Observation
from ekstretch.hardware.base import Camera, Frame
from ekstretch.protocols.follow import Follower, control_input
from ekstretch.tracking.roi import TrackStatus
from ekstretch.tracking.search import find_candidates

SEARCH, SCREEN, CAPTURE, EQUILIBRATE, STRETCH, RELEASE = (
    "search", "screen", "capture", "equilibrate", "stretch", "release",
)
STATES = (SEARCH, SCREEN, CAPTURE, EQUILIBRATE, STRETCH, RELEASE)


@dataclass(frozen=True)
class StretchParams:
    """Protocol parameters (V, µm, s, ADU).

    Attributes:
        search_V: Vs while searching (molecules flow in) and capturing.
        stretch_V: Vs while stretching.
        gain_V_per_um: proportional gain in all tracking states.
        min_intensity: screen: mean total intensity of an intact molecule must reach this.
        screen_frames: frames averaged by the screen.
        trapped_rms_um, trapped_rms_y_um, history_s: trapped when the running RMS of x (y)
            over history_s is below these.
        equilibrate_s: field-off time before stretching.
        stretched_range_um, min_extension_um: fully stretched when the range of extension over
            the last history_s is below stretched_range_um and the extension exceeds
            min_extension_um.
        release_push_V: (V2−V1)/2 magnitude used to push the molecule out.
        release_um: release ends when |x| exceeds this.
        capture_timeout_s, stretch_timeout_s, release_timeout_s: timeouts.
        lost_frames: consecutive frames without the molecule that count as lost.
        exclude_band_um: the search ignores |y| below this.
        search_px, roi_px, max_jump_um: see Follower.
        perturb_check_every: frames between checks for another molecule in the ROI.
        perturb_distance_um, perturb_min_sightings: a molecule is 'perturbed' when another
            bright region comes within this distance of it in at least this many checks.
    """

    search_V: float = 20.0
    stretch_V: float = 50.0
    gain_V_per_um: float = 2.2
    min_intensity: float = 0.0
    screen_frames: int = 3
    trapped_rms_um: float = 1.5
    trapped_rms_y_um: float = 3.0
    history_s: float = 1.0
    equilibrate_s: float = 10.0
    stretched_range_um: float = 1.5
    min_extension_um: float = 20.0
    release_push_V: float = 10.0
    release_um: float = 30.0
    capture_timeout_s: float = 20.0
    stretch_timeout_s: float = 40.0
    release_timeout_s: float = 8.0
    lost_frames: int = 10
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


@dataclass
class StretchProtocol:
    """Tracker and policy for the frame loop; calls ``on_molecule`` hooks for the dataset.

    Hooks (all optional): ``on_event(t_s, state, reason)``, ``on_record_start(mol, frame)``,
    ``on_record_frame(mol, frame, obs, cmd)``, ``on_record_end(mol, outcome, t_s)``.
    """

    camera: Camera
    stagnation_px: tuple[float, float]
    pixel_um: float
    controller: Controller
    params: StretchParams
    frame_s: float
    threshold: float | None = None
    neighborhood: int = 5
    min_density: int = 6
    timing: str = "asap"
    processing_s: float = 0.0
    first_molecule_id: int = 1
    t_offset_s: float = 0.0
    on_event: Callable[[float, str, str], None] | None = None
    on_record_start: Callable[[MoleculeState, Frame], None] | None = None
    on_record_frame: Callable[[MoleculeState, Frame, Observation, Command], None] | None = None
    on_record_end: Callable[[MoleculeState, str, float], None] | None = None
    state: str = SEARCH
    molecule: MoleculeState | None = None
    screened_out: int = 0
    _t_state: float = math.nan
    _misses: int = 0
    _frame_in_state: int = 0
    _push_sign: float = 1.0

    def __post_init__(self) -> None:
        p = self.params
        self.follower = Follower(
            self.camera, self.stagnation_px, self.pixel_um, p.search_px, p.roi_px,
            self.threshold, self.neighborhood, self.min_density, p.max_jump_um,
            p.exclude_band_um, 0.0,
        )
        n = max(2, round(p.history_s / self.frame_s))
        self._pos_hist: deque[tuple[float, float]] = deque(maxlen=n)
        self._ext_hist: deque[float] = deque(maxlen=n)
        self._next_id = self.first_molecule_id
        self.follower.to_search()

    # ------------------------------------------------------------------ transitions
    def _enter(self, state: str, t_s: float, reason: str) -> None:
        self.state = state
        self._t_state = t_s
        self._misses = 0
        self._frame_in_state = 0
        self._pos_hist.clear()
        self._ext_hist.clear()
        if state == SEARCH:
            self.follower.to_search()
            self.controller.reset()
            self.molecule = None
        if self.on_event is not None:
            self.on_event(t_s + self.t_offset_s, state, reason)

    def shift_timers(self, dt_s: float) -> None:
        """Leave ``dt_s`` out of the state timers (timeouts, equilibration), e.g. after a pause
        (live control)."""
        self._t_state += dt_s

    def _end_recording(self, outcome: str, t_s: float) -> None:
        m = self.molecule
        if m is not None and not math.isnan(m.t_stretch_s) and self.on_record_end is not None:
            self.on_record_end(m, outcome, t_s + self.t_offset_s)

    # ------------------------------------------------------------------ extension points
    # (the defaults are the stretch protocol; the sort protocol overrides them)
    def _screen(self, level: float) -> tuple[bool, str]:
        """Whether a molecule of mean screen intensity ``level`` (ADU) is accepted, and why."""
        p = self.params
        if level >= p.min_intensity:
            return True, f"intensity {level:.0f} ≥ {p.min_intensity:.0f}"
        return False, f"intensity {level:.0f} < {p.min_intensity:.0f}"

    def _on_stretched(self, frame: Frame, obs: Observation, t: float, reason: str) -> Command:
        """Fully stretched: end the recording and release."""
        self._end_recording("stretched", t)
        self._start_release(obs, t, reason)
        return self._release_command(self.params)

    def _on_stretch_timeout(self, frame: Frame, obs: Observation, t: float) -> Command:
        """Stretch timeout: end the recording and release."""
        self._end_recording("timeout", t)
        self._start_release(obs, t, "stretch timeout")
        return self._release_command(self.params)

    def _policy_other(self, frame: Frame, obs: Observation, dt_state: float) -> Command | None:
        """Command for states a subclass adds (after loss handling); None: not one of them."""
        return None

    def extra_row(self, m: MoleculeState) -> dict[str, Any]:
        """Extra molecules.parquet columns for a finished molecule (none here)."""
        return {}

    # ------------------------------------------------------------------ tracker
    def track(self, frame: Frame) -> Observation:
        """Search in SEARCH, follow the molecule otherwise."""
        if math.isnan(self._t_state):
            self._enter(SEARCH, frame.t_exposure_end_s, "start")
        return self.follower.observe(frame, self.state == SEARCH)

    # ------------------------------------------------------------------ policy
    def _control(self, frame: Frame, obs: Observation, vs: float) -> tuple[float, float]:
        self.controller.vs_V = vs
        return self.controller.update(
            control_input(frame, obs, self.frame_s, self.timing, self.processing_s))

    def policy(self, frame: Frame, obs: Observation) -> Command:
        """Voltages and transitions for this frame."""
        t = frame.t_exposure_end_s
        p = self.params
        self._frame_in_state += 1
        dt_state = t - self._t_state
        if self.state == SEARCH:
            if obs.status == "found":
                self.molecule = MoleculeState(self._next_id, t)
                self._enter(SCREEN, t, f"candidate at x={obs.x_um:.1f}, y={obs.y_um:.1f} µm")
                return Command(*self._control(frame, obs, p.search_V), SCREEN)
            return Command(p.search_V, p.search_V, SEARCH)

        # tracking states: count losses
        self._misses = 0 if obs.status == TrackStatus.OK.value else self._misses + 1
        if self._misses >= p.lost_frames:
            if self.state == RELEASE:
                self._enter(SEARCH, t, "released molecule out of view")
            else:
                self._end_recording("lost", t)
                self._enter(SEARCH, t, f"lost in {self.state} ({obs.status})")
            return Command(p.search_V, p.search_V, SEARCH)
        m = self.molecule
        other = self._policy_other(frame, obs, dt_state)
        if other is not None:
            return other

        if self.state == SCREEN:
            if obs.status == TrackStatus.OK.value and np.isfinite(obs.intensity):
                m.screen_intensity.append(obs.intensity)
            if len(m.screen_intensity) >= p.screen_frames:
                level = float(np.mean(m.screen_intensity))
                accepted, why = self._screen(level)
                if accepted:
                    self._enter(CAPTURE, t, f"intact: {why}")
                else:
                    self.screened_out += 1
                    self._start_release(obs, t, f"screened out: {why}")
                    return self._release_command(p)
            elif dt_state > p.capture_timeout_s:
                self._start_release(obs, t, "screen timeout")
                return self._release_command(p)
            return Command(*self._control(frame, obs, p.search_V), self.state)

        if self.state == CAPTURE:
            if obs.found:
                self._pos_hist.append((obs.x_um, obs.y_um))
            if len(self._pos_hist) == self._pos_hist.maxlen:
                rx, ry = np.sqrt(np.mean(np.square(self._pos_hist), axis=0))
                if rx < p.trapped_rms_um and ry < p.trapped_rms_y_um:
                    self._enter(EQUILIBRATE, t, f"trapped: running RMS x {rx:.2f}, y {ry:.2f} "
                                "µm; field off")
                    return Command(*self._control(frame, obs, 0.0), EQUILIBRATE)
            if dt_state > p.capture_timeout_s:
                self._start_release(obs, t, "capture timeout")
                return self._release_command(p)
            return Command(*self._control(frame, obs, p.search_V), CAPTURE)

        if self.state == EQUILIBRATE:
            if dt_state >= p.equilibrate_s:
                self._enter(STRETCH, t, f"equilibrated {p.equilibrate_s:g} s; recording, "
                            f"stretching at {p.stretch_V:g} V")
                m.t_stretch_s = t
                self._next_id += 1
                if self.on_record_start is not None:
                    self.on_record_start(m, frame)
                cmd = Command(*self._control(frame, obs, p.stretch_V), STRETCH)
                self._record(frame, obs, cmd)
                return cmd
            return Command(*self._control(frame, obs, 0.0), EQUILIBRATE)

        if self.state == STRETCH:
            cmd = Command(*self._control(frame, obs, p.stretch_V), STRETCH)
            self._record(frame, obs, cmd)
            if obs.found and np.isfinite(obs.extension_um):
                self._ext_hist.append(obs.extension_um)
            if len(self._ext_hist) == self._ext_hist.maxlen:
                rng = max(self._ext_hist) - min(self._ext_hist)
                if rng < p.stretched_range_um and self._ext_hist[-1] > p.min_extension_um:
                    return self._on_stretched(
                        frame, obs, t, f"fully stretched: {self._ext_hist[-1]:.1f} µm "
                        f"(range {rng:.2f} µm over {p.history_s:g} s)")
            if dt_state > p.stretch_timeout_s:
                return self._on_stretch_timeout(frame, obs, t)
            return cmd

        # RELEASE
        if (obs.found and abs(obs.x_um) > p.release_um) or dt_state > p.release_timeout_s:
            self._enter(SEARCH, t, "released" if dt_state <= p.release_timeout_s
                        else "release timeout")
            return Command(p.search_V, p.search_V, SEARCH)
        return self._release_command(p)

    def _start_release(self, obs: Observation, t: float, reason: str) -> None:
        x = obs.x_um if np.isfinite(obs.x_um) else 1.0
        self._push_sign = 1.0 if x >= 0 else -1.0
        self._enter(RELEASE, t, reason)

    def _release_command(self, p: StretchParams) -> Command:
        # drift along x is −c·(V1 − V2)/2: to push towards +x make V2 > V1
        d = p.release_push_V * self._push_sign
        v1 = min(max(p.search_V - d, 0.0), self.controller.v_max_V)  # type: ignore[attr-defined]
        v2 = min(max(p.search_V + d, 0.0), self.controller.v_max_V)  # type: ignore[attr-defined]
        return Command(v1, v2, RELEASE)

    def _record(self, frame: Frame, obs: Observation, cmd: Command) -> None:
        m = self.molecule
        m.t.append(frame.t_exposure_end_s)
        m.extension.append(obs.extension_um)
        m.intensity.append(obs.intensity)
        if (self._frame_in_state % self.params.perturb_check_every == 0
                and obs.found and self._another_molecule_in_roi(frame, obs)):
            m.others_seen += 1
        if frame.truth is not None:
            self._truth(frame, obs, m)
        if self.on_record_frame is not None:
            self.on_record_frame(m, frame, obs, cmd)

    def _another_molecule_in_roi(self, frame: Frame, obs: Observation) -> bool:
        """Another bright region (≥ 15 % of the molecule's intensity) whose bounding box comes
        within ``perturb_distance_um`` of the tracked cluster's bounding box."""
        res = obs.extra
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
            if overlaps_cluster or c.intensity < 0.15 * max(obs.intensity, 1.0):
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
    levels = [r["intensity"] for r in rows
              if r.get("outcome") == "stretched" and np.isfinite(r.get("intensity", np.nan))]
    ref = float(np.median(levels)) if levels else math.nan
    out = {}
    for r in rows:
        f = []
        if np.isfinite(ref) and np.isfinite(r.get("intensity", np.nan)) and \
                r["intensity"] < broken_fraction * ref:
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


@dataclass
class StretchRun:
    """What a stretch session leaves (the dataset holds the rest)."""

    summary: dict[str, Any]
    rows: list[dict[str, Any]]
    error: str | None


def run_stretch(
    instrument: Any,
    settings: Any,
    calibration: Any,
    params: StretchParams,
    controller: Controller,
    dataset: Any,
    duration_s: float,
    timing: str = "asap",
    t_offset_s: float = 0.0,
    progress: Callable[[str, float, int], None] | None = None,
    observer: Any = None,
    protocol_cls: type[StretchProtocol] | None = None,
    protocol_kwargs: dict[str, Any] | None = None,
    flags: Callable[[list[dict[str, Any]]], dict[int, str]] | None = None,
) -> StretchRun:
    """Run the protocol for ``duration_s`` of experiment time, writing into ``dataset``
    (a :class:`~ekstretch.data.dataset.RunDataset`); outputs at 0 V on every exit.

    ``observer`` (optional, a dashboard's :class:`ekstretch.dashboard.LiveHub`):
    ``observer.attach(loop, protocol, controller)`` is called once before the run and returns
    the policy to run (it may wrap ``loop.tracker`` and ``loop.on_frame``);
    ``observer.on_event(t_s, state, reason)`` and ``observer.on_molecule(row)`` follow the
    state transitions and finished molecules.

    ``protocol_cls`` (default :class:`StretchProtocol`) and ``protocol_kwargs`` let a protocol
    built on this one (the sort protocol) run through the same dataset plumbing; its
    :meth:`StretchProtocol.extra_row` columns join each molecule's row. ``flags(rows)`` replaces
    the quality flags of :func:`molecule_flags` (same return)."""
    from ekstretch.analysis.stretching import extension_time_s
    from ekstretch.control.loop import FrameLoop, LoopSettings

    ts = settings.timing
    rows: list[dict[str, Any]] = []
    current: dict[str, Any] = {}

    def on_event(t_s: float, state: str, reason: str) -> None:
        dataset.log("state", t_s=t_s, state=state, reason=reason,
                    molecule_id=proto.molecule.molecule_id if proto.molecule else None)
        if observer is not None:
            observer.on_event(t_s, state, reason)

    def on_record_start(m: MoleculeState, frame: Frame) -> None:
        shape = (frame.roi[3], frame.roi[2])
        current["rec"] = dataset.start_molecule(m.molecule_id, shape, instrument.camera.pixel_um,
                                                ts.frame_s)
        dataset.log("record_start", t_s=frame.t_exposure_end_s + t_offset_s,
                    molecule_id=m.molecule_id)

    def on_record_frame(m: MoleculeState, frame: Frame, obs: Observation, cmd: Command) -> None:
        current["rec"].add(frame.image, {
            "t_s": frame.t_exposure_end_s + t_offset_s, "frame": frame.frame_number,
            "x_um": obs.x_um, "y_um": obs.y_um, "extension_um": obs.extension_um,
            "intensity": obs.intensity, "V1": cmd.v1, "V2": cmd.v2, "phase": cmd.phase,
            "roi_x0": frame.roi[0], "roi_y0": frame.roi[1],
        })

    def on_record_end(m: MoleculeState, outcome: str, t_end_s: float) -> None:
        t = np.asarray(m.t) - m.t_stretch_s
        ext = np.asarray(m.extension, dtype=float)
        ok = np.isfinite(ext)
        row = {
            "molecule_id": m.molecule_id,
            "t_start_s": m.t_stretch_s + t_offset_s,
            "t_end_s": t_end_s,
            "max_extension_um": float(np.max(ext[ok])) if ok.any() else math.nan,
            "extension_time_s": (extension_time_s(t[ok], ext[ok]) if ok.sum() > 3
                                 else math.nan),
            "intensity": float(np.mean(m.screen_intensity)) if m.screen_intensity else math.nan,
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
        row.update(proto.extra_row(m))
        row["flags"] = flag_rows(rows + [row])[m.molecule_id]
        rows.append(row)
        dataset.finish_molecule(current.pop("rec"), row)
        dataset.log("molecule", t_s=t_end_s, **{k: v for k, v in row.items()})
        if observer is not None:
            observer.on_molecule(row)

    def flag_rows(rs: list[dict[str, Any]]) -> dict[int, str]:
        if flags is not None:
            return flags(rs)
        return molecule_flags(rs, min_sightings=params.perturb_min_sightings)

    proto = (protocol_cls or StretchProtocol)(
        instrument.camera, tuple(calibration.stagnation_px), instrument.camera.pixel_um,
        controller, params, ts.frame_s, settings.tracking.threshold_adu,
        settings.tracking.neighborhood, settings.tracking.min_density, timing,
        settings.control.processing_s, dataset.next_molecule_id, t_offset_s,
        on_event, on_record_start, on_record_frame, on_record_end, **(protocol_kwargs or {}),
    )
    loop = FrameLoop(
        instrument.camera, instrument.output, instrument.clock,
        LoopSettings(frame_s=ts.frame_s, timing=timing, processing_s=settings.control.processing_s,
                     watchdog_frames=settings.control.watchdog_frames),
        proto.track,
        (lambda f, o, c: progress(proto.state, f.t_exposure_end_s + t_offset_s, len(rows)))
        if progress else None,
    )
    instrument.camera.set_exposure(ts.exposure_s, ts.frame_s)
    t0 = instrument.clock.now()
    policy = proto.policy if observer is None else observer.attach(loop, proto, controller)
    res = loop.run(policy, until_s=t0 + duration_s, recorder=_NullRecorder())
    if "rec" in current:  # stopped mid-recording: keep what is there, mark it incomplete
        current["rec"].abandon()
        dataset.log("record_abandoned", t_s=instrument.clock.now() + t_offset_s,
                    molecule_id=proto.molecule.molecule_id if proto.molecule else None)
    # flags depend on the run-wide median intensity: re-evaluate them over the whole run
    all_rows = dataset.molecules.to_dict("records")
    if all_rows:
        dataset.update_flags(flag_rows(all_rows))
    dataset.log("session_end", t_s=t0 + duration_s + t_offset_s
                if res.stop_reason == "duration" else instrument.clock.now() + t_offset_s,
                stop_reason=res.stop_reason, error=res.error)
    return StretchRun({"stop_reason": res.stop_reason, "error": res.error,
                       "screened_out": proto.screened_out, "frames": res.frames,
                       "dropped_frames": res.dropped_frames}, rows, res.error)


class _NullRecorder:
    """The stretch loop keeps its records per molecule; nothing run-wide in memory."""

    def __len__(self) -> int:
        return 0

    def append(self, **row: Any) -> None:
        """Discard."""

    def columns(self) -> dict[str, np.ndarray]:
        """No columns."""
        return {}


def summarize_stretch(molecules: Any, elapsed_s: float) -> dict[str, Any]:
    """Run-level numbers from molecules.parquet (a DataFrame), s and µm."""
    import pandas as pd

    df = molecules if isinstance(molecules, pd.DataFrame) else pd.DataFrame(molecules)
    done = df[df["outcome"] == "stretched"] if len(df) else df
    n = int(len(done))
    clean = done[done["flags"].fillna("") == ""] if n else done
    t_end = np.sort(done["t_end_s"].to_numpy(float)) if n else np.array([])
    out: dict[str, Any] = {
        "molecules": n,
        "molecules_recorded": int(len(df)),
        "molecules_per_hour": n / (elapsed_s / 3600.0) if elapsed_s > 0 else math.nan,
        "intact_unperturbed_fraction": len(clean) / n if n else math.nan,
        "median_extension_time_s": float(np.nanmedian(done["extension_time_s"]))
        if n and done["extension_time_s"].notna().any() else math.nan,
        "median_max_extension_um": float(np.nanmedian(done["max_extension_um"])) if n
        else math.nan,
        "time_to_10_molecules_s": float(t_end[9]) if n >= 10 else math.nan,
        "elapsed_s": elapsed_s,
        "outcomes": {str(k): int(v) for k, v in df["outcome"].value_counts().items()}
        if len(df) else {},
    }
    if "true_broken" in df.columns and n:
        out.update(_flag_scores(done))
    return out


def _flag_scores(done: Any) -> dict[str, Any]:
    """Precision and recall of the data-derived flags against the twin's ground truth."""
    out = {}
    flags = done["flags"].fillna("")
    for name, truth_col in (("broken", "true_broken"), ("perturbed", "true_perturbed")):
        pred = flags.str.contains(name).to_numpy()
        true = done[truth_col].fillna(False).astype(bool).to_numpy()
        tp = int(np.sum(pred & true))
        out[f"{name}_flag_precision"] = tp / pred.sum() if pred.sum() else math.nan
        out[f"{name}_flag_recall"] = tp / true.sum() if true.sum() else math.nan
        out[f"{name}_true_count"] = int(true.sum())
    return out
