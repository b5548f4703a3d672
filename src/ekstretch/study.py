"""Studies: a grid of twin experiments run as Dask tasks, one ordinary run folder per cell.

A study is a command (``trap``, ``stretch``, ``sort``), options common to every cell, base
settings, a grid (each key a list of values: a settings key ``section.field`` or a command
option ``--name``) and seeds; its cells are the grid's product × the seeds. A study TOML::

    command = "trap"
    seeds = [1, 2]

    [options]                        # every cell: ekstretch trap --duration 20s --voltage 20
    duration = "20s"
    voltage = 20

    [settings]                       # every cell (dotted keys or tables)
    "tracking.roi_px" = 96

    [grid]                           # the product of these lists
    "--gain" = [3, 4, 5]
    "control.timing" = ["frame", "asap"]

Each cell is exactly the command a user would type — ``python -m ekstretch COMMAND --out
STUDY/cells/NAME --seed S --config STUDY/configs/NAME.toml OPTIONS…`` — run in a child process
by a Dask task, so a cell's folder and summary are the same as running that command by hand
(:func:`cell_command` gives it). A cell's name is a hash of its spec: a re-run finds the cells
that are done (``summary.json`` written, spec unchanged) and skips them. A failed cell is a row
with ``status = "failed"`` and its error; the others go on. ``study.parquet`` holds one row per
cell: its grid values, seed, status, error, wall time and every scalar of its summary.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

COMMANDS = ("trap", "stretch", "sort")
"""Commands a study can run per cell (each writes an ordinary run folder and summary.json)."""


class StudyError(ValueError):
    """A study spec that cannot run (one line naming the problem)."""


@dataclass(frozen=True)
class Cell:
    """One experiment of a study: the command, its options, settings overrides and seed."""

    command: str
    options: dict[str, Any]
    settings: dict[str, Any]
    seed: int
    grid: dict[str, Any] = field(default_factory=dict)

    def spec(self) -> dict[str, Any]:
        """Everything that defines the cell's result (JSON)."""
        return {"command": self.command, "options": self.options, "settings": self.settings,
                "seed": self.seed}

    @property
    def name(self) -> str:
        """``cell-<hash of the spec>``: the same spec, the same folder."""
        text = json.dumps(self.spec(), sort_keys=True, allow_nan=False)
        return "cell-" + hashlib.sha1(text.encode()).hexdigest()[:12]


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in flat.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise StudyError(f"settings key {key!r} conflicts with {p!r}")
        node[parts[-1]] = value
    return out


def _option_name(key: str) -> str:
    return "--" + key.lstrip("-").replace("_", "-")


def make_cells(command: str, options: dict[str, Any] | None = None,
               settings: dict[str, Any] | None = None, grid: dict[str, list[Any]] | None = None,
               seeds: Iterable[int] = (1,)) -> list[Cell]:
    """The cells of a study: every combination of the grid's values, for every seed.

    ``grid`` keys starting with ``--`` are command options; any other is a settings key
    (``section.field``). Options that shape the folder (``--out``, ``--seed``, ``--config``,
    ``--resume``, ``--force``, ``--json``) are the study's and refused here."""
    if command not in COMMANDS:
        raise StudyError(f"command {command!r}: a study runs one of {', '.join(COMMANDS)}")
    base_opts = {_option_name(k): v for k, v in (options or {}).items()}
    base_settings = _flat(settings or {})
    grid = dict(grid or {})
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise StudyError(f"grid[{key!r}] must be a non-empty list of values")
    reserved = {"--out", "--seed", "--config", "--resume", "--force", "--json"}
    bad = reserved & (set(base_opts) | {_option_name(k) for k in grid if k.startswith("-")})
    if bad:
        raise StudyError(f"{', '.join(sorted(bad))}: set by the study for each cell (use "
                         "seeds = [...] and [settings])")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise StudyError("no seeds")
    keys = list(grid)
    cells = []
    for combo in itertools.product(*(grid[k] for k in keys)):
        opts, sets = dict(base_opts), dict(base_settings)
        for k, v in zip(keys, combo, strict=True):
            if k.startswith("-"):
                opts[_option_name(k)] = v
            else:
                sets[k] = v
        for seed in seeds:
            cells.append(Cell(command, dict(sorted(opts.items())), dict(sorted(sets.items())),
                              seed, dict(zip(keys, combo, strict=True))))
    return cells


