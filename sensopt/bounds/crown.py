"""Linear bound propagation on one-parameter input sets.

Every batch element b is a segment ``x_b(t) = centre_b + t * direction_b`` with t in
[-1, 1] (a piece [a, b] of a clear-to-condition family, reparametrised). Because the
input is one number, every linear bound is a pair (w, k) meaning ``w t + k``, and
concretising it over t is ``k +/- |w|``.

Two methods:

* ``forward``: linear bounds pushed forward layer by layer (centre/radius form through
  ``W`` and ``|W|``), the ReLUs relaxed with CROWN's triangle and adaptive lower slope.
  Costs about four forward passes per element.
* ``crown``: CROWN's backward propagation. Intermediate bounds of every layer are the
  intersection of the forward bounds and, for each neuron the forward bounds leave
  unstable, its backward (CROWN) bound; the output bound is the backward one intersected
  with the forward one. The first block is exact (the input is affine in t), and the second
  block's forward bounds equal CROWN's exactly when it is one operator, so backward passes
  start at block 3 (or at block 2 when that block chains several operators).

Both return, for every element, an interval on the output and linear lower/upper bounds
in t, each sound for t in [-1, 1] (before the floating-point margin, which the caller adds).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .compiled import CompiledNetwork
from .relu import ReluRelaxation, relax_step

METHODS = ("crown", "forward")


@dataclass
class BatchBounds:
    lo: torch.Tensor  # (B,)
    hi: torch.Tensor  # (B,)
    lo_w: torch.Tensor  # lower linear bound lo_w t + lo_k
    lo_k: torch.Tensor
    hi_w: torch.Tensor
    hi_k: torch.Tensor
    stats: dict = field(default_factory=dict)


def _flat(x):
    return x.reshape(x.shape[0], -1)


class _Engine:
    def __init__(self, net: CompiledNetwork, K1, W1, max_elems: int):
        self.net = net
        self.max_elems = max_elems
        self.K1, self.W1 = K1, W1  # exact first block: z1(t) = K1 + t W1
        self.relax: list[ReluRelaxation] = []

    def backward_bounds(self, k: int, rows: torch.Tensor, units: torch.Tensor, sign: torch.Tensor):
        """Upper bounds (w, k) in t of sign * z_k[unit] for batch rows, by CROWN."""
        if all(b.spatial for b in self.net.blocks[1: k + 1]) and len(self.net.blocks[0].out_shape) == 3:
            return self._backward_windowed(k, rows, units, sign)
        return self._backward_dense(k, rows, units, sign)

    def _backward_windowed(self, k, rows, units, sign):
        """Rows that start at a convolution: coefficients stay inside the receptive field.

        Rows are grouped by output position; every tensor of the backward pass is cropped to
        the window that position reaches in each layer, which is the same algebra as the
        dense pass on a fraction of the entries.
        """
        net = self.net
        block = net.blocks[k]
        C, H, W = block.out_shape
        out_w = torch.empty(rows.shape[0], dtype=net.dtype, device=net.device)
        out_k = torch.empty_like(out_w)
        pos = units % (H * W)
        order = torch.argsort(pos, stable=True)
        uniq, counts = torch.unique_consecutive(pos[order], return_counts=True)
        B = self.K1.shape[0]
        views = [(self.relax[i], net.blocks[i].out_shape) for i in range(k)]
        K1 = self.K1.reshape((B,) + net.blocks[0].out_shape)
        W1 = self.W1.reshape((B,) + net.blocks[0].out_shape)
        start = 0
        for p, n in zip(uniq.tolist(), counts.tolist()):
            group = order[start:start + n]
            start += n
            y, x = divmod(p, W)
            chunk = max(1, self.max_elems // max(net.blocks[0].size // 8, 1))
            for s0 in range(0, n, chunk):
                g = group[s0:s0 + chunk]
                r, ch, sg = rows[g], units[g] // (H * W), sign[g]
                lam = torch.zeros(r.shape[0], C, 1, 1, dtype=net.dtype, device=net.device)
                lam[torch.arange(r.shape[0], device=net.device), ch, 0, 0] = sg
                lam, win, const = block.backward_window(lam, (y, y + 1, x, x + 1))
                for i in range(k - 1, -1, -1):
                    relax, shape = views[i]
                    a, b, c, d = win
                    lam, c_relu = relax_step(lam, *(t[r] for t in _crop(relax, shape, win)))
                    const = const + c_relu
                    if i == 0:
                        out_k[g] = const + (lam * K1[r, :, a:b, c:d]).sum(dim=(1, 2, 3))
                        out_w[g] = (lam * W1[r, :, a:b, c:d]).sum(dim=(1, 2, 3))
                    else:
                        lam, win, cst = net.blocks[i].backward_window(lam, win)
                        const = const + cst
        return out_w, out_k

    def _backward_dense(self, k, rows, units, sign):
        net = self.net
        block = net.blocks[k]
        widest = max(b.size for b in net.blocks[: k + 1])
        chunk = max(1, self.max_elems // max(widest, 1))
        out_w = torch.empty(rows.shape[0], dtype=net.dtype, device=net.device)
        out_k = torch.empty_like(out_w)
        for start in range(0, rows.shape[0], chunk):
            sl = slice(start, start + chunk)
            r, j, sg = rows[sl], units[sl], sign[sl]
            lam = torch.zeros(r.shape[0], block.size, dtype=net.dtype, device=net.device)
            lam[torch.arange(r.shape[0], device=net.device), j] = sg
            lam, const = block.backward(lam.reshape((r.shape[0],) + block.out_shape))
            for i in range(k - 1, -1, -1):
                lam, c = self.relax[i].backward(_flat(lam), r)
                const = const + c
                if i == 0:
                    out_k[sl] = const + (lam * self.K1[r]).sum(dim=1)
                    out_w[sl] = (lam * self.W1[r]).sum(dim=1)
                else:
                    prev = net.blocks[i]
                    lam, c = prev.backward(lam.reshape((r.shape[0],) + prev.out_shape))
                    const = const + c
        return out_w, out_k


def _crop(relax: ReluRelaxation, shape, win):
    """The relaxation's slopes and intercepts on a window of a (C, H, W) map, all batch rows."""
    a, b, c, d = win
    B = relax.upper_slope.shape[0]
    return tuple(t.reshape((B,) + tuple(shape))[:, :, a:b, c:d]
                 for t in (relax.upper_slope, relax.lower_slope, relax.upper_icpt))


