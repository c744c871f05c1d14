"""The outward safety margin that covers floating-point error.

Bounds are computed in float64, and samples are evaluated in float64 too, so both carry
rounding error. A dot product of n terms computed in floating point is within
``gamma_n * sum |w_i x_i|`` of the exact one (``gamma_n = n u / (1 - n u)``, u the unit
roundoff). Summed over every operator and carried to the output through ``|W|`` (ReLU is
1-Lipschitz), these give ``E``: a bound on how far one computed pass can be from the exact
one. The backward (CROWN) pass sums products of the same magnitudes, so the margin added
outward to a bound is

    margin = 4 (depth + 1) * E  +  E_simplify

where ``E_simplify`` bounds the effect of the sound simplification (``simplify.py``).
The factor covers the witness forward pass, the bound computation, the ReLU chord
rounding and the subtraction of the clear-frame output in the deviation.

Two ways to get ``E``. :func:`forward_error_bound` assumes only that inputs lie in [0, 1]
and propagates all-ones magnitudes through ``|W|``: a priori, the same for every input, and
on wide trained networks large (1e-5 on the 168x56 students). :class:`RoundingModel` takes
the magnitudes the computation actually meets, the interval bounds of every block on that
piece (or the values of a forward pass at a point): the bound engine reports it per piece,
and the margin of a piece is the factor times the larger of its own ``E`` and that of the
forward passes at s = 0 and s = 1 of its pose (the deviation subtracts the first).
"""
from __future__ import annotations

import torch

from .compiled import CompiledNetwork


def forward_error_bound(compiled: CompiledNetwork, input_abs: float = 1.0) -> float:
    """E: a bound on |fl(f(x)) - f(x)| for every input with entries in [-input_abs, input_abs]."""
    u = torch.finfo(compiled.dtype).eps / 2
    h = torch.full((1,) + tuple(compiled.input_shape), float(input_abs),
                   device=compiled.device, dtype=compiled.dtype)
    err = torch.full_like(h, 4 * u * float(input_abs))  # the blend itself is rounded
    for k, block in enumerate(compiled.blocks):
        if k and not compiled.gaps[k - 1].relu:  # a smooth map: Lipschitz <= 1, rounded itself
            gap = compiled.gaps[k - 1]
            h = gap.magnitude(h)
            err = gap.layer.lipschitz * err + gap.rounding * u
        for op in block.ops:
            n = op.fan_in()
            gamma = n * u / (1 - n * u)
            err = op.apply_abs(err)
            z = op.apply_abs(h)
            h = z + op.abs_bias(z)
            err = err + gamma * h
    return float(err.abs().max())


MARGIN_RULE = "per piece, from its own rounding bound (bounds/margin.py)"  # for the records


def safety_factor(compiled: CompiledNetwork) -> float:
    """How many rounding-error bounds one margin spans: the witness forward pass, the bound
    computation, the ReLU chord rounding and the clear-frame subtraction, per block."""
    return 4.0 * (compiled.depth + 1)


def safety_margin(compiled: CompiledNetwork, simplify_error: float = 0.0) -> float:
    """The a-priori margin: valid for every input in [0, 1], however large its magnitudes."""
    return safety_factor(compiled) * forward_error_bound(compiled) + float(simplify_error)


