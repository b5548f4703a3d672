"""High-throughput stretching: search → screen → capture → equilibrate → stretch → (relax) →
release.

The paper's automated protocol (section "High-throughput stretching", Supplementary Fig. S1)
as a composition of the molecule phases of :mod:`ekstretch.protocols.phases` on the run
engine. Every transition is a ``transition`` document with its reason, and every wait has a
timeout that recovers to SEARCH::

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
                                           │            │ equilibrate_s (auto: relaxed)
                                           │            ▼                      │
                                           ├───── STRETCH  recording, stretch V, feedback on
                                           │   fully stretched (range of the last history_s
                                           │   of extension < thr and extension > min)
                                           │   or stretch timeout              │
                                           │            │ relax_s > 0          │
                                           │            ▼                      │
                                           ├───── RELAX  field off (Vs = 0), feedback holding
                                           │      x at 0, still recording, relax_s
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
from typing import Any

from ekstretch.engine.commands import Command, Observation
from ekstretch.hardware.base import Frame
from ekstretch.protocols.follow import Follower
from ekstretch.protocols.phases import (
    Capture,
    Equilibrate,
    MoleculeContext,
    MoleculeState,
    PhaseMachine,
    Relax,
    Release,
    Screen,
    Search,
    Stretch,
    StretchParams,
    min_intensity_test,
    molecule_flags,
    stretch_row,
)

__all__ = ["STATES", "MoleculeState", "StretchParams", "StretchProtocol", "StretchState",
           "expected_intensity_adu", "molecule_flags"]


class StretchState(enum.StrEnum):
    """States of the stretch protocol."""

    SEARCH = "search"
    SCREEN = "screen"
    CAPTURE = "capture"
    EQUILIBRATE = "equilibrate"
    STRETCH = "stretch"
    RELAX = "relax"
    RELEASE = "release"


SEARCH, SCREEN, CAPTURE, EQUILIBRATE, STRETCH, RELAX, RELEASE = tuple(StretchState)
STATES = tuple(StretchState)


class StretchProtocol(PhaseMachine):
    """The automated stretching protocol (see the module docstring): the phases search,
    screen (minimum intensity), capture, equilibrate, stretch, relax (when ``relax_s`` > 0)
    and release; a finished molecule's next candidate is screened at once (look-ahead) or the
    molecule is released.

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
    (``row``: its molecules-table row, with ``relax_s`` the relaxation recorded); the frames
    it is recorded in carry ``recording``.
    """

    State = StretchState
    TRANSITIONS = {
        SEARCH: frozenset({SCREEN}),
        SCREEN: frozenset({CAPTURE, RELEASE, SEARCH}),
        CAPTURE: frozenset({EQUILIBRATE, RELEASE, SEARCH}),
        EQUILIBRATE: frozenset({STRETCH, SEARCH}),
        STRETCH: frozenset({RELAX, RELEASE, SCREEN, SEARCH}),
        RELAX: frozenset({RELEASE, SCREEN, SEARCH}),
        RELEASE: frozenset({SEARCH}),
    }
    initial = SEARCH
    IDLE_STATES = frozenset({SEARCH, RELEASE})

    def __init__(self, sensor_shape: tuple[int, int], stagnation_px: tuple[float, float],
                 pixel_um: float, params: StretchParams, frame_s: float, v_max_V: float,
                 threshold: float | None = None, neighborhood: int = 5, min_density: int = 6,
                 first_molecule_id: int = 1, t_offset_s: float = 0.0) -> None:
        super().__init__()
        p = params
        self.follower = Follower(
            sensor_shape, stagnation_px, pixel_um, p.search_px, p.roi_px, threshold,
            neighborhood, min_density, p.max_jump_um, p.exclude_band_um, 0.0,
        )
        self.ctx = c = MoleculeContext(self, self.follower, p, frame_s, v_max_V, threshold,
                                       first_molecule_id, t_offset_s, self.molecule_row)
        self._outcome = ""
        self.release = Release(c)
        self.phases = {ph.name: ph for ph in (
            Search(c), Screen(c, min_intensity_test(p)), Capture(c), Equilibrate(c),
            Stretch(c, self._stretched), Relax(c, lambda: self.ctx.params.relax_s,
                                              self._relaxed),
            self.release)}
        self.follower.to_search()

    # ------------------------------------------------------------------ composition
    def warmup(self) -> None:
        """The follower's kernels, and the look-ahead's worker (:meth:`MoleculeContext.
        speculate`)."""
        super().warmup()
        self.ctx.warm_speculation()

    def observe(self, frame: Frame) -> Observation:
        """Track (or search) this frame; when it may finish the molecule, the look-ahead's
        search of it runs beside the tracking (:meth:`MoleculeContext.speculate`)."""
        if self._may_finish(frame):
            self.ctx.speculate(frame)
        return super().observe(frame)

    def _may_finish(self, frame: Frame) -> bool:
        t = frame.t_exposure_end_s
        state = str(self.state)
        if state == STRETCH and self.ctx.params.relax_s <= 0:
            return bool(self.phases[STRETCH].may_end(t, t - self.t_state_s))  # type: ignore[attr-defined]
        if state == RELAX:
            return bool(self.phases[RELAX].may_end(t - self.t_state_s))  # type: ignore[attr-defined]
        return False

    def _stretched(self, frame: Frame, obs: Observation, t: float, outcome: str,
                   reason: str) -> Command:
        """Fully stretched (or timeout): record the relaxation, or finish the molecule."""
        relax_s = self.ctx.params.relax_s
        if relax_s > 0:
            self._outcome = outcome
            return self.ctx.begin(RELAX, frame, obs, t, f"{reason}; field off, recording the "
                                  f"relaxation for {relax_s:g} s")
        return self._finish(frame, obs, t, outcome, reason)

    def _relaxed(self, frame: Frame, obs: Observation, t: float) -> Command:
        return self._finish(frame, obs, t, self._outcome,
                            f"relaxed {self.ctx.params.relax_s:g} s")

    def _finish(self, frame: Frame, obs: Observation, t: float, outcome: str,
                reason: str) -> Command:
        """End the recording; screen the next candidate (look-ahead) or release."""
        c = self.ctx
        c.end_recording(outcome, t)
        nxt = c.lookahead(frame, obs, t, reason)
        if nxt is not None:
            return nxt
        return self.release.begin(frame, obs, t, reason)

    # ------------------------------------------------------------------ dataset row
    def molecule_row(self, m: MoleculeState, outcome: str, t_end_s: float) -> dict[str, Any]:
        """The molecules-table row of a finished molecule."""
        row = stretch_row(self.ctx, m, outcome, t_end_s)
        row["flags"] = self.flag_rows(self.ctx.rows + [row])[m.molecule_id]
        return row

    def flag_rows(self, rows: list[dict[str, Any]]) -> dict[int, str]:
        """Quality flags of molecules-table rows (see :func:`molecule_flags`)."""
        return molecule_flags(rows, min_sightings=self.ctx.params.perturb_min_sightings)


def expected_intensity_adu(settings: Any) -> float:
    """Total background-subtracted intensity of an intact molecule in one exposure, ADU."""
    cam = settings.device.camera
    return (settings.object.brightness_photons_per_s * settings.timing.exposure_s * cam.qe
            / cam.gain_e_per_adu)


