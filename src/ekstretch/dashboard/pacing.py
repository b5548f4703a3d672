"""``--realtime``: pace the twin's virtual clock to wall time (demos, a watched dashboard).

The wrapper blocks in ``next_frame`` — where a real camera blocks — until the wall clock has
caught up with the frame's arrival on the virtual clock, so neither the loop's processing time
nor its overhead measurement includes the wait. When the simulation itself runs slower than
real time the pacing simply never waits.
"""

from __future__ import annotations

import time
from typing import Any

from ekstretch.hardware.base import Frame


class RealtimeCamera:
    """A camera whose frames arrive no earlier than wall time allows (``speed`` × real time).

    Every other attribute is the wrapped camera's. When the simulation falls more than
    ``max_lag_s`` behind wall time (e.g. compiling on the first frame) the pacing re-anchors
    instead of racing to catch up, so frames never arrive faster than ``speed`` × real time
    for long.
    """

    max_lag_s = 0.1

    def __init__(self, camera: Any, clock: Any, speed: float = 1.0) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self._camera = camera
        self._clock = clock
        self.speed = speed
        self._origin: tuple[float, float] | None = None  # (virtual, wall)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._camera, name)

    def start_sequence(self) -> None:
        """Start the wrapped camera; pacing restarts from here."""
        self._camera.start_sequence()
        self._origin = None

    def next_frame(self, timeout_s: float) -> Frame:
        """The wrapped camera's next frame, released at its wall-clock time."""
        if self._origin is None:
            self._origin = (self._clock.now(), time.perf_counter())
        frame = self._camera.next_frame(timeout_s)
        v0, w0 = self._origin
        due = w0 + (frame.t_available_s - v0) / self.speed
        now = time.perf_counter()
        left = due - now
        if left > 0:
            time.sleep(left)
        elif left < -self.max_lag_s:  # fell behind (a slow step): re-anchor, never burst
            self._origin = (frame.t_available_s, now)
        return frame


def pace_instrument(instrument: Any, speed: float = 1.0) -> bool:
    """Wrap a twin instrument's camera in :class:`RealtimeCamera` (in place); returns False
    (nothing done) for an instrument that already runs on wall time."""
    from ekstretch.clock import VirtualClock

    if not isinstance(instrument.clock, VirtualClock):
        return False
    instrument.camera = RealtimeCamera(instrument.camera, instrument.clock, speed)
    return True
