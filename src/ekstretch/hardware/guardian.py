"""The guardian: a separate process that zeroes the outputs when the run process dies.

0 V on every exit path of ekstretch (signals, exceptions) is the run engine's job. What no
code inside a process can catch — SIGKILL, a segfault, the OOM killer — is this module's:
every run that drives real-time outputs starts a guardian (:class:`Guardian`), a plain
subprocess (``python -m ekstretch.hardware.guardian``, a session of its own, so that a
Ctrl-C or hang-up of the terminal does not reach it, and sharing no state with the run).
It watches the run process by

* the pipe of its stdin, whose write end only the run process holds: EOF = the process is
  gone (the kernel closes it however the process ends);
* a pidfd of the run process (Linux ≥ 5.3), readable once it has exited — this also catches
  a death while a forked child still holds the pipe;
* the run process's pending signals and flags in ``/proc/PID/stat``, read every
  :data:`POLL_MS`: a SIGKILL shows there the moment it is sent, and a fatal signal sets
  PF_EXITING when it is acted on, while the pipe closes only after the kernel has torn the
  process down — for a run process of ~400 MB that takes 50–300 ms on a loaded machine.

The guardian asks for real-time scheduling (SCHED_FIFO 1; it sleeps but for a read of a few
bytes every 10 ms) and runs at normal priority where that is not allowed; ``guardian.jsonl``
says which. When the run process dies without saying goodbye, the guardian opens each output
and writes
0 V — within a few ms; the requirement is 100 ms — records that it did (one JSON line in
``guardian.jsonl`` of the run folder, a message on stderr), and exits. On a normal close the
run process zeroes its outputs itself and sends ``stop``: the guardian exits without
touching them (``zero`` instead makes it zero them first, for a close whose own 0 V failed).

Outputs are described by JSON specs, ``{"kind": KIND, ...}``, from the output backends'
``guardian_spec()``. :data:`ZEROERS` maps a kind to ``"module:function"``, imported when the
guardian starts (not at the death, where an import would cost time); the function takes the
spec, writes 0 V and raises if it could not. :data:`PREPARERS` optionally maps a kind to a
function called at start that returns the zeroing callable (the twin card connects early).

Protocol on the guardian's stdin: one JSON line ``{"outputs": [spec, ...], "log": path|null,
"parent_pid": int, "t0_monotonic_s": float}``, then ``stop`` or ``zero`` lines. On stdout
it answers ``ready`` once armed (or ``error: …``).
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import json
import logging
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

ZEROERS: dict[str, str] = {
    "twin_card": "ekstretch.hardware.twin_card:zero_from_spec",
    "nidaqmx": "ekstretch.hardware.nidaq:zero_from_spec",
    "mm_da": "ekstretch.hardware.mm_output:zero_from_spec",
}
"""Output kind → ``"module:function"`` writing 0 V from a spec (resolved in the guardian);
the function raises if it could not, and may return a dict of details."""

PREPARERS: dict[str, str] = {
    "twin_card": "ekstretch.hardware.twin_card:prepare_zero",
    "nidaqmx": "ekstretch.hardware.guardian:prepare_nidaq_zero",
}
"""Output kind → ``"module:function"`` called at start, returning the zeroing callable."""

POLL_MS = 10
"""Period of the guardian's look at the parent's process flags, ms."""
RETRY_S = 2.0
"""How long the guardian keeps trying an output that refuses the 0 V (e.g. a DAQ channel
still reserved by the dying process until the kernel has closed its handles), s."""
_PF_DYING = 0x4 | 0x200 | 0x400  # PF_EXITING | PF_DUMPCORE | PF_SIGNALED
_SIGKILL_BIT = 1 << (signal.SIGKILL - 1)  # in the pending-signals field of /proc/PID/stat

ARM_TIMEOUT_S = 20.0
"""How long :meth:`Guardian.start` waits for the guardian to report ``ready``."""


def resolve(path: str) -> Callable[..., Any]:
    """The function named by ``"module:function"``."""
    mod, _, name = path.partition(":")
    return getattr(importlib.import_module(mod), name)


def prepare_nidaq_zero(spec: dict[str, Any]) -> Callable[[], Any]:
    """Import nidaqmx now (a second or so on some machines), so that the zeroing at the
    parent's death only opens a task and writes (``nidaq.zero_from_spec``)."""
    from ekstretch.hardware.nidaq import import_nidaqmx, zero_from_spec

    import_nidaqmx()
    if spec.get("kind") != "nidaqmx" or not spec.get("channels"):
        raise ValueError(f"not an NI-DAQ guardian spec: {spec}")
    return lambda: zero_from_spec(spec)


