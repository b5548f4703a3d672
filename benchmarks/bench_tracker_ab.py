"""A/B timing of the tracker for comparing two source trees in one session.

Run with each tree first on the path and alternate, e.g.::

    for t in OLD NEW OLD NEW; do PYTHONPATH=$t/src python benchmarks/bench_tracker_ab.py 3000; done

Prints one JSON line: the ``ekstretch bench tracker`` medians (µs) that exist in both trees,
and ``RoiTracker.update`` with its defaults (the live path) on the bench's DNA and bead frames
and on the twin's own frames: a T4 being stretched in the stretch protocol's 448-px ROI
(``cmp_roi_twin_dna448_us``) and a bead in a 128-px ROI (``cmp_roi_twin_bead128_us``).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from ekstretch.commands.bench import (
    PIXEL_UM,
    _time_us,
    bead_frames,
    dna_frames,
    run_tracker_benchmark,
)
from ekstretch.config import load_settings
from ekstretch.physics.microscope import SimulatedMicroscope
from ekstretch.tracking.roi import RoiTracker


def twin_frames(preset: str, roi_px: int, n: int, volts: float, seed: int = 11):
    """``n`` twin frames (image, ROI origin) of one object held at the stagnation point by
    truth feedback at ``volts`` (after 6 frames at 0 V), and the tracker's stagnation point
    and pixel size."""
    s = load_settings(preset, overrides={"seed": seed, "tracking": {"search_px": roi_px}})
    mic = SimulatedMicroscope(s, inflow=False)
    mic.add_object(0.0, 0.0)
    sx, sy = mic.stagnation_px
    frames = []
    for i in range(n):
        fr = mic.next_frame()
        x = float(fr.truth.x_um[0])
        v = 0.0 if i < 6 else volts
        mic.write_voltages(v + 2.0 * x, max(v - 2.0 * x, 0.0))
        frames.append((fr.image, fr.roi[:2]))
    return frames, (sx - 0.5, sy - 0.5), mic.pixel_um


def main(repeats: int) -> dict:
    r = run_tracker_benchmark(repeats=repeats, slow_repeats=20, seed=0, include_dbscan=False)
    rng = np.random.default_rng(0)
    scenes = (("dna", dna_frames((128, 128), rng, 16)), ("bead", bead_frames((128, 128), rng, 16)))
    for name, frames in scenes:
        tracker = RoiTracker((63.5, 63.5), PIXEL_UM, max_jump_um=None)

        def step(f, t=tracker):
            return t.update(f, (0, 0))

        for f in frames:
            step(f)
        r[f"cmp_roi_{name}_us"] = float(np.median(_time_us(step, frames, repeats)))
    for name, preset, roi_px, volts in (("twin_dna448", "t4", 448, 60.0),
                                        ("twin_bead128", "bead190", 128, 0.0)):
        frames, st, pixel_um = twin_frames(preset, roi_px, 40, volts)
        times = []
        for _ in range(max(1, repeats // (10 * len(frames)))):
            tracker = RoiTracker(st, pixel_um, max_jump_um=None)
            for image, origin in frames:
                t0 = time.perf_counter()
                tracker.update(image, origin)
                times.append(time.perf_counter() - t0)
        r[f"cmp_roi_{name}_us"] = float(np.median(times)) * 1e6
    keys = ["dna_median_us", "bead_median_us", "dna_512_median_us",
            "dna_auto_threshold_median_us", "python_dna_median_us", "cmp_roi_dna_us",
            "cmp_roi_bead_us", "cmp_roi_twin_dna448_us", "cmp_roi_twin_bead128_us"]
    return {k: round(r[k], 1) for k in keys}


if __name__ == "__main__":
    print(json.dumps(main(int(sys.argv[1]) if len(sys.argv) > 1 else 3000)))
