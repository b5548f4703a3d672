"""The trap protocol in the twin: the paper's trapping results (short, seeded versions; the
full-length runs are in benchmarks/paper_trap.py)."""

from __future__ import annotations

import numpy as np
import pytest

from ekstretch.control.controllers import ProportionalController
from ekstretch.control.tuning import run_trap
from ekstretch.protocols.trap import TrapParams


def _run(twin, preset, vs, gain, hold_s, loop_timing="asap", seed=1, **ov):
    s, ins, cal = twin(preset, seed, **ov)
    ctrl = ProportionalController(gain, vs, s.device.electronics.v_max_V)
    params = TrapParams(vs_V=vs, hold_s=hold_s, roi_px=s.tracking.roi_px,
                        search_px=s.tracking.search_px, max_jump_um=s.tracking.jump_um)
    run = run_trap(ins, s, cal, params, ctrl, loop_timing)
    return s, ins, run


def test_bead_held_at_20V_with_sub_micron_sigma(twin):
    s, ins, run = _run(twin, "bead190", 20.0, 1.1, 60.0)
    sm = run.summary
    assert sm["stop_reason"] == "completed" and not sm["lost"]
    assert sm["trapped_s"] >= 60.0
    assert sm["sigma_x_um"] < 1.0
    # the tracker follows the true bead: same object all along, sub-0.2 µm error
    hold = run.records["state"] == "hold"
    assert len(np.unique(run.records["true_id"][hold])) == 1
    err = run.records["x_um"][hold] - run.records["true_x_um"][hold]
    assert np.sqrt(np.nanmean(err**2)) < 0.05
    # the fitted diffusion coefficient is the configured one
    assert sm["diffusion_um2_per_s"] == pytest.approx(s.object.diffusion_um2_per_s, rel=0.15)
    assert ins.output.v == (0.0, 0.0)  # outputs at 0 V after the run
    phases = [e["to_state"] for e in run.docs if e["doc"] == "transition"]
    assert phases[:3] == ["search", "capture", "hold"]


def test_without_feedback_the_bead_escapes_along_x(twin):
    s, ins, run = _run(twin, "bead190", 20.0, 0.0, 60.0)
    sm = run.summary
    assert sm["stop_reason"] == "escaped"
    assert 0 < sm["escape_s"] < 15.0
    hold = run.records["state"] == "hold"
    x = run.records["x_um"][hold]
    y = run.records["y_um"][hold]
    assert abs(x[-1]) > 10.0 and abs(x[-1]) > abs(y[-1])  # along the elongational axis


def test_t4_held_at_20V(twin):
    s, ins, run = _run(twin, "t4", 20.0, 2.2, 20.0)
    sm = run.summary
    assert sm["stop_reason"] == "completed"
    assert sm["sigma_x_um"] < 1.0 and sm["sigma_y_um"] < 1.5


def test_high_voltage_high_gain_is_tighter(twin):
    """150 V and 13.3 V/µm (10 ms frames, the paper's fastest loop) vs 20 V and 1.1 V/µm."""
    s, ins, tight = _run(twin, "bead190", 150.0, 13.3, 10.0,
                         timing={"frame_s": 0.01, "exposure_s": 0.002, "dt_s": 2.5e-4},
                         tracking={"search_px": 400})
    s2, ins2, loose = _run(twin, "bead190", 20.0, 1.1, 10.0)
    assert tight.summary["stop_reason"] == "completed"
    assert tight.summary["sigma_x_um"] < 0.5 * loose.summary["sigma_x_um"]
    # y confinement improves with the stretching voltage (the compressional well), not gain
    assert tight.summary["sigma_y_um"] < loose.summary["sigma_y_um"]


def test_frame_timing_matches_ar2_theory_in_linear_region(twin):
    """Near-instantaneous sampling (1 ms exposure of 35 ms frames), `frame` timing: σx equals
    the exact one-frame-delay AR(2) theory within 10 % (calibrated parameters)."""
    from ekstretch.analysis.theory import trap_sigma_x_theory

    s, ins, run = _run(twin, "bead190", 50.0, 4.0, 120.0, loop_timing="frame", seed=3,
                       **{"timing": {"frame_s": 0.035, "exposure_s": 0.001}})
    sm = run.summary
    theory = trap_sigma_x_theory(4.0, sm["drift_um_per_s_per_V"], sm["strain_rate_per_s"],
                                 s.object.diffusion_um2_per_s, 0.035, delay_frames=1)
    assert sm["sigma_x_um"] == pytest.approx(theory, rel=0.10)
