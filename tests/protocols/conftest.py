"""Helpers for protocol tests: twin instruments with a ground-truth calibration."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from ekstretch.config import load_settings
from ekstretch.protocols.backend import make_instrument


@dataclass(frozen=True)
class TruthCalibration:
    """The twin's true stagnation point and coefficients (tests of everything but calibration)."""

    stagnation_px: tuple[float, float]
    strain_rate_per_s_per_V: float
    drift_um_per_s_per_V: float


def truth_calibration(mic) -> TruthCalibration:
    mu = abs(mic.settings.object.mobility_um2_per_V_s)
    c = mic.field_coefficients
    return TruthCalibration(mic.stagnation_px, c.strain_rate_per_V * mu, c.drift_per_V * mu)


@pytest.fixture
def twin():
    """Factory: (preset, seed, **overrides) → (settings, instrument, truth calibration)."""

    def make(preset: str = "bead190", seed: int = 1, **overrides):
        s = load_settings(preset, overrides={"seed": seed, **overrides})
        ins = make_instrument(s)
        return s, ins, truth_calibration(ins.microscope)

    return make


def write_truth_calibration(path, preset: str, seed: int = 1, **overrides):
    """A calibration.json holding the twin's true values (skips the calibration run)."""
    import datetime

    from ekstretch import __version__
    from ekstretch.physics.microscope import SimulatedMicroscope
    from ekstretch.tracking.calibration import Calibration

    s = load_settings(preset, overrides={"seed": seed, **overrides})
    mic = SimulatedMicroscope(s, inflow=False)
    t = truth_calibration(mic)
    cal = Calibration(
        stagnation_px=t.stagnation_px, stagnation_sigma_px=(0.0, 0.0), pixel_um=mic.pixel_um,
        strain_rate_per_s_per_V=t.strain_rate_per_s_per_V,
        drift_um_per_s_per_V=t.drift_um_per_s_per_V, voltage_V=0.0, method="truth",
        n_tracks=0, timestamp=datetime.datetime.now(datetime.UTC).isoformat(),
        software_version=__version__,
    )
    cal.to_json(path)
    return path