class RoundingModel:
    """Rounding error of one computation, from the magnitudes it actually meets.

    ``forward_error_bound`` assumes nothing about the input and grows with ``|W|`` products
    of all-ones inputs; on the 168x56 students that is 1e-5, as large as the gap branch and
    bound aims for. The same argument with the computation's own magnitudes is far tighter.
    An operator ``z = W y + b`` summing ``n`` terms, evaluated on an input with ``|y| <= Y``,
    errs by at most ``gamma_n (|W| Y + |b|)`` per output; that error reaches the network's
    output through at most ``a_out = |W_L|^T ... |W_next|^T 1`` (ReLU slopes and relaxation
    slopes are in [0, 1]), so its share of the output error is

        gamma_n (a_out . (|W| Y + |b|)) = gamma_n (a_in . Y + a_out . |b|),  a_in = |W|^T a_out.

    The backward (CROWN) pass sums the same products: its coefficients on a layer are bounded
    by ``a`` of that layer and the values they multiply (relaxation intercepts, interval ends,
    the first block's centre and slope) by ``Y``. :meth:`error` adds these shares over every
    operator, given ``Y`` for every block's input; ``a`` is computed once per network.
    """

    def __init__(self, compiled: CompiledNetwork):
        self.u = torch.finfo(compiled.dtype).eps / 2
        a = torch.ones((1,) + tuple(compiled.blocks[-1].out_shape), dtype=compiled.dtype,
                       device=compiled.device)
        per_block = []
        for block in reversed(compiled.blocks):
            ops = []
            for op in reversed(block.ops):
                a_out = a
                a = op.abs_vjp(a_out)
                ops.append((op, a.reshape(-1), a_out.reshape(-1)))
            per_block.append(ops[::-1])
        self.ops = per_block[::-1]  # [block][op] -> (op, a_in, a_out), flattened
        self.bias_terms = [[self._gamma(op) * float(a_out.double().cpu() @ op.bias_vector(a_out.numel()).cpu())
                            for op, _, a_out in ops] for ops in self.ops]
        # a smooth map between blocks (tanh inside) is rounded itself: gap.rounding u per unit,
        # carried to the output through the next block's a_in
        self.gaps = compiled.gaps
        self.gap_terms = [0.0]
        for k in range(1, len(compiled.blocks)):
            gap = compiled.gaps[k - 1]
            if gap.relu:
                self.gap_terms.append(0.0)
                continue
            reach = self.ops[k][0][1] if self.ops[k] else torch.ones(compiled.blocks[k].size, dtype=compiled.dtype,
                                                                           device=compiled.device)
            self.gap_terms.append(gap.rounding * self.u * float(reach.double().sum()))

    def _gamma(self, op) -> float:
        n = op.fan_in()
        return n * self.u / (1 - n * self.u)

    def error(self, magnitudes) -> torch.Tensor:
        """(B,) bound on one computation's output error. ``magnitudes[k]`` bounds ``|y|`` of
        block k's input, (B, in_size_k) or a float (the same everywhere); block 0's input is
        the blended image, rounded itself by at most 4u times its magnitude."""
        total = None
        for k, (ops, biases) in enumerate(zip(self.ops, self.bias_terms)):
            Y = magnitudes[k]
            if k:  # block k's input is the gap's output (a sigmoid's is not bounded by |z|)
                Y = self.gaps[k - 1].magnitude(Y)
            if self.gap_terms[k]:
                total = self.gap_terms[k] if total is None else total + self.gap_terms[k]
            for j, ((op, a_in, _), bias) in enumerate(zip(ops, biases)):
                if isinstance(Y, (int, float)):
                    share = torch.tensor(float(Y) * float(a_in.sum()), dtype=a_in.dtype,
                                         device=a_in.device)
                else:
                    share = Y.reshape(Y.shape[0], -1) @ a_in
                term = self._gamma(op) * share + bias
                if k == 0 and j == 0:  # the blend clear + s (cond - clear) is rounded too
                    term = term + 4 * self.u * share
                total = term if total is None else total + term
                if j + 1 < len(ops):  # the next operator of the block sees |W| Y + |b|
                    Y = _abs_apply(op, Y, a_in)
        return total


def _abs_apply(op, Y, a_in):
    """|W| Y + |b| for an operator inside a block (a float Y stands for a constant map)."""
    if isinstance(Y, (int, float)):
        Y = torch.full((1,) + tuple(op.in_shape), float(Y), dtype=a_in.dtype, device=a_in.device)
    else:
        Y = Y.reshape((Y.shape[0],) + tuple(op.in_shape))
    z = op.apply_abs(Y)
    return z + op.abs_bias(z)


def rounding_model(compiled: CompiledNetwork) -> RoundingModel:
    """The network's :class:`RoundingModel`, computed once and kept on it."""
    model = compiled.__dict__.get("_rounding")
    if model is None:
        model = compiled.__dict__["_rounding"] = RoundingModel(compiled)
    return model


def point_error(compiled: CompiledNetwork, x: torch.Tensor) -> torch.Tensor:
    """(B,) bound on the rounding error of the forward pass at the points ``x`` (B, *input),
    from the magnitudes the pass meets."""
    mags = [x.abs()]
    with torch.no_grad():
        z = x
        for i, block in enumerate(compiled.blocks[:-1]):
            z = block.apply(compiled.act(i - 1, z) if i else z)
            mags.append(z.abs())
    return rounding_model(compiled).error(mags)
