"""The twin's truth of a recorded molecule, as conformation labels frame by frame.

A twin run records, beside each molecule's video and trajectory, the true chain of every frame
(``molecules/mol_N/truth_chain.parquet``, written by the dataset writer at run time:
:data:`ekstretch.data.writer.TRUTH_CHAIN` — the beads at the end of the exposure of the object
the tracker followed, the frame's ``true_id``). :func:`truth_labels` turns it into one row per
frame with the label of :func:`ekstretch.conformations.labels.chain_label`; hardware runs (and
frames where nothing was tracked) have no truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ekstretch.conformations.labels import chain_label
from ekstretch.data.writer import TRUTH_CHAIN

TRUTH_COLUMNS = ("frame", "object_id", "label", "contour_um", "true_extension_um")
"""Columns of :func:`truth_labels` (``true_extension_um``: max x − min x of the true beads)."""


def label_chains(chain: pd.DataFrame) -> pd.DataFrame:
    """Per frame of a :data:`~ekstretch.data.writer.TRUTH_CHAIN` table: object, label,
    contour and true extension (:data:`TRUTH_COLUMNS`), in frame order."""
    if chain.empty:
        return pd.DataFrame({c: pd.Series(dtype="int64" if c in ("frame", "object_id") else
                                          (str if c == "label" else float))
                             for c in TRUTH_COLUMNS})
    c = chain.sort_values(["frame", "bead"], kind="stable")
    frames = c["frame"].to_numpy(np.int64)
    xy = c[["x_um", "y_um"]].to_numpy(float)
    starts = np.flatnonzero(np.r_[True, frames[1:] != frames[:-1]])
    ends = np.r_[starts[1:], len(frames)]
    contour = c["contour_um"].to_numpy(float)[starts]
    labels = [chain_label(xy[a:b], float(L)) for a, b, L in zip(starts, ends, contour,
                                                                 strict=True)]
    ext = np.maximum.reduceat(xy[:, 0], starts) - np.minimum.reduceat(xy[:, 0], starts)
    return pd.DataFrame({"frame": frames[starts],
                         "object_id": c["object_id"].to_numpy(np.int64)[starts],
                         "label": labels, "contour_um": contour, "true_extension_um": ext})


def truth_labels(folder: str | Path) -> pd.DataFrame | None:
    """The truth labels of a molecule folder (:func:`label_chains` of its truth chain), or
    None when the run recorded no truth (hardware, or a run older than the recording)."""
    path = Path(folder) / TRUTH_CHAIN
    if not path.exists():
        return None
    return label_chains(pd.read_parquet(path))
