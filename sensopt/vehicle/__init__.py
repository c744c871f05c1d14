"""Vehicles and tolerance models: how large a sustained steering bias the lane absorbs.

``presets.py``: ``Vehicle`` records (geometry, steering limit, single-track dynamics), each
number with its source or marked an estimate with how it was made; presets
``tesla_model_3`` (the seed paper's car), ``compact_car`` (VW Golf Mk7), ``suv`` (Cadillac
SRX, Althoff & Dolan's dynamics) and ``delivery_van`` (Ford Transit L2, half laden).

``models.py``: tol (network units) and its CasADi-AD gradient under the ``linear`` (the seed
paper's closed form), ``kinematic`` (nonlinear kinematic bicycle, root-found) and
``dynamic`` (linear-tyre single-track model, integrated and root-found) models, with
``tolerance_grid`` for vectorised sweeps and ``horizon_for`` / ``speed_for`` to invert tol
for T_cl or speed. docs/vehicles.md describes both.
"""
from .presets import PRESETS, Vehicle, get_vehicle

#: the tolerance models' names, imported from models.py (and CasADi) on first use, so the
#: records below them (tolerance inputs, the nominal vehicle) stay light to import
_MODELS = ("DYNAMIC_PARAMETERS", "MODELS", "PARAMETERS", "GridResult", "TolResult", "horizon_for",
           "speed_for", "tolerance", "tolerance_grid")


def __getattr__(name):
    if name in _MODELS:
        from . import models

        return getattr(models, name)
    raise AttributeError(f"module 'sensopt.vehicle' has no attribute {name!r}")

__all__ = ["DYNAMIC_PARAMETERS", "GridResult", "MODELS", "PARAMETERS", "PRESETS", "TolResult",
           "Vehicle", "get_vehicle", "horizon_for", "speed_for", "tolerance", "tolerance_grid"]
