"""The outward safety margin that covers floating-point error.

Bounds are computed in float64, and samples are evaluated in float64 too, so both carry
rounding error. A dot product of n terms computed in floating point is within
``gamma_n * sum |w_i x_i|`` of the exact one (``gamma_n = n u / (1 - n u)``, u the unit
roundoff). Propagating magnitude bounds ``|W| |h| + |b|`` from inputs in [0,1] through the
network, and rounding errors through ``|W|`` (ReLU is 1-Lipschitz), gives ``E``: a bound on
how far one computed forward pass can be from the exact one. The backward (CROWN) pass
sums products of the same magnitudes, so the margin added outward to every bound is

    margin = 4 (depth + 1) * E  +  E_simplify

where ``E_simplify`` bounds the effect of the sound simplification (``simplify.py``).
The factor covers the witness forward pass, the bound computation, the ReLU chord
rounding and the subtraction of the clear-frame output in the deviation.
"""
from __future__ import annotations

import torch

from .compiled import CompiledNetwork


def _abs_bias(op, like):
    b = getattr(op, "bias", None)
    if b is None:
        return 0.0
    b = b.abs()
    if like.dim() == 4:
        return b.reshape(1, -1, 1, 1)
    return b


def forward_error_bound(compiled: CompiledNetwork, input_abs: float = 1.0) -> float:
    """E: a bound on |fl(f(x)) - f(x)| for every input with entries in [-input_abs, input_abs]."""
    u = torch.finfo(compiled.dtype).eps / 2
    h = torch.full((1,) + tuple(compiled.input_shape), float(input_abs),
                   device=compiled.device, dtype=compiled.dtype)
    err = torch.full_like(h, 4 * u * float(input_abs))  # the blend itself is rounded
    for block in compiled.blocks:
        for op in block.ops:
            n = op.fan_in()
            gamma = n * u / (1 - n * u)
            err = op.apply_abs(err)
            z = op.apply_abs(h)
            h = z + _abs_bias(op, z)
            err = err + gamma * h
    return float(err.abs().max())


def safety_margin(compiled: CompiledNetwork, simplify_error: float = 0.0) -> float:
    return 4.0 * (compiled.depth + 1) * forward_error_bound(compiled) + float(simplify_error)
