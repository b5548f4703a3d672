"""DAQ + amplifier model: clamping, slew-limited ramps as exact time integrals, schedules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ekstretch.physics.electronics import AmplifierModel, VoltageSchedule

SLEW = 60.0e6  # V/s


def _ramp_integral(t_write: float, va: float, vb: float, t0: float, t1: float) -> float:
    """Exact ∫ V dt over [t0, t1] of a slew-limited change va → vb starting at t_write."""
    t_ramp = abs(vb - va) / SLEW

    def v(t: float) -> float:
        if t <= t_write:
            return va
        if t >= t_write + t_ramp:
            return vb
        return va + math.copysign(SLEW, vb - va) * (t - t_write)

    # piecewise linear: integrate exactly on the breakpoints inside [t0, t1]
    pts = sorted({t0, t1, *(p for p in (t_write, t_write + t_ramp) if t0 < p < t1)})
    return sum(0.5 * (v(a) + v(b)) * (b - a) for a, b in zip(pts[:-1], pts[1:], strict=True))


def test_clamp_to_unipolar_range() -> None:
    amp = AmplifierModel(v_max_V=200.0)
    assert amp.clamp(-5.0) == 0.0
    assert amp.clamp(0.0) == 0.0
    assert amp.clamp(123.4) == 123.4
    assert amp.clamp(200.0) == 200.0
    assert amp.clamp(250.0) == 200.0
    assert amp.daq_volts(100.0) == pytest.approx(5.0)
    assert amp.daq_volts(1e6) == pytest.approx(10.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_request_gives_zero(bad) -> None:
    amp = AmplifierModel()
    assert amp.clamp(bad) == 0.0
    sched = VoltageSchedule(amp)
    assert sched.write(0.1, bad, 50.0) == (0.0, 50.0)
    assert sched.at(0.2) == (0.0, 50.0)


@pytest.mark.parametrize("field", ["v_max_V", "gain_V_per_V", "slew_rate_V_per_us"])
def test_amplifier_parameters_must_be_positive(field) -> None:
    with pytest.raises(ValueError, match=field):
        AmplifierModel(**{field: 0.0})


def test_write_returns_clamped_values_and_schedule_holds_them() -> None:
    sched = VoltageSchedule(AmplifierModel(v_max_V=150.0))
    assert sched.write(0.01, 300.0, -20.0) == (150.0, 0.0)
    assert sched.at(0.02) == (150.0, 0.0)
    assert sched.at(0.005) == (0.0, 0.0)


@pytest.mark.parametrize(
    ("va", "vb", "frac"),
    [(0.0, 200.0, 0.25), (200.0, 0.0, 0.5), (20.0, 35.0, 0.9), (50.0, 49.0, 0.0)],
)
def test_mean_equals_exact_integral_of_slew_limited_ramp(va, vb, frac) -> None:
    t0, t1 = 1.0, 1.035
    sched = VoltageSchedule()
    sched.write(0.5, va, va)
    tw = t0 + frac * (t1 - t0)
    sched.write(tw, vb, vb)
    m1, m2 = sched.mean(t0, t1)
    exact = _ramp_integral(tw, va, vb, t0, t1) / (t1 - t0)
    assert m1 == pytest.approx(exact, rel=1e-12, abs=1e-12)
    assert m2 == pytest.approx(exact, rel=1e-12, abs=1e-12)
    # the ramp matters at this precision: a plain step at the write time is off
    step = (va * (tw - t0) + vb * (t1 - tw)) / (t1 - t0)
    assert abs(step - exact) > 1e-9


def test_mean_of_feedback_write_with_opposite_changes_is_exact() -> None:
    """P control moves V1 and V2 by ±G·x: equal magnitudes, both ramps exact."""
    t0, t1 = 0.001, 0.011
    sched = VoltageSchedule()
    sched.write(0.0, 20.0, 20.0)  # its own ramp is over before t0
    sched.write(0.004, 26.0, 14.0)
    m1, m2 = sched.mean(t0, t1)
    assert m1 == pytest.approx(_ramp_integral(0.004, 20.0, 26.0, t0, t1) / 0.01, rel=1e-12)
    assert m2 == pytest.approx(_ramp_integral(0.004, 20.0, 14.0, t0, t1) / 0.01, rel=1e-12)


def test_mean_of_unequal_two_channel_change_is_exact() -> None:
    t0, t1 = 0.0, 0.001
    sched = VoltageSchedule()
    sched.write(0.0005, 200.0, 20.0)
    m1, m2 = sched.mean(t0, t1)
    assert m1 == pytest.approx(_ramp_integral(0.0005, 0.0, 200.0, t0, t1) / 0.001, rel=1e-9)
    assert m2 == pytest.approx(_ramp_integral(0.0005, 0.0, 20.0, t0, t1) / 0.001, rel=1e-9)


def test_writes_must_be_time_ordered() -> None:
    sched = VoltageSchedule()
    sched.write(1.0, 10.0, 10.0)
    sched.write(1.0, 12.0, 12.0)  # same time is fine
    with pytest.raises(ValueError, match="time-ordered"):
        sched.write(0.999, 5.0, 5.0)
    # the refused write left the schedule unchanged
    assert sched.at(2.0) == (12.0, 12.0)


def test_segments_tile_the_interval() -> None:
    rng = np.random.default_rng(3)
    sched = VoltageSchedule()
    times = np.sort(rng.uniform(0.0, 1.0, 40))
    for t in times:
        sched.write(float(t), *rng.uniform(0, 200, 2))
    for t0, t1 in ((0.0, 0.3), (0.3, 0.3001), (0.3001, 0.77), (0.77, 2.0)):
        segs = sched.segments(t0, t1)
        assert segs[0][0] == t0 and segs[-1][1] == t1
        for (_s, e, *_), (s2, *_rest) in zip(segs[:-1], segs[1:], strict=True):
            assert e == s2
        assert all(e > s for s, e, *_ in segs)
        assert sum(e - s for s, e, *_ in segs) == pytest.approx(t1 - t0, rel=1e-12)
        # each piece carries the voltage in force at its midpoint
        for s, e, v1, v2 in segs:
            assert sched.at(0.5 * (s + e)) == (v1, v2)


def test_mean_of_empty_interval_is_the_current_voltage() -> None:
    sched = VoltageSchedule()
    sched.write(0.1, 30.0, 40.0)
    assert sched.mean(0.5, 0.5) == (30.0, 40.0)


def test_repeated_identical_write_changes_nothing() -> None:
    sched = VoltageSchedule()
    sched.write(0.1, 30.0, 40.0)
    before = sched.segments(0.0, 1.0)
    sched.write(0.5, 30.0, 40.0)
    assert sched.segments(0.0, 1.0) == before
