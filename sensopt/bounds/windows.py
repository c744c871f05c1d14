"""Backward passes from units of a convolution's output, batched across output positions.

A pass from one unit of a window operator's output reaches only its receptive field: a
rectangle of the same size at every position, shifted with it. Every row's coefficients
are held on that rectangle, not clipped to the map: the rectangle's origin is carried per
row (``window_origin``), the coefficients outside the map are set to zero before every
step (a transposed operator, a bias product, a relaxation), and the relaxations' slopes,
intercepts and the first block are read per row at the rectangle. Zero coefficients add
nothing, so every row's bound is the windowed pass's, term by term (the sums only run in
another order); one pass then covers every position at once, instead of one small pass per
output position, whose cost was mostly the interpreter's on the 168x56 students.
"""
from __future__ import annotations

import torch

from .relu import relax_step


def _grid(ya, xa, h, w, H, W):
    """Row and column indices (n, h), (n, w) of every row's rectangle, clamped into the map,
    and the mask (n, 1, h, w) of the entries inside it."""
    yy = ya[:, None] + torch.arange(h, device=ya.device)[None]
    xx = xa[:, None] + torch.arange(w, device=xa.device)[None]
    inside = ((yy >= 0) & (yy < H))[:, None, :, None] & ((xx >= 0) & (xx < W))[:, None, None, :]
    return yy.clamp(0, H - 1), xx.clamp(0, W - 1), inside


def _take(t, r, yy, xx):
    """t (B, C, H, W) at batch rows r on every row's rectangle: (n, C, h, w). Entries outside
    the map repeat its edge; their coefficients are zero."""
    n = r.shape[0]
    return t.permute(0, 2, 3, 1)[r.view(n, 1, 1), yy.view(n, -1, 1), xx.view(n, 1, -1)].permute(0, 3, 1, 2)


def _dot(lam, t, r, yy, xx):
    """lam . t per row, t (B, C, H, W) read on every row's rectangle (lam is zero outside)."""
    return (lam * _take(t, r, yy, xx)).sum(dim=(1, 2, 3))


def _largest(net, k) -> int:
    """The most values one row's rectangle holds on the way down from block k (channels x
    rectangle), worked out once per network and block."""
    kept = net.__dict__.setdefault("_rectangles", {})
    if k not in kept:
        h = w = 1
        most = net.blocks[k].out_shape[0]
        for i in range(k, 0, -1):
            for op in reversed(net.blocks[i].ops):
                probe = torch.zeros((1, op.out_shape[0], h, w), dtype=net.dtype, device=net.device)
                h, w = op.vjp_unclipped(probe).shape[2:]
                most = max(most, op.in_shape[0] * h * w)
        kept[k] = most
    return kept[k]


def backward_batched(eng, k, rows, units, sign):
    """Upper bounds (w, k) in t of sign * z_k[unit] for batch rows, by CROWN, when blocks
    1..k are window operators: every output position in one pass per chunk of rows."""
    net = eng.net
    C, H, W = net.blocks[k].out_shape
    dev, dt = net.device, net.dtype
    B = eng.K1.shape[0]
    R = rows.shape[0]
    out_w = torch.empty(R, dtype=dt, device=dev)
    out_k = torch.empty_like(out_w)
    chunk = max(1, eng.max_elems // max(_largest(net, k), 1))
    for st in range(0, R, chunk):
        sl = slice(st, min(st + chunk, R))
        r, u = rows[sl], units[sl]
        n = r.shape[0]
        pos = u % (H * W)
        ya, xa = pos // W, pos % W
        lam = torch.zeros(n, C, 1, 1, dtype=dt, device=dev)
        lam[torch.arange(n, device=dev), u // (H * W), 0, 0] = sign[sl]
        const = torch.zeros(n, dtype=dt, device=dev)
        i = k
        while True:  # lam: coefficients on block i's output, on every row's rectangle
            for op in reversed(net.blocks[i].ops):
                _, _, inside = _grid(ya, xa, *lam.shape[2:], *op.out_shape[1:])
                lam = lam * inside
                const = const + op.bias_dot(lam)
                lam = op.vjp_unclipped(lam)
                ya, xa = op.window_origin(ya, xa)
            i -= 1
            shape = net.blocks[i].out_shape
            yy, xx, inside = _grid(ya, xa, *lam.shape[2:], *shape[1:])
            lam = lam * inside
            relax = eng.relax[i]
            lam, c = relax_step(lam, *(None if t is None else _take(t.reshape((B,) + tuple(shape)), r, yy, xx)
                                       for t in (relax.upper_slope, relax.lower_slope, relax.upper_icpt,
                                                 relax.lower_icpt)))
            const = const + c
            if i == 0 or (i == 1 and eng.first is not None):
                # z_1 = G_K + t G_W exactly on the stable entries (FirstRelu.close_rect adds
                # the unstable ones), or z_0 = K1 + t W1
                slope, icpt = (eng.first.GW, eng.first.GK) if i == 1 else (eng.W1, eng.K1)
                w1, k1 = (_dot(lam, g.reshape((B,) + tuple(shape)), r, yy, xx) for g in (slope, icpt))
                if i == 1:
                    w1, k1 = eng.first.close_rect(lam, r, ya, xa, (w1, k1))
                out_w[sl], out_k[sl] = w1, const + k1
                break
    return out_w, out_k
