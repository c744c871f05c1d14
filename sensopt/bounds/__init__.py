"""Sound bounds on a network over segments of its input space.

One module per idea: ``affine.py`` and ``relu.py`` are the bounded operators,
``maxpool.py`` rewrites max pooling as affine operators and ReLUs (the same function),
``first_relu.py`` relaxes the first ReLU of a piece only where it is unstable,
``compiled.py`` splits a network into blocks, ``crown.py`` propagates bounds (methods
``forward``, ``crown`` and ``alpha``, each never looser than the one before, and ``fast``
between ``forward`` and ``crown``),
``alpha.py`` optimises the output's lower ReLU slopes for ``alpha``, ``simplify.py`` drops
dead units soundly, ``margin.py`` bounds floating-point error (per piece, from the
magnitudes it meets) and ``piecewise.py`` cuts
[0, 1] into pieces and returns the record the criteria read. ``auto_lirpa.py`` is an
optional back end (methods ``auto_lirpa_crown``, ``auto_lirpa_alpha``) that hands the same
pieces to upstream auto_LiRPA, imported only when chosen.
"""
from .crown import METHODS, propagate
from .piecewise import (PieceSet, PiecewiseBounds, PreparedNetwork, SegmentBounder, bound_family,
                        uniform_edges)

__all__ = ["METHODS", "PieceSet", "PiecewiseBounds", "SegmentBounder", "PreparedNetwork", "bound_family", "propagate", "uniform_edges"]