def first_block(net: CompiledNetwork, centre: torch.Tensor, direction: torch.Tensor):
    """The exact first block on segments: z1(t) = K1 + t W1, both flattened (B, n1)."""
    first = net.blocks[0]
    return _flat(first.apply(centre)), _flat(first.apply_linear(direction))


def propagate(net: CompiledNetwork, centre: torch.Tensor | None = None,
              direction: torch.Tensor | None = None, method: str = "crown",
              max_elems: int = 1 << 22, first=None) -> BatchBounds:
    """Bound the output of ``net`` on segments centre + t*direction, t in [-1, 1].

    ``first`` may give the first block's (K1, W1) directly instead of centre and direction:
    it is affine, so a caller bounding many pieces of one segment computes it once per pose.
    """
    if method not in METHODS:
        raise ValueError(f"unknown bound method {method!r}; choose one of {', '.join(METHODS)}")
    K1, W1 = first if first is not None else first_block(net, centre, direction)
    eng = _Engine(net, K1, W1, max_elems)
    B = K1.shape[0]
    K = net.depth
    stats = {"unstable": [], "backward_rows": []}
    lo_w = up_w = eng.W1
    lo_k = up_k = eng.K1
    l = lo_k - lo_w.abs()
    u = up_k + up_w.abs()
    if K == 1:  # affine network: exact
        w, k = lo_w[:, 0], lo_k[:, 0]
        return BatchBounds(k - w.abs(), k + w.abs(), w, k, w, k, stats)
    for idx in range(1, K):
        relax = ReluRelaxation.from_bounds(l, u)
        eng.relax.append(relax)
        stats["unstable"].append(int(relax.unstable.sum()))
        lo_w, lo_k, up_w, up_k = relax.forward_forms(lo_w, lo_k, up_w, up_k)
        block = net.blocks[idx]
        shape = (B,) + block.in_shape
        mw, mk = (up_w + lo_w) / 2, (up_k + lo_k) / 2
        rw, rk = (up_w - lo_w) / 2, (up_k - lo_k) / 2
        cw = _flat(block.apply_linear(mw.reshape(shape)))
        ck = _flat(block.apply(mk.reshape(shape)))
        aw = _flat(block.apply_abs(rw.reshape(shape)))
        ak = _flat(block.apply_abs(rk.reshape(shape)))
        lo_w, lo_k, up_w, up_k = cw - aw, ck - ak, cw + aw, ck + ak
        l = lo_k - lo_w.abs()
        u = up_k + up_w.abs()
        last = idx == K - 1
        # block 2's forward bounds equal CROWN's only when it is a single operator:
        # a chain (pool then linear, two linears) composes |W2||W1| instead of |W2 W1|
        if method == "crown" and (idx >= 2 or last or block.chained):
            if last:
                rows = torch.arange(B, device=net.device)
                units = torch.zeros(B, dtype=torch.long, device=net.device)
            else:
                rows, units = torch.nonzero((l < 0) & (u > 0), as_tuple=True)
            n = rows.shape[0]
            stats["backward_rows"].append(2 * n)
            if n:
                rr = torch.cat([rows, rows])
                uu = torch.cat([units, units])
                sg = torch.cat([torch.ones(n, dtype=net.dtype, device=net.device),
                                -torch.ones(n, dtype=net.dtype, device=net.device)])
                bw, bk = eng.backward_bounds(idx, rr, uu, sg)
                ub = bk[:n] + bw[:n].abs()
                lb = -(bk[n:] + bw[n:].abs())
                if last:
                    # the backward linear bounds are the ones reported; intervals intersect
                    hi = torch.minimum(u[:, 0], ub)
                    lo = torch.maximum(l[:, 0], lb)
                    return BatchBounds(lo, torch.maximum(hi, lo), -bw[n:], -bk[n:],
                                       bw[:n], bk[:n], stats)
                u[rows, units] = torch.minimum(u[rows, units], ub)
                l[rows, units] = torch.maximum(l[rows, units], lb)
                u = torch.maximum(u, l)  # rounding can cross them by an ulp
        elif last:
            return BatchBounds(l[:, 0], u[:, 0], lo_w[:, 0], lo_k[:, 0], up_w[:, 0], up_k[:, 0], stats)
    raise AssertionError("unreachable: the loop returns at the last block")
