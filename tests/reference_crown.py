"""A deliberately simple test oracle: dense textbook CROWN and an exact region walk.

Nothing here is tuned or clever. A :class:`~sensopt.network.model.Network` is turned into a
list of dense affine blocks ``z_1 = W_1 x + b_1``, ``z_k = W_k relu(z_{k-1}) + b_k``
(consecutive affine layers are multiplied out; every layer's matrix is read off by
applying the layer, without its bias, to the identity). The input is the segment
``x(s) = c + s d`` for ``s`` in ``[a, b]``, so every linear bound is ``w s + k`` and
concretising it over the piece is ``k + min/max(w a, w b)``.

* :func:`crown_bounds`: backward CROWN for the pre-activation bounds of every block and
  then for the output, with CROWN's ReLU relaxation (upper: the chord; lower: slope 1
  if ``u > -l`` else 0; stable neurons exact). No intersection with anything else.
* :func:`exact_extremes`: exact min/max of the network on the segment by walking its
  linear regions in float64.

Only meant for tiny networks (dense matrices, a Python loop over regions).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from sensopt.network import AvgPool2d, Conv2d, Flatten, Linear, Network, ReLU


def _size(shape) -> int:
    n = 1
    for dim in shape:
        n *= int(dim)
    return n


def layer_matrix(layer, in_shape) -> tuple[np.ndarray, np.ndarray]:
    """(W, b) with layer(x).ravel() == W @ x.ravel() + b, read off on basis vectors."""
    n = _size(in_shape)
    eye = torch.eye(n, dtype=torch.float64).reshape((n,) + tuple(in_shape))
    with torch.no_grad():
        if isinstance(layer, Conv2d):
            cols = F.conv2d(eye, layer.weight.double(), None, layer.stride, layer.padding)
            per_channel = cols.shape[2] * cols.shape[3]
            bias = layer.bias.double().repeat_interleave(per_channel)
        elif isinstance(layer, Linear):
            cols = F.linear(eye, layer.weight.double())
            bias = layer.bias.double()
        elif isinstance(layer, (AvgPool2d, Flatten)):
            cols = layer.forward(eye)
            bias = None
        else:
            raise TypeError(f"not an affine layer: {type(layer).__name__}")
    W = cols.reshape(n, -1).T.numpy().copy()
    b = np.zeros(W.shape[0]) if bias is None else bias.numpy().copy()
    return W, b


def dense_blocks(network: Network) -> list[tuple[np.ndarray, np.ndarray]]:
    """Blocks (W_k, b_k); a ReLU sits between consecutive blocks."""
    n = _size(network.input_shape)
    W, b = np.eye(n), np.zeros(n)
    blocks = []
    for layer, in_shape in zip(network.layers, network.shapes[:-1]):
        if isinstance(layer, ReLU):
            blocks.append((W, b))
            m = _size(in_shape)
            W, b = np.eye(m), np.zeros(m)
        else:
            Wl, bl = layer_matrix(layer, in_shape)
            W, b = Wl @ W, Wl @ b + bl
    blocks.append((W, b))
    return blocks


def dense_forward(blocks, x: np.ndarray) -> np.ndarray:
    """Evaluate the dense blocks on a batch x (N, n) -> (N, n_out)."""
    h = x
    for i, (W, b) in enumerate(blocks):
        h = h @ W.T + b
        if i < len(blocks) - 1:
            h = np.maximum(h, 0.0)
    return h


def _concretise(w, k, a, b):
    lo = k + np.minimum(w * a, w * b)
    hi = k + np.maximum(w * a, w * b)
    return lo, hi


def _relaxation(l, u):
    """CROWN's relaxation: (upper slope, upper intercept, lower slope)."""
    unstable = (l < 0) & (u > 0)
    active = l >= 0
    with np.errstate(divide="ignore", invalid="ignore"):
        chord = np.where(unstable, u / (u - l), 0.0)
    su = np.where(unstable, chord, np.where(active, 1.0, 0.0))
    iu = np.where(unstable, -chord * l, 0.0)
    sl = np.where(unstable, np.where(u > -l, 1.0, 0.0), np.where(active, 1.0, 0.0))
    return su, iu, sl


@dataclass
class CrownResult:
    lo: float
    hi: float
    lin_lo: tuple  # (slope, intercept) in s: f(x(s)) >= slope*s + intercept on [a, b]
    lin_hi: tuple
    pre_bounds: list  # [(l_k, u_k)] for every block before the last


