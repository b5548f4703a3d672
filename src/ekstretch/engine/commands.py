"""What a protocol sees each frame (:class:`Observation`) and what it answers (:class:`Command`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True, slots=True)
class Observation:
    """The tracker's answer for one frame (µm relative to the stagnation point, ADU).

    ``status`` is the tracker's word ('ok', 'found', 'searching', 'lost_edge', …); ``measurement``
    the tracker's result object (cluster box, pixels) for overlays and screening; ``flags`` the
    tracker's identity flags ('merged', 'jumped', … comma-separated, '' when clean).
    """

    found: bool
    x_um: float = float("nan")
    y_um: float = float("nan")
    extension_um: float = float("nan")
    intensity_adu: float = float("nan")
    status: str = "ok"
    measurement: Any = None
    flags: str = ""


@dataclass(frozen=True, slots=True)
class Feedback:
    """Closed-loop request: hold x at ``setpoint_um`` at stretching voltage ``vs_V``.

    The engine calls the controller exactly once per frame with these as inputs.
    ``gain_V_per_um`` overrides the controller's own gain (None: its own).
    ``feedforward`` = (strain_rate_per_s, drift_um_per_s_per_V) adds the open-loop drive that
    moves the set-point at ``setpoint_velocity_um_per_s`` against the flow ε̇·x (a moving
    set-point, e.g. sorting).
    """

    vs_V: float
    setpoint_um: float = 0.0
    gain_V_per_um: float | None = None
    setpoint_velocity_um_per_s: float = 0.0
    feedforward: tuple[float, float] | None = None


@dataclass(frozen=True, slots=True)
class Command:
    """A protocol's answer for one frame.

    Exactly one of ``voltages`` (V1, V2 open loop, V) or ``feedback`` is set. ``roi`` asks the
    engine to move the camera ROI (x0, y0, w, h; sensor px) once the voltages are written.
    ``stop`` ends the run after this frame with ``reason``. ``record`` adds protocol columns to
    this frame's record; ``docs`` are documents (molecule_start/end, event …) emitted in order
    after the frame's record.
    """

    voltages: tuple[float, float] | None = None
    feedback: Feedback | None = None
    roi: tuple[int, int, int, int] | None = None
    stop: bool = False
    reason: str = ""
    record: Mapping[str, Any] = field(default_factory=dict)
    docs: tuple[dict[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if (self.voltages is None) == (self.feedback is None):
            raise ValueError("a Command sets exactly one of voltages= or feedback=")


ZERO = (0.0, 0.0)
"""Both outputs at 0 V."""
