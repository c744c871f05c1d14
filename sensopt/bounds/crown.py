"""Linear bound propagation on one-parameter input sets.

Every batch element b is a segment ``x_b(t) = centre_b + t * direction_b`` with t in
[-1, 1] (a piece [a, b] of a clear-to-condition family, reparametrised). Because the
input is one number, every linear bound is a pair (w, k) meaning ``w t + k``, and
concretising it over t is ``k +/- |w|``.

Three methods, each never looser than the one before it:

* ``forward``: linear bounds pushed forward layer by layer (centre/radius form through
  ``W`` and ``|W|``), the ReLUs relaxed with CROWN's triangle and adaptive lower slope.
  Costs about four forward passes per element.
* ``crown``: CROWN's backward propagation. Intermediate bounds of every layer are the
  intersection of two forward chains and, for each neuron they leave unstable, its
  backward (CROWN) bound; the output bound is the backward one intersected with both
  forward ones. The two chains are the one fed by these tightened bounds and the pure
  ``forward`` chain, run alongside with its own relaxations from its own bounds: tighter
  bounds can flip an adaptive lower slope for the worse, so the fed chain alone does not
  dominate the pure one, and without the pure chain ``crown`` could end looser than
  ``forward``. The first block is exact (the input is affine in t), and the second block's
  forward bounds equal CROWN's exactly when it is one operator, so backward passes start
  at block 3 (or at block 2 when that block chains several operators). The output's
  backward pass runs twice, with the adaptive lower slopes and with the slopes exact at
  the end of the piece where that bound is attained (``_Engine.output_bounds``), and
  keeps the tighter per element.
* ``alpha``: ``crown``, then the lower slopes of the output's backward pass optimised
  per element (``alpha.py``), intersected with ``crown``'s output.

And one between ``forward`` and ``crown``, for networks too wide for ``crown``'s
intermediate backward passes (on the 168x56 students these cost about 50 forward
passes' worth):

* ``fast``: the ``forward`` chain's intermediate bounds and relaxations, and ``crown``'s
  two backward passes from the output only, intersected with the forward output bound.
  Never looser than ``forward``; about forward's cost.

``forward``, ``fast`` and ``crown`` relax the first ReLU only where it is unstable when
block 1 is one Conv2d or Linear (``first_relu.py``): the same bounds, to rounding, for a
fraction of the arithmetic; every backward pass, crown's windowed intermediate ones too,
ends at block 1 without its transposed operator. ``alpha`` keeps the dense pass (its slope
optimisation moves the first ReLU's lower slopes too).

All return, for every element, an interval on the output and linear lower/upper bounds
in t, each sound for t in [-1, 1] (before the floating-point margin, which the caller adds).
A reported linear bound is the backward one unless a forward form is at least as tight at
both ends of [-1, 1], hence on all of it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .alpha import optimise_output
from .compiled import CompiledNetwork
from .first_relu import FirstRelu, sparse_operator
from .margin import rounding_model
from .methods import ENGINE_METHODS
from .relu import ReluRelaxation
from .windows import backward_batched


@dataclass
class BatchBounds:
    lo: torch.Tensor  # (B,)
    hi: torch.Tensor  # (B,)
    lo_w: torch.Tensor  # lower linear bound lo_w t + lo_k
    lo_k: torch.Tensor
    hi_w: torch.Tensor
    hi_k: torch.Tensor
    stats: dict = field(default_factory=dict)
    rounding: torch.Tensor | None = None  # (B,) rounding error bound, before margin.SAFETY


def _flat(x):
    return x.reshape(x.shape[0], -1)


class _Engine:
    def __init__(self, net: CompiledNetwork, K1, W1, max_elems: int, first: FirstRelu | None = None):
        self.net = net
        self.max_elems = max_elems
        self.K1, self.W1 = K1, W1  # exact first block: z1(t) = K1 + t W1
        self.first = first  # the first ReLU relaxed sparsely (first_relu.py), or None
        self.relax: list[ReluRelaxation | None] = []  # None for the first ReLU when sparse
        self._ends = None  # z_i at t = -1 and t = +1, see end_values

    def backward_bounds(self, k: int, rows: torch.Tensor, units: torch.Tensor, sign: torch.Tensor):
        """Upper bounds (w, k) in t of sign * z_k[unit] for batch rows, by CROWN."""
        if all(b.spatial for b in self.net.blocks[1: k + 1]) and len(self.net.blocks[0].out_shape) == 3:
            return backward_batched(self, k, rows, units, sign)  # inside the receptive fields
        return self._backward_dense(k, rows, units, sign)

    def dense_chunk(self, k, r, j, sg, lower=None, vjp=None, end=None):
        """Upper bounds (w, k) of sg * z_k[j] for batch rows r, one chunk, dense tensors.

        ``lower``, if given, holds for every ReLU i < k the lower slopes (len(r), n_i) to use
        instead of the relaxation's own (None keeps them for that ReLU). ``vjp(op, lam)``,
        if given, applies each transposed operator instead of ``op.vjp`` (``alpha`` passes
        one with a cheap derivative); the values are the same. With the first ReLU sparse,
        the pass ends at block 1 (``FirstRelu.close``, which takes ``end`` for its slopes).
        """
        net = self.net
        block = net.blocks[k]
        lam = torch.zeros(r.shape[0], block.size, dtype=net.dtype, device=net.device)
        lam[torch.arange(r.shape[0], device=net.device), j] = sg
        const = torch.zeros(r.shape[0], dtype=net.dtype, device=net.device)
        i = k
        while True:  # lam: coefficients on z_i
            if i == 0:
                return (lam * self.W1[r]).sum(dim=1), const + (lam * self.K1[r]).sum(dim=1)
            if i == 1 and self.first is not None:
                w, c = self.first.close(_flat(lam), r, end)
                return w, const + c
            prev = net.blocks[i]
            lam, c = _block_backward(prev, lam.reshape((r.shape[0],) + prev.out_shape), vjp)
            const = const + c
            lam, c = self.relax[i - 1].backward(_flat(lam), r, None if lower is None else lower[i - 1])
            const = const + c
            i -= 1

    def dense_rows(self, k) -> int:
        """How many rows one dense chunk of a backward pass from block k may hold."""
        start = 1 if self.first is not None else 0  # a sparse first ReLU never holds block 0
        widest = max(b.size for b in self.net.blocks[start: k + 1])
        return max(1, self.max_elems // max(widest, 1))

    def _backward_dense(self, k, rows, units, sign, end=None):
        """Chunked :meth:`dense_chunk`; ``end`` (R,), if given, picks every row's lower
        slopes as :meth:`end_slopes` does."""
        chunk = self.dense_rows(k)
        out_w = torch.empty(rows.shape[0], dtype=self.net.dtype, device=self.net.device)
        out_k = torch.empty_like(out_w)
        for start in range(0, rows.shape[0], chunk):
            sl = slice(start, start + chunk)
            lower = None if end is None else self.end_slopes(k, rows[sl], end[sl])
            out_w[sl], out_k[sl] = self.dense_chunk(k, rows[sl], units[sl], sign[sl], lower,
                                                    end=None if end is None else end[sl])
        return out_w, out_k

    def end_values(self, k):
        """z_i at t = -1 and at t = +1 for every block i < k, (B, n_i) each: plain forward
        passes at the two ends of the segment (computed once, then kept)."""
        if self._ends is None or len(self._ends[0]) < k:
            net, B = self.net, self.K1.shape[0]
            self._ends = []
            for side, t in enumerate((-1.0, 1.0)):
                z = self.K1 + t * self.W1
                zs = [z]
                rest = net.blocks[1:k]
                if self.first is not None and k > 1:
                    z = self.first.ends[side]
                    zs.append(z)
                    rest = net.blocks[2:k]
                for j, block in enumerate(rest, start=len(zs)):
                    z = _flat(block.apply(net.act(j - 1, z).reshape((B,) + block.in_shape)))
                    zs.append(z)
                self._ends.append(zs)
        return self._ends

    def end_slopes(self, k, r, end):
        """Lower slopes (len(r), n_i) for every ReLU i < k: where ``end`` is -1 or +1, the slope
        exact at that end of the segment (1 if the neuron is active there, else 0); where it
        is 0, the relaxation's own. Every one is in {0, 1}, so every one is sound."""
        minus, plus = self.end_values(k)
        out = []
        for i, (relax, zm, zp) in enumerate(zip(self.relax[:k], minus, plus)):
            if relax is None:  # the sparse first ReLU takes the end itself (FirstRelu.close)
                out.append(None)
                continue
            if not self.net.gaps[i].relu:  # a smooth map's slopes are its relaxation's, fixed
                out.append(relax.lower_slope[r])
                continue
            exact = torch.where((end > 0)[:, None], zp[r] > 0, zm[r] > 0).to(zm.dtype)
            out.append(torch.where((end == 0)[:, None], relax.lower_slope[r],
                                   relax.lower_rows(exact, r)))
        return out

    def output_bounds(self, k, sign):
        """Upper bounds (w, k) of sign * f for rows [0..B) twice (sign +1 then -1), and for
        every row the lower-slope choice that gave it (``end``, as in :meth:`end_slopes`).

        Two passes, the tighter kept per row: CROWN's adaptive slopes, then the slopes exact
        at the end of [-1, 1] where that first bound is attained (t = sign of its w). The
        input is one number, so a linear bound's worst point is an end of the piece, and
        there every unstable neuron has a plain value; a lower slope of 1 where it is active
        and 0 where it is not makes the lower relaxation exact at that point. The adaptive
        rule looks only at [l, u] and, on trained students, loses to this one on most
        pieces; neither dominates, hence both.
        """
        B = self.K1.shape[0]
        dev = self.K1.device
        rows = torch.cat([torch.arange(B, device=dev), torch.arange(B, device=dev)])
        units = torch.zeros_like(rows)
        w, c = self._backward_dense(k, rows, units, sign)
        end = torch.where(w >= 0, 1, -1)
        w2, c2 = self._backward_dense(k, rows, units, sign, end)
        better = c2 + w2.abs() < c + w.abs()
        return (torch.where(better, w2, w), torch.where(better, c2, c),
                torch.where(better, end, torch.zeros_like(end)))


