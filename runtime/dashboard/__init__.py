"""The live dashboard: a cell (or a factory of cells) in a browser, with controls and metrics.

`serve(bus, cell, host, port)` runs it from an open bus session without blocking (the
daemon does this for `shopfloor run --http`); `shopfloor dashboard` opens its own session
and calls the same. The dashboard is a bus client like the CLI: it never imports the
execution layer.
"""

from runtime.dashboard.server import DashboardServer, serve

__all__ = ["DashboardServer", "serve"]
