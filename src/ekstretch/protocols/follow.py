"""Finding and following one object: the search frame, then a tracking ROI that follows it.

Shared by every protocol (trap, stretch, sort, the held calibration): ``observe(frame,
searching)`` either searches
the full search frame for the candidate nearest the stagnation point (then moves the camera ROI
onto it) or tracks it in the ROI (re-centring the ROI as it moves). The ROI moves are requests
(:meth:`Follower.take_roi`) that the protocol passes to the run engine in its command; the
engine applies them after the frame's voltages are written. Positions are µm relative to
the calibrated stagnation point in sensor coordinates, whatever the ROI. :class:`TrappedTest`
is the capture's decision they share: trapped when the running RMS of the position is small.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ekstretch.engine.commands import Observation
from ekstretch.engine.machine import Machine
from ekstretch.hardware.base import Frame
from ekstretch.tracking.roi import Roi, RoiPolicy, RoiTracker, TrackStatus
from ekstretch.tracking.search import Candidate, find_candidates


@dataclass
class Follower:
    """Search, then follow, one object.

    Args:
        sensor_shape: (height, width) of the camera's sensor, px.
        stagnation_px: calibrated stagnation point, sensor px (col, row), in the continuous
            convention of the camera model and the calibration (pixel (i, j) covers
            [i, i+1) × [j, j+1)). The tracker works in index coordinates (pixel centres at
            integers); the half-pixel shift is applied here, once.
        pixel_um: sample-plane pixel size, µm.
        search_px, roi_px: sides of the search frame and the tracking ROI, px.
        threshold: fixed threshold (ADU) or None (automatic per frame).
        neighborhood, min_density: clustering parameters.
        max_jump_um: tracker jump limit between frames, µm.
        exclude_band_um: search ignores |y| below this (None: off), µm.
        min_intensity: search screen on total intensity, ADU.
    """

    sensor_shape: tuple[int, int]
    stagnation_px: tuple[float, float]
    pixel_um: float
    search_px: int = 600
    roi_px: int = 128
    threshold: float | None = None
    neighborhood: int = 5
    min_density: int = 6
    max_jump_um: float = 8.0
    exclude_band_um: float | None = None
    min_intensity: float = 0.0
    last_candidates: list[Candidate] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.stagnation_index_px = (self.stagnation_px[0] - 0.5, self.stagnation_px[1] - 0.5)
        h, w = self.sensor_shape
        self.roi_request: tuple[int, int, int, int] | None = None
        search = RoiPolicy((h, w), (min(self.search_px, w), min(self.search_px, h)))
        self.roi_policy = RoiPolicy((h, w), (min(self.roi_px, w), min(self.roi_px, h)))
        self.tracker = RoiTracker(
            self.stagnation_index_px, self.pixel_um, self.threshold, self.neighborhood,
            self.min_density, max_jump_um=self.max_jump_um, policy=self.roi_policy,
        )
        self.search_roi: Roi = search.centred_on(*self.stagnation_index_px)

    def warmup(self) -> None:
        """Run search and tracking once on blank frames of the search and tracking ROI sizes
        (compiled kernels loaded and the per-size work arrays allocated before the loop: a
        first use on the control path costs 1 ms to seconds), then forget them."""
        import numpy as np

        img = np.zeros((64, 64), np.uint16)
        img[30:34, 20:44] = 500
        find_candidates(img, (32.0, 32.0), self.pixel_um, self.threshold)
        self.tracker.warmup(img.dtype)
        for w, h in (self.search_roi.as_tuple()[2:], self.roi_policy.size_px):
            blank = np.zeros((h, w), np.uint16)
            find_candidates(blank, (w / 2.0, h / 2.0), self.pixel_um, self.threshold)
        w, h = self.roi_policy.size_px
        self.tracker.reset((0.0, 0.0))
        self.tracker.update(np.zeros((h, w), np.uint16), (0, 0))
        self.tracker.reset()

    def to_search(self) -> None:
        """Forget the object and show the search frame."""
        self.tracker.reset()
        self.roi_request = self.search_roi.as_tuple()

    def take_roi(self) -> tuple[int, int, int, int] | None:
        """The ROI move requested since the last call (None: stay)."""
        r, self.roi_request = self.roi_request, None
        return r

    def observe(self, frame: Frame, searching: bool) -> Observation:
        """Search (status 'found'/'searching') or track (status of the tracker) this frame.

        In tracking, ``found`` is True for 'ok' and for 'lost_edge' (a cut-off cluster still
        steers the feedback); the caller counts losses from ``status``.
        """
        x0, y0, w, h = frame.roi
        if searching:
            if (w, h) != self.search_roi.as_tuple()[2:]:
                return Observation(False, status="roi_switch")
            st = (self.stagnation_index_px[0] - x0, self.stagnation_index_px[1] - y0)
            cands = find_candidates(
                frame.image, st, self.pixel_um, self.threshold,
                min_intensity=self.min_intensity, exclude_band_um=self.exclude_band_um,
            )
            self.last_candidates = cands
            passed = [c for c in cands if c.passed_intensity]
            if not passed:
                return Observation(False, status="searching")
            c = passed[0]
            self.tracker.reset((c.x_um, c.y_um))
            roi = self.roi_policy.centred_on(c.x_px + x0, c.y_px + y0)
            self.roi_request = roi.as_tuple()
            return Observation(True, c.x_um, c.y_um, math.nan, c.intensity, status="found",
                               measurement=c)
        res = self.tracker.update(frame.image, (x0, y0))
        m = res.measurement
        if res.next_roi is not None and res.next_roi != Roi(x0, y0, w, h):
            self.roi_request = res.next_roi.as_tuple()
        usable = res.status in (TrackStatus.OK, TrackStatus.LOST_EDGE)
        return Observation(usable, m.x_um, m.y_um, m.extension_x_um, m.intensity,
                           status=res.status.value, measurement=res, flags=res.flags.names)


class TrappedTest:
    """Trapped when the running RMS about the stagnation point (x = y = 0) of the last ``n``
    found positions is below ``rms_x_um`` in x and ``rms_y_um`` in y (µm; the compressional
    well is soft at low voltage, so y has its own, looser threshold)."""

    def __init__(self, n: int, rms_x_um: float, rms_y_um: float) -> None:
        self.rms_x_um, self.rms_y_um = rms_x_um, rms_y_um
        self.positions: deque[tuple[float, float]] = deque(maxlen=n)

    def clear(self) -> None:
        """Forget the positions (a new capture)."""
        self.positions.clear()

    def add(self, obs: Observation) -> tuple[float, float] | None:
        """Add this frame's position (if found); the running RMS (x, y) once trapped, else
        None."""
        if obs.found:
            self.positions.append((obs.x_um, obs.y_um))
        if len(self.positions) < (self.positions.maxlen or 0):
            return None
        rx, ry = np.sqrt(np.mean(np.square(self.positions), axis=0))
        if rx < self.rms_x_um and ry < self.rms_y_um:
            return float(rx), float(ry)
        return None


class FollowingMachine(Machine):
    """A protocol that finds and follows one object with a :class:`Follower` (``self.follower``):
    the follower's kernels are warmed up before the first frame and the run starts on its
    search frame."""

    follower: Follower

    def warmup(self) -> None:
        """Load the tracker's compiled kernels before the first frame."""
        self.follower.warmup()

    def initial_roi(self) -> tuple[int, int, int, int] | None:
        """The search frame."""
        return self.follower.take_roi()

    def after_write(self) -> None:
        """After each frame's write: what the tracker's next identity check reads is computed
        now (:meth:`~ekstretch.tracking.roi.RoiTracker.prepare`), not on the next frame's
        control path."""
        self.follower.tracker.prepare()
