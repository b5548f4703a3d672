"""Clocks injected into the frame loop: virtual time for the twin, wall time for hardware."""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """A monotonic clock, seconds."""

    def now(self) -> float:
        """Current time, s."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Block (or jump) until time t_s."""
        ...


class VirtualClock:
    """Deterministic simulated time; ``sleep_until`` jumps forward instantly."""

    def __init__(self, t0_s: float = 0.0) -> None:
        self._t = float(t0_s)

    def now(self) -> float:
        """Current virtual time, s."""
        return self._t

    def advance(self, dt_s: float) -> None:
        """Move time forward by dt_s ≥ 0."""
        if dt_s < 0:
            raise ValueError(f"cannot move a clock backwards (dt_s={dt_s})")
        self._t += dt_s

    def sleep_until(self, t_s: float) -> None:
        """Jump to t_s if it lies in the future."""
        if t_s > self._t:
            self._t = t_s


class WallClock:
    """Real time from ``time.perf_counter``, relative to construction."""

    def __init__(self) -> None:
        self._t0 = time.perf_counter()

    def now(self) -> float:
        """Seconds since the clock was made."""
        return time.perf_counter() - self._t0

    def sleep_until(self, t_s: float) -> None:
        """Sleep until t_s (coarse sleep, then a short spin for sub-ms accuracy)."""
        while True:
            left = t_s - self.now()
            if left <= 0:
                return
            if left > 2e-3:
                time.sleep(left - 1e-3)

