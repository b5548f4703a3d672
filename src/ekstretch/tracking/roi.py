"""Tracking in a small region of interest (ROI) that follows the object over the sensor.

* :class:`Roi` — a rectangle ``(x0, y0, w, h)`` in sensor pixels (x = columns, y = rows).
* :class:`RoiPolicy` — pure geometry: the ROI centred on a position, clipped to the sensor,
  and re-centred only when the object drifts more than ``recenter_fraction`` of the half
  width (or half height) away from the ROI centre.
* :class:`RoiTracker` — per-frame tracking of the ROI image with loss detection. Positions are
  always µm relative to the stagnation point given in *sensor* pixels, so moving the ROI does
  not move the coordinate frame.

Loss is reported in :attr:`TrackResult.status`, never raised:

``ok``          object found, inside the ROI, no jump;
``lost_empty``  no eligible cluster (no object);
``lost_edge``   the cluster touches the ROI border (object cut off or leaving);
``lost_jump``   the centroid moved more than ``max_jump_um`` from the last good position.

After a loss the tracker keeps the last good position: the next frame's cluster search starts
there and the jump test is against it; :meth:`RoiTracker.reset` forgets it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from ekstretch.tracking.cluster import (
    DEFAULT_MAX_START_TRIES,
    DEFAULT_MIN_DENSITY,
    DEFAULT_NEIGHBORHOOD,
    check_cluster_params,
    check_frame,
    check_start,
)
from ekstretch.tracking.measure import Measurement, track_frame
from ekstretch.tracking.threshold import DEFAULT_K_SIGMA, resolve_threshold

__all__ = ["Roi", "RoiPolicy", "RoiTracker", "TrackResult", "TrackStatus"]


@dataclass(frozen=True, slots=True)
class Roi:
    """Rectangle in sensor pixels: origin ``(x0, y0)`` (column, row) and size ``w × h``."""

    x0: int
    y0: int
    w: int
    h: int

    def __post_init__(self) -> None:
        for name in ("x0", "y0", "w", "h"):
            if not isinstance(getattr(self, name), int | np.integer):
                raise TypeError(f"Roi.{name} must be an integer (px), got {getattr(self, name)!r}")
        if self.w < 1 or self.h < 1:
            raise ValueError(f"Roi size must be positive, got w={self.w}, h={self.h}")

    @property
    def origin(self) -> tuple[int, int]:
        """``(x0, y0)``, sensor px."""
        return (int(self.x0), int(self.y0))

    @property
    def center_px(self) -> tuple[float, float]:
        """Centre ``(x_px, y_px)`` in sensor px (pixel-centre convention)."""
        return (self.x0 + (self.w - 1) / 2.0, self.y0 + (self.h - 1) / 2.0)

    def as_tuple(self) -> tuple[int, int, int, int]:
        """``(x0, y0, w, h)``, sensor px."""
        return (int(self.x0), int(self.y0), int(self.w), int(self.h))

    def check_inside(self, sensor_shape: tuple[int, int]) -> None:
        """Raise ValueError unless the ROI lies inside a sensor of ``(rows, cols)``."""
        ny, nx = sensor_shape
        if self.x0 < 0 or self.y0 < 0 or self.x0 + self.w > nx or self.y0 + self.h > ny:
            raise ValueError(
                f"ROI (x0={self.x0}, y0={self.y0}, w={self.w}, h={self.h}) lies outside the "
                f"frame of {nx} x {ny} px (cols x rows)"
            )

    def crop(self, frame: np.ndarray) -> np.ndarray:
        """View of ``frame[y0:y0+h, x0:x0+w]``; ValueError if the ROI is not inside it."""
        frame = check_frame(frame)
        self.check_inside(frame.shape)
        return frame[self.y0 : self.y0 + self.h, self.x0 : self.x0 + self.w]


@dataclass(frozen=True, slots=True)
class RoiPolicy:
    """Where the tracking ROI goes on the sensor (pure geometry).

    Attributes:
        sensor_shape: sensor size ``(rows, cols)``, px.
        size_px: ROI size ``(w, h)``, px; must fit inside the sensor.
        recenter_fraction: re-centre when the object is more than this fraction of the ROI
            half width (x) or half height (y) away from the ROI centre; 0 re-centres on every
            move of more than half a pixel's rounding.
    """

    sensor_shape: tuple[int, int]
    size_px: tuple[int, int]
    recenter_fraction: float = 0.25

    def __post_init__(self) -> None:
        ny, nx = self.sensor_shape
        w, h = self.size_px
        if min(ny, nx) < 1:
            raise ValueError(f"sensor_shape must be positive (rows, cols), got {self.sensor_shape}")
        if not (1 <= w <= nx and 1 <= h <= ny):
            raise ValueError(
                f"ROI size {w} x {h} px must be positive and fit the sensor of {nx} x {ny} px"
            )
        if not 0.0 <= self.recenter_fraction <= 1.0:
            raise ValueError(f"recenter_fraction must be in [0, 1], got {self.recenter_fraction}")

    def centred_on(self, x_px: float, y_px: float) -> Roi:
        """The ROI centred (as nearly as whole pixels allow) on ``(x_px, y_px)``, clipped."""
        x_px, y_px = check_start((x_px, y_px), "position")
        ny, nx = self.sensor_shape
        w, h = self.size_px
        x0 = min(max(int(round(x_px - (w - 1) / 2.0)), 0), nx - w)
        y0 = min(max(int(round(y_px - (h - 1) / 2.0)), 0), ny - h)
        return Roi(x0, y0, int(w), int(h))

    def update(self, current: Roi, x_px: float, y_px: float) -> Roi:
        """Next ROI: ``current`` unless the object (sensor px) is too far off centre.

        A non-finite position (object lost) keeps ``current``.
        """
        if not (math.isfinite(x_px) and math.isfinite(y_px)):
            return current
        cx, cy = current.center_px
        fx = abs(x_px - cx) / max(current.w / 2.0, 0.5)
        fy = abs(y_px - cy) / max(current.h / 2.0, 0.5)
        if fx > self.recenter_fraction or fy > self.recenter_fraction:
            return self.centred_on(x_px, y_px)
        return current


class TrackStatus(StrEnum):
    """Outcome of one tracked frame."""

    OK = "ok"
    LOST_EMPTY = "lost_empty"
    LOST_EDGE = "lost_edge"
    LOST_JUMP = "lost_jump"


@dataclass(frozen=True, slots=True)
class TrackResult:
    """Result of :meth:`RoiTracker.update`.

    Attributes:
        status: see :class:`TrackStatus`.
        measurement: the measurement, positions in µm relative to the stagnation point and
            ``x_px, y_px, bbox`` in *sensor* pixels (also filled for ``lost_edge`` and
            ``lost_jump``, so the caller can inspect what was seen).
        jump_um: distance from the last good position, µm (NaN if none).
        roi: the ROI this frame came from (sensor px).
        next_roi: where to put the ROI for the next frame (None without a :class:`RoiPolicy`).
    """

    status: TrackStatus
    measurement: Measurement
    jump_um: float
    roi: Roi
    next_roi: Roi | None

    @property
    def ok(self) -> bool:
        """True if the object was tracked in this frame."""
        return self.status is TrackStatus.OK


class RoiTracker:
    """Follow one object through ROI frames, reporting loss (stateful; one per object).

    Args:
        stagnation_px: stagnation point ``(x_px, y_px)`` in sensor pixels.
        pixel_um: pixel size in the sample plane, µm.
        threshold: fixed brightness threshold, ADU; None for the automatic threshold of each
            ROI frame (median + ``k_sigma``·robust sigma).
        neighborhood, min_density: clustering parameters (see ``cluster``).
        max_jump_um: largest accepted move between consecutive good frames, µm (None: off).
        k_sigma: automatic-threshold factor.
        background: fixed background, ADU (None: estimated per frame).
        max_start_tries, max_start_radius_px: start-pixel search bounds (see ``cluster``).
        policy: ROI geometry; when given, :attr:`TrackResult.next_roi` is filled and every
            ROI must lie inside ``policy.sensor_shape``.
    """

    def __init__(
        self,
        stagnation_px: tuple[float, float],
        pixel_um: float,
        threshold: float | None = None,
        neighborhood: int = DEFAULT_NEIGHBORHOOD,
        min_density: int = DEFAULT_MIN_DENSITY,
        max_jump_um: float | None = 2.0,
        *,
        k_sigma: float = DEFAULT_K_SIGMA,
        background: float | None = None,
        max_start_tries: int = DEFAULT_MAX_START_TRIES,
        max_start_radius_px: float | None = None,
        policy: RoiPolicy | None = None,
    ) -> None:
        self.stagnation_px = check_start(stagnation_px, "stagnation_px")
        if not (math.isfinite(pixel_um) and pixel_um > 0):
            raise ValueError(f"pixel_um must be a finite number > 0 (µm), got {pixel_um!r}")
        if max_jump_um is not None and not max_jump_um > 0:
            raise ValueError(f"max_jump_um must be > 0 or None, got {max_jump_um!r}")
        check_cluster_params(neighborhood, min_density, max_start_tries, max_start_radius_px)
        self.pixel_um = float(pixel_um)
        self.threshold = threshold
        self.neighborhood = neighborhood
        self.min_density = min_density
        self.max_jump_um = max_jump_um
        self.k_sigma = k_sigma
        self.background = background
        self.max_start_tries = max_start_tries
        self.max_start_radius_px = max_start_radius_px
        self.policy = policy
        self._last_px: tuple[float, float] | None = None

    @property
    def last_position_um(self) -> tuple[float, float] | None:
        """Last good position ``(x_um, y_um)`` relative to the stagnation point, or None."""
        if self._last_px is None:
            return None
        xs, ys = self.stagnation_px
        return ((self._last_px[0] - xs) * self.pixel_um, (self._last_px[1] - ys) * self.pixel_um)

    def reset(self, position_um: tuple[float, float] | None = None) -> None:
        """Forget the last position, or set it to ``position_um`` (rel. stagnation point)."""
        if position_um is None:
            self._last_px = None
            return
        x_um, y_um = check_start(position_um, "position_um")
        xs, ys = self.stagnation_px
        self._last_px = (xs + x_um / self.pixel_um, ys + y_um / self.pixel_um)

    def update(self, frame_roi: np.ndarray, roi_origin: tuple[int, int]) -> TrackResult:
        """Track one ROI frame whose top-left pixel is sensor pixel ``roi_origin = (x0, y0)``.

        Raises:
            TypeError, ValueError: for a bad frame, a non-integer origin, or (with a policy)
                an ROI outside the sensor.
        """
        frame_roi = check_frame(frame_roi, "frame_roi")
        try:
            x0, y0 = roi_origin
        except (TypeError, ValueError):
            raise ValueError(f"roi_origin must be (x0, y0) in px, got {roi_origin!r}") from None
        roi = Roi(x0, y0, frame_roi.shape[1], frame_roi.shape[0])
        if self.policy is not None:
            roi.check_inside(self.policy.sensor_shape)
        xs, ys = self.stagnation_px
        start = (xs, ys) if self._last_px is None else self._last_px
        threshold = resolve_threshold(frame_roi, self.threshold, self.k_sigma)
        m = track_frame(
            frame_roi,
            (xs - x0, ys - y0),
            self.pixel_um,
            threshold,
            self.neighborhood,
            self.min_density,
            start_px=(start[0] - x0, start[1] - y0),
            background=self.background,
            max_start_tries=self.max_start_tries,
            max_start_radius_px=self.max_start_radius_px,
        )
        jump_um = math.nan
        if not m.found:
            status = TrackStatus.LOST_EMPTY
        else:
            bx, by, bw, bh = m.bbox
            m = dataclasses.replace(
                m, x_px=m.x_px + x0, y_px=m.y_px + y0, bbox=(bx + x0, by + y0, bw, bh)
            )
            if self._last_px is not None:
                jump_um = math.hypot(m.x_px - self._last_px[0], m.y_px - self._last_px[1])
                jump_um *= self.pixel_um
            if m.touches_edge:
                status = TrackStatus.LOST_EDGE
            elif self.max_jump_um is not None and jump_um > self.max_jump_um:
                status = TrackStatus.LOST_JUMP
            else:
                status = TrackStatus.OK
                self._last_px = (m.x_px, m.y_px)
        next_roi = None
        if self.policy is not None:
            if status is TrackStatus.OK:
                next_roi = self.policy.update(roi, m.x_px, m.y_px)
            else:
                next_roi = roi
        return TrackResult(status, m, jump_um, roi, next_roi)
