"""The ``ekstretch`` command line."""

from __future__ import annotations

import importlib

import click

from ekstretch import __version__

COMMANDS = {
    "config": "config_show:config", "simulate": "simulate:simulate", "trap": "trap:trap",
    "sweep": "sweep:sweep", "stretch": "stretch:stretch", "sort": "sort:sort",
    "track": "track:track", "bench": "bench:bench", "calibrate": "calibrate:calibrate",
    "hardware": "hardware:hardware", "tune": "tune:tune", "analyze": "analyze:analyze",
    "report": "analyze:report", "view": "view:view", "classify": "classify:classify",
}
"""Command name → ``module:attribute`` under ``ekstretch.commands`` (imported when used, so a
refused option costs no import of numba, pandas or the dashboard)."""


class LazyGroup(click.Group):
    """A group whose commands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        """Every command name."""
        return list(COMMANDS) + sorted(super().list_commands(ctx))

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        """Import the command's module."""
        if name in COMMANDS:
            mod, attr = COMMANDS[name].split(":")
            return getattr(importlib.import_module(f"ekstretch.commands.{mod}"), attr)
        return super().get_command(ctx, name)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ekstretch")
def main() -> None:
    """ekstretch: automated electrokinetic trapping, stretching and sorting of single
    molecules, on a physics digital twin (default) or a real microscope."""
    from ekstretch.engine import signals

    # SIGTERM/SIGHUP/SIGQUIT (and SIGINT, even when started in the background) raise at any
    # stage — calibration, tuning, writing — so every ``finally`` puts the outputs at 0 V
    signals.install()


def run(argv: list[str] | None = None) -> None:
    """The ``ekstretch`` program: :func:`main`, with a termination signal ending the process
    with one line (outputs already at 0 V by then) and exit code 128 + the signal's number."""
    from ekstretch.engine.signals import Terminated

    try:
        main.main(args=argv, prog_name="ekstretch")
    except Terminated as exc:
        click.echo(f"ekstretch: {exc}; outputs at 0 V", err=True)
        raise SystemExit(128 + exc.signum) from None


if __name__ == "__main__":  # pragma: no cover
    run()
