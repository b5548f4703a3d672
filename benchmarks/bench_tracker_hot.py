"""The tracker's two per-frame kernels on the twin's own frames: µs per call, per cluster pixel.

Run ``python benchmarks/bench_tracker_hot.py [--frames 300] [--search-frames 20]
[--repeats 5] [--seed 11] [--json]``. Numbers are reported in docs/benchmarks.md ("The
tracker's hot kernels").

* ``track_frame_local`` (the default tracker, :func:`ekstretch.tracking.measure.run_local`
  behind it) on a T4 in the stretch protocol's 448-px ROI, held by truth feedback at 60 V
  from the 7th frame: it stretches from a coil (≈ 400 cluster px) to ≈ 2900 px in ≈ 170
  frames. Each frame gets the previous frame's bounding box and centroid, as ``RoiTracker``
  passes them. Reported: the median µs per frame by cluster size (< 500, 500–2000,
  ≥ 2000 px, as in the stretch run's replay, docs/benchmarks.md) and the least-squares line
  ``µs = a + b · n_pixels`` over all frames (``a``: the fixed cost, local statistics and
  dispatch; ``b``: per cluster pixel, the lazy detection image, the flood and the moments).
* ``find_candidates`` with its defaults on 600-px search frames of the t4 preset: without
  inflow (noise and the sensor's hot pixels only: no candidate, the common case of a
  search) and with it (molecules arriving from the inlets).

Each frame is timed ``--repeats`` times, the frames interleaved (the median per frame is
kept), so a frame's data is not in the cache from its own previous call.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from ekstretch.config import load_settings
from ekstretch.physics.microscope import SimulatedMicroscope
from ekstretch.tracking.measure import track_frame_local
from ekstretch.tracking.search import find_candidates

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from bench_tracker_ab import twin_frames  # noqa: E402  (the same twin scenes)

DNA_VOLTS = 60.0
SIZE_BINS_PX = ((0, 500), (500, 2000), (2000, 10**9))


def search_frames(n: int, seed: int, inflow: bool) -> tuple[list[np.ndarray],
                                                             tuple[float, float], float]:
    """``n`` 600-px twin search frames (t4 preset), the stagnation point in frame px and the
    pixel size."""
    s = load_settings("t4", overrides={"seed": seed})
    mic = SimulatedMicroscope(s, inflow=inflow)
    x0, y0 = mic.roi[:2]
    sx, sy = mic.stagnation_px
    frames = [mic.next_frame().image for _ in range(n)]
    return frames, (sx - x0 - 0.5, sy - y0 - 0.5), mic.pixel_um


def _interleaved(calls: list, repeats: int) -> np.ndarray:
    """Median seconds per call over ``repeats`` passes through all calls."""
    t = np.empty((repeats, len(calls)))
    for rep in range(repeats + 1):
        for i, call in enumerate(calls):
            t0 = time.perf_counter()
            call()
            if rep:
                t[rep - 1, i] = time.perf_counter() - t0
    return np.median(t, axis=0)


def run(frames: int, search_frames_n: int, repeats: int, seed: int) -> dict:
    out: dict = {"frames": frames, "search_frames": search_frames_n, "repeats": repeats,
                 "seed": seed}
    scene, stag, pixel_um = twin_frames("t4", 448, frames + 1, DNA_VOLTS, seed)
    calls, npx = [], []
    prev = track_frame_local(scene[0][0], stag, pixel_um)
    for image, _ in scene[1:]:
        kw = {"box": prev.bbox, "start_px": (prev.x_px, prev.y_px)} if prev.found else {}
        m = track_frame_local(image, stag, pixel_um, **kw)
        calls.append(lambda f=image, k=kw: track_frame_local(f, stag, pixel_um, **k))
        npx.append(m.n_pixels)
        prev = m
    t = _interleaved(calls, repeats) * 1e6
    n = np.asarray(npx, dtype=float)
    for lo, hi in SIZE_BINS_PX:
        sel = (n >= lo) & (n < hi)
        out[f"dna448_{lo}_{hi if hi < 10**9 else 'up'}px"] = {
            "frames": int(sel.sum()),
            "median_us": float(np.median(t[sel])) if sel.any() else None,
            "median_n_pixels": float(np.median(n[sel])) if sel.any() else None,
        }
    b, a = np.polyfit(n, t, 1)
    out["dna448_fit"] = {"fixed_us": float(a), "us_per_cluster_px": float(b)}
    for inflow in (False, True):
        images, stag, pixel_um = search_frames(search_frames_n, seed, inflow)
        ncand = [len(find_candidates(f, stag, pixel_um)) for f in images]
        t = _interleaved([lambda f=f, s=stag, p=pixel_um: find_candidates(f, s, p)
                          for f in images],
                         repeats) * 1e6
        out[f"search600_{'inflow' if inflow else 'empty'}"] = {
            "median_us": float(np.median(t)), "median_candidates": float(np.median(ncand))}
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames of the DNA scene")
    ap.add_argument("--search-frames", type=int, default=20, help="search frames per scene")
    ap.add_argument("--repeats", type=int, default=5, help="timed passes through the frames")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    r = run(a.frames, a.search_frames, a.repeats, a.seed)
    if a.json:
        print(json.dumps(r))
        return
    print(f"track_frame_local, T4 in a 448-px ROI stretched at {DNA_VOLTS:g} V ({a.frames} "
          f"frames, median of {a.repeats} interleaved passes)")
    for lo, hi in SIZE_BINS_PX:
        s = r[f"dna448_{lo}_{hi if hi < 10**9 else 'up'}px"]
        span = f"{lo}–{hi} px" if hi < 10**9 else f">= {lo} px"
        if s["frames"]:
            print(f"  clusters {span:>12}: {s['median_us']:7.1f} µs per frame "
                  f"({s['frames']} frames, median {s['median_n_pixels']:.0f} px)")
    f = r["dna448_fit"]
    print(f"  fit: {f['fixed_us']:.1f} µs + {f['us_per_cluster_px'] * 1e3:.1f} ns per cluster px")
    print("find_candidates, 600-px search frames (median µs per frame)")
    for key, label in (("search600_empty", "no inflow"), ("search600_inflow", "inflow")):
        s = r[key]
        print(f"  {label:>9}: {s['median_us']:7.1f} µs ({s['median_candidates']:.0f} candidates)")


if __name__ == "__main__":
    main()
