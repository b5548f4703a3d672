"""The sort run (Fig. 6): a stretch run's summary.json fields plus purity and recovery.

:func:`summarize_sort` (pure: the molecules table in, the numbers out) counts the sorted
molecules per side and, against the twin's ground truth (``true_side``), the purity of each
outlet and the recovery of each class.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ekstretch.analysis.summary.common import json_float
from ekstretch.analysis.summary.stretch import stretch_summary_fields
from ekstretch.data.reader import RunData

__all__ = ["sort_summary_fields", "summarize_sort"]


def sort_summary_fields(run: RunData) -> dict[str, Any]:
    """summary.json of a sort run: the stretch fields, :func:`summarize_sort`, and from the
    run's plan the classifier (``classifier``, ``threshold``, ``feature``), the ``mixture``
    and each class's side (``side_<class>``)."""
    out = stretch_summary_fields(run)
    out.update(summarize_sort(run.molecules, out["elapsed_s"]))
    plan = run.meta.get("plan") or {}
    clf = plan.get("classifier") or {}
    out.update(classifier=clf.get("name", clf.get("spec")), threshold=json_float(
        clf.get("threshold")), feature=clf.get("feature"),
        mixture=",".join(f"{k}={float(v):g}" for k, v in (plan.get("mixture") or {}).items()),
        **{f"side_{k}": v for k, v in (plan.get("side_of_class") or {}).items()})
    return out


def summarize_sort(molecules: Any, elapsed_s: float) -> dict[str, Any]:
    """Run-level numbers from molecules.parquet (a DataFrame).

    ``sorted``: molecules moved to their side and released there; ``sent_left/right``;
    ``classified``: molecules with a decision (incl. those lost or late during the move).
    Against the twin's ground truth (``true_side``: the side of the molecule's true preset):
    ``purity_left/right`` = fraction of the molecules sent to that side whose true class
    belongs there; ``purity`` = their mean over the sides that received molecules;
    ``recovery_<class>`` = fraction of the classified molecules of that class that were sent to
    its side; ``recovery`` = their mean. ``molecules_per_hour`` counts sorted molecules.
    """
    import pandas as pd

    df = molecules if isinstance(molecules, pd.DataFrame) else pd.DataFrame(molecules)

    def col(c: str) -> Any:
        return df[c] if c in df.columns else pd.Series([np.nan] * len(df), dtype=object)

    side = col("side").fillna("").astype(str)
    outcome = col("outcome").fillna("").astype(str)
    sent = outcome == "sorted"
    n = int(sent.sum())
    out: dict[str, Any] = {
        "sorted": n,
        "sent_left": int((sent & (side == "left")).sum()),
        "sent_right": int((sent & (side == "right")).sum()),
        "classified": int((side != "").sum()),
        "unsorted": int((outcome == "unsorted").sum()),
        "lost": int((outcome == "lost").sum()),
        "move_timeouts": int((outcome == "move_timeout").sum()),
        "molecules_recorded": int(len(df)),
        "molecules_per_hour": n / (elapsed_s / 3600.0) if elapsed_s > 0 else math.nan,
        "elapsed_s": elapsed_s,
        "outcomes": {str(k): int(v) for k, v in outcome.value_counts().items()} if len(df)
        else {},
    }
    rms = col("move_rms_error_um").astype(float)[sent].dropna()
    out.update(
        move_rms_error_um_median=float(rms.median()) if len(rms) else math.nan,
        move_rms_error_um_mean=float(rms.mean()) if len(rms) else math.nan,
        move_rms_error_um_max=float(rms.max()) if len(rms) else math.nan,
    )
    for cls in sorted(c for c in col("class").dropna().astype(str).unique() if c):
        out[f"sent_{cls}"] = int((sent & (col("class") == cls)).sum())
    true_side = col("true_side").fillna("").astype(str)
    if (true_side != "").any():
        purities = []
        for sd in ("left", "right"):
            here = sent & (side == sd) & (true_side != "")
            p = float((true_side[here] == sd).mean()) if here.any() else math.nan
            out[f"purity_{sd}"] = p
            if math.isfinite(p):
                purities.append(p)
        out["purity"] = float(np.mean(purities)) if purities else math.nan
        recs = []
        preset = col("true_preset").fillna("").astype(str)
        decided = side != ""
        for name in sorted(p for p in preset.unique() if p):
            mine = decided & (preset == name)
            want = true_side[mine].iloc[0] if mine.any() else ""
            r = float((sent[mine] & (side[mine] == want)).mean()) if mine.any() else math.nan
            out[f"recovery_{name}"] = r
            out[f"classified_{name}"] = int(mine.sum())
            if math.isfinite(r):
                recs.append(r)
        out["recovery"] = float(np.mean(recs)) if recs else math.nan
        out["misclassified"] = int((decided & (true_side != "") & (side != true_side)).sum())
    else:
        out.update(purity=math.nan, recovery=math.nan)
    return out
