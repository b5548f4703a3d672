"""Side-by-side trap benchmark in the digital twin: the paper's P trap, P acting asap, and the
predictive controller, against the floor √(2D·tₛ); the smallest bead held within 500 nm at
10 ms frames; a stretching T4 molecule.

Run (≈ 6 min on one core)::

    .venv/bin/python benchmarks/bench_controllers.py [--seeds 3] [--hold-s 60] [--json]
        [--parts abc] [--table-from a.json,b.json]

Calibration is the twin's ground truth (stagnation point, strain rate and drift per volt), so
the comparison is about the control law, not calibration error. σx is computed from the TRUE
exposure-averaged position of the held object (records' ``true_x_um``); the tracked σ (what
the camera sees) is reported next to it. The best P gains are found with
:func:`ekstretch.control.tuning.tune_proportional` (a short sweep in the twin, per seed).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from types import SimpleNamespace
from typing import Any

import numpy as np

from ekstretch.config import Settings, load_settings
from ekstretch.control.controllers import controller_params, make_controller
from ekstretch.control.tuning import (
    asap_delay_s,
    proportional_optimum_theory,
    run_trap,
    tune_proportional,
)
from ekstretch.physics.brownian import hindered_diffusion
from ekstretch.protocols.backend import make_instrument
from ekstretch.protocols.trap import TrapParams


def truth_calibration(ins: Any, s: Settings) -> SimpleNamespace:
    """The twin's true stagnation point, strain rate and drift per volt (no extra tuning)."""
    mic = ins.microscope
    mob = abs(s.object.mobility_um2_per_V_s)
    return SimpleNamespace(
        stagnation_px=mic.stagnation_px,
        strain_rate_per_s_per_V=mic.field_coefficients.strain_rate_per_V * mob,
        drift_um_per_s_per_V=mic.field_coefficients.drift_per_V * mob,
        extra={},
    )


def hold(ins: Any, s: Settings, cal: Any, name: str, gain: float, vs: float, timing: str,
         hold_s: float) -> dict[str, float]:
    """One trap run; σ of the true and tracked x over the HOLD phase (µm)."""
    ctrl = make_controller(name, gain, vs, s.device.electronics.v_max_V,
                           **controller_params(name, s, cal))
    t = s.tracking
    params = TrapParams(vs_V=vs, hold_s=hold_s, search_px=t.search_px, roi_px=t.roi_px,
                        min_intensity=t.min_intensity, max_jump_um=t.jump_um,
                        capture_gain_V_per_um=gain if name == "proportional" else None)
    run = run_trap(ins, s, cal, params, ctrl, timing)
    r = run.records
    h = r["state"] == "hold"
    held = run.summary["stop_reason"] == "completed"
    tx = r["true_x_um"][h]
    tx = tx[np.isfinite(tx)]
    return {
        "sigma_true_um": float(np.std(tx)) if held and tx.size > 10 else math.inf,
        "sigma_tracked_um": float(run.summary["sigma_x_um"]) if held else math.inf,
        "hold_frames": int(h.sum()),
        "stop_reason": run.summary["stop_reason"],
        "mean_extension_um": float(np.nanmean(r["true_extension_um"][h])) if h.any()
        else math.nan,
    }


def part_a(seeds: list[int], hold_s: float, vs: float = 50.0) -> dict[str, Any]:
    """bead190, 35 ms frames, 5 ms strobed exposure, Vs = 50 V."""
    rows: dict[str, list[dict[str, float]]] = {"P frame": [], "P asap": [], "predictive asap": []}
    gains: dict[str, list[float]] = {"P frame": [], "P asap": []}
    s0 = load_settings("bead190")
    for seed in seeds:
        s = load_settings("bead190", overrides={"seed": seed})
        ins = make_instrument(s)
        try:
            cal = truth_calibration(ins, s)
            for label, timing in (("P frame", "frame"), ("P asap", "asap")):
                g = tune_proportional(ins, s, cal, vs, timing, hold_s=10.0)["gain_V_per_um"]
                gains[label].append(g)
                rows[label].append(hold(ins, s, cal, "proportional", g, vs, timing, hold_s))
            rows["predictive asap"].append(hold(ins, s, cal, "predictive", 0.0, vs, "asap",
                                                hold_s))
        finally:
            ins.close()
    d, ts = s0.object.diffusion_um2_per_s, s0.timing.frame_s
    floor = math.sqrt(2 * d * ts)
    out: dict[str, Any] = {"object": "bead190", "voltage_V": vs, "frame_s": ts,
                           "exposure_s": s0.timing.exposure_s, "diffusion_um2_per_s": d,
                           "asap_delay_s": asap_delay_s(s0), "floor_um": floor,
                           "seeds": seeds, "hold_s": hold_s, "rows": {}}
    for label, rs in rows.items():
        st = np.array([r["sigma_true_um"] for r in rs])
        sm = np.array([r["sigma_tracked_um"] for r in rs])
        out["rows"][label] = {
            "gain_V_per_um": float(np.mean(gains[label])) if label in gains else None,
            "sigma_true_um": float(np.mean(st)), "sigma_true_sd_um": float(np.std(st)),
            "sigma_tracked_um": float(np.mean(sm)), "over_floor": float(np.mean(st) / floor),
            "stop_reasons": [r["stop_reason"] for r in rs],
        }
    paper = out["rows"]["P frame"]["sigma_true_um"]
    pred = out["rows"]["predictive asap"]["sigma_true_um"]
    out["paper_over_predictive"] = paper / pred
    return out


