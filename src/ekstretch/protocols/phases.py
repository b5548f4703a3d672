"""The phases of a molecule protocol, composed by :mod:`.stretch` and :mod:`.sort`.

A molecule protocol (stretch, sort) is a :class:`PhaseMachine`: one :class:`Phase` object per
state, each with its own ``decide`` for that state, over one shared
:class:`MoleculeContext` (the follower, the parameters, the molecule in progress and its
recording, the molecules-table rows). A protocol *composes* phases: it builds the ones it
needs, names the state each one goes to (constructor arguments with the usual chain as
default) and, where a phase ends in a decision that belongs to the protocol (what to do with a
fully stretched molecule, where to go after the relaxation), passes that decision in as a
function. Its own ``TRANSITIONS`` table declares every move; :meth:`Machine.go` refuses any
other.

The phases::

    Search       field on (search V), full search frame; a candidate → screen
    Screen       mean intensity over screen_frames against the protocol's test → capture,
                 or release (screened out / timeout)
    Capture      feedback at capture V and gain until the running RMS is small → equilibrate,
                 or release (timeout)
    Equilibrate  field off (Vs = 0), feedback at x = 0, equilibrate_s (auto: until relaxed)
                 → stretch
    Stretch      recording, stretch V, feedback at x = 0; fully stretched or timeout → the
                 protocol's decision
    Relax        field off (Vs = 0), feedback holding x at 0, recording, relax_s → the
                 protocol's decision
    Release      feedback off, pushed out along its side of x → search

Losses: in every tracking phase, ``lost_frames`` consecutive frames without the molecule end
its recording as ``lost`` and go to search (release: ``release_lost_frames`` means it left).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np

from ekstretch.analysis.relaxation import CoilReference, RelaxedCriterion, is_relaxed
from ekstretch.analysis.stretching import extension_time_s
from ekstretch.engine import documents
from ekstretch.engine.commands import Command, Feedback, Observation
from ekstretch.engine.machine import ControlError
from ekstretch.hardware.base import Frame
from ekstretch.protocols.follow import Follower, FollowingMachine, TrappedTest
from ekstretch.tracking.roi import TrackStatus
from ekstretch.tracking.search import Candidate, find_candidates

_pool_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None


def _search_pool() -> ThreadPoolExecutor:
    """The one worker thread (per process) on which the look-ahead's search of a frame runs
    beside that frame's tracking (:meth:`MoleculeContext.speculate`)."""
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lookahead")
        return _pool

SEARCH, SCREEN, CAPTURE, EQUILIBRATE = "search", "screen", "capture", "equilibrate"
STRETCH, RELAX, RELEASE = "stretch", "relax", "release"


