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


@pytest.fixture
def run_machine():
    """Run a protocol machine on the twin into a run folder (the real engine, writer and
    reader): (root, kind, settings, instrument, calibration, controller, machine, until_s)
    → (RunResult, RunData)."""
    from ekstretch.data.reader import open_run
    from ekstretch.engine.run import ExperimentRun

    def run(root, kind, s, ins, cal, ctrl, machine, until_s=None, plan=None):
        with ExperimentRun.new(root, kind, s, cal, ins, ctrl, plan or {}) as er:
            res = er.run(machine, until_s=until_s)
        return res, open_run(root)

    return run
