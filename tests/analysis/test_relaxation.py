"""The relaxed criterion of ``--equilibrate auto`` against synthetic ground truth.

A relaxing molecule is modelled as an Ornstein–Uhlenbeck process (a linear dumbbell): started at
μ + A, its mean relaxes as μ + A·e^(−t/τ) and its stationary distribution is N(μ, σ²), so the
equilibrium reference, the probability that an equilibrium trace passes at the floor and how the
stopping time moves with A are all known exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter
from scipy.stats import norm

from ekstretch.analysis.relaxation import (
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


def ou(rng: np.random.Generator, n: int, mu: float, sigma: float,
       start: float | None) -> np.ndarray:
    """OU trace with correlation time TAU_S sampled every FRAME_S; stationary start if None."""
    a = math.exp(-FRAME_S / TAU_S)
    kick = sigma * math.sqrt(1 - a * a) * rng.standard_normal(n)
    kick[0] = rng.normal(0.0, sigma) if start is None else start - mu
    return mu + lfilter([1.0], [1.0, -a], kick)  # x_k − μ = a·(x_(k−1) − μ) + kick_k


def exact_reference(q: float = 0.95) -> CoilReference:
    return CoilReference(MU + norm.ppf(q) * SIGMA, MU2 + norm.ppf(q) * SIGMA2, q, 10**6)


def test_reference_is_the_quantile_of_equilibrium_samples():
    rng = np.random.default_rng(3)
    e, s = rng.normal(MU, SIGMA, 20000), rng.normal(MU2, SIGMA2, 20000)
    ref = coil_reference(e, s, 0.95)
    want = exact_reference()
    assert ref.max_extension_um == pytest.approx(want.max_extension_um, abs=0.03)
    assert ref.max_sigma_um == pytest.approx(want.max_sigma_um, abs=0.01)
    with pytest.raises(ValueError, match="20"):
        coil_reference(e[:10], s[:10])
    with pytest.raises(ValueError, match="quantile"):
        coil_reference(e, s, 1.0)


def test_equilibrium_traces_pass_at_the_floor_as_often_as_theory_says():
    """Started in equilibrium, the trace passes at the floor iff both window means are below
    the limits: for an OU window mean of n frames, P = Φ(z·σ/σ_mean) per feature."""
    crit = RelaxedCriterion(exact_reference(), window_s=1.0, floor_s=2.0)
    n_win = crit.window_frames(FRAME_S)
    a = math.exp(-FRAME_S / TAU_S)
    i = np.arange(n_win)
    ratio = math.sqrt(np.sum(a ** np.abs(i[:, None] - i[None, :]))) / n_win  # σ_mean / σ
    p_one = norm.cdf(norm.ppf(0.95) / ratio)
    p_both = p_one**2
    rng = np.random.default_rng(11)
    n_traces, n = 600, round(2.0 / FRAME_S) + 1
    t = np.arange(n) * FRAME_S
    at_floor = 0
    for _ in range(n_traces):
        e, s = ou(rng, n, MU, SIGMA, None), ou(rng, n, MU2, SIGMA2, None)
        at_floor += relaxed_time_s(t, e, s, crit, FRAME_S) == pytest.approx(2.0)
    se = math.sqrt(p_both * (1 - p_both) / n_traces)
    assert abs(at_floor / n_traces - p_both) < 3.5 * se
    assert p_both > 0.9  # the criterion barely selects among equilibrium states


@pytest.mark.parametrize("floor_s", [2.0, 4.0])
def test_never_before_the_floor(floor_s):
    crit = RelaxedCriterion(exact_reference(), window_s=1.0, floor_s=floor_s)
    rng = np.random.default_rng(5)
    t = np.arange(200) * FRAME_S
    stops = np.array([relaxed_time_s(t, ou(rng, t.size, MU, SIGMA, None),
                                     ou(rng, t.size, MU2, SIGMA2, None), crit, FRAME_S)
                      for _ in range(50)])
    assert np.sum(np.isfinite(stops)) >= 40  # equilibrium traces do pass
    assert np.all(stops[np.isfinite(stops)] >= floor_s - 1e-9)
    assert not is_relaxed(floor_s - 0.01, np.full(20, MU), np.full(20, MU2), crit)
    assert is_relaxed(floor_s, np.full(20, MU), np.full(20, MU2), crit)


def _stop_times(rng, amplitude_sigmas: float, n_traces: int = 300) -> tuple[np.ndarray, np.ndarray]:
    crit = RelaxedCriterion(exact_reference(), window_s=1.0, floor_s=2.0)
    n = round(40.0 / FRAME_S)
    t = np.arange(n) * FRAME_S
    stops, excess = [], []
    for _ in range(n_traces):
        e = ou(rng, n, MU, SIGMA, MU + amplitude_sigmas * SIGMA)
        s = ou(rng, n, MU2, SIGMA2, MU2 + amplitude_sigmas * SIGMA2)
        tr = relaxed_time_s(t, e, s, crit, FRAME_S)
        stops.append(tr)
        # the true (noise-free) excess of the mean at the stop, in σ
        excess.append(amplitude_sigmas * math.exp(-tr / TAU_S))
    return np.array(stops), np.array(excess)


def test_a_stretched_molecule_stops_once_its_mean_is_back_in_the_equilibrium_distribution():
    """Started 8σ out, the window mean crosses the limit μ + 1.645σ: at the stop the true
    (noise-free) excess of the mean is at most the limit for the median trace, within one
    window-mean noise σ_m above it for 95 % and within 2σ_m for all (σ_m ≈ 0.97σ here)."""
    stops, excess = _stop_times(np.random.default_rng(7), 8.0)
    a = math.exp(-FRAME_S / TAU_S)
    i = np.arange(20)
    sigma_m = math.sqrt(np.sum(a ** np.abs(i[:, None] - i[None, :]))) / 20  # in σ
    z = norm.ppf(0.95)
    assert np.all(np.isfinite(stops))
    assert np.median(excess) <= z
    assert np.quantile(excess, 0.95) <= z + sigma_m
    assert np.all(excess <= z + 2 * sigma_m)


def test_the_stop_moves_by_tau_per_e_fold_of_the_initial_excess():
    """Starting e times further out delays the stop by τ (the trace started at A·e is, after τ,
    a trace started at A up to a (1 − e^−2) variance deficit)."""
    t1, _ = _stop_times(np.random.default_rng(21), 6.0)
    t2, _ = _stop_times(np.random.default_rng(22), 6.0 * math.e)
    shift = np.median(t2) - np.median(t1)
    assert shift == pytest.approx(TAU_S, rel=0.15)


def test_window_needs_half_its_frames_measured_and_bad_settings_are_refused():
    crit = RelaxedCriterion(exact_reference(), window_s=1.0, floor_s=2.0)
    e = np.full(20, MU)
    s = np.full(20, MU2)
    e[:11] = np.nan
    assert not is_relaxed(3.0, e, s, crit)
    e[:10] = MU
    assert is_relaxed(3.0, e, s, crit)
    with pytest.raises(ValueError, match="floor_s"):
        RelaxedCriterion(exact_reference(), window_s=2.0, floor_s=1.0)
    with pytest.raises(ValueError, match="window_s"):
        RelaxedCriterion(exact_reference(), window_s=0.0)
    with pytest.raises(ValueError, match="1-D"):
        relaxed_time_s(np.arange(3.0), np.zeros(2), np.zeros(3), crit, FRAME_S)


def test_the_trace_function_applies_the_per_frame_rule_to_every_window():
    """relaxed_time_s (running sums) = the first frame at which is_relaxed (what the protocol
    calls each frame) holds, with missing frames."""
    crit = RelaxedCriterion(exact_reference(), window_s=0.5, floor_s=1.0)
    rng = np.random.default_rng(2)
    t = np.arange(300) * FRAME_S
    for _ in range(30):
        e = ou(rng, t.size, MU, SIGMA, MU + 4 * SIGMA)
        s = ou(rng, t.size, MU2, SIGMA2, MU2 + 4 * SIGMA2)
        e[rng.random(t.size) < 0.3] = np.nan
        n = crit.window_frames(FRAME_S)
        first = next((t[k] for k in range(n - 1, t.size)
                      if is_relaxed(t[k], e[k - n + 1:k + 1], s[k - n + 1:k + 1], crit)), math.nan)
        got = relaxed_time_s(t, e, s, crit, FRAME_S)
        assert got == pytest.approx(first, nan_ok=True)
