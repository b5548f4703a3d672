"""The run engine: one frame loop for every experiment, documents out, sinks off the control path.

An experiment is a :class:`~ekstretch.engine.machine.Machine` (a protocol: its states, its
declared transitions and one ``decide()`` per frame) run by a
:class:`~ekstretch.engine.engine.RunEngine` on an instrument (camera, outputs, clock). The engine
owns the loop, the signals, pause/resume/stop, the watchdog and the safe zero; it emits versioned
documents (:mod:`ekstretch.engine.documents`) to sinks (:mod:`ekstretch.engine.sinks`) — the
dataset writer, the dashboard, progress bars, user callables — each on its own thread behind a
bounded queue, so nothing slow runs between a frame's arrival and its voltage write.
"""

from ekstretch.engine.commands import Command, Feedback, Observation
from ekstretch.engine.documents import SCHEMA_VERSION
from ekstretch.engine.engine import EngineSettings, RunEngine, RunResult
from ekstretch.engine.machine import ControlError, Machine, TransitionError
from ekstretch.engine.sinks import CallableSink, Sink, SinkRunner, checkpoint

__all__ = [
    "SCHEMA_VERSION",
    "CallableSink",
    "Command",
    "ControlError",
    "EngineSettings",
    "Feedback",
    "Machine",
    "Observation",
    "RunEngine",
    "RunResult",
    "Sink",
    "SinkRunner",
    "TransitionError",
    "checkpoint",
]
