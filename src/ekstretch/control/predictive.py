"""A latency-compensating, model-based trap controller (Kalman filter + deadbeat prediction).

Model (µm, s, V). Along the elongational axis the object obeys::

    dx = (ε̇ x + v) dt + √(2D) dW,    ε̇ = k_s·(V1 + V2)/2,    v = −c·(V1 − V2)/2

with ``k_s`` the strain rate per volt (1/(s·V)) and ``c`` the drift speed per volt
(µm/(s·V)), both from the calibration. The voltages are piecewise constant; the camera reports
the *average* of x over each exposure ``[t − tₑ, t]`` plus localisation noise of variance R.

Filter. The state ``[x, I, k_s, c]`` (I = ∫x dt since the start of the current exposure) is
propagated exactly over each interval of constant voltage (closed forms below), I is reset at
the start of each exposure, and the measurement is ``z = I/tₑ + r`` (``z = x + r`` for
``tₑ = 0``). With adaptation on, ``k_s`` and ``c`` are random walks and the filter is an
extended Kalman filter: a drifting strain rate or mobility is followed. The uncertain
parameters are kept within [0.2, 5]× their calibrated values.

Control. The new voltages act ``delay_s`` after the end of the exposure (``ControlInput``) and
hold for one frame. The controller predicts the motion under the voltages already scheduled,
and chooses ``d = (V1 − V2)/2`` so that the predicted *mean position over the next exposure
that falls entirely inside the new voltages' interval* equals the setpoint (minimum-variance
control of the measured quantity). When no such exposure exists, or when the rest of the
interval after it is too long compared with the part before it (ratio > ``max_ratio``: the
overshoot would ring), the target is the position at the end of the interval instead
(deadbeat at the actuation instants, always stable). The amplifier is unipolar: V1 = Vs + d,
V2 = Vs − d are clamped to [0, v_max]; when clamping is active the target is solved exactly
for the clamped voltages (including their changed strain rate) by bisection, and the filter
always propagates the voltages actually commanded. ``gain_scale`` < 1 cancels only that
fraction of the predicted offset (a softer loop).

Loss. When the object is not found the filter coasts (prediction only) and keeps steering for
``coast_frames`` frames; after that V1 = V2 = Vs, and the next measurement re-initialises the
position (the parameter estimates are kept).

Exact one-segment transition for constant ε̇ = λ and v over a duration h (z = λh)::

    x' = eᶻ x + h g₁(z) v,                 g₁(z) = (eᶻ − 1)/z
    I' = I + h g₁(z) x + h² g₂(z) v,       g₂(z) = (eᶻ − 1 − z)/z²
    Var x' = 2D h g₁(2z),  Cov(x', I') = 2D h² q₁(z),  Var I' = 2D h³ q₂(z)

with ``q₁ = (g₁(2z) − g₁(z))/z`` and ``q₂ = (g₁(2z) − 2g₁(z) + 1)/z²``; power series are used
for |z| < 0.5 (all limits are regular: g₁ → 1, g₂ → ½, q₁ → ½, q₂ → ⅓).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ekstretch.control.inputs import ControlInput

__all__ = [
    "PredictiveController",
    "SegmentTransition",
    "predictive_params",
    "segment_transition",
]

_N_SERIES = 22
_SERIES_LIMIT = 0.5
_PARAM_RANGE = (0.2, 5.0)
# filter state: x, ∫x over the exposure, y, ∫y over the exposure, k_s, c
_X, _I, _Y, _J, _KS, _C = range(6)
_N = 6


def _coeffs(fn) -> tuple[float, ...]:
    return tuple(fn(k) for k in range(_N_SERIES))


# Σ c_k z^k for the functions of the module docstring (and dg/dz)
_G1 = _coeffs(lambda k: 1.0 / math.factorial(k + 1))
_G2 = _coeffs(lambda k: 1.0 / math.factorial(k + 2))
_DG1 = _coeffs(lambda k: (k + 1) / math.factorial(k + 2))
_DG2 = _coeffs(lambda k: (k + 1) / math.factorial(k + 3))
_Q1 = _coeffs(lambda k: (2.0 ** (k + 1) - 1.0) / math.factorial(k + 2))
_Q2 = _coeffs(lambda k: (2.0 ** (k + 2) - 2.0) / math.factorial(k + 3))


def _horner(c: tuple[float, ...], z: float) -> float:
    acc = 0.0
    for ck in reversed(c):
        acc = acc * z + ck
    return acc


def _g1(z: float) -> float:
    return _horner(_G1, z) if abs(z) < _SERIES_LIMIT else math.expm1(z) / z


def _g2(z: float) -> float:
    return _horner(_G2, z) if abs(z) < _SERIES_LIMIT else (math.expm1(z) - z) / (z * z)


def _dg1(z: float) -> float:
    if abs(z) < _SERIES_LIMIT:
        return _horner(_DG1, z)
    return (z * math.exp(z) - math.expm1(z)) / (z * z)


def _dg2(z: float) -> float:
    if abs(z) < _SERIES_LIMIT:
        return _horner(_DG2, z)
    em1 = math.expm1(z)
    return (em1 * z - 2.0 * (em1 - z)) / z**3


def _q1(z: float) -> float:
    return _horner(_Q1, z) if abs(z) < _SERIES_LIMIT else (_g1(2 * z) - _g1(z)) / z


def _q2(z: float) -> float:
    if abs(z) < _SERIES_LIMIT:
        return _horner(_Q2, z)
    return (_g1(2 * z) - 2.0 * _g1(z) + 1.0) / (z * z)


@dataclass(frozen=True)
class SegmentTransition:
    """Exact transition of ``[x, I]`` over one interval of constant strain rate and drift.

    ``[x', I'] = phi @ [x, I] + gamma · v + noise`` with ``v`` the drift velocity (µm/s) and
    noise covariance ``q`` (µm², µm²·s, µm²·s²).
    """

    phi: np.ndarray
    gamma: np.ndarray
    q: np.ndarray


def segment_transition(
    strain_rate_per_s: float, duration_s: float, diffusion_um2_per_s: float
) -> SegmentTransition:
    """The exact :class:`SegmentTransition` over ``duration_s`` (module docstring)."""
    h = float(duration_s)
    z = strain_rate_per_s * h
    e, g1, g2 = math.exp(z), _g1(z), _g2(z)
    s2 = 2.0 * diffusion_um2_per_s
    phi = np.array([[e, 0.0], [h * g1, 1.0]])
    gamma = np.array([h * g1, h * h * g2])
    qxi = s2 * h * h * _q1(z)
    q = np.array([[s2 * h * _g1(2 * z), qxi], [qxi, s2 * h**3 * _q2(z)]])
    return SegmentTransition(phi, gamma, q)


@dataclass
class PredictiveController:
    """Kalman-filter state estimation and latency-compensating deadbeat control of x.

    Args:
        vs_V: stretching voltage (V1 + V2)/2 as commanded, V.
        v_max_V: amplifier limit, V (outputs clamped to [0, v_max_V]).
        drift_um_per_s_per_V: calibrated x-drift per volt of (V1 − V2)/2, µm/(s·V), > 0.
        strain_rate_per_s_per_V: calibrated strain rate per volt of (V1 + V2)/2, 1/(s·V).
        diffusion_um2_per_s: the object's diffusion coefficient along x, µm²/s.
        meas_noise_um: RMS localisation error of the tracked x, µm.
        setpoint_um: where to hold the object, µm.
        adapt: follow slow changes of the strain rate and drift coefficients.
        adapt_rate_per_sqrt_s: relative random-walk rate of both coefficients, 1/√s (e.g. 0.05:
            5 % RMS change per √s).
        coast_frames: frames to keep steering on the prediction while the object is lost.
        gain_scale: fraction of the predicted offset cancelled per frame (1: deadbeat).
        max_ratio: use the next exposure as the target only while the remaining time of the
            voltages' interval after its middle is at most this multiple of the time before it
            (the hidden overshoot then decays by this factor per frame; must be < 1).
        prior_rel_sigma: relative prior uncertainty of the two coefficients.
        use_y: also filter y (it relaxes at −ε̇ in the compressional well, with no feedback
            input): this makes the strain rate identifiable independently of the drift.
        innovations: (innovation µm, its predicted variance µm²) of the x updates, newest last.
    """

    vs_V: float
    v_max_V: float
    drift_um_per_s_per_V: float
    strain_rate_per_s_per_V: float
    diffusion_um2_per_s: float
    meas_noise_um: float = 0.03
    setpoint_um: float = 0.0
    adapt: bool = True
    adapt_rate_per_sqrt_s: float = 0.05
    coast_frames: int = 3
    gain_scale: float = 1.0
    max_ratio: float = 0.8
    prior_rel_sigma: float = 0.2
    use_y: bool = True
    innovations: deque = field(default_factory=lambda: deque(maxlen=20000), repr=False)

    def __post_init__(self) -> None:
        if not 0 <= self.vs_V <= self.v_max_V:
            raise ValueError(f"vs_V={self.vs_V} must lie in [0, {self.v_max_V}] V")
        if not (math.isfinite(self.drift_um_per_s_per_V) and self.drift_um_per_s_per_V > 0):
            raise ValueError(f"drift_um_per_s_per_V must be > 0, got {self.drift_um_per_s_per_V}")
        if not (math.isfinite(self.strain_rate_per_s_per_V) and self.strain_rate_per_s_per_V >= 0):
            raise ValueError(
                f"strain_rate_per_s_per_V must be ≥ 0, got {self.strain_rate_per_s_per_V}"
            )
        if not self.diffusion_um2_per_s > 0:
            raise ValueError(f"diffusion_um2_per_s must be > 0, got {self.diffusion_um2_per_s}")
        if not self.meas_noise_um >= 0:
            raise ValueError(f"meas_noise_um must be ≥ 0, got {self.meas_noise_um}")
        if not 0 < self.gain_scale <= 1.5:
            raise ValueError(f"gain_scale must lie in (0, 1.5], got {self.gain_scale}")
        if not 0 < self.max_ratio < 1:
            raise ValueError(f"max_ratio must lie in (0, 1), got {self.max_ratio}")
        if self.coast_frames < 0:
            raise ValueError(f"coast_frames must be ≥ 0, got {self.coast_frames}")
        self._prior = (self.strain_rate_per_s_per_V, self.drift_um_per_s_per_V)
        self.reset()

    # ------------------------------------------------------------------ public state
    def reset(self) -> None:
        """Forget the object: state, schedule and adapted coefficients (back to calibration)."""
        ks, c = self._prior
        self._m = np.array([0.0, 0.0, 0.0, 0.0, ks, c])
        rel = self.prior_rel_sigma if self.adapt else 0.0
        self._P = np.diag([0.0, 0.0, 0.0, 0.0, (rel * ks) ** 2, (rel * c) ** 2])
        self._t = -math.inf
        self._initialised = False
        self._misses = 0
        self._schedule: list[tuple[float, float, float]] = [(-math.inf, self.vs_V, self.vs_V)]
        self.innovations.clear()

    @property
    def strain_rate_estimate_per_s_per_V(self) -> float:
        """Current estimate of the strain rate per volt of (V1 + V2)/2, 1/(s·V)."""
        return float(self._m[_KS])

    @property
    def drift_estimate_um_per_s_per_V(self) -> float:
        """Current estimate of the drift per volt of (V1 − V2)/2, µm/(s·V)."""
        return float(self._m[_C])

    @property
    def position_estimate_um(self) -> float:
        """Filtered x at the end of the last exposure, µm (NaN before the first fix)."""
        return float(self._m[_X]) if self._initialised else math.nan

    @property
    def position_variance_um2(self) -> float:
        """Filter variance of :attr:`position_estimate_um`, µm²."""
        return float(self._P[_X, _X]) if self._initialised else math.nan

    # ------------------------------------------------------------------ model
    def _segments(self, t0: float, t1: float):
        """(start, end, V1, V2) of the scheduled voltages covering [t0, t1]."""
        sch = self._schedule
        for i, (ton, v1, v2) in enumerate(sch):
            tend = sch[i + 1][0] if i + 1 < len(sch) else math.inf
            s, e = max(ton, t0), min(tend, t1)
            if e > s:
                yield s, e, v1, v2

    def _step_mean(self, x: float, integ: float, h: float, v1: float, v2: float,
                   ks: float, c: float) -> tuple[float, float]:
        lam = ks * 0.5 * (v1 + v2)
        v = -c * 0.5 * (v1 - v2)
        z = lam * h
        g1 = _g1(z)
        return math.exp(z) * x + h * g1 * v, integ + h * g1 * x + h * h * _g2(z) * v

    def _propagate(self, t1: float) -> None:
        """Mean and covariance from the filter time to t1 (EKF)."""
        if t1 <= self._t:
            return
        m, p = self._m, self._P
        rw = self.adapt_rate_per_sqrt_s**2 if self.adapt else 0.0
        ks0, c0 = self._prior
        d = self.diffusion_um2_per_s
        for s, e, v1, v2 in self._segments(self._t, t1):
            h = e - s
            sig, dif = 0.5 * (v1 + v2), 0.5 * (v1 - v2)
            ks, c = m[_KS], m[_C]
            lam = ks * sig
            v = -c * dif
            z = lam * h
            ez, g1, g2 = math.exp(z), _g1(z), _g2(z)
            emz, g1m = math.exp(-z), _g1(-z)
            x, integ, y, jy = m[_X], m[_I], m[_Y], m[_J]
            f = np.eye(_N)
            f[_X, _X] = ez
            f[_I, _X] = h * g1
            f[_Y, _Y] = emz
            f[_J, _Y] = h * g1m
            # d/dks through λ = ks·Σ (d/dλ = h·d/dz); y relaxes at −λ
            f[_X, _KS] = sig * (h * ez * x + h * h * _dg1(z) * v)
            f[_I, _KS] = sig * (h * h * _dg1(z) * x + h**3 * _dg2(z) * v)
            f[_Y, _KS] = -sig * h * emz * y
            f[_J, _KS] = -sig * h * h * _dg1(-z) * y
            f[_X, _C] = -h * g1 * dif
            f[_I, _C] = -h * h * g2 * dif
            m = m.copy()
            m[_X] = ez * x + h * g1 * v
            m[_I] = integ + h * g1 * x + h * h * g2 * v
            m[_Y] = emz * y
            m[_J] = jy + h * g1m * y
            q = np.zeros((_N, _N))
            q[_X:_I + 1, _X:_I + 1] = segment_transition(lam, h, d).q
            q[_Y:_J + 1, _Y:_J + 1] = segment_transition(-lam, h, d).q
            q[_KS, _KS] = rw * ks0 * ks0 * h
            q[_C, _C] = rw * c0 * c0 * h
            p = f @ p @ f.T + q
        self._m, self._P = m, p
        self._t = t1

    def _predict_target(self, t_a: float, v1: float, v2: float, window: tuple[float, float]
                        ) -> float:
        """Predicted target (window mean, or x at window[0] if the window is empty) when
        (v1, v2) act from t_a on."""
        x, integ = float(self._m[_X]), 0.0
        ks, c = float(self._m[_KS]), float(self._m[_C])
        t = self._t
        for s, e, a, b in self._segments(t, t_a):
            x, _ = self._step_mean(x, 0.0, e - s, a, b, ks, c)
            t = e
        w0, w1 = window
        if w0 > t_a:
            x, _ = self._step_mean(x, 0.0, w0 - t_a, v1, v2, ks, c)
        if w1 <= w0:
            return x
        x, integ = self._step_mean(x, 0.0, w1 - w0, v1, v2, ks, c)
        return integ / (w1 - w0)

    def _target_window(self, inp: ControlInput, t_a: float) -> tuple[float, float]:
        ts, te = inp.frame_s, max(inp.exposure_s, 0.0)
        start0 = inp.t_s - te
        k = max(1, math.ceil((t_a - start0) / ts - 1e-9))
        ws = start0 + k * ts
        mid = ws + 0.5 * te
        before, after = mid - t_a, t_a + ts - mid
        if ws + te <= t_a + ts + 1e-12 and before > 0 and after <= self.max_ratio * before:
            return ws, ws + te
        return t_a + ts, t_a + ts

    def _clamp(self, d: float) -> tuple[float, float]:
        vm = self.v_max_V
        return min(max(self.vs_V + d, 0.0), vm), min(max(self.vs_V - d, 0.0), vm)

    def _control(self, inp: ControlInput) -> tuple[float, float]:
        t_a = inp.t_s + max(inp.delay_s, 0.0)
        win = self._target_window(inp, t_a)
        goal = self.setpoint_um
        vs = self.vs_V
        y0 = self._predict_target(t_a, vs, vs, win)
        y1 = self._predict_target(t_a, vs + 1.0, vs - 1.0, win)
        slope = y1 - y0
        if not slope < 0:
            return vs, vs
        d = self.gain_scale * (goal - y0) / slope
        v1, v2 = self._clamp(d)
        if abs((v1 - v2) * 0.5 - d) > 1e-9:
            d = self._solve_clamped(t_a, win, y0 + self.gain_scale * (goal - y0))
            v1, v2 = self._clamp(d)
        return v1, v2

    def _solve_clamped(self, t_a: float, win: tuple[float, float], goal: float) -> float:
        """Bisection of the monotone predicted target over d with the clamp applied."""
        lo, hi = -self.v_max_V - self.vs_V, self.v_max_V + self.vs_V
        f_lo = self._predict_target(t_a, *self._clamp(lo), win) - goal
        f_hi = self._predict_target(t_a, *self._clamp(hi), win) - goal
        if f_lo <= 0:
            return lo
        if f_hi >= 0:
            return hi
        for _ in range(48):
            mid = 0.5 * (lo + hi)
            if self._predict_target(t_a, *self._clamp(mid), win) - goal > 0:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def _schedule_command(self, t_a: float, v1: float, v2: float) -> None:
        sch = [s for s in self._schedule if s[0] < t_a]
        sch.append((t_a, v1, v2))
        # keep the last entry that starts at or before the filter time, and all later ones
        k = 0
        for i, s in enumerate(sch):
            if s[0] <= self._t:
                k = i
        self._schedule = sch[k:]

    def _initialise(self, inp: ControlInput) -> None:
        te = max(inp.exposure_s, 0.0)
        self._t = inp.t_s
        y = inp.y_um if self.use_y and math.isfinite(inp.y_um) else 0.0
        self._m[[_X, _I, _Y, _J]] = inp.x_um, 0.0, y, 0.0
        p = self._P
        p[:_KS, :] = 0.0
        p[:, :_KS] = 0.0
        # the end of the exposure given its mean: Brownian-bridge residual 2D·tₑ/3
        var0 = self.meas_noise_um**2 + 2.0 * self.diffusion_um2_per_s * te / 3.0
        p[_X, _X] = var0
        p[_Y, _Y] = var0 if y == inp.y_um else 1e6
        self._initialised = True

    # ------------------------------------------------------------------ protocol
    def update(self, inp: ControlInput, target: Any = None) -> tuple[float, float]:
        """V1, V2 (V) for this frame; the filter advances to the end of its exposure.

        ``target`` (a :class:`~ekstretch.engine.commands.Feedback`) gives this frame's Vs and
        set-point; called exactly once per frame by the run engine."""
        if target is not None:
            self.vs_V = float(target.vs_V)
            self.setpoint_um = float(target.setpoint_um)
        found = bool(inp.found and math.isfinite(inp.x_um))
        return self._update(inp, found)

    def _update(self, inp: ControlInput, found: bool) -> tuple[float, float]:
        vs = self.vs_V
        te = max(inp.exposure_s, 0.0)
        if not self._initialised or (found and self._misses > self.coast_frames):
            if not found:
                return vs, vs
            if self._initialised:
                self._propagate(inp.t_s)
            self._initialise(inp)
            self._misses = 0
        else:
            t0 = inp.t_s - te
            self._propagate(max(t0, self._t))
            self._m[[_I, _J]] = 0.0
            self._P[[_I, _J], :] = 0.0
            self._P[:, [_I, _J]] = 0.0
            t_start = self._t
            self._propagate(inp.t_s)
            if found:
                self._misses = 0
                self._measure(_X, _I, inp.x_um, inp.t_s - t_start)
                if self.use_y and math.isfinite(inp.y_um):
                    self._measure(_Y, _J, inp.y_um, inp.t_s - t_start, record=False)
            else:
                self._misses += 1
        t_a = inp.t_s + max(inp.delay_s, 0.0)
        if self._misses > self.coast_frames:
            v1, v2 = vs, vs
        else:
            v1, v2 = self._control(inp)
        self._schedule_command(t_a, v1, v2)
        return v1, v2

    def _measure(self, pos: int, integ: int, z: float, window_s: float,
                 record: bool = True) -> None:
        """Scalar Kalman update with the exposure mean (or the position) of one axis."""
        h = np.zeros(_N)
        if window_s > 1e-12:
            h[integ] = 1.0 / window_s
        else:
            h[pos] = 1.0
        p = self._P
        r = self.meas_noise_um**2
        ph = p @ h
        s = float(h @ ph) + r
        if not s > 0:
            self._m[pos] = z
            return
        k = ph / s
        nu = z - float(h @ self._m)
        if record:
            self.innovations.append((nu, s))
        self._m = self._m + k * nu
        a = np.eye(_N) - np.outer(k, h)
        self._P = a @ p @ a.T + np.outer(k, k) * r
        if self.adapt:
            lo, hi = _PARAM_RANGE
            ks0, c0 = self._prior
            self._m[_KS] = min(max(self._m[_KS], lo * ks0), hi * ks0)
            self._m[_C] = min(max(self._m[_C], lo * c0), hi * c0)


def predictive_params(settings: Any, calibration: Any) -> dict[str, Any]:
    """Constructor arguments of :class:`PredictiveController` besides vs_V and v_max_V.

    The model comes from the calibration (``drift_um_per_s_per_V``,
    ``strain_rate_per_s_per_V``) and the settings (``object.diffusion_um2_per_s`` and the
    ``control.predictive_*`` fields); a tuning stored in the calibration by ``ekstretch tune``
    (``calibration.extra["tuning"]["predictive"]``) overrides them when it was made on the same
    object preset.
    """
    ctl = settings.control
    out: dict[str, Any] = {
        "drift_um_per_s_per_V": float(calibration.drift_um_per_s_per_V),
        "strain_rate_per_s_per_V": float(calibration.strain_rate_per_s_per_V),
        "diffusion_um2_per_s": float(settings.object.diffusion_um2_per_s),
        "meas_noise_um": float(ctl.predictive_meas_noise_um),
        "adapt": bool(ctl.predictive_adapt),
        "adapt_rate_per_sqrt_s": float(ctl.predictive_adapt_rate_per_sqrt_s),
        "coast_frames": int(ctl.predictive_coast_frames),
        "gain_scale": float(ctl.predictive_gain_scale),
    }
    extra = getattr(calibration, "extra", None) or {}
    tuned = (extra.get("tuning") or {}).get("predictive") or {}
    if tuned.get("object") != settings.object.name:
        return out  # tuned on another object: its mobility and D do not apply
    for key in ("drift_um_per_s_per_V", "strain_rate_per_s_per_V", "diffusion_um2_per_s",
                "meas_noise_um"):
        v = tuned.get(key)
        if isinstance(v, int | float) and math.isfinite(v) and v > 0:
            out[key] = float(v)
    return out
