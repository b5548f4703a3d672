"""Options and helpers shared by the experiment commands."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from ekstretch.config import (
    ConfigError,
    Settings,
    load_settings,
    one_line,
    preset_names,
    validate_for_run,
)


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
    preset: str | None, config_path: str | None, seed: int | None, *, check_run: bool = True,
    **overrides: Any,
) -> Settings:
    """Settings from CLI values; ``overrides`` keys are 'section.field' (None = unset).

    With ``check_run`` (the default) the settings also pass
    :func:`~ekstretch.config.validate_for_run` (the P gain against the predicted instability
    gain for ``control.timing``). Any problem is a one-line usage error (exit code 2), raised
    before anything is opened."""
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
        s = load_settings(preset, config_path, nested)
        if check_run:
            validate_for_run(s)
    except ConfigError as exc:
        raise settings_refused(exc) from None
    return s


class SettingsRefused(click.ClickException):
    """Refused settings on the command line: one line ``Error: …`` on stderr (no usage text,
    no traceback when raised ``from None``), exit code 2 like any usage error."""

    exit_code = 2

    def __init__(self, message: str) -> None:
        super().__init__(one_line(message))


def settings_refused(exc: ConfigError) -> SettingsRefused:
    """The CLI error for a :class:`~ekstretch.config.ConfigError` (raise it ``from None``)."""
    return SettingsRefused(str(exc))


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
