"""D from frame increments with the applied drift removed, on synthetic feedback-trapped OU
processes (P control with one frame of latency; a deadbeat predictive controller acting 0.3
frame after read-out) with exposure averaging and known D."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ekstretch.analysis.trap_stats import diffusion_from_increments

FRAME_S = 0.037
N_SUB = 40  # fine steps per frame (exact OU steps)
EXPOSURE_STEPS = 10  # exposure = 10/40 frame = 9.25 ms
RATE = 1.0  # strain rate ε̇, 1/s
DRIFT = 2.3  # µm/(s·V)
D_TRUE = 2.0


def simulate_trap(controller: str, delay_steps: int, n_frames: int, seed: int,
                  loc_noise_um: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact fine-step simulation of dx = (ε̇x + u)dt + √(2D)dW with u = −c·v_diff.

    The voltage computed from the measurement X_n (trapezoid mean of x over the last
    EXPOSURE_STEPS fine steps before t_n, plus white noise) acts from t_n + delay_steps·dt for
    one frame. Returns t_s, measured x, v_diff per frame."""
    rng = np.random.default_rng(seed)
    dt = FRAME_S / N_SUB
    a = math.exp(RATE * dt)
    gain_u = math.expm1(RATE * dt) / RATE  # response of one step to a unit velocity
    noise_sd = math.sqrt(D_TRUE * math.expm1(2 * RATE * dt) / RATE)
    # noise contributions within a frame: x_k = a^k x_0 + Σ_{i<k} a^{k-1-i}(ξ_i + u_i·gain_u)
    k = np.arange(1, N_SUB + 1)
    lower = np.tril(a ** (k[:, None] - 1 - np.arange(N_SUB)[None, :]))
    noise = rng.normal(0, noise_sd, (n_frames, N_SUB)) @ lower.T
    powers = a ** k
    before = (np.arange(N_SUB) < delay_steps).astype(float)
    resp_prev = lower @ (before * gain_u)
    resp_cur = lower @ ((1 - before) * gain_u)
    w = np.ones(EXPOSURE_STEPS + 1)
    w[[0, -1]] = 0.5
    w /= w.sum()
    x0, u_prev, u_cur = 0.0, 0.0, 0.0
    meas = np.empty(n_frames)
    vdiff = np.empty(n_frames)
    loc = rng.normal(0, loc_noise_um, n_frames) if loc_noise_um else np.zeros(n_frames)
    x_hat_prev = 0.0
    for n in range(n_frames):
        path = powers * x0 + noise[n] + u_prev * resp_prev + u_cur * resp_cur
        full = np.concatenate([[x0], path])
        m = float(full[-EXPOSURE_STEPS - 1:] @ w) + loc[n]
        x0 = float(path[-1])
        # voltages acting over this frame: u_prev until the delay, u_cur after; the next frame
        # starts with u_cur (until its delay) and then the new command
        if controller == "p":
            v = 5.0 * m  # 5 V/µm
        else:  # deadbeat: predict x at actuation, cancel it one frame later
            lat = delay_steps * dt
            x_hat = m
            x_act = math.exp(RATE * lat) * x_hat + u_cur * math.expm1(RATE * lat) / RATE
            u_new = -RATE * math.exp(RATE * FRAME_S) * x_act / math.expm1(RATE * FRAME_S)
            v = -u_new / DRIFT
            x_hat_prev = x_hat
        meas[n] = m
        vdiff[n] = v
        u_prev, u_cur = u_cur, -DRIFT * v
    del x_hat_prev
    return FRAME_S * np.arange(n_frames), meas, vdiff


def naive_d(x: np.ndarray) -> float:
    return float(np.var(np.diff(x)) / (2 * FRAME_S))


@pytest.mark.parametrize(("controller", "delay_steps"), [("p", N_SUB), ("predictive", 12)])
def test_d_with_applied_drift_removed(controller: str, delay_steps: int) -> None:
    t, x, v = simulate_trap(controller, delay_steps, 30_000, seed=7)
    assert np.std(x) < 1.5  # trapped
    res = diffusion_from_increments(t, x, v, RATE, DRIFT, FRAME_S, EXPOSURE_STEPS * FRAME_S
                                    / N_SUB, delay_steps / N_SUB)
    assert res.ok, res.reason
    d = res.params["diffusion_um2_per_s"]
    assert d == pytest.approx(D_TRUE, rel=0.03)
    assert 0 < res.stderr["diffusion_um2_per_s"] < 0.03 * d
    assert abs(d - D_TRUE) < 3 * res.stderr["diffusion_um2_per_s"]
    assert abs(naive_d(x) / D_TRUE - 1) > 0.2  # the controller's motion is not diffusion
    # a wrong latency is visibly wrong too (the drift is removed from the wrong interval)
    wrong = diffusion_from_increments(t, x, v, RATE, DRIFT, FRAME_S, EXPOSURE_STEPS * FRAME_S
                                      / N_SUB, 0.0 if delay_steps == N_SUB else 1.0)
    assert not (wrong.ok and abs(wrong.value("diffusion_um2_per_s") / D_TRUE - 1) < 0.1)


def test_localization_noise_estimated_jointly() -> None:
    t, x, v = simulate_trap("predictive", 12, 30_000, seed=8, loc_noise_um=0.05)
    te, dl = EXPOSURE_STEPS * FRAME_S / N_SUB, 12 / N_SUB
    plain = diffusion_from_increments(t, x, v, RATE, DRIFT, FRAME_S, te, dl)
    joint = diffusion_from_increments(t, x, v, RATE, DRIFT, FRAME_S, te, dl,
                                      localization_noise=True)
    assert plain.value("diffusion_um2_per_s") > 1.03 * D_TRUE  # biased by 2σ²/(v₀) ≈ 7 %
    assert joint.ok, joint.reason
    assert joint.params["diffusion_um2_per_s"] == pytest.approx(D_TRUE, rel=0.05)
    assert joint.params["localization_variance_um2"] == pytest.approx(0.05**2, rel=0.3)


def test_gaps_and_lost_frames_are_skipped_and_too_few_fail() -> None:
    t, x, v = simulate_trap("p", N_SUB, 6000, seed=9)
    x = x.copy()
    x[::50] = np.nan  # lost frames
    t = t.copy()
    t[3000:] += 0.0077  # one irregular step
    res = diffusion_from_increments(t, x, v, RATE, DRIFT, FRAME_S, 0.00925, 1.0)
    assert res.ok and res.params["diffusion_um2_per_s"] == pytest.approx(D_TRUE, rel=0.06)
    few = diffusion_from_increments(t[:15], x[:15], v[:15], RATE, DRIFT, FRAME_S, 0.00925, 1.0)
    assert not few.ok and "usable increments" in few.reason
    with pytest.raises(ValueError):
        diffusion_from_increments(t, x, v, RATE, DRIFT, FRAME_S, 0.05, 1.0)  # exposure > frame
