"""A/B timing of the tracker for comparing two source trees in one session.

Run with each tree first on the path and alternate, e.g.::

    for t in OLD NEW OLD NEW; do PYTHONPATH=$t/src python benchmarks/bench_tracker_ab.py 3000; done

Prints one JSON line: the ``ekstretch bench tracker`` medians (µs) that exist in both trees,
and ``RoiTracker.update`` with its defaults on the bench's DNA and bead frames (the live path).
"""

from __future__ import annotations

import json
import sys

import numpy as np

from ekstretch.commands.bench import (
    PIXEL_UM,
    _time_us,
    bead_frames,
    dna_frames,
    run_tracker_benchmark,
)
from ekstretch.tracking.roi import RoiTracker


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
    keys = ["dna_median_us", "bead_median_us", "dna_512_median_us",
            "dna_auto_threshold_median_us", "python_dna_median_us", "cmp_roi_dna_us",
            "cmp_roi_bead_us"]
    return {k: round(r[k], 1) for k in keys}


if __name__ == "__main__":
    print(json.dumps(main(int(sys.argv[1]) if len(sys.argv) > 1 else 3000)))
