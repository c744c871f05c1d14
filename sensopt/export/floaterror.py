"""The float error of an exported graph: a rigorous bound E on |Y - f(x(s))| over a piece.

The graph (``piece.py``) holds float32 copies of the weights and frames and is evaluated in
float32; f is the float64 network in exact arithmetic. docs/export.md gives the argument in
full ("The float32 widening"); in short, with u the unit roundoff of the graph's type and
gamma_k = k u / (1 - k u):

* every layer k maps the computed input to the computed output with
  e_k = J_k e_{k-1} + rho_k, e the error (computed minus exact), J_k a linear map and
  |rho_k| <= R_k: an affine operator of n terms has J = W and
  R = gamma_{n+2} (|W| (|y| + |e|) + |b|) + an underflow allowance; ReLU has J = diag(d),
  d in [0, 1] (1 where input and computed input are both positive, 0 where both are <= 0),
  R = 0; a reshape moves values;
* so the output's error is e_L = sum_k A_k rho_k + A_0 e_0 with A_k = J_L ... J_{k+1} a row
  vector, and |e_L| <= sum_k |A_k| R_k + |A_0| |e_0|. The A_k are bounded entrywise by a
  backward pass of interval row vectors (centre, radius) through the W's and the d's, the
  d of an undecided ReLU taken as any number in [0, 1];
* |y| and the ReLUs' signs come from affine forms in the strength over each of ``splits``
  equal sub-intervals of the piece (y = c + g t + [-r, r], t in [-1, 1], DeepZ's relaxation
  at an undecided ReLU), and |e| from the forward bound |e_k| <= |W| |e_{k-1}| + R_k;
* every float64 operation of this analysis is rounded outward (a relative slack per step).

A layer kind applies its rule through the :class:`ErrorState` methods (``Layer.float_error``):
``affine`` (Conv, Linear, BatchNorm, average pooling), ``relu``, ``linear`` (an exact linear
map that moves values: reshape, flatten), ``each`` (any exactly computed, monotone,
1-Lipschitz map, e.g. max pooling: the backward pass stops there and uses the forward bound)
and ``elementwise`` (a monotone map computed with a known error, for tanh-like kinds); a DAG
carries a branch on ``fork()`` and joins it with ``join_add`` or ``join_concat``.
"""
from __future__ import annotations

import numpy as np
import torch

from ..network.errors import NetworkError

#: (numpy type, unit roundoff u, smallest normal number) of each graph type
FLOAT = {"float32": (np.float32, 2.0 ** -24, 2.0 ** -126), "float64": (np.float64, 2.0 ** -53, 2.0 ** -1022)}
U64 = 2.0 ** -53
SPLITS = 8  # sub-intervals of a piece (docs/export.md: 4 to 256 give the same bound on the peer students)


def gamma(k: int, u: float) -> float:
    return k * u / (1 - k * u)


class FloatRuleError(Exception):
    """A layer's float error rule failed (wrapped by the caller with the layer's name)."""


def _vjp(fn, lam, shape):
    """lam J, J the Jacobian of the linear map ``fn`` at inputs of ``shape`` (autograd)."""
    with torch.enable_grad():
        y = torch.zeros(shape, dtype=lam.dtype, requires_grad=True)
        (out,) = torch.autograd.grad(fn(y), y, lam)
    return out


def _hull_times(lc, lr, dlo, dhi):
    """Centre and radius of the interval hull of {l d : l in [lc -+ lr], d in [dlo, dhi]}."""
    a, b = lc - lr, lc + lr
    ends = torch.stack([a * dlo, a * dhi, b * dlo, b * dhi])
    lo, hi = ends.amin(0), ends.amax(0)
    return (lo + hi) / 2, (hi - lo) / 2 * (1 + 8 * U64) + 4 * U64 * (lo.abs() + hi.abs())


