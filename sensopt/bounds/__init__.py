"""Sound bounds on a network over segments of its input space.

One module per idea: ``compiled.py`` splits a network into blocks of the affine operators
its layers lower to (``sensopt/network/ops.py``; each layer kind says how, a max pool as
affine operators and ReLUs computing the same function), ``relu.py`` is the bounded ReLU,
``first_relu.py`` relaxes the first ReLU of a piece only where it is unstable,
``crown.py`` propagates bounds (methods ``forward``, ``crown`` and ``alpha``, each never
looser than the one before, and ``fast`` between ``forward`` and ``crown``; the names are
``methods.py``'s), ``alpha.py`` optimises the output's lower ReLU slopes for ``alpha``,
``simplify.py`` drops dead units soundly, ``margin.py`` bounds floating-point error (per
piece, from the magnitudes it meets), ``exact.py`` is the exact line restriction and
``piecewise.py`` cuts [0, 1] into pieces and returns the record the criteria read.
``auto_lirpa.py`` is an optional back end (methods ``auto_lirpa_crown``,
``auto_lirpa_alpha``) that hands the same pieces to upstream auto_LiRPA, imported only when
chosen.

The engine sits above the network model and the disturbance family. Its public names are
re-exported here and imported on first use (``sensopt.bounds.bound_family``), so reading
the method names (``methods.py``) costs no torch import.
"""
from __future__ import annotations

from ..core.lazy import lazy_exports


_EXPORTS = {
    "METHODS": "methods", "ENGINE_METHODS": "methods", "propagate": "crown",
    "PieceSet": "piecewise", "PiecewiseBounds": "piecewise", "PreparedNetwork": "piecewise",
    "SegmentBounder": "piecewise", "bound_family": "piecewise", "uniform_edges": "piecewise",
    "compile_network": "compiled", "simplify": "simplify", "line_restriction": "exact",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


