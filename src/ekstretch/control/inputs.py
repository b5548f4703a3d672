"""What a controller sees each frame (:class:`ControlInput`), shared by every control law.

Its own module so that the laws (:mod:`ekstretch.control.controllers`,
:mod:`ekstretch.control.predictive`) depend on it and not on each other.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ControlInput"]


@dataclass(frozen=True)
class ControlInput:
    """What a controller sees each frame.

    Attributes:
        t_s: end of the frame's exposure, s.
        found: whether the tracker found the object.
        x_um, y_um: measured position relative to the stagnation point, µm (NaN if not found).
        frame_s: frame period, s.
        exposure_s: exposure of the frame, s (the position is its average over the exposure).
        delay_s: time from the end of the exposure until the new voltages act, s (asap: readout
            + transfer + processing; frame timing: one frame period).
    """

    t_s: float
    found: bool
    x_um: float
    y_um: float
    frame_s: float
    exposure_s: float = 0.0
    delay_s: float = 0.0
