"""Sorting molecules: capture → stretch → classify → relax → move to an outlet → release.

The paper's sorting demonstration (Discussion, Fig. 6) as a composition of the molecule phases
of :mod:`ekstretch.protocols.phases` (the same search, screen, capture, equilibrate, stretch,
relax and release as the stretch protocol, the same dataset) with its own screen test (the
class intensity bands), its own decision after the stretch (classify) and its own phase
(:class:`Move`). Every transition is logged with its reason; every state has a timeout::

      SEARCH ──candidate──► SCREEN ──intensity in no class band──► RELEASE (screened out)
        ▲                     │ intact (intensity in a class band)       │
        │                     ▼                                          │
        │                  CAPTURE ──timeout──► RELEASE                  │
        │                     │ trapped (running RMS)                    │
        │                     ▼                                          │
        │                EQUILIBRATE (field off, equilibrate_s; 0 by default)
        │                     │                                          │
        │                     ▼                                          │
        │                  STRETCH  recording, stretch V, feedback at x = 0
        │                     │ fully stretched (≥ min_stretch_s) or stretch timeout:
        │                     │ CLASSIFY on the features → (class, side)
        │        classifier error ──► RELEASE (unsorted)                 │
        │                     ▼                                          │
        │                   RELAX  field off (Vs = 0), feedback at x = 0, relax_s
        │                     │                                          │
        │                     ▼                                          │
        │                   MOVE   set-point ramps 0 → left_um / right_um at move speed,
        │                     │    Vs = move_V, P feedback + calibrated feed-forward
        │                     │ arrived (|x − target| < arrive_tol) → "sorted"
        │                     │ or move timeout → "move_timeout"
        │                     ▼                                          │
        └──── out of view ── RELEASE  pushed out of that side's outlet ◄─┘
    lost (any tracking state) → SEARCH (a recorded molecule ends as "lost")

The recording (video + trajectory) runs from STRETCH to the release, so each molecule's
trajectory shows the stretch, the relaxation and the move (the three panels of Fig. 6).

Molecule outcomes (``molecules.parquet`` column ``outcome``): ``sorted`` (moved to its side and
released there), ``unsorted`` (the classifier failed; released from the centre),
``move_timeout`` (decided, not at the target in time; released towards its side), ``lost``.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ekstretch.engine import documents
from ekstretch.engine.commands import Command, Observation
from ekstretch.hardware.base import Frame
from ekstretch.protocols.classify import (
    ClassificationError,
    Classifier,
    Decision,
)
from ekstretch.protocols.follow import Follower
from ekstretch.protocols.phases import (
    Capture,
    Equilibrate,
    MoleculeContext,
    MoleculeState,
    Phase,
    PhaseMachine,
    Relax,
    Release,
    Screen,
    ScreenTest,
    Search,
    Stretch,
    StretchParams,
    min_intensity_test,
    stretch_row,
)


class SortState(enum.StrEnum):
    """States of the sort protocol: the stretch protocol's, with move before release."""

    SEARCH = "search"
    SCREEN = "screen"
    CAPTURE = "capture"
    EQUILIBRATE = "equilibrate"
    STRETCH = "stretch"
    RELAX = "relax"
    MOVE = "move"
    RELEASE = "release"


SEARCH, SCREEN, CAPTURE, EQUILIBRATE, STRETCH, RELAX, MOVE, RELEASE = tuple(SortState)
SORT_STATES = tuple(SortState)
"""All states: search … stretch, relax, move, then release."""
SORTED, UNSORTED, MOVE_TIMEOUT, LOST = "sorted", "unsorted", "move_timeout", "lost"