def load_study(path: str | Path) -> dict[str, Any]:
    """A study TOML → ``make_cells`` arguments (``command``, ``options``, ``settings``,
    ``grid``, ``seeds``)."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise StudyError(f"{path}: {exc}") from None
    unknown = set(data) - {"command", "options", "settings", "grid", "seeds"}
    if unknown:
        raise StudyError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}; allowed: "
                         "command, options, settings, grid, seeds")
    return {"command": data.get("command", "trap"), "options": data.get("options", {}),
            "settings": data.get("settings", {}), "grid": data.get("grid", {}),
            "seeds": data.get("seeds", [1])}


# ------------------------------------------------------------------------------ one cell
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise StudyError(f"setting value {v!r}: only numbers, strings, booleans and lists")


def to_toml(nested: dict[str, Any]) -> str:
    """A nested dict of scalars and lists as TOML (tables for the nested dicts)."""
    lines: list[str] = []

    def table(d: dict[str, Any], name: str) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if name and scalars:
            lines.append(f"[{name}]")
        for k, v in scalars.items():
            lines.append(f"{json.dumps(k)} = {_toml_value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                table(v, f"{name}.{json.dumps(k)}" if name else json.dumps(k))

    table(nested, "")
    return "\n".join(lines) + "\n"


def cell_config(cell: Cell, base_config: str | Path | None) -> str:
    """The cell's settings TOML: the base config file (if any) with the cell's overrides."""
    from ekstretch.config import _deep_update, read_settings_file

    data = read_settings_file(base_config) if base_config else {}
    return to_toml(_deep_update(data, _nest(cell.settings)))


def check_cells(cells: list[Cell], base_config: str | Path | None = None) -> None:
    """Every cell's settings validated before anything runs (StudyError naming the cell)."""
    from ekstretch.config import ConfigError, _deep_update, load_settings, read_settings_file

    data = read_settings_file(base_config) if base_config else {}
    for c in cells:
        preset = c.options.get("--preset") or c.options.get("--object")
        try:
            load_settings(preset, None, _deep_update(data, _nest(c.settings)))
        except ConfigError as exc:
            raise StudyError(f"cell {c.grid or c.settings} (seed {c.seed}): {exc}") from None


def cell_command(cell: Cell, study_dir: str | Path) -> list[str]:
    """The command line of a cell (what a user would type, with this interpreter)."""
    study_dir = Path(study_dir)
    args = [sys.executable, "-m", "ekstretch", cell.command,
            "--out", str(study_dir / "cells" / cell.name), "--seed", str(cell.seed),
            "--config", str(study_dir / "configs" / f"{cell.name}.toml"), "--force", "--json"]
    for k, v in cell.options.items():
        if isinstance(v, bool):
            if v:
                args.append(k)
        else:
            args += [k, str(v)]
    return args


