"""Sinks consume a run's documents on their own threads, behind bounded queues.

The engine only ever calls :meth:`SinkRunner.put` (a few µs, never blocks). Each sink has its
own thread and queue, bounded in documents (a sink's own ``max_docs`` attribute, if it has
one, else the runner's) and in bytes (frame images):

* a **critical** sink (the dataset writer, a user callable) that falls behind — its queue full —
  makes :meth:`SinkRunner.put` answer False: the engine then stops the run safely with reason
  ``writer_behind`` (outputs at 0 V; the backlog is still written before the run returns). On
  the twin's virtual clock the engine first waits up to a minute for room (the twin's time
  stands still meanwhile: the run is the same, only slower), so a twin run outpacing its
  writer is throttled, not stopped; on a wall clock it never waits;
* a **lossy** sink (the dashboard, a progress bar) gets frame documents only while it keeps up;
  the frames it missed are counted (``dropped`` per sink, in the stop document and the summary);
  every other document is always delivered.

A sink that raises is reported (``errors``); a failing critical sink stops the run with reason
``writer_error``.

**The control-path gate.** The sinks share the interpreter's lock (the GIL) with the loop: a
sink thread running Python while a frame is being processed takes the lock from the loop every
switch interval, and doubles the frame's control path. So the sinks stay out of it:

* the engine closes the gate (:meth:`~SinkRunner.hold`) from the moment a frame is in hand
  until its voltages are written (:meth:`~SinkRunner.release`). A sink waits at the gate
  before each document, and a sink's long work (the dataset writer's tables) calls
  :func:`checkpoint` between short pieces (≲ 0.3 ms) to wait there too;
* on a wall clock the engine also says when the next frame is due (:meth:`~SinkRunner.
  expect_frame`): a sink does not start a piece within ``GATE_MARGIN_S`` of it, but waits
  until that frame's voltages are written — the sinks work in the idle time between frames;
* on the twin's virtual clock frames come as fast as the twin renders them, so there is no
  idle time to use: the engine waits (:meth:`~SinkRunner.park`, at most ``PARK_WAIT_S``)
  until every sink has reached the gate before it takes the frame in hand. The twin's time
  stands still meanwhile, as a camera's frame interval would pass on the instrument.

A sink never waits at the gate longer than ``GATE_MAX_WAIT_S`` at a time, so a gate left
closed cannot stall it; a put that must wait for room (the twin's throttle) opens the gate.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any, Protocol, runtime_checkable

from ekstretch.engine.documents import NOT_SERIALISED

#: the longest a sink waits at a closed control-path gate before going on anyway, s
GATE_MAX_WAIT_S = 0.05
#: on a wall clock, no sink starts a piece of work this close to the next frame's arrival, s
GATE_MARGIN_S = 0.003
#: on the twin's virtual clock, the longest the engine waits for the sinks to reach the gate, s
PARK_WAIT_S = 0.02

_tls = threading.local()


class _Gate:
    """The control-path gate (module docstring): open or closed, whether the engine is parking
    (waiting for the sinks before it takes a frame in hand), the number of sink threads running
    sink code (not parked at the gate or on an empty queue), the number of openings, and when
    the next frame is due (``perf_counter`` s; inf: not known)."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self.is_open = True
        self.parking = False
        self.active = 0
        self.openings = 0
        self.next_due = math.inf
        self._waiting: dict[int, int] = {}  # sink thread → the openings when it began to wait

    def close(self) -> None:
        self.is_open = False

    def open(self) -> None:
        with self._cv:
            self.is_open = True
            self.openings += 1
            self._cv.notify_all()

    def clear_to_run(self) -> bool:
        return self.is_open and time.perf_counter() < self.next_due - GATE_MARGIN_S

    def enter(self) -> None:
        """A sink thread is about to run sink code: if the gate is closed or the next frame is
        about to come, wait (bounded) for the next opening — or, if the loop closed the gate
        again before this thread got to run, for the engine parking (it then waits for this
        thread's piece of work before it takes the frame in hand). Checked and counted under
        the lock, so :meth:`park` never misses a sink starting."""
        with self._cv:
            if not self.clear_to_run():
                me, seen = threading.get_ident(), self.openings
                self._waiting[me] = seen
                self._cv.wait_for(lambda: self.openings != seen
                                  and (self.parking or self.clear_to_run()), GATE_MAX_WAIT_S)
                del self._waiting[me]
            self.active += 1

    def leave(self) -> None:
        with self._cv:
            self.active -= 1
            if self.active == 0:
                self._cv.notify_all()

    def park(self, timeout_s: float) -> None:
        """Wait until no sink runs sink code and none is owed its turn (waiting since before
        the last opening: it runs its piece now, and this waits for it)."""
        with self._cv:
            self.parking = True
            self._cv.notify_all()
            self._cv.wait_for(lambda: self.active == 0 and all(
                seen == self.openings for seen in self._waiting.values()), timeout_s)
            self.parking = False


