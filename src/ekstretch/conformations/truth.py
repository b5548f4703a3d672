"""Recover the twin's truth for a run made by ``ekstretch stretch`` (replay; see twin.py).

    python -m ekstretch.conformations.truth DIR [DIR ...]

Writes ``molecules/mol_N/truth_chain.parquet`` and ``truth_labels.parquet``; costs about the
run's own simulation time. Refuses runs that are not single-session twin stretch runs, and
runs whose replay differs from the recording.
"""

from __future__ import annotations

import sys
import time

from ekstretch.conformations.twin import ReplayError, replay_truth


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if args else 2
    for d in args:
        t0 = time.perf_counter()
        try:
            n = replay_truth(d)
        except ReplayError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        print(f"{d}: truth of {n} molecules ({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
