"""``ekstretch hardware check PROFILE``: open each device, dry-run at 0 V, measure latency and
the cost of an ROI change on the running camera (hardware ROI vs software crop)."""

from __future__ import annotations

import enum
import json
import math
from typing import Any

import click
import numpy as np

from ekstretch.commands.common import build_settings, settings_options
from ekstretch.engine.commands import Command, Observation
from ekstretch.engine.machine import Machine


@click.group()
def hardware() -> None:
    """Real hardware: Micro-Manager cameras and NI-DAQ outputs from a hardware profile."""


@hardware.command("check")
@click.argument("profile")
@settings_options
@click.option("--duration", type=click.FloatRange(min=0.1, max=600), default=2.0,
              show_default=True, help="Length of the 0 V dry run, s.")
@click.option("--roi-px", type=click.IntRange(min=8), default=None,
              help="Side of the centred camera ROI for the dry run (default: tracking ROI).")
@click.option("--roi-changes", type=click.IntRange(min=0, max=100), default=4,
              show_default=True,
              help="ROI changes timed per ROI mode (hardware, software) on the running "
                   "camera; 0 skips the measurement.")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON.")
def check(profile: str, preset: str | None, config_path: str | None, seed: int | None,
          duration: float, roi_px: int | None, roi_changes: int, as_json: bool) -> None:
    """Check a hardware profile (a TOML file, or a built-in: 'twin', 'demo').

    Opens the voltage outputs (0 V) and the camera, runs the frame loop for --duration with
    both outputs held at 0 V, and reports the camera-to-output latency: from a frame reaching
    the host to the write of the voltages computed from it (median, p99, histogram). Then
    times ROI changes on the running camera in both ROI modes: a hardware ROI (sequence
    stop, set, restart) and a software crop of a fixed hardware ROI.
    Exit status 1 if a device fails or the dry run does not complete.
    """
    from ekstretch.hardware.base import HardwareError
    from ekstretch.hardware.profile import ProfileError, load_profile
    from ekstretch.protocols.backend import make_instrument

    try:
        prof = load_profile(profile)
    except ProfileError as exc:
        raise click.BadParameter(str(exc), param_hint="PROFILE") from None
    s = build_settings(preset, config_path, seed)
    lines = [f"hardware profile {prof.name!r}: {prof.description or '(no description)'}"]
    result: dict[str, Any] = {"profile": prof.name, "ok": False}
    try:
        ins = make_instrument(s, "micromanager", hardware=prof)
    except (HardwareError, ValueError) as exc:
        result["error"] = str(exc)
        _report(result, lines + [f"  FAIL  open devices: {exc}"], as_json)
        raise SystemExit(1) from None
    try:
        result.update(_dry_run(ins, s, duration, roi_px))
        if roi_changes and hasattr(ins.camera, "set_roi_mode"):
            try:
                result["roi_change"] = _roi_change_cost(ins.camera, result["roi"],
                                                        roi_changes)
            except (HardwareError, ValueError) as exc:
                result["roi_change"] = {"error": str(exc)}
        read_back = getattr(ins.output, "read_back_V", None)
        if callable(read_back):  # what the devices themselves report after the dry run
            result["outputs_read_back_V"] = [float(v) for v in read_back()]
    finally:
        ins.close()
    result["outputs_zeroed"] = (
        tuple(getattr(ins.output, "v", (0.0, 0.0))) == (0.0, 0.0)
        and all(v == 0.0 for v in result.get("outputs_read_back_V", [])))
    result["ok"] = bool(result["stop_reason"] == "duration" and result["frames"] > 0
                        and result["outputs_zeroed"]
                        and "error" not in result.get("roi_change", {}))
    lines += _describe(result)
    _report(result, lines, as_json)
    if not result["ok"]:
        raise SystemExit(1)


class _DryState(enum.StrEnum):
    DRY_RUN = "dry_run"


class DryRun(Machine):
    """The hardware check's protocol: every frame at 0 V, nothing tracked."""

    State = _DryState
    TRANSITIONS = {_DryState.DRY_RUN: frozenset()}
    initial = _DryState.DRY_RUN
    IDLE_STATES = frozenset({_DryState.DRY_RUN})

    def observe(self, frame: Any) -> Observation:
        """Nothing is tracked."""
        return Observation(False, status="dry_run")

    def decide(self, frame: Any, obs: Observation) -> Command:
        """0 V."""
        return Command(voltages=(0.0, 0.0))


