"""``ekstretch sweep``: the paper's gain sweep (Fig. 4a), one trap run per gain."""

from __future__ import annotations

import math

import click
from tqdm import tqdm

from ekstretch.commands.common import build_settings, settings_options
from ekstretch.commands.experiment import (
    DURATION,
    experiment_options,
    finish,
    fit_time_step,
    obtain_calibration,
    open_instrument,
    timing_overrides,
)


def parse_gains(text: str) -> list[float]:
    """'1:11:1' (start:stop:step, stop included) or '1,2,5.5' → gains in V/µm."""
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3 or parts[2] <= 0 or parts[1] < parts[0]:
                raise ValueError
            n = int(math.floor((parts[1] - parts[0]) / parts[2] + 1e-9)) + 1
            gains = [parts[0] + i * parts[2] for i in range(n)]
        else:
            gains = [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise click.BadParameter(
            f"{text!r}: use start:stop:step (e.g. 1:11:1) or a list (e.g. 1,2,5.5)"
        ) from None
    if not gains or min(gains) < 0 or len(gains) > 200:
        raise click.BadParameter(f"{text!r}: need 1–200 gains, all ≥ 0 V/µm")
    return [round(g, 10) for g in gains]


@click.command()
@settings_options
@click.option("--voltage", type=click.FloatRange(min=0), default=50.0, show_default=True,
              help="Stretching voltage Vs, V.")
@click.option("--gains", default="1:11:1", show_default=True,
              help="Gains in V/µm: start:stop:step or a comma list.")
@click.option("--duration", type=DURATION, default="60s", show_default=True,
              help="Hold time per gain: 30s, 2min, … (a bare number is seconds).")
@click.option("--resume", "resume_dir", type=click.Path(file_okay=False, exists=True),
              default=None, help="Continue an interrupted sweep with its next gain.")
@experiment_options
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Output folder.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Run the gains as a study: one trap run per gain on a local Dask cluster "
                   "of N processes (ekstretch study).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Run the gains as a study on an existing Dask cluster.")
