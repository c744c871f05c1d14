"""The bounded max pooling, lowered exactly to window operators and ReLUs.

The engine bounds chains of affine blocks separated by ReLUs, so a max pool is rewritten as
such a chain computing the same function, with the identity

    max(a, b) = relu(a - b) + b.

The window's entries are paired in a tree: each level forms, per pair, the pre-activations
``a - b`` and ``b``, a ReLU follows, and the next level adds them back (``relu(b) = b``
because every value in the tree is nonnegative). An odd entry out goes through as
``relu(a) = a``. A k x k window takes ``ceil(log2 k^2)`` levels, so a 2 x 2 pool adds two
ReLU layers. Each level is one grouped convolution (one group per channel): the first
gathers the window with the pool's stride and padding, the others are 1 x 1 mixes.

The tree needs nonnegative inputs, which a pool right after a ReLU has. Other inputs:

* a pool followed by a ReLU is swapped with it first (``relu(max(x)) = max(relu(x))``);
* otherwise the tree carries ``b`` as ``relu(b) - relu(-b)``, which is exact for any sign,
  and a padded pool is refused (zero padding equals the pool's -inf padding only for
  nonnegative inputs).

Zero padding is exact for nonnegative inputs as long as every window holds at least one
real entry, which ``MaxPool2d`` checks (padding at most half the kernel).

What this costs in tightness: the line restriction (``exact.py``) is exact, since the
lowered chain is the same function; CROWN relaxes the tree's ReLUs like any other. The
carried ``relu(b)`` units are known to be nonnegative, and ``compiled.py`` marks every unit
that is a nonnegative combination of its block's (nonnegative) inputs so that the engine
raises their lower bounds to zero, which keeps those carries exact in the relaxation.
"""
from __future__ import annotations

import torch

from ..network.model import Conv2d, MaxPool2d, NetworkError
from .affine import BoundConv2d


def _tree(n: int, signed: bool):
    """The levels of a max over ``n`` values: per level (produce, combine), where
    ``produce`` (m_out, n_in) maps the level's values to its pre-activations and ``combine``
    (n_next, m_out) maps the ReLU outputs back to the next level's values."""
    levels = []
    while n > 1:
        rows, combine = [], []
        for i in range(0, n - 1, 2):
            a, b = [0.0] * n, [0.0] * n
            a[i], a[i + 1] = 1.0, -1.0
            b[i + 1] = 1.0
            first = len(rows)
            rows += [a, b]
            mix = {first: 1.0, first + 1: 1.0}
            if signed:
                rows.append([-v for v in b])
                mix[first + 2] = -1.0
            combine.append(mix)
        if n % 2:
            a = [0.0] * n
            a[n - 1] = 1.0
            first = len(rows)
            rows.append(a)
            mix = {first: 1.0}
            if signed:
                rows.append([-v for v in a])
                mix[first + 1] = -1.0
            combine.append(mix)
        produce = torch.tensor(rows, dtype=torch.float64)
        comb = torch.zeros(len(combine), len(rows), dtype=torch.float64)
        for r, mix in enumerate(combine):
            for j, v in mix.items():
                comb[r, j] = v
        levels.append((produce, comb))
        n = len(combine)
    return levels


def _grouped(weight_per_group: torch.Tensor, channels: int, kernel, stride, padding,
             in_shape, out_shape, device, dtype) -> BoundConv2d:
    """One grouped convolution: every channel applies ``weight_per_group`` (m, k_in, kh, kw)."""
    weight = weight_per_group.repeat(channels, 1, 1, 1).to(device=device, dtype=dtype)
    bias = torch.zeros(weight.shape[0], device=device, dtype=dtype)
    return BoundConv2d(Conv2d(weight, bias, stride, padding), in_shape, out_shape, groups=channels)


def lower(layer: MaxPool2d, in_shape, out_shape, nonneg: bool, device, dtype) -> list:
    """The stages of ``layer``: lists of bounded operators, a ReLU between consecutive ones.

    ``nonneg``: the pool's input is known to be nonnegative (it follows a ReLU). The first
    stage extends the current block, the last one starts the next block.
    """
    if not nonneg and any(layer.padding):
        raise NetworkError(
            f"MaxPool2d with padding {tuple(layer.padding)} on an input that can be negative "
            "is not supported by the bound engine (put it after a ReLU)"
        )
    c, h, w = in_shape
    _, ho, wo = out_shape
    kh, kw = layer.kernel
    levels = _tree(kh * kw, signed=not nonneg)
    if not levels:  # a 1 x 1 window: a strided selection
        gather = torch.ones(1, 1, 1, 1, dtype=torch.float64)
        return [[_grouped(gather, c, (1, 1), layer.stride, layer.padding, in_shape, out_shape,
                          device, dtype)]]
    produce, _ = levels[0]
    gather = produce.reshape(produce.shape[0], 1, kh, kw)  # taps in row-major window order
    shape = (c * produce.shape[0], ho, wo)
    stages = [[_grouped(gather, c, (kh, kw), layer.stride, layer.padding, in_shape, shape,
                        device, dtype)]]
    for k in range(1, len(levels) + 1):
        combine = levels[k - 1][1]
        mix = combine if k == len(levels) else levels[k][0] @ combine
        nxt = (c * mix.shape[0], ho, wo)
        stages.append([_grouped(mix.reshape(mix.shape[0], mix.shape[1], 1, 1), c, (1, 1), (1, 1),
                                (0, 0), shape, nxt, device, dtype)])
        shape = nxt
    return stages


def relu_first(layers: list) -> list:
    """``layers`` with every MaxPool2d that a ReLU follows, and that no ReLU precedes,
    swapped with that ReLU (the same function: max commutes with relu)."""
    from ..network.model import ReLU

    out = list(layers)
    for i in range(len(out) - 1):
        if isinstance(out[i], MaxPool2d) and isinstance(out[i + 1], ReLU) and not (
                i > 0 and isinstance(out[i - 1], ReLU)):
            out[i], out[i + 1] = out[i + 1], out[i]
    return out