@dataclass(frozen=True)
class SortParams:
    """Sort-specific parameters (µm, s, V, µm/s, ADU).

    Attributes:
        left_um, right_um: targets of the move, x relative to the stagnation point, µm
            (the paper's x ≈ −30 µm and +40 µm).
        move_speed_um_per_s: speed of the set-point ramp, µm/s (> 0).
        move_V: Vs during the move, V (low: the molecule stays nearly coiled).
        feedforward: add the calibrated feed-forward (ramp speed and the field's ε̇·x at the
            set-point) to the proportional feedback during the relaxation and the move.
        relax_s: field-off time after the decision, s.
        min_stretch_s: no decision before this much stretching, s.
        arrive_tol_um: arrived when the ramp is done and |x − target| is below this, µm.
        move_settle_s: the move times out this long after the ramp ends, s.
        intensity_bands: screen: accepted (low, high) total-intensity bands, ADU (one per class,
            intact molecule ± tolerance); empty: ``StretchParams.min_intensity`` only.
    """

    left_um: float = -30.0
    right_um: float = 40.0
    move_speed_um_per_s: float = 10.0
    move_V: float = 5.0
    feedforward: bool = True
    relax_s: float = 3.0
    min_stretch_s: float = 3.0
    arrive_tol_um: float = 2.0
    move_settle_s: float = 5.0
    intensity_bands: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        if not self.left_um < 0 < self.right_um:
            raise ValueError(f"left_um={self.left_um} must be < 0 < right_um={self.right_um}")
        if not self.move_speed_um_per_s > 0:
            raise ValueError(f"move_speed_um_per_s={self.move_speed_um_per_s} must be > 0")
        for lo, hi in self.intensity_bands:
            if not 0 <= lo < hi:
                raise ValueError(f"intensity band ({lo}, {hi}) must satisfy 0 ≤ low < high")


def sort_stretch_params(**kw: Any) -> StretchParams:
    """Stretch parameters suited to sorting: no equilibration, classification within 8 s of
    stretching whatever the plateau, no minimum extension, release beyond the targets.

    With no equilibration the molecule must arrive coiled, so the sort captures at the search
    voltage and gain over a 1-s window (not the stretch protocol's fast capture), releases at
    the search voltage with a 10-V push from its outlet, and does no look-ahead. (The sort's
    relaxation is ``SortParams.relax_s``.)"""
    base = {"equilibrate_s": 0.0, "stretch_timeout_s": 8.0, "min_extension_um": 0.0,
            "release_um": 55.0, "capture_V": None, "capture_gain_V_per_um": None,
            "capture_max_push_V": None, "trapped_rms_y_um": 3.0,
            "capture_history_s": 1.0,
            "release_V": kw.get("search_V", StretchParams.search_V), "release_push_V": 10.0,
            "release_lost_frames": 10, "lookahead": False}
    base.update(kw)
    return StretchParams(**base)


def band_test(bands: tuple[tuple[float, float], ...], params: StretchParams) -> ScreenTest:
    """Accept a mean screen intensity within one of the class ``bands`` (ADU; none:
    ``params.min_intensity``)."""
    if not bands:
        return min_intensity_test(params)
    shown = ", ".join(f"[{lo:.0f}, {hi:.0f}]" for lo, hi in bands)

    def test(level: float) -> tuple[bool, str]:
        for lo, hi in bands:
            if lo <= level <= hi:
                return True, f"intensity {level:.0f} in class band [{lo:.0f}, {hi:.0f}]"
        return False, f"intensity {level:.0f} in no class band {shown} (broken or aggregate)"
    return test


@dataclass
class Ramp:
    """A set-point moving from ``start_um`` to ``target_um`` at ``speed_um_per_s`` from
    ``t0_s``, then holding the target (µm, s)."""

    start_um: float
    target_um: float
    speed_um_per_s: float
    t0_s: float

    @property
    def duration_s(self) -> float:
        """Time the ramp takes, s."""
        return abs(self.target_um - self.start_um) / self.speed_um_per_s

    def setpoint_um(self, t_s: float) -> float:
        """Set-point at time t_s, µm."""
        frac = min(max((t_s - self.t0_s) / self.duration_s, 0.0), 1.0) if self.duration_s else 1
        return self.start_um + frac * (self.target_um - self.start_um)

    def velocity_um_per_s(self, t_s: float) -> float:
        """Set-point velocity at time t_s, µm/s (0 before and after the ramp)."""
        if not self.t0_s <= t_s < self.t0_s + self.duration_s:
            return 0.0
        return math.copysign(self.speed_um_per_s, self.target_um - self.start_um)