def _bead_settings(radius_nm: float, seed: int) -> Settings:
    r_um = radius_nm * 1e-3
    base = load_settings("bead190")
    d = hindered_diffusion(r_um, base.device.geometry.depth_um, base.device.temperature_K,
                           base.device.viscosity_Pa_s)
    return load_settings("bead190", overrides={
        "seed": seed,
        "object": {"name": "bead190", "diameter_um": 2 * r_um, "diffusion_um2_per_s": d},
        "timing": {"frame_s": 0.010, "exposure_s": 0.002, "dt_s": 5e-4},
        # the search frame's rolling readout must fit in a 10 ms frame (400 rows: 8 ms)
        "tracking": {"search_px": 400},
    })


def part_b(seeds: list[int], radii_nm: list[float], hold_s: float, vs: float = 50.0
           ) -> dict[str, Any]:
    """Smallest bead radius held with σx ≤ 500 nm at 10 ms frames (2 ms strobe), Vs = 50 V.

    The best P gain does not depend on D (σ² ∝ D at fixed loop gain), so the exact
    theoretical optimum for the timing, exposure and delay is used at every radius."""
    configs = {"P frame": ("proportional", "frame"), "P asap": ("proportional", "asap"),
               "predictive asap": ("predictive", "asap")}
    table: dict[str, list[float]] = {k: [] for k in configs}
    d_list = []
    for r_nm in radii_nm:
        per: dict[str, list[float]] = {k: [] for k in configs}
        for seed in seeds:
            s = _bead_settings(r_nm, seed)
            ins = make_instrument(s)
            try:
                cal = truth_calibration(ins, s)
                eps = cal.strain_rate_per_s_per_V * vs
                for label, (name, timing) in configs.items():
                    delay = s.timing.frame_s if timing == "frame" else asap_delay_s(s)
                    g = proportional_optimum_theory(cal.drift_um_per_s_per_V, eps, 1.0,
                                                    s.timing.frame_s, s.timing.exposure_s,
                                                    delay)[0]
                    per[label].append(hold(ins, s, cal, name, g, vs, timing,
                                           hold_s)["sigma_true_um"])
            finally:
                ins.close()
        d_list.append(_bead_settings(r_nm, 0).object.diffusion_um2_per_s)
        for k in configs:
            table[k].append(float(np.mean(per[k])))
    smallest = {k: _crossing(radii_nm, v, 0.5) for k, v in table.items()}
    return {"frame_s": 0.010, "exposure_s": 0.002, "voltage_V": vs, "radii_nm": radii_nm,
            "diffusion_um2_per_s": d_list, "sigma_true_um": table,
            "smallest_radius_nm": smallest, "seeds": seeds, "hold_s": hold_s,
            "floor_um": [math.sqrt(2 * d * 0.010) for d in d_list]}


def _crossing(radii: list[float], sigma: list[float], level: float) -> float:
    """Radius where σ(r) falls through ``level`` (log–log interpolation; NaN if never)."""
    for i in range(len(radii) - 1, 0, -1):
        a, b = sigma[i - 1], sigma[i]
        if b <= level < a or (b <= level and not math.isfinite(a)):
            if not math.isfinite(a):
                return float(radii[i])
            f = (math.log(level) - math.log(a)) / (math.log(b) - math.log(a))
            return float(math.exp(math.log(radii[i - 1]) + f * (math.log(radii[i])
                                                                 - math.log(radii[i - 1]))))
    return float(radii[0]) if sigma[0] <= level else math.nan


def part_c(seeds: list[int], hold_s: float, vs: float = 40.0) -> dict[str, Any]:
    """T4 DNA stretching at the trap (preset: 50 ms frames, full-frame exposure)."""
    rows: dict[str, list[dict[str, float]]] = {"P frame": [], "P asap": [], "predictive asap": []}
    for seed in seeds:
        s = load_settings("t4", overrides={"seed": seed})
        ins = make_instrument(s)
        try:
            cal = truth_calibration(ins, s)
            eps = cal.strain_rate_per_s_per_V * vs
            for label, timing in (("P frame", "frame"), ("P asap", "asap")):
                delay = s.timing.frame_s if timing == "frame" else asap_delay_s(s)
                g = proportional_optimum_theory(cal.drift_um_per_s_per_V, eps, 1.0,
                                                s.timing.frame_s, s.timing.exposure_s, delay)[0]
                rows[label].append(hold(ins, s, cal, "proportional", g, vs, timing, hold_s)
                                   | {"gain_V_per_um": g})
            rows["predictive asap"].append(hold(ins, s, cal, "predictive", 0.0, vs, "asap",
                                                hold_s))
        finally:
            ins.close()
    out: dict[str, Any] = {"object": "t4", "voltage_V": vs, "frame_s": 0.05, "exposure_s": 0.05,
                           "seeds": seeds, "hold_s": hold_s, "rows": {}}
    for label, rs in rows.items():
        out["rows"][label] = {
            "gain_V_per_um": rs[0].get("gain_V_per_um"),
            "sigma_true_um": float(np.mean([r["sigma_true_um"] for r in rs])),
            "sigma_tracked_um": float(np.mean([r["sigma_tracked_um"] for r in rs])),
            "mean_extension_um": float(np.mean([r["mean_extension_um"] for r in rs])),
            "stop_reasons": [r["stop_reason"] for r in rs],
        }
    return out


