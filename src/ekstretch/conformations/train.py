"""Generate labelled twin runs and train the shipped conformation model.

    python -m ekstretch.conformations.train generate --data DIR [--split train] [--limit N]
    python -m ekstretch.conformations.train fit --data DIR [--out MODEL.npz]

``generate`` runs the plan of :mod:`ekstretch.conformations.plan` (skipping runs already done,
so it can be stopped and resumed), each an ``ekstretch stretch`` twin run with its truth files;
one calibration per preset is measured first and reused (``DIR/calibration_PRESET.json``).
``fit`` extracts the features of every labelled frame of the training runs
(:func:`ekstretch.conformations.features.run_features`), fits the gradient-boosted trees and
writes the model (default: the package's ``conformations/model/conformations.npz`` and its
``.json`` card with the SHA-256, the training runs and the held-out accuracy).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ekstretch.conformations.plan import default_plan, write_plan


def _calibration(data: Path, preset: str):
    from ekstretch.config import load_settings
    from ekstretch.protocols.calibrate import calibrate_twin
    from ekstretch.tracking.calibration import Calibration

    path = data / f"calibration_{preset}.json"
    if path.exists():
        return Calibration.load(path)
    cal = calibrate_twin(load_settings(preset))
    cal.to_json(path)
    return cal


def generate(data: Path, split: str | None = None, limit: int | None = None,
             reverse: bool = False) -> None:
    """Run the plan's missing runs into ``data`` (in plan order, or ``reverse``d; a run another
    live generator is writing — its ``generating.pid`` — is skipped)."""
    import os

    from ekstretch.conformations.twin import generate_run

    data.mkdir(parents=True, exist_ok=True)
    plan = default_plan()
    write_plan(data / "plan.json", plan)
    done = 0
    for spec in (reversed(plan) if reverse else plan):
        if split is not None and spec.split != split:
            continue
        out = data / spec.name
        if (out / "summary.json").exists():
            continue
        pid_file = out / "generating.pid"
        if pid_file.exists() and _alive(int(pid_file.read_text() or 0)):
            continue
        if out.exists():  # an interrupted run: start it again
            import shutil

            shutil.rmtree(out)
        cal = _calibration(data, spec.preset)
        t0 = time.perf_counter()
        out.mkdir(parents=True)
        pid_file.write_text(str(os.getpid()))
        sm = generate_run(out, spec.preset, spec.seed, spec.duration_s, spec.stretch_V, cal,
                          spec.overrides)
        pid_file.unlink()
        print(f"{spec.name}: {sm['molecules_recorded']} molecules, "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
        done += 1
        if limit is not None and done >= limit:
            break


def _alive(pid: int) -> bool:
    import os

    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    g = sub.add_parser("generate", help="run the plan's twin runs (resumable)")
    g.add_argument("--data", type=Path, required=True)
    g.add_argument("--split", choices=("train", "test", "perturb"), default=None)
    g.add_argument("--limit", type=int, default=None)
    g.add_argument("--reverse", action="store_true", help="last runs of the plan first")
    f = sub.add_parser("fit", help="train the model on the plan's training runs")
    f.add_argument("--data", type=Path, required=True)
    f.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.what == "generate":
        generate(args.data, args.split, args.limit, args.reverse)
    else:
        from ekstretch.conformations.fit import fit_and_save

        card = fit_and_save(args.data, args.out)
        print(json.dumps(card, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
