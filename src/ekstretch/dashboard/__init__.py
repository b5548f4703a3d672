"""Live web dashboard of a running experiment, and a browser for recorded datasets.

* :class:`LiveHub` — a run-engine sink (``"dashboard"``, not critical) that turns the run's
  documents into updates for the web server, and sends controls through
  ``engine.request(action, value)``.
* :class:`DashboardServer` — the web server (Starlette on uvicorn; for a live run in its own
  process) and its static page (no CDN).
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