def _dry_run(ins: Any, settings: Any, duration: float, roi_px: int | None) -> dict[str, Any]:
    """Run the frame loop at 0 V; per-frame latencies and camera statistics."""
    from ekstretch.engine.engine import EngineSettings, RunEngine
    from ekstretch.engine.sinks import MemorySink, SinkRunner

    cam, out, clock = ins.camera, ins.output, ins.clock
    h, w = cam.sensor_shape
    side = min(roi_px or settings.tracking.roi_px, h, w)
    cam.set_roi((w - side) // 2, (h - side) // 2, side, side)
    ts = settings.timing
    cam.set_exposure(ts.exposure_s, ts.frame_s)
    mem = MemorySink()
    sinks = SinkRunner([mem])
    engine = RunEngine(cam, out, clock, EngineSettings(
        frame_s=ts.frame_s, watchdog_frames=max(settings.control.watchdog_frames,
                                                1.0 / ts.frame_s)), None, sinks)
    try:
        res = engine.run(DryRun(), until_s=clock.now() + duration)
    finally:
        sinks.close()
    rec = mem.columns()
    t_avail = rec.get("t_available_s", np.zeros(0))
    host_ms = (rec["t_written_s"] - t_avail) * 1e3 if len(t_avail) else np.zeros(0)
    total_ms = (rec["t_written_s"] - rec["t_s"]) * 1e3 if len(t_avail) else np.zeros(0)
    host = np.asarray(host_ms)
    period = float(np.median(np.diff(t_avail))) if len(t_avail) > 2 else math.nan
    edges = np.array([0, 0.25, 0.5, 1, 2, 5, 10, 20, 50, np.inf])
    counts, _ = np.histogram(host, bins=edges) if host.size else (np.zeros(9, int), None)
    return {
        "camera": getattr(cam, "label", type(cam).__name__),
        "sensor_px": list(cam.sensor_shape),
        "pixel_um": cam.pixel_um,
        "roi": list(cam.roi),
        "exposure_s": ts.exposure_s,
        "frame_s": ts.frame_s,
        "readout_latency_s": float(getattr(cam, "readout_latency_s", math.nan)),
        "v_max_V": out.v_max_V,
        "stop_reason": res.stop_reason,
        "error": res.error,
        "frames": res.frames,
        "frame_period_measured_s": period,
        "dropped_frames": res.dropped_frames,
        "buffer_overflows": int(getattr(cam, "buffer_overflows", 0)),
        "latency_median_ms": float(np.median(host)) if host.size else math.nan,
        "latency_p99_ms": float(np.percentile(host, 99)) if host.size else math.nan,
        "latency_max_ms": float(host.max()) if host.size else math.nan,
        "exposure_end_to_write_median_ms": float(np.median(total_ms)) if total_ms.size
        else math.nan,
        "control_path_p999_ms": res.timing_stats()["control_path_p999_ms"],
        "latency_histogram_edges_ms": [float(e) for e in edges[:-1]],
        "latency_histogram_counts": [int(c) for c in counts],
    }


def _roi_change_cost(cam: Any, roi: list[int], n: int) -> dict[str, Any]:
    """Time ROI changes on the running camera in both ROI modes.

    Alternates between the dry run's ROI and the same ROI moved by half its width, each
    change requested right after a frame arrived (as a control loop would). Per change:
    how long ``set_roi`` blocks the caller (``call_ms``), and the gap in the frame stream
    (``gap_ms``: last frame before the request → first frame carrying the new ROI, both at
    the host; ``gap_periods``: that gap in undisturbed frame periods, 1 = no frame lost).
    The software mode keeps the camera's search field (or, on a camera set to hardware
    mode, the bounding box of the two ROIs) as the fixed hardware ROI.
    """
    x0, y0, w, h = (int(v) for v in roi)
    width = cam.sensor_shape[1]
    x1 = x0 + w // 2 if x0 + w // 2 + w <= width else max(x0 - w // 2, 0)
    rois = [(x1, y0, w, h), (x0, y0, w, h)]
    mode0 = cam.roi_mode
    field = None if mode0 == "software" else (min(x0, x1), y0, w + abs(x1 - x0), h)
    clock = cam.clock
    out: dict[str, Any] = {"mode": mode0, "rois": [list(r) for r in rois]}
    try:
        for mode in ("hardware", "software"):
            cam.set_roi_mode(mode, field if mode == "software" else None)
            cam.set_roi(*rois[1])
            if not cam.running:
                cam.start_sequence()
            warm = [cam.next_frame(2.0) for _ in range(5)]
            steps = np.diff([f.t_available_s for f in warm[1:]])
            nums = np.diff([f.frame_number for f in warm[1:]])
            period = float(np.median(steps / np.maximum(nums, 1)))
            call_ms, gap_ms = [], []
            for i in range(n):
                target = rois[i % 2]
                last = cam.next_frame(2.0)
                t0 = clock.now()
                cam.set_roi(*target)
                call_ms.append((clock.now() - t0) * 1e3)
                while True:
                    f = cam.next_frame(2.0)
                    if tuple(f.roi) == target:
                        break
                gap_ms.append((f.t_available_s - last.t_available_s) * 1e3)
            gap = float(np.median(gap_ms))
            out[mode] = {
                "call_ms": float(np.median(call_ms)),
                "call_max_ms": float(np.max(call_ms)),
                "gap_ms": gap,
                "gap_max_ms": float(np.max(gap_ms)),
                "frame_period_ms": period * 1e3,
                "gap_periods": gap / (period * 1e3) if period > 0 else math.nan,
                "hardware_roi": list(cam.hardware_roi),
            }
    finally:
        cam.set_roi_mode(mode0)
        cam.set_roi(x0, y0, w, h)
        cam.stop_sequence()
    return out


def _describe(r: dict[str, Any]) -> list[str]:
    ok = "ok  " if r["ok"] else "FAIL"
    back = r.get("outputs_read_back_V")
    out = [
        f"  ok    outputs: open, zeroed, limit 0…{r['v_max_V']:g} V"
        + (f"; read back after the dry run: V1={back[0]:g} V, V2={back[1]:g} V"
           if back else ""),
        f"  ok    camera {r['camera']!r}: sensor {r['sensor_px'][1]}×{r['sensor_px'][0]} px, "
        f"{r['pixel_um']:.4g} µm/px, ROI {r['roi']}, exposure {r['exposure_s'] * 1e3:g} ms, "
        f"readout {r['readout_latency_s'] * 1e3:.3g} ms",
        f"  {ok}  dry run at 0 V: {r['frames']} frames, period "
        f"{r['frame_period_measured_s'] * 1e3:.2f} ms (set {r['frame_s'] * 1e3:g} ms), "
        f"dropped {r['dropped_frames']}, buffer overflows {r['buffer_overflows']}, "
        f"stop: {r['stop_reason']}" + (f" ({r['error']})" if r["error"] else ""),
        f"  loop latency (frame at host → voltages written): median "
        f"{r['latency_median_ms']:.3f} ms, p99 {r['latency_p99_ms']:.3f} ms, max "
        f"{r['latency_max_ms']:.3f} ms; exposure end → written: median "
        f"{r['exposure_end_to_write_median_ms']:.3f} ms",
    ]
    edges = r["latency_histogram_edges_ms"] + [math.inf]
    counts = r["latency_histogram_counts"]
    top = max(max(counts), 1)
    for lo, hi, c in zip(edges[:-1], edges[1:], counts, strict=True):
        label = f"{lo:g}–{hi:g} ms" if math.isfinite(hi) else f"≥ {lo:g} ms"
        out.append(f"    {label:>12} {c:6d} {'█' * round(40 * c / top)}")
    rc = r.get("roi_change")
    if rc is not None and "error" in rc:
        out.append(f"  FAIL  ROI change: {rc['error']}")
    elif rc is not None:
        out.append(f"  ok    ROI change on the running camera (profile mode: {rc['mode']}), "
                   "median of the changes (1 frame period = no frame lost):")
        for mode in ("hardware", "software"):
            m = rc[mode]
            out.append(
                f"    {mode:>8}: set_roi blocks {m['call_ms']:.3f} ms (max "
                f"{m['call_max_ms']:.3f}); frame gap {m['gap_ms']:.2f} ms (max "
                f"{m['gap_max_ms']:.2f}) = {m['gap_periods']:.2f} frame periods of "
                f"{m['frame_period_ms']:.2f} ms"
            )
    if not r["outputs_zeroed"]:
        out.append("  FAIL  outputs not confirmed at 0 V after the run")
    return out


def _report(result: dict[str, Any], lines: list[str], as_json: bool) -> None:
    if as_json:
        click.echo(json.dumps(_finite(result), indent=2, sort_keys=True, allow_nan=False))
    else:
        click.echo("\n".join(lines))


def _finite(v: Any) -> Any:
    """v with every non-finite float (nested too) replaced by None (valid JSON)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v