def _print(res: dict[str, Any]) -> None:
    if "a" in res:
        _print_a(res["a"])
    if "b" in res:
        _print_b(res["b"])
    if "c" in res:
        _print_c(res["c"])


def _print_a(a: dict[str, Any]) -> None:
    print(f"A. bead190, Vs = {a['voltage_V']:g} V, tₛ = {a['frame_s'] * 1e3:g} ms, "
          f"strobe {a['exposure_s'] * 1e3:g} ms, asap delay {a['asap_delay_s'] * 1e3:.2f} ms, "
          f"D = {a['diffusion_um2_per_s']:g} µm²/s, {len(a['seeds'])} seeds × {a['hold_s']:g} s")
    print("  configuration        G (V/µm)  σx true (µm)  ± sd    σx tracked  σ/floor")
    for label, r in a["rows"].items():
        g = "     —" if r["gain_V_per_um"] is None else f"{r['gain_V_per_um']:6.2f}"
        print(f"  {label:<19}  {g:>8}  {r['sigma_true_um']:12.3f}  {r['sigma_true_sd_um']:5.3f}"
              f"  {r['sigma_tracked_um']:10.3f}  {r['over_floor']:7.3f}")
    print(f"  floor √(2Dtₛ)                  {a['floor_um']:12.3f}")
    print(f"  paper config / predictive = {a['paper_over_predictive']:.2f}×")


def _print_b(b: dict[str, Any]) -> None:
    print(f"\nB. smallest bead held within σx ≤ 500 nm, tₛ = 10 ms, strobe 2 ms, Vs = "
          f"{b['voltage_V']:g} V (σx true, µm)")
    print("  r (nm)   D (µm²/s)  floor  " + "  ".join(f"{k:>15}" for k in b["sigma_true_um"]))
    for i, r in enumerate(b["radii_nm"]):
        vals = "  ".join(f"{b['sigma_true_um'][k][i]:15.3f}" for k in b["sigma_true_um"])
        print(f"  {r:6.1f}  {b['diffusion_um2_per_s'][i]:9.2f}  {b['floor_um'][i]:5.3f}  {vals}")
    print("  smallest radius (nm): " + ", ".join(
        f"{k} {v:.1f}" for k, v in b["smallest_radius_nm"].items()))


def _print_c(c: dict[str, Any]) -> None:
    print(f"\nC. T4 DNA at Vs = {c['voltage_V']:g} V (stretching), 50 ms frames, full exposure")
    print("  configuration        G (V/µm)  σx true (µm)  σx tracked  mean extension (µm)")
    for label, r in c["rows"].items():
        g = "     —" if r["gain_V_per_um"] is None else f"{r['gain_V_per_um']:6.2f}"
        print(f"  {label:<19}  {g:>8}  {r['sigma_true_um']:12.3f}  {r['sigma_tracked_um']:10.3f}"
              f"  {r['mean_extension_um']:19.1f}   {','.join(r['stop_reasons'])}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="seeds per configuration")
    ap.add_argument("--hold-s", type=float, default=60.0, help="hold per run (part A), s")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--parts", default="abc", help="which parts to run (subset of 'abc')")
    ap.add_argument("--table-from", default=None, metavar="FILE",
                    help="print the table of a previous --json output (merging several files "
                         "separated by commas) instead of running")
    args = ap.parse_args(argv)
    if args.table_from:
        res = {}
        for f in args.table_from.split(","):
            with open(f) as fh:
                res.update(json.load(fh))
        _print(res)
        return 0
    seeds = list(range(1, args.seeds + 1))
    t0 = time.perf_counter()
    res: dict[str, Any] = {}
    if "a" in args.parts:
        res["a"] = part_a(seeds, args.hold_s)
    if "b" in args.parts:
        res["b"] = part_b(seeds[:2], [8.0, 10.0, 12.0, 15.0, 20.0, 25.0, 30.0, 40.0, 60.0],
                          hold_s=20.0)
    if "c" in args.parts:
        res["c"] = part_c(seeds[:2], hold_s=30.0)
    res["wall_s"] = time.perf_counter() - t0
    if args.json:
        json.dump(res, sys.stdout, indent=2, default=float)
        print()
    else:
        _print(res)
        print(f"\n({res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
