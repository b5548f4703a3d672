"""The twin runs the shipped model was trained and evaluated on (the data card's source).

Every run is ``ekstretch stretch`` on the twin (:func:`ekstretch.conformations.twin.generate_run`)
for ``duration_s`` at a stretch voltage, with one measured calibration per preset. Seeds of the
splits never overlap: training 1000–1999, held-out test 5000–5999, perturbation study 7000–7999
(the CLI check uses 9001).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class RunSpec:
    """One twin run of the plan."""

    split: str  # "train" | "test" | "perturb"
    preset: str
    seed: int
    stretch_V: float
    duration_s: float
    condition: str = "nominal"
    overrides: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        """Folder name inside the data directory."""
        return f"{self.split}_{self.condition}_{self.preset}_{self.stretch_V:g}V_s{self.seed}"


def optics_conditions(base_psf_um: float = 0.30, base_bg: float = 100.0,
                      base_bleach: float = 0.002) -> dict[str, dict[str, Any]]:
    """The perturbations of the transfer study: nested settings overrides per condition."""
    def optics(**kw: float) -> dict[str, Any]:
        return {"device": {"optics": kw}}

    return {
        "psf-20%": optics(psf_sigma_um=0.8 * base_psf_um),
        "psf+20%": optics(psf_sigma_um=1.2 * base_psf_um),
        "background x2": optics(background_photons_per_px_per_s=2 * base_bg),
        "bleaching x2": optics(photobleach_rate_per_s=2 * base_bleach),
    }


def default_plan() -> list[RunSpec]:
    """Training: T4 at 30–80 V (15 runs of 4 min) and λ at 80, 100 and 120 V (3); test: held-out
    seeds, T4 at 30, 50 and 80 V (7 runs) and λ at 80 and 120 V (2); perturbation: seed 7000
    (T4, 50 V) with each optics change of :func:`optics_conditions` (paired with the nominal
    test run of that seed; the PSF −20 % condition also with seed 7001). Sized for a shared
    2-core machine (≈ 30 CPU-minutes)."""
    runs: list[RunSpec] = []
    t4_train = {30.0: 7, 40.0: 2, 50.0: 1, 65.0: 1, 80.0: 1}
    for vi, (v, n) in enumerate(t4_train.items()):
        runs += [RunSpec("train", "t4", 1000 + 7 * vi + k, v, 240.0) for k in range(n)]
    runs += [RunSpec("train", "lambda", 1035 + 4 * vj, v, 240.0)
             for vj, v in enumerate((80.0, 120.0))]
    # more stretched frames (half-dumbbells, folds) at the faster strain rates, and λ at 100 V
    runs += [RunSpec("train", "t4", 1042 + k, v, 240.0) for k, v in enumerate((50.0, 65.0, 80.0))]
    runs.append(RunSpec("train", "lambda", 1045, 100.0, 240.0))
    for vi, v in enumerate((30.0, 50.0, 80.0)):
        runs += [RunSpec("test", "t4", 5000 + 3 * vi + k, v, 240.0) for k in range(2)]
    runs += [RunSpec("test", "lambda", 5009 + vj, v, 240.0) for vj, v in enumerate((80.0, 120.0))]
    runs.append(RunSpec("test", "t4", 7000, 50.0, 240.0))
    for cond, ov in optics_conditions().items():
        seeds = (7000, 7001) if cond == "psf-20%" else (7000,)
        runs += [RunSpec("perturb", "t4", s, 50.0, 240.0, cond, ov) for s in seeds]
    return runs


def write_plan(path: Path, runs: list[RunSpec]) -> None:
    """The plan as JSON (for the data card)."""
    path.write_text(json.dumps([{**asdict(r), "name": r.name} for r in runs], indent=1))
