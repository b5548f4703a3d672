"""``ekstretch study``: a grid of twin experiments (settings × options × seeds) on Dask."""

from __future__ import annotations

import json
import math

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
    spec = load_study(study_file) if study_file else {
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
