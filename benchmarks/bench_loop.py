"""The run engine's own overhead per frame, without simulator or tracker.

    python benchmarks/bench_loop.py [--frames N] [--repeats R] [--json]

:class:`ekstretch.engine.RunEngine` runs on a virtual clock with trivial parts (as the fakes
of tests/engine/test_engine.py): a camera that hands out one pre-made 4×4 frame every 10 ms, a
machine whose observe returns a fixed Observation and whose decide returns a fixed Command,
and an output that checks the limits and stores the last write. What is left is the engine
itself: watchdog and overrun bookkeeping, clock handling, the voltage write, the nearest-truth
lookup and one frame document handed to the sinks. Per-frame times are the intervals between
successive camera calls (``time.perf_counter``), so they include the loop's work between two
frames; reported as median and p99, with an in-memory sink (``MemorySink``, on its own thread)
and with no sink.

Baseline measured in the same run (same fakes, interleaved repeats): a bare Python loop that
gets the frame, calls tracker and policy, writes the output and appends the same 14-column
row as a dict to a list. ``ratio`` = loop median ÷ baseline median; absolute times on a shared
machine are noisy, the ratio much less so. Target: median ≤ 100 µs.
"""

from __future__ import annotations

import argparse
import enum
import json
import platform
import time

import numpy as np

from ekstretch.clock import VirtualClock
from ekstretch.engine import Command, EngineSettings, Machine, Observation, RunEngine
from ekstretch.engine.sinks import MemorySink, SinkRunner
from ekstretch.hardware.base import Frame, check_voltage

FRAME_S = 0.01
TARGET_MEDIAN_US = 100.0


class _Camera:
    """One frame every FRAME_S on the virtual clock; stamps the wall time of every call."""

    def __init__(self, clock: VirtualClock, n: int) -> None:
        self.clock = clock
        self.image = np.zeros((4, 4), np.uint16)
        self.roi = (0, 0, 4, 4)
        self.sensor_shape = (4, 4)
        self.pixel_um = 0.2
        self.dropped_frames = 0
        self.stamps = np.empty(n + 1)
        self.n = 0

    def start_sequence(self) -> None:
        self.t0 = self.clock.now()
        self.n = 0

    def stop_sequence(self) -> None:
        pass

    def next_frame(self, timeout_s: float) -> Frame:
        self.stamps[self.n] = time.perf_counter()
        t_end = self.t0 + (self.n + 1) * FRAME_S
        t_av = t_end + 0.002
        self.clock.sleep_until(t_av)
        f = Frame(self.image, self.n, t_end, t_av, self.roi, FRAME_S)
        self.n += 1
        return f


class _Output:
    def __init__(self) -> None:
        self.v_max_V = 200.0
        self.last = (0.0, 0.0)

    def write(self, v1: float, v2: float) -> None:
        check_voltage(v1, self.v_max_V, "V1")
        check_voltage(v2, self.v_max_V, "V2")
        self.last = (v1, v2)

    def zero(self) -> None:
        self.last = (0.0, 0.0)


_OBS = Observation(True, 0.1, -0.2, 5.0, 1000.0)
_CMD = Command(voltages=(21.0, 19.0))


def _tracker(frame: Frame) -> Observation:
    return _OBS


def _policy(frame: Frame, obs: Observation) -> Command:
    return _CMD


class _S(enum.StrEnum):
    TRAP = "trap"


class _Fixed(Machine):
    State = _S
    TRANSITIONS = {_S.TRAP: frozenset()}
    initial = _S.TRAP

    def observe(self, frame: Frame) -> Observation:
        return _OBS

    def decide(self, frame: Frame, obs: Observation) -> Command:
        return _CMD


def _intervals_us(cam: _Camera, frames: int) -> np.ndarray:
    # interval k = from the camera call of frame k to that of frame k + 1 (the loop's work
    # between them); the first few include the loop's start-up and are dropped
    d = np.diff(cam.stamps[: frames + 1]) * 1e6
    return d[min(10, len(d) // 10):]


def run_loop(frames: int, recorder: str) -> np.ndarray:
    clock = VirtualClock()
    cam = _Camera(clock, frames + 1)
    sinks = SinkRunner([MemorySink()] if recorder == "columnar" else [])
    eng = RunEngine(cam, _Output(), clock, EngineSettings(frame_s=FRAME_S, processing_s=5e-5),
                    None, sinks)
    # max_frames + 1 so that the stamp after the last counted frame exists
    eng.run(_Fixed(), max_frames=frames + 1)
    sinks.close()
    return _intervals_us(cam, frames)


def run_baseline(frames: int) -> np.ndarray:
    clock = VirtualClock()
    cam = _Camera(clock, frames + 1)
    out = _Output()
    rows = []
    cam.start_sequence()
    for _ in range(frames + 1):
        frame = cam.next_frame(0.05)
        obs = _tracker(frame)
        cmd = _policy(frame, obs)
        out.write(*cmd.voltages)
        rows.append({
            "t_s": frame.t_exposure_end_s, "frame": frame.frame_number, "x_um": obs.x_um,
            "y_um": obs.y_um, "extension_um": obs.extension_um, "intensity": obs.intensity_adu,
            "V1": cmd.voltages[0], "V2": cmd.voltages[1], "phase": "trap",
            "processing_us": 0.0,
            "true_id": -1, "true_x_um": np.nan, "true_y_um": np.nan,
            "true_extension_um": np.nan,
        })
    return _intervals_us(cam, frames)


def _stats(d: np.ndarray) -> dict:
    return {"median_us": float(np.median(d)), "p99_us": float(np.percentile(d, 99)),
            "mean_us": float(np.mean(d))}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20000, help="frames per repeat")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved repeats")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    parts: dict[str, list[np.ndarray]] = {"columnar": [], "null": [], "baseline": []}
    run_loop(200, "columnar")  # warm-up
    run_baseline(200)
    for _ in range(args.repeats):
        parts["columnar"].append(run_loop(args.frames, "columnar"))
        parts["null"].append(run_loop(args.frames, "null"))
        parts["baseline"].append(run_baseline(args.frames))
    res = {k: _stats(np.concatenate(v)) for k, v in parts.items()}
    base = res["baseline"]["median_us"]
    for k in ("columnar", "null"):
        res[k]["ratio_to_baseline"] = res[k]["median_us"] / base
        res[k]["meets_target"] = res[k]["median_us"] <= TARGET_MEDIAN_US
    res["frames"] = args.frames * args.repeats
    res["python"] = platform.python_version()
    res["machine"] = platform.processor() or platform.machine()
    if args.json:
        print(json.dumps(res, indent=2))
        return res
    print(f"frame loop overhead per frame ({res['frames']} frames per variant, "
          f"{args.repeats} interleaved repeats); target median ≤ {TARGET_MEDIAN_US:.0f} µs")
    print(f"{'variant':28} {'median µs':>10} {'p99 µs':>9} {'mean µs':>9} {'ratio':>7}")
    names = {"columnar": "RunEngine + memory sink", "null": "RunEngine, no sink",
             "baseline": "bare loop + dict append"}
    for k in ("columnar", "null", "baseline"):
        r = res[k]
        ratio = f"{r['ratio_to_baseline']:.2f}" if "ratio_to_baseline" in r else "1"
        print(f"{names[k]:28} {r['median_us']:10.1f} {r['p99_us']:9.1f} {r['mean_us']:9.1f} "
              f"{ratio:>7}")
    return res


if __name__ == "__main__":
    main()
