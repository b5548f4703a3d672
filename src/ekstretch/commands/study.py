"""``ekstretch study``: a grid of twin experiments (settings × options × seeds) on Dask."""

from __future__ import annotations

import json
import math
from typing import Any

import click


def parse_value(text: str) -> object:
    """'3' → 3, '2.5' → 2.5, 'true' → True, anything else the string."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text.strip()


def parse_values(text: str) -> list[object]:
    """'3:8:1' (start:stop:step, stop included) or '3,4,frame' → a list of values."""
    if text.count(":") == 2:
        try:
            a, b, step = (float(p) for p in text.split(":"))
        except ValueError:
            pass
        else:
            if step <= 0 or b < a:
                raise click.BadParameter(f"{text!r}: need step > 0 and stop ≥ start")
            n = int(math.floor((b - a) / step + 1e-9)) + 1
            vals = [round(a + i * step, 10) for i in range(n)]
            return [int(v) if float(v).is_integer() and all(
                float(p).is_integer() for p in text.split(":")) else v for v in vals]
    return [parse_value(p) for p in text.split(",") if p.strip()]


def _pairs(items: tuple[str, ...], what: str) -> list[tuple[str, str]]:
    out = []
    for item in items:
        if "=" not in item:
            raise click.BadParameter(f"{item!r}: use KEY=VALUE", param_hint=what)
        k, v = item.split("=", 1)
        out.append((k.strip(), v))
    return out


@click.command()
@click.argument("study_file", required=False, type=click.Path(exists=True, dir_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="Study folder: cells/ (one run folder per cell), study.parquet.")
@click.option("--command", "command", type=click.Choice(["trap", "stretch", "sort"]),
              default=None, help="The experiment of every cell (default: the file's, or trap).")
@click.option("--grid", "grid", multiple=True, metavar="KEY=VALUES",
              help="A grid axis: a settings key (control.timing=frame,asap) or a command option "
                   "(--gain=3:8:1). Repeat for more axes.")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="A setting for every cell (section.field=value).")
@click.option("--option", "opts", multiple=True, metavar="NAME=VALUE",
              help="A command option for every cell (duration=20s, voltage=20, "
                   "calibration=FILE).")
@click.option("--seeds", default=None, help="Seeds: 1,2,3 or 1:4:1 (default: the file's, or 1).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, exists=True),
              default=None, help="Base settings TOML of every cell (the cell's keys override).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Worker processes of a local Dask cluster (default 1).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Run on an existing Dask cluster instead (its workers need ekstretch).")
@click.option("--json", "as_json", is_flag=True, help="Print the study table as JSON lines.")
def study(study_file, out, command, grid, sets, opts, seeds, config_path, workers, scheduler,
          as_json) -> None:
    """Run a grid of experiments — each cell an ordinary run folder under OUT/cells/ — as Dask
    tasks, and write OUT/study.parquet (one row per cell: grid values, seed, status, error and
    the cell's summary). A re-run skips the cells that are done; a failed cell is reported
    with its error and does not stop the others."""
    from tqdm import tqdm

    from ekstretch.study import StudyError, load_study, make_cells, run_study

    if workers is not None and scheduler is not None:
        raise click.UsageError("give --workers (a local cluster) or --scheduler, not both")
    spec: dict[str, Any] = load_study(study_file) if study_file else {
        "command": "trap", "options": {}, "settings": {}, "grid": {}, "seeds": [1]}
    if command:
        spec["command"] = command
    spec["grid"].update({k: parse_values(v) for k, v in _pairs(grid, "--grid")})
    spec["settings"].update({k: parse_value(v) for k, v in _pairs(sets, "--set")})
    spec["options"].update({k: parse_value(v) for k, v in _pairs(opts, "--option")})
    if seeds:
        spec["seeds"] = parse_values(seeds)
    try:
        cells = make_cells(**spec)
    except StudyError as exc:
        raise click.UsageError(str(exc)) from None
    bar = tqdm(total=len(cells), unit="cell", desc="study", disable=as_json)
    failed: list[dict] = []

    def progress(done: int, total: int, r: dict) -> None:
        bar.n = done
        if r["status"] != "ok":
            failed.append(r)
        bar.set_postfix_str(f"{done}/{total} done, {len(failed)} failed")
        bar.refresh()

    def on_start(link: str | None) -> None:
        if link:
            click.echo(f"Dask dashboard: {link}", err=True)

    try:
        res = run_study(cells, out, workers=workers, scheduler=scheduler,
                        base_config=config_path, progress=progress, on_start=on_start)
    except StudyError as exc:
        raise click.UsageError(str(exc)) from None
    finally:
        bar.close()
    if as_json:
        for row in res.table.to_dict("records"):
            click.echo(json.dumps({k: (None if isinstance(v, float) and v != v else v)
                                   for k, v in row.items()}, allow_nan=False))
    else:
        click.echo(f"{len(cells)} cells: {res.ran} run, {res.skipped} already done, "
                   f"{res.failed} failed; wrote {out}/study.parquet")
    for r in failed:
        click.echo(f"cell {r['cell']} failed: {r['error']}", err=True)
    if res.failed:
        raise SystemExit(1)


def sweep_as_study(*, out: str, settings, preset, config_path, seed, voltage, segments,
                   duration, calibration_path, controller, exposure_ms, frame_ms, backend,
                   hardware, as_json, workers, scheduler) -> None:
    """``ekstretch sweep … --workers N | --scheduler URL``: one trap cell per (timing, gain) of
    the sweep, run as a study in OUT (cells/, study.parquet, calibration.json) and tabled in
    OUT/sweep.parquet. The twin is calibrated once (OUT/calibration.json, reused by a re-run,
    which skips the finished cells), unless --calibration is given."""
    from pathlib import Path

    from tqdm import tqdm

    from ekstretch.commands.experiment import obtain_calibration, open_instrument
    from ekstretch.data.runfolder import RunFolderError, acquire_lock, release_lock
    from ekstretch.study import run_sweep_study

    if backend != "sim" or hardware is not None:
        raise click.UsageError("--workers/--scheduler run the twin only (no --hardware, "
                               "--backend sim)")
    root = Path(out)
    if (root / "run.json").exists():
        raise click.UsageError(f"{root} holds a run; a sweep with --workers writes a study "
                               "folder (choose another --out)")
    root.mkdir(parents=True, exist_ok=True)
    try:
        acquire_lock(root)
    except RunFolderError as exc:
        raise click.UsageError(str(exc)) from None
    try:
        if calibration_path is None:
            calibration_path = str(root / "calibration.json")
            if not Path(calibration_path).exists():
                ins = open_instrument(settings, backend, hardware)
                try:
                    obtain_calibration(ins, settings, None, as_json).to_json(calibration_path)
                finally:
                    ins.close()
        options = {"preset": preset, "calibration": str(Path(calibration_path).resolve()),
                   "controller": controller, "exposure_ms": exposure_ms, "frame_ms": frame_ms}
        bar = tqdm(total=len(segments), unit="gain", desc="sweep", disable=as_json)

        def progress(done: int, total: int, r: dict) -> None:
            bar.n = done
            bar.set_postfix_str(f"{done}/{total} cells done")
            bar.refresh()

        def on_start(link: str | None) -> None:
            if link and not as_json:
                click.echo(f"Dask dashboard: {link}", err=True)

        try:
            df, res = run_sweep_study(root, segments, voltage_V=voltage, hold=f"{duration}s",
                                      options=options, seed=settings.seed,
                                      base_config=config_path, workers=workers,
                                      scheduler=scheduler, progress=progress,
                                      on_start=on_start)
        finally:
            bar.close()
    finally:
        release_lock(root)
    if as_json:
        for row in df.to_dict("records"):
            click.echo(json.dumps({k: (None if isinstance(v, float) and v != v else v)
                                   for k, v in row.items()}, allow_nan=False))
    else:
        lines = [f"gain sweep as a study of {len(segments)} trap cells ({res.ran} run, "
                 f"{res.skipped} already done, {res.failed} failed):",
                 "  timing  G (V/µm)  σx (µm)  σy (µm)  ringing (Hz)  stop"]
        for r in df.to_dict("records"):
            lines.append(f"  {r['timing']:6s}  {r['gain_V_per_um']:8.2f}  "
                         f"{_n(r.get('sigma_x_um'))}  {_n(r.get('sigma_y_um'))}  "
                         f"{_n(r.get('ringing_hz'), 12)}  {r['stop_reason']}")
        lines.append(f"wrote {root}/sweep.parquet and {root}/study.parquet")
        click.echo("\n".join(lines))
    for r in res.table.to_dict("records"):
        if r["status"] != "ok":
            click.echo(f"cell {r['cell']} failed: {r['error']}", err=True)
    if res.failed:
        raise SystemExit(1)


def _n(v, width: int = 7) -> str:
    return f"{'—':>{width}s}" if v is None or v != v else f"{v:{width}.3f}"