class ErrorState:
    """What :func:`evaluation_error` carries through the layers, batched over the piece's
    sub-intervals: the exact values as affine forms ``c + g t + [-r, r]`` (t in [-1, 1]),
    ``err`` (a bound on the graph's error, elementwise) and a tape of the steps for the
    backward pass. ``lo`` and ``hi`` are the forms' interval ends."""

    def __init__(self, c, g, r, err, u: float, tiny: float):
        self.c, self.g, self.r, self.err, self.u, self.tiny = c, g, r, err, u, tiny
        self.tape = [("start", err)]

    @property
    def lo(self):
        return self.c - self.g.abs() - self.r

    @property
    def hi(self):
        return self.c + self.g.abs() + self.r

    @property
    def magnitude(self):
        """|y| of the exact values."""
        return self.c.abs() + self.g.abs() + self.r

    def affine(self, op, W, centre_bias, bias, n: int) -> None:
        """An affine operator of ``n`` terms: ``op(y, w)`` its linear map with the weights
        ``w`` (``W``, its absolute value, or None for fixed positive weights such as average
        pooling's), ``centre_bias`` the bias as it adds to an output batch (or None) and
        ``bias`` its absolute value (or 0.0)."""
        absW = None if W is None else W.abs()
        wmax = 1.0 if W is None else float(absW.max())
        shape = self.c.shape
        M, err = self.magnitude, self.err
        under = (2 * n + 2) * self.tiny * (1 + wmax) * (1 + float((M + err).max()))
        R = (self._rounding(op, W, centre_bias, n) + under) * (1 + 4 * gamma(n + 4, U64))
        B = M.shape[0]
        c, g = op(torch.cat([self.c, self.g]), W).split(B)  # one call for the batch of both
        if centre_bias is not None:
            c = c + centre_bias
        spread, r, werr = op(torch.cat([M, self.r, err]), absW).split(B)
        spread = spread + bias  # |W| |y| + |b| >= every term's magnitude
        r = r + 2 * gamma(n + 2, U64) * spread  # the rounding of c and g here
        slack = 1 + 4 * gamma(n + 4, U64)  # the rounding of the sums of nonnegative terms
        self.c, self.g, self.r = c, g, r * slack + 4 * U64 * (c.abs() + g.abs())
        self.err = (werr * (1 + 4 * gamma(n + 4, U64)) + R) * (1 + 4 * U64)
        self.tape.append(("affine", op, W, absW, shape, R, n))

    def _rounding(self, op, W, centre_bias, n: int):
        """The rounding of an affine operator's n products and n + 1 sums, in any order.

        Every partial sum of the terms t_i = w_i y_i and the bias is the sum of a subset of
        them, so lies in [-N, P] (P, N the sums of the terms' positive and negative parts),
        and an addition errs by at most u times its result and by at most its smaller
        operand. So with the weights split at tau = u max|W| / (n + 1) into the k large
        ones (per output) and the small ones: the sums err by at most
        gamma_{k+2} max(P, N) + 2 sum_small |t_i| (each small-only subtree of the summation
        is added once, erring by at most its own sum), the rounded constants and products
        by gamma_2 (P + N). (gamma_{n+2} (P + N) before: larger by up to 2 n / k.)"""
        ylo, yhi = self.lo - self.err, self.hi + self.err  # the computed input's interval
        up, down = yhi.clamp_min(0), (-ylo).clamp_min(0)  # |y|'s positive and negative reach
        if W is None:  # fixed positive weights (average pooling): no cancellation to use
            P, N = op(up, None), op(down, None)
            k, small = float(n), 0.0
        else:
            absW = W.abs()
            tau = self.u * float(absW.max()) / (n + 1)
            large = absW > tau
            Wp, Wn = W.clamp_min(0), (-W).clamp_min(0)
            B = up.shape[0]
            if bool((down > 0).any()):
                a1, a2 = op(torch.cat([up, down]), Wp).split(B)
                b1, b2 = op(torch.cat([down, up]), Wn).split(B)
                P, N = a1 + b1, a2 + b2
            else:  # a nonnegative input (after a ReLU): the parts come from the weights' signs
                P, N = op(up, Wp), op(up, Wn)
            k = op(torch.ones_like(up[:1]), large.to(W.dtype))  # large weights a sum meets
            small = 2 * op(up + down, torch.where(large, torch.zeros_like(absW), absW))
        if centre_bias is not None:
            P, N = P + centre_bias.clamp_min(0), N + (-centre_bias).clamp_min(0)
        k = k + 2
        return gamma(2, self.u) * (P + N) + k * self.u / (1 - k * self.u) * torch.maximum(P, N) + small * (1 + 1e-6)

    def relu(self) -> None:
        """ReLU: 1-Lipschitz and exact; 0 exactly where the input is negative even with its
        error; DeepZ's relaxation of the forms where the sign of the exact input is open."""
        lo, hi = self.lo, self.hi
        dead = hi + self.err <= 0  # input and computed input <= 0: output 0, error 0
        live = lo - self.err > 0  # both positive: identity
        self.tape.append(("relu", live, dead))
        self.err = torch.where(dead, torch.zeros_like(self.err), self.err)
        open_ = (lo < 0) & (hi > 0)
        lam = torch.where(open_, hi / (hi - lo).clamp_min(1e-300), (lo >= 0).to(lo.dtype))
        lam = lam.clamp(0.0, 1.0)
        # relu(y) - lam y lies in [0, beta] on [lo, hi] for any lam in [0, 1] (convex minus linear)
        beta = torch.where(open_, torch.maximum(-lam * lo, (1 - lam) * hi), torch.zeros_like(lo))
        c, g, r = lam * self.c + beta / 2, lam * self.g, lam * self.r + beta / 2
        self.c, self.g, self.r = c, g, r * (1 + 8 * U64) + 4 * U64 * (c.abs() + g.abs())

    def linear(self, fn) -> None:
        """An exact linear map that moves values (each output an input, or 0): a reshape, a
        flatten, a transpose."""
        self.tape.append(("linear", fn, self.c.shape))
        self.c, self.g, self.r, self.err = fn(self.c), fn(self.g), fn(self.r), fn(self.err)

    def each(self, fn) -> None:
        """A monotone 1-Lipschitz map computed exactly (max pooling): applied to the interval's
        ends and to the error; the backward pass stops here and takes the forward bound."""
        lo, hi = fn(self.lo), fn(self.hi)
        self.err = fn(self.err)
        self.c, self.g, self.r = (lo + hi) / 2, torch.zeros_like(lo), (hi - lo) / 2 * (1 + 8 * U64)
        self.tape.append(("start", self.err))

    def elementwise(self, fn, lipschitz: float, error, decreasing: bool = False) -> None:
        """A nondecreasing elementwise map ``fn`` with slope in [0, ``lipschitz``] (with
        ``decreasing``, a nonincreasing one with slope in [-lipschitz, 0]), computed in the
        graph with absolute error at most ``error`` (a number, or a function of the input's
        interval ends (lo, hi) giving a tensor): tanh, sigmoid, atan, a clamp."""
        lo, hi = self.lo, self.hi
        R = error(lo - self.err, hi + self.err) if callable(error) else torch.full_like(lo, float(error))
        L = float(lipschitz)
        slopes = (torch.full_like(lo, -L), torch.zeros_like(lo)) if decreasing else \
            (torch.zeros_like(lo), torch.full_like(lo, L))
        self.tape.append(("scale", *slopes, R))
        self.err = (L * self.err + R) * (1 + 4 * U64)
        flo, fhi = fn(lo), fn(hi)
        self.c, self.g, self.r = (flo + fhi) / 2, torch.zeros_like(lo), (fhi - flo).abs() / 2 * (1 + 8 * U64)

    # -- branches (a DAG of layers) ---------------------------------------------------------
    def fork(self) -> "ErrorState":
        """A copy to carry through one branch of a DAG (the tensors shared, the tape copied)."""
        other = ErrorState(self.c, self.g, self.r, self.err, self.u, self.tiny)
        other.tape = list(self.tape)
        return other

    def join_add(self, other: "ErrorState") -> None:
        """This state becomes the sum of two branches' outputs (a residual Add), computed with
        one rounding: e = e_1 + e_2 + rho, |rho| <= u |y'_1 + y'_2|. The backward pass stops
        here and takes the forward bound (the branches' paths are not followed back)."""
        m1, m2 = self.magnitude + self.err, other.magnitude + other.err
        err = (self.err + other.err + gamma(1, self.u) * (m1 + m2) + self.tiny) * (1 + 4 * U64)
        c, g = self.c + other.c, self.g + other.g
        r = (self.r + other.r) * (1 + 4 * U64) + 4 * U64 * (self.magnitude + other.magnitude)
        self.c, self.g, self.r, self.err = c, g, r, err
        self.tape = [("start", err)]

    def join_concat(self, others, dim: int = 1) -> None:
        """This state becomes the concatenation of its values and ``others``' along ``dim``
        (exact); the backward pass stops here and takes the forward bound."""
        parts = [self] + list(others)
        self.c, self.g, self.r, self.err = (torch.cat([getattr(p, k) for p in parts], dim)
                                            for k in ("c", "g", "r", "err"))
        self.tape = [("start", self.err)]

    # -- the backward pass ---------------------------------------------------------------------
    def backward_bound(self):
        """Per sub-interval: sum_k |A_k| R_k + |A_0| e_0, the A_k bounded by interval row
        vectors carried backward from the output (one scalar output per sub-interval)."""
        lc = torch.ones_like(self.c)
        lr = torch.zeros_like(self.c)
        total = torch.zeros(self.c.shape[0], dtype=self.c.dtype)

        def add(bound):
            return total + ((lc.abs() + lr) * bound).flatten(1).sum(1) * (1 + 4 * U64 * bound[0].numel())

        for step in reversed(self.tape):
            kind = step[0]
            if kind == "start":  # the error here is bounded elementwise: stop
                return add(step[1])
            if kind == "affine":
                _, op, W, absW, shape, R, n = step
                total = add(R)
                # the transposed sums have at most as many terms as the layer has outputs
                k = int(np.prod(lc.shape[1:])) + 4
                c_new = _vjp(lambda y: op(y, W), lc, shape)
                r_new = _vjp(lambda y: op(y, absW), lr + 2 * gamma(k, U64) * lc.abs(), shape)
                lc, lr = c_new, r_new * (1 + 4 * gamma(k, U64)) + 4 * U64 * c_new.abs()
            elif kind == "relu":
                _, live, dead = step
                keep = live.to(lc.dtype)
                oc, orr = _hull_times(lc, lr, torch.zeros_like(lc), torch.ones_like(lc))
                open_ = ~(live | dead)
                lc = torch.where(open_, oc, lc * keep)
                lr = torch.where(open_, orr, lr * keep)
            elif kind == "linear":
                _, fn, shape = step
                lc, lr = _vjp(fn, lc, shape), _vjp(fn, lr, shape)
            elif kind == "scale":
                _, dlo, dhi, R = step
                total = add(R)
                lc, lr = _hull_times(lc, lr, dlo, dhi)
        raise FloatRuleError("the float error tape has no start")  # never: __init__ writes one


