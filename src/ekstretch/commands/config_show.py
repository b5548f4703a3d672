"""``ekstretch config show``."""

from __future__ import annotations

import json

import click

from ekstretch.commands.common import build_settings, settings_options


@click.group()
def config() -> None:
    """Inspect settings."""


@config.command("show")
@settings_options
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of TOML-like text.")
def show(preset: str | None, config_path: str | None, seed: int | None, as_json: bool) -> None:
    """Print the effective settings (defaults ← preset ← --config file)."""
    s = build_settings(preset, config_path, seed)
    data = s.model_dump(mode="json")
    if as_json:
        click.echo(json.dumps(data, indent=2))
        return
    _print_toml(data)


def _print_toml(data: dict, prefix: str = "") -> None:
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    if scalars:
        if prefix:
            click.echo(f"[{prefix}]")
        for k, v in scalars.items():
            if v is None:
                click.echo(f"# {k}: unset (automatic)")
            else:
                click.echo(f"{k} = {_toml_value(v)}")
        click.echo("")
    for k, v in tables.items():
        _print_toml(v, f"{prefix}.{k}" if prefix else k)


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)
