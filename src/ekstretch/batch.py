"""Batch analysis: many run folders analysed as Dask tasks (or one after another) into one
table of runs and one of molecules × runs.

Each run folder is one task: :func:`analyze_run` loads it
(:func:`ekstretch.analysis.datasets.load_dataset`) and analyses it
(:func:`ekstretch.analysis.summary.analyze`), exactly as ``ekstretch analyze DIR`` does; the
tasks return plain rows, so the tables are the same whichever way they ran.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

MOLECULE_FIELDS = ("molecule_id", "outcome", "flags", "final_extension_um", "max_extension_um",
                   "extension_time_s", "conformation_index", "conformation")
"""Per-molecule columns of the molecules × runs table (plus ``true_*`` on the twin)."""


def _scalar(v: Any) -> Any:
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        elif v is None or isinstance(v, bool | int | float | str | np.generic):
            out[f"{prefix}{k}"] = _scalar(v)
    return out


def analyze_run(path: str, options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Analyse one run folder; never raises (an error is the row's ``error``).

    ``options``: ``analyze`` keyword arguments (``confinement_radius_um``, ``latency_s``,
    ``nperseg``, ``conformation_fraction``, ``classify``) and ``load_dataset``'s
    (``exposure_s``, ``frame_s``). Returns ``{"run": row, "molecules": [rows]}``."""
    from ekstretch.analysis.datasets import load_dataset
    from ekstretch.analysis.summary import analyze

    opts = dict(options or {})
    load = {k: opts.pop(k) for k in ("exposure_s", "frame_s") if k in opts}
    try:
        ds = load_dataset(path, **load)
        summary = analyze(ds, progress=False, **opts)
    except Exception as exc:  # noqa: BLE001 - one bad folder is its row, not the batch's end
        return {"run": {"path": str(path), "kind": None, "error": f"{type(exc).__name__}: "
                        f"{exc}"}, "molecules": []}
    row = {"path": str(path), "error": None, **_flat(summary.to_dict())}
    mols = []
    for m in getattr(summary, "molecules", ()) or ():
        r = {"path": str(path), **{k: _scalar(getattr(m, k)) for k in MOLECULE_FIELDS}}
        r.update({k: _scalar(v) for k, v in (m.truth or {}).items()
                  if v is None or isinstance(v, bool | int | float | str | np.generic)})
        mols.append(r)
    return {"run": row, "molecules": mols}


def batch_analyze(paths: Sequence[str | Path], options: dict[str, Any] | None = None,
                  client: Any = None, progress: Any = None
                  ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Analyse every run folder (as Dask tasks on ``client``, else one after another).

    Returns (runs, molecules): one row per run folder in the order given (``error`` set for
    one that could not be analysed), and one row per recorded molecule of every stretch/sort
    run (``path`` names its run)."""
    names: list[str] = [str(p) for p in paths]
    if client is None:
        results = []
        for i, p in enumerate(names):
            results.append(analyze_run(p, options))
            if progress:
                progress(i + 1, len(names))
    else:
        from dask.distributed import as_completed

        futures = [client.submit(analyze_run, p, options, pure=False) for p in names]
        done = 0
        for _ in as_completed(futures):
            done += 1
            if progress:
                progress(done, len(names))
        results = [f.result() for f in futures]
    runs = pd.DataFrame([r["run"] for r in results])
    mol_rows = [m for r in results for m in r["molecules"]]
    mols = pd.DataFrame(mol_rows) if mol_rows else pd.DataFrame(
        columns=["path", *MOLECULE_FIELDS])
    return runs, mols
