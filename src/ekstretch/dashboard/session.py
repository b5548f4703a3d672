"""Starting the dashboard around an experiment command's run (``--dashboard``)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import click

DEFAULT_PORT = 8765


@dataclass(frozen=True)
class DashboardOptions:
    """The shared ``--dashboard/--host/--port/--realtime`` options of experiment commands.

    Attributes:
        enabled: serve the live dashboard during the run.
        host: address to listen on (loopback by default; elsewhere controls need the token).
        port: TCP port (0: a free one, printed).
        realtime: pace the twin to wall time (no effect on hardware, which is real time).
    """

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    realtime: bool = False


@contextmanager
def dashboard_session(options: DashboardOptions | None, title: str, instrument: Any = None,
                      speed: float = 1.0) -> Iterator[Any]:
    """Serve the live dashboard for the run inside the ``with`` block.

    Yields the run's :class:`~ekstretch.dashboard.hub.LiveHub`, or None without
    ``--dashboard``. The command passes the hub to the engine as one of its sinks and
    connects it once the engine exists::

        with dashboard_session(dashboard, f"trap {name}", ins) as hub:
            engine = RunEngine(..., sinks=[writer, *([hub] if hub else [])])
            if hub is not None:
                hub.bind(engine)
            result = engine.run(machine, start_doc)

    With ``--realtime`` the instrument's camera is paced to wall time first. The server runs
    in its own process; the URL (and, off loopback, the token) is printed on stderr, so
    ``--json`` output stays clean. On leaving, open pages get a final message and the server
    stops.
    """
    if options is None:
        yield None
        return
    if options.realtime and instrument is not None:
        from ekstretch.dashboard.pacing import pace_instrument

        if not pace_instrument(instrument, speed):
            click.echo("note: --realtime has no effect: this backend runs on wall time",
                       err=True)
    if not options.enabled:
        yield None
        return
    from ekstretch.dashboard.hub import LiveHub
    from ekstretch.dashboard.server import DashboardServer

    hub = LiveHub(title)
    try:
        server = DashboardServer(hub, host=options.host, port=options.port).start()
    except OSError as exc:
        raise click.ClickException(f"--dashboard: {exc} (choose another --port, or 0 for a "
                                   "free one)") from None
    click.echo(f"dashboard: {server.url}", err=True)
    if server.token_required:
        click.echo(f"dashboard: bound to {options.host} (not loopback): reads and controls "
                   f"need the token {server.token}", err=True)
    try:
        yield hub
    finally:
        if not hub.finished:
            hub.finish(hub.stop_reason or "ended")
        server.close(linger_s=1.0)
