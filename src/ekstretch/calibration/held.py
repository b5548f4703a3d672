"""Calibration from one held object: stagnation point, strain rate and drift per volt.

The instrument method (no tracer sample; one object at a time is enough). An object is held
by proportional feedback about a provisional stagnation point, moved between set-points
±X by open-loop steps V1 = Vs ± d, V2 = Vs ∓ d (feedback paused), and its tracked positions
are regressed on the recorded voltages. Near the stagnation point the motion is

    dx/dt = ε̇·(x − xs) − c·d + noise,      dy/dt = −ε̇·(y − ys) + h·d + noise,

with d = (V1 − V2)/2 and c > 0 the drift per volt (V1 > V2 moves objects towards −x). For a
constant d between two frames Δt apart this is exactly linear in the previous position::

    x[n+1] = a·x[n] + b + g0·d[n] + g1·d[n−1] + g2·d[n−2],   a = e^{ε̇Δt},
    b = (1 − a)·xs,   g0 + g1 + g2 = (1 − a)·c/ε̇,

where the three voltage taps absorb when a written voltage starts to act (after the readout,
one frame later with the paper's timing, partly inside a long exposure). The same holds for y
with a = e^{−ε̇Δt}. Ordinary least squares on every tracked frame gives a, b and the taps;
ε̇, xs, c (and ys, a second ε̇ from y) follow, with standard errors by the delta method from
the OLS covariance, inflated for the residuals' lag-1/lag-2 autocorrelation (exposure blur).
The holds at ±X carry the information on ε̇/c (∫x² dt), the open-loop steps that on c, the
y relaxation that on ys and a second ε̇. Positions are µm relative to the provisional
stagnation point; voltages V.

:class:`Accumulator` keeps the normal equations (O(1) per frame) so a protocol can watch the
uncertainties shrink without refitting; :func:`fit_held` is the batch fit of recorded frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ekstretch.calibration.record import CalibrationError, combine_estimates

__all__ = ["Accumulator", "AxisFit", "HeldFit", "combine_axes", "fit_axis", "fit_held",
           "pair_rows", "regular"]

N_TAPS = 3
"""Voltage taps d[n], d[n−1], d[n−2] of the regression."""


@dataclass(frozen=True)
class AxisFit:
    """The regression of one axis.

    Attributes:
        rate_per_s, sigma_rate_per_s: ε̇ from this axis (x: expansion, y: compression), 1/s.
        centre_um, sigma_centre_um: stagnation coordinate relative to the provisional point, µm.
        drift_um_per_s_per_V, sigma_drift_um_per_s_per_V: −(velocity per volt of d), µm/(s·V)
            (x: the drift per volt c > 0; y: −h).
        n_pairs: frame pairs used.
        step_rms_um: RMS of the one-frame residuals, µm.
        inflation: factor applied to the OLS errors for correlated residuals (≥ 1).
    """

    rate_per_s: float
    sigma_rate_per_s: float
    centre_um: float
    sigma_centre_um: float
    drift_um_per_s_per_V: float
    sigma_drift_um_per_s_per_V: float
    n_pairs: int
    step_rms_um: float
    inflation: float = 1.0


@dataclass(frozen=True)
class HeldFit:
    """Both axes and the combined strain rate (µm relative to the provisional point).

    Attributes:
        x, y: the axis fits.
        strain_rate_per_s, sigma_strain_rate_per_s: inverse-variance mean of the two axes'
            ε̇ (error inflated by the Birge ratio when they disagree), 1/s.
        birge: that Birge ratio.
        diffusion_um2_per_s: step_rms² / (2Δt) of x (a diagnostic; blur not corrected).
        frame_s: the Δt of the pairs, s.
    """

    x: AxisFit
    y: AxisFit
    strain_rate_per_s: float
    sigma_strain_rate_per_s: float
    birge: float
    diffusion_um2_per_s: float
    frame_s: float

    def sigmas(self) -> dict[str, float]:
        """Current uncertainties: stagnation x and y (µm), strain rate and drift (relative)."""
        return {"x_um": self.x.sigma_centre_um, "y_um": self.y.sigma_centre_um,
                "strain_rate_rel": self.sigma_strain_rate_per_s / abs(self.strain_rate_per_s),
                "drift_rel": self.x.sigma_drift_um_per_s_per_V
                / abs(self.x.drift_um_per_s_per_V)}


def regular(t_prev_s: float, t_s: float, frame_s: float) -> bool:
    """Whether two frames are one frame period apart (a camera restarted by an ROI change
    or a dropped frame breaks the regular spacing the regression assumes)."""
    return abs(t_s - t_prev_s - frame_s) <= TIME_TOLERANCE * frame_s


TIME_TOLERANCE = 0.1
"""Largest deviation of a frame interval from the frame period, as a fraction of it."""


def pair_rows(frame: np.ndarray, pos_um: np.ndarray, d_V: np.ndarray, usable: np.ndarray,
              obj: np.ndarray | None = None, t_s: np.ndarray | None = None,
              frame_s: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The regression rows of a recording: ``(X, target, index)``.

    Row i of the recording gives a pair when frames i−2 … i+1 are consecutive frame numbers,
    all usable (tracked), of the same object and (given ``t_s``, ``frame_s``) one frame period
    apart; X = [pos[i], 1, d[i], d[i−1], d[i−2]], target = pos[i+1]; ``index`` is i.
    """
    frame = np.asarray(frame, np.int64)
    pos = np.asarray(pos_um, np.float64)
    d = np.asarray(d_V, np.float64)
    ok = np.asarray(usable, bool) & np.isfinite(pos) & np.isfinite(d)
    n = frame.size
    if n < N_TAPS + 1:
        return np.zeros((0, 2 + N_TAPS)), np.zeros(0), np.zeros(0, np.int64)
    i = np.arange(N_TAPS - 1, n - 1)
    good = (frame[i + 1] - frame[i - (N_TAPS - 1)] == N_TAPS)
    for k in range(-(N_TAPS - 1), 2):
        good &= ok[i + k]
    if obj is not None:
        o = np.asarray(obj)
        good &= (o[i + 1] == o[i - (N_TAPS - 1)])
    if t_s is not None and frame_s is not None:
        dt = np.diff(np.asarray(t_s, np.float64))
        reg = np.abs(dt - frame_s) <= TIME_TOLERANCE * frame_s  # reg[j]: frames j → j+1
        for k in range(-(N_TAPS - 1), 1):
            good &= reg[i + k]
    i = i[good]
    x = np.column_stack([pos[i], np.ones(i.size)] + [d[i - k] for k in range(N_TAPS)])
    return x, pos[i + 1], i


