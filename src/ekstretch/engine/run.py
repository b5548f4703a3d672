"""One experiment run: its folder, its sinks, its engine, its start and stop documents.

Every experiment command does the same::

    with ExperimentRun.new(out, "trap", settings, calibration, instrument, controller,
                           plan={...}, backend=..., hardware=...) as run:
        result = run.run(machine, until_s=...)      # once, or once per segment (sweep)
    summary = summarize(run.root)                    # analysis, from the dataset

``ExperimentRun`` locks the folder, starts the dataset writer and the other sinks (progress,
dashboard, user callables) behind a :class:`~ekstretch.engine.sinks.SinkRunner`, emits the
``start`` document, runs machines on the :class:`~ekstretch.engine.engine.RunEngine`, and on
leaving — normally or by any exception or signal — emits the ``stop`` document, drains the
sinks and releases the folder. The instrument is closed (outputs at 0 V) by the caller's own
``finally``; the engine zeroes the outputs at the end of every machine run as well.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from ekstretch import __version__
from ekstretch.clock import VirtualClock
from ekstretch.data.runfolder import acquire_lock, prepare_new, release_lock
from ekstretch.data.writer import DatasetWriter
from ekstretch.engine import documents
from ekstretch.engine.engine import (
    EngineSettings,
    RunEngine,
    RunResult,
    control_path_stats,
    parse_timing,
)
from ekstretch.engine.machine import Machine
from ekstretch.engine.sinks import Sink, SinkRunner


def engine_settings(settings: Any, timing: str | None = None) -> EngineSettings:
    """The engine's timing from validated :class:`~ekstretch.config.Settings`."""
    c = settings.control
    return EngineSettings(frame_s=settings.timing.frame_s, timing=parse_timing(timing or c.timing),
                          processing_s=c.processing_s, watchdog_frames=c.watchdog_frames,
                          camera_rearms=c.camera_rearms)


