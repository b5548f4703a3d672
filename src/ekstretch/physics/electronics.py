"""DAQ + high-voltage amplifier model.

A requested electrode voltage is clamped to the amplifier's unipolar range [0, v_max] and
reaches the electrode with a finite slew rate. Because the slew (60 V/µs) is far faster than
any frame, the ramp is represented exactly in its time integral: a change of a channel from
V_a to V_b written at time t acts as a step of that channel at ``t + |V_b − V_a| / (2·slew)``;
the two channels ramp independently, so a write that changes them by different amounts
becomes two successive steps (the smaller change first). The loop's latency is not modelled
here: a voltage acts from the moment it is written (plus this half ramp).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field


@dataclass(frozen=True)
class AmplifierModel:
    """Gain, range and slew rate of the two output channels (V, V/V, V/µs)."""

    v_max_V: float = 200.0
    gain_V_per_V: float = 20.0
    slew_rate_V_per_us: float = 60.0

    def __post_init__(self) -> None:
        for name in ("v_max_V", "gain_V_per_V", "slew_rate_V_per_us"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")

    def clamp(self, v: float) -> float:
        """The electrode voltage the amplifier can produce for a request v, V."""
        if not math.isfinite(v):
            return 0.0
        return float(min(max(v, 0.0), self.v_max_V))

    def daq_volts(self, v_electrode: float) -> float:
        """DAQ output voltage that produces an electrode voltage, V."""
        return self.clamp(v_electrode) / self.gain_V_per_V


@dataclass
class VoltageSchedule:
    """Piecewise-constant electrode voltages (V1, V2) in time (s), as the electrodes see them.

    ``write(t, v1, v2)`` appends a change; ``segments(t0, t1)`` yields (start, end, v1, v2)
    pieces that tile [t0, t1]. Writes must be made in non-decreasing time order. Reading does
    not change the schedule; call :meth:`forget_before` to drop history that is no longer
    needed (the simulated microscope does, as its world time advances).
    """

    amplifier: AmplifierModel = field(default_factory=AmplifierModel)
    _times: list[float] = field(default_factory=lambda: [0.0])
    _v: list[tuple[float, float]] = field(default_factory=lambda: [(0.0, 0.0)])
    _last_write_s: float = 0.0

    def write(self, t_s: float, v1: float, v2: float) -> tuple[float, float]:
        """Request (v1, v2) at time t_s; returns the clamped electrode voltages."""
        if t_s < self._last_write_s - 1e-12:
            raise ValueError(f"voltage writes must be time-ordered: {t_s} < {self._last_write_s}")
        self._last_write_s = t_s
        a1, a2 = self.amplifier.clamp(v1), self.amplifier.clamp(v2)
        p1, p2 = self._v[-1]
        if (a1, a2) == (p1, p2):
            return a1, a2
        d1, d2 = abs(a1 - p1), abs(a2 - p2)
        if abs(d1 - d2) > 1e-9 * max(d1, d2) and d1 > 0 and d2 > 0:
            # each channel steps at its own half-ramp time: the smaller change first (changes
            # equal but for rounding, as in P feedback's ±G·x, stay one step)
            small = min(d1, d2) / (2 * self.amplifier.slew_rate_V_per_us * 1e6)
            self._step(t_s + small, (a1, p2) if d1 < d2 else (p1, a2))
        ramp = max(d1, d2) / (2 * self.amplifier.slew_rate_V_per_us * 1e6)
        self._step(t_s + ramp, (a1, a2))
        return a1, a2

    def _step(self, t_eff: float, v: tuple[float, float]) -> None:
        """Voltages v from t_eff on; a change still pending at or after t_eff is replaced."""
        if t_eff <= self._times[-1]:
            self._v[-1] = v
        else:
            self._times.append(t_eff)
            self._v.append(v)

    def at(self, t_s: float) -> tuple[float, float]:
        """Electrode voltages in force at time t_s."""
        i = bisect_right(self._times, t_s) - 1
        return self._v[max(i, 0)]

    def segments(self, t0: float, t1: float) -> list[tuple[float, float, float, float]]:
        """Pieces (start, end, v1, v2) of constant voltage covering [t0, t1]."""
        times = self._times
        v = self._v
        n = len(times)
        out = []
        i = max(bisect_right(times, t0) - 1, 0)
        start = t0
        while start < t1:
            end = times[i + 1] if i + 1 < n else t1
            if end > t1:
                end = t1
            if end > start:
                out.append((start, end, *v[i]))
            start = end
            i += 1
        return out

    def forget_before(self, t_s: float) -> None:
        """Drop history older than t_s (keeps memory bounded on long runs)."""
        i = bisect_right(self._times, t_s) - 1
        if i > 0:
            del self._times[:i]
            del self._v[:i]

    def mean(self, t0: float, t1: float) -> tuple[float, float]:
        """Time-averaged (V1, V2) over [t0, t1]."""
        segs = self.segments(t0, t1)
        if not segs:
            return self.at(t0)
        total = sum(e - s for s, e, _, _ in segs)
        m1 = sum((e - s) * a for s, e, a, _ in segs) / total
        m2 = sum((e - s) * b for s, e, _, b in segs) / total
        return m1, m2
