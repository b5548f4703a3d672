"""Control laws: pure functions of the measured state, behind one small interface.

The paper's proportional law (V in volts, x in µm, G in V/µm)::

    V1 = Vs + G·(x − x_set),   V2 = Vs − G·(x − x_set)

each clamped to the amplifier's unipolar range [0, v_max]. With a positive G an object at
x > 0 gets V1 > V2, which drifts it towards −x (the device's restoring sign).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ekstretch.control.inputs import ControlInput
from ekstretch.control.predictive import PredictiveController, predictive_params


def proportional_voltages(
    x_um: float, setpoint_um: float, vs_V: float, gain_V_per_um: float, v_max_V: float
) -> tuple[float, float]:
    """The paper's law, clamped to [0, v_max_V]; returns (V1, V2) in V."""
    u = gain_V_per_um * (x_um - setpoint_um)
    v1 = min(max(vs_V + u, 0.0), v_max_V)
    v2 = min(max(vs_V - u, 0.0), v_max_V)
    return v1, v2


class Controller(Protocol):
    """A feedback law: one update per frame, returns (V1, V2) in V.

    ``target`` (a :class:`~ekstretch.engine.commands.Feedback`: Vs, set-point, optional gain)
    is an input of each call; the run engine calls ``update`` exactly once per frame in which
    the protocol asks for feedback, and ``reset`` when feedback resumes after open-loop frames.
    """

    v_max_V: float

    def reset(self) -> None:
        """Forget internal state (new object, or voltages it did not choose were applied)."""
        ...

    def update(self, inp: ControlInput, target: Any = None) -> tuple[float, float]:
        """Voltages for this frame's measurement."""
        ...


@dataclass
class ProportionalController:
    """The paper's proportional feedback on x.

    When the object is not found the correction is dropped (V1 = V2 = Vs): the compressional
    well keeps y, and the loop's loss handling decides what happens next.
    """

    gain_V_per_um: float
    vs_V: float
    v_max_V: float
    setpoint_um: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.gain_V_per_um) and self.gain_V_per_um >= 0):
            raise ValueError(f"gain_V_per_um must be ≥ 0, got {self.gain_V_per_um}")
        if not 0 <= self.vs_V <= self.v_max_V:
            raise ValueError(f"vs_V={self.vs_V} must lie in [0, {self.v_max_V}] V")

    def reset(self) -> None:
        """Stateless: nothing to forget."""

    def update(self, inp: ControlInput, target: Any = None) -> tuple[float, float]:
        """V1, V2 for the measured x; ``target`` (a Feedback) gives Vs, the set-point and
        optionally the gain for this frame (default: the constructor's)."""
        vs, sp, g = self.vs_V, self.setpoint_um, self.gain_V_per_um
        if target is not None:
            vs, sp = target.vs_V, target.setpoint_um
            if target.gain_V_per_um is not None:
                g = target.gain_V_per_um
        if not inp.found or not np.isfinite(inp.x_um):
            return min(max(vs, 0.0), self.v_max_V), min(max(vs, 0.0), self.v_max_V)
        return proportional_voltages(inp.x_um, sp, vs, g, self.v_max_V)


CONTROLLERS: dict[str, type] = {
    "proportional": ProportionalController,
    "predictive": PredictiveController,
}


def make_controller(
    name: str, gain_V_per_um: float, vs_V: float, v_max_V: float, **params: Any
) -> Controller:
    """A controller by name (``--controller``); ``params`` go to its constructor.

    Controllers without a gain (``predictive``) ignore ``gain_V_per_um``; their model numbers
    come in ``params`` (see :func:`controller_params`).
    """
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ValueError(
            f"unknown controller {name!r}; available: {', '.join(sorted(CONTROLLERS))}"
        ) from None
    if "gain_V_per_um" in inspect.signature(cls).parameters:
        params = {"gain_V_per_um": gain_V_per_um, **params}
    return cls(vs_V=vs_V, v_max_V=v_max_V, **params)


def controller_params(name: str, settings: Any, calibration: Any) -> dict[str, Any]:
    """Extra constructor arguments a controller needs from the settings and calibration
    (none for ``proportional``; the model for ``predictive``)."""
    if name == "predictive":
        return predictive_params(settings, calibration)
    return {}
