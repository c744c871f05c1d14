"""Sound simplification: drop units whose incoming weights are all negligible.

Trained students carry many dead filters (weights around 5e-40). Such a unit outputs
``relu(b + e)`` with ``|e| <= sum |w| |x|``; sensopt replaces it by the constant ``relu(b)``,
folds that constant into the next layer's bias, and removes the unit. The replacement
changes the network's output by at most ``E_simplify``, computed by propagating the
per-unit error through ``|W|`` (ReLU is 1-Lipschitz); the bound engine widens every bound by
it, so bounds stay sound for the original network.

Patterns handled: Conv2d-ReLU-Conv2d (the second without padding), Conv2d-ReLU-Flatten-
Linear, Linear-ReLU-Linear. Anything else is left as it is.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..network.model import Conv2d, Flatten, Linear, Network, ReLU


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
        if isinstance(layer, Conv2d):
            h = torch.nn.functional.conv2d(h, layer.weight.abs(), layer.bias.abs(),
                                           layer.stride, layer.padding)
        elif isinstance(layer, Linear):
            h = torch.nn.functional.linear(h, layer.weight.abs(), layer.bias.abs())
        else:
            h = layer.forward(h)
        out.append(h)
    return out


def _next_affine(layers, i):
    """Index of the affine layer fed by layer i's ReLU output, if a supported pattern."""
    if i + 2 >= len(layers) or not isinstance(layers[i + 1], ReLU):
        return None
    nxt = layers[i + 2]
    if isinstance(layers[i], Conv2d):
        if isinstance(nxt, Conv2d) and nxt.padding == (0, 0):
            return i + 2
        if isinstance(nxt, Flatten) and i + 3 < len(layers) and isinstance(layers[i + 3], Linear):
            return i + 3
        return None
    if isinstance(layers[i], Linear) and isinstance(nxt, Linear):
        return i + 2
    return None


def simplify(network: Network, threshold: float = 1e-30) -> Simplification:
    layers = list(network.layers)
    mags = _magnitudes(network)
    injected: dict[int, torch.Tensor] = {}  # layer index -> error added to its output
    removed: dict[int, int] = {}
    in_keep: dict[int, torch.Tensor] = {}  # layer index -> inputs it kept (channels or columns)
    for i, layer in enumerate(layers):
        if not isinstance(layer, (Conv2d, Linear)):
            continue
        j = _next_affine(layers, i)
        if j is None:
            continue
        w = layer.weight
        dead = w.flatten(1).abs().amax(dim=1) <= threshold
        if not dead.any() or dead.all():
            continue
        keep = ~dead
        # |pre-activation - bias| of each dead unit, worst over positions
        mag = mags[i] if i not in in_keep else mags[i][:, in_keep[i]]
        if isinstance(layer, Conv2d):
            e = torch.nn.functional.conv2d(mag, w[dead].abs(), None, layer.stride,
                                           layer.padding).amax(dim=(0, 2, 3))
        else:
            e = torch.nn.functional.linear(mag, w[dead].abs()).amax(dim=0)
        const = torch.relu(layer.bias[dead])
        nxt = layers[j]
        if isinstance(nxt, Conv2d):
            wd = nxt.weight[:, dead]
            bias = nxt.bias + (wd.sum(dim=(2, 3)) @ const)
            inj = (wd.abs().sum(dim=(2, 3)) @ e).reshape(-1, 1, 1)
            layers[j] = Conv2d(nxt.weight[:, keep].contiguous(), bias, nxt.stride, nxt.padding)
            in_keep[j] = keep
        else:
            if isinstance(layer, Conv2d):  # through Flatten: channel o owns a block of columns
                hw = network.shapes[i + 1][1] * network.shapes[i + 1][2]
                col_dead = dead.repeat_interleave(hw)
                const_cols = const.repeat_interleave(hw)
                e_cols = e.repeat_interleave(hw)
            else:
                col_dead, const_cols, e_cols = dead, const, e
            wd = nxt.weight[:, col_dead]
            bias = nxt.bias + wd @ const_cols
            inj = wd.abs() @ e_cols
            layers[j] = Linear(nxt.weight[:, ~col_dead].contiguous(), bias)
            in_keep[j] = ~col_dead
        injected[j] = injected.get(j, 0) + inj
        if i in injected:  # errors injected into units now removed are covered by their own e
            injected[i] = injected[i][keep]
        if isinstance(layer, Conv2d):
            layers[i] = Conv2d(w[keep].contiguous(), layer.bias[keep].contiguous(),
                               layer.stride, layer.padding)
        else:
            layers[i] = Linear(w[keep].contiguous(), layer.bias[keep].contiguous())
        removed[i] = int(dead.sum())
    simplified = Network(tuple(layers), network.input_shape, network.name)
    # propagate the injected errors to the output through |W|
    err = torch.zeros((1,) + simplified.input_shape, dtype=network.dtype, device=network.device)
    for k, layer in enumerate(simplified.layers):
        if isinstance(layer, Conv2d):
            err = torch.nn.functional.conv2d(err, layer.weight.abs(), None, layer.stride, layer.padding)
        elif isinstance(layer, Linear):
            err = torch.nn.functional.linear(err, layer.weight.abs())
        else:
            err = layer.forward(err)
        if k in injected:
            err = err + injected[k]
    return Simplification(simplified, float(err.abs().max()), removed)
