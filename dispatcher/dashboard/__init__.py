"""The live dispatcher dashboard: a web page over a site's bus (``pitdispatch dashboard``).

- :mod:`dispatcher.dashboard.state`: bus messages folded into a snapshot and a history;
- :mod:`dispatcher.dashboard.clearances`: what the snapshot says of the traffic desk's clearances;
- :mod:`dispatcher.dashboard.server`: the Starlette app, :class:`Dashboard`, :func:`run_dashboard`;
- :mod:`dispatcher.dashboard.terrain_view`: the map picture, following terrain updates.

The subcommand itself is in :mod:`dispatcher.cli` (which imports this package
inside its handler only, so ``plan`` never loads Starlette or uvicorn). See
docs/DASHBOARD.md.
"""

from dispatcher.dashboard.server import Dashboard, create_app, run_dashboard
from dispatcher.dashboard.state import DashboardState, TerrainInfo
from dispatcher.dashboard.terrain_view import TerrainView, render_terrain_png

__all__ = ["Dashboard", "DashboardState", "TerrainInfo", "TerrainView", "create_app",
           "render_terrain_png", "run_dashboard"]
