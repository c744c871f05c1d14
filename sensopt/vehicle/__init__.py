"""Vehicles and tolerance models: how large a sustained steering bias the lane absorbs.

The foundation of the certifier's physics (imports nothing of sensopt but the core):

``record.py``: the one :class:`Vehicle` record (geometry, steering limit, single-track
dynamics where known, sources) and :class:`ToleranceInputs`, the vehicle's geometry in a
lane at a speed over a horizon (the same field names), both checked against one set of
physical ranges. ``presets.py``: the presets ``tesla_model_3`` (the seed paper's car,
:data:`NOMINAL`), ``compact_car`` (VW Golf Mk7), ``suv`` (Cadillac SRX, Althoff & Dolan's
dynamics) and ``delivery_van`` (Ford Transit L2, half laden), each number with its source
or marked an estimate with how it was made. ``inputs.py``: the linear tolerance (the seed
paper's Eq. 7) and the criterion's window. ``bicycle.py``: the kinematic and single-track
bicycle, written once for numpy and CasADi (the simulator's plant, the nonlinear check and
the models use it).

``models.py``: tol (network units) and its CasADi-AD gradient under the ``linear`` (the seed
paper's closed form), ``kinematic`` (nonlinear kinematic bicycle, root-found) and
``dynamic`` (linear-tyre single-track model, integrated and root-found) models, with
``tolerance_grid`` for vectorised sweeps and ``horizon_for`` / ``speed_for`` to invert tol
for T_cl or speed; imported (with CasADi) on first use of one of its names, so the records
stay light to import. docs/vehicles.md describes both.
"""
from .inputs import MIN_POSE_SPACING_M, linear_tolerance, window_poses
from .presets import NOMINAL, PRESETS, get_vehicle
from .record import (DYNAMICS, GEOMETRY, RANGES, ToleranceError, ToleranceInputs, Vehicle, VehicleError,
                     check_inputs, check_range)

#: the tolerance models' names, imported from models.py (and CasADi) on first use, so the
#: records below them (tolerance inputs, the nominal vehicle) stay light to import
_MODELS = ("DYNAMIC_PARAMETERS", "MODELS", "PARAMETERS", "GridResult", "TolResult", "horizon_for",
           "speed_for", "tolerance", "tolerance_grid")


def __getattr__(name):
    if name in _MODELS:
        from . import models

        return getattr(models, name)
    raise AttributeError(f"module 'sensopt.vehicle' has no attribute {name!r}")


__all__ = ["DYNAMICS", "DYNAMIC_PARAMETERS", "GEOMETRY", "GridResult", "MIN_POSE_SPACING_M", "MODELS", "NOMINAL",
           "PARAMETERS", "PRESETS", "RANGES", "TolResult", "ToleranceError", "ToleranceInputs", "Vehicle",
           "VehicleError", "check_inputs", "check_range", "get_vehicle", "horizon_for", "linear_tolerance",
           "speed_for", "tolerance", "tolerance_grid", "window_poses"]