def checkpoint() -> None:
    """Wait while the run's loop is on (or about to start) a frame's control path (see the
    module docstring).

    Called between the pieces of a sink's long work; returns at once when the gate is open, or
    when not called on a sink's thread."""
    gate: _Gate | None = getattr(_tls, "gate", None)
    if gate is not None and not gate.clear_to_run():
        gate.leave()
        gate.enter()


@runtime_checkable
class Sink(Protocol):
    """A consumer of run documents (called on its own thread)."""

    name: str
    critical: bool

    def __call__(self, doc: dict[str, Any]) -> None:
        """Consume one document."""
        ...

    def close(self) -> None:
        """The run is over (after its stop document)."""
        ...


class CallableSink:
    """A user function as a sink: ``fn(doc)`` for every document (critical by default)."""

    def __init__(self, fn: Callable[[dict[str, Any]], None], name: str = "callable",
                 critical: bool = True) -> None:
        self.fn, self.name, self.critical = fn, name, critical

    def __call__(self, doc: dict[str, Any]) -> None:
        """Pass the document on."""
        self.fn(doc)

    def close(self) -> None:
        """Nothing to release."""


def _cost(doc: dict[str, Any]) -> int:
    img = doc.get("image")
    return 256 + (int(img.nbytes) if img is not None else 0)


class _Worker:
    def __init__(self, sink: Sink, max_docs: int, max_bytes: int,
                 gate: _Gate) -> None:
        self.sink = sink
        self.gate = gate
        self.critical = bool(getattr(sink, "critical", True))
        self.max_docs, self.max_bytes = max_docs, max_bytes
        self.q: deque[dict[str, Any] | None] = deque()
        self.bytes = 0
        self.cv = threading.Condition()
        self.dropped = 0
        self.errors: list[str] = []
        self.max_backlog = 0
        self.thread = threading.Thread(target=self._run, name=f"sink-{sink.name}", daemon=True)
        self.thread.start()

    def put(self, doc: dict[str, Any], wait_s: float = 0.0) -> bool:
        cost = _cost(doc)
        with self.cv:
            full = len(self.q) >= self.max_docs or self.bytes + cost > self.max_bytes
            if full and self.critical and wait_s > 0:
                self.gate.open()  # the sinks must run to make room
                deadline = time.monotonic() + wait_s
                while full and (left := deadline - time.monotonic()) > 0:
                    self.cv.wait(left)
                    full = len(self.q) >= self.max_docs or self.bytes + cost > self.max_bytes
            if full:
                if self.critical:
                    return False
                if doc["doc"] == "frame":
                    self.dropped += 1
                    return True
            self.q.append(doc)
            self.bytes += cost
            if len(self.q) > self.max_backlog:
                self.max_backlog = len(self.q)
            self.cv.notify()
        return True

    def _run(self) -> None:
        _tls.gate = self.gate
        while True:
            with self.cv:
                while not self.q:
                    self.cv.wait()
                doc = self.q.popleft()
            if doc is None:
                break
            self.gate.enter()  # not while the loop is on a frame's control path
            try:
                self.sink(doc)
            except Exception as exc:  # noqa: BLE001 - reported, never raised into the loop
                self.errors.append(f"{type(exc).__name__}: {exc}")
            finally:
                self.gate.leave()
                with self.cv:
                    self.bytes -= _cost(doc)
                    self.cv.notify_all()  # a put waiting for room
        try:
            self.sink.close()
        except Exception as exc:  # noqa: BLE001 - reported
            self.errors.append(f"close: {type(exc).__name__}: {exc}")

    def finish(self, timeout_s: float | None) -> bool:
        with self.cv:
            self.q.append(None)
            self.cv.notify()
        self.thread.join(timeout_s)
        return not self.thread.is_alive()


