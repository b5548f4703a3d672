"""When a trapped molecule has relaxed after its capture (``ekstretch stretch --equilibrate auto``).

The capture stretches a molecule on its way in (the compressional approach along y extends it
along x), and the protocol turns the field off to let it relax before it records the stretch.
It has relaxed when what the camera sees of it — its measured extension along x and the rms
size of its intensity profile along its long axis — is back in the distribution of a coil in
equilibrium and stays there: the means of each over a sliding ``window_s`` have been at or
below an upper quantile of that equilibrium distribution (:class:`CoilReference`,
:data:`RELAXED_QUANTILE` = 95 %) at every frame of the last ``hold_s``; never before
``floor_s``.

Why the hold. The criterion is a stopping rule, and the molecule's state where it stops is
what the stretch starts from. Stopped at the first frame its window mean crosses the limit (no
hold), a relaxing molecule sits at the limit, the upper edge of the equilibrium distribution,
whereas the fixed 10-s protocol lets such a molecule relax on into it: measured on the twin,
the field-on extension and extension time were distinguishable from the 10-s protocol's (KS
p = 0.0015 and 0.020). A limit at the median instead stops it below the centre (both means
must dip below their medians: a selected compact fluctuation) and seldom before the ceiling.
Requiring the molecule to stay in the equilibrium range for ``hold_s`` lets the state at the
stop forget the crossing — the selection bias decays with the correlation time of the measured
extension of a coil, about a second for T4 on the twin (counterfactually, on 308 equilibrations
of 10-s runs: field-on median 3.76 → 2.86 µm from no hold to a 2-s hold, against 2.81 µm at
10 s) — while a molecule that only passes through the range on a fluctuation is not stopped.
A molecule already in equilibrium passes each check with probability ≥ 95 % per feature (the
mean of a window is never more spread than one frame), so the hold costs it little. The
reference is measured, not assumed: :func:`coil_reference` takes measurements of coils known
to be in equilibrium (on the twin: freshly placed equilibrium chains, imaged and tracked as in
a run, see :func:`ekstretch.protocols.relaxation.twin_coil_reference`).

Pure: arrays in, numbers out. Times in s, lengths in µm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["RELAXED_QUANTILE", "CoilReference", "RelaxedCriterion", "coil_reference",
           "is_relaxed", "relaxed_time_s"]

RELAXED_QUANTILE = 0.95
"""The quantile of the coil's equilibrium distribution a relaxed molecule's window means must
stay at or below (see the module's docstring)."""


@dataclass(frozen=True)
class CoilReference:
    """Upper limits of a coil's equilibrium distribution, as measured.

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
    """Relaxed when, ``floor_s`` or more after the field went off, the means over a sliding
    ``window_s`` of the measured extension and of the profile size have been at or below the
    reference's limits at every frame of the last ``hold_s`` (each window at least half
    measured).

    Attributes:
        reference: the coil's equilibrium limits.
        window_s: averaging window, s.
        floor_s: never relaxed earlier than this, s (≥ window_s).
        hold_s: the window means must have stayed within the limits this long, s (0: the
            first window within them).
    """

    reference: CoilReference
    window_s: float = 1.0
    floor_s: float = 2.0
    hold_s: float = 2.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_s) and self.window_s > 0):
            raise ValueError(f"window_s must be > 0, got {self.window_s!r}")
        if not (math.isfinite(self.floor_s) and self.floor_s >= self.window_s):
            raise ValueError(f"floor_s must be ≥ window_s ({self.window_s:g} s), "
                             f"got {self.floor_s!r}")
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0):
            raise ValueError(f"hold_s must be ≥ 0, got {self.hold_s!r}")

    def window_frames(self, frame_s: float) -> int:
        """Frames in the window at this frame period."""
        return max(1, round(self.window_s / frame_s))

    def history_frames(self, frame_s: float) -> int:
        """Frames the decision needs: the window plus the hold (``round(hold_s / frame_s)``
        earlier windows)."""
        return self.window_frames(frame_s) + round(self.hold_s / frame_s)


def _within_limits(extension_um: np.ndarray, sigma_um: np.ndarray, criterion: RelaxedCriterion,
                   n: int) -> np.ndarray:
    """For every window of ``n`` frames (ending at frames n − 1 …): at least half measured and
    both means at or below the limits (running sums)."""
    ok = np.isfinite(extension_um) & np.isfinite(sigma_um)

    def window_sum(v: np.ndarray) -> np.ndarray:
        c = np.concatenate([[0.0], np.cumsum(v)])
        return c[n:] - c[:-n]

    cnt = window_sum(ok.astype(float))
    with np.errstate(invalid="ignore", divide="ignore"):
        me = window_sum(np.where(ok, extension_um, 0.0)) / cnt
        ms = window_sum(np.where(ok, sigma_um, 0.0)) / cnt
    ref = criterion.reference
    return (2 * cnt >= n) & (me <= ref.max_extension_um) & (ms <= ref.max_sigma_um)


def is_relaxed(elapsed_s: float, extension_um: npt.ArrayLike, sigma_um: npt.ArrayLike,
               criterion: RelaxedCriterion, frame_s: float) -> bool:
    """Whether the molecule counts as relaxed ``elapsed_s`` after the field went off, given the
    last :meth:`~RelaxedCriterion.history_frames` frames of measurements (``extension_um``,
    ``sigma_um``, oldest first, NaN where the molecule was not measured; fewer: not relaxed)."""
    if elapsed_s < criterion.floor_s - 1e-9:  # frame times are sums of float periods
        return False
    e = np.asarray(extension_um, dtype=float).ravel()
    s = np.asarray(sigma_um, dtype=float).ravel()
    h = criterion.history_frames(frame_s)
    if e.size < h or s.size != e.size:
        return False
    return bool(_within_limits(e[-h:], s[-h:], criterion,
                               criterion.window_frames(frame_s)).all())


def relaxed_time_s(t_s: npt.ArrayLike, extension_um: npt.ArrayLike, sigma_um: npt.ArrayLike,
                   criterion: RelaxedCriterion, frame_s: float) -> float:
    """First time (from ``t_s[0]``, the field going off) at which :func:`is_relaxed` holds on
    the history ending at that frame; NaN if it never does in the trace (the same rule on every
    frame at once: running sums)."""
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(extension_um, dtype=float)
    s = np.asarray(sigma_um, dtype=float)
    if not (t.ndim == 1 and t.shape == e.shape == s.shape):
        raise ValueError("t_s, extension_um and sigma_um must be 1-D arrays of one length")
    n = criterion.window_frames(frame_s)
    h = criterion.history_frames(frame_s) - n + 1  # consecutive windows within the limits
    if t.size < n + h - 1:
        return math.nan
    good = _within_limits(e, s, criterion, n).astype(float)
    c = np.concatenate([[0.0], np.cumsum(good)])
    held = (c[h:] - c[:-h]) == h  # all h windows ending at frames n + h − 2 …
    elapsed = t[n + h - 2:] - t[0]
    k = np.flatnonzero(held & (elapsed >= criterion.floor_s - 1e-9))
    return float(elapsed[k[0]]) if k.size else math.nan
