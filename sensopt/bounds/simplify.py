"""Sound simplification: drop units whose incoming weights are all negligible.

Trained students carry many dead filters (weights around 5e-40). Such a unit outputs
``relu(b + e)`` with ``|e| <= sum |w| |x|``; sensopt replaces it by the constant ``relu(b)``,
folds that constant into the next layer's bias, and removes the unit. The replacement
changes the network's output by at most ``E_simplify``, computed by propagating the
per-unit error through ``|W|`` (ReLU is 1-Lipschitz); the bound engine widens every bound by
it, so bounds stay sound for the original network.

Patterns handled: Conv2d-ReLU-Conv2d (the second without padding), Conv2d-ReLU-Flatten-
Linear, Linear-ReLU-Linear. Anything else is left as it is. The layers say what they can do
(``prunable``, ``dead_outputs``, ``dead_reach``, ``keep_outputs``, ``absorb_inputs``,
``expand_units``, ``magnitude``, ``abs_apply``: ``sensopt/network/layers/base.py``).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..network.layers import ReLU
from ..network.model import Network


@dataclass(frozen=True)
class Simplification:
    network: Network
    error: float  # bound on |f_original(x) - f_simplified(x)| for x in [0,1]^n
    removed: dict  # layer index -> number of units removed

    @property
    def removed_total(self) -> int:
        return sum(self.removed.values())


def _magnitudes(network: Network) -> list:
    """|h| bounds of every layer's input for inputs in [0,1] (per-sample tensors)."""
    h = torch.ones((1,) + network.input_shape, dtype=network.dtype, device=network.device)
    out = [h]
    for layer in network.layers:
        h = layer.magnitude(h)
        out.append(h)
    return out


def _next_affine(layers, i):
    """(index of the layer fed by layer i's ReLU output, the reshape between them or None),
    when the pattern is one the simplification handles: a prunable layer, a ReLU, at most
    one reshape that maps units through (Flatten of a (C, H, W) map), a prunable layer."""
    if not layers[i].prunable or i + 2 >= len(layers) or not isinstance(layers[i + 1], ReLU):
        return None
    j, through = i + 2, None
    if layers[j].reshape_only:
        through, j = layers[j], j + 1
        if j >= len(layers):
            return None
    return (j, through) if layers[j].prunable else None


def simplify(network: Network, threshold: float = 1e-30) -> Simplification:
    layers = list(network.layers)
    mags = _magnitudes(network)
    injected: dict[int, torch.Tensor] = {}  # layer index -> error added to its output
    removed: dict[int, int] = {}
    in_keep: dict[int, torch.Tensor] = {}  # layer index -> inputs it kept (channels or columns)
    for i, layer in enumerate(layers):
        found = _next_affine(layers, i)
        if found is None:
            continue
        j, through = found
        dead = layer.dead_outputs(threshold)
        if not dead.any() or dead.all():
            continue
        keep = ~dead
        # |pre-activation - bias| of each dead unit, worst over positions
        mag = mags[i] if i not in in_keep else mags[i][:, in_keep[i]]
        e = layer.dead_reach(mag, dead)
        const = torch.relu(layer.bias[dead])
        unit_dead, unit_const, unit_e = dead, const, e
        if through is not None:  # a reshape between: per channel -> per column
            shape = network.shapes[i + 1]
            unit_dead = through.expand_units(dead, shape)
            if unit_dead is None:
                continue
            unit_const = through.expand_units(const, shape)
            unit_e = through.expand_units(e, shape)
        absorbed = layers[j].absorb_inputs(unit_dead, unit_const, unit_e)
        if absorbed is None:
            continue
        layers[j], inj, in_keep[j] = absorbed
        injected[j] = injected.get(j, 0) + inj
        if i in injected:  # errors injected into units now removed are covered by their own e
            injected[i] = injected[i][keep]
        layers[i] = layer.keep_outputs(keep)
        removed[i] = int(dead.sum())
    simplified = Network(tuple(layers), network.input_shape, network.name)
    # propagate the injected errors to the output through |W|
    err = torch.zeros((1,) + simplified.input_shape, dtype=network.dtype, device=network.device)
    for k, layer in enumerate(simplified.layers):
        err = layer.abs_apply(err)
        if k in injected:
            err = err + injected[k]
    return Simplification(simplified, float(err.abs().max()), removed)
