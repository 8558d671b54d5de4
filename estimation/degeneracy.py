"""Rank deficiency and prior-dominated directions (`factors.degeneracy`, re-exported).

The module lives in `factors` because factors' own estimation problems (`factors.adjust_corrections`,
`factors.resect_orbit`) report rank deficiency with it; imports run estimation -> factors.
"""

from factors.degeneracy import *  # noqa: F401,F403
from factors.degeneracy import __all__  # noqa: F401
