"""Speed of the digital twin: real-time factor (simulated s per wall s) of three scenes.

    python benchmarks/bench_simulator.py [--json] [--seconds S] [--scene NAME ...]

Scenes (each after a warm-up that loads/compiles the numba kernels and the field):

* ``bead``: one 190 nm bead held by P feedback (truth x, 1.1 V/µm at Vs = 20 V),
  10 ms frames = exposure, 128×128 ROI, no inflow;
* ``t4``: one T4 chain held the same way (2.2 V/µm), 50 ms frames, the preset's tracking ROI;
* ``stretch``: the stretch protocol's search scene: t4 preset, inflow and prefill at 0.1 pM
  (the 12-object cap is reached: several chains in the 600×600 search view), Vs = 50 V.

Next to every scene the same run measures two baselines for the same ROI:

* ``noise``: generating only the camera noise (:func:`ekstretch.physics.camera.expose` of an
  empty frame) for the same ROI and exposure — what the twin has to pay anyway;
* ``ref``: a fixed NumPy workload that no change to this package can speed up, one
  ``Generator.standard_normal`` fill of an ROI-sized float64 buffer.

``cost/noise`` and ``cost/ref`` = wall time per frame of the scene ÷ that of the baseline,
so numbers measured on a busy machine remain comparable; compare ``cost/ref`` across
versions (``camera.expose`` itself got faster, so ``cost/noise`` moves less than the cost).
Targets: bead ≥ 50×, stretch ≥ 10× real time.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from ekstretch.config import load_settings
from ekstretch.physics import camera
from ekstretch.physics.microscope import SimulatedMicroscope

TARGETS = {"bead": 50.0, "stretch": 10.0}


def _scene(name: str):
    if name == "bead":
        s = load_settings(
            "bead190", overrides={"timing": {"frame_s": 0.01, "exposure_s": 0.01}, "seed": 1}
        )
        mic = SimulatedMicroscope(s, inflow=False)
        c, r = mic.stagnation_px
        mic.set_roi(int(c) - 64, int(r) - 64, 128, 128)
        mic.add_object(0.0, 0.0)
        return mic, 20.0, 1.1
    if name == "t4":
        s = load_settings("t4", overrides={"seed": 1})
        mic = SimulatedMicroscope(s, inflow=False)
        n = s.tracking.roi_px
        c, r = mic.stagnation_px
        mic.set_roi(int(c) - n // 2, int(r) - n // 2, n, n)
        mic.add_object(0.0, 0.0)
        return mic, 20.0, 2.2
    if name == "stretch":
        s = load_settings("t4", overrides={"sample": {"concentration_pM": 0.1}, "seed": 1})
        mic = SimulatedMicroscope(s, inflow=True, prefill=True)
        return mic, 50.0, 0.0
    raise ValueError(f"unknown scene {name!r}")


def _step(mic: SimulatedMicroscope, vs: float, gain: float, fr) -> None:
    x = 0.0
    if gain and fr is not None and fr.truth.x_um.size:
        x = float(fr.truth.x_um[0])
    mic.write_voltages(vs + gain * x, vs - gain * x)


class _Baselines:
    """The two baselines of a scene, run interleaved with its frames (one of each per frame),
    so that they see the same load of a shared machine as the frames they are compared to."""

    def __init__(self, mic: SimulatedMicroscope) -> None:
        x0, y0, w, h = mic.roi
        self.mic = mic
        self.origin = (x0, y0)
        self.empty = np.zeros((h, w))
        self.bg = mic.settings.device.optics.background_photons_per_px_per_s * mic.exposure_s
        self.noise_rng = np.random.default_rng(0)  # not the scene's generator
        self.out = np.empty((h, w), dtype=np.uint16)
        self.buf = np.empty((h, w))
        self.ref_rng = np.random.default_rng(0)
        self.noise_s = 0.0
        self.ref_s = 0.0
        self.n = 0
        self.step(timed=False)  # warm-up

    def step(self, timed: bool = True) -> None:
        t0 = time.perf_counter()
        camera.expose(self.empty, self.mic.sensor, self.mic.exposure_s, self.noise_rng,
                      self.bg, self.origin, self.out)
        t1 = time.perf_counter()
        self.ref_rng.standard_normal(out=self.buf)
        t2 = time.perf_counter()
        if timed:
            self.noise_s += t1 - t0
            self.ref_s += t2 - t1
            self.n += 1


def run_scene(name: str, seconds: float, warmup_frames: int = 10) -> dict:
    """Real-time factor and per-frame costs of one scene."""
    mic, vs, gain = _scene(name)
    fr = None
    for _ in range(warmup_frames):
        _step(mic, vs, gain, fr)
        fr = mic.next_frame()
    base = _Baselines(mic)
    t_sim0 = mic.clock.now()
    n = 0
    objects = 0
    in_view = 0
    wall = 0.0
    while mic.clock.now() - t_sim0 < seconds:
        t0 = time.perf_counter()
        _step(mic, vs, gain, fr)
        fr = mic.next_frame()
        wall += time.perf_counter() - t0
        n += 1
        objects += len(mic.objects)
        in_view += _in_view(mic, fr)
        base.step()
    sim = mic.clock.now() - t_sim0
    frame_ms = wall / n * 1e3
    noise_ms = base.noise_s / base.n * 1e3
    ref_ms = base.ref_s / base.n * 1e3
    return {
        "scene": name,
        "roi_px": mic.roi[2],
        "frame_ms": mic.frame_s * 1e3,
        "exposure_ms": mic.exposure_s * 1e3,
        "frames": n,
        "simulated_s": sim,
        "wall_s": wall,
        "realtime_factor": sim / wall,
        "wall_ms_per_frame": frame_ms,
        "noise_ms_per_frame": noise_ms,
        "cost_over_noise": frame_ms / noise_ms,
        "noise_only_realtime_factor": mic.frame_s * 1e3 / noise_ms,
        "ref_ms_per_frame": ref_ms,
        "cost_over_ref": frame_ms / ref_ms,
        "mean_objects": objects / n,
        "mean_objects_in_view": in_view / n,
        "target_realtime_factor": TARGETS.get(name),
    }


def _in_view(mic: SimulatedMicroscope, fr) -> int:
    sx, sy = mic.stagnation_um
    col, row = mic.device_to_sensor_px(fr.truth.x_um + sx, fr.truth.y_um + sy)
    x0, y0, w, h = mic.roi
    inside = (col >= x0) & (col < x0 + w) & (row >= y0) & (row < y0 + h)
    return int(inside.sum())


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated s per scene")
    ap.add_argument("--scene", action="append", choices=["bead", "t4", "stretch"])
    args = ap.parse_args(argv)
    results = [run_scene(name, args.seconds) for name in (args.scene or ["bead", "t4", "stretch"])]
    if args.json:
        print(json.dumps({"machine": platform.processor() or platform.machine(),
                          "python": platform.python_version(), "results": results}, indent=2))
        return results
    print(f"{'scene':8} {'ROI':>5} {'frame':>6} {'objs':>5} {'view':>5} {'real-time':>10} "
          f"{'ms/frame':>9} {'noise ms':>9} {'cost/noise':>10} {'ref ms':>7} {'cost/ref':>8} "
          f"{'target':>7}")
    for r in results:
        target = f"{r['target_realtime_factor']:.0f}x" if r["target_realtime_factor"] else "-"
        print(f"{r['scene']:8} {r['roi_px']:5d} {r['frame_ms']:5.0f}ms {r['mean_objects']:5.1f} "
              f"{r['mean_objects_in_view']:5.1f} {r['realtime_factor']:9.1f}x "
              f"{r['wall_ms_per_frame']:9.3f} {r['noise_ms_per_frame']:9.3f} "
              f"{r['cost_over_noise']:10.2f} {r['ref_ms_per_frame']:7.3f} "
              f"{r['cost_over_ref']:8.2f} {target:>7}")
    return results


if __name__ == "__main__":
    main()
