"""The web server's copy of a live run, built from the hub's updates (server side only).

:class:`LiveStore` receives the :class:`~ekstretch.dashboard.hub.LiveHub`'s updates (at most
a few per second) on the server's event loop and keeps everything a request needs already
encoded: the trace as JSON pieces per update (a ring of ``capacity`` rows), events and
molecules as JSON strings, the current scalars, and the full ``/api/state`` answer — rebuilt
once per update, so however many clients poll, a request only sends cached bytes. The PNG of
the newest image is encoded once, on its first request.
"""

from __future__ import annotations

import asyncio
import json
import math
from collections import deque
from typing import Any

import numpy as np

from ekstretch.dashboard.hub import TRACE_FIELDS, ImageSnapshot, LiveHub, jsonable
from ekstretch.dashboard.png import encode_png, render_frame

MAX_EVENTS = 20_000
"""State events kept (the newest)."""
MAX_MOLECULES = 50_000
"""Molecule rows kept (the newest)."""


def dumps(data: Any) -> str:
    """Strict JSON (NaN → null first)."""
    return json.dumps(jsonable(data), allow_nan=False, separators=(",", ":"))


def _column(a: np.ndarray) -> str:
    """A float column as the inside of a JSON array (NaN/inf → null)."""
    return ",".join(repr(v) if math.isfinite(v) else "null" for v in a.tolist())


class LiveStore:
    """Cached, encoded live state (one event loop thread uses it; see the module doc).

    Args:
        title: until the first update.
        capacity: trace rows kept (about; whole updates are dropped from the old end).
    """

    def __init__(self, title: str = "ekstretch", capacity: int = 8192) -> None:
        self.capacity = capacity
        self._chunks: deque[tuple[int, int, tuple[str, ...]]] = deque()  # (seq, rows, cols)
        self._rows = 0
        self._chunk_seq = 0
        self._events: deque[str] = deque(maxlen=MAX_EVENTS)
        self._n_events = 0
        self._molecules: deque[str] = deque(maxlen=MAX_MOLECULES)
        self._n_molecules = 0
        self.actions: list[dict[str, Any]] = []
        self.scalars: dict[str, Any] = LiveHub(title).scalars()  # every key, before any update
        self._scalars_json = dumps(self.scalars)
        self.image: ImageSnapshot | None = None
        self._png: tuple[int, bytes, bytes] | None = None
        self.updates = 0
        self.state_bytes = self.message(0, 0, 0)[0]
        self._changed = asyncio.Event()

    # ------------------------------------------------------------------ updates
    def apply(self, update: dict[str, Any]) -> None:
        """One update from the hub (event loop thread)."""
        rows = update.get("rows")
        if rows:
            cols = tuple(_column(np.asarray(rows[name], np.float64)) for name in TRACE_FIELDS)
            n = len(rows[TRACE_FIELDS[0]])
            self._chunk_seq += 1
            self._chunks.append((self._chunk_seq, n, cols))
            self._rows += n
            while self._chunks and self._rows - self._chunks[0][1] >= self.capacity:
                self._rows -= self._chunks.popleft()[1]
        for e in update.get("events") or ():
            self._events.append(dumps(e))
            self._n_events += 1
        for m in update.get("molecules") or ():
            self._molecules.append(dumps(m))
            self._n_molecules += 1
        self.actions.extend(update.get("actions") or ())
        if update.get("image") is not None:
            self.image = update["image"]
        if update.get("scalars"):
            self.scalars = update["scalars"]
            self._scalars_json = dumps(self.scalars)
        self.updates += 1
        self.state_bytes = self.message(0, 0, 0)[0]
        self._changed.set()
        self._changed = asyncio.Event()

    async def wait_change(self, timeout_s: float) -> None:
        """Until the next update (or ``timeout_s``)."""
        try:
            await asyncio.wait_for(self._changed.wait(), timeout_s)
        except TimeoutError:
            pass

    @property
    def finished(self) -> bool:
        """The run has ended."""
        return bool(self.scalars.get("finished"))

    # ------------------------------------------------------------------ answers
    def cursor(self) -> tuple[int, int, int]:
        """(next chunk, next event, next molecule) — what a stream has seen after now."""
        return self._chunk_seq + 1, self._n_events, self._n_molecules

    def message(self, chunk_from: int, ev_from: int, mol_from: int) -> tuple[bytes,
                                                                             tuple[int, int,
                                                                                   int]]:
        """Scalars, the trace rows of chunks ≥ ``chunk_from`` still kept, events and molecules
        from the given indices on: one JSON message, and the cursor after it."""
        chunks = [c for c in self._chunks if c[0] >= chunk_from]
        trace = ",".join(
            f'"{name}":[' + ",".join(c[2][k] for c in chunks if c[2][k]) + "]"
            for k, name in enumerate(TRACE_FIELDS))
        ev0 = self._n_events - len(self._events)
        events = list(self._events)[max(ev_from - ev0, 0):] if ev_from < self._n_events else []
        m0 = self._n_molecules - len(self._molecules)
        mols = list(self._molecules)[max(mol_from - m0, 0):] \
            if mol_from < self._n_molecules else []
        body = (self._scalars_json[:-1] + ',"trace":{' + trace + '},"events":['
                + ",".join(events) + '],"molecule_rows":[' + ",".join(mols) + "]}")
        return body.encode(), self.cursor()

    def png(self) -> tuple[bytes, bytes] | None:
        """The newest image as PNG and its overlay (JSON, for header X-Image-Meta); encoded
        once per image."""
        snap = self.image
        if snap is None:
            return None
        if self._png is None or self._png[0] != snap.seq:
            png = encode_png(render_frame(snap.image, snap.bbox_px, snap.threshold))
            meta = {"seq": snap.seq, "frame": snap.frame, "t_s": snap.t_s, "roi": snap.roi,
                    "width": int(snap.image.shape[1]), "height": int(snap.image.shape[0]),
                    "centroid_px": snap.centroid_px, "bbox_px": snap.bbox_px,
                    "stagnation_px": snap.stagnation_px}
            self._png = (snap.seq, png, dumps(meta).encode())
        return self._png[1], self._png[2]