def _block_backward(block, lam, vjp=None):
    """``block.backward(lam)``, with the transposed operators applied by ``vjp`` if given."""
    if vjp is None:
        return block.backward(lam)
    const = lam.new_zeros(lam.shape[0])
    for op in reversed(block.ops):
        const = const + op.bias_dot(lam)
        lam = vjp(op, lam)
    return lam, const


def first_block(net: CompiledNetwork, centre: torch.Tensor, direction: torch.Tensor):
    """The exact first block on segments: z1(t) = K1 + t W1, both flattened (B, n1)."""
    first = net.blocks[0]
    return _flat(first.apply(centre)), _flat(first.apply_linear(direction))


@dataclass
class _Chain:
    """Forward linear forms of one block's output: lo_w t + lo_k <= z <= up_w t + up_k."""

    lo_w: torch.Tensor
    lo_k: torch.Tensor
    up_w: torch.Tensor
    up_k: torch.Tensor

    def interval(self):
        """(l, u) on [-1, 1]; fresh tensors, so the caller may tighten them in place."""
        return self.lo_k - self.lo_w.abs(), self.up_k + self.up_w.abs()

    def step(self, relax: ReluRelaxation, block) -> "_Chain":
        """Through the ReLU (relaxed by ``relax``) and the next block, in centre/radius form."""
        lo_w, lo_k, up_w, up_k = relax.forward_forms(self.lo_w, self.lo_k, self.up_w, self.up_k)
        shape = (lo_w.shape[0],) + block.in_shape
        mw, mk = (up_w + lo_w) / 2, (up_k + lo_k) / 2
        rw, rk = (up_w - lo_w) / 2, (up_k - lo_k) / 2
        cw = _flat(block.apply_linear(mw.reshape(shape)))
        ck = _flat(block.apply(mk.reshape(shape)))
        aw = _flat(block.apply_abs(rw.reshape(shape)))
        ak = _flat(block.apply_abs(rk.reshape(shape)))
        return _Chain(cw - aw, ck - ak, cw + aw, ck + ak)