class Accumulator:
    """Normal equations of one axis's regression, updated one pair at a time."""

    def __init__(self) -> None:
        p = 2 + N_TAPS
        self.xtx = np.zeros((p, p))
        self.xty = np.zeros(p)
        self.yty = 0.0
        self.n = 0

    def add(self, row: Sequence[float], target: float) -> None:
        """One pair (a row of :func:`pair_rows` and its target)."""
        r = np.asarray(row, np.float64)
        self.xtx += np.outer(r, r)
        self.xty += r * target
        self.yty += target * target
        self.n += 1

    def add_rows(self, x: np.ndarray, target: np.ndarray) -> None:
        """Many pairs at once."""
        self.xtx += x.T @ x
        self.xty += x.T @ target
        self.yty += float(target @ target)
        self.n += int(target.size)


def _solve(acc: Accumulator) -> tuple[np.ndarray, np.ndarray, float]:
    """(β, covariance of β, residual variance) from the normal equations."""
    p = acc.xty.size
    if acc.n <= p + 2:
        raise CalibrationError(f"only {acc.n} tracked frame pairs (need > {p + 2})")
    inv = np.linalg.pinv(acc.xtx)
    beta = inv @ acc.xty
    rss = max(acc.yty - float(beta @ acc.xty), 0.0)
    s2 = rss / (acc.n - p)
    return beta, s2 * inv, s2


def _derived(beta: np.ndarray, dt: float, sign: float) -> np.ndarray:
    """(ε̇, centre, drift per volt) from (a, b, taps); sign +1 for x (a = e^{ε̇Δt}), −1 for y."""
    a, b, g = beta[0], beta[1], float(np.sum(beta[2:]))
    if not a > 0 or a == 1.0:
        return np.full(3, np.nan)
    eps = sign * math.log(a) / dt
    centre = b / (1.0 - a)
    drift = sign * g * eps / (1.0 - a)
    return np.array([eps, centre, drift])


