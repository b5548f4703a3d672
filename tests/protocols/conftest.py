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