@dataclass
class SortRecord:
    """The sort's book-keeping of one molecule's decision and move (µm, s)."""

    molecule_id: int
    features: dict[str, float] = field(default_factory=dict)
    decision: Decision | None = None
    error: str = ""
    ramp: Ramp | None = None
    move_err: list[float] = field(default_factory=list)
    move_t: list[float] = field(default_factory=list)
    t_decided_s: float = math.nan
    t_move_end_s: float = math.nan


class Move(Phase):
    """The set-point ramps from 0 to the decided side's target at the move speed (Vs =
    move_V, feedback + feed-forward); arrived (ramp done, |x − target| < arrive_tol) →
    released towards that side as ``sorted``; ``move_settle_s`` after the ramp → released as
    ``move_timeout``."""

    name = MOVE

    def __init__(self, c: MoleculeContext, proto: SortProtocol) -> None:
        super().__init__(c)
        self.proto = proto

    def first(self, frame: Frame, obs: Observation, t_s: float) -> Command:
        return self.decide(frame, obs, 0.0)

    def hold(self, frame: Frame, obs: Observation) -> Command:
        """Paused: hold the molecule at the move's current set-point."""
        ramp = self.proto.decided().ramp
        assert ramp is not None
        sp = ramp.setpoint_um(frame.t_exposure_end_s - 0.5 * frame.exposure_s)
        return self.proto.feedback(self.proto.sort.move_V, sp, 0.0)

    def decide(self, frame: Frame, obs: Observation, dt_state_s: float) -> Command:
        pr, c, t = self.proto, self.c, frame.t_exposure_end_s
        s, rec = pr.sort, pr.decided()
        ramp = rec.ramp
        assert ramp is not None and rec.decision is not None
        t_meas = t - 0.5 * frame.exposure_s  # the position is the exposure's average
        sp = ramp.setpoint_um(t_meas)
        c.record(frame, obs)
        cmd = pr.feedback(s.move_V, sp, ramp.velocity_um_per_s(t_meas))
        if obs.found and np.isfinite(obs.x_um):
            rec.move_err.append(obs.x_um - sp)
            rec.move_t.append(t)
        done = t_meas >= ramp.t0_s + ramp.duration_s
        side = rec.decision.side
        if done and obs.found and abs(obs.x_um - ramp.target_um) < s.arrive_tol_um:
            rec.t_move_end_s = t
            c.end_recording(SORTED, t)
            return pr.release.begin(frame, obs, t, f"arrived at x = {obs.x_um:+.1f} µm (move "
                                    f"rms error {_rms(rec.move_err):.2f} µm); releasing {side}",
                                    side=side)
        if dt_state_s > ramp.duration_s + s.move_settle_s:
            rec.t_move_end_s = t
            c.end_recording(MOVE_TIMEOUT, t)
            return pr.release.begin(frame, obs, t, f"move timeout at x = {obs.x_um:+.1f} µm "
                                    f"(target {ramp.target_um:+.0f} µm); releasing {side}",
                                    side=side)
        return cmd


