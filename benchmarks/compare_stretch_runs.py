"""Compare two sets of stretch runs: throughput, time budget and the science (issue 15).

    python benchmarks/compare_stretch_runs.py --before DIR [DIR ...] --after DIR [DIR ...] [--json]

For each run folder: molecules_per_hour, intact_unperturbed_fraction, time_to_10_molecules_s
and time_in_state_s (per molecule) from its summary (recomputed from the dataset). For the two
sets pooled: the two-sample Kolmogorov–Smirnov test (``scipy.stats.ks_2samp``, two-sided) of

* ``extension_time_s`` of the clean molecules (fully stretched, no flag) — the paper's
  Fig. 5c histogram, and
* the extension in the first recorded frame (the field-on frame, taken at the end of the
  equilibration): how relaxed the molecules were when the stretch began.

p > 0.05 for both: the sets are indistinguishable in what the experiment measures.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd


def clean_molecules(root: Path) -> pd.DataFrame:
    """Rows of the fully stretched molecules without a flag."""
    m = pd.read_parquet(root / "molecules.parquet")
    return m[(m["outcome"] == "stretched") & (m["flags"].fillna("") == "")]


def field_on_extension_um(root: Path, ids: list[int]) -> list[float]:
    """Extension in the first recorded frame of each molecule, µm."""
    out = []
    for mid in ids:
        f = root / "molecules" / f"mol_{mid:05d}" / "trajectory.parquet"
        if f.exists():
            tr = pd.read_parquet(f, columns=["extension_um"])
            if len(tr):
                out.append(float(tr["extension_um"].iloc[0]))
    return out


def run_numbers(root: Path) -> dict:
    """The summary numbers of one run folder."""
    from ekstretch.analysis.summary import summarize_run

    sm = summarize_run(root)
    return {"run": str(root), "seed": sm.get("seed"), "molecules": sm["molecules"],
            "molecules_per_hour": sm["molecules_per_hour"],
            "intact_unperturbed_fraction": sm["intact_unperturbed_fraction"],
            "time_to_10_molecules_s": sm["time_to_10_molecules_s"],
            "median_extension_time_s": sm["median_extension_time_s"],
            "time_in_state_per_molecule_s": {k: v["per_molecule_s"]
                                             for k, v in sm["time_in_state_s"].items()}}


def pooled(roots: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    """(extension times, field-on extensions) of the clean molecules of all runs."""
    et, e0 = [], []
    for r in roots:
        c = clean_molecules(r)
        et += [float(v) for v in c["extension_time_s"].dropna()]
        e0 += field_on_extension_um(r, [int(i) for i in c["molecule_id"]])
    return np.asarray(et), np.asarray(e0)


def main() -> None:
    from scipy.stats import ks_2samp

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", nargs="+", type=Path, required=True)
    ap.add_argument("--after", nargs="+", type=Path, required=True)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    out: dict = {"before": [run_numbers(r) for r in a.before],
                 "after": [run_numbers(r) for r in a.after]}
    (ta, ea), (tb, eb) = pooled(a.before), pooled(a.after)
    out["science"] = {
        "n_before": int(ta.size), "n_after": int(tb.size),
        "median_extension_time_s": [float(np.median(ta)), float(np.median(tb))],
        "extension_time_ks_p": float(ks_2samp(ta, tb).pvalue),
        "median_field_on_extension_um": [float(np.median(ea)), float(np.median(eb))],
        "field_on_extension_ks_p": float(ks_2samp(ea, eb).pvalue),
    }
    for k in ("before", "after"):
        rates = [r["molecules_per_hour"] for r in out[k] if r["molecules_per_hour"] is not None]
        out[f"median_molecules_per_hour_{k}"] = float(np.median(rates)) if rates else None
    if a.json:
        print(json.dumps(out, indent=1))
        return
    for k in ("before", "after"):
        for r in out[k]:
            tis = ", ".join(f"{s} {v:.1f}" for s, v in r["time_in_state_per_molecule_s"].items()
                            if v is not None)
            print(f"{k:6s} seed {r['seed']}: {r['molecules']} molecules, "
                  f"{r['molecules_per_hour']:.0f}/h, intact & unperturbed "
                  f"{r['intact_unperturbed_fraction']:.3f}, 10 molecules at "
                  f"{r['time_to_10_molecules_s']:.0f} s; per molecule (s): {tis}")
    sc = out["science"]
    print(f"extension time: median {sc['median_extension_time_s'][0]:.2f} → "
          f"{sc['median_extension_time_s'][1]:.2f} s (n = {sc['n_before']} → {sc['n_after']}), "
          f"KS p = {sc['extension_time_ks_p']:.3g}")
    print(f"field-on extension: median {sc['median_field_on_extension_um'][0]:.1f} → "
          f"{sc['median_field_on_extension_um'][1]:.1f} µm, KS p = "
          f"{sc['field_on_extension_ks_p']:.3g}")


if __name__ == "__main__":
    main()
