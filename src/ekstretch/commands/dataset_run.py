"""Shared plumbing of the dataset protocols (``stretch``, ``sort``): opening a new run or
resuming one, and running a session of it with progress, dashboard and summary."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from ekstretch import __version__
from ekstretch.commands.experiment import obtain_calibration, open_instrument


@dataclass
class OpenRun:
    """A run folder ready for a session: dataset, settings, calibration and instrument."""

    ds: Any
    settings: Any
    calibration: Any
    instrument: Any
    meta: dict[str, Any]
    total_s: float
    timing: str


def resume_run(resume_dir: str, hardware: Any, protocol: str,
               duration_s: float | None) -> OpenRun:
    """Reopen an interrupted run (its stored settings, calibration and plan); the seed moves
    on with each session so a resumed twin does not replay the first one."""
    from ekstretch.config import Settings
    from ekstretch.data.dataset import DatasetError, RunDataset
    from ekstretch.tracking.calibration import Calibration

    try:
        kind = json.loads((Path(resume_dir) / "run.json").read_text()).get("protocol", "stretch")
    except (OSError, ValueError):
        kind = protocol  # RunDataset.resume reports what is wrong with the folder
    if kind != protocol:
        raise click.UsageError(f"{resume_dir} is a {kind} run, not a {protocol} run")
    try:
        ds = RunDataset.resume(resume_dir)
    except DatasetError as exc:
        raise click.UsageError(str(exc)) from None
    meta = ds.meta
    s = Settings.model_validate(meta["settings"])
    s = s.model_copy(update={"seed": s.seed + 1000 * (meta["sessions"] - 1)})
    cal = Calibration.from_dict(meta["calibration"])
    total = float(meta["duration_s"]) if duration_s is None else duration_s
    try:
        ins = open_instrument(s, meta.get("backend", "sim"), hardware)
    except BaseException:
        ds.close()
        raise
    return OpenRun(ds, s, cal, ins, meta, total, meta["timing"])


def start_run(out: str, settings: Any, backend: str, hardware: Any, calibration_path: str | None,
              quiet: bool, protocol: str, total_s: float,
              describe: Callable[[Any], dict[str, Any]]) -> OpenRun:
    """Open the instrument, calibrate (or load --calibration) and create the run folder.

    ``describe(calibration)`` returns the protocol's own metadata (its parameters, …) stored in
    run.json beside the settings and calibration, so ``--resume`` can rebuild the run. The
    instrument is closed (outputs at 0 V) if anything here fails.
    """
    from ekstretch.data.dataset import DatasetError, RunDataset

    ins = open_instrument(settings, backend, hardware)
    try:
        cal = obtain_calibration(ins, settings, calibration_path, quiet)
        meta = {"software_version": __version__, "protocol": protocol, "seed": settings.seed,
                "backend": backend, "settings": settings.model_dump(mode="json"),
                "calibration": cal.to_dict(), "duration_s": total_s,
                "timing": settings.control.timing, **describe(cal)}
        try:
            ds = RunDataset.create(out, meta)
        except DatasetError as exc:
            raise click.UsageError(str(exc)) from None
    except BaseException:
        ins.close()
        raise
    return OpenRun(ds, settings, cal, ins, meta, total_s, settings.control.timing)


def run_session(run: OpenRun, name: str, dashboard: Any, as_json: bool,
                session: Callable[[float, float, Any, Any], Any],
                summarize: Callable[[Any, float], dict[str, Any]]) -> dict[str, Any]:
    """Run the rest of the planned duration and write summary.json.

    ``session(remaining_s, start_s, progress, observer)`` runs the protocol and returns its
    StretchRun; ``summarize(molecules, elapsed_s)`` gives the run-level numbers. Returns the
    summary (also written to the run folder).
    """
    from ekstretch.commands.stretch import StretchProgress
    from ekstretch.dashboard.session import dashboard_session

    ds, s, ins = run.ds, run.settings, run.instrument
    start_s = ds.elapsed_s
    remaining = max(run.total_s - start_s, 0.0)
    wall0 = time.perf_counter()
    dash_fields: dict[str, Any] = {}
    try:
        with dashboard_session(dashboard, f"{name} {s.object.name}", ins) as hub:
            if hub is not None:
                hub.event_sink = lambda **entry: ds.log("control", **entry)
            bar = StretchProgress(run.total_s, start_s, len(ds.molecules), disable=as_json)
            bar.bar.set_description(name)
            try:
                result = session(remaining, start_s, bar, hub)
            finally:
                bar.close()
            if hub is not None:
                hub.run_finished(result.summary["stop_reason"])
                dash_fields = hub.summary_fields()
    finally:
        ins.close()
    elapsed = start_s + (remaining if result.summary["stop_reason"] == "duration"
                         else ds.elapsed_s - start_s)
    sm = summarize(ds.molecules, elapsed)
    sm.update(result.summary)
    sm.update(dash_fields)
    sm.update(object=s.object.name, seed=s.seed, duration_s=run.total_s,
              sessions=ds.meta.get("sessions", 1), wall_s=time.perf_counter() - wall0,
              software_version=__version__)
    ds.write_summary({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                      for k, v in sm.items()})
    ds.close()
    return sm