@dataclass(frozen=True)
class StretchParams:
    """Parameters of the molecule phases (V, µm, s, ADU).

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
        equilibrate_s: field-off time before stretching (with the relaxed criterion: the
            longest).
        relaxed_extension_um, relaxed_sigma_um: ``--equilibrate auto`` (both set): the
            equilibration ends as soon as the molecule has relaxed — the means over a sliding
            relaxed_window_s of its measured extension and profile size at or below these (the
            coil's equilibrium quantiles, :mod:`ekstretch.analysis.relaxation`) at every frame
            of the last relaxed_hold_s, never before equilibrate_floor_s — and at the latest
            after equilibrate_s.
        relaxed_window_s, relaxed_hold_s, equilibrate_floor_s: the criterion's window, hold
            and floor, s.
        stretched_range_um, min_extension_um: fully stretched when the range of extension over
            the last history_s is below stretched_range_um and the extension exceeds
            min_extension_um.
        relax_s: after the stretch, field off (Vs = 0, feedback holding x at 0) and keep
            recording the relaxation this long before the molecule is released, s (0: off).
            Each second costs ≈ 5 % of the throughput at the default settings (docs/stretch.md).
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
    relaxed_extension_um: float | None = None
    relaxed_sigma_um: float | None = None
    relaxed_window_s: float = 1.0
    relaxed_hold_s: float = 2.0
    equilibrate_floor_s: float = 2.0
    stretched_range_um: float = 1.5
    min_extension_um: float = 20.0
    relax_s: float = 0.0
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

    def __post_init__(self) -> None:
        if not (math.isfinite(self.relax_s) and self.relax_s >= 0):
            raise ValueError(f"relax_s={self.relax_s!r} must be a finite time ≥ 0")


@dataclass
class MoleculeState:
    """Book-keeping of the molecule in progress (s, µm, ADU).

    ``t``, ``extension``, ``intensity``: every recorded frame (stretch, then relax and move
    where the protocol has them); the first ``n_stretch`` of them are the stretch.
    ``ext_y``, ``aspect``: the stretch frames' cluster shape (extension along y, major/minor
    axis ratio). ``t_relax_s``, ``t_relaxed_s``: when the field went off after the stretch and
    when the relaxation ended (NaN: no relaxation, or not ended).
    ``true_*``: the twin's ground truth of the recorded frames.
    """

    molecule_id: int
    t_screen_s: float
    screen_intensity: list[float] = field(default_factory=list)
    t_stretch_s: float = math.nan
    t_relax_s: float = math.nan
    t_relaxed_s: float = math.nan
    extension: list[float] = field(default_factory=list)
    t: list[float] = field(default_factory=list)
    intensity: list[float] = field(default_factory=list)
    n_stretch: int = 0
    ext_y: list[float] = field(default_factory=list)
    aspect: list[float] = field(default_factory=list)
    others_seen: int = 0
    true_ids: list[int] = field(default_factory=list)
    true_broken: bool | None = None
    true_perturbed: bool = False
    true_presets: dict[int, str] = field(default_factory=dict)


RowFunction = Callable[[MoleculeState, str, float], dict[str, Any]]
"""``row(molecule, outcome, t_end_s)`` → the molecules-table row of a finished molecule."""


class MoleculeContext:
    """What the phases of one molecule protocol share: the follower, the parameters, the
    molecule in progress and its recording, the finished rows, and the command builders.

    Args:
        machine: the protocol (transitions and documents go through it).
        follower: finds and follows the molecule.
        params: the phases' parameters (replaced by a live control).
        frame_s: frame period, s.
        v_max_V: amplifier limit, V.
        threshold: tracking threshold (ADU, None: automatic).
        first_molecule_id: id of the first molecule (ids continue across sessions).
        t_offset_s: experiment time of earlier sessions, s (added to molecule times).
        row: builds a finished molecule's row (the protocol's columns).
    """

    def __init__(self, machine: PhaseMachine, follower: Follower, params: StretchParams,
                 frame_s: float, v_max_V: float, threshold: float | None,
                 first_molecule_id: int, t_offset_s: float, row: RowFunction) -> None:
        self.machine = machine
        self.follower = follower
        self.params = p = params
        self.pixel_um = follower.pixel_um
        self.frame_s, self.v_max_V = frame_s, v_max_V
        self.threshold = threshold
        self.t_offset_s = t_offset_s
        self.row = row
        # the full-extension window spans history_s: n samples cover (n − 1) frame periods
        n = max(2, round(p.history_s / frame_s) + 1)
        nc = max(2, round(p.capture_history_s / frame_s) + 1)
        self.capture_test = TrappedTest(nc, p.trapped_rms_um, p.trapped_rms_y_um)
        self.ext_hist: deque[float] = deque(maxlen=n)
        self.next_id = first_molecule_id
        self.molecule: MoleculeState | None = None
        self.screened_out = 0
        self.rows: list[dict[str, Any]] = []
        self.recording = False
        self.recorded_now = False
        self.pending_check: tuple[Frame, Observation, MoleculeState] | None = None
        self.pending_truth: tuple[Frame, Observation, MoleculeState] | None = None
        self.pending_end: tuple[MoleculeState, str, float, int] | None = None
        #: the look-ahead's search of a frame, started on the worker thread (frame number)
        self._search: tuple[int, Future[list[Candidate]]] | None = None
        self.misses = 0
        self.frame_in_state = 0
        self.push_sign = 1.0
        self.forget_id = False

    # ------------------------------------------------------------------ transitions
    def begin(self, state: str, frame: Frame, obs: Observation, t_s: float,
              reason: str) -> Command:
        """Go to ``state`` (a declared transition) and return its phase's first command."""
        return self.machine.phases[state].begin(frame, obs, t_s, reason)

    def reset(self, state: str) -> None:
        """On entering any state: counters and histories reset; search forgets the molecule."""
        self.misses = 0
        self.frame_in_state = 0
        self.capture_test.clear()
        self.ext_hist.clear()
        if state == SEARCH:
            self.follower.to_search()
            self.molecule = None
            self.machine.molecule_id = -1

    def current(self) -> MoleculeState:
        """The molecule in progress (a phase that tracks one always has it)."""
        m = self.molecule
        if m is None:
            raise RuntimeError(f"{self.machine.state}: no molecule in progress")
        return m

    # ------------------------------------------------------------------ voltages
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

    def fb(self, vs: float, setpoint_um: float = 0.0, velocity_um_per_s: float = 0.0,
           feedforward: tuple[float, float] | None = None,
           gain_V_per_um: float | None = None) -> Command:
        """Feedback about ``setpoint_um`` at Vs = ``vs`` (the pending ROI move, the recording
        column)."""
        g = self.params.gain_V_per_um if gain_V_per_um is None else gain_V_per_um
        f = Feedback(vs, setpoint_um, g, velocity_um_per_s, feedforward)
        return Command(feedback=f, roi=self.follower.take_roi(), record=self.rec_cols())

    def v(self, v1: float, v2: float) -> Command:
        """Open-loop voltages."""
        return Command(voltages=(v1, v2), roi=self.follower.take_roi(),
                       record=self.rec_cols())

    def search_voltages(self) -> Command:
        """V1 = V2 = search V."""
        return self.v(self.params.search_V, self.params.search_V)

    def rec_cols(self) -> dict[str, Any]:
        """This frame's protocol columns."""
        return {"recording": True} if self.recorded_now else {}

    def capture_fb(self, obs: Observation | None = None) -> Command:
        """Feedback at the capture voltage and gain, the gain lowered for a far candidate."""
        g = self.capture_gain_V_per_um
        lim = self.params.capture_max_push_V
        if lim is not None and obs is not None and np.isfinite(obs.x_um) and obs.x_um != 0:
            g = min(g, lim / abs(obs.x_um))
        return self.fb(self.capture_V, gain_V_per_um=g)

    def release_voltages(self) -> tuple[float, float]:
        """(Vs, push) of the release, V: by default the highest safe push, one electrode at
        0 V and the other at v_max (Vs = v_max/2)."""
        p = self.params
        vs = 0.5 * self.v_max_V if p.release_V is None else p.release_V
        vs = min(max(vs, 0.0), self.v_max_V)
        room = min(vs, self.v_max_V - vs)
        push = room if p.release_push_V is None else min(abs(p.release_push_V), room)
        return vs, push

    def release_command(self) -> Command:
        """The release's open-loop push along ``push_sign``."""
        # drift along x is −c·(V1 − V2)/2: to push towards +x make V2 > V1
        vs, push = self.release_voltages()
        d = push * self.push_sign
        v1 = min(max(vs - d, 0.0), self.v_max_V)
        v2 = min(max(vs + d, 0.0), self.v_max_V)
        return self.v(v1, v2)

    # ------------------------------------------------------------------ recording
    def start_recording(self, t_s: float) -> None:
        """The molecule's recording starts: its id on the frames, a ``molecule_start``."""
        m = self.current()
        m.t_stretch_s = t_s
        self.next_id += 1
        self.machine.molecule_id = m.molecule_id
        self.recording = True
        self.machine.emit(documents.make("molecule_start", t_s + self.t_offset_s,
                                         molecule_id=m.molecule_id))

    def record(self, frame: Frame, obs: Observation) -> None:
        """Add this frame to the molecule's recording (trajectory, perturbation check, truth)."""
        m = self.current()
        self.recorded_now = True
        m.t.append(frame.t_exposure_end_s)
        m.extension.append(obs.extension_um)
        m.intensity.append(obs.intensity_adu)
        if self.frame_in_state % self.params.perturb_check_every == 0 and obs.found:
            # a full search of the ROI (≈ 1 ms on the DNA ROI) that doesn't change this
            # frame's command: run after the voltage write (:meth:`run_deferred`)
            self.pending_check = (frame, obs, m)
        if frame.truth is not None:  # the twin's ground truth, for the row only: after the write
            self.pending_truth = (frame, obs, m)

    def run_deferred(self) -> None:
        """The work of the frame that waits until its voltages are written (it never changes
        the frame's command): on the twin, the true chain's bookkeeping (from :meth:`record`),
        the check for another molecule near the recorded one (from :meth:`record`), then the
        finished molecule's row and ``molecule_end`` (from :meth:`end_recording`; the truth
        and the check count in the row)."""
        self.end_speculation()
        if self.pending_truth is not None:
            frame, obs, m = self.pending_truth
            self.pending_truth = None
            self._truth(frame, obs, m)
        if self.pending_check is not None:
            frame, obs, m = self.pending_check
            self.pending_check = None
            if self._another_molecule_in_roi(frame, obs):
                m.others_seen += 1
        if self.pending_end is not None:
            m, outcome, t_s, slot = self.pending_end
            self.pending_end = None
            row = self.row(m, outcome, t_s + self.t_offset_s)
            self.rows.append(row)
            # in the frame's document order, where end_recording was called
            self.machine.insert_document(slot, documents.make(
                "molecule_end", t_s + self.t_offset_s, molecule_id=m.molecule_id, row=row))

    def end_recording(self, outcome: str, t_s: float) -> None:
        """The recording ends with ``outcome``: its row (the extension-time fit, the flags)
        and its ``molecule_end`` follow after this frame's voltage write
        (:meth:`run_deferred`)."""
        m = self.molecule
        if m is None or math.isnan(m.t_stretch_s) or not self.recording:
            return
        self.recording = False
        self.pending_end = (m, outcome, t_s, self.machine.document_slot())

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
        if tr is None or not len(tr.object_id) or not obs.found:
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
        preset = getattr(tr, "preset", None)
        if preset is not None:
            m.true_presets[int(tr.object_id[k])] = str(preset[k])

    # ------------------------------------------------------------------ look-ahead
    def _lookahead_search(self, frame: Frame) -> list[Candidate]:
        x0, y0 = frame.roi[:2]
        f = self.follower
        sx, sy = f.stagnation_index_px
        return find_candidates(frame.image, (sx - x0, sy - y0), self.pixel_um, self.threshold,
                               min_intensity=f.min_intensity,
                               exclude_band_um=self.params.exclude_band_um)

    def speculate(self, frame: Frame) -> None:
        """This frame may end the molecule: start the look-ahead's search of it now, on the
        worker thread, while the loop tracks it (both kernels run without the GIL, on the two
        cores: the sinks wait at the control-path gate). :meth:`lookahead` takes the result
        if the frame does end the molecule; otherwise it is dropped after the write. The
        search is the same call, so the candidates are the same."""
        if not self.params.lookahead:
            return
        self._search = (frame.frame_number, _search_pool().submit(self._lookahead_search, frame))

    def end_speculation(self) -> None:
        """After the write: wait for an unused look-ahead search (off the control path)."""
        search, self._search = self._search, None
        if search is not None:
            search[1].result()

    def warm_speculation(self) -> None:
        """Load the worker's kernels and work arrays (before the loop)."""
        w, h = self.follower.roi_policy.size_px
        blank = np.zeros((h, w), np.uint16)
        blank[h // 2, 10:30] = 1000
        img = Frame(blank, 0, 0.0, 0.0, (0, 0, w, h), 0.0)
        _search_pool().submit(self._lookahead_search, img).result()

    def lookahead(self, frame: Frame, obs: Observation, t_s: float, why: str
                  ) -> Command | None:
        """The next candidate in this (tracking-ROI) frame, screened at once: SCREEN on it with
        the capture feedback, or None (look-ahead off or no usable candidate)."""
        p = self.params
        if not p.lookahead:
            return None
        x0, y0 = frame.roi[:2]
        f = self.follower
        search, self._search = self._search, None
        if search is not None and search[0] == frame.frame_number:
            cands = search[1].result()  # started beside this frame's tracking
        else:
            if search is not None:
                search[1].result()
            cands = self._lookahead_search(frame)
        x_old = obs.x_um if np.isfinite(obs.x_um) else 0.0
        ok = [c for c in cands if c.passed_intensity
              and abs(c.x_um - x_old) >= p.lookahead_min_dx_um]
        if not ok:
            return None
        c = ok[0]  # nearest the stagnation point
        f.tracker.reset((c.x_um, c.y_um))
        f.roi_request = f.roi_policy.centred_on(c.x_px + x0, c.y_px + y0).as_tuple()
        self.molecule = MoleculeState(self.next_id, t_s)
        self.forget_id = True  # this frame still belongs to the finished molecule
        return self.begin(SCREEN, frame, Observation(True, c.x_um, c.y_um), t_s,
                          f"{why}; look-ahead candidate at x={c.x_um:.1f}, y={c.y_um:.1f} µm")


def stretch_row(c: MoleculeContext, m: MoleculeState, outcome: str,
                t_end_s: float) -> dict[str, Any]:
    """The columns every molecule protocol writes for a finished molecule (the stretch
    numbers from its first ``n_stretch`` frames; ``relax_s``: the field-off relaxation
    recorded after the stretch, 0 without one; ``flags`` empty, the protocol fills them)."""
    n = m.n_stretch
    t = np.asarray(m.t[:n]) - m.t_stretch_s
    ext = np.asarray(m.extension[:n], dtype=float)
    ok = np.isfinite(ext)
    relax_s = 0.0
    if math.isfinite(m.t_relax_s):  # ended, or cut short by the end of the recording
        end = m.t_relaxed_s if math.isfinite(m.t_relaxed_s) else t_end_s - c.t_offset_s
        relax_s = end - m.t_relax_s
    row: dict[str, Any] = {
        "molecule_id": m.molecule_id,
        "t_start_s": m.t_stretch_s + c.t_offset_s,
        "t_end_s": t_end_s,
        "max_extension_um": float(np.max(ext[ok])) if ok.any() else math.nan,
        "extension_time_s": (extension_time_s(t[ok], ext[ok]) if ok.sum() > 3
                             else math.nan),
        "intensity_adu": float(np.mean(m.screen_intensity)) if m.screen_intensity
        else math.nan,
        "outcome": outcome,
        "flags": "",
        "n_frames": len(m.t),
        "relax_s": relax_s,
        "others_seen": m.others_seen,
    }
    if m.true_ids:
        ids, counts = np.unique(m.true_ids, return_counts=True)
        row.update(true_object_id=int(ids[np.argmax(counts)]),
                   true_broken=bool(m.true_broken), true_perturbed=bool(m.true_perturbed),
                   true_switched=bool(len(ids) > 1))
    return row


# ============================================================================ phases
class Phase:
    """The behaviour of one state (``name``) over the shared context ``c``.

    ``begin`` enters the state (a declared transition) and returns its first command;
    ``decide`` runs each frame in it, ``hold`` while paused, ``lost`` when the molecule has
    gone missing (None: not lost)."""

    name: ClassVar[str]
    searching: ClassVar[bool] = False
    """Whether the follower searches the full search frame in this state."""

    def __init__(self, c: MoleculeContext) -> None:
        self.c = c

    def begin(self, frame: Frame, obs: Observation, t_s: float, reason: str) -> Command:
        """Enter this state and return its first command."""
        self.c.machine.enter(self.name, t_s, reason)
        return self.first(frame, obs, t_s)

    def first(self, frame: Frame, obs: Observation, t_s: float) -> Command:
        """The command of the frame this state was entered in."""
        return self.hold(frame, obs)

    def enter(self, t_s: float) -> None:
        """Called on every transition into this state (after the context's reset)."""

    def decide(self, frame: Frame, obs: Observation, dt_state_s: float) -> Command:
        """The command for a frame in this state (``dt_state_s``: time in it)."""
        raise NotImplementedError

    def hold(self, frame: Frame, obs: Observation) -> Command:
        """Paused: keep holding the molecule (no recording, no transition)."""
        return self.c.fb(0.0)

    def lost(self, frame: Frame, obs: Observation, t_s: float) -> Command | None:
        """``lost_frames`` misses: the recording ends as 'lost', back to search."""
        c = self.c
        if c.misses < c.params.lost_frames:
            return None
        c.end_recording("lost", t_s)
        return c.begin(SEARCH, frame, obs, t_s, f"lost in {self.name} ({obs.status})")


class Search(Phase):
    """Field on at the search voltage; the first candidate found → ``next``."""

    name = SEARCH
    searching = True

    def __init__(self, c: MoleculeContext, next: str = SCREEN) -> None:
        super().__init__(c)
        self.next = next

    def first(self, frame: Frame, obs: Observation, t_s: float) -> Command:
        return self.c.search_voltages()

    def decide(self, frame: Frame, obs: Observation, dt_state_s: float) -> Command:
        c = self.c
        if obs.status == "found":
            c.molecule = MoleculeState(c.next_id, frame.t_exposure_end_s)
            return c.begin(self.next, frame, obs, frame.t_exposure_end_s,
                           f"candidate at x={obs.x_um:.1f}, y={obs.y_um:.1f} µm")
        return c.search_voltages()


ScreenTest = Callable[[float], tuple[bool, str]]
"""``test(mean intensity ADU)`` → (accepted, why)."""


def min_intensity_test(params: StretchParams) -> ScreenTest:
    """Accept a molecule whose mean screen intensity reaches ``params.min_intensity``."""
    def test(level: float) -> tuple[bool, str]:
        if level >= params.min_intensity:
            return True, f"intensity {level:.0f} ≥ {params.min_intensity:.0f}"
        return False, f"intensity {level:.0f} < {params.min_intensity:.0f}"
    return test


class Screen(Phase):
    """Average the intensity over ``screen_frames`` under the capture feedback; ``test``
    accepts (→ ``accepted``) or rejects (→ ``rejected``, counted in ``screened_out``);
    ``capture_timeout_s`` → ``rejected``."""

    name = SCREEN

    def __init__(self, c: MoleculeContext, test: ScreenTest, accepted: str = CAPTURE,
                 rejected: str = RELEASE) -> None:
        super().__init__(c)
        self.test, self.accepted, self.rejected = test, accepted, rejected

    def first(self, frame: Frame, obs: Observation, t_s: float) -> Command:
        return self.c.capture_fb(obs)

    def hold(self, frame: Frame, obs: Observation) -> Command:
        return self.c.capture_fb()

    def decide(self, frame: Frame, obs: Observation, dt_state_s: float) -> Command:
        c, p, t = self.c, self.c.params, frame.t_exposure_end_s
        m = c.current()
        if obs.status == TrackStatus.OK.value and np.isfinite(obs.intensity_adu):
            m.screen_intensity.append(obs.intensity_adu)
        if len(m.screen_intensity) >= p.screen_frames:
            accepted, why = self.test(float(np.mean(m.screen_intensity)))
            if accepted:
                return c.begin(self.accepted, frame, obs, t, f"intact: {why}")
            c.screened_out += 1
            return c.begin(self.rejected, frame, obs, t, f"screened out: {why}")
        if dt_state_s > p.capture_timeout_s:
            return c.begin(self.rejected, frame, obs, t, "screen timeout")
        return c.capture_fb(obs)


class Capture(Phase):
    """Capture feedback until the running RMS of x and y over ``capture_history_s`` is below
    the trapped thresholds (→ ``trapped``, field off); ``capture_timeout_s`` → ``timeout``."""

    name = CAPTURE

    def __init__(self, c: MoleculeContext, trapped: str = EQUILIBRATE,
                 timeout: str = RELEASE) -> None:
        super().__init__(c)
        self.trapped, self.timeout = trapped, timeout

    def first(self, frame: Frame, obs: Observation, t_s: float) -> Command:
        return self.c.capture_fb(obs)

    def hold(self, frame: Frame, obs: Observation) -> Command:
        return self.c.capture_fb()

    def decide(self, frame: Frame, obs: Observation, dt_state_s: float) -> Command:
        c, p, t = self.c, self.c.params, frame.t_exposure_end_s
        rms = c.capture_test.add(obs)
        if rms is not None:
            return c.begin(self.trapped, frame, obs, t,
                           f"trapped: running RMS x {rms[0]:.2f}, y {rms[1]:.2f} µm over "
                           f"{p.capture_history_s:g} s; field off")
        if dt_state_s > p.capture_timeout_s:
            return c.begin(self.timeout, frame, obs, t, "capture timeout")
        return c.capture_fb(obs)


class Equilibrate(Phase):
    """Field off (Vs = 0), feedback at x = 0 for ``equilibrate_s`` → ``next``; with the relaxed
    criterion (``--equilibrate auto``, :func:`relaxed_criterion`) as soon as the molecule has
    relaxed, at the latest after ``equilibrate_s``."""

    name = EQUILIBRATE

    def __init__(self, c: MoleculeContext, next: str = STRETCH) -> None:
        super().__init__(c)
        self.next = next
        self.relaxed: RelaxedCriterion | None = None
        self._hist: deque[tuple[float, float]] = deque(maxlen=1)

    def enter(self, t_s: float) -> None:
        self.relaxed = relaxed_criterion(self.c.params)
        n = self.relaxed.history_frames(self.c.frame_s) if self.relaxed is not None else 1
        self._hist = deque(maxlen=n)

    def decide(self, frame: Frame, obs: Observation, dt_state_s: float) -> Command:
        c, p = self.c, self.c.params
        why = ""
        if self.relaxed is not None:
            self._hist.append(relax_features(obs))
            if len(self._hist) == self._hist.maxlen:
                e, sg = np.array(self._hist).T
                if is_relaxed(dt_state_s, e, sg, self.relaxed, c.frame_s):
                    w = self.relaxed.window_frames(c.frame_s)
                    why = (f"relaxed after {dt_state_s:.2f} s (extension "
                           f"{np.nanmean(e[-w:]):.1f} µm, profile {np.nanmean(sg[-w:]):.2f} µm "
                           f"over {p.relaxed_window_s:g} s, within the coil's range for "
                           f"{p.relaxed_hold_s:g} s)")
        if not why and dt_state_s >= p.equilibrate_s:
            why = f"equilibrated {p.equilibrate_s:g} s"
        if why:
            return c.begin(self.next, frame, obs, frame.t_exposure_end_s,
                           f"{why}; recording, stretching at {p.stretch_V:g} V")
        return c.fb(0.0)


def relaxed_criterion(p: StretchParams) -> RelaxedCriterion | None:
    """The relaxed criterion of ``--equilibrate auto`` (None: a fixed equilibration)."""
    if p.relaxed_extension_um is None or p.relaxed_sigma_um is None:
        return None
    ref = CoilReference(p.relaxed_extension_um, p.relaxed_sigma_um, math.nan, 0)
    return RelaxedCriterion(ref, p.relaxed_window_s, p.equilibrate_floor_s, p.relaxed_hold_s)


def relax_features(obs: Observation) -> tuple[float, float]:
    """(measured extension along x, rms profile size along the long axis) of this frame, µm;
    NaN when the molecule was not measured cleanly."""
    m = getattr(obs.measurement, "measurement", None)
    if obs.status != TrackStatus.OK.value or m is None or not m.found:
        return math.nan, math.nan
    return float(m.extension_x_um), float(m.sigma_major_um)


StretchDone = Callable[[Frame, Observation, float, str, str], Command]
"""``done(frame, obs, t_s, outcome, reason)`` → the command; outcome 'stretched'|'timeout'."""


class Stretch(Phase):
    """Recording at the stretch voltage, feedback at x = 0. Fully stretched (range of the last
    ``history_s`` of extension below ``stretched_range_um``, extension above
    ``min_extension_um``, at least ``min_stretch_s`` stretched) or ``stretch_timeout_s`` →
    ``done`` (the protocol's decision)."""

    name = STRETCH

    def __init__(self, c: MoleculeContext, done: StretchDone, min_stretch_s: float = 0.0
                 ) -> None:
        super().__init__(c)
        self.done, self.min_stretch_s = done, min_stretch_s

    def first(self, frame: Frame, obs: Observation, t_s: float) -> Command:
        self.c.start_recording(t_s)
        self._record(frame, obs)
        return self.c.fb(self.c.params.stretch_V)

    def hold(self, frame: Frame, obs: Observation) -> Command:
        return self.c.fb(self.c.params.stretch_V)

    def _record(self, frame: Frame, obs: Observation) -> None:
        m = self.c.current()
        meas = getattr(obs.measurement, "measurement", None)
        if obs.found and meas is not None:
            m.ext_y.append(meas.extension_y_um)
            m.aspect.append(meas.length_major_um / meas.length_minor_um
                            if meas.length_minor_um > 0 else math.nan)
        else:
            m.ext_y.append(math.nan)
            m.aspect.append(math.nan)
        self.c.record(frame, obs)
        m.n_stretch = len(m.t)

    def may_end(self, t_s: float, dt_state_s: float) -> bool:
        """Whether the frame at ``t_s`` can end the stretch (before its extension is known):
        the timeout, or a full window whose values that stay in it already span less than
        ``stretched_range_um`` (adding one can only widen it)."""
        c, p = self.c, self.c.params
        if dt_state_s > p.stretch_timeout_s:
            return True
        h = c.ext_hist
        n = h.maxlen or 0  # (always set: the window's length)
        if len(h) < n - 1 or t_s - c.current().t_stretch_s < self.min_stretch_s:
            return False
        kept = list(h)[len(h) - (n - 1):]
        return max(kept) - min(kept) < p.stretched_range_um

    def decide(self, frame: Frame, obs: Observation, dt_state_s: float) -> Command:
        c, p, t = self.c, self.c.params, frame.t_exposure_end_s
        self._record(frame, obs)
        cmd = c.fb(p.stretch_V)
        if obs.found and np.isfinite(obs.extension_um):
            c.ext_hist.append(obs.extension_um)
        h = c.ext_hist
        if len(h) == h.maxlen and t - c.current().t_stretch_s >= self.min_stretch_s:
            rng = max(h) - min(h)
            if rng < p.stretched_range_um and h[-1] > p.min_extension_um:
                return self.done(frame, obs, t, "stretched", f"fully stretched: {h[-1]:.1f} "
                                 f"µm (range {rng:.2f} µm over {p.history_s:g} s)")
        if dt_state_s > p.stretch_timeout_s:
            return self.done(frame, obs, t, "timeout", "stretch timeout")
        return cmd


RelaxDone = Callable[[Frame, Observation, float], Command]
"""``done(frame, obs, t_s)`` → the command when the relaxation is over."""


class Relax(Phase):
    """Field off (Vs = 0), feedback holding x at 0, recording, for ``relax_s`` → ``done``.

    ``feedforward``: (strain rate per volt, drift per volt) for the controller's feed-forward
    term (None: plain feedback)."""

    name = RELAX

    def __init__(self, c: MoleculeContext, relax_s: Callable[[], float], done: RelaxDone,
                 feedforward: tuple[float, float] | None = None) -> None:
        super().__init__(c)
        self.relax_s, self.done, self.feedforward = relax_s, done, feedforward

    def _fb(self) -> Command:
        vs = 0.0
        ff = None if self.feedforward is None else (self.feedforward[0] * vs,
                                                     self.feedforward[1])
        return self.c.fb(vs, 0.0, 0.0, ff)

    def enter(self, t_s: float) -> None:
        self.c.current().t_relax_s = t_s

    def first(self, frame: Frame, obs: Observation, t_s: float) -> Command:
        return self._fb()

    def hold(self, frame: Frame, obs: Observation) -> Command:
        return self._fb()

    def may_end(self, dt_state_s: float) -> bool:
        """Whether the frame ``dt_state_s`` into the relaxation ends it."""
        return dt_state_s >= self.relax_s()

    def decide(self, frame: Frame, obs: Observation, dt_state_s: float) -> Command:
        if dt_state_s >= self.relax_s():
            self.c.current().t_relaxed_s = frame.t_exposure_end_s
            return self.done(frame, obs, frame.t_exposure_end_s)
        self.c.record(frame, obs)
        return self._fb()


class Release(Phase):
    """Feedback off, pushed out along its side of x (or towards a given side) until
    |x| > ``release_um``, out of view (``release_lost_frames``) or ``release_timeout_s`` →
    search."""

    name = RELEASE

    def begin(self, frame: Frame, obs: Observation, t_s: float, reason: str,
              side: str | None = None) -> Command:
        """Release along the molecule's side of x, or towards ``side`` ('left'/'right')."""
        c = self.c
        if side is None:
            x = obs.x_um if np.isfinite(obs.x_um) else 1.0
            c.push_sign = 1.0 if x >= 0 else -1.0
        c.machine.enter(self.name, t_s, reason)
        if side is not None:
            c.push_sign = 1.0 if side == "right" else -1.0
        return c.release_command()

    def lost(self, frame: Frame, obs: Observation, t_s: float) -> Command | None:
        p = self.c.params
        if self.c.misses < min(p.release_lost_frames, p.lost_frames):
            return None
        return self.c.begin(SEARCH, frame, obs, t_s, "released molecule out of view")

    def decide(self, frame: Frame, obs: Observation, dt_state_s: float) -> Command:
        c, p = self.c, self.c.params
        if (obs.found and abs(obs.x_um) > p.release_um) or dt_state_s > p.release_timeout_s:
            return c.begin(SEARCH, frame, obs, frame.t_exposure_end_s,
                           "released" if dt_state_s <= p.release_timeout_s
                           else "release timeout")
        return c.release_command()


# ============================================================================ machine
class PhaseMachine(FollowingMachine):
    """A molecule protocol composed of phases: ``self.phases`` (state name → :class:`Phase`)
    over ``self.ctx``. Each frame: the look-ahead's id hand-over, loss handling in the
    tracking states, then the current phase's ``decide``. The live controls change the
    stretch voltage and the gain."""

    phases: dict[str, Phase]
    ctx: MoleculeContext

    @property
    def recording(self) -> bool:
        """Whether the molecule in progress is being recorded (the engine marks its frames)."""
        return self.ctx.recording

    def enter(self, state: str, t_s: float, reason: str) -> None:
        """Go to the state named ``state`` (see :meth:`Machine.go`)."""
        self.go(self.State(state), t_s, reason)

    def on_enter(self, state: Any, t_s: float) -> None:
        """Reset the shared counters, then the phase's own entry."""
        self.ctx.reset(str(state))
        self.phases[str(state)].enter(t_s)

    # ------------------------------------------------------------------ per frame
    def observe(self, frame: Frame) -> Observation:
        """Search in the searching phase, follow the molecule otherwise."""
        return self.follower.observe(frame, self.phases[str(self.state)].searching)

    def after_write(self) -> None:
        """This frame's deferred recording work (:meth:`MoleculeContext.run_deferred`): the
        twin's truth, the perturbation check, a finished molecule's row; then the tracker's
        next reference (:meth:`FollowingMachine.after_write`)."""
        self.ctx.run_deferred()
        super().after_write()

    def hold(self, frame: Frame, obs: Observation) -> Command:
        """Paused: the phase keeps holding the molecule (no recording, no transitions)."""
        self.ctx.recorded_now = False
        return self.phases[str(self.state)].hold(frame, obs)

    def decide(self, frame: Frame, obs: Observation) -> Command:
        """Voltages and transitions for this frame."""
        c = self.ctx
        c.recorded_now = False
        if c.forget_id:
            c.forget_id = False
            self.molecule_id = -1
        t = frame.t_exposure_end_s
        c.frame_in_state += 1
        phase = self.phases[str(self.state)]
        if not phase.searching:
            c.misses = 0 if obs.status == TrackStatus.OK.value else c.misses + 1
            cmd = phase.lost(frame, obs, t)
            if cmd is not None:
                return cmd
        return phase.decide(frame, obs, t - self.t_state_s)

    # ------------------------------------------------------------------ live control
    def apply_control(self, action: str, value: float) -> str:
        """``gain`` (V/µm) or ``voltage`` (the stretching voltage, V) from the next frame."""
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ControlError(f"{action} must be a number, got {value!r}") from None
        if not math.isfinite(v):
            raise ControlError(f"{action} must be finite, got {value!r}")
        c = self.ctx
        if action == "gain":
            if not 0 <= v <= 100.0:
                raise ControlError(f"gain {v:g} V/µm is outside [0, 100] V/µm")
            c.params = replace(c.params, gain_V_per_um=v)
            return f"gain {v:g} V/µm"
        if action == "voltage":
            if not 0 <= v <= c.v_max_V:
                raise ControlError(f"voltage {v:g} V is outside [0, {c.v_max_V:g}] V "
                                   "(the amplifier limit)")
            c.params = replace(c.params, stretch_V=v)
            return f"stretch voltage {v:g} V"
        raise ControlError(f"unknown control {action!r} (gain, voltage)")

    def limits(self) -> dict[str, Any]:
        """Limits of the live controls."""
        return {"v_max_V": self.ctx.v_max_V, "gain_max_V_per_um": 100.0, "has_gain": True,
                "voltage_name": "stretch_V"}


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