class SinkRunner:
    """The run's sinks, each on its own thread (see the module docstring)."""

    def __init__(self, sinks: Iterable[Sink], max_docs: int = 20000,
                 max_bytes: int = 512 * 2**20) -> None:
        self._gate = _Gate()
        self._workers = [_Worker(s, int(getattr(s, "max_docs", max_docs)), max_bytes,
                                 self._gate) for s in sinks]
        self.behind: str | None = None

    def hold(self) -> None:
        """Close the control-path gate: each sink finishes the piece of work it is in, then
        waits (see the module docstring). Called by the engine when a frame is in hand."""
        self._gate.close()

    def park(self, timeout_s: float = PARK_WAIT_S) -> None:
        """Wait (at most ``timeout_s``) until no sink is running sink code: all are waiting at
        the gate or for documents (the engine, on the twin's virtual clock, after
        :meth:`hold`)."""
        self._gate.park(timeout_s)

    def release(self) -> None:
        """Open the gate again (the frame's voltages are written)."""
        self._gate.open()

    def expect_frame(self, t_perf_s: float) -> None:
        """The next frame is due at ``time.perf_counter()`` = ``t_perf_s`` (a wall-clock run;
        inf: not known): sinks start no work within ``GATE_MARGIN_S`` of it."""
        self._gate.next_due = t_perf_s

    @property
    def names(self) -> list[str]:
        """The sinks' names."""
        return [w.sink.name for w in self._workers]

    def put(self, doc: dict[str, Any], wait_s: float = 0.0) -> bool:
        """Hand one document to every sink; False when a critical sink is full (after waiting
        up to ``wait_s`` for room: the engine waits only on the twin's virtual clock)."""
        ok = True
        for w in self._workers:
            if not w.put(doc, wait_s):
                ok = False
                self.behind = self.behind or w.sink.name
        return ok

    def put_final(self, doc: dict[str, Any], timeout_s: float = 60.0) -> None:
        """Deliver a document even to a full critical sink (after the loop: waits for room)."""
        t_end = time.monotonic() + timeout_s
        for w in self._workers:
            while not w.put(doc):
                if time.monotonic() > t_end:
                    w.errors.append(f"could not deliver the final {doc['doc']} document")
                    break
                time.sleep(0.002)

    def failed(self) -> str | None:
        """The first error of a critical sink, or None."""
        for w in self._workers:
            if w.critical and w.errors:
                return f"{w.sink.name}: {w.errors[0]}"
        return None

    def stats(self) -> dict[str, Any]:
        """Per sink: frames dropped (lossy), errors, largest backlog (documents)."""
        return {w.sink.name: {"dropped_documents": w.dropped, "errors": list(w.errors),
                              "max_backlog_documents": w.max_backlog} for w in self._workers}

    def close(self, timeout_s: float | None = None) -> bool:
        """Let every sink drain its queue and close; True if all finished in time."""
        self._gate.next_due = math.inf
        self._gate.open()
        return all([w.finish(timeout_s) for w in self._workers])


_NOT_COLUMNS = frozenset({*NOT_SERIALISED, "doc", "schema_version"})


class MemorySink:
    """Collects a run's documents in memory (tuning holds, tests, notebooks): ``frames`` are
    the frame records as columns (images dropped), ``docs`` every other document."""

    name = "memory"
    critical = True

    def __init__(self) -> None:
        self._rows: list[dict[str, Any]] = []
        self.docs: list[dict[str, Any]] = []

    def __call__(self, doc: dict[str, Any]) -> None:
        """Keep the document (a frame's record without its image)."""
        if doc["doc"] == "frame":
            self._rows.append({k: v for k, v in doc.items()
                               if k not in _NOT_COLUMNS})
        else:
            self.docs.append(doc)

    def close(self) -> None:
        """Nothing to release."""

    def columns(self) -> dict[str, Any]:
        """The frame records as numpy arrays by column."""
        import numpy as np

        if not self._rows:
            return {}
        keys = list(self._rows[0])
        return {k: np.array([r.get(k) for r in self._rows]) for k in keys}
