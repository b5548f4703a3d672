"""``--equilibrate auto`` against the paper's 10-s equilibration: the same science? (issue 15)

    python benchmarks/bench_equilibrate_auto.py --out DIR [--seeds 11 12] [--duration 35min]
        [--search-voltage 80] [--calibration C.json] [--jobs 1] [--json]
    python benchmarks/bench_equilibrate_auto.py --fixed D1 D2 --auto A1 A2 [--json]

For every seed, ``ekstretch stretch --preset t4 --equilibrate 10`` and ``--equilibrate auto``
with otherwise the same settings (the search voltage only changes how fast molecules arrive,
not what happens to one; 80 V gets the ≥ 200 molecules per protocol sooner), then
``ekstretch classify`` on each run. The pooled clean molecules (fully stretched, no flag) of the
two protocols are compared with

* the two-sample Kolmogorov–Smirnov test (``scipy.stats.ks_2samp``, two-sided) of
  ``extension_time_s`` (the paper's Fig. 5c) and of the extension in the field-on frame (how
  relaxed the molecules were when the stretch began);
* the chi-square test of homogeneity (``scipy.stats.chi2_contingency``) of the conformation
  counts (each molecule's conformation at half its final extension, ``ekstretch classify``;
  classes expected fewer than 5 times in either protocol pooled as "other").

Indistinguishable: p > 0.05 for all three. Also printed: molecules per hour, the time per
molecule in each state, and how the auto equilibrations ended (relaxed, after how long, or at
the 10-s ceiling).

The two protocols' runs diverge after the first early end, so they compare different molecules
(and how stretched the capture leaves them varies from run to run). The criterion alone is also
replayed on the 10-s runs' own equilibrations (``replay``, the auto runs' settings, the frame
records' measured extension; the records carry no profile size, so the extension alone): the
extension at which each molecule would have started its stretch against the one it did start
it at after 10 s — the same molecules — and the time that would have been saved.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent


def _compare_module():
    spec = importlib.util.spec_from_file_location("compare_stretch_runs",
                                                  HERE / "compare_stretch_runs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run_stretch(out: Path, seed: int, mode: str, duration: str, search_V: float,
                calibration: str | None) -> Path:
    """One ``ekstretch stretch`` run (and its ``ekstretch classify``) in ``out``; a folder
    that already holds a finished run (summary.json) is kept (an interrupted benchmark goes on
    where it stopped: same command, same seed, same run)."""
    if (out / "summary.json").exists():
        classify(out)
        return out
    cmd = [sys.executable, "-m", "ekstretch", "stretch", "--preset", "t4", "--duration",
           duration, "--seed", str(seed), "--search-voltage", str(search_V), "--equilibrate",
           mode, "--out", str(out), "--json", "--force"]
    if calibration:
        cmd += ["--calibration", calibration]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=os.environ.copy())
    classify(out)
    return out


def classify(root: Path) -> None:
    """``ekstretch classify`` unless its table is already there."""
    if not (root / "conformations.parquet").exists():
        subprocess.run([sys.executable, "-m", "ekstretch", "classify", str(root), "--json"],
                       check=True, stdout=subprocess.DEVNULL)


def conformation_counts(roots: list[Path], cmp) -> pd.Series:
    """Conformation of each clean molecule (``ekstretch classify``), counted over the runs."""
    out = []
    for r in roots:
        c = cmp.clean_molecules(r)
        lab = pd.read_parquet(r / "conformations.parquet")
        lab = lab[lab["molecule_id"].isin(c["molecule_id"])]
        out += list(lab["conformation"].astype(str))
    return pd.Series(out).value_counts()


def chi_square(a: pd.Series, b: pd.Series) -> dict:
    """Chi-square test of homogeneity of two count vectors (sparse classes pooled)."""
    from scipy.stats import chi2_contingency

    t = pd.concat([a, b], axis=1, keys=["fixed", "auto"]).fillna(0.0)
    expected = np.outer(t.sum(axis=1), t.sum(axis=0)) / t.to_numpy().sum()
    sparse = (expected < 5).any(axis=1)
    if sparse.any():
        other = t[sparse].sum()
        t = t[~sparse]
        t.loc["other"] = other
    t = t[t.sum(axis=1) > 0]
    res = chi2_contingency(t.to_numpy()) if len(t) > 1 else None
    return {"table": {k: [int(v) for v in row] for k, row in t.iterrows()},
            "chi2": None if res is None else float(res.statistic),
            "dof": None if res is None else int(res.dof),
            "p": None if res is None else float(res.pvalue)}


def equilibration_ends(roots: list[Path]) -> dict:
    """How the equilibrations that led to a stretch ended: relaxed (and after how long) or
    at the ceiling."""
    relaxed, ceiling = [], 0
    for r in roots:
        for line in (r / "events.jsonl").read_text().splitlines():
            d = json.loads(line)
            if d.get("doc") != "transition" or d.get("from_state") != "equilibrate" or \
                    d.get("to_state") != "stretch":
                continue
            why = str(d.get("reason", ""))
            if why.startswith("relaxed after"):
                relaxed.append(float(why.split()[2]))
            else:
                ceiling += 1
    return {"relaxed": len(relaxed), "at_ceiling": ceiling,
            "median_relaxed_after_s": float(np.median(relaxed)) if relaxed else None}


def equilibrations(root: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """(t_s from the field going off, measured extension_um; NaN where not found) of every
    equilibration that led to a stretch, the first stretch frame (the frame at which the
    field came on, still measured at 0 V) included."""
    from ekstretch.data.reader import open_run

    f = open_run(root).frames
    f = f.sort_values("t_s")
    st = f["state"].astype(str).to_numpy()
    t = f["t_s"].to_numpy(float)
    e = np.where(f["found"].to_numpy(bool), f["extension_um"].to_numpy(float), np.nan)
    out, i, n = [], 0, len(st)
    while i < n:
        if st[i] != "equilibrate":
            i += 1
            continue
        j = i
        while j < n and st[j] == "equilibrate":
            j += 1
        if j < n and st[j] == "stretch":
            out.append((t[i:j + 1] - t[i], e[i:j + 1]))
        i = j
    return out


def replay(fixed: list[Path], auto_run: Path) -> dict:
    """The auto runs' criterion (extension only) on the 10-s runs' equilibrations."""
    from scipy.stats import ks_2samp

    from ekstretch.analysis.relaxation import CoilReference, RelaxedCriterion, relaxed_time_s

    p = json.loads((auto_run / "run.json").read_text())["plan"]["params"]
    ref = CoilReference(p["relaxed_extension_um"], math.inf, math.nan, 0)
    crit = RelaxedCriterion(ref, p["relaxed_window_s"], p["equilibrate_floor_s"],
                            p.get("relaxed_hold_s", 0.0))
    would, did, saved = [], [], []
    for r in fixed:
        frame_s = json.loads((r / "summary.json").read_text())["frame_time_s"]
        for t, e in equilibrations(r):
            tr = relaxed_time_s(t, e, np.zeros_like(e), crit, frame_s)
            k = int(np.searchsorted(t, tr - 1e-9)) if np.isfinite(tr) else t.size - 1
            if not np.isfinite(e[-1]) or not np.isfinite(e[k]):
                continue
            would.append(e[k])
            did.append(e[-1])
            saved.append(t[-1] - t[k])
    w, d, sv = np.array(would), np.array(did), np.array(saved)
    early = sv > 0
    return {"equilibrations": int(w.size), "early": int(early.sum()),
            "saved_per_molecule_s": float(sv.mean()) if sv.size else None,
            "median_field_on_um": [float(np.median(d)), float(np.median(w))],
            "field_on_ks_p": float(ks_2samp(w, d).pvalue) if w.size else None,
            "early_median_field_on_um": ([float(np.median(d[early])), float(np.median(w[early]))]
                                         if early.any() else None),
            "early_field_on_ks_p": (float(ks_2samp(w[early], d[early]).pvalue)
                                    if early.sum() > 3 else None)}


def compare(fixed: list[Path], auto: list[Path]) -> dict:
    """All the numbers of the comparison."""
    from scipy.stats import ks_2samp

    cmp = _compare_module()
    for r in fixed + auto:
        classify(r)
    (ta, ea), (tb, eb) = cmp.pooled(fixed), cmp.pooled(auto)
    out = {"fixed": [cmp.run_numbers(r) for r in fixed],
           "auto": [cmp.run_numbers(r) for r in auto],
           "n_fixed": int(ta.size), "n_auto": int(tb.size),
           "median_extension_time_s": [float(np.median(ta)), float(np.median(tb))],
           "extension_time_ks_p": float(ks_2samp(ta, tb).pvalue),
           "median_field_on_extension_um": [float(np.median(ea)), float(np.median(eb))],
           "field_on_extension_ks_p": float(ks_2samp(ea, eb).pvalue),
           "conformations": chi_square(conformation_counts(fixed, cmp),
                                       conformation_counts(auto, cmp)),
           "auto_equilibration_ends": equilibration_ends(auto),
           "fixed_equilibration_ends": equilibration_ends(fixed),
           "replay_on_fixed": replay(fixed, auto[0])}
    for k in ("fixed", "auto"):
        rates = [r["molecules_per_hour"] for r in out[k] if r["molecules_per_hour"]]
        out[f"median_molecules_per_hour_{k}"] = float(np.median(rates)) if rates else None
    ps = [out["extension_time_ks_p"], out["field_on_extension_ks_p"],
          out["conformations"]["p"]]
    out["indistinguishable"] = all(p is not None and p > 0.05 for p in ps)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="folder for new runs (fixed-N, auto-N)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12])
    ap.add_argument("--duration", default="35min")
    ap.add_argument("--search-voltage", type=float, default=80.0)
    ap.add_argument("--calibration", default=None)
    ap.add_argument("--jobs", type=int, default=1, help="runs at once (CPU-heavy: 1)")
    ap.add_argument("--fixed", type=Path, nargs="+", help="existing 10-s runs")
    ap.add_argument("--auto", type=Path, nargs="+", help="existing auto runs")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.fixed and a.auto:
        fixed, auto = list(a.fixed), list(a.auto)
    elif a.out:
        jobs = [(a.out / f"{m if m == 'auto' else 'fixed'}-{s}", s, m)
                for s in a.seeds for m in ("10", "auto")]
        with ThreadPoolExecutor(a.jobs) as ex:
            list(ex.map(lambda j: run_stretch(j[0], j[1], j[2], a.duration, a.search_voltage,
                                              a.calibration), jobs))
        fixed = [j[0] for j in jobs if j[2] == "10"]
        auto = [j[0] for j in jobs if j[2] == "auto"]
    else:
        ap.error("give --out DIR (new runs) or --fixed … --auto … (existing runs)")
    out = compare(fixed, auto)
    if a.json:
        print(json.dumps(out, indent=1))
        return out
    for k in ("fixed", "auto"):
        for r in out[k]:
            tis = ", ".join(f"{s} {v:.1f}" for s, v in r["time_in_state_per_molecule_s"].items()
                            if v is not None)
            print(f"{k:5s} seed {r['seed']}: {r['molecules']} molecules, "
                  f"{r['molecules_per_hour']:.0f}/h, intact & unperturbed "
                  f"{r['intact_unperturbed_fraction']:.3f}; per molecule (s): {tis}")
    print(f"clean molecules: {out['n_fixed']} (10 s) vs {out['n_auto']} (auto)")
    print(f"extension time: median {out['median_extension_time_s'][0]:.2f} vs "
          f"{out['median_extension_time_s'][1]:.2f} s, KS p = {out['extension_time_ks_p']:.3g}")
    print(f"field-on extension: median {out['median_field_on_extension_um'][0]:.1f} vs "
          f"{out['median_field_on_extension_um'][1]:.1f} µm, KS p = "
          f"{out['field_on_extension_ks_p']:.3g}")
    c = out["conformations"]
    print(f"conformations {c['table']}: chi2 = {c['chi2']}, dof = {c['dof']}, p = {c['p']}")
    print(f"auto equilibrations: {out['auto_equilibration_ends']}")
    rp = out["replay_on_fixed"]
    print(f"replayed on the 10-s runs (extension only): {rp['early']} of {rp['equilibrations']} "
          f"would have ended early, {rp['saved_per_molecule_s']:.2f} s saved per molecule; "
          f"field-on median {rp['median_field_on_um'][0]:.2f} (10 s) vs "
          f"{rp['median_field_on_um'][1]:.2f} µm, KS p = {rp['field_on_ks_p']:.3g}; the early ones "
          f"{rp['early_median_field_on_um']}, KS p = {rp['early_field_on_ks_p']}")
    print("indistinguishable (all p > 0.05):", out["indistinguishable"])
    return out


if __name__ == "__main__":
    main()
