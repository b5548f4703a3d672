"""How fast candidates arrive in the search view at a fixed voltage (issue 15: the bound).

    python benchmarks/bench_arrivals.py [--voltage 20] [--seconds 1800] [--seed 1]
        [--half-um 54.9] [--json]

The twin's world alone (no camera, no trap; inflow + prefill at the preset's concentration,
0.02 pM for t4) at Vs = ``--voltage`` on both electrodes, after a 60-s warm-up: every object
whose centre of mass enters the search view (|x| and |y| below ``--half-um`` about the
stagnation point, |y| ≥ the 6-µm central band the search ignores) is counted once, intact
and broken apart. The default half-width is the 600-px search frame (300 px × 0.183 µm);
105 µm is the whole 1200-px camera. The rate is what the search waits for: with nothing in
view, the next intact candidate comes after 1/rate on average.
"""

from __future__ import annotations

import argparse
import json


def arrivals(voltage_V: float, seconds: float, seed: int, half_um: float,
             band_um: float = 6.0, warmup_s: float = 60.0, dt_s: float = 0.05) -> dict:
    """Counts and rates (per hour) of the objects entering the view."""
    from ekstretch.config import load_settings
    from ekstretch.physics.microscope import SimulatedMicroscope

    s = load_settings("t4", overrides={"seed": seed})
    mic = SimulatedMicroscope(s, inflow=True, prefill=True)
    sx, sy = mic.stagnation_um
    mic.write_voltages(voltage_V, voltage_V)
    seen: dict[int, bool] = {}  # id → broken
    k = 0
    while True:
        k += 1
        t = k * dt_s
        if t > warmup_s + seconds:
            break
        mic.advance_to(t)
        if t < warmup_s:
            continue
        for oid, o in mic.objects.items():
            if oid in seen:
                continue
            x, y = o.pos.mean(axis=0)
            if abs(x - sx) < half_um and band_um <= abs(y - sy) < half_um:
                seen[oid] = bool(o.broken)
    n, nb = len(seen), sum(seen.values())
    per_h = 3600.0 / seconds
    return {"voltage_V": voltage_V, "seconds": seconds, "seed": seed, "half_um": half_um,
            "entered": n, "intact": n - nb, "broken": nb, "intact_per_hour": (n - nb) * per_h,
            "entered_per_hour": n * per_h,
            "mean_wait_s": seconds / (n - nb) if n > nb else None}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voltage", type=float, default=20.0)
    ap.add_argument("--seconds", type=float, default=1800.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--half-um", type=float, default=300 * 0.183)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    r = arrivals(a.voltage, a.seconds, a.seed, a.half_um)
    if a.json:
        print(json.dumps(r, indent=1))
    else:
        print(f"Vs = {r['voltage_V']:g} V, view ±{r['half_um']:.1f} µm, {r['seconds']:g} s: "
              f"{r['entered']} entered, {r['intact']} intact ({r['intact_per_hour']:.0f}/h, "
              f"one every {r['mean_wait_s']:.1f} s), {r['broken']} broken")
    return r


if __name__ == "__main__":
    main()
