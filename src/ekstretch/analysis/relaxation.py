"""When a trapped molecule has relaxed after its capture (``ekstretch stretch --equilibrate auto``).

The capture stretches a molecule on its way in (the compressional approach along y extends it
along x), and the protocol turns the field off to let it relax before it records the stretch.
It has relaxed when what the camera sees of it — its measured extension along x and the rms
size of its intensity profile along its long axis — is back in the distribution of a coil in
equilibrium. The criterion here compares the mean of each over the last ``window_s`` with a
quantile of that equilibrium distribution (:class:`CoilReference`), and never holds before
``floor_s``.

The quantile is the median (:data:`RELAXED_QUANTILE`). The criterion is a first passage: a
relaxing molecule is stopped as soon as its window mean crosses the limit from above, so the
stopped molecules sit at the limit, not spread over the equilibrium distribution as they would
be had they been left to relax on (as the paper's fixed 10 s does with the molecules that relax
early). With the limit at the equilibrium's 95 % quantile they started their stretch at its
upper edge (measured on the twin: field-on extension and extension time distinguishable from
the 10-s protocol, docs/benchmarks.md); with the limit at its median they start it at the
centre of the equilibrium distribution — relaxed in the sense that matters for the stretch
that follows: as extended, on average, as a coil in equilibrium. The price: a molecule already
in equilibrium passes at a given check only with probability ≈ 1/2 per feature and otherwise
waits for a fluctuation below the median (at most until the ceiling). The reference
is measured, not assumed: :func:`coil_reference` takes measurements of coils known to be in
equilibrium (on the twin: freshly placed equilibrium chains, imaged and tracked as in a run,
see :func:`ekstretch.protocols.relaxation.twin_coil_reference`).

Pure: arrays in, numbers out. Times in s, lengths in µm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["RELAXED_QUANTILE", "CoilReference", "RelaxedCriterion", "coil_reference",
           "is_relaxed", "relaxed_time_s"]

RELAXED_QUANTILE = 0.5
"""The quantile of the coil's equilibrium distribution a relaxed molecule's window means must
be at or below: the median (see the module's docstring)."""


@dataclass(frozen=True)
class CoilReference:
    """Limits on a coil's equilibrium distribution, as measured.

    Attributes:
        max_extension_um: the ``quantile`` of the measured extension along x, µm.
        max_sigma_um: the ``quantile`` of the rms size of the intensity profile along the long
            axis (the tracker's ``sigma_major_um``), µm.
        quantile: the quantile used.
        n: number of equilibrium measurements behind it.
    """

    max_extension_um: float
    max_sigma_um: float
    quantile: float
    n: int


def coil_reference(extension_um: npt.ArrayLike, sigma_um: npt.ArrayLike,
                   quantile: float = RELAXED_QUANTILE) -> CoilReference:
    """The reference from measurements of coils in equilibrium (one value per measurement;
    non-finite values are left out).

    Raises:
        ValueError: for a quantile outside (0, 1) or fewer than 20 finite measurements.
    """
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile must be in (0, 1), got {quantile!r}")
    e = np.asarray(extension_um, dtype=float).ravel()
    s = np.asarray(sigma_um, dtype=float).ravel()
    e, s = e[np.isfinite(e)], s[np.isfinite(s)]
    n = int(min(e.size, s.size))
    if n < 20:
        raise ValueError(f"need at least 20 equilibrium measurements, got {n}")
    return CoilReference(float(np.quantile(e, quantile)), float(np.quantile(s, quantile)),
                         float(quantile), n)


@dataclass(frozen=True)
class RelaxedCriterion:
    """Relaxed when, ``floor_s`` or more after the field went off, the means over the last
    ``window_s`` of the measured extension and of the profile size are both at or below the
    reference's limits (at least half of the window's frames measured).

    Attributes:
        reference: the coil's equilibrium limits.
        window_s: averaging window, s.
        floor_s: never relaxed earlier than this, s (≥ window_s).
    """

    reference: CoilReference
    window_s: float = 1.0
    floor_s: float = 2.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_s) and self.window_s > 0):
            raise ValueError(f"window_s must be > 0, got {self.window_s!r}")
        if not (math.isfinite(self.floor_s) and self.floor_s >= self.window_s):
            raise ValueError(f"floor_s must be ≥ window_s ({self.window_s:g} s), "
                             f"got {self.floor_s!r}")

    def window_frames(self, frame_s: float) -> int:
        """Frames in the window at this frame period."""
        return max(1, round(self.window_s / frame_s))


def is_relaxed(elapsed_s: float, extension_um: npt.ArrayLike, sigma_um: npt.ArrayLike,
               criterion: RelaxedCriterion) -> bool:
    """Whether the molecule counts as relaxed ``elapsed_s`` after the field went off, given the
    last window of measurements (``extension_um``, ``sigma_um``: the window's frames, NaN
    where the molecule was not measured)."""
    if elapsed_s < criterion.floor_s - 1e-9:  # frame times are sums of float periods
        return False
    e = np.asarray(extension_um, dtype=float)
    s = np.asarray(sigma_um, dtype=float)
    ok = np.isfinite(e) & np.isfinite(s)
    if e.size == 0 or 2 * int(ok.sum()) < e.size:
        return False
    ref = criterion.reference
    return bool(e[ok].mean() <= ref.max_extension_um and s[ok].mean() <= ref.max_sigma_um)


def relaxed_time_s(t_s: npt.ArrayLike, extension_um: npt.ArrayLike, sigma_um: npt.ArrayLike,
                   criterion: RelaxedCriterion, frame_s: float) -> float:
    """First time (from ``t_s[0]``, the field going off) at which :func:`is_relaxed` holds on
    the window ending at that frame; NaN if it never does in the trace (the same rule on every
    window at once: running sums)."""
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(extension_um, dtype=float)
    s = np.asarray(sigma_um, dtype=float)
    if not (t.ndim == 1 and t.shape == e.shape == s.shape):
        raise ValueError("t_s, extension_um and sigma_um must be 1-D arrays of one length")
    n = criterion.window_frames(frame_s)
    if t.size < n:
        return math.nan
    ok = np.isfinite(e) & np.isfinite(s)

    def window_sum(v: np.ndarray) -> np.ndarray:
        c = np.concatenate([[0.0], np.cumsum(v)])
        return c[n:] - c[:-n]  # sums over the windows ending at frames n − 1 …

    cnt = window_sum(ok.astype(float))
    with np.errstate(invalid="ignore", divide="ignore"):
        me = window_sum(np.where(ok, e, 0.0)) / cnt
        ms = window_sum(np.where(ok, s, 0.0)) / cnt
    elapsed = t[n - 1:] - t[0]
    ref = criterion.reference
    hit = ((elapsed >= criterion.floor_s - 1e-9) & (2 * cnt >= n)
           & (me <= ref.max_extension_um) & (ms <= ref.max_sigma_um))
    k = np.flatnonzero(hit)
    return float(elapsed[k[0]]) if k.size else math.nan
