"""Shared plumbing of the molecule protocols (``stretch``, ``sort``): a new run or a resumed
one, a session of it on the run engine with progress and dashboard, and its summary."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
from tqdm import tqdm

from ekstretch.commands.experiment import new_run_folder, obtain_calibration, open_instrument


class StretchProgress:
    """Progress over experiment time with molecules so far, rate and state (a lossy sink)."""

    name = "progress"
    critical = False

    def __init__(self, total_s: float, start_s: float, n0: int, disable: bool) -> None:
        self.bar = tqdm(total=round(total_s), initial=round(start_s), unit="s", desc="stretch",
                        disable=disable, leave=False,
                        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}"
                                   "{postfix}]")
        self.start_s = start_s
        self.n0 = n0
        self._last = start_s
        self._n = 0

    def __call__(self, doc: dict) -> None:
        """Follow the frames' time and the finished molecules."""
        if doc["doc"] == "molecule_end":
            self._n += 1
            return
        if doc["doc"] != "frame":
            return
        state, t_s, n = doc["state"], doc["t_s"], self._n
        if t_s - self._last >= 5.0:
            self.bar.update(t_s - self._last)
            self._last = t_s
            hours = max(t_s - self.start_s, 1e-9) / 3600
            self.bar.set_postfix_str(f"{self.n0 + n} molecules, {n / hours:.0f}/h, {state}")

    def close(self) -> None:
        self.bar.close()


@dataclass
class OpenRun:
    """A run folder ready for a session: settings, calibration, instrument and plan."""

    root: Path
    settings: Any
    calibration: Any
    instrument: Any
    plan: dict[str, Any]
    backend: str
    hardware: Any
    session: int
    t_offset_s: float
    molecules: list[dict[str, Any]]
    next_molecule_id: int
    incomplete: list[int]


def resume_run(resume_dir: str, hardware: Any, protocol: str,
               duration_s: float | None) -> OpenRun:
    """Reopen an interrupted run (its stored settings, calibration and plan); the seed moves on
    with each session so a resumed twin does not replay the first one. Refuses a run of
    another protocol, a folder in use and a run whose planned time is done."""
    from ekstretch.data.runfolder import release_lock

    try:
        return _resume(resume_dir, hardware, protocol, duration_s)
    except BaseException:
        release_lock(resume_dir)
        raise


def _resume(resume_dir: str, hardware: Any, protocol: str, duration_s: float | None
            ) -> OpenRun:
    from ekstretch.analysis.summary.common import experiment_time_s
    from ekstretch.config import Settings
    from ekstretch.data.reader import open_run, table_records
    from ekstretch.data.runfolder import RunFolderError, acquire_lock
    from ekstretch.tracking.calibration import Calibration

    try:
        acquire_lock(resume_dir)
        old = open_run(resume_dir, frames=False)
        if old.run_kind != protocol:
            raise click.UsageError(f"{resume_dir} is a {old.run_kind} run, not a {protocol} run")
        s = Settings.model_validate(old.meta["settings"])
        cal = Calibration.from_dict(old.meta["calibration"])
    except RunFolderError as exc:
        raise click.UsageError(str(exc)) from None
    except (KeyError, TypeError, ValueError) as exc:
        from ekstretch.config import one_line

        raise click.UsageError(one_line(f"{resume_dir}/run.json cannot be resumed: {exc}")
                               ) from None
    plan = dict(old.meta["plan"])
    if duration_s is not None:
        plan["duration_s"] = duration_s
    done_s = experiment_time_s(old)
    if done_s >= float(plan["duration_s"]) - 1e-9:
        raise click.UsageError(
            f"{resume_dir}: the run is complete ({done_s:.0f} s of {plan['duration_s']:.0f} s "
            "planned); nothing to resume (give a longer --duration to extend it)")
    session = int(old.meta.get("sessions", 1)) + 1
    s = s.model_copy(update={"seed": s.seed + 1000 * (session - 1)})
    mols = table_records(old.molecules)
    known = {int(r["molecule_id"]) for r in mols}
    folders = sorted(int(f.name.split("_")[1]) for f in (old.root / "molecules").glob("mol_*"))
    incomplete = [m for m in folders if m not in known]
    ins = open_instrument(s, old.meta.get("backend", "sim"), hardware, run_dir=old.root)
    return OpenRun(old.root, s, cal, ins, plan, old.meta.get("backend", "sim"), hardware,
                   session, done_s, mols, max(known | set(folders), default=0) + 1, incomplete)


def start_run(out: str, settings: Any, backend: str, hardware: Any, calibration_path: str | None,
              quiet: bool, force: bool, plan: dict[str, Any]) -> OpenRun:
    """Lock the new folder, open the instrument and calibrate (or load --calibration). The
    instrument is closed (outputs at 0 V) if anything here fails."""
    from ekstretch.data.runfolder import abandon_new

    root, ins = new_run_folder(out, force, settings, backend, hardware)
    try:
        cal = obtain_calibration(ins, settings, calibration_path, quiet)
    except BaseException:
        ins.close()
        abandon_new(root)
        raise
    return OpenRun(root, settings, cal, ins, plan, backend, hardware, 1, 0.0, [], 1, [])


def run_session(run: OpenRun, kind: str, dashboard: Any, as_json: bool, controller: Any,
                machine: Callable[[OpenRun], Any]) -> dict[str, Any]:
    """Run the rest of the planned time on the engine; returns the summary (also written).

    ``machine(run)`` builds the protocol for this session."""
    from ekstretch.analysis.summary import summarize_run
    from ekstretch.dashboard.session import dashboard_session
    from ekstretch.data.writer import molecule_table, write_parquet_atomic
    from ekstretch.engine import documents
    from ekstretch.engine.run import ExperimentRun, start_document

    s, ins = run.settings, run.instrument
    total = float(run.plan["duration_s"])
    remaining = max(total - run.t_offset_s, 0.0)
    try:
        with dashboard_session(dashboard, f"{kind} {s.object.name}", ins) as hub:
            bar = StretchProgress(total, run.t_offset_s, len(run.molecules), disable=as_json)
            bar.bar.set_description(kind)
            sinks = [bar] + ([hub] if hub is not None else [])
            doc = start_document(kind, s, run.calibration, run.backend, run.hardware, run.plan,
                                 run.session)
            ctx = (ExperimentRun.resume(run.root, doc, ins, controller, s, run.molecules,
                                        run.t_offset_s, sinks) if run.session > 1 else
                   ExperimentRun.new(run.root, kind, s, run.calibration, ins, controller,
                                     run.plan, run.backend, run.hardware, sinks, force=True))
            with ctx as er:
                if hub is not None:
                    hub.bind(er.engine)
                for mid in run.incomplete:  # recorded when the last session died
                    er.engine.emit(documents.make(
                        "molecule_end", run.t_offset_s, molecule_id=mid,
                        row={"molecule_id": mid, "outcome": "incomplete",
                             "flags": "incomplete", "n_frames": 0}), final=True)
                m = machine(run)
                t0 = ins.clock.now()
                er.run(m, until_s=t0 + remaining)
    finally:
        ins.close()
    # flags depend on the run-wide median intensity: re-evaluate them over the whole run
    from ekstretch.data.reader import open_run, table_records

    data = open_run(run.root, frames=False)
    rows = table_records(data.molecules)
    if rows:
        flags = m.flag_rows(rows)
        for r in rows:
            r["flags"] = flags.get(int(r["molecule_id"]), r.get("flags", ""))
        write_parquet_atomic(molecule_table(rows), run.root / "molecules.parquet")
    return summarize_run(run.root)
