"""Options and helpers shared by the experiment commands."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from ekstretch.config import ConfigError, Settings, load_settings, preset_names


def settings_options(f: Callable) -> Callable:
    """--preset/--object, --config and --seed."""
    f = click.option("--seed", type=int, default=None, help="Random seed (reproducible runs).")(f)
    f = click.option(
        "--config", "config_path", type=click.Path(dir_okay=False), default=None,
        help="TOML settings file (overrides the preset).",
    )(f)
    f = click.option(
        "--preset", "--object", "preset", type=click.Choice(preset_names()), default=None,
        help="Object preset.",
    )(f)
    return f


def build_settings(
    preset: str | None, config_path: str | None, seed: int | None, **overrides: Any
) -> Settings:
    """Settings from CLI values; ``overrides`` keys are 'section.field' (None = unset)."""
    nested: dict[str, Any] = {}
    for key, value in overrides.items():
        if value is None:
            continue
        node = nested
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    if seed is not None:
        nested["seed"] = seed
    try:
        return load_settings(preset, config_path, nested)
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from None


def prepare_out_dir(out: str) -> Path:
    """Create the output folder; refuse to overwrite a folder that holds a previous run."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise click.UsageError(f"--out {path} exists and is not a folder")
    if path.is_dir() and (path / "summary.json").exists():
        raise click.UsageError(
            f"--out {path} already holds a run (summary.json); choose a new folder"
        )
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON atomically (temp file + rename)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=_jsonable) + "\n")
    tmp.replace(path)


def _jsonable(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
