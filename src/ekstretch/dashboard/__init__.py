"""Live web dashboard of a running experiment, and a browser for recorded datasets.

* :class:`LiveHub` — hooks into the frame loop (``observer=`` of the protocols' run
  functions): live state for the page, controls applied by the loop thread.
* :class:`DashboardServer` — the local HTTP server and its static page (no CDN).
* :class:`DatasetViewer` — ``ekstretch view DIR``.
* :func:`dashboard_session` / :class:`DashboardOptions` — what the commands use.

See docs/dashboard.md.
"""

from ekstretch.dashboard.hub import ControlError, LiveHub
from ekstretch.dashboard.server import DashboardServer
from ekstretch.dashboard.session import DashboardOptions, dashboard_session
from ekstretch.dashboard.viewer import DatasetViewer

__all__ = ["ControlError", "DashboardOptions", "DashboardServer", "DatasetViewer", "LiveHub",
           "dashboard_session"]
