"""Run folders that cannot be corrupted: one writer at a time, nothing overwritten by accident.

* :func:`acquire_lock` takes an exclusive ``flock`` on ``DIR/.lock`` for the life of the process
  (the kernel drops it when the process dies, SIGKILL included); a second writer is refused with
  who holds the folder.
* :func:`prepare_new` refuses a folder that already holds anything unless ``force``; ``force``
  removes only the files the dataset layout owns (a user's ``calibration.json`` and any other
  file are kept).
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import sys
import time
from pathlib import Path
from typing import IO

OWNED = ("run.json", "events.jsonl", "frames", "molecules", "molecules.parquet",
         "summary.json", "report.html", "figures", "twin_outputs.jsonl", "guardian.jsonl",
         "sweep.parquet")
"""Names inside a run folder that the dataset layout owns (``--force`` may remove them)."""

_HELD: dict[str, IO[str]] = {}


class RunFolderError(RuntimeError):
    """The folder cannot be used as asked (in use, not empty, not a run …)."""


def acquire_lock(root: str | Path) -> None:
    """Hold ``root/.lock`` exclusively until the process ends (or :func:`release_lock`)."""
    root = Path(root)
    key = str(root.resolve())
    if key in _HELD:
        return
    root.mkdir(parents=True, exist_ok=True)
    fh = open(root / ".lock", "a+")  # noqa: SIM115 - held for the life of the run
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        holder = fh.read().strip() or "another process"
        fh.close()
        raise RunFolderError(f"{root} is in use by {holder}; wait for it to finish "
                             "(or stop it) before writing into this folder") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"pid {os.getpid()} on {socket.gethostname()} since "
             f"{time.strftime('%Y-%m-%dT%H:%M:%S')} ({' '.join(_argv())})")
    fh.flush()
    _HELD[key] = fh


def release_lock(root: str | Path) -> None:
    """Release the lock taken by :func:`acquire_lock` (no-op if not held)."""
    fh = _HELD.pop(str(Path(root).resolve()), None)
    if fh is not None:
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        fh.close()


def _argv() -> list[str]:
    return [Path(sys.argv[0]).name, *sys.argv[1:]][:12]


def prepare_new(root: str | Path, force: bool = False) -> Path:
    """A locked, empty-of-run-files folder for a new run (see the module docstring)."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise RunFolderError(f"--out {root} exists and is not a folder")
    if str(root.resolve()) in _HELD:
        return root  # prepared by this process already: its files (the output logs) stay
    acquire_lock(root)
    present = sorted(p.name for p in root.iterdir() if p.name != ".lock")
    if present and not force:
        release_lock(root)
        what = ", ".join(present[:5]) + (" …" if len(present) > 5 else "")
        hint = f"use --resume {root} to continue it, " if "run.json" in present else ""
        raise RunFolderError(f"--out {root} is not empty ({what}); {hint}choose a new folder, "
                             "or pass --force to replace the run files in it (other files, "
                             "such as a calibration.json, are kept)")
    for name in OWNED:
        p = root / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    return root


def read_json(path: Path) -> dict:
    """A JSON object from ``path`` (RunFolderError with the file's name otherwise)."""
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunFolderError(f"{path} is missing") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFolderError(f"{path} is not valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise RunFolderError(f"{path} does not hold a JSON object")
    return obj


def abandon_new(root: str | Path) -> None:
    """Undo :func:`prepare_new` for a run that never started: release the lock and remove the
    folder if it holds nothing but the lock."""
    root = Path(root)
    release_lock(root)
    try:
        rest = [p for p in root.iterdir() if p.name != ".lock"]
        if not rest:
            (root / ".lock").unlink(missing_ok=True)
            root.rmdir()
    except OSError:
        pass
