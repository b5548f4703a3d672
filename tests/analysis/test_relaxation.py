"""The relaxed criterion of ``--equilibrate auto`` against synthetic ground truth.

A relaxing molecule is modelled as an Ornstein–Uhlenbeck process (a linear dumbbell): started at
μ + A, its mean relaxes as μ + A·e^(−t/τ) and its stationary distribution is N(μ, σ²); the two
features (extension, profile size) are two such processes with correlation ρ = 0.64 (as measured
on the twin's equilibrium coils, 360 frames: P(both ≤ median) = 0.37 there, 1/4 + asin(ρ)/2π =
0.36 here). So the
equilibrium reference, the probability that an equilibrium trace passes at the floor, how the
stopping time moves with A and where in the equilibrium distribution the stop leaves the
molecule (with and without the hold) are all known exactly or simulated from the model alone.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter
from scipy.stats import multivariate_normal, norm

from ekstretch.analysis.relaxation import (
    RELAXED_QUANTILE,
    CoilReference,
    RelaxedCriterion,
    coil_reference,
    is_relaxed,
    relaxed_time_s,
)

FRAME_S = 0.05
TAU_S = 6.0
MU, SIGMA = 2.6, 0.8  # extension-like feature, µm
MU2, SIGMA2 = 1.0, 0.2  # profile-size-like feature, µm
RHO = 0.64  # their correlation


def ou(rng: np.random.Generator, n: int, mu: float, sigma: float,
       start: float | None) -> np.ndarray:
    """OU trace with correlation time TAU_S sampled every FRAME_S; stationary start if None."""
    a = math.exp(-FRAME_S / TAU_S)
    kick = sigma * math.sqrt(1 - a * a) * rng.standard_normal(n)
    kick[0] = rng.normal(0.0, sigma) if start is None else start - mu
    return mu + lfilter([1.0], [1.0, -a], kick)  # x_k − μ = a·(x_(k−1) − μ) + kick_k


def pair(rng: np.random.Generator, n: int, start_sigmas: float | None
         ) -> tuple[np.ndarray, np.ndarray]:
    """(extension, profile size) traces: unit OU processes u, v (same τ), e = μ + σu,
    s = μ₂ + σ₂(ρu + √(1−ρ²)v) — jointly OU with correlation ρ; both started ``start_sigmas``
    of their σ out (stationary if None)."""
    c = math.sqrt(1 - RHO * RHO)
    u0 = v0 = None
    if start_sigmas is not None:
        u0, v0 = start_sigmas, start_sigmas * (1 - RHO) / c
    u, v = ou(rng, n, 0.0, 1.0, u0), ou(rng, n, 0.0, 1.0, v0)
    return MU + SIGMA * u, MU2 + SIGMA2 * (RHO * u + c * v)


def exact_reference(q: float = RELAXED_QUANTILE) -> CoilReference:
    return CoilReference(MU + norm.ppf(q) * SIGMA, MU2 + norm.ppf(q) * SIGMA2, q, 10**6)


def test_reference_is_the_quantile_of_equilibrium_samples():
    rng = np.random.default_rng(3)
    e, s = rng.normal(MU, SIGMA, 20000), rng.normal(MU2, SIGMA2, 20000)
    ref = coil_reference(e, s, 0.95)
    want = exact_reference(0.95)
    assert ref.max_extension_um == pytest.approx(want.max_extension_um, abs=0.03)
    assert ref.max_sigma_um == pytest.approx(want.max_sigma_um, abs=0.01)
    with pytest.raises(ValueError, match="20"):
        coil_reference(e[:10], s[:10])
    with pytest.raises(ValueError, match="quantile"):
        coil_reference(e, s, 1.0)


@pytest.mark.parametrize("q", [RELAXED_QUANTILE, 0.5])
def test_equilibrium_traces_pass_at_the_floor_as_often_as_theory_says(q):
    """Started in equilibrium, the trace passes at the floor iff both window means are below
    the limits: for an OU window mean of n frames, P = Φ(z·σ/σ_mean) per feature (z = Φ⁻¹(q));
    at the median 1/2 per feature, whatever the window (one check: no hold)."""
    crit = RelaxedCriterion(exact_reference(q), window_s=1.0, floor_s=2.0, hold_s=0.0)
    n_win = crit.window_frames(FRAME_S)
    a = math.exp(-FRAME_S / TAU_S)
    i = np.arange(n_win)
    ratio = math.sqrt(np.sum(a ** np.abs(i[:, None] - i[None, :]))) / n_win  # σ_mean / σ
    zm = norm.ppf(q) / ratio  # the limit in units of the window mean's σ
    p_both = float(multivariate_normal([0.0, 0.0], [[1.0, RHO], [RHO, 1.0]]).cdf([zm, zm]))
    rng = np.random.default_rng(11)
    n_traces, n = 600, round(2.0 / FRAME_S) + 1
    t = np.arange(n) * FRAME_S
    at_floor = 0
    for _ in range(n_traces):
        e, s = pair(rng, n, None)
        at_floor += relaxed_time_s(t, e, s, crit, FRAME_S) == pytest.approx(2.0)
    se = math.sqrt(p_both * (1 - p_both) / n_traces)
    assert abs(at_floor / n_traces - p_both) < 3.5 * se
    if q == 0.5:  # at the median: whatever the window
        assert p_both == pytest.approx(0.25 + math.asin(RHO) / (2 * math.pi), abs=1e-3)
    else:  # the criterion barely selects among equilibrium states
        assert p_both > 0.9


@pytest.mark.parametrize("floor_s", [2.0, 4.0])
def test_never_before_the_floor(floor_s):
    crit = RelaxedCriterion(exact_reference(), window_s=1.0, floor_s=floor_s)
    rng = np.random.default_rng(5)
    t = np.arange(800) * FRAME_S
    stops = np.array([relaxed_time_s(t, *pair(rng, t.size, None), crit, FRAME_S)
                      for _ in range(50)])
    assert np.sum(np.isfinite(stops)) >= 40  # equilibrium traces do pass
    assert np.all(stops[np.isfinite(stops)] >= floor_s - 1e-9)
    h = crit.history_frames(FRAME_S)
    coil = np.full(h, MU - 0.1 * SIGMA), np.full(h, MU2 - 0.1 * SIGMA2)
    assert not is_relaxed(floor_s - 0.01, *coil, crit, FRAME_S)
    assert is_relaxed(floor_s, *coil, crit, FRAME_S)


def _stops(rng, amplitude_sigmas: float, q: float, hold_s: float, n_traces: int = 300
           ) -> tuple[np.ndarray, np.ndarray]:
    """Stop times (s) of traces started ``amplitude_sigmas`` out, and the extension in the
    frame after each stop (the field-on frame of the stretch), in σ from μ."""
    crit = RelaxedCriterion(exact_reference(q), window_s=1.0, floor_s=2.0, hold_s=hold_s)
    n = round(80.0 / FRAME_S)
    t = np.arange(n) * FRAME_S
    stops, field_on = [], []
    for _ in range(n_traces):
        e, s = pair(rng, n, amplitude_sigmas)
        tr = relaxed_time_s(t, e, s, crit, FRAME_S)
        stops.append(tr)
        k = round(tr / FRAME_S) + 1 if np.isfinite(tr) else n
        field_on.append((e[k] - MU) / SIGMA if k < n else math.nan)
    return np.array(stops), np.array(field_on)


def test_held_within_the_limit_the_stopped_molecule_is_a_draw_from_the_equilibrium():
    """Started 8σ out, a molecule left to relax for long (the fixed protocol, for a molecule
    that relaxes well before its end) starts its stretch at a draw from the equilibrium N(μ, σ²).
    A first passage under the 95 % limit (no hold) stops it at the limit instead: the median
    stopped molecule is beyond the equilibrium's upper quartile (μ + 0.674σ) — the failure
    measured on the twin. Under the median (no hold) it is inside the interquartile range but
    below μ (both window means must dip) and narrower than the equilibrium. Held within the 95 %
    limit for the correlation time τ, it has forgotten the crossing: median within 0.2σ of μ,
    spread within 20 % of σ."""
    q3 = norm.ppf(0.75)
    _, at_edge = _stops(np.random.default_rng(7), 8.0, 0.95, 0.0)
    _, median_stop = _stops(np.random.default_rng(7), 8.0, 0.5, 0.0)
    stops, held = _stops(np.random.default_rng(7), 8.0, RELAXED_QUANTILE, TAU_S)
    assert np.all(np.isfinite(at_edge)) and np.all(np.isfinite(held))
    assert np.median(at_edge) > q3
    assert -q3 < np.nanmedian(median_stop) < 0.0
    assert np.nanstd(median_stop) < 0.6
    assert abs(np.median(held)) < 0.2
    assert 0.8 < np.std(held) < 1.2


def test_the_stop_moves_by_tau_per_e_fold_of_the_initial_excess():
    """Starting e times further out delays the stop by τ (the trace started at A·e is, after τ,
    a trace started at A up to a (1 − e^−2) variance deficit)."""
    t1, _ = _stops(np.random.default_rng(21), 6.0, 0.95, 0.0)
    t2, _ = _stops(np.random.default_rng(22), 6.0 * math.e, 0.95, 0.0)
    assert np.all(np.isfinite(t1)) and np.all(np.isfinite(t2))
    shift = np.median(t2) - np.median(t1)
    assert shift == pytest.approx(TAU_S, rel=0.15)


def test_window_needs_half_its_frames_measured_and_bad_settings_are_refused():
    crit = RelaxedCriterion(exact_reference(), window_s=1.0, floor_s=2.0, hold_s=0.0)
    e = np.full(20, MU - 0.1 * SIGMA)
    s = np.full(20, MU2 - 0.1 * SIGMA2)
    e[:11] = np.nan
    assert not is_relaxed(3.0, e, s, crit, FRAME_S)
    e[:10] = MU - 0.1 * SIGMA
    assert is_relaxed(3.0, e, s, crit, FRAME_S)
    held = RelaxedCriterion(exact_reference(), window_s=1.0, floor_s=2.0, hold_s=1.0)
    assert held.history_frames(FRAME_S) == 40
    assert not is_relaxed(3.0, e, s, held, FRAME_S)  # 20 frames: no history yet
    e40, s40 = np.full(40, MU - 0.1 * SIGMA), np.full(40, MU2 - 0.1 * SIGMA2)
    assert is_relaxed(3.0, e40, s40, held, FRAME_S)
    e40[0] = MU + 100 * SIGMA  # the oldest window of the hold was out of the limits
    assert not is_relaxed(3.0, e40, s40, held, FRAME_S)
    with pytest.raises(ValueError, match="hold_s"):
        RelaxedCriterion(exact_reference(), hold_s=-1.0)
    with pytest.raises(ValueError, match="floor_s"):
        RelaxedCriterion(exact_reference(), window_s=2.0, floor_s=1.0)
    with pytest.raises(ValueError, match="window_s"):
        RelaxedCriterion(exact_reference(), window_s=0.0)
    with pytest.raises(ValueError, match="1-D"):
        relaxed_time_s(np.arange(3.0), np.zeros(2), np.zeros(3), crit, FRAME_S)


def test_the_trace_function_applies_the_per_frame_rule_to_every_window():
    """relaxed_time_s (running sums) = the first frame at which is_relaxed (what the protocol
    calls each frame) holds, with missing frames."""
    crit = RelaxedCriterion(exact_reference(), window_s=0.5, floor_s=1.0, hold_s=0.5)
    rng = np.random.default_rng(2)
    t = np.arange(300) * FRAME_S
    for _ in range(30):
        e, s = pair(rng, t.size, 4.0)
        e[rng.random(t.size) < 0.3] = np.nan
        h = crit.history_frames(FRAME_S)
        first = next((t[k] for k in range(h - 1, t.size)
                      if is_relaxed(t[k], e[k - h + 1:k + 1], s[k - h + 1:k + 1], crit,
                                    FRAME_S)), math.nan)
        got = relaxed_time_s(t, e, s, crit, FRAME_S)
        assert got == pytest.approx(first, nan_ok=True)
