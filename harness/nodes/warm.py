"""What both nodes load before their clocks start, besides their own paths: the trace's step row
(risk figures, compiled kernels) and that row's text as the run files write it
(harness/rundir.py `csv_lines`: a compiled kernel too, first called at the run files' first write,
10-15 ms to load from numba's cache, inside a live sample where the warm-up left it out)."""

import numpy as np

from harness.rundir import csv_lines
from lkfmu.trace import STEP_COLUMNS, Trace


def warm_trace(scenario, state) -> None:
    """Record a step row of `state` in a trace of `scenario` of its own and format it as the run
    files do (nothing is written)."""
    row = Trace(scenario).record_step(0.0, 0, state, 0.0, 0.0)
    csv_lines(np.array([[float(row[name]) for name in STEP_COLUMNS]]))
