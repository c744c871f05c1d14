"""Sensitivity of the verdicts: T_cl windows, sweeps over the tolerance inputs and what-if,
from certified bounds."""
