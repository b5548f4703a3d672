"""Where the control path's time goes: one twin run in-process, each stage timed per frame.

    python benchmarks/profile_control_path.py [--kind stretch|sort|trap] [--duration 3min]
                                              [--no-writer] [--json]

Runs ``ekstretch <kind>`` (truth calibration, seed 5) with the engine's stages wrapped by
timers — ``observe`` (tracking: ``track_frame_local``, ``find_candidates``, the Python around
them), ``decide`` (the protocol), the controller — and with ``gc.callbacks`` and the sink
threads' CPU time recorded. Prints per-stage medians / p99.9 / max (ms), the frames with the
longest control path and what overlapped them (a garbage collection, a stage). ``--no-writer``
replaces the dataset writer by a sink that drops every document (to separate the sinks'
share of the tail).
"""

from __future__ import annotations

import argparse
import gc
import json
import time
from collections import defaultdict
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kind", default="stretch", choices=("stretch", "sort", "trap"))
    ap.add_argument("--duration", default="3min")
    ap.add_argument("--out", default="/tmp/ekstretch-profile-control-path")
    ap.add_argument("--no-writer", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import ekstretch.engine.engine as eng
    import ekstretch.tracking.measure as measure
    import ekstretch.tracking.search as search
    from ekstretch.cli import main as cli
    from ekstretch.data.reader import open_run
    from ekstretch.protocols.calibrate import write_truth_calibration
    from ekstretch.protocols.follow import Follower

    # (t0, wall dt, thread CPU dt) s: wall ≫ CPU means preempted or waiting for the GIL
    stages: dict[str, list[tuple[float, float, float]]] = defaultdict(list)

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            c0 = time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                stages[name].append((t0, time.perf_counter() - t0, time.thread_time() - c0))
        return wrapper

    Follower.observe = timed("observe", Follower.observe)
    measure_tfl = measure.track_frame_local
    measure.track_frame_local = timed("track_frame_local", measure_tfl)
    import ekstretch.tracking.roi as roi

    roi.track_frame_local = measure.track_frame_local
    fc = timed("find_candidates", search.find_candidates)
    for modname in ("ekstretch.protocols.follow", "ekstretch.protocols.stretch"):
        mod = __import__(modname, fromlist=["x"])
        mod.find_candidates = fc
    # the molecule-end work inside a stretch frame's decide: its row, the look-ahead search
    from ekstretch.protocols.phases import MoleculeContext
    MoleculeContext.end_recording = timed("end_recording", MoleculeContext.end_recording)
    MoleculeContext.lookahead = timed("lookahead", MoleculeContext.lookahead)
    # the protocol's decide and the engine's write: wrap the engine's helpers
    real_run = eng.RunEngine.run

    def run(self, machine, *a, **k):
        cls = type(machine)
        if not getattr(cls, "_profiled", False):
            cls.decide = timed("decide", cls.decide)
            cls._profiled = True
        ctrl = self.controller
        ctrl.update = timed("controller", ctrl.update)
        out = self.output
        out.write = timed("write", out.write)
        r = real_run(self, machine, *a, **k)
        results.append(r)
        return r

    # the dataset writer's work on its thread (what a slow frame overlapped)
    import ekstretch.data.writer as dwriter

    sink_ops: list[tuple[float, float, str]] = []

    def sink_timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                sink_ops.append((t0, time.perf_counter() - t0, name))
        return wrapper

    for cls, names in ((dwriter.DatasetWriter, ("_frame", "_flush_frames", "_write_line")),
                       (dwriter.MoleculeRecording, ("add", "finish"))):
        for nm in names:
            setattr(cls, nm, sink_timed(f"{cls.__name__}.{nm}", getattr(cls, nm)))

    results: list = []
    eng.RunEngine.run = run
    gcs: list[tuple[float, float, int]] = []
    gc_t0 = {}

    def on_gc(phase, info):
        if phase == "start":
            gc_t0["t"] = time.perf_counter()
        else:
            gcs.append((gc_t0["t"], time.perf_counter() - gc_t0["t"], info["generation"]))

    gc.callbacks.append(on_gc)
    if args.no_writer:
        import ekstretch.engine.run as erun

        class Null:
            def __init__(self, *a, **k):
                pass

            name = "dataset"
            critical = True

            def __call__(self, doc):
                pass

            def close(self):
                pass

        erun.DatasetWriter = Null

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    obj = {"stretch": "t4", "sort": "t4", "trap": "bead190"}[args.kind]
    extra = {"sample": {"mixture": {"lambda": 1.0, "t4": 1.0}}} if args.kind == "sort" else {}
    cal = write_truth_calibration(out / "cal.json", obj, seed=5, **extra)
    cmd = {"stretch": ["stretch", "--preset", "t4"],
           "sort": ["sort", "--mixture", "lambda:t4=1:1"],
           "trap": ["trap", "--object", "bead190"]}[args.kind]
    d = out / args.kind
    t_wall = time.perf_counter()
    try:
        cli.main([*cmd, "--duration", args.duration, "--calibration", str(cal), "--seed", "5",
                  "--out", str(d), "--force", "--json"], standalone_mode=False)
    except SystemExit:
        pass
    except Exception as exc:  # noqa: BLE001 - without the writer the folder has no run.json
        if not args.no_writer:
            raise
        print(f"(no dataset: {type(exc).__name__})")
    t_wall = time.perf_counter() - t_wall
    gc.callbacks.remove(on_gc)
    res: dict = {"kind": args.kind, "duration": args.duration, "wall_s": round(t_wall, 1),
                 "no_writer": args.no_writer}
    for name, v in stages.items():
        dt = np.array([x[1] for x in v]) * 1e3
        cpu = np.array([x[2] for x in v]) * 1e3
        res[name] = {"n": len(dt), "median_ms": round(float(np.median(dt)), 4),
                     "p999_ms": round(float(np.percentile(dt, 99.9)), 3),
                     "max_ms": round(float(dt.max()), 3),
                     "cpu_median_ms": round(float(np.median(cpu)), 4),
                     "cpu_p999_ms": round(float(np.percentile(cpu, 99.9)), 3),
                     "cpu_max_ms": round(float(cpu.max()), 3)}
    g = np.array([x[1] for x in gcs]) * 1e3
    gens = np.array([x[2] for x in gcs])
    by_op: dict[str, list[float]] = defaultdict(list)
    for _, dt_s, name in sink_ops:
        by_op[name].append(dt_s * 1e3)
    res["sink_ops"] = {k: {"n": len(v), "median_ms": round(float(np.median(v)), 4),
                           "max_ms": round(float(np.max(v)), 3)} for k, v in by_op.items()}
    res["gc"] = {f"gen{k}": {"n": int((gens == k).sum()),
                             "max_ms": round(float(g[gens == k].max()), 3) if (gens == k).any()
                             else 0.0} for k in range(3)}
    if args.no_writer:
        cp = np.concatenate([r.control_path_us for r in results]) / 1e3
        res["control_path"] = {"frames": len(cp), "median_ms": round(float(np.median(cp)), 4),
                               "p999_ms": round(float(np.percentile(cp, 99.9)), 3),
                               "max_ms": round(float(cp.max()), 3)}
    else:
        fr = open_run(d).frames
        cp = fr["control_path_us"].to_numpy() / 1e3
        res["control_path"] = {"frames": len(cp), "median_ms": round(float(np.median(cp)), 4),
                               "p999_ms": round(float(np.percentile(cp, 99.9)), 3),
                               "max_ms": round(float(cp.max()), 3)}
        by_state = fr.groupby("state")["control_path_us"]
        res["by_state_median_ms"] = {k: round(float(v) / 1e3, 3)
                                     for k, v in by_state.median().items()}
        res["by_state_p999_ms"] = {k: round(float(v) / 1e3, 3)
                                   for k, v in by_state.quantile(0.999).items()}
        if len(stages["observe"]) == len(fr):  # the tracker's own CPU per state
            ocpu = np.array([x[2] for x in stages["observe"]]) * 1e3
            dcpu_all = np.array([x[2] for x in stages["decide"]]) * 1e3
            st_arr = fr["state"].to_numpy()
            res["by_state_cpu_ms"] = {
                k: {"frames": int((st_arr == k).sum()),
                    "observe_median": round(float(np.median(ocpu[st_arr == k])), 3),
                    "observe_p999": round(float(np.percentile(ocpu[st_arr == k], 99.9)), 3),
                    "decide_p999": round(float(np.percentile(dcpu_all[st_arr == k], 99.9)), 3),
                    "frames_over_1ms": int((cp[st_arr == k] > 1.0).sum())}
                for k in sorted(set(st_arr))}
        # attribute the worst frames: the observe call of that frame (same order) and gc
        obs = stages["observe"]
        worst = np.argsort(cp)[::-1][:12]
        rows = []
        for i in worst:
            if i >= len(obs):
                continue
            t0, dt, dcpu = obs[i]
            dec = stages["decide"][i] if i < len(stages["decide"]) else (t0, 0.0, 0.0)
            t1 = dec[0] + dec[1]
            gco = [(round(x[1] * 1e3, 2), x[2]) for x in gcs if x[0] < t1 and x[0] + x[1] > t0]
            sinko = [(x[2], round(x[1] * 1e3, 2)) for x in sink_ops
                     if x[0] < t1 and x[0] + x[1] > t0]
            rows.append({"state": fr["state"].iloc[i], "cp_ms": round(float(cp[i]), 3),
                         "observe_ms": round(dt * 1e3, 3),
                         "observe_cpu_ms": round(dcpu * 1e3, 3),
                         "decide_ms": round(dec[1] * 1e3, 3),
                         "decide_cpu_ms": round(dec[2] * 1e3, 3),
                         "gc": gco, "sink_ops": sinko})
        res["worst"] = rows
    (out / f"profile-{args.kind}.json").write_text(json.dumps(res, indent=1))
    if args.json:
        print(json.dumps(res))
    else:
        print(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