def crown_bounds(blocks, c, d, a: float, b: float) -> CrownResult:
    """Textbook CROWN on x(s) = c + s d, s in [a, b]."""
    c = np.asarray(c, dtype=np.float64).ravel()
    d = np.asarray(d, dtype=np.float64).ravel()
    W1, b1 = blocks[0]
    A1 = W1 @ d  # z_1(s) = B1 + A1 s, exact
    B1 = W1 @ c + b1
    bounds = [_concretise(A1, B1, a, b)]
    relax = []

    def backward_upper(Lam, const, k):
        """Upper linear bound in s of Lam relu(z_{k-1}) + const (Lam: rows x n_{k-1})."""
        for i in range(k - 1, 0, -1):  # ReLU after block i (1-based), then block i
            su, iu, sl = relax[i - 1]
            pos, neg = np.maximum(Lam, 0.0), np.minimum(Lam, 0.0)
            const = const + pos @ iu
            Lz = pos * su + neg * sl  # coefficients on z_i
            if i == 1:
                return Lz @ A1, const + Lz @ B1
            Wi, bi = blocks[i - 1]
            const = const + Lz @ bi
            Lam = Lz @ Wi
        raise AssertionError("unreachable")

    K = len(blocks)
    for k in range(2, K + 1):
        relax.append(_relaxation(*bounds[-1]))
        Wk, bk = blocks[k - 1]
        uw, uk = backward_upper(Wk, bk, k)
        nw, nk = backward_upper(-Wk, -bk, k)  # upper bound of -z_k
        lw, lk = -nw, -nk
        lo = _concretise(lw, lk, a, b)[0]
        hi = _concretise(uw, uk, a, b)[1]
        bounds.append((lo, hi))
        if k == K:
            return CrownResult(float(lo[0]), float(hi[0]), (float(lw[0]), float(lk[0])),
                               (float(uw[0]), float(uk[0])), bounds[:-1])
    # affine network: exact
    lo, hi = bounds[0]
    return CrownResult(float(lo[0]), float(hi[0]), (float(A1[0]), float(B1[0])),
                       (float(A1[0]), float(B1[0])), [])


def reference_crown(network: Network, clear, cond, a: float, b: float) -> CrownResult:
    clear = np.asarray(clear, dtype=np.float64)
    cond = np.asarray(cond, dtype=np.float64)
    return crown_bounds(dense_blocks(network), clear, cond - clear, a, b)


@dataclass
class Walk:
    breakpoints: np.ndarray  # region ends a = s_0 < s_1 < ... < s_m = b
    values: np.ndarray  # f at every breakpoint (each region's affine form at its ends)
    regions: int

    @property
    def min(self) -> float:
        return float(self.values.min())

    @property
    def max(self) -> float:
        return float(self.values.max())

    def _at(self, i: int) -> float:
        # values[2r] is region r at its start, values[2r + 1] at its end
        return float(self.breakpoints[i // 2 + i % 2])

    @property
    def argmin(self) -> float:
        return self._at(int(np.argmin(self.values)))

    @property
    def argmax(self) -> float:
        return self._at(int(np.argmax(self.values)))


def walk_regions(network: Network, clear, cond, a: float, b: float, blocks=None,
                 max_regions: int = 1_000_000) -> Walk:
    """Walk the linear regions of the network along x(s) = clear + s (cond - clear)."""
    blocks = blocks if blocks is not None else dense_blocks(network)
    c = np.asarray(clear, dtype=np.float64).ravel()
    d = np.asarray(cond, dtype=np.float64).ravel() - c
    s0 = float(a)
    points, values = [], []
    for _ in range(max_regions):
        W1, b1 = blocks[0]
        p, q = W1 @ c + b1, W1 @ d  # current block's pre-activation: p + q s on this region
        s1 = float(b)
        for W, bias in blocks[1:]:
            z0 = p + q * s0
            tol = 1e-12 * (np.abs(p) + np.abs(q) * abs(s0))
            # the pattern just right of s0: positive, or zero and rising
            act = (z0 > tol) | ((np.abs(z0) <= tol) & (q > 0))
            ahead = (act & (q < 0)) | (~act & (q > 0))
            if ahead.any():
                r = -p[ahead] / q[ahead]
                r = r[r > s0]
                if r.size:
                    s1 = min(s1, float(r.min()))
            p, q = np.where(act, p, 0.0), np.where(act, q, 0.0)
            p, q = W @ p + bias, W @ q
        s1 = max(s1, float(np.nextafter(s0, np.inf)))
        s1 = min(s1, float(b))
        points.append(s0)
        values += [float(p[0] + q[0] * s0), float(p[0] + q[0] * s1)]
        if s1 >= b:
            points.append(s1)
            return Walk(np.array(points), np.array(values), len(points) - 1)
        s0 = s1
    raise RuntimeError("too many linear regions")


def exact_extremes(network: Network, clear, cond, a: float, b: float) -> tuple[float, float]:
    """Exact (min, max) of f(clear + s (cond - clear)) over s in [a, b]."""
    w = walk_regions(network, clear, cond, a, b)
    return w.min, w.max