class SortProtocol(PhaseMachine):
    """The molecule phases plus classify and move (see the module docstring).

    Arguments: those of :class:`~ekstretch.protocols.stretch.StretchProtocol`, then
        classifier: decides each molecule's side.
        sort: :class:`SortParams`.
        strain_rate_per_s_per_V, drift_um_per_s_per_V: calibration, for the feed-forward.
        side_of_class: preset → side (the ground truth side, twin only; optional).

    Each classification goes out as an ``event`` document (``classified`` or
    ``classify_error``) with the features.
    """

    State = SortState
    TRANSITIONS = {
        SEARCH: frozenset({SCREEN}),
        SCREEN: frozenset({CAPTURE, RELEASE, SEARCH}),
        CAPTURE: frozenset({EQUILIBRATE, RELEASE, SEARCH}),
        EQUILIBRATE: frozenset({STRETCH, SEARCH}),
        STRETCH: frozenset({RELAX, RELEASE, SEARCH}),
        RELAX: frozenset({MOVE, SEARCH}),
        MOVE: frozenset({RELEASE, SEARCH}),
        RELEASE: frozenset({SEARCH}),
    }
    initial = SEARCH
    IDLE_STATES = frozenset({SEARCH, RELEASE})

    def __init__(self, sensor_shape: tuple[int, int], stagnation_px: tuple[float, float],
                 pixel_um: float, params: StretchParams, frame_s: float, v_max_V: float,
                 threshold: float | None = None, neighborhood: int = 5, min_density: int = 6,
                 first_molecule_id: int = 1, t_offset_s: float = 0.0, *,
                 classifier: Classifier | None = None, sort: SortParams | None = None,
                 strain_rate_per_s_per_V: float = math.nan,
                 drift_um_per_s_per_V: float = math.nan,
                 side_of_class: Mapping[str, str] | None = None) -> None:
        if classifier is None:
            raise ValueError("SortProtocol needs a classifier")
        super().__init__()
        self.classifier = classifier
        self.sort = s = sort or SortParams()
        self.strain_rate_per_s_per_V = strain_rate_per_s_per_V
        self.drift_um_per_s_per_V = drift_um_per_s_per_V
        self.side_of_class = dict(side_of_class or {})
        if s.feedforward and not (
                self.drift_um_per_s_per_V > 0 and math.isfinite(self.strain_rate_per_s_per_V)):
            raise ValueError("feed-forward needs the calibration's drift_um_per_s_per_V (> 0) "
                             "and strain_rate_per_s_per_V")
        self.rec: SortRecord | None = None
        p = params
        self.follower = Follower(
            sensor_shape, stagnation_px, pixel_um, p.search_px, p.roi_px, threshold,
            neighborhood, min_density, p.max_jump_um, p.exclude_band_um, 0.0,
        )
        self.ctx = c = MoleculeContext(self, self.follower, p, frame_s, v_max_V, threshold,
                                       first_molecule_id, t_offset_s, self.molecule_row)
        ff = ((strain_rate_per_s_per_V, drift_um_per_s_per_V) if s.feedforward else None)
        self.release = Release(c)
        self.phases = {ph.name: ph for ph in (
            Search(c), Screen(c, band_test(s.intensity_bands, p)), Capture(c), Equilibrate(c),
            Stretch(c, self._classify, min_stretch_s=s.min_stretch_s),
            Relax(c, lambda: self.sort.relax_s, self._relaxed, feedforward=ff),
            Move(c, self), self.release)}
        self.follower.to_search()

    def flag_rows(self, rows: list[dict[str, Any]]) -> dict[int, str]:
        """Quality flags (see :func:`sort_flags`)."""
        return sort_flags(rows, min_sightings=self.ctx.params.perturb_min_sightings)

    def decided(self) -> SortRecord:
        """The decision record of the molecule in progress."""
        rec = self.rec
        if rec is None or rec.decision is None:
            raise RuntimeError(f"{self.state}: no decision for the molecule in progress")
        return rec

    def feedback(self, vs: float, setpoint_um: float, velocity_um_per_s: float) -> Command:
        """Feedback about ``setpoint_um`` at Vs = ``vs`` (V), plus (with ``feedforward``) the
        open-loop drive that moves the set-point at ``velocity_um_per_s`` against ε̇·x."""
        ff = ((self.strain_rate_per_s_per_V * vs, self.drift_um_per_s_per_V)
              if self.sort.feedforward else None)
        return self.ctx.fb(vs, setpoint_um, velocity_um_per_s, ff)

    # ------------------------------------------------------------------ classify
    def features(self, m: MoleculeState, n: int) -> dict[str, float]:
        """Features of the first ``n`` recorded (stretch) frames of ``m`` (see
        :data:`~ekstretch.protocols.classify.FEATURES`)."""
        ext = np.asarray(m.extension[:n], dtype=float)
        inten = np.asarray(m.intensity[:n], dtype=float)
        k = max(1, round(self.ctx.params.history_s / self.ctx.frame_s))

        def med(a: Any) -> float:
            a = np.asarray(a, dtype=float)
            a = a[np.isfinite(a)]
            return float(np.median(a)) if a.size else math.nan

        ok = ext[np.isfinite(ext)]
        return {
            "max_extension_um": float(ok.max()) if ok.size else math.nan,
            "final_extension_um": med(ext[-k:]),
            "mean_extension_um": float(ok.mean()) if ok.size else math.nan,
            "extension_y_um": med(m.ext_y[-k:]),
            "aspect_ratio": med(m.aspect[-k:]),
            "intensity_adu": float(np.mean(m.screen_intensity)) if m.screen_intensity
            else math.nan,
            "stretched_intensity": med(inten),
            "stretch_s": float(m.t[n - 1] - m.t_stretch_s) if n else 0.0,
            "n_frames": float(np.isfinite(ext).sum()),
        }

    def _classify(self, frame: Frame, obs: Observation, t: float, outcome: str,
                  reason: str) -> Command:
        """Fully stretched or stretch timeout: classify → relax, or release unsorted."""
        c = self.ctx
        m = c.current()
        why = reason if outcome == "stretched" else \
            f"stretch time limit {c.params.stretch_timeout_s:g} s"
        self.rec = rec = SortRecord(m.molecule_id)
        rec.features = self.features(m, m.n_stretch)
        rec.t_decided_s = t
        try:
            rec.decision = self.classifier.classify(rec.features)
        except ClassificationError as exc:
            rec.error = str(exc)
        except Exception as exc:  # noqa: BLE001 - a classifier bug must not stop the run
            rec.error = f"classifier {self.classifier.name} raised {type(exc).__name__}: {exc}"
        cl = self.classifier
        if rec.decision is None:
            self.emit(documents.make("event", t + c.t_offset_s, name="classify_error",
                                     data={"molecule_id": m.molecule_id, "classifier": cl.name,
                                           "error": rec.error, "features": rec.features}))
            c.end_recording(UNSORTED, t)
            return self.release.begin(frame, obs, t, f"{why}; unsorted: {rec.error}")
        d = rec.decision
        self.emit(documents.make("event", t + c.t_offset_s, name="classified",
                                 data={"molecule_id": m.molecule_id, "classifier": cl.name,
                                       "label": d.label, "side": d.side, "reason": d.reason,
                                       "features_used": list(cl.uses),
                                       "features": rec.features}))
        return c.begin(RELAX, frame, obs, t, f"{why}; classified {d.label} → {d.side} "
                       f"({d.reason}); field off to relax {self.sort.relax_s:g} s")

    def _relaxed(self, frame: Frame, obs: Observation, t: float) -> Command:
        """Relaxed: the set-point ramps towards the decided side."""
        s, rec = self.sort, self.decided()
        assert rec.decision is not None
        side = rec.decision.side
        target = s.left_um if side == "left" else s.right_um
        rec.ramp = Ramp(0.0, target, s.move_speed_um_per_s, t)
        return self.ctx.begin(MOVE, frame, obs, t, f"relaxed {s.relax_s:g} s; moving {side} "
                              f"to x = {target:+.0f} µm at {s.move_speed_um_per_s:g} µm/s "
                              f"(Vs {s.move_V:g} V)")

    # ------------------------------------------------------------------ dataset row
    def molecule_row(self, m: MoleculeState, outcome: str, t_end_s: float) -> dict[str, Any]:
        """The stretch columns, then decision, features (``feat_*``), move error and ground
        truth."""
        rec = self.rec if self.rec is not None and self.rec.molecule_id == m.molecule_id \
            else SortRecord(m.molecule_id)
        feats = rec.features or self.features(m, m.n_stretch)
        d = rec.decision
        row = stretch_row(self.ctx, m, outcome, t_end_s)
        row.update({
            "classifier": self.classifier.name,
            "features_used": ",".join(self.classifier.uses),
            "class": d.label if d else "",
            "side": d.side if d else "",
            "decision_reason": d.reason if d else "",
            "classifier_error": rec.error,
            "t_decided_s": rec.t_decided_s + self.ctx.t_offset_s,
            "move_target_um": rec.ramp.target_um if rec.ramp else math.nan,
            "move_speed_um_per_s": self.sort.move_speed_um_per_s if rec.ramp else math.nan,
            "move_rms_error_um": _rms(rec.move_err),
            "move_mean_error_um": float(np.mean(rec.move_err)) if rec.move_err else math.nan,
            "move_max_error_um": float(np.max(np.abs(rec.move_err))) if rec.move_err
            else math.nan,
            "move_s": (rec.t_move_end_s - rec.ramp.t0_s) if rec.ramp else math.nan,
        })
        row.update({f"feat_{k}": float(v) for k, v in feats.items()})
        if m.true_ids:
            ids, counts = np.unique(m.true_ids, return_counts=True)
            preset = m.true_presets.get(int(ids[np.argmax(counts)]), "")
            row["true_preset"] = preset
            row["true_side"] = self.side_of_class.get(preset, "")
        row["flags"] = self.flag_rows(self.ctx.rows + [row])[m.molecule_id]
        return row


