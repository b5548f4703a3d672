"""Tracker speed benchmark: numba vs pure Python vs scikit-learn DBSCAN.

Same as ``ekstretch bench tracker``; run ``python benchmarks/bench_tracker.py [--json]
[--repeats N] [--slow-repeats N] [--seed N] [--no-dbscan]``. See
:mod:`ekstretch.commands.bench` for the scenes and what is timed.
"""

from __future__ import annotations

from ekstretch.commands.bench import tracker

if __name__ == "__main__":
    tracker(prog_name="bench_tracker.py")