def _tighter_linear(w, k, w2, k2, sign: float):
    """Per element, (w2, k2) where it is at least as tight as (w, k) at t = -1 and t = 1.

    Both are sound bounds on [-1, 1] (upper ones for sign +1, lower ones for -1); a linear
    form that is no worse at both ends is no worse anywhere between them.
    """
    better = (sign * (k2 - w2) <= sign * (k - w)) & (sign * (k2 + w2) <= sign * (k + w))
    return torch.where(better, w2, w), torch.where(better, k2, k)


def _floor(block, l, u):
    """(l, u) with the lower bounds of ``block``'s known-nonnegative outputs raised to 0."""
    if block.nonneg is None:
        return l, u
    l = torch.where(block.nonneg, l.clamp(min=0), l)
    return l, torch.maximum(u, l)


def _mag(l, u):
    """Largest magnitude of a value in [l, u], elementwise."""
    return torch.maximum(l.abs(), u.abs())


def _output(l, u, lw, lk, uw, uk, forms, stats, rounding) -> BatchBounds:
    """The output's bounds: the interval (l, u) and linear bounds (lw, lk), (uw, uk), each
    replaced by a forward form in ``forms`` (output-sized chains) that is tighter at both
    ends of [-1, 1]."""
    for chain in forms:
        lw, lk = _tighter_linear(lw, lk, chain.lo_w[:, 0], chain.lo_k[:, 0], -1.0)
        uw, uk = _tighter_linear(uw, uk, chain.up_w[:, 0], chain.up_k[:, 0], 1.0)
    return BatchBounds(l, torch.maximum(u, l), lw, lk, uw, uk, stats, rounding)


