"""Signals as exceptions, so every stage of a run unwinds through its ``finally`` (0 V).

SIGTERM, SIGHUP and SIGQUIT raise :class:`Terminated`; SIGINT raises ``KeyboardInterrupt`` even
when the process was started in the background with SIGINT ignored (``nohup … &`` from a
script). Only the first signal raises: a second one while the program is already shutting down
(zeroing the outputs, writing the data) is noted and swallowed, so it cannot cut the shutdown.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

HANDLED = tuple(s for s in (getattr(signal, n, None) for n in
                            ("SIGTERM", "SIGHUP", "SIGQUIT", "SIGINT")) if s is not None)


class Terminated(BaseException):
    """The process received SIGTERM, SIGHUP or SIGQUIT."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        self.signal_name = signal.Signals(signum).name
        super().__init__(f"terminated by {self.signal_name}")


class _State:
    raised: int | None = None
    later: list[int] = []


def _handler(signum: int, frame: Any) -> None:
    if _State.raised is not None:
        _State.later.append(signum)
        return
    _State.raised = signum
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(signum)


def received() -> int | None:
    """The signal that started the shutdown, or None."""
    return _State.raised


def install() -> None:
    """Make the handled signals raise in the main thread for the rest of the process."""
    if threading.current_thread() is not threading.main_thread():
        return
    for s in HANDLED:
        signal.signal(s, _handler)


@contextmanager
def terminating_signals() -> Iterator[None]:
    """Within the block, the handled signals raise (main thread only); restored afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in HANDLED}
    for s in HANDLED:
        signal.signal(s, _handler)
    try:
        yield
    finally:
        for s, h in old.items():
            if h is not None:
                signal.signal(s, h)
