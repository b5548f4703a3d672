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
``lost_jump``   the centroid moved more than ``max_jump_um`` from the last good position, or
                the identity check found a different object away from it (``jumped``) and
                none was found at the last position;
``lost_merged`` the cluster merged with other objects (``merged``) and could not be shrunk
                back to the tracked object.

Each frame :class:`RoiTracker` uses the *local* background and noise (an annulus around the
last good bounding box, or the ROI's border before the first good frame) and, by default, the
smoothed detection image (see :func:`ekstretch.tracking.measure.track_frame_local`).

**Identity check.** Once ``MIN_HISTORY`` clean good frames are known, each cluster is compared
with the medians of the last ``history_frames`` clean good frames (pixel count, intensity,
bounding-box width and height):

* ``merged``: intensity > ``merge_intensity_factor`` × reference (and more than
  ``MERGE_SPREADS`` robust spreads of the history's intensities above it) **and** (pixel count
  or the larger of the width/height ratios) > ``merge_size_factor`` × reference. A molecule that
  stretches grows in size but not in intensity, so it is not flagged; a cluster that took in
  a neighbour grows in both.
* ``jumped``: the centroid lies outside the last good bounding box grown by
  ``max(jump_margin_px, 4 × rms frame-to-frame step)``.

Recovery (``recover=True``, for live runs): the frame is re-clustered from the last good
centroid inside the *footprint* of the last clean cluster (its pixels, grown by ``max(1, ⌈2
× rms step⌉)`` px; pixels outside are set to the background), at the frame's threshold and
then at thresholds raised to ``background + f · (threshold − background)``, f = 2, 4, 8. The
first cluster that is consistent with the history (not merged, at least half of the
reference intensity and pixel count, centroid within the margin of the last bounding box) is
reported, flagged ``recovered`` (status ``ok``; it steers the feedback). Otherwise the status
is ``lost_merged`` / ``lost_jump`` and the last good position is kept.
Flagged frames (recovered or not) do not enter the history, so the reference does not drift
towards the crowd.

After a loss the tracker keeps the last good position: the next frame's cluster search starts
there and the jump test is against it; :meth:`RoiTracker.reset` forgets it.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections import deque
from dataclasses import dataclass
from enum import IntFlag, StrEnum

import numpy as np
from scipy import ndimage

from ekstretch.tracking.cluster import (
    DEFAULT_MAX_START_TRIES,
    DEFAULT_MIN_DENSITY,
    DEFAULT_NEIGHBORHOOD,
    check_cluster_params,
    check_frame,
    check_start,
    workspace_for,
)
from ekstretch.tracking.measure import Measurement, run_local, track_frame_local
from ekstretch.tracking.threshold import (
    DEFAULT_ANNULUS_GAP_PX,
    DEFAULT_ANNULUS_WIDTH_PX,
    DEFAULT_BORDER_PX,
    DEFAULT_DETECT_K_SIGMA,
    DEFAULT_K_SIGMA,
)

__all__ = [
    "MIN_HISTORY",
    "Roi",
    "RoiPolicy",
    "RoiTracker",
    "TrackFlags",
    "TrackResult",
    "TrackStatus",
]

MIN_HISTORY = 3
"""Clean good frames needed before the identity check runs."""

RECOVER_MIN_FRACTION = 0.5
"""A recovered cluster holds at least this fraction of the reference intensity and pixels."""

MERGE_SPREADS = 5.0
"""``merged`` also needs the intensity above the reference by this many robust spreads of the
history's intensities (noisy faint objects)."""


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
    LOST_MERGED = "lost_merged"


class TrackFlags(IntFlag):
    """Identity-check flags of one frame (combinable)."""

    NONE = 0
    MERGED = 1  #: the cluster took in other objects (intensity and size above the history)
    JUMPED = 2  #: the cluster lay away from the last good position
    RECOVERED = 4  #: re-clustered around the last good position; the measurement is that one

    @property
    def names(self) -> str:
        """``"merged|recovered"`` style text ("" for none), for tables and JSON."""
        if not self:
            return ""
        return "|".join(f.name.lower() for f in TrackFlags if f and f in self)  # type: ignore[union-attr]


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
        flags: identity-check flags (:class:`TrackFlags`); ``NONE`` before the history is
            known or when the check is off.
        intensity_ratio, n_pixels_ratio: the first cluster's intensity and pixel count over
            the history's medians (NaN without a history or object).
    """

    status: TrackStatus
    measurement: Measurement
    jump_um: float
    roi: Roi
    next_roi: Roi | None
    flags: TrackFlags = TrackFlags.NONE
    intensity_ratio: float = math.nan
    n_pixels_ratio: float = math.nan

    @property
    def ok(self) -> bool:
        """True if the object was tracked in this frame."""
        return self.status is TrackStatus.OK

    @property
    def merged(self) -> bool:
        """True if the first cluster of this frame was flagged ``merged``."""
        return bool(self.flags & TrackFlags.MERGED)

    @property
    def jumped(self) -> bool:
        """True if the first cluster of this frame was flagged ``jumped``."""
        return bool(self.flags & TrackFlags.JUMPED)

    @property
    def recovered(self) -> bool:
        """True if the reported measurement comes from the recovery re-clustering."""
        return bool(self.flags & TrackFlags.RECOVERED)


class RoiTracker:
    """Follow one object through ROI frames, reporting loss (stateful; one per object).

    Args:
        stagnation_px: stagnation point ``(x_px, y_px)`` in sensor pixels.
        pixel_um: pixel size in the sample plane, µm.
        threshold: fixed brightness threshold, ADU; None for the automatic threshold of each
            ROI frame (local median + ``k_sigma`` · local robust sigma of the detection image).
        neighborhood, min_density: clustering parameters (see ``cluster``).
        max_jump_um: largest accepted move between consecutive good frames, µm (None: off).
        k_sigma: automatic-threshold factor (default ``DEFAULT_DETECT_K_SIGMA`` with the
            prefilter, ``DEFAULT_K_SIGMA`` without).
        background: fixed background, ADU (None: the local background of each frame).
        max_start_tries, max_start_radius_px: start-pixel search bounds (see ``cluster``).
        policy: ROI geometry; when given, :attr:`TrackResult.next_roi` is filled and every
            ROI must lie inside ``policy.sensor_shape``.
        prefilter: cluster the 3×3-smoothed detection image (True) or the raw frame (False,
            the paper's binary image); None: True for the automatic threshold, False for a
            fixed one.
        identity_check: flag ``merged``/``jumped`` clusters (module docstring).
        recover: on a flag, re-cluster around the last good position (module docstring).
        history_frames: clean good frames in the running reference.
        merge_intensity_factor, merge_size_factor: ``merged`` thresholds (ratios to the
            reference).
        jump_margin_px: smallest margin around the last bounding box for ``jumped``, px.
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
        k_sigma: float | None = None,
        background: float | None = None,
        max_start_tries: int = DEFAULT_MAX_START_TRIES,
        max_start_radius_px: float | None = None,
        policy: RoiPolicy | None = None,
        prefilter: bool | None = None,
        identity_check: bool = True,
        recover: bool = True,
        history_frames: int = 20,
        merge_intensity_factor: float = 1.5,
        merge_size_factor: float = 1.3,
        jump_margin_px: float = 3.0,
    ) -> None:
        self.stagnation_px = check_start(stagnation_px, "stagnation_px")
        if not (math.isfinite(pixel_um) and pixel_um > 0):
            raise ValueError(f"pixel_um must be a finite number > 0 (µm), got {pixel_um!r}")
        if max_jump_um is not None and not max_jump_um > 0:
            raise ValueError(f"max_jump_um must be > 0 or None, got {max_jump_um!r}")
        self._half, self._max_r2 = check_cluster_params(neighborhood, min_density,
                                                        max_start_tries, max_start_radius_px)
        if threshold is not None and math.isnan(float(threshold)):
            raise ValueError("threshold must be a number (ADU), got NaN")
        if background is not None and not math.isfinite(float(background)):
            raise ValueError(f"background must be finite (ADU), got {background!r}")
        if not (isinstance(history_frames, int) and history_frames >= MIN_HISTORY):
            raise ValueError(f"history_frames must be an integer >= {MIN_HISTORY}, got "
                             f"{history_frames!r}")
        for name, v in (("merge_intensity_factor", merge_intensity_factor),
                        ("merge_size_factor", merge_size_factor)):
            if not (math.isfinite(v) and v > 1.0):
                raise ValueError(f"{name} must be a finite number > 1, got {v!r}")
        if not (math.isfinite(jump_margin_px) and jump_margin_px >= 0):
            raise ValueError(f"jump_margin_px must be >= 0 (px), got {jump_margin_px!r}")
        self.pixel_um = float(pixel_um)
        self.threshold = threshold
        self.neighborhood = neighborhood
        self.min_density = min_density
        self.max_jump_um = max_jump_um
        self.prefilter = (threshold is None) if prefilter is None else bool(prefilter)
        if k_sigma is None:
            k_sigma = DEFAULT_DETECT_K_SIGMA if self.prefilter else DEFAULT_K_SIGMA
        if not (math.isfinite(k_sigma) and k_sigma >= 0):
            raise ValueError(f"k_sigma must be a finite number >= 0, got {k_sigma!r}")
        self.k_sigma = float(k_sigma)
        self.background = background
        self.max_start_tries = max_start_tries
        self.max_start_radius_px = max_start_radius_px
        self.policy = policy
        self.identity_check = identity_check
        self.recover = recover
        self.history_frames = history_frames
        self.merge_intensity_factor = float(merge_intensity_factor)
        self.merge_size_factor = float(merge_size_factor)
        self.jump_margin_px = float(jump_margin_px)
        self._last_px: tuple[float, float] | None = None
        self._last_box: tuple[int, int, int, int] | None = None  # sensor px
        self._history: deque[tuple[int, float, int, int]] = deque(maxlen=history_frames)
        self._steps: deque[float] = deque(maxlen=history_frames)
        # last clean cluster: its flat pixel indices, that frame's origin and width
        self._footprint: tuple[np.ndarray, tuple[int, int], int] | None = None
        self._ref: tuple[float, float, float, float, float] | None = None
        self._rms: float | None = None

    @property
    def last_position_um(self) -> tuple[float, float] | None:
        """Last good position ``(x_um, y_um)`` relative to the stagnation point, or None."""
        if self._last_px is None:
            return None
        xs, ys = self.stagnation_px
        return ((self._last_px[0] - xs) * self.pixel_um, (self._last_px[1] - ys) * self.pixel_um)

    @property
    def history_size(self) -> int:
        """Number of clean good frames in the identity reference."""
        return len(self._history)

    def reset(self, position_um: tuple[float, float] | None = None) -> None:
        """Forget the object (position, box, history), or start again at ``position_um``
        (rel. stagnation point) with an empty history."""
        self._last_box = None
        self._footprint = None
        self._ref = None
        self._rms = None
        self._history.clear()
        self._steps.clear()
        if position_um is None:
            self._last_px = None
            return
        x_um, y_um = check_start(position_um, "position_um")
        xs, ys = self.stagnation_px
        self._last_px = (xs + x_um / self.pixel_um, ys + y_um / self.pixel_um)

    def warmup(self, dtype: np.dtype | type = np.uint16) -> None:
        """Load (or compile) every kernel signature :meth:`update` can use, for camera frames
        of ``dtype`` and the float32 crops of the recovery, before a live loop starts (a
        first use on the control path costs milliseconds to seconds); the tracker's state
        is left as it was reset to."""
        img = np.zeros((64, 64), dtype)
        img[30:34, 20:44] = 100
        for frame in (img, img.astype(np.float32)):
            for threshold, background in ((self.threshold, self.background), (50.0, 0.0)):
                track_frame_local(
                    frame, (32.0, 32.0), self.pixel_um, threshold, self.neighborhood,
                    self.min_density, k_sigma=self.k_sigma, prefilter=self.prefilter,
                    box=(20, 30, 24, 4), start_px=(32.0, 32.0), background=background)
        self.reset((0.0, 0.0))
        self.update(img, (0, 0))
        self.reset()

    # -- helpers ---------------------------------------------------------------------------

    def _reference(self) -> tuple[float, float, float, float, float]:
        """Medians of (pixel count, intensity, width, height) over the history, and the
        intensity's robust spread (1.4826·MAD)."""
        if self._ref is None:  # cached until the history changes (≤ 20 values: plain Python)
            cols = list(zip(*self._history, strict=True))
            n, intensity, w, hh = (statistics.median(c) for c in cols)
            spread = 1.4826 * statistics.median(abs(v - intensity) for v in cols[1])
            self._ref = (float(n), float(intensity), float(w), float(hh), float(spread))
        return self._ref

    def _rms_step_px(self) -> float:
        if self._rms is None:  # cached until a step is added
            steps = self._steps
            self._rms = math.sqrt(sum(v * v for v in steps) / len(steps)) if steps else 0.0
        return self._rms

    def prepare(self) -> None:
        """Compute now what the next :meth:`update`'s identity check reads (the history's
        medians, the rms step; cached until the history changes), so that it is not computed
        on the next frame's control path (the protocols call this after a frame's write)."""
        if self.identity_check and len(self._history) >= MIN_HISTORY:
            self._reference()
            self._rms_step_px()

    def _margin_px(self) -> float:
        return max(self.jump_margin_px, 4.0 * self._rms_step_px())

    def _is_merged(self, m: Measurement, ref: tuple[float, ...]) -> bool:
        n_ref, i_ref, w_ref, h_ref, i_spread = ref
        limit = max(self.merge_intensity_factor * i_ref, i_ref + MERGE_SPREADS * i_spread)
        if not (i_ref > 0 and m.intensity > limit):
            return False
        _, _, bw, bh = m.bbox
        size = max(m.n_pixels / max(n_ref, 1.0), bw / max(w_ref, 1.0), bh / max(h_ref, 1.0))
        return size > self.merge_size_factor

    def _outside_last_box(self, x_px: float, y_px: float, margin: float) -> bool:
        if self._last_box is None:
            return False
        bx, by, bw, bh = self._last_box
        return not (bx - margin - 0.5 <= x_px <= bx + bw - 0.5 + margin
                    and by - margin - 0.5 <= y_px <= by + bh - 0.5 + margin)

    def _measure(
        self, frame: np.ndarray, origin: tuple[int, int], start_px: tuple[float, float],
        box: tuple[int, int, int, int] | None, threshold: float | None,
        background: float | None,
    ) -> tuple[Measurement, np.ndarray]:
        """Measure ``frame`` whose pixel (0, 0) is sensor pixel ``origin``; positions and box
        of the result in sensor px, and the cluster's flat pixel indices in ``frame``."""
        x0, y0 = origin
        xs, ys = self.stagnation_px
        if box is None:
            has_box, r0, r1, c0, c1 = False, 0, 0, 0, 0
        else:
            bx, by, bw, bh = box
            has_box, r0, r1, c0, c1 = True, by - y0, by - y0 + bh - 1, bx - x0, bx - x0 + bw - 1
        ws = workspace_for(frame.shape)
        # the settings were validated once, in __init__ (track_frame_local checks them each call)
        m = run_local(
            frame, xs - x0, ys - y0, start_px[0] - x0, start_px[1] - y0, self.pixel_um,
            math.nan if threshold is None else float(threshold), self.k_sigma,
            math.nan if background is None else float(background), self.prefilter, has_box,
            r0, r1, c0, c1, DEFAULT_ANNULUS_GAP_PX, DEFAULT_ANNULUS_WIDTH_PX, DEFAULT_BORDER_PX,
            self._half, int(self.min_density), int(self.max_start_tries), self._max_r2, ws, x0,
            y0,
        )
        return m, ws.out[: m.n_pixels]

    def _consistent(self, m: Measurement, ref: tuple[float, ...], margin: float) -> bool:
        """A recovered cluster must be near the last position, not merged, and hold at least
        ``RECOVER_MIN_FRACTION`` of the reference intensity and pixel count (not a noise
        blob where the object was)."""
        return (m.found and not self._is_merged(m, ref)
                and m.intensity >= RECOVER_MIN_FRACTION * ref[1]
                and m.n_pixels >= RECOVER_MIN_FRACTION * ref[0]
                and not self._outside_last_box(m.x_px, m.y_px, margin))

    def _recover(
        self, frame_roi: np.ndarray, roi: Roi, first: Measurement,
        ref: tuple[float, ...], margin: float,
    ) -> Measurement | None:
        """Re-cluster inside the last clean cluster's footprint grown by ``margin`` (module
        docstring); None if no consistent cluster is found."""
        if self._footprint is None or self._last_px is None:
            return None
        d = max(1, int(math.ceil(2.0 * self._rms_step_px())))
        flat, (fx0, fy0), fnx = self._footprint
        rows, cols = np.divmod(flat, fnx)
        rows += fy0
        cols += fx0
        r0 = max(int(rows.min()) - d, roi.y0)
        r1 = min(int(rows.max()) + d, roi.y0 + roi.h - 1)
        c0 = max(int(cols.min()) - d, roi.x0)
        c1 = min(int(cols.max()) + d, roi.x0 + roi.w - 1)
        if c1 - c0 < 2 or r1 - r0 < 2:
            return None
        bg = first.background
        step = first.threshold - bg
        if not (math.isfinite(step) and step > 0 and math.isfinite(bg)):
            return None
        mask = np.zeros((r1 - r0 + 1, c1 - c0 + 1), dtype=bool)
        keep = (rows >= r0) & (rows <= r1) & (cols >= c0) & (cols <= c1)
        mask[rows[keep] - r0, cols[keep] - c0] = True
        mask = ndimage.binary_dilation(mask, np.ones((3, 3), dtype=bool), iterations=d)
        crop = frame_roi[r0 - roi.y0 : r1 - roi.y0 + 1, c0 - roi.x0 : c1 - roi.x0 + 1]
        crop = crop.astype(np.float32)
        crop[~mask] = bg  # outside the footprint: background, never bright
        for factor in (1.0, 2.0, 4.0, 8.0):
            m, _ = self._measure(crop, (c0, r0), self._last_px, None, bg + factor * step, bg)
            if not m.found:
                return None  # raising the threshold further cannot bring the object back
            if self._consistent(m, ref, margin):
                ny, nx = frame_roi.shape
                bx, by, bw, bh = m.bbox
                edge = (bx == roi.x0 or by == roi.y0 or bx + bw == roi.x0 + nx
                        or by + bh == roi.y0 + ny)
                return dataclasses.replace(m, touches_edge=edge)
        return None

    # -- the per-frame step ----------------------------------------------------------------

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
        start = self.stagnation_px if self._last_px is None else self._last_px
        box = self._last_box
        if box is not None:  # the annulus is only used while the box overlaps this ROI
            bx, by, bw, bh = box
            if bx + bw <= x0 or by + bh <= y0 or bx >= x0 + roi.w or by >= y0 + roi.h:
                box = None
        m, pixels = self._measure(frame_roi, (x0, y0), start, box, self.threshold,
                                  self.background)
        flags = TrackFlags.NONE
        i_ratio = n_ratio = math.nan
        checked = (self.identity_check and m.found and self._last_px is not None
                   and len(self._history) >= MIN_HISTORY)
        if checked:
            ref = self._reference()
            i_ratio = m.intensity / ref[1] if ref[1] > 0 else math.nan
            n_ratio = m.n_pixels / ref[0] if ref[0] > 0 else math.nan
            margin = self._margin_px()
            if self._is_merged(m, ref):
                flags |= TrackFlags.MERGED
            if self._outside_last_box(m.x_px, m.y_px, margin):
                flags |= TrackFlags.JUMPED
            if flags and self.recover:
                rec = self._recover(frame_roi, roi, m, ref, margin)
                if rec is not None:
                    m = rec
                    flags |= TrackFlags.RECOVERED
        jump_um = math.nan
        if not m.found:
            status = TrackStatus.LOST_EMPTY
        else:
            if self._last_px is not None:
                jump_um = math.hypot(m.x_px - self._last_px[0], m.y_px - self._last_px[1])
                jump_um *= self.pixel_um
            if flags and not flags & TrackFlags.RECOVERED:
                status = (TrackStatus.LOST_MERGED if flags & TrackFlags.MERGED
                          else TrackStatus.LOST_JUMP)
            elif m.touches_edge:
                status = TrackStatus.LOST_EDGE
            elif self.max_jump_um is not None and jump_um > self.max_jump_um:
                status = TrackStatus.LOST_JUMP
            else:
                status = TrackStatus.OK
                if self._last_px is not None and math.isfinite(jump_um):
                    self._steps.append(jump_um / self.pixel_um)
                    self._rms = None
                self._last_px = (m.x_px, m.y_px)
                if not flags:
                    self._last_box = m.bbox
                    self._history.append((m.n_pixels, m.intensity, m.bbox[2], m.bbox[3]))
                    self._ref = None
                    if self.identity_check and self.recover:
                        # flat indices in this ROI frame (converted only when recovering)
                        self._footprint = (pixels.copy(), (x0, y0), frame_roi.shape[1])
        next_roi = None
        if self.policy is not None:
            if status is TrackStatus.OK:
                next_roi = self.policy.update(roi, m.x_px, m.y_px)
            else:
                next_roi = roi
        return TrackResult(status, m, jump_um, roi, next_roi, flags, i_ratio, n_ratio)
