"""The physics of the digital twin: the device, the sample, the optics and the camera.

Pure models (arrays in, arrays out; randomness from a ``numpy.random.Generator`` passed in):

* :mod:`.field`, :mod:`.fieldgrid` — the cross-slot's electric field (finite-volume Laplace
  solve, cached) and its interpolation; :mod:`.electronics` — amplifier and voltage schedule;
* :mod:`.brownian`, :mod:`.dna` — Brownian dynamics of beads and bead-spring DNA chains;
  :mod:`.sample` — inflow of molecules from the inlets;
* :mod:`.optics`, :mod:`.camera` — emitters, PSF, photobleaching; the sCMOS sensor.

The twin built from them, :class:`SimulatedMicroscope` (:mod:`.microscope`), is a façade over
:mod:`.world` (objects and dynamics), :mod:`.scene` (one exposure's emitters and ground
truth), :mod:`.render` (PSF and sensor noise) and :mod:`.camera_timing` (ROI, exposure,
frame sequence). Same seed and same calls → the same frames and truth, bit for bit.

Units: µm, s, V (forces pN, fields V/µm per volt). Public here: the twin and what it returns.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ekstretch.physics.microscope import (
        FrameTruth,
        SimFrame,
        SimObject,
        SimulatedMicroscope,
    )

__all__ = ["FrameTruth", "SimFrame", "SimObject", "SimulatedMicroscope"]


def __getattr__(name: str) -> Any:
    # the twin is imported on first use, so that importing one model (e.g. physics.camera)
    # does not load the field solver and the whole simulator
    if name in __all__:
        from ekstretch.physics import microscope

        return getattr(microscope, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
