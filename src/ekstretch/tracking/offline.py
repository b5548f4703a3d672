"""Offline tracking of a recorded stack (T, rows, cols) into a table, one row per frame.

Uses the live tracker, :class:`ekstretch.tracking.roi.RoiTracker`, with its defaults (local
background, smoothed detection image and automatic threshold, identity check with recovery)
on each full frame, without a jump limit. It follows one object: the first frame's cluster
search starts at the stagnation point; after a good frame the next search starts at that
frame's centroid (so a molecule drifting away from the stagnation point is followed); after a
frame without object the search starts again at the last good centroid (or the stagnation
point if none yet).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np
import pandas as pd

from ekstretch.tracking.cluster import (
    DEFAULT_MAX_START_TRIES,
    DEFAULT_MIN_DENSITY,
    DEFAULT_NEIGHBORHOOD,
    check_cluster_params,
    check_start,
)
from ekstretch.tracking.roi import RoiTracker, TrackFlags, TrackStatus
from ekstretch.tracking.stack_io import finite_frames

__all__ = ["TRACK_COLUMNS", "track_stack"]

TRACK_COLUMNS = (
    "frame",
    "t_s",
    "found",
    "x_um",
    "y_um",
    "extension_x_um",
    "extension_y_um",
    "intensity",
    "n_pixels",
    "angle_rad",
    "length_major_um",
    "threshold",
    "background",
    "status",
    "track_flags",
    "merged",
    "jumped",
    "recovered",
    "noise_sigma",
)
"""Columns of the table returned by :func:`track_stack` (in this order)."""


def track_stack(
    stack: np.ndarray,
    pixel_um: float,
    frame_s: float,
    stagnation_px: tuple[float, float] | None = None,
    threshold: float | None = None,
    neighborhood: int = DEFAULT_NEIGHBORHOOD,
    min_density: int = DEFAULT_MIN_DENSITY,
    *,
    k_sigma: float | None = None,
    max_start_tries: int = DEFAULT_MAX_START_TRIES,
    max_start_radius_px: float | None = None,
    prefilter: bool | None = None,
    identity_check: bool = True,
    recover: bool = True,
    progress: Callable[[Iterable[int]], Iterable[int]] | None = None,
) -> pd.DataFrame:
    """Track the object through every frame of ``stack``.

    Args:
        stack: image stack ``(T, rows, cols)`` (a 2-D frame is treated as ``T = 1``), ADU.
        pixel_um: pixel size in the sample plane, µm.
        frame_s: frame interval, s (``t_s = frame * frame_s``).
        stagnation_px: stagnation point ``(x_px, y_px)``; default the image centre
            ``((cols - 1) / 2, (rows - 1) / 2)``.
        threshold: fixed threshold, ADU; None for the automatic (local) threshold of each
            frame.
        neighborhood, min_density: clustering parameters.
        k_sigma: automatic-threshold factor (None: the :class:`RoiTracker` default).
        max_start_tries, max_start_radius_px: start-pixel search bounds.
        prefilter, identity_check, recover: as for :class:`RoiTracker`.
        progress: optional wrapper of the frame iterator (e.g. ``tqdm``).

    Returns:
        DataFrame with :data:`TRACK_COLUMNS`. ``found`` is True for status ``ok`` (including
        recovered frames) and ``lost_edge`` (cut by the frame border); other rows have NaN
        positions/extensions and ``n_pixels = 0``. ``status`` is the tracker's status,
        ``track_flags`` its flags as text (``"merged|recovered"``, "" for none) and
        ``merged``/``jumped``/``recovered`` the same as booleans. Frames with non-finite pixels
        (NaN, ±inf) are not tracked (status ``nonfinite``, NaN threshold and background).

    Raises:
        TypeError, ValueError: for a bad stack or parameters, or a stack without any finite
            frame.
    """
    if not isinstance(stack, np.ndarray):
        raise TypeError(f"stack must be a numpy.ndarray, got {type(stack).__name__}")
    if stack.ndim == 2:
        stack = stack[np.newaxis]
    if stack.ndim != 3:
        raise ValueError(f"stack must be 3-D (frames, rows, cols), got shape {stack.shape}")
    if stack.dtype.kind not in "uif":
        raise TypeError(f"stack must have an integer or floating dtype, got {stack.dtype}")
    if not stack.dtype.isnative:
        stack = stack.astype(stack.dtype.newbyteorder("="))
    if not (math.isfinite(frame_s) and frame_s > 0):
        raise ValueError(f"frame_s must be a finite number > 0 (s), got {frame_s!r}")
    _, ny, nx = stack.shape
    if stagnation_px is None:
        stagnation_px = ((nx - 1) / 2.0, (ny - 1) / 2.0)
    stagnation_px = check_start(stagnation_px, "stagnation_px")
    check_cluster_params(neighborhood, min_density, max_start_tries, max_start_radius_px)

    n_frames = stack.shape[0]
    cols: dict[str, np.ndarray] = {
        "frame": np.arange(n_frames, dtype=np.int64),
        "t_s": np.arange(n_frames, dtype=np.float64) * frame_s,
        "found": np.zeros(n_frames, dtype=bool),
        "n_pixels": np.zeros(n_frames, dtype=np.int64),
        "status": np.full(n_frames, "", dtype=object),
        "track_flags": np.full(n_frames, "", dtype=object),
        "merged": np.zeros(n_frames, dtype=bool),
        "jumped": np.zeros(n_frames, dtype=bool),
        "recovered": np.zeros(n_frames, dtype=bool),
    }
    float_cols = [c for c in TRACK_COLUMNS if c not in cols]
    for c in float_cols:
        cols[c] = np.full(n_frames, np.nan)

    tracker = RoiTracker(
        stagnation_px, pixel_um, threshold, neighborhood, min_density, max_jump_um=None,
        k_sigma=k_sigma, max_start_tries=max_start_tries,
        max_start_radius_px=max_start_radius_px, prefilter=prefilter,
        identity_check=identity_check, recover=recover,
    )
    finite = finite_frames(stack)
    if n_frames and not finite.any():
        raise ValueError(f"every frame ({n_frames}) has non-finite pixels (NaN or ±inf)")
    frames: Iterable[int] = range(n_frames)
    if progress is not None:
        frames = progress(frames)
    for i in frames:
        if not finite[i]:
            cols["status"][i] = "nonfinite"  # not tracked: NaN or ±inf pixels
            continue
        r = tracker.update(stack[i], (0, 0))
        m = r.measurement
        cols["threshold"][i] = m.threshold
        cols["background"][i] = m.background
        cols["noise_sigma"][i] = m.noise_sigma
        cols["status"][i] = r.status.value
        cols["track_flags"][i] = r.flags.names
        cols["merged"][i] = bool(r.flags & TrackFlags.MERGED)
        cols["jumped"][i] = bool(r.flags & TrackFlags.JUMPED)
        cols["recovered"][i] = bool(r.flags & TrackFlags.RECOVERED)
        if r.status not in (TrackStatus.OK, TrackStatus.LOST_EDGE):
            continue
        cols["found"][i] = True
        cols["n_pixels"][i] = m.n_pixels
        for c in (
            "x_um",
            "y_um",
            "extension_x_um",
            "extension_y_um",
            "intensity",
            "angle_rad",
            "length_major_um",
        ):
            cols[c][i] = getattr(m, c)
    return pd.DataFrame({c: cols[c] for c in TRACK_COLUMNS})
