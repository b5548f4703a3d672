"""The learned conformation classifier against the twin's truth, the rules, and optics changes.

    python benchmarks/bench_conformations.py evaluate --data DIR [--model M.npz] [--markdown]
    python benchmarks/bench_conformations.py timing --run RUN

``evaluate`` (DIR made by ``python -m ekstretch.conformations.train generate --data DIR``):
on the held-out test runs (seeds never trained on) the model and the rule-based image
classifier (:func:`ekstretch.analysis.stretching.classify_conformation`) on the same frames —
every labelled frame, the *moments* (first frames at 30/50/70 % of the true final extension,
where docs/analysis.md measured the rules at 64.2 %), and per molecule (the label at the frame
where the tracked extension first reaches 50 % of its final one); accuracy (exact and coarse),
recall per class, confusion, Brier score and reliability. Then the transfer study: the same
seed (7000, and 7001 for the narrower PSF; T4, 50 V) re-run with the PSF width ±20 %, the
background ×2 and the bleaching rate ×2, against the nominal run of seed 7000.

``timing``: wall time of ``ekstretch classify RUN --json`` (in-process), with its output.

``select``: the class weightings of :data:`WEIGHTINGS` compared by out-of-fold scores on the
training runs only (3 folds by run; the held-out runs are not looked at): exact and coarse
accuracy, recall and precision per class — how the shipped weighting was chosen.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ekstretch.conformations.features import feature_names
from ekstretch.conformations.fit import (
    LabelledSet,
    combine,
    evaluate_model,
    full_proba,
    metrics,
    plan_runs,
    run_set,
)
from ekstretch.conformations.labels import CLASSES
from ekstretch.conformations.model import load_model


def molecule_metrics(model: Any, s: LabelledSet, fraction: float = 0.5) -> dict[str, Any]:
    """Per molecule: truth, model and rules at the first frame whose tracked extension reaches
    ``fraction`` of the final one (the classify command's conformation moment)."""
    col = feature_names().index("track_ext_over_final")
    pred = np.array(CLASSES)[full_proba(model, s.X).argmax(axis=1)]
    yt, yp, yr = [], [], []
    for _, g in s.info.groupby(["run", "molecule_id"]):
        idx = g.index.to_numpy()
        hits = idx[s.X[idx, col] >= fraction]
        if not hits.size:
            continue
        k = hits[0]
        yt.append(s.y[k])
        yp.append(pred[k])
        yr.append(s.info["rule"].iloc[k])
    return {"model": metrics(np.array(yt), np.array(yp)),
            "rules": metrics(np.array(yt), np.array(yr))}


def _brief(m: dict[str, Any]) -> dict[str, Any]:
    return {k: m.get(k) for k in ("n", "accuracy", "accuracy_coarse", "brier", "ece")}


def evaluate(data: Path, model_path: Path | None) -> dict[str, Any]:
    model = load_model(model_path)
    test_runs = plan_runs(data, "test")
    test = combine([run_set(r) for r in test_runs])
    out: dict[str, Any] = {"model_sha256": model.card.get("sha256", "")[:16],
                           "test_runs": [r.name for r in test_runs]}
    ev = evaluate_model(model, test)
    out["nominal"] = ev
    out["nominal_molecules"] = molecule_metrics(model, test)
    for preset in ("t4", "lambda"):
        m = test.info["run"].str.contains(f"_{preset}_").to_numpy()
        if m.any():
            sub = test.subset(m)
            e = evaluate_model(model, sub)
            out[f"nominal_{preset}"] = {k: _brief(v) if isinstance(v, dict) else v
                                        for k, v in e.items()}
    # transfer: the same seed under changed optics
    base_runs = [r for r in test_runs if r.name.endswith("_s7000")]
    base = combine([run_set(r) for r in base_runs]) if base_runs else None
    transfer: dict[str, Any] = {}
    if base is not None:
        e = evaluate_model(model, base)
        transfer["nominal (seed 7000)"] = {k: _brief(v) if isinstance(v, dict) else v
                                                 for k, v in e.items()}
    plan = json.loads((data / "plan.json").read_text())
    conds = sorted({r["condition"] for r in plan if r["split"] == "perturb"})
    for cond in conds:
        runs = plan_runs(data, "perturb", cond)
        if not runs:
            continue
        s = combine([run_set(r) for r in runs])
        e = evaluate_model(model, s)
        transfer[cond] = {k: _brief(v) if isinstance(v, dict) else v for k, v in e.items()}
        transfer[cond]["recall"] = e["frames"]["recall"]
    out["transfer"] = transfer
    return out


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f} %"


