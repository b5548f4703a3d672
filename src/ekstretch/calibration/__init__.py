"""Calibration of the cross-slot as the camera sees it: where the stagnation point is, how fast
the flow stretches (strain rate per volt of Vs) and how far a voltage difference drives an
object (drift per volt of (V1 − V2)/2), each with its standard error.

Pure cores (arrays in, results out; the acquisition protocols live in
:mod:`ekstretch.protocols.calibrate` and :mod:`ekstretch.protocols.calibrate_instrument`):

* :mod:`~ekstretch.calibration.record` — :class:`Calibration` (``calibration.json``),
  :class:`CalibrationError`, :func:`combine_estimates`, :func:`compare_calibrations`;
* :mod:`~ekstretch.calibration.streak` — the paper's long-exposure streak image: the centre of
  the streak orientation field;
* :mod:`~ekstretch.calibration.held` — the instrument method: one held object, open-loop
  steps between two set-points, a linear regression of its frames → ε̇, stagnation point, c;
* :mod:`~ekstretch.calibration.velocimetry` — tracer velocimetry (trackpy), the twin's
  tracer-sample method.
"""

from ekstretch.calibration.held import AxisFit, HeldFit, fit_held
from ekstretch.calibration.record import (
    Calibration,
    CalibrationError,
    Comparison,
    combine_estimates,
    compare_calibrations,
)
from ekstretch.calibration.streak import (
    OrientationField,
    StreakFit,
    fit_streak_stagnation,
    streak_orientation,
)
from ekstretch.calibration.velocimetry import (
    FlowFit,
    VelocitySamples,
    detect_particles,
    drift_per_volt,
    fit_flow,
    link_tracks,
    velocity_samples,
)

__all__ = [
    "AxisFit",
    "Calibration",
    "CalibrationError",
    "Comparison",
    "FlowFit",
    "HeldFit",
    "OrientationField",
    "StreakFit",
    "VelocitySamples",
    "combine_estimates",
    "compare_calibrations",
    "detect_particles",
    "drift_per_volt",
    "fit_flow",
    "fit_held",
    "fit_streak_stagnation",
    "link_tracks",
    "streak_orientation",
    "velocity_samples",
]