def _rms(a: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a else math.nan


# ============================================================================ run & summary
def sort_flags(rows: list[dict[str, Any]], broken_fraction: float = 0.9,
               min_sightings: int = 2) -> dict[int, str]:
    """Quality flags from the data: 'broken' (intensity below broken_fraction of the median of
    the sorted molecules of the same class), 'perturbed', 'lost', 'unsorted', 'move_timeout',
    'incomplete'."""
    ref: dict[str, float] = {}
    for cls in {str(r.get("class", "")) for r in rows}:
        levels = [r["intensity_adu"] for r in rows if r.get("class", "") == cls
                  and r.get("outcome") == SORTED and np.isfinite(r.get("intensity_adu", np.nan))]
        if levels:
            ref[cls] = float(np.median(levels))
    out = {}
    for r in rows:
        f = []
        lvl = r.get("intensity_adu", np.nan)
        c = str(r.get("class", ""))
        if c in ref and np.isfinite(lvl) and lvl < broken_fraction * ref[c]:
            f.append("broken")
        if r.get("others_seen", 0) >= min_sightings:
            f.append("perturbed")
        if r.get("outcome") in (LOST, UNSORTED, MOVE_TIMEOUT, "incomplete"):
            f.append(str(r["outcome"]))
        out[int(r["molecule_id"])] = ",".join(f)
    return out


# ============================================================================ mixture
def parse_mixture(text: str, known: list[str] | tuple[str, ...]) -> dict[str, float]:
    """``'lambda:t4=1:1'`` (names ``=`` ratios, both ``:``-separated) → {name: abundance}.

    A bare ``'lambda:t4'`` means equal parts. Raises ValueError naming what is wrong: unknown
    preset (listing the known ones), repeated names, count mismatch, non-positive ratios.
    """
    t = text.strip()
    if not t:
        raise ValueError("empty mixture; use e.g. lambda:t4=1:1")
    names_part, eq, ratio_part = t.partition("=")
    names = [n.strip() for n in names_part.split(":")]
    if any(not n for n in names):
        raise ValueError(f"{text!r}: empty preset name; use e.g. lambda:t4=1:1")
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"{text!r}: unknown preset {', '.join(map(repr, unknown))}; known: "
                         f"{', '.join(sorted(known))}")
    if len(set(names)) != len(names):
        raise ValueError(f"{text!r}: a preset is named twice")
    if not eq:
        return {n: 1.0 for n in names}
    parts = [r.strip() for r in ratio_part.split(":")]
    if len(parts) != len(names):
        raise ValueError(f"{text!r}: {len(names)} presets but {len(parts)} ratios")
    ratios = []
    for r in parts:
        if not re.fullmatch(r"\d+(\.\d*)?|\.\d+", r):
            raise ValueError(f"{text!r}: ratio {r!r} is not a positive number")
        ratios.append(float(r))
    if any(r <= 0 for r in ratios):
        raise ValueError(f"{text!r}: ratios must be > 0")
    return dict(zip(names, ratios, strict=True))