def markdown(out: dict[str, Any]) -> str:
    """The tables of docs/analysis.md §5 from :func:`evaluate`'s result."""
    lines = ["| held-out | frames | model exact | model coarse | rules exact | rules coarse |",
             "|---|---|---|---|---|---|"]
    for key, name in (("nominal", "all"), ("nominal_t4", "T4"), ("nominal_lambda", "λ")):
        if key not in out:
            continue
        ev = out[key]
        for part, label in (("frames", "frames"), ("moments", "moments")):
            m, r = ev[part], ev[f"rules_{part}"]
            lines.append(f"| {name}, {label} | {m['n']} | {_pct(m['accuracy'])} | "
                         f"{_pct(m['accuracy_coarse'])} | {_pct(r['accuracy'])} | "
                         f"{_pct(r['accuracy_coarse'])} |")
    mm = out["nominal_molecules"]
    lines.append(f"| all, molecules at 50 % | {mm['model']['n']} | {_pct(mm['model']['accuracy'])}"
                 f" | {_pct(mm['model']['accuracy_coarse'])} | {_pct(mm['rules']['accuracy'])} |"
                 f" {_pct(mm['rules']['accuracy_coarse'])} |")
    fr = out["nominal"]["frames"]
    lines += ["", "| class | " + " | ".join(CLASSES) + " |", "|---" * (len(CLASSES) + 1) + "|",
              "| frames | " + " | ".join(str(fr["support"][c]) for c in CLASSES) + " |",
              "| recall | " + " | ".join(_pct(fr["recall"][c]) for c in CLASSES) + " |",
              "| precision | " + " | ".join(_pct(fr["precision"][c]) for c in CLASSES) + " |",
              "", "recall: " + ", ".join(f"{c} {_pct(v)} ({fr['support'][c]})"
                                          for c, v in fr["recall"].items()),
              f"Brier {fr['brier']:.3f}, ECE {fr['ece']:.3f}", "",
              "| truth \\ model | " + " | ".join(CLASSES) + " |",
              "|---" * (len(CLASSES) + 1) + "|"]
    for t, row in fr["confusion"].items():
        lines.append(f"| {t} | " + " | ".join(str(row.get(c, 0)) for c in CLASSES) + " |")
    lines += ["", "| top p | " + " | ".join(f"{r['p_lo']:.1f}–{r['p_hi']:.1f}"
                                             for r in fr["reliability"]) + " |",
              "|---" * (len(fr["reliability"]) + 1) + "|",
              "| frames | " + " | ".join(str(r["n"]) for r in fr["reliability"]) + " |",
              "| mean p | " + " | ".join(f"{r['mean_p']:.2f}" for r in fr["reliability"]) + " |",
              "| accuracy | " + " | ".join(f"{r['accuracy']:.2f}" for r in fr["reliability"])
              + " |", "",
              "| condition | frames | exact | coarse | Brier | moments exact | rules exact |",
              "|---|---|---|---|---|---|---|"]
    for cond, ev in out["transfer"].items():
        f, mo, r = ev["frames"], ev["moments"], ev["rules_frames"]
        lines.append(f"| {cond} | {f['n']} | {_pct(f['accuracy'])} | "
                     f"{_pct(f['accuracy_coarse'])} | {f['brier']:.3f} | "
                     f"{_pct(mo['accuracy'])} ({mo['n']}) | {_pct(r['accuracy'])} |")
    return "\n".join(lines)


WEIGHTINGS: dict[str, dict[str, float] | None] = {
    "none": None,
    "half-dumbbell x2": {"half-dumbbell": 2.0},
    "half-dumbbell x2, folded/kinked x3": {"half-dumbbell": 2.0, "folded": 3.0, "kinked": 3.0},
}


def select(data: Path, only: list[str] | None = None) -> dict[str, Any]:
    from ekstretch.conformations.fit import FIT_PARAMS, out_of_fold_scores

    train = combine([run_set(r) for r in plan_runs(data, "train")])
    out: dict[str, Any] = {"frames": int(len(train.y)),
                           "support": {c: int(np.sum(train.y == c)) for c in CLASSES}}
    for name, w in WEIGHTINGS.items():
        if only and name not in only:
            continue
        t0 = time.perf_counter()
        z, y = out_of_fold_scores(train, params={**FIT_PARAMS, "class_weight": w})
        m = metrics(y, np.array(CLASSES)[z.argmax(axis=1)])
        out[name] = {"accuracy": m["accuracy"], "accuracy_coarse": m["accuracy_coarse"],
                     "recall": m["recall"], "precision": m["precision"],
                     "s": time.perf_counter() - t0}
        print(name, json.dumps(out[name]), flush=True)
    return out


def timing(run: Path) -> dict[str, Any]:
    from click.testing import CliRunner

    from ekstretch.commands.classify import classify

    t0 = time.perf_counter()
    res = CliRunner().invoke(classify, [str(run), "--json"], catch_exceptions=False)
    wall = time.perf_counter() - t0
    if res.exit_code:
        raise SystemExit(res.output)
    out = json.loads(res.output)
    out["bench_wall_s"] = wall
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    e = sub.add_parser("evaluate")
    e.add_argument("--data", type=Path, required=True)
    e.add_argument("--model", type=Path, default=None)
    e.add_argument("--markdown", action="store_true", help="print the docs' tables")
    t = sub.add_parser("timing")
    t.add_argument("--run", type=Path, required=True)
    sel = sub.add_parser("select")
    sel.add_argument("--data", type=Path, required=True)
    sel.add_argument("--only", action="append", default=None, help="a weighting's name")
    args = ap.parse_args(argv)
    if args.what == "evaluate":
        out = evaluate(args.data, args.model)
    elif args.what == "select":
        out = select(args.data, args.only)
    else:
        out = timing(args.run)
    if getattr(args, "markdown", False):
        print(markdown(out))
    else:
        print(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