def fit_axis(acc: Accumulator, dt_s: float, sign: float, inflation: float = 1.0) -> AxisFit:
    """ε̇, centre and drift per volt of one axis from its normal equations (``sign`` +1 for
    the expanding x axis, −1 for the compressional y axis)."""
    beta, cov, s2 = _solve(acc)
    f0 = _derived(beta, dt_s, sign)
    if not np.all(np.isfinite(f0)) or not f0[0] > 0:
        axis = "x" if sign > 0 else "y"
        raise CalibrationError(
            f"the held object's {axis} motion shows no {'expanding' if sign > 0 else 'compressing'}"
            f" flow (a = {beta[0]:.6g}): too little data, or no field at the stagnation point")
    jac = np.zeros((3, beta.size))
    for k in range(beta.size):
        h = 1e-7 * max(abs(beta[k]), 1e-3)
        bp, bm = beta.copy(), beta.copy()
        bp[k] += h
        bm[k] -= h
        jac[:, k] = (_derived(bp, dt_s, sign) - _derived(bm, dt_s, sign)) / (2 * h)
    se = np.sqrt(np.maximum(np.diag(jac @ cov @ jac.T), 0.0)) * inflation
    return AxisFit(float(f0[0]), float(se[0]), float(f0[1]), float(se[1]), float(f0[2]),
                   float(se[2]), int(acc.n), math.sqrt(s2), float(inflation))


def _inflation(x: np.ndarray, target: np.ndarray, idx: np.ndarray, beta: np.ndarray) -> float:
    """√(1 + 2(ρ1 + ρ2)) of the residuals of consecutive pairs (≥ 1)."""
    r = target - x @ beta
    if r.size < 20:
        return 1.0
    r = r - r.mean()
    var = float(r @ r) / r.size
    if var <= 0:
        return 1.0
    rho = 0.0
    for lag in (1, 2):
        cons = idx[lag:] - idx[:-lag] == lag
        if cons.sum() > 10:
            rho += float(np.mean(r[lag:][cons] * r[:-lag][cons])) / var
    return math.sqrt(max(1.0, 1.0 + 2.0 * rho))


def fit_held(frame: np.ndarray, x_um: np.ndarray, y_um: np.ndarray, d_V: np.ndarray,
             usable: np.ndarray, frame_s: float, obj: np.ndarray | None = None,
             t_s: np.ndarray | None = None) -> HeldFit:
    """The batch fit of a recording of held objects (see the module docstring).

    Args:
        frame: camera frame numbers (consecutive within an uninterrupted sequence).
        x_um, y_um: tracked position relative to the provisional stagnation point, µm.
        d_V: (V1 − V2)/2 written after each frame, V.
        usable: whether the object was tracked in that frame.
        frame_s: frame period (the time between consecutive frames), s.
        obj: object index per frame (pairs never join two objects), or None.
        t_s: frame times (end of exposure), s; pairs must be one ``frame_s`` apart.

    Raises:
        CalibrationError: too few tracked pairs, or no expanding/compressing flow.
    """
    fits = []
    for pos, sign in ((x_um, 1.0), (y_um, -1.0)):
        xr, tr, idx = pair_rows(frame, pos, d_V, usable, obj, t_s, frame_s)
        acc = Accumulator()
        acc.add_rows(xr, tr)
        beta = _solve(acc)[0]
        fits.append(fit_axis(acc, frame_s, sign, _inflation(xr, tr, idx, beta)))
    return combine_axes(fits[0], fits[1], frame_s)


def combine_axes(fx: AxisFit, fy: AxisFit, frame_s: float) -> HeldFit:
    """A :class:`HeldFit` from the two axis fits (ε̇ combined)."""
    eps, s_eps, birge = combine_estimates([(fx.rate_per_s, fx.sigma_rate_per_s),
                                           (fy.rate_per_s, fy.sigma_rate_per_s)])
    return HeldFit(fx, fy, eps, s_eps, birge, fx.step_rms_um**2 / (2 * frame_s), frame_s)