def evaluation_error(network, clear, delta, s_lo: float, s_hi: float, dtype: str = "float32",
                     splits: int = SPLITS, detail: bool = False):
    """A rigorous bound on |Y - f(x(s))| for s in [s_lo, s_hi], Y the exported graph
    evaluated in ``dtype`` (constants rounded to it), f the float64 network in exact
    arithmetic, x(s) = clear + s delta; the argument is in this module's docstring and
    docs/export.md, and each layer kind applies its rule (``Layer.float_error``).

    The bound is the largest over ``splits`` equal sub-intervals of the smaller of the
    backward bound and the forward one. With ``detail`` it returns
    ``(E, {"forward": ..., "backward": ...})`` (each the largest over the sub-intervals)."""
    edges = np.linspace(s_lo, s_hi, int(splits) + 1)  # exact ends: the sub-intervals tile it
    edges[0], edges[-1] = s_lo, s_hi
    forward, backward = _bounds(network, clear, delta, edges[:-1], edges[1:], dtype)
    E = float(np.minimum(forward, backward).max()) * (1 + 1e-9)
    if detail:
        return E, {"forward": float(forward.max()), "backward": float(backward.max())}
    return E


def piece_errors(network, clear, delta, a, b, dtype: str = "float32", splits: int = SPLITS,
                 chunk: int = 128) -> np.ndarray:
    """:func:`evaluation_error` of each piece [a[i], b[i]] of one segment, their
    sub-intervals bounded side by side (``chunk`` at a time)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    k = int(splits)
    lo, hi = [], []
    for ai, bi in zip(a, b):
        e = np.linspace(ai, bi, k + 1)
        e[0], e[-1] = ai, bi
        lo.append(e[:-1])
        hi.append(e[1:])
    lo, hi = np.concatenate(lo), np.concatenate(hi)
    per = np.empty(lo.size)
    for st in range(0, lo.size, chunk):
        f, bw = _bounds(network, clear, delta, lo[st:st + chunk], hi[st:st + chunk], dtype)
        per[st:st + chunk] = np.minimum(f, bw)
    return per.reshape(a.size, k).max(axis=1) * (1 + 1e-9)


class Folded:
    """The network's first layer folded into the segment: the graph computes
    h(s) = C + s D with C = A(clear) + b and D = A(delta) (no bias), both computed in
    float64 by the layer (``Layer.segment_fold``), ``slack_c`` and ``slack_d`` bounding their
    float64 rounding (2 gamma_{n+2} of the magnitudes |A| |x| + |b|)."""

    def __init__(self, parts: dict):
        self.C, self.D = parts["C"], parts["D"]
        self.slack_c, self.slack_d = parts["slack_c"], parts["slack_d"]


def fold_first(network, clear, delta):
    """:class:`Folded` when the network's first layer folds into the segment (a
    convolution: ``Layer.segment_fold``), else None: a folded first layer has no n-term sums
    in the graph (its rounding is then that of C + s D)."""
    first = network.layers[0] if network.layers else None
    parts = None if first is None else first.segment_fold(clear, delta, lambda n: 2 * gamma(n + 2, U64))
    return None if parts is None else Folded(parts)


def _bounds(network, clear, delta, lo, hi, dtype: str):
    """(forward, backward) bounds on the graph's error over each sub-interval [lo[i], hi[i]]."""
    _, u, tiny = FLOAT[dtype]
    fold = fold_first(network, clear, delta)
    if fold is None:
        cl = torch.tensor(np.array(clear, dtype=np.float64))[None]
        d = torch.tensor(np.array(delta, dtype=np.float64))[None]
        slack = 0.0
    else:  # h(s) = C + s D, C and D within slack_c, slack_d of the exact ones
        cl, d = fold.C[None], fold.D[None]
    sl = torch.tensor(np.asarray(lo, dtype=np.float64)).reshape(-1, 1, 1, 1)
    sh = torch.tensor(np.asarray(hi, dtype=np.float64)).reshape(-1, 1, 1, 1)
    mid, half = (sl + sh) / 2, (sh - sl) / 2
    smax = torch.maximum(sl.abs(), sh.abs())
    mag = cl.abs() + smax * d.abs()
    if fold is not None:
        slack = fold.slack_c[None] + smax * fold.slack_d[None]
    c, g = cl + mid * d, half * d
    # [mid - half, mid + half] holds [sl, sh] up to the rounding of mid and half
    r = 4 * U64 * mag + (2 * U64 * smax) * d.abs() + slack
    # the graph: fl(c' + fl(s d')), c' and d' rounded to its type (from float64 values that
    # are themselves within slack of the exact ones): gamma_6 also covers delta's rounding
    err = gamma(6, u) * mag * (1 + 2 * u) + 2 * slack + 3 * tiny
    state = ErrorState(c, g.expand_as(c).clone(), r, err, u, tiny)
    for i, layer in enumerate(network.layers):
        if i == 0 and fold is not None:
            continue
        try:
            layer.float_error(state)
        except NetworkError as exc:  # a kind without a rule: say so, never guess
            raise FloatRuleError(f"layer {i} ({type(layer).__name__}): {exc} for export") from None
    return state.err.flatten(1).amax(1).numpy(), state.backward_bound().numpy()


__all__ = ["FLOAT", "SPLITS", "ErrorState", "FloatRuleError", "Folded", "evaluation_error", "fold_first", "gamma",
           "piece_errors"]