# ---------------------------------------------------------------------------------- parent side
class Guardian:
    """The run process's side of a guardian: start, stop, and notice its death.

    Args:
        outputs: the outputs' ``guardian_spec()`` dicts.
        log_path: the guardian's JSON-lines log (``guardian.jsonl`` in the run folder) or None.
        t0_monotonic_s: epoch of the ``t_s`` in the log, on ``time.perf_counter`` (the run
            clock's; default: now).
        on_event: called (from a monitor thread) with ``(name, data)`` for
            ``guardian_died`` and ``guardian_restarted``; also logged as warnings.
        restarts: how many times a guardian that dies during the run is replaced.
    """

    def __init__(self, outputs: list[dict[str, Any]], log_path: str | os.PathLike | None = None,
                 t0_monotonic_s: float | None = None,
                 on_event: Callable[[str, dict[str, Any]], None] | None = None,
                 restarts: int = 3) -> None:
        if not outputs:
            raise ValueError("a guardian needs at least one output spec")
        unknown = [o.get("kind") for o in outputs if o.get("kind") not in ZEROERS]
        if unknown:
            raise ValueError(f"no guardian zeroer for output kind(s) {unknown}; known: "
                             f"{', '.join(ZEROERS)}")
        self.outputs = [dict(o) for o in outputs]
        self.log_path = None if log_path is None else os.fspath(log_path)
        self.t0_monotonic_s = time.perf_counter() if t0_monotonic_s is None \
            else float(t0_monotonic_s)
        self.on_event = on_event
        self.restarts_left = int(restarts)
        self.events: list[dict[str, Any]] = []
        self._proc: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self._stopping = False
        self._monitor: threading.Thread | None = None

    @property
    def pid(self) -> int | None:
        """The current guardian process's pid."""
        return None if self._proc is None else self._proc.pid

    @property
    def alive(self) -> bool:
        """Whether a guardian process is running."""
        return self._proc is not None and self._proc.poll() is None

    def start(self) -> Guardian:
        """Start the guardian and wait until it is armed.

        Raises:
            RuntimeError: it did not arm within :data:`ARM_TIMEOUT_S` (its message says why).
        """
        with self._lock:
            self._spawn()
        return self

    def _spawn(self) -> None:
        msg = {"outputs": self.outputs, "log": self.log_path, "parent_pid": os.getpid(),
               "t0_monotonic_s": self.t0_monotonic_s}
        from ekstretch.hardware.twin_card import _read_line, child_env

        proc = subprocess.Popen([sys.executable, "-m", "ekstretch.hardware.guardian"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                start_new_session=True, bufsize=0, env=child_env())
        try:
            proc.stdin.write((json.dumps(msg) + "\n").encode())  # type: ignore[union-attr]

            line = _read_line(proc.stdout, ARM_TIMEOUT_S)
            if line != "ready":
                raise RuntimeError(f"the output guardian did not arm: {line or 'no answer'} "
                                   f"(exit status {proc.poll()})")
        except BaseException:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            proc.stdin.close()  # type: ignore[union-attr]
            proc.stdout.close()  # type: ignore[union-attr]
            raise
        proc.stdout.close()  # type: ignore[union-attr]
        self._proc = proc
        self._monitor = threading.Thread(target=self._watch, args=(proc,),
                                         name="guardian-monitor", daemon=True)
        self._monitor.start()

    def _watch(self, proc: subprocess.Popen) -> None:
        rc = proc.wait()
        with self._lock:
            if self._stopping or proc is not self._proc:
                return
            data = {"pid": proc.pid, "returncode": rc}
            self._event("guardian_died", data)
            with contextlib.suppress(OSError):
                proc.stdin.close()  # type: ignore[union-attr]
            if self.restarts_left <= 0:
                self._proc = None
                return
            self.restarts_left -= 1
            try:
                self._spawn()
            except Exception as exc:  # noqa: BLE001 - reported; the run goes on unguarded
                self._proc = None
                self._event("guardian_restart_failed", {"error": str(exc)})
                return
            self._event("guardian_restarted", {"pid": self._proc.pid})

    def _event(self, name: str, data: dict[str, Any]) -> None:
        self.events.append({"name": name, "t_s": time.perf_counter() - self.t0_monotonic_s,
                            **data})
        log.warning("output guardian: %s %s", name, data)
        if self.on_event is not None:
            try:
                self.on_event(name, data)
            except Exception:  # noqa: BLE001 - a callback must not kill the monitor
                log.exception("guardian on_event callback failed")

    def stop(self, zero: bool = False, timeout_s: float = 5.0) -> None:
        """Tell the guardian to exit (``zero``: after writing 0 V itself); idempotent."""
        with self._lock:
            self._stopping = True
            proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            proc.stdin.write(b"zero\n" if zero else b"stop\n")  # type: ignore[union-attr]
            proc.stdin.close()  # type: ignore[union-attr]
        except OSError:  # it died just now; EOF would make it zero (harmless after our 0 V)
            pass
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if self._monitor is not None and self._monitor is not threading.current_thread():
            self._monitor.join(timeout=timeout_s)


# ---------------------------------------------------------------------------------- guardian
class _Watch:
    """The guardian process: armed outputs, the log, and the wait for the parent's end."""

    def __init__(self, msg: dict[str, Any]) -> None:
        self.parent = int(msg["parent_pid"])
        self.t0 = float(msg["t0_monotonic_s"])
        self.log_path = msg.get("log")
        self.specs: list[dict[str, Any]] = msg["outputs"]
        self.zeros: list[Callable[[], dict[str, Any]]] = []
        for spec in self.specs:
            kind = spec["kind"]
            if kind in PREPARERS:
                self.zeros.append(resolve(PREPARERS[kind])(spec))
            else:
                fn = resolve(ZEROERS[kind])
                self.zeros.append(functools.partial(fn, spec))

    def t(self) -> float:
        return time.perf_counter() - self.t0

    def record(self, row: dict[str, Any]) -> None:
        if self.log_path is None:
            return
        with open(self.log_path, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def zero_all(self) -> list[dict[str, Any]]:
        results = []
        for spec, zero in zip(self.specs, self.zeros, strict=True):
            res: dict[str, Any] = {"kind": spec["kind"]}
            deadline = time.perf_counter() + RETRY_S
            attempt = 0
            while True:
                attempt += 1
                try:
                    res.update(zero() or {})
                    res.setdefault("ok", True)
                    res.pop("error", None)
                    if attempt > 1:
                        res["attempts"] = attempt
                    break
                except Exception as exc:  # noqa: BLE001 - try again, then report
                    res.update(ok=False, error=f"{type(exc).__name__}: {exc}",
                               attempts=attempt)
                    if time.perf_counter() > deadline:
                        break
                    time.sleep(0.005)
            res["t_done_s"] = round(self.t(), 7)
            results.append(res)
        return results

    def release(self) -> None:
        for zero in self.zeros:
            rel = getattr(zero, "release", None)
            if rel is not None:
                with contextlib.suppress(Exception):
                    rel()

    def _exiting(self) -> bool:
        """Whether the parent is dying: a SIGKILL pending (from the moment it is sent: the
        process will not run another instruction of its own, but on a loaded machine it may
        wait a while for a CPU to die on), or PF_EXITING / PF_SIGNALED / PF_DUMPCORE (set when
        a fatal signal is acted on; the kernel's teardown of a large process — hundreds of
        ms under load — comes before its pipe closes), in /proc/PID/stat."""
        if self._stat_fd is None:
            return os.getppid() != self.parent
        try:
            data = os.pread(self._stat_fd, 4096, 0)
        except OSError:  # reaped
            return True
        if not data:
            return True
        fields = data.rsplit(b")", 1)[1].split()
        return (fields[0] in (b"Z", b"X") or bool(int(fields[6]) & _PF_DYING)
                or bool(int(fields[28]) & _SIGKILL_BIT))

    def wait(self, stdin_fd: int, rest: bytes) -> tuple[str, str]:
        """Block until the parent says something or dies: (command, how)."""
        pidfd = None
        if hasattr(os, "pidfd_open"):
            with contextlib.suppress(OSError):
                pidfd = os.pidfd_open(self.parent)
        self._stat_fd = None
        with contextlib.suppress(OSError):
            self._stat_fd = os.open(f"/proc/{self.parent}/stat", os.O_RDONLY)
        if os.getppid() != self.parent:
            return "died", "reparented"
        poller = select.poll()
        poller.register(stdin_fd, select.POLLIN | select.POLLHUP)
        if pidfd is not None:
            poller.register(pidfd, select.POLLIN)
        buf = rest
        while True:
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                cmd = line.decode(errors="replace").strip()
                if cmd in ("stop", "zero"):
                    return cmd, "told"
            if self._exiting():
                return "died", "exiting"
            events = poller.poll(POLL_MS)
            for fd, _ev in events:
                if fd == pidfd:
                    return "died", "pidfd"
                chunk = os.read(stdin_fd, 4096)
                if not chunk:
                    return "died", "pipe_eof"
                buf += chunk


def _raise_priority() -> str:
    """Ask for real-time scheduling (SCHED_FIFO, the lowest real-time priority: before every
    normal process, so that a loaded machine cannot delay the 0 V); without the privilege
    (root, CAP_SYS_NICE or an RLIMIT_RTPRIO) the guardian runs at normal priority."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        return "SCHED_FIFO 1"
    except (AttributeError, OSError) as exc:
        return f"normal ({type(exc).__name__}: {exc})"


def main() -> int:
    """The guardian process (see the module doc)."""
    for sig in (signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    priority = _raise_priority()
    fd = sys.stdin.fileno()
    buf = b""
    while b"\n" not in buf:
        chunk = os.read(fd, 65536)
        if not chunk:
            return 1  # the parent went before arming us: it never wrote anything
        buf += chunk
    line, rest = buf.split(b"\n", 1)
    out = sys.stdout
    try:
        watch = _Watch(json.loads(line))
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which refuses to run
        out.write(f"error: {type(exc).__name__}: {exc}\n")
        out.flush()
        return 2
    watch.record({"t_s": round(watch.t(), 7), "event": "armed", "pid": os.getpid(),
                  "parent_pid": watch.parent, "outputs": [s["kind"] for s in watch.specs],
                  "priority": priority})
    out.write("ready\n")
    out.flush()
    with contextlib.suppress(OSError):
        os.close(out.fileno())
    cmd, how = watch.wait(fd, rest)
    if cmd == "stop":
        watch.release()
        watch.record({"t_s": round(watch.t(), 7), "event": "stopped"})
        return 0
    t_detect = watch.t()
    results = watch.zero_all()
    watch.release()
    ok = all(r.get("ok") for r in results)
    event = "zeroed_on_request" if cmd == "zero" else "parent_died"
    watch.record({"t_s": round(t_detect, 7), "event": event, "how": how,
                  "parent_pid": watch.parent, "ok": ok, "outputs": results})
    if cmd == "died":
        sys.stderr.write(
            f"ekstretch guardian: the run process (pid {watch.parent}) ended without closing "
            f"its outputs ({how}); "
            + ("outputs set to 0 V" if ok else f"ZEROING FAILED: {results}") + "\n")
        sys.stderr.flush()
    return 0 if ok else 3


def guardian_log_path(run_dir: str | os.PathLike | None) -> Path | None:
    """``guardian.jsonl`` of a run folder."""
    return None if run_dir is None else Path(run_dir) / "guardian.jsonl"


if __name__ == "__main__":
    sys.exit(main())