def propagate(net: CompiledNetwork, centre: torch.Tensor | None = None,
              direction: torch.Tensor | None = None, method: str = "crown",
              max_elems: int = 1 << 22, first=None, alpha_options=None,
              input_abs: float = 1.0) -> BatchBounds:
    """Bound the output of ``net`` on segments centre + t*direction, t in [-1, 1].

    ``first`` may give the first block's (K1, W1) directly instead of centre and direction:
    it is affine, so a caller bounding many pieces of one segment computes it once per pose.
    ``alpha_options`` (:class:`alpha.AlphaOptions`) tunes the ``alpha`` method's optimiser.
    ``input_abs`` bounds the input's entries in magnitude (1 for images in [0, 1]); with the
    magnitudes of every block met on the way it gives ``rounding`` (``margin.RoundingModel``).
    """
    if method not in ENGINE_METHODS:  # auto_LiRPA's methods run through SegmentBounder
        raise ValueError(f"propagate runs the engine's methods ({', '.join(ENGINE_METHODS)}), "
                         f"not {method!r}; bound_family and SegmentBounder run every method")
    K1, W1 = first if first is not None else first_block(net, centre, direction)
    B = K1.shape[0]
    K = net.depth
    stats = {"unstable": [], "backward_rows": []}
    model = rounding_model(net)
    if K == 1:  # affine network: exact
        w, k = W1[:, 0], K1[:, 0]
        return BatchBounds(k - w.abs(), k + w.abs(), w, k, w, k, stats,
                           model.error([float(input_abs)]).expand(B))
    aw = W1.abs()
    l, u = K1 - aw, K1 + aw  # block 0 is exact: these are its interval bounds
    mags = [float(input_abs), K1.abs() + aw]  # |input| of every block, for the rounding error
    del aw
    sparse = None
    if method in ("forward", "fast", "crown") and net.gaps[0].relu:
        op = sparse_operator(net.blocks[1])
        sparse = None if op is None else FirstRelu(op, K1, W1, l, u, max_elems)
    eng = _Engine(net, K1, W1, max_elems, sparse)
    chain = pure = _Chain(W1, K1, W1, K1)
    shared = True  # the pure forward chain is the fed one until a backward bound tightens l, u
    for idx in range(1, K):
        block = net.blocks[idx]
        l, u = _floor(net.blocks[idx - 1], l, u)
        if idx == 1 and sparse is not None:
            eng.relax.append(None)  # every backward pass ends at block 1 (FirstRelu.close)
            stats["unstable"].append(sparse.unstable)
            chain = _Chain(*sparse.chain)
        else:
            relax = net.gaps[idx - 1].relax(l, u)
            eng.relax.append(relax)
            stats["unstable"].append(int(relax.unstable.sum()))
            chain = chain.step(relax, block)
        l, u = chain.interval()
        last = idx == K - 1
        if shared:
            pure = chain
            y = None if last else _mag(l, u)
        else:
            pure = pure.step(net.gaps[idx - 1].relax(*_floor(net.blocks[idx - 1], *pure.interval())), block)
            lf, uf = pure.interval()
            y = None if last else torch.maximum(_mag(l, u), _mag(lf, uf))
            l, u = torch.maximum(l, lf), torch.minimum(u, uf)
            u = torch.maximum(u, l)  # rounding can cross them by an ulp
        if last:
            rounding = model.error(mags)
        else:
            mags.append(y)
        if method == "forward":
            if last:
                return BatchBounds(l[:, 0], u[:, 0], chain.lo_w[:, 0], chain.lo_k[:, 0],
                                   chain.up_w[:, 0], chain.up_k[:, 0], stats, rounding)
            continue
        # block 2's forward bounds equal CROWN's only when it is a single operator:
        # a chain (pool then linear, two linears) composes |W2||W1| instead of |W2 W1|
        if not (idx >= 2 or last or block.chained):
            continue
        if method == "fast" and not last:  # intermediate bounds stay the forward chain's
            continue
        if last:
            rows = torch.arange(B, device=net.device)
            units = torch.zeros(B, dtype=torch.long, device=net.device)
        elif net.gaps[idx].relu:
            rows, units = torch.nonzero((l < 0) & (u > 0), as_tuple=True)
        else:  # a smooth map's relaxation is as tight as [l, u] on every unit
            rows, units = torch.nonzero(u > l, as_tuple=True)
        n = rows.shape[0]
        stats["backward_rows"].append((4 if last else 2) * n)  # the output gets two passes
        if n == 0:
            continue
        rr, uu = torch.cat([rows, rows]), torch.cat([units, units])
        sg = torch.cat([torch.ones(n, dtype=net.dtype, device=net.device),
                        -torch.ones(n, dtype=net.dtype, device=net.device)])
        if last:  # both output rows of every element, lower slopes picked per row
            bw, bk, end = eng.output_bounds(idx, sg)
        else:
            bw, bk = eng.backward_bounds(idx, rr, uu, sg)
        ub, lb = bk[:n] + bw[:n].abs(), -(bk[n:] + bw[n:].abs())
        if last:
            lo, hi = torch.maximum(l[:, 0], lb), torch.minimum(u[:, 0], ub)
            if method == "alpha":
                bw, bk = optimise_output(eng, idx, sg, bw, bk, end, alpha_options, stats)
                lo = torch.maximum(lo, -(bk[n:] + bw[n:].abs()))
                hi = torch.minimum(hi, bk[:n] + bw[:n].abs())
            # the backward linear bounds are reported unless a forward one is tighter
            forms = [chain] if shared else [chain, pure]
            return _output(lo, hi, -bw[n:], -bk[n:], bw[:n], bk[:n], forms, stats, rounding)
        old_u, old_l = u[rows, units], l[rows, units]
        u[rows, units] = torch.minimum(old_u, ub)
        l[rows, units] = torch.maximum(old_l, lb)
        u = torch.maximum(u, l)  # rounding can cross them by an ulp
        shared = shared and not bool(((ub < old_u) | (lb > old_l)).any())
    raise AssertionError("unreachable: the loop returns at the last block")