class ExperimentRun:
    """A run folder being written (see the module docstring)."""

    def __init__(self, root: Path, start_doc: dict[str, Any], instrument: Any, controller: Any,
                 settings: Any, sinks: list[Sink], molecules: list[dict[str, Any]] | None,
                 timing: str | None = None, t_offset_s: float = 0.0) -> None:
        self.root = root
        self.start_doc = start_doc
        self.instrument = instrument
        self.settings = settings
        self.writer = DatasetWriter(root, instrument.camera.pixel_um, settings.timing.frame_s,
                                    molecules,
                                    realtime=not isinstance(instrument.clock, VirtualClock))
        self.sinks = SinkRunner([self.writer, *sinks])
        self.engine = RunEngine(instrument.camera, instrument.output, instrument.clock,
                                engine_settings(settings, timing), controller, self.sinks)
        self.results: list[RunResult] = []
        self.t_offset_s = t_offset_s
        self._wall0 = time.perf_counter()
        self._closed = False

    # ------------------------------------------------------------------ opening
    @classmethod
    def new(cls, out: str | Path, run_kind: str, settings: Any, calibration: Any,
            instrument: Any, controller: Any, plan: dict[str, Any], backend: str = "sim",
            hardware: Any = None, sinks: list[Sink] | None = None, force: bool = False,
            timing: str | None = None) -> ExperimentRun:
        """A new run in ``out`` (refused if it holds anything, unless ``force``)."""
        root = prepare_new(out, force)
        doc = start_document(run_kind, settings, calibration, backend, hardware, plan, 1)
        return cls(root, doc, instrument, controller, settings, list(sinks or []), None, timing)

    @classmethod
    def resume(cls, root: str | Path, start_doc: dict[str, Any], instrument: Any,
               controller: Any, settings: Any, molecules: list[dict[str, Any]],
               t_offset_s: float, sinks: list[Sink] | None = None,
               timing: str | None = None) -> ExperimentRun:
        """Continue a run in ``root`` (already locked by the caller)."""
        acquire_lock(root)
        return cls(Path(root), start_doc, instrument, controller, settings, list(sinks or []),
                   molecules, timing, t_offset_s)

    def __enter__(self) -> ExperimentRun:
        doc = dict(self.start_doc)
        clock = self.instrument.clock
        if not isinstance(clock, VirtualClock):  # relate the run's times to the host's
            doc["clock_origin_monotonic_s"] = time.perf_counter() - clock.now()
        self.engine.emit(doc)
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        reason, error = self.stop_reason, self.error
        if exc_type is not None and not self.results:
            reason = "interrupted" if exc_type is KeyboardInterrupt else (
                "terminated" if exc_type.__name__ == "Terminated" else "error")
            error = f"{exc_type.__name__}: {exc}"
        elif exc_type is not None:
            reason = "interrupted" if exc_type is KeyboardInterrupt else (
                "terminated" if exc_type.__name__ == "Terminated" else "error")
            error = f"{exc_type.__name__}: {exc}"
        self.close(reason, error)

    # ------------------------------------------------------------------ running
    def run(self, machine: Machine, until_s: float | None = None,
            max_frames: int | None = None, segment: int = 0) -> RunResult:
        """Run one machine (a segment of the run) on the engine."""
        self.engine.segment = segment
        res = self.engine.run(machine, until_s=until_s, max_frames=max_frames)
        self.results.append(res)
        return res

    def event(self, name: str, **data: Any) -> None:
        """Log an ``event`` document (segment boundaries, notes)."""
        self.engine.emit(documents.make("event", self.engine.clock.now(), name=name,
                                        data=documents.json_safe(data)), final=True)

    @property
    def stop_reason(self) -> str:
        """The run's stop reason: the first failing segment's, else the last one's."""
        for r in self.results:
            if r.stop_reason != "completed" and r.stop_reason != "duration" and \
                    r.stop_reason != "no_object":
                return r.stop_reason
        return self.results[-1].stop_reason if self.results else "error"

    @property
    def error(self) -> str | None:
        """The error of the run's stop reason, if any."""
        for r in self.results:
            if r.error:
                return r.error
        return None

    def close(self, reason: str | None = None, error: str | None = None) -> dict[str, Any]:
        """Emit the stop document, drain the sinks, release the folder (idempotent)."""
        if self._closed:
            return {}
        self._closed = True
        cp = (np.concatenate([r.control_path_us for r in self.results]) if self.results
              else np.zeros(0))
        stop = documents.make(
            "stop", self.engine.clock.now(), stop_reason=reason or self.stop_reason,
            error=error if error is not None else self.error,
            frames=int(sum(r.frames for r in self.results)),
            dropped_frames=int(sum(r.dropped_frames for r in self.results)),
            overruns=int(sum(r.overruns for r in self.results)),
            rearms=int(sum(r.rearms for r in self.results)),
            paused_s=float(sum(r.paused_s for r in self.results)),
            wall_s=time.perf_counter() - self._wall0, **control_path_stats(cp),
        )
        try:
            self.engine.emit(stop, final=True)
            stats = self.sinks.stats()
            stop["sinks"] = stats
        finally:
            self.sinks.close()
            release_lock(self.root)
        self.stop_doc = stop
        return stop


def start_document(run_kind: str, settings: Any, calibration: Any, backend: str,
                   hardware: Any, plan: dict[str, Any], session: int) -> dict[str, Any]:
    """The ``start`` document: everything needed to know (and resume) what ran."""
    return documents.make(
        "start", 0.0, run_kind=run_kind, settings=settings.model_dump(mode="json"),
        calibration=None if calibration is None else calibration.to_dict(),
        software_version=__version__, seed=int(settings.seed), backend=backend,
        hardware_profile=getattr(hardware, "name", hardware), plan=documents.json_safe(plan),
        session=session, wall_time_iso=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    )


def finite_or_none(v: Any) -> Any:
    """NaN/inf → None (valid JSON)."""
    return v if not isinstance(v, float) or math.isfinite(v) else None
