"""Offline tracking of a recorded stack (T, rows, cols) into a table, one row per frame.

Follows one object: the first frame's cluster search starts at the stagnation point; after a
frame where the object was found, the next search starts at that frame's centroid (so a
molecule drifting away from the stagnation point is followed); after a frame without object
the search starts again at the last found centroid (or the stagnation point if none yet).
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
from ekstretch.tracking.measure import track_frame
from ekstretch.tracking.stack_io import finite_frames
from ekstretch.tracking.threshold import DEFAULT_K_SIGMA, resolve_threshold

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
    k_sigma: float = DEFAULT_K_SIGMA,
    max_start_tries: int = DEFAULT_MAX_START_TRIES,
    max_start_radius_px: float | None = None,
    progress: Callable[[Iterable[int]], Iterable[int]] | None = None,
) -> pd.DataFrame:
    """Track the object through every frame of ``stack``.

    Args:
        stack: image stack ``(T, rows, cols)`` (a 2-D frame is treated as ``T = 1``), ADU.
        pixel_um: pixel size in the sample plane, µm.
        frame_s: frame interval, s (``t_s = frame * frame_s``).
        stagnation_px: stagnation point ``(x_px, y_px)``; default the image centre
            ``((cols - 1) / 2, (rows - 1) / 2)``.
        threshold: fixed threshold, ADU; None for the automatic threshold of each frame.
        neighborhood, min_density: clustering parameters.
        k_sigma: automatic-threshold factor.
        max_start_tries, max_start_radius_px: start-pixel search bounds.
        progress: optional wrapper of the frame iterator (e.g. ``tqdm``).

    Returns:
        DataFrame with :data:`TRACK_COLUMNS`; rows without object have ``found = False``,
        NaN positions/extensions and ``n_pixels = 0``. Frames with non-finite pixels (NaN,
        ±inf) are not tracked (``found = False``, NaN threshold and background).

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
    finite = finite_frames(stack)
    if n_frames and not finite.any():
        raise ValueError(f"every frame ({n_frames}) has non-finite pixels (NaN or ±inf)")
    cols: dict[str, np.ndarray] = {
        "frame": np.arange(n_frames, dtype=np.int64),
        "t_s": np.arange(n_frames, dtype=np.float64) * frame_s,
        "found": np.zeros(n_frames, dtype=bool),
        "n_pixels": np.zeros(n_frames, dtype=np.int64),
    }
    float_cols = [c for c in TRACK_COLUMNS if c not in cols]
    for c in float_cols:
        cols[c] = np.full(n_frames, np.nan)

    start = stagnation_px
    frames: Iterable[int] = range(n_frames)
    if progress is not None:
        frames = progress(frames)
    for i in frames:
        if not finite[i]:
            continue
        frame = stack[i]
        thr = resolve_threshold(frame, threshold, k_sigma)
        m = track_frame(
            frame,
            stagnation_px,
            pixel_um,
            thr,
            neighborhood,
            min_density,
            start_px=start,
            max_start_tries=max_start_tries,
            max_start_radius_px=max_start_radius_px,
        )
        cols["threshold"][i] = thr
        cols["background"][i] = m.background
        if not m.found:
            continue
        start = (m.x_px, m.y_px)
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
