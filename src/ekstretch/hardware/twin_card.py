"""The twin's output card: two electrode voltages that live outside the ekstretch process.

A DAQ card keeps its last value when the program that wrote it dies. The real-time twin's
outputs behave the same way, so that what happens to the electrodes when ekstretch dies can
be tested honestly:

* the **card process** (``python -m ekstretch.hardware.twin_card``, started by
  :meth:`TwinCard.start` in a session of its own) creates a shared-memory file (the card's
  registers) and a Unix socket; it outlives its writers and logs every write as one JSON
  line ``{"t_s", "V1_V", "V2_V", "writer"}`` to the outputs log (``twin_outputs.jsonl`` in
  the run folder). Its first line is its own power-on state, 0 V by ``"writer": "card"``,
  carrying the card's clock epoch ``t0_monotonic_s``;
* a **writer** (:class:`TwinCard`) maps the registers, writes a record into a ring in shared
  memory (a few µs, no system call but a one-byte wake-up on the socket) and takes a POSIX
  record lock on the registers, as a DAQ task reserves its channels: a second writer is
  refused while the first lives; the kernel releases the lock when the writer dies;
* the **simulator** in the ekstretch process reads the records back from the ring
  (:meth:`TwinCard.records_since`) and applies them at their times, so the twin's physics
  follows the card, whoever wrote it.

``t_s`` of every record is the writer's time of the write on the card's clock:
``CLOCK_MONOTONIC`` (``time.perf_counter``) − ``t0_monotonic_s``, the same for every process
on the machine; :func:`open_card` gives the card the run's wall-clock epoch, so ``t_s`` is
the run's time.

The card process exits when its writer closes it (:meth:`TwinCard.close`: everything
logged, the log fsynced), or when the last connection (writer or guardian) has gone.

Shared-memory layout (little-endian): a 64-byte header — magic ``EKCARD01``,
``t0_monotonic_s`` f64, ``v_max_V`` f64, ring slots u32, state u32 (1 open, 2 closed),
records published u64, lock owner pid u32 — then ``slots`` records of 40 bytes: sequence
number u64 (a seqlock: zeroed first, set last; a reader checks it before and after), ``t_s``
f64, V1 f64, V2 f64, writer code u32.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import json
import mmap
import os
import select
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

MAGIC = b"EKCARD01"
HEADER_BYTES = 64
RECORD_BYTES = 40
DEFAULT_SLOTS = 16384
"""Ring records: at 1 kHz writes, 16 s of writes the card process may fall behind by."""

WRITERS = ("card", "ekstretch", "guardian", "watchdog", "test")
"""Writer names of the log (their index is the code stored in a record)."""

_HDR = struct.Struct("<8sddII")  # magic, t0, v_max, slots, state (offset 0)
_COUNT_OFF = 32                  # u64 records published
_OWNER_OFF = 40                  # u32 pid holding the write lock
_REC = struct.Struct("<QdddI4x")  # seq, t, v1, v2, writer
_REC_BODY = struct.Struct("<dddI")  # the part after seq
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_STATE_OPEN, _STATE_CLOSED = 1, 2
_WAKE, _CLOSE, _ACK = b"w", b"c", b"K"
_READY_TIMEOUT_S = 10.0


class CardError(RuntimeError):
    """The card process is missing, busy or refused a request (this module imports nothing
    heavy, so that the card and guardian processes start fast;
    :class:`~ekstretch.hardware.twin_device.TwinVoltageOutput` reports it as a
    HardwareError)."""


class CardBusy(CardError):
    """Another writer holds the card (as a DAQ task holding the channels)."""


def _state_dir() -> str | None:
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


# ---------------------------------------------------------------------------------- writer
class TwinCard:
    """A connection to the card process: write voltages, read back the records.

    Make one with :meth:`start` (a new card, this process its writer) or :meth:`connect`
    (an existing card, e.g. the guardian's). Thread-safe.
    """

    def __init__(self, address: dict[str, Any], writer: str = "ekstretch",
                 lock: bool = True, proc: subprocess.Popen | None = None,
                 lock_timeout_s: float = 0.0) -> None:
        if writer not in WRITERS:
            raise ValueError(f"writer={writer!r}; known writers: {', '.join(WRITERS)}")
        self.address = dict(address)
        self.writer = writer
        self._code = WRITERS.index(writer)
        self._proc = proc
        self._lock = threading.Lock()
        self._closed = False
        self.lock_forced = False
        shm = Path(address["shm"])
        try:
            self._fd = os.open(shm, os.O_RDWR)
        except FileNotFoundError:
            raise CardError(f"twin card {address['dir']} is not running (no registers)") from None
        try:
            self._mm = mmap.mmap(self._fd, 0)
            magic, self.t0_monotonic_s, self.v_max_V, self.slots, _ = _HDR.unpack_from(self._mm)
            if magic != MAGIC:
                raise CardError(f"{shm} is not a twin card")
            self._locked = False
            if lock:
                self._take_lock(lock_timeout_s)
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                self._sock.connect(address["socket"])
            except OSError as exc:
                self._sock.close()
                raise CardError(f"twin card {address['dir']} is not running: {exc}") from None
            self._sock.setblocking(False)
        except BaseException:
            self._release()
            raise

    # ------------------------------------------------------------------ opening
    @classmethod
    def start(cls, outputs_log: str | os.PathLike | None, t0_monotonic_s: float,
              v_max_V: float, slots: int = DEFAULT_SLOTS) -> TwinCard:
        """Start a card process (0 V) and connect to it as its writer ``ekstretch``.

        Args:
            outputs_log: JSON-lines log of every write (None: no log).
            t0_monotonic_s: the card clock's epoch on ``time.perf_counter``.
            v_max_V: the card's output limit, V.
            slots: ring records.
        """
        folder = tempfile.mkdtemp(prefix="ekstretch-card-", dir=_state_dir())
        cmd = [sys.executable, "-m", "ekstretch.hardware.twin_card", "--dir", folder,
               "--t0", repr(float(t0_monotonic_s)), "--v-max", repr(float(v_max_V)),
               "--slots", str(int(slots))]
        if outputs_log is not None:
            cmd += ["--log", os.fspath(outputs_log)]
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                start_new_session=True, env=child_env())
        try:
            line = _read_line(proc.stdout, _READY_TIMEOUT_S)
            if line != "ready":
                raise CardError(f"twin card process did not start (exit {proc.poll()}, "
                                f"said {line!r})")
            proc.stdout.close()  # type: ignore[union-attr]
            return cls(address_of(folder), "ekstretch", lock=True, proc=proc)
        except BaseException:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()
            shutil.rmtree(folder, ignore_errors=True)
            raise

    @classmethod
    def connect(cls, address: dict[str, Any], writer: str = "guardian", lock: bool = True,
                lock_timeout_s: float = 0.0) -> TwinCard:
        """Connect to a running card (``lock``: as its writer, waiting up to lock_timeout_s
        for the lock, else CardBusy)."""
        return cls(address, writer, lock=lock, lock_timeout_s=lock_timeout_s)

    def acquire(self, timeout_s: float = 0.0, force: bool = False) -> None:
        """Take the write lock of a connection made with ``lock=False``, waiting up to
        timeout_s; then ``force``: write anyway (:attr:`lock_forced`), else CardBusy."""
        if not self._locked:
            self._take_lock(timeout_s, force)

    def _take_lock(self, timeout_s: float, force: bool = False) -> None:
        deadline = time.perf_counter() + timeout_s
        while True:
            try:
                fcntl.lockf(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 8, 0)
                self._locked = True
                _U32.pack_into(self._mm, _OWNER_OFF, os.getpid())
                return
            except OSError as exc:
                if exc.errno not in (errno.EACCES, errno.EAGAIN):
                    raise
            if time.perf_counter() >= deadline:
                if force:  # a guardian: the outputs go to 0 V even so
                    self.lock_forced = True
                    return
                owner = _U32.unpack_from(self._mm, _OWNER_OFF)[0]
                raise CardBusy(f"twin card {self.address['dir']} is in use by another "
                               f"writer (pid {owner})")
            time.sleep(5e-4)

    # ------------------------------------------------------------------ writing
    def write(self, v1: float, v2: float) -> float:
        """Set both outputs (V, already validated); returns the write's ``t_s``."""
        with self._lock:
            if self._closed:
                raise CardError("twin card connection is closed")
            mm = self._mm
            n = _U64.unpack_from(mm, _COUNT_OFF)[0]
            off = HEADER_BYTES + (n % self.slots) * RECORD_BYTES
            t = time.perf_counter() - self.t0_monotonic_s
            _U64.pack_into(mm, off, 0)  # seqlock: the slot is being written
            _REC_BODY.pack_into(mm, off + 8, t, v1, v2, self._code)
            _U64.pack_into(mm, off, n + 1)
            _U64.pack_into(mm, _COUNT_OFF, n + 1)
            try:
                self._sock.send(_WAKE)
            except BlockingIOError:  # the card is behind; it drains the ring when it wakes
                pass
            except OSError as exc:
                raise CardError(f"twin card process gone: {exc}") from None
        return t

    # ------------------------------------------------------------------ reading
    @property
    def count(self) -> int:
        """Records published so far (the power-on record included)."""
        return _U64.unpack_from(self._mm, _COUNT_OFF)[0]

    def current(self) -> tuple[float, float, float, str]:
        """The card's present value: (t_s, V1_V, V2_V, writer) of its last record."""
        n = self.count
        rec = _read_record(self._mm, self.slots, n - 1)
        if rec is None:
            raise CardError("the card's last record was overwritten while reading")
        return rec[0], rec[1], rec[2], WRITERS[rec[3]]

    def records_since(self, index: int) -> tuple[int, list[tuple[float, float, float]], int]:
        """Records published after the first ``index`` ones.

        Returns:
            (new_index, [(t_s, V1_V, V2_V), ...], lost): ``lost`` records were overwritten in
            the ring before being read (the last record is always returned).
        """
        n = self.count
        start = max(index, n - self.slots + 1)
        out = []
        for i in range(start, n):
            rec = _read_record(self._mm, self.slots, i)
            if rec is not None:
                out.append(rec[:3])
        return n, out, start - index

    @property
    def closed_by_writer(self) -> bool:
        """Whether the card was closed by its writer (its last value logged)."""
        return _HDR.unpack_from(self._mm)[4] == _STATE_CLOSED

    # ------------------------------------------------------------------ closing
    def close(self, timeout_s: float = 5.0) -> None:
        """Tell the card its writer is done: it logs everything (fsync) and exits; wait for
        that (idempotent). The card keeps the last value written — zero first."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            if self._locked:
                self._sock.setblocking(True)
                self._sock.settimeout(timeout_s)
                try:
                    self._sock.sendall(_CLOSE)
                    while (got := self._sock.recv(64)) and _ACK not in got:
                        pass
                except OSError:  # the card died; nothing more to log
                    pass
        finally:
            self._release()
            if self._proc is not None:
                try:
                    self._proc.wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait()

    def detach(self) -> None:
        """Drop the connection without closing the card (a writer that dies does this)."""
        with self._lock:
            self._closed = True
        self._release()

    def _release(self) -> None:
        sock = getattr(self, "_sock", None)
        if sock is not None:
            sock.close()
        if getattr(self, "_locked", False):
            with contextlib.suppress(OSError):
                fcntl.lockf(self._fd, fcntl.LOCK_UN, 8, 0)
            self._locked = False
        mm = getattr(self, "_mm", None)
        if mm is not None:
            mm.close()
        fd = getattr(self, "_fd", -1)  # not there when __init__ failed before opening
        if fd >= 0:
            os.close(fd)
            self._fd = -1

    @property
    def pid(self) -> int | None:
        """The card process's pid (when this connection started it)."""
        return None if self._proc is None else self._proc.pid

    def guardian_spec(self) -> dict[str, Any]:
        """What the guardian needs to zero this card (JSON)."""
        return {"kind": "twin_card", **self.address}


def address_of(folder: str | os.PathLike) -> dict[str, str]:
    """The card files in its state folder."""
    folder = os.fspath(folder)
    return {"dir": folder, "shm": os.path.join(folder, "card.shm"),
            "socket": os.path.join(folder, "card.sock")}


def _read_record(mm: mmap.mmap, slots: int, i: int) -> tuple[float, float, float, int] | None:
    """Record i, or None if its slot holds another record (or is being rewritten: the
    writer zeroes the sequence number first and sets it last)."""
    off = HEADER_BYTES + (i % slots) * RECORD_BYTES
    seq, t, v1, v2, code = _REC.unpack_from(mm, off)
    if seq != i + 1 or _U64.unpack_from(mm, off)[0] != seq:
        return None
    return (t, v1, v2, code)


def child_env() -> dict[str, str]:
    """The environment of a helper process: this one's, with this ekstretch importable."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    path = env.get("PYTHONPATH", "")
    if root not in path.split(os.pathsep):
        env["PYTHONPATH"] = root + (os.pathsep + path if path else "")
    return env


def _read_line(stream: Any, timeout_s: float) -> str:
    """One line from a pipe, or '' after timeout_s / at EOF."""
    fd = stream.fileno()
    buf = b""
    deadline = time.perf_counter() + timeout_s
    while b"\n" not in buf:
        left = deadline - time.perf_counter()
        if left <= 0:
            return ""
        r, _, _ = select.select([fd], [], [], left)
        if not r:
            return ""
        chunk = os.read(fd, 256)
        if not chunk:
            break
        buf += chunk
    return buf.split(b"\n", 1)[0].decode(errors="replace").strip()


# ---------------------------------------------------------------------------------- guardian
def prepare_zero(spec: dict[str, Any]) -> Callable[[], dict[str, Any]]:
    """For the guardian: connect to the card now (this keeps the card process alive after
    its writer dies) and return the function that writes 0 V once the writer is dead."""
    holder = TwinCard(spec, writer="guardian", lock=False)

    def zero() -> dict[str, Any]:
        try:
            if holder.closed_by_writer:
                _, v1, v2, who = holder.current()
                return {"ok": v1 == 0.0 and v2 == 0.0,
                        "note": f"card already closed by {who} at V1={v1:g} V, V2={v2:g} V"}
            holder.acquire(timeout_s=0.0, force=True)  # the dying writer may hold it still
            t = holder.write(0.0, 0.0)
            return {"ok": True, "t_zeroed_s": t, "lock_forced": holder.lock_forced}
        finally:
            holder.close(timeout_s=2.0)

    zero.release = holder.detach  # type: ignore[attr-defined]
    return zero


def zero_from_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """Write 0 V to the card of ``spec`` as the guardian (the writer must be dead)."""
    return prepare_zero(spec)()


# ---------------------------------------------------------------------------------- card process
class _CardProcess:
    """The card itself: registers, socket, and the log of every write."""

    def __init__(self, folder: str, log: str | None, t0: float, v_max_V: float,
                 slots: int) -> None:
        self.addr = address_of(folder)
        self.slots = slots
        self.t0 = t0
        size = HEADER_BYTES + slots * RECORD_BYTES
        fd = os.open(self.addr["shm"], os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        os.ftruncate(fd, size)
        self.mm = mmap.mmap(fd, size)
        os.close(fd)
        _HDR.pack_into(self.mm, 0, MAGIC, t0, v_max_V, slots, _STATE_OPEN)
        # power-on: 0 V, by the card
        t = time.perf_counter() - t0
        _REC_BODY.pack_into(self.mm, HEADER_BYTES + 8, t, 0.0, 0.0, 0)
        _U64.pack_into(self.mm, HEADER_BYTES, 1)
        _U64.pack_into(self.mm, _COUNT_OFF, 1)
        self.logged = 0
        self.lost_pending = 0
        self.log = open(log, "a", encoding="utf-8") if log else None  # noqa: SIM115
        self.first_extra = {"t0_monotonic_s": t0, "v_max_V": v_max_V, "pid": os.getpid()}
        self.server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.server.bind(self.addr["socket"])
        self.server.listen(16)
        self.server.setblocking(False)
        self.clients: set[socket.socket] = set()
        self.writer_closed = False

    def drain(self) -> None:
        n = _U64.unpack_from(self.mm, _COUNT_OFF)[0]
        if n <= self.logged:
            return
        start = max(self.logged, n - self.slots + 1)
        lost = self.lost_pending + start - self.logged
        lines = []
        for i in range(start, n):
            rec = _read_record(self.mm, self.slots, i)
            if rec is None:
                lost += 1
                continue
            t, v1, v2, code = rec
            row: dict[str, Any] = {"t_s": round(t, 7), "V1_V": v1, "V2_V": v2,
                                   "writer": WRITERS[code] if code < len(WRITERS) else str(code)}
            if i == 0:
                row.update(self.first_extra)
            if lost:
                row["records_lost_before"] = lost
                lost = 0
            lines.append(json.dumps(row) + "\n")
        self.logged = n
        self.lost_pending = lost  # told on the next line logged
        if self.log is not None and lines:
            self.log.write("".join(lines))
            self.log.flush()

    def serve(self, connect_timeout_s: float = 30.0) -> None:
        ever = False
        t_start = time.monotonic()
        while True:
            timeout = None if ever else max(0.0, connect_timeout_s - (time.monotonic() - t_start))
            r, _, _ = select.select([self.server, *self.clients], [], [], timeout)
            if not r and not ever:
                break  # nobody came
            for s in r:
                if s is self.server:
                    with contextlib.suppress(BlockingIOError):
                        conn, _ = self.server.accept()
                        conn.setblocking(True)
                        self.clients.add(conn)
                        ever = True
                    continue
                try:
                    data = s.recv(4096)
                except OSError:
                    data = b""
                if not data:
                    self.clients.discard(s)
                    s.close()
                    continue
                if _CLOSE in data:
                    self.drain()
                    if self.log is not None:
                        os.fsync(self.log.fileno())
                    _HDR.pack_into(self.mm, 0, *(_HDR.unpack_from(self.mm)[:4]), _STATE_CLOSED)
                    self.writer_closed = True
                    with contextlib.suppress(OSError):
                        s.sendall(_ACK)
            self.drain()
            if self.writer_closed or (ever and not self.clients):
                break

    def shutdown(self) -> None:
        self.drain()
        for s in self.clients:
            s.close()
        self.server.close()
        if self.log is not None:
            self.log.flush()
            os.fsync(self.log.fileno())
            self.log.close()
        self.mm.close()
        shutil.rmtree(self.addr["dir"], ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    """Run the card process (see the module doc)."""
    import signal

    p = argparse.ArgumentParser(prog="python -m ekstretch.hardware.twin_card")
    p.add_argument("--dir", required=True)
    p.add_argument("--log", default=None)
    p.add_argument("--t0", type=float, required=True)
    p.add_argument("--v-max", type=float, required=True)
    p.add_argument("--slots", type=int, default=DEFAULT_SLOTS)
    a = p.parse_args(argv)
    for sig in (signal.SIGINT, signal.SIGHUP):  # hardware does not stop on a Ctrl-C
        signal.signal(sig, signal.SIG_IGN)
    card = _CardProcess(a.dir, a.log, a.t0, a.v_max, a.slots)
    try:
        card.drain()
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        card.serve()
    finally:
        card.shutdown()
    return 0


def open_card(outputs_log: str | os.PathLike | None, clock_now_s: float,
              v_max_V: float) -> TwinCard:
    """A new card whose clock is the run's: ``clock_now_s`` is the run clock's time now."""
    return TwinCard.start(outputs_log, time.perf_counter() - clock_now_s, v_max_V)


if __name__ == "__main__":
    sys.exit(main())
