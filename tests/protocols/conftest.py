"""Helpers for protocol tests: twin instruments with a ground-truth calibration."""

from __future__ import annotations

import pytest

from ekstretch.config import load_settings
from ekstretch.protocols.backend import make_instrument
from ekstretch.protocols.calibrate import truth_calibration


@pytest.fixture
def twin():
    """Factory: (preset, seed, **overrides) → (settings, instrument, truth calibration)."""

    def make(preset: str = "bead190", seed: int = 1, **overrides):
        s = load_settings(preset, overrides={"seed": seed, **overrides})
        ins = make_instrument(s)
        return s, ins, truth_calibration(ins.microscope)

    return make
