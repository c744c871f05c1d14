"""The first ReLU on a segment, relaxed only where it is unstable.

On a piece the first block is exact, ``z_0(t) = K1 + t W1``, so every neuron of the first
ReLU is either stable on the whole piece (its relaxation is the ReLU itself) or crosses
zero inside it; on the 168x56 students about 0.2% of them cross on a sixteenth of [0, 1].
Block 1 (one Conv2d or Linear, ``z_1 = W h_0 + b``) then splits into an exact part over the
stable neurons and a sparse part over the unstable ones:

    z_1 = W (m * z_0) + b  +  W r_0,     m = 1 where z_0 >= 0 on the piece, else 0,

with ``r_0`` the relaxed ReLU of the unstable neurons only. The exact part is two dense
passes per piece, ``G_K = W (m * K1) + b`` and ``G_W = W (m * W1)``; everything about the
unstable neurons goes through the operator's ``scatter`` and ``gather`` on those entries.

The backward (CROWN) pass ends here without the transposed operator: for coefficients
``lam`` on ``z_1``, ``lam . W (m * z_0) = lam . (G_K + t G_W)``, and only the unstable
entries of ``W^T lam`` are needed for their relaxation. This is the same bound as the dense
pass (the same relaxation, the same algebra, summed in another order), for about a fifth of
the arithmetic on the students: the dense pass spends most of its time in block 1.
"""
from __future__ import annotations

import torch

from ..network.ops import BoundConv2d, BoundLinear


def sparse_operator(block):
    """Block 1's one Conv2d or Linear (Flatten aside), or None when it has another form."""
    ops = [op for op in block.ops if not op.reshape_only]
    if len(ops) != 1:
        return None
    op = ops[0]
    if isinstance(op, BoundConv2d) and op.groups == 1 and block.ops[0] is op:
        return op
    if isinstance(op, BoundLinear):
        return op
    return None


