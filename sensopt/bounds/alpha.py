"""Optimised lower ReLU slopes for the output's backward pass (alpha-CROWN style).

CROWN's adaptive lower slope (1 if u > -l else 0) is a rule of thumb: every slope in
[0, 1] gives a sound lower relaxation ``alpha * z <= relu(z)`` of an unstable neuron, and
which one gives the tightest output bound depends on the rest of the network. Here the
lower slopes of every unstable neuron of every ReLU are free parameters of the output's
backward pass, one set per batch element and per side (the upper output bound and the
lower one want different slopes), and projected gradient descent (Adam, then a clamp to
[0, 1]) minimises the concretised bound ``k + |w|`` of ``sign * f``.

Why this stays sound and exact about rounding:

* the intermediate bounds, and so the unstable set, the chords and the validity range of
  every relaxation, are ``crown``'s; only lower slopes of unstable neurons move, and
  :meth:`~relu.ReluRelaxation.lower_rows` clamps them into [0, 1];
* the reported bound is recomputed from the best slopes seen, without autograd, by the
  same float64 backward pass ``crown`` uses, so the margin (``margin.py``) covers its
  rounding the same way: it bounds the pass through the magnitudes of the slopes, which
  are at most 1 whichever they are (as the chords already are);
* the starting point is ``crown``'s own slopes, and the result is taken only where it is
  tighter than ``crown``'s backward bound, so ``alpha`` is never looser than ``crown``.

Every batch element's objective depends on its own slopes only, and Adam's update is
elementwise, so optimising a batch is optimising each element alone: results do not
depend on batching (up to the rounding of batched kernels). The optimiser's two choices,
a step's slopes over the best seen and the optimised bound over ``crown``'s, take the new one
only when it is smaller by more than :data:`TIE` (relative): on a flat optimum two slope
sets give the same bound to rounding, and without the margin the rounding of one batch
composition or another picked a different one (the same bound, other linear functions).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

#: an improvement smaller than TIE x (1 + |bound|) is rounding, not an improvement
TIE = 1e-12


def _smaller(new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """Where ``new`` is below ``old`` by more than rounding (:data:`TIE`)."""
    return new < old - TIE * (1.0 + old.abs())


class _Transposed(torch.autograd.Function):
    """``op.vjp(lam)`` whose derivative is ``op.apply_linear``: the adjoint of a transposed
    linear operator is the operator itself. Autograd's own derivative of the float64
    transposed convolution on CPU is about 100x slower than the convolution, which made
    it most of the optimiser's time."""

    @staticmethod
    def forward(ctx, lam, op):
        ctx.op = op
        return op.vjp(lam)

    @staticmethod
    def backward(ctx, grad):
        return ctx.op.apply_linear(grad), None


def _vjp(op, lam):
    return _Transposed.apply(lam, op)


@dataclass(frozen=True)
class AlphaOptions:
    """The optimiser: ``steps`` Adam steps of size ``lr`` (slopes live in [0, 1])."""

    steps: int = 20
    lr: float = 0.2

    def __post_init__(self):
        if int(self.steps) != self.steps or self.steps < 0:
            raise ValueError(f"alpha steps must be a non-negative integer, got {self.steps!r}")
        if not self.lr > 0:
            raise ValueError(f"alpha learning rate must be positive, got {self.lr!r}")


def optimise_output(engine, k: int, sign: torch.Tensor, bw: torch.Tensor, bk: torch.Tensor,
                    end: torch.Tensor, options: AlphaOptions | None = None,
                    stats: dict | None = None):
    """Tighter upper bounds (w, k) of sign * z_k, the output, for rows [0..B) twice.

    ``sign`` (2B,) is +1 for the first B rows (the upper bound of f) and -1 for the other B
    (the upper bound of -f); ``bw, bk`` are ``crown``'s backward bounds for those rows and
    ``end`` the lower-slope choice that gave them (``_Engine.output_bounds``), which is
    where the optimisation starts. Returns, per row, the optimised bound where its value
    ``k + |w|`` on [-1, 1] is smaller than ``crown``'s, ``crown``'s elsewhere.
    """
    opts = options or AlphaOptions()
    B = sign.shape[0] // 2
    dev = sign.device
    rows = torch.cat([torch.arange(B, device=dev), torch.arange(B, device=dev)])
    relax = engine.relax[:k]
    movable = torch.zeros(rows.shape[0], dtype=torch.bool, device=dev)
    for x in relax:  # a row without an unstable neuron is exact already
        movable |= x.unstable[rows].any(dim=1)
    todo = torch.nonzero(movable, as_tuple=True)[0]
    if stats is not None:
        stats["alpha_rows"] = [int(todo.shape[0])]
    out_w, out_k = bw.clone(), bk.clone()
    if todo.shape[0] == 0 or opts.steps == 0:
        return out_w, out_k
    chunk = engine.dense_rows(k)
    for start in range(0, todo.shape[0], chunk):
        sel = todo[start:start + chunk]
        w, kk = _optimise_chunk(engine, k, rows[sel], sign[sel], end[sel],
                                bk[sel] + bw[sel].abs(), opts)
        better = _smaller(kk + w.abs(), out_k[sel] + out_w[sel].abs())
        out_w[sel] = torch.where(better, w, out_w[sel])
        out_k[sel] = torch.where(better, kk, out_k[sel])
    return out_w, out_k


def _optimise_chunk(engine, k, r, sg, end, start_value, opts: AlphaOptions):
    """Optimise the slopes of the rows r from ``crown``'s (``end``); return their bound at
    the best slopes seen."""
    relax = engine.relax[:k]
    units = torch.zeros_like(r)
    # one parameter tensor per ReLU that has an unstable neuron in these rows
    params = [s.clone().requires_grad_(True) if x.unstable[r].any() else None
              for x, s in zip(relax, engine.end_slopes(k, r, end))]
    free = [p for p in params if p is not None]
    best = [None if p is None else p.detach().clone() for p in params]
    best_value = start_value.clone()
    opt = torch.optim.Adam(free, lr=opts.lr)

    def slopes(ps):
        return [None if p is None else x.lower_rows(p, r) for x, p in zip(relax, ps)]

    with torch.enable_grad():
        for _ in range(opts.steps):
            w, kk = engine.dense_chunk(k, r, units, sg, slopes(params), vjp=_vjp)
            value = kk + w.abs()
            improved = _smaller(value.detach(), best_value)
            best_value = torch.where(improved, value.detach(), best_value)
            for b, p in zip(best, params):
                if p is not None:
                    b[improved] = p.detach()[improved]
            opt.zero_grad(set_to_none=True)
            value.sum().backward()
            opt.step()
            with torch.no_grad():
                for p in free:
                    p.clamp_(0.0, 1.0)
    with torch.no_grad():  # the reported bound: plain float64, from the best slopes seen
        return engine.dense_chunk(k, r, units, sg, slopes(best))