def sweep(preset, config_path, seed, voltage, gains, duration, resume_dir, as_json, force,
          hardware, backend, calibration_path, controller, exposure_ms, frame_ms, timing,
          out, workers, scheduler) -> None:
    """Trap and hold at each gain in turn (one segment of the run per gain and timing); writes
    the run's dataset and sweep.parquet (one row per gain and timing: the trap summary keys plus
    gain_V_per_um and ringing_hz).

    Without --timing the sweep runs the paper's `frame` timing and then `asap` beside it."""
    from ekstretch.analysis.summary import summarize_run, sweep_rows
    from ekstretch.commands.trap import trap_machine, trap_params
    from ekstretch.config import Settings
    from ekstretch.control.controllers import controller_params, make_controller
    from ekstretch.data.reader import open_run
    from ekstretch.data.runfolder import (
        RunFolderError,
        acquire_lock,
        prepare_new,
        release_lock,
    )
    from ekstretch.data.writer import write_parquet_atomic
    from ekstretch.engine.run import ExperimentRun, start_document
    from ekstretch.tracking.calibration import Calibration

    if (out is None) == (resume_dir is None):
        raise click.UsageError("give either --out DIR (a new sweep) or --resume DIR")
    if resume_dir is not None and (workers is not None or scheduler is not None):
        raise click.UsageError("--resume continues a one-process sweep; a sweep with --workers "
                               "resumes by running it again with the same --out")
    done: set[int] = set()
    try:
        if resume_dir is not None:
            acquire_lock(resume_dir)
            old = open_run(resume_dir, frames=False)
            if old.run_kind != "sweep":
                raise click.UsageError(f"{resume_dir} is a {old.run_kind} run, not a sweep")
            plan = old.meta["plan"]
            s = Settings.model_validate(old.meta["settings"])
            done = {d["data"].get("plan_index", d["data"]["segment"])
                    for d in old.of_kind("event", "segment_end")
                    if d["data"].get("stop_reason") in ("completed", "escaped", "lost",
                                                        "no_object")}
            if len(done) == len(plan["segments"]):
                raise click.UsageError(f"{resume_dir}: every gain of this sweep is done; "
                                       "nothing to resume")
            out_dir = old.root
            sessions = int(old.meta.get("sessions", 1)) + 1
        else:
            gain_list = parse_gains(gains)
            base = build_settings(preset, config_path, seed)
            ov = fit_time_step(timing_overrides(frame_ms, exposure_ms), base)
            timings = [timing] if timing else ["frame", "asap"]
            ov.update({"control.stretch_voltage_V": voltage, "control.timing": timings[0],
                       "control.controller": controller})
            s = build_settings(preset, config_path, seed, **ov)
            _check_gains(s, gain_list, timings, voltage)
            if workers is not None or scheduler is not None:
                from ekstretch.commands.study import sweep_as_study

                return sweep_as_study(
                    out=out, settings=s, preset=preset, config_path=config_path, seed=seed,
                    voltage=voltage, segments=[(tm, g) for tm in timings for g in gain_list],
                    duration=duration, calibration_path=calibration_path,
                    controller=controller, exposure_ms=exposure_ms, frame_ms=frame_ms,
                    backend=backend, hardware=hardware, as_json=as_json, workers=workers,
                    scheduler=scheduler)
            out_dir = prepare_new(out, force)
            plan = {"voltage_V": voltage, "timings": timings, "gains_V_per_um": gain_list,
                    "hold_s": duration, "controller": s.control.controller,
                    "segments": [[tm, g] for tm in timings for g in gain_list]}
            sessions = 1
    except RunFolderError as exc:
        if resume_dir is not None:
            release_lock(resume_dir)
        raise click.UsageError(str(exc)) from None
    except BaseException:
        if resume_dir is not None:
            release_lock(resume_dir)
        raise
    ins = open_instrument(s, backend if resume_dir is None else old.meta.get("backend", "sim"),
                          hardware, run_dir=out_dir)
    try:
        if resume_dir is not None:
            cal = Calibration.from_dict(old.meta["calibration"])
        else:
            cal = obtain_calibration(ins, s, calibration_path, as_json)
        ctrl = make_controller(s.control.controller, plan["gains_V_per_um"][0],
                               plan["voltage_V"], s.device.electronics.v_max_V,
                               **controller_params(s.control.controller, s, cal))
        if resume_dir is None:
            run_ctx = ExperimentRun.new(out_dir, "sweep", s, cal, ins, ctrl, plan, backend,
                                        hardware, force=True)
        else:
            doc = start_document("sweep", s, cal, old.meta.get("backend", "sim"), hardware,
                                 plan, sessions)
            run_ctx = ExperimentRun.resume(out_dir, doc, ins, ctrl, s, [], 0.0)
        with run_ctx as run:
            todo = [(i, tm, g) for i, (tm, g) in enumerate(plan["segments"]) if i not in done]
            bar = tqdm(todo, unit="gain", desc="sweep", disable=as_json, leave=False)
            for i, tm, g in bar:
                # a new segment number per session: a gain cut by a kill is redone in full,
                # its partial frames stay under the old number
                seg = i + 1000 * (sessions - 1)
                bar.set_postfix_str(f"{tm}, G={g:g} V/µm")
                run.engine.settings = _with_timing(run.engine.settings, tm)
                hold_gain = g if s.control.controller == "proportional" else None
                params = trap_params(s, plan["voltage_V"], plan["hold_s"],
                                     capture_gain=s.control.gain_V_per_um)
                run.event("segment_start", segment=seg, plan_index=i, timing=tm,
                          gain_V_per_um=g)
                res = run.run(trap_machine(ins, s, cal, params, hold_gain), segment=seg)
                run.event("segment_end", segment=seg, plan_index=i,
                          stop_reason=res.stop_reason, error=res.error)
                if res.failed or res.stop_reason in ("interrupted", "terminated",
                                                     "stopped by user"):
                    break
            bar.close()
    finally:
        ins.close()
    df = sweep_rows(open_run(out_dir))
    if len(df):
        write_parquet_atomic(df, out_dir / "sweep.parquet")
    summary = summarize_run(out_dir)
    lines = [f"gain sweep of {s.object.name} at {plan['voltage_V']:g} V "
             f"({s.timing.frame_s * 1e3:g} ms frames, {s.timing.exposure_s * 1e3:g} ms exposure):",
             "  timing  G (V/µm)  σx (µm)  σy (µm)  ringing (Hz)  stop"]
    for r in df.to_dict("records"):
        lines.append(f"  {r['timing']:6s}  {r['gain_V_per_um']:8.2f}  {_n(r['sigma_x_um'])}  "
                     f"{_n(r['sigma_y_um'])}  {_n(r['ringing_hz'], 12)}  {r['stop_reason']}")
    lines.append(f"wrote {out_dir}/sweep.parquet")
    finish(summary, out_dir, as_json, "\n".join(lines))


def _check_gains(s, gains, timings, voltage) -> None:
    """Every gain of the sweep against the predicted instability gain of each timing."""
    from ekstretch.commands.common import settings_refused
    from ekstretch.config import ConfigError, check_gain

    try:
        for tm in timings:
            check_gain(s, max(gains), tm, vs_V=voltage)
    except ConfigError as exc:
        raise settings_refused(exc) from None


def _n(v, width: int = 7) -> str:
    return f"{'—':>{width}s}" if v is None or v != v else f"{v:{width}.3f}"


def _with_timing(es, timing: str):
    from dataclasses import replace

    return replace(es, timing=timing)
