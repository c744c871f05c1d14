"""Sensitivity of the verdicts to the tolerance's inputs (T_cl, speed, lane, vehicle), from
certified bounds alone, without certifying again.

``cases.py``: :class:`CaseBounds`, one case's bounds (a view of a result's typed records,
or a CSV row), the readers and the verdict at any tol; ``scan.py``: the tolerance as a
function of one input and its threshold crossings (Brent's method, scipy's); ``window.py``:
the T_cl window and each case's flip horizons; ``sweep.py``: tol and every verdict on a
grid of inputs (CSV, figure); ``whatif.py``: the verdicts under changed inputs, a baseline
and alternatives side by side (:func:`compare`).
docs/sensitivity.md describes them.
"""
from .cases import (UNDEFINED, CaseBounds, SensitivityError, case_bounds, expected_verdict, read_cases, read_source,
                    verdict_at, verdicts_at)
from .scan import SCAN_POINTS, T_MAX, T_MIN, tol_function, tol_of_param, tol_of_tcl
from .sweep import INVALID, MAX_SWEEP_POINTS, SweepResult, check_plot, plot_sweep, require_sweep, sweep, sweep_figure
from .whatif import SPEED_RANGE, CaseRow, Change, Column, Comparison, WhatIfCase, WhatIfResult, compare, whatif
from .window import FlipHorizons, WindowEnd, WindowResult, flip_horizons, tcl_window

__all__ = ["INVALID", "MAX_SWEEP_POINTS", "SCAN_POINTS", "SPEED_RANGE", "T_MAX", "T_MIN", "UNDEFINED",
           "CaseBounds", "CaseRow", "Change", "Column", "Comparison", "FlipHorizons", "SensitivityError",
           "SweepResult", "WhatIfCase", "WhatIfResult", "WindowEnd", "WindowResult", "case_bounds",
           "check_plot", "compare", "expected_verdict", "flip_horizons", "plot_sweep", "read_cases", "read_source",
           "require_sweep", "sweep", "sweep_figure", "tcl_window", "tol_function", "tol_of_param", "tol_of_tcl",
           "verdict_at", "verdicts_at", "whatif"]
