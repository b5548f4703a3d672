"""Same command, same seed → the same dataset: every run kind twice, compared bit for bit.

    python benchmarks/bench_determinism.py [--kind NAME ...] [--keep DIR]

Each command runs twice in two fresh processes (random string-hash seed) into DIR/<kind>/{a,b};
``tests/test_determinism.py::dataset_differences`` compares the folders (Parquet bit for bit,
JSON without wall-clock keys, TIFF pixels, other files byte for byte). Prints one line per kind
and exits non-zero if any differ. Takes a few minutes (stretch and sort calibrate first).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_determinism import dataset_differences, run_cli, run_cli_twice  # noqa: E402

KINDS = {
    "calibrate": ["calibrate", "--preset", "bead190", "--seed", "4"],
    "trap": ["trap", "--preset", "bead190", "--seed", "4", "--duration", "20"],
    "sweep": ["sweep", "--preset", "bead190", "--seed", "4", "--duration", "10",
              "--gains", "0.5,1.0"],
    "tune": ["tune", "--preset", "bead190", "--seed", "4", "--duration", "5"],
    "sort": ["sort", "--seed", "4", "--duration", "2min"],
    "stretch": ["stretch", "--preset", "t4", "--duration", "3min", "--seed", "3"],
}
NEEDS_CALIBRATION = {"trap", "sweep"}  # given one file, so the run itself is compared


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kind", action="append", choices=list(KINDS))
    ap.add_argument("--keep", type=Path, help="write the runs here (default: a temp folder)")
    args = ap.parse_args(argv)
    root = args.keep or Path(tempfile.mkdtemp(prefix="ekstretch-det-"))
    bad = 0
    cal = None
    for kind in args.kind or list(KINDS):
        cmd = list(KINDS[kind])
        if kind in NEEDS_CALIBRATION:
            if cal is None:
                run_cli(KINDS["calibrate"] + ["--out", str(root / "cal")])
                cal = root / "cal" / "calibration.json"
            cmd += ["--calibration", str(cal)]
        t0 = time.perf_counter()
        a, b = run_cli_twice(cmd, root / kind)
        diffs = dataset_differences(a, b)
        files = sum(1 for p in a.rglob("*") if p.is_file())
        status = "identical" if not diffs else f"{len(diffs)} differences"
        print(f"{kind:10} {files:4d} files  {status:18} ({time.perf_counter() - t0:5.0f} s)  "
              f"ekstretch {' '.join(cmd)}")
        for d in diffs[:10]:
            print(f"    {d}")
        bad += bool(diffs)
    print(f"runs in {root}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
