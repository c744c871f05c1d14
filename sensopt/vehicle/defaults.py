"""The nominal vehicle, lane and horizon: the seed paper's Tesla Model 3 at 20 mph.

The one place these numbers are written. The tolerance inputs, the world's vehicle, the
vehicle presets and the command line's help all read them from here.
"""
from __future__ import annotations

WHEELBASE_M = 3.005  # Tesla Model 3
VEHICLE_WIDTH_M = 2.164  # mirrors included
DELTA_MAX_DEG = 70.0  # the steering command is a fraction of this limit
LANE_WIDTH_M = 3.5
SPEED_MS = 8.9408  # 20 mph
T_CL_S = 1.85  # the seed paper's fitted closed-loop horizon

#: the tolerance models of sensopt.vehicle (tol from the linear, kinematic or dynamic bicycle)
TOLERANCE_MODELS = ("linear", "kinematic", "dynamic")

__all__ = ["DELTA_MAX_DEG", "LANE_WIDTH_M", "SPEED_MS", "TOLERANCE_MODELS", "T_CL_S", "VEHICLE_WIDTH_M",
           "WHEELBASE_M"]
