"""Bounds carried through the network's output map (tanh, sigmoid, atan: ``layers/activation.py``).

A network may end in ``y = scale * g(z) + shift`` with ``g`` increasing and ``g'`` falling
with |z| on either side of 0. The engine bounds the network before the map, ``z``, and this
module carries those bounds through it:

* the box: ``g`` is increasing, so ``z in [lo, hi]`` gives ``g(z) in [g(lo), g(hi)]``;
* the linear forms in s: with ``z(s) >= L(s)`` on a piece and ``L`` ranging over [p, q]
  there, ``g(z(s)) >= g(L(s)) >= g(p) + m (L(s) - p)`` where ``m`` is at most ``g'`` on
  [p, q] (the mean value theorem; ``L(s) - p >= 0``), and likewise
  ``g(z(s)) <= g(U(s)) <= g(q') + m' (U(s) - q')`` from the upper form ``U`` over [p', q'].
  ``m`` is ``g'`` at the end of [p, q] farther from 0, taken a little low;
* a negative scale swaps the two sides.

Every value computed here is widened outward by 64 units in the last place of the
magnitudes involved: ``g`` is evaluated in float64 to within a few, and so is the witness's
own forward pass through the map. Soundness is tested with random networks and pieces
(``tests/test_activations.py``).
"""
from __future__ import annotations

import numpy as np
import torch

from ..network.model import Network

_SLACK = 64 * 2.0 ** -53


def split_output(network: Network):
    """(the network before its output maps, the maps in order): the maps are the trailing
    output maps (``OutputMap``: after the last layer that is not a map or a reshape); the
    reshapes among them stay with the network before. A map inside the network is a gap of
    the engine (``compiled.Gap``)."""
    layers = list(network.layers)
    end = len(layers)
    while end and (getattr(layers[end - 1], "output_only", False) or layers[end - 1].reshape_only):
        end -= 1
    maps = [layer for layer in layers[end:] if getattr(layer, "output_only", False)]
    if not maps:
        return network, ()
    pre = layers[:end] + [layer for layer in layers[end:] if not getattr(layer, "output_only", False)]
    return Network(tuple(pre), network.input_shape, network.name), tuple(maps)


def _box_slack(layer) -> float:
    """The outward widening of a box through ``layer``: 64 ulp of the output's magnitude."""
    return _SLACK * (abs(layer.scale) * layer.g_sup + abs(layer.shift) + 1.0)


def _g(layer, z: np.ndarray) -> np.ndarray:
    return layer.g(torch.as_tensor(z, dtype=torch.float64)).numpy()


def _through_one(layer, lo, hi, lin_lo, lin_hi, a, b):
    lin_lo, lin_hi = np.asarray(lin_lo, dtype=np.float64), np.asarray(lin_hi, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        g_lo, g_hi = _g(layer, lo), _g(layer, hi)

        def form(lin, low: bool):
            at_a, at_b = lin[:, 0] * a + lin[:, 1], lin[:, 0] * b + lin[:, 1]
            p, q = np.minimum(at_a, at_b), np.maximum(at_a, at_b)
            m = layer.min_slope(torch.as_tensor(p), torch.as_tensor(q)).numpy()
            anchor = p if low else q
            g_anchor = _g(layer, anchor)
            slope, icpt = m * lin[:, 0], m * (lin[:, 1] - anchor) + g_anchor
            size = np.abs(g_anchor) + np.abs(m * anchor) + np.abs(m * lin[:, 1]) + np.abs(slope) + 1.0
            return slope, icpt, size

        lo_s, lo_i, lo_size = form(lin_lo, True)
        hi_s, hi_i, hi_size = form(lin_hi, False)
    sc, sh = layer.scale, layer.shift
    box = _box_slack(layer)
    if sc > 0:
        new_lo, new_hi = sc * g_lo + sh, sc * g_hi + sh
        f_lo = (sc * lo_s, sc * lo_i + sh, lo_size)
        f_hi = (sc * hi_s, sc * hi_i + sh, hi_size)
    else:
        new_lo, new_hi = sc * g_hi + sh, sc * g_lo + sh
        f_lo = (sc * hi_s, sc * hi_i + sh, hi_size)
        f_hi = (sc * lo_s, sc * lo_i + sh, lo_size)
    slack_lo = _SLACK * (abs(sc) * f_lo[2] + abs(sh))
    slack_hi = _SLACK * (abs(sc) * f_hi[2] + abs(sh))
    lo_box, hi_box = new_lo - box, new_hi + box
    out_lo = np.stack([f_lo[0], f_lo[1] - slack_lo], axis=-1)
    out_hi = np.stack([f_hi[0], f_hi[1] + slack_hi], axis=-1)
    for lin, box_end in ((out_lo, lo_box), (out_hi, hi_box)):  # a form that overflowed: the box
        bad = ~np.isfinite(lin).all(axis=-1)
        lin[bad, 0] = 0.0
        lin[bad, 1] = box_end[bad]
    return lo_box, hi_box, out_lo, out_hi


def through(maps, out: dict, a, b) -> dict:
    """``SegmentBounder.bound``'s output (lo, hi, lin_lo, lin_hi: bounds on the network before
    ``maps`` on the pieces [a, b], margin included) carried through ``maps``."""
    if not maps:
        return out
    lo, hi, lin_lo, lin_hi = out["lo"], out["hi"], out["lin_lo"], out["lin_hi"]
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    for layer in maps:
        lo, hi, lin_lo, lin_hi = _through_one(layer, lo, hi, lin_lo, lin_hi, a, b)
    return {"lo": lo, "hi": hi, "lin_lo": lin_lo, "lin_hi": lin_hi}


def margin_through(maps, margin: float) -> float:
    """A margin on the value before ``maps`` as it is after them (for the records)."""
    for layer in maps:
        margin = layer.lipschitz * abs(layer.scale) * margin + _box_slack(layer)
    return margin


def apply_maps(maps, y: torch.Tensor) -> torch.Tensor:
    """The maps applied to the values ``y`` of the network before them."""
    for layer in maps:
        y = layer.forward(y)
    return y


__all__ = ["apply_maps", "margin_through", "split_output", "through"]
