"""The base of every protocol: a states enum, a declared transition table, ``decide()``.

A protocol subclasses :class:`Machine`, names its ``State`` enum, its ``TRANSITIONS`` table and
its ``initial`` state, and implements :meth:`Machine.observe` (tracking for the current state)
and :meth:`Machine.decide` (one :class:`~ekstretch.engine.commands.Command` per frame). It moves
between states only with :meth:`Machine.go`, which refuses a transition the table does not
declare (:class:`TransitionError`) and queues a ``transition`` document. A protocol holds no
file, no thread and no clock: the engine owns those.
"""

from __future__ import annotations

import enum
from typing import Any, ClassVar

from ekstretch.engine import documents
from ekstretch.engine.commands import Command, Feedback, Observation
from ekstretch.hardware.base import Frame


class TransitionError(RuntimeError):
    """A state change the protocol's transition table does not declare."""


class ControlError(ValueError):
    """A live control request (gain, voltage, …) refused, with the reason."""


class Machine:
    """A protocol as a declared state machine.

    Class attributes a subclass sets:
        State: its ``enum.StrEnum`` of states.
        TRANSITIONS: ``{state: frozenset(next states)}``; every state must appear.
        initial: the state a run starts in.
        IDLE_STATES: states in which nothing is held (pause puts the outputs at 0 V there).
    """

    State: ClassVar[type[enum.StrEnum]]
    TRANSITIONS: ClassVar[dict[Any, frozenset[Any]]]
    initial: ClassVar[Any]
    IDLE_STATES: ClassVar[frozenset[Any]] = frozenset()

    def __init__(self) -> None:
        missing = set(self.State) - set(self.TRANSITIONS)
        if missing:
            raise TypeError(f"{type(self).__name__}.TRANSITIONS lacks {sorted(missing)}")
        self.state = self.initial
        self.t_state_s = float("nan")
        self._pending: list[dict[str, Any]] = []
        self.molecule_id = -1

    # ------------------------------------------------------------------ transitions
    def start(self, t_s: float) -> None:
        """Enter the initial state at ``t_s`` (the engine calls this on the first frame)."""
        self.t_state_s = t_s
        self._pending.append(documents.make(
            "transition", t_s, from_state=None, to_state=str(self.initial), reason="start",
            molecule_id=self.molecule_id))
        self.on_enter(self.initial, t_s)

    def go(self, to: Any, t_s: float, reason: str) -> None:
        """Move to state ``to`` (declared in TRANSITIONS), queue its transition document and
        call :meth:`on_enter`."""
        if to not in self.TRANSITIONS[self.state]:
            raise TransitionError(f"{type(self).__name__}: {self.state} → {to} is not a "
                                  f"declared transition ({reason})")
        self._pending.append(documents.make(
            "transition", t_s, from_state=str(self.state), to_state=str(to), reason=reason,
            molecule_id=self.molecule_id))
        self.state = to
        self.t_state_s = t_s
        self.on_enter(to, t_s)

    def emit(self, doc: dict[str, Any]) -> None:
        """Queue a document (molecule_start/end, event, …) to go out after this frame."""
        self._pending.append(doc)

    def document_slot(self) -> int:
        """Where the next queued document goes: keep it to :meth:`insert_document` a document
        built later (in :meth:`after_write`) in this frame's order."""
        return len(self._pending)

    def insert_document(self, slot: int, doc: dict[str, Any]) -> None:
        """Queue ``doc`` at ``slot`` (from :meth:`document_slot` in the same frame)."""
        self._pending.insert(slot, doc)

    def take_documents(self) -> list[dict[str, Any]]:
        """The documents queued since the last call (the engine emits them)."""
        out, self._pending = self._pending, []
        return out

    def shift_timers(self, dt_s: float) -> None:
        """Leave ``dt_s`` (a pause) out of the state timers; subclasses shift their own too."""
        self.t_state_s += dt_s

    # ------------------------------------------------------------------ to override
    def warmup(self) -> None:
        """Run the compiled kernels once before the loop (no JIT on the first frames)."""

    def initial_roi(self) -> tuple[int, int, int, int] | None:
        """The camera ROI to set before the sequence starts (None: leave it)."""
        return None

    def on_enter(self, state: Any, t_s: float) -> None:
        """Called after every transition into ``state``."""

    def observe(self, frame: Frame) -> Observation:
        """Track this frame for the current state."""
        raise NotImplementedError

    def decide(self, frame: Frame, obs: Observation) -> Command:
        """The command for this frame (exactly one call per frame)."""
        raise NotImplementedError

    def after_write(self) -> None:
        """Called once per frame after its voltages are written (or, for a last frame whose
        write did not happen — a fault —, when the loop ends): work of :meth:`decide` that does not
        change the frame's command goes here, off the control path; it may queue documents
        (they go out with the frame's)."""

    def hold(self, frame: Frame, obs: Observation) -> Command:
        """While paused: keep holding what is held (no transitions, no recording)."""
        return Command(voltages=(0.0, 0.0))

    def apply_control(self, action: str, value: float) -> str:
        """A live control (``gain``, ``voltage``); returns what was done or raises
        :class:`ControlError`."""
        raise ControlError(f"{type(self).__name__} has no live control {action!r}")

    def limits(self) -> dict[str, Any]:
        """Limits of the live controls (for a dashboard)."""
        return {}

    # ------------------------------------------------------------------ docs
    @classmethod
    def diagram(cls) -> str:
        """The transition table as a Mermaid ``stateDiagram-v2`` (for the docs)."""
        lines = ["stateDiagram-v2", f"    [*] --> {cls.initial}"]
        for s in cls.State:
            for t in sorted(cls.TRANSITIONS[s], key=lambda x: list(cls.State).index(x)):
                lines.append(f"    {s} --> {t}")
        return "\n".join(lines)


def feedback_hold(vs_V: float, gain_V_per_um: float | None = None) -> Command:
    """Feedback about x = 0 at ``vs_V``."""
    return Command(feedback=Feedback(vs_V, 0.0, gain_V_per_um))