class FirstRelu:
    """Block 1's forward forms and the end of backward passes, for one batch of pieces."""

    def __init__(self, op, K1, W1, l, u, max_elems: int):
        """``l``, ``u``: K1 -/+ |W1|, the first block's exact interval bounds on the piece."""
        self.op, self.max_elems = op, max_elems
        B = K1.shape[0]
        active = (l >= 0).to(K1.dtype)
        shape = (B,) + tuple(op.in_shape)
        self.GK = op.apply((active * K1).reshape(shape)).reshape(B, -1)
        self.GW = op.apply_linear((active * W1).reshape(shape)).reshape(B, -1)
        rows, index = torch.nonzero((l < 0) & (u > 0), as_tuple=True)
        self.rows, self.index = rows, index  # the unstable entries, sorted by row
        self.counts = torch.bincount(rows, minlength=B)
        k, w = K1[rows, index], W1[rows, index]
        lo, up = l[rows, index], u[rows, index]
        self.k, self.w = k, w
        self.chord = up / (up - lo)
        self.icpt = -self.chord * lo
        self.lower = (up > -lo).to(K1.dtype)  # CROWN's adaptive slope
        # forms of relu(z_0) on the unstable entries: lower, upper; centre and radius
        lo_w, lo_k = self.lower * w, self.lower * k
        up_w, up_k = self.chord * w, self.chord * k + self.icpt
        vals = torch.stack([(up_w + lo_w) / 2, (up_k + lo_k) / 2,
                            torch.relu(k - w), torch.relu(k + w)], dim=1)
        rads = torch.stack([(up_w - lo_w) / 2, (up_k - lo_k) / 2], dim=1)
        per_entry = op.weight[0, 0].numel() if isinstance(op, BoundConv2d) else 1  # taps, at most
        # every entry's taps, computed once for the forward scatter and both backward passes
        # (in chunks per call instead when they would not fit in max_elems values)
        fits = index.shape[0] * per_entry * op.grid[0] <= 8 * max_elems
        self.taps = op.taps(index) if fits else None
        (cw, ck, em, ep), (aw, ak) = op.scatter(B, rows, index, vals, rads, max_elems, self.taps)
        cw, ck = self.GW + cw, self.GK + ck  # centre of z_1's forms: exact part + unstable
        self.chain = (cw - aw, ck - ak, cw + aw, ck + ak)
        self.ends = (self.GK - self.GW + em, self.GK + self.GW + ep)  # z_1 at t = -1, +1

    @property
    def unstable(self) -> int:
        return int(self.rows.shape[0])

    def _entries(self, r):
        """The unstable entries of batch rows ``r`` (R,): (row of r, entry number)."""
        cnt = self.counts[r]
        starts = torch.cumsum(self.counts, 0) - self.counts
        owner = torch.repeat_interleave(torch.arange(r.shape[0], device=r.device), cnt)
        first = torch.repeat_interleave(torch.cumsum(cnt, 0) - cnt, cnt)
        entry = starts[r][owner] + torch.arange(owner.shape[0], device=r.device) - first
        return owner, entry

    def close(self, lam, r, end=None):
        """Upper bound (w, k) in t of ``lam . z_1`` for batch rows r: lam (R, n_1).

        ``end`` (R,), if given: -1 or +1 takes for every unstable neuron the lower slope
        exact at that end of the piece, 0 CROWN's adaptive one (as ``_Engine.end_slopes``).
        """
        w = (lam * self.GW[r]).sum(dim=1)
        k = (lam * self.GK[r]).sum(dim=1)
        if self.rows.numel() == 0:
            return w, k
        B = self.GK.shape[0]
        R = r.shape[0]
        if R % B == 0 and torch.equal(r, torch.arange(B, device=r.device).repeat(R // B)):
            # the usual call: every element once per coefficient set (both signs of the
            # output): one gather over the entries, the sets side by side
            n = R // B
            lam_sets = lam.reshape(n, B, -1).permute(1, 2, 0)  # (B, n_1, n)
            mu = self.op.gather(lam_sets, self.rows, self.index, self.max_elems, self.taps)
            owner = (self.rows[:, None] + B * torch.arange(n, device=r.device)[None]).reshape(-1)
            mu = mu.reshape(-1)
            entry = torch.arange(self.rows.shape[0], device=r.device).repeat_interleave(n)
        else:
            owner, entry = self._entries(r)
            if entry.numel() == 0:
                return w, k
            mu = self.op.gather(lam, owner, self.index[entry], self.max_elems)
        return self._relaxed(w, k, mu, owner, entry, end)

    def close_rect(self, lam, r, ya, xa, exact):
        """:meth:`close` of coefficients held on a rectangle of z_1's map per row: lam
        (R, C_1, h, w) whose top-left is at (ya, xa) (may lie outside the map; entries there
        are zero), ``exact`` = (lam . G_W, lam . G_K) on it. Only the taps of the unstable
        entries that land inside a row's rectangle are read; no row is put on the whole map."""
        w, k = exact
        if self.rows.numel() == 0:
            return w, k
        owner, entry = self._entries(r)
        if entry.numel() == 0:
            return w, k
        mu = lam.new_zeros(entry.shape[0])
        OW = self.op.out_shape[2]
        h, wd = lam.shape[2:]
        rect = lam.permute(0, 2, 3, 1)  # (R, h, w, C_out): a tap reads one position's channels
        for sl, (e, pos, cols) in self.op.taps_in_chunks(self.index[entry], self.max_elems):
            o = owner[sl][e]
            ry, rx = pos // OW - ya[o], pos % OW - xa[o]
            ok = (ry >= 0) & (ry < h) & (rx >= 0) & (rx < wd)
            e, o, ry, rx, cols = e[ok], o[ok], ry[ok], rx[ok], cols[ok]
            mu[sl].index_add_(0, e, (rect[o, ry, rx] * cols).sum(dim=1))
        return self._relaxed(w, k, mu, owner, entry, None)

    def _relaxed(self, w, k, mu, owner, entry, end):
        """(w, k) plus the unstable entries' relaxed terms, given mu = (W^T lam) there."""
        lower = self.lower[entry]
        if end is not None:
            e = end[owner]
            at_end = (self.k[entry] + e.to(mu.dtype) * self.w[entry] > 0).to(mu.dtype)
            lower = torch.where(e == 0, lower, at_end)
        pos = mu.clamp(min=0)
        slope = pos * self.chord[entry] + (mu - pos) * lower
        w = w.index_add(0, owner, slope * self.w[entry])
        k = k.index_add(0, owner, slope * self.k[entry] + pos * self.icpt[entry])
        return w, k
