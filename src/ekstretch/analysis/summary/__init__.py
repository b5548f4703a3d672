"""The one summary of a run, computed from its dataset, with a module per run kind.

Each run kind has one module that holds both its ``summary.json`` fields (computed from the
run folder by :func:`summarize_run`; the same names in summary.json, the report and the
dashboard, units in every name that has one, integers as integers, None for "not defined") and
its full analysis (:func:`analyze`: fits and figures' data, for ``ekstretch analyze`` and the
report; plain trace tables analysed as a trap):

* :mod:`.common` — the keys every kind has (stop, frames, control-path timing, …);
* :mod:`.trap` — trap runs and trace tables (Fig. 3);
* :mod:`.sweep` — gain sweeps (Fig. 4);
* :mod:`.stretch` — stretch runs (Fig. 5);
* :mod:`.sort` — sort runs (Fig. 6: purity and recovery).

Protocols compute no numbers: everything here reads the dataset.
"""

from __future__ import annotations

from typing import Any

from ekstretch.analysis.datasets import (
    Dataset,
    StretchDataset,
    SweepDataset,
    TableDataset,
    TrapDataset,
)
from ekstretch.analysis.summary.common import common_fields, experiment_time_s, json_float
from ekstretch.analysis.summary.sort import sort_summary_fields, summarize_sort
from ekstretch.analysis.summary.stretch import (
    MoleculeAnalysis,
    StretchSummary,
    analyze_molecule,
    analyze_stretch,
    chain_conformation,
    molecule_profile,
    stretch_summary,
    stretch_summary_fields,
)
from ekstretch.analysis.summary.sweep import (
    GainPoint,
    SweepSummary,
    longest_finite_run,
    sweep_rows,
    sweep_summary,
    sweep_summary_fields,
)
from ekstretch.analysis.summary.trap import (
    ConfinementEstimate,
    TrapSummary,
    confinement_estimate,
    hold_statistics,
    trap_summary,
    trap_summary_fields,
)
from ekstretch.data.reader import open_run
from ekstretch.engine.documents import json_safe

__all__ = [
    "ConfinementEstimate",
    "GainPoint",
    "MoleculeAnalysis",
    "StretchSummary",
    "SweepSummary",
    "TrapSummary",
    "analyze",
    "analyze_molecule",
    "analyze_stretch",
    "chain_conformation",
    "common_fields",
    "confinement_estimate",
    "experiment_time_s",
    "hold_statistics",
    "json_float",
    "longest_finite_run",
    "molecule_profile",
    "sort_summary_fields",
    "stretch_summary",
    "stretch_summary_fields",
    "summarize_run",
    "summarize_sort",
    "sweep_rows",
    "sweep_summary",
    "sweep_summary_fields",
    "trap_summary",
    "trap_summary_fields",
]


def summarize_run(root: Any) -> dict[str, Any]:
    """summary.json of any run folder (dispatch on its kind), valid JSON."""
    run = open_run(root)
    fields = {"trap": trap_summary_fields, "sweep": sweep_summary_fields,
              "stretch": stretch_summary_fields, "sort": sort_summary_fields}
    return json_safe(fields.get(run.run_kind, common_fields)(run))




def analyze(
    ds: Dataset,
    *,
    confinement_radius_um: float = 0.5,
    latency_s: float | None = None,
    nperseg: int = 256,
    conformation_fraction: float = 0.5,
    classify: bool = True,
    progress: bool = True,
) -> TrapSummary | SweepSummary | StretchSummary:
    """The summary of any loaded dataset (trap and plain tables → :class:`TrapSummary`)."""
    if isinstance(ds, TrapDataset):
        return trap_summary(ds.held, ds.exposure_s, ds.temperature_K, ds.viscosity_Pa_s,
                            confinement_radius_um, latency_s)
    if isinstance(ds, TableDataset):
        return trap_summary(ds.trajectory, ds.exposure_s, ds.temperature_K, ds.viscosity_Pa_s,
                            confinement_radius_um, latency_s)
    if isinstance(ds, SweepDataset):
        return sweep_summary(ds.held, nperseg, voltage_V=ds.voltage_V,
                             temperature_K=ds.temperature_K)
    if isinstance(ds, StretchDataset):
        return analyze_stretch(ds, conformation_fraction, classify, progress)
    raise TypeError(f"not a dataset: {type(ds).__name__}")