def cell_done(cell: Cell, study_dir: str | Path) -> bool:
    """The cell ran to its end before (summary.json and an unchanged spec)."""
    folder = Path(study_dir) / "cells" / cell.name
    try:
        spec = json.loads((folder.parent / f"{cell.name}.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return False
    return spec == cell.spec() and (folder / "summary.json").is_file()


def run_cell(cell: Cell, study_dir: str, base_config: str | None = None,
             timeout_s: float | None = None) -> dict[str, Any]:
    """Run one cell in a child process (a Dask task); never raises: a failure is a result
    with ``status = "failed"`` and the error (the end of the command's stderr)."""
    root = Path(study_dir)
    t0 = time.perf_counter()
    res: dict[str, Any] = {"cell": cell.name, "status": "ok", "error": None}
    try:
        (root / "configs").mkdir(parents=True, exist_ok=True)
        (root / "cells").mkdir(parents=True, exist_ok=True)
        (root / "configs" / f"{cell.name}.toml").write_text(cell_config(cell, base_config),
                                                             encoding="utf-8")
        (root / "cells" / f"{cell.name}.json").unlink(missing_ok=True)
        proc = subprocess.run(cell_command(cell, root), capture_output=True, text=True,
                              timeout=timeout_s)
        if proc.returncode != 0:
            tail = (proc.stderr.strip() or proc.stdout.strip())[-2000:]
            res.update(status="failed", error=f"exit code {proc.returncode}: {tail}")
        else:
            (root / "cells" / f"{cell.name}.json").write_text(
                json.dumps(cell.spec(), sort_keys=True), encoding="utf-8")
    except Exception as exc:  # noqa: BLE001 - a cell's failure is its result, not the study's
        res.update(status="failed", error=f"{type(exc).__name__}: {exc}")
    res["wall_s"] = time.perf_counter() - t0
    return res


def cell_row(cell: Cell, study_dir: str | Path, result: dict[str, Any]) -> dict[str, Any]:
    """The study table's row of a cell: grid values, seed, status and its summary's scalars."""
    folder = Path(study_dir) / "cells" / cell.name
    row: dict[str, Any] = {"cell": cell.name, "folder": str(folder), "command": cell.command,
                           **{k.lstrip("-").replace("-", "_") if k.startswith("-") else k: v
                              for k, v in cell.grid.items()},
                           "seed": cell.seed, "status": result["status"],
                           "error": result.get("error"), "reused": bool(result.get("reused")),
                           "cell_wall_s": result.get("wall_s")}
    sp = folder / "summary.json"
    if result["status"] == "ok" and sp.is_file():
        summary = json.loads(sp.read_text(encoding="utf-8"))
        for k, v in _flat(summary).items():
            if k not in row and (v is None or isinstance(v, bool | int | float | str)):
                row[k] = v
    return row


# ------------------------------------------------------------------------------ the study
@dataclass
class StudyResult:
    """What :func:`run_study` did."""

    table: pd.DataFrame
    ran: int
    skipped: int
    failed: int
    dashboard_link: str | None


def open_client(workers: int | None = None, scheduler: str | None = None) -> Any:
    """A Dask client: on ``scheduler`` (``tcp://HOST:PORT``) or on a new LocalCluster of
    ``workers`` processes (one thread each; the cells are child processes anyway)."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler)
    cluster = LocalCluster(n_workers=max(1, int(workers or 1)), threads_per_worker=1,
                           processes=True, dashboard_address=":0")
    return Client(cluster)


def run_study(cells: list[Cell], study_dir: str | Path, *, workers: int | None = None,
              scheduler: str | None = None, client: Any = None,
              base_config: str | Path | None = None,
              progress: Callable[[int, int, dict[str, Any]], None] | None = None,
              on_start: Callable[[str | None], None] | None = None,
              timeout_s: float | None = None) -> StudyResult:
    """Run the cells that are not done as Dask tasks; write ``study.parquet``.

    Args:
        client: a ``dask.distributed.Client`` to use (else one is opened from ``workers`` /
            ``scheduler`` and closed at the end).
        progress: called after each cell with (done, total, result).
        on_start: called with the Dask dashboard link once the cluster is up.
    """
    from dask.distributed import as_completed

    from ekstretch.data.writer import write_parquet_atomic

    root = Path(study_dir)
    root.mkdir(parents=True, exist_ok=True)
    names = [c.name for c in cells]
    if len(set(names)) != len(names):
        raise StudyError("two cells of the study have the same spec")
    (root / "study.json").write_text(json.dumps(
        {"cells": [{"cell": c.name, **c.spec(), "grid": c.grid} for c in cells]}, indent=2,
        sort_keys=True, allow_nan=False), encoding="utf-8")
    check_cells(cells, base_config)
    results: dict[str, dict[str, Any]] = {}
    todo = []
    for c in cells:
        if cell_done(c, root):
            results[c.name] = {"cell": c.name, "status": "ok", "error": None, "reused": True}
        else:
            todo.append(c)
    done = len(results)
    if progress:
        for c in cells:
            if c.name in results:
                progress(done, len(cells), results[c.name])
    own = client is None and bool(todo)
    link = None
    if todo:
        if own:
            client = open_client(workers, scheduler)
        try:
            link = getattr(client, "dashboard_link", None)
            if on_start:
                on_start(link)
            base = None if base_config is None else str(base_config)
            futures = [client.submit(run_cell, c, str(root), base, timeout_s, pure=False,
                                     key=f"{c.name}-{time.time_ns()}") for c in todo]
            for fut in as_completed(futures):
                try:
                    r = fut.result()
                except Exception as exc:  # noqa: BLE001 - a lost worker fails its cell only
                    r = {"cell": None, "status": "failed", "error": f"{type(exc).__name__}: "
                         f"{exc}"}
                    r["cell"] = todo[futures.index(fut)].name
                results[r["cell"]] = r
                done += 1
                if progress:
                    progress(done, len(cells), r)
        finally:
            if own:
                cluster = getattr(client, "cluster", None)
                client.close()
                if cluster is not None:
                    cluster.close()
    table = pd.DataFrame([cell_row(c, root, results[c.name]) for c in cells])
    write_parquet_atomic(table, root / "study.parquet")
    failed = sum(r["status"] != "ok" for r in results.values())
    return StudyResult(table, len(todo), len(cells) - len(todo), failed, link)


# ------------------------------------------------------------------------------ sweeps
def trap_cell_sweep_row(cell_dir: str | Path, segment: int) -> dict[str, Any]:
    """A sweep.parquet row of one trap cell (the columns of
    :func:`ekstretch.analysis.summary.sweep.sweep_rows`: the trap summary keys, ringing_hz,
    segment, stop_reason, error)."""
    import numpy as np

    from ekstretch.analysis.spectra import ringing_frequency_hz
    from ekstretch.analysis.summary.common import json_float as _f
    from ekstretch.analysis.summary.trap import hold_fields
    from ekstretch.data.reader import open_run

    run = open_run(cell_dir)
    fr = run.frames
    r = hold_fields(run, fr, run.meta.get("plan") or {})
    hold = fr[fr["state"] == "hold"] if len(fr) else fr
    x = hold["x_um"].to_numpy(float) if len(hold) else np.zeros(0)
    x = x[np.isfinite(x)]
    frame_s = float(run.settings["timing"]["frame_s"])
    r["ringing_hz"] = _f(ringing_frequency_hz(x, frame_s)) if x.size >= 256 else None
    stop = run.stop or {}
    r.update(segment=int(segment), stop_reason=stop.get("stop_reason"), error=stop.get("error"))
    return r


def sweep_cells(segments: list[tuple[str, float]], *, voltage_V: float, hold: str,
                options: dict[str, Any], seed: int) -> list[Cell]:
    """The trap cells of a gain sweep: one per (timing, gain) segment, in the sweep's order."""
    cells = []
    for timing, gain in segments:
        opts = {**{_option_name(k): v for k, v in options.items() if v is not None},
                "--gain": gain, "--timing": timing, "--voltage": voltage_V, "--duration": hold}
        cells.append(Cell("trap", dict(sorted(opts.items())), {}, int(seed),
                          {"timing": timing, "gain_V_per_um": gain}))
    return cells


def run_sweep_study(out_dir: str | Path, segments: list[tuple[str, float]], *,
                    voltage_V: float, hold: str, options: dict[str, Any], seed: int,
                    base_config: str | Path | None = None, workers: int | None = None,
                    scheduler: str | None = None,
                    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
                    on_start: Callable[[str | None], None] | None = None
                    ) -> tuple[pd.DataFrame, StudyResult]:
    """``ekstretch sweep --workers/--scheduler``: the sweep's segments as trap cells of a study
    in ``out_dir`` (cells/, study.parquet) and its ``sweep.parquet`` (one row per segment that
    ran; a failed cell's row has its stop_reason ``failed`` and the error)."""
    from ekstretch.data.writer import write_parquet_atomic

    cells = sweep_cells(segments, voltage_V=voltage_V, hold=hold, options=options, seed=seed)
    res = run_study(cells, out_dir, workers=workers, scheduler=scheduler,
                    base_config=base_config, progress=progress, on_start=on_start)
    rows = []
    for seg, (cell, status, error) in enumerate(zip(cells, res.table["status"],
                                                    res.table["error"], strict=True)):
        if status == "ok":
            rows.append(trap_cell_sweep_row(Path(out_dir) / "cells" / cell.name, seg))
        else:
            rows.append({"timing": cell.grid["timing"], "voltage_V": voltage_V,
                         "gain_V_per_um": cell.grid["gain_V_per_um"], "segment": seg,
                         "stop_reason": "failed", "error": error})
    df = pd.DataFrame(rows)
    df["cell"] = [c.name for c in cells]
    write_parquet_atomic(df, Path(out_dir) / "sweep.parquet")
    return df, res
