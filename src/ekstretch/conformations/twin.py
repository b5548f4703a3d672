"""Labelled twin data: new ``ekstretch stretch`` runs on the twin, with their truth.

Every twin stretch (and sort) run records its truth at run time: the dataset writer stores,
beside each molecule's video and trajectory, the true chain of every recorded frame
(``truth_chain.parquet``, :data:`ekstretch.data.writer.TRUTH_CHAIN`), from which
:mod:`ekstretch.conformations.truth` derives the labels. :func:`generate_run` makes such a run
for the training plan: it *is* ``ekstretch stretch --preset P --seed S --duration D
--stretch-voltage V --calibration CAL --out OUT`` (run in-process through the command), with
settings overrides (the optics of the transfer study) passed as a ``--config`` file.
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
from pathlib import Path
from typing import Any


def _toml(overrides: dict[str, Any], prefix: str = "") -> str:
    """Nested settings overrides (scalars) as TOML tables."""
    scalars = {k: v for k, v in overrides.items() if not isinstance(v, dict)}
    out = f"[{prefix}]\n" if prefix and scalars else ""
    for k, v in scalars.items():
        out += f"{k} = {json.dumps(v)}\n"
    for k, v in overrides.items():
        if isinstance(v, dict):
            out += _toml(v, f"{prefix}.{k}" if prefix else k)
    return out


def generate_run(out: str | Path, preset: str, seed: int, duration_s: float,
                 stretch_V: float = 50.0, calibration: Any = None,
                 overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """A new twin stretch run in ``out``: ``ekstretch stretch`` with these settings, seed,
    duration and stretch voltage, and ``--calibration`` = ``calibration`` (a
    :class:`~ekstretch.tracking.calibration.Calibration` or a calibration.json path; measured
    by the command when None). ``overrides``: nested settings overrides (e.g.
    ``{"device": {"optics": {...}}}``). Returns the run's summary (summary.json)."""
    from ekstretch.commands.stretch import stretch

    out = Path(out)
    with tempfile.TemporaryDirectory(prefix="ek_twin_") as tmp:
        args = ["--preset", preset, "--seed", str(int(seed)), "--duration", f"{duration_s}s",
                "--stretch-voltage", str(stretch_V), "--out", str(out), "--json"]
        if out.exists() and any(out.iterdir()):
            args.append("--force")
        if calibration is not None:
            path = Path(tmp) / "calibration.json"
            if isinstance(calibration, (str, Path)):
                path = Path(calibration)
            else:
                calibration.to_json(path)
            args += ["--calibration", str(path)]
        if overrides:
            cfg = Path(tmp) / "overrides.toml"
            cfg.write_text(_toml(overrides))
            args += ["--config", str(cfg)]
        with contextlib.redirect_stdout(io.StringIO()):  # the command's JSON summary
            stretch.main(args, prog_name="ekstretch stretch", standalone_mode=False)
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return summary
