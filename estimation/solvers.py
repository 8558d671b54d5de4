"""Gauss-Newton on GTSAM graphs and marginal information (`factors.graph_solvers`, re-exported).

The module lives in `factors` because factors' own estimation problems (`factors.adjust_corrections`)
solve with it; imports run estimation -> factors.
"""

from factors.graph_solvers import *  # noqa: F401,F403
from factors.graph_solvers import __all__  # noqa: F401
