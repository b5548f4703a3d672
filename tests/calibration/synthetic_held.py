"""A held object in an exact linear flow under P feedback and open-loop steps (fine time
steps, exposure averaging, a delay before each written voltage acts) — synthetic ground truth
for the held-object calibration."""

from __future__ import annotations

import math

import numpy as np


def simulate_held(rng: np.random.Generator, *, eps: float = 1.6, c: float = 2.46,
                  xs: float = 0.8, ys: float = -0.6, d_um2_s: float = 2.0,
                  frame_s: float = 0.035, exposure_s: float = 0.005, delay_s: float = 0.003,
                  gain: float = 3.0, offset_um: float = 10.0, step_V: float = 20.0,
                  hold_s: float = 2.0, n_cycles: int = 8, h_per_V: float = 0.3,
                  loc_um: float = 0.03, sub: int = 35):
    """Frames (frame, x, y, d written, usable) of a hold/step cycle: hold at +X, step +d
    until x < −X, hold at −X, step −d until x > +X, …"""
    h = frame_s / sub
    n_exp = max(1, round(exposure_s / h))
    n_delay = max(0, round(delay_s / h))
    x, y = xs, ys
    d_act = 0.0
    pending: list[tuple[int, float]] = []
    rows = []
    phase, sp, t_phase, k = "hold", offset_um, 0.0, 0
    a_x, a_y = math.exp(eps * h), math.exp(-eps * h)
    sx = math.sqrt(d_um2_s * (a_x**2 - 1) / eps)
    sy = math.sqrt(d_um2_s * (1 - a_y**2) / eps)
    cycles = 0
    step = 0
    while cycles < n_cycles:
        xsum = ysum = 0.0
        for j in range(sub):
            if pending and pending[0][0] <= step:
                d_act = pending.pop(0)[1]
            xstar = xs + c * d_act / eps
            ystar = ys + h_per_V * d_act / eps
            x = xstar + a_x * (x - xstar) + rng.normal(0, sx)
            y = ystar + a_y * (y - ystar) + rng.normal(0, sy)
            step += 1
            if j >= sub - n_exp:
                xsum += x
                ysum += y
        xm = xsum / n_exp + rng.normal(0, loc_um)
        ym = ysum / n_exp + rng.normal(0, loc_um)
        t_phase += frame_s
        if phase == "hold":
            d = gain * (xm - sp)
            if t_phase >= hold_s:
                phase, t_phase = "step", 0.0
                d = step_V if sp > 0 else -step_V
        else:
            d = step_V if sp > 0 else -step_V
            if (sp > 0 and xm < -offset_um) or (sp < 0 and xm > offset_um):
                phase, t_phase, sp = "hold", 0.0, -sp
                cycles += 1
                d = gain * (xm - sp)
        pending.append((step + n_delay, d))
        rows.append((k, xm, ym, d))
        k += 1
    fr, xx, yy, dd = (np.array(v) for v in zip(*rows, strict=True))
    return fr.astype(np.int64), xx, yy, dd, np.ones(fr.size, bool)
