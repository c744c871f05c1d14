"""Per-pose, per-piece bounds on f(x_p(s)): the record every criterion reads.

``bound_family`` cuts [0, 1] into pieces, bounds the network on every (pose, piece) in
batches, adds the floating-point margin outward, and returns :class:`PiecewiseBounds`.
Each bound says which interval of s it is sound on: piece i of pose p is [a[p,i], b[p,i]].
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..family import Family, require_frames_match
from ..network import Network
from .compiled import compile_network
from .crown import METHODS, propagate
from .margin import safety_margin
from .simplify import simplify


@dataclass(frozen=True)
class PiecewiseBounds:
    condition: str
    a: np.ndarray  # (P, n) piece starts
    b: np.ndarray  # (P, n) piece ends
    lo: np.ndarray  # (P, n) f(x_p(s)) >= lo for s in [a, b]
    hi: np.ndarray  # (P, n) f(x_p(s)) <= hi
    lin_lo: np.ndarray  # (P, n, 2): f(x_p(s)) >= slope*s + icpt on the piece
    lin_hi: np.ndarray  # (P, n, 2): f(x_p(s)) <= slope*s + icpt on the piece
    f0: np.ndarray  # (P,) f at s = 0 (the clear frame), float64 forward pass
    f1: np.ndarray  # (P,) f at s = 1 (the condition frame)
    margin: float  # outward margin already included in lo, hi and the intercepts
    method: str
    stats: dict = field(default_factory=dict)

    @property
    def P(self) -> int:
        return self.lo.shape[0]

    @property
    def pieces(self) -> int:
        return self.lo.shape[1]

    # deviation D_p(s) = f(x_p(s)) - f(x_p(0)); f0 is a computed value, its rounding is in the margin
    def dev_lo(self) -> np.ndarray:
        return self.lo - self.f0[:, None]

    def dev_hi(self) -> np.ndarray:
        return self.hi - self.f0[:, None]

    def dev_lin_lo(self) -> np.ndarray:
        out = self.lin_lo.copy()
        out[..., 1] -= self.f0[:, None]
        return out

    def dev_lin_hi(self) -> np.ndarray:
        out = self.lin_hi.copy()
        out[..., 1] -= self.f0[:, None]
        return out

    def to_arrays(self) -> dict:
        return {
            "a": self.a, "b": self.b, "lo": self.lo, "hi": self.hi,
            "lin_lo": self.lin_lo, "lin_hi": self.lin_hi, "f0": self.f0, "f1": self.f1,
            "dev_lo": self.dev_lo(), "dev_hi": self.dev_hi(),
        }


def uniform_edges(pieces: int) -> np.ndarray:
    if int(pieces) != pieces or pieces < 1:
        raise ValueError(f"pieces must be a positive integer, got {pieces!r}")
    return np.linspace(0.0, 1.0, int(pieces) + 1)


@dataclass(frozen=True)
class PreparedNetwork:
    """A network compiled for bounding, with its simplification and margin."""

    network: Network
    compiled: object  # simplified, float64: what the bounds are computed on
    margin: float
    simplify_error: float
    removed_units: int
    search: object  # simplified, float32: fast forward passes for witness search only

    @staticmethod
    def of(network: Network, simplify_units: bool = True, threshold: float = 1e-30):
        net = network.to(dtype=torch.float64)
        err, removed = 0.0, 0
        if simplify_units:
            s = simplify(net, threshold)
            net_b, err, removed = s.network, s.error, s.removed_total
        else:
            net_b = net
        compiled = compile_network(net_b)
        search = compile_network(net_b.to(dtype=torch.float32))
        return PreparedNetwork(net, compiled, safety_margin(compiled, err), err, removed, search)


def bound_family(network, family: Family, pieces=16, method: str = "crown",
                 batch: int = 512, progress=None, prepared: PreparedNetwork | None = None,
                 max_elems: int = 1 << 22) -> PiecewiseBounds:
    """Sound bounds on f(x_p(s)) for every pose p and every piece of [0, 1].

    ``pieces`` is a count (equal pieces) or an array of edges 0 = e_0 < ... < e_n = 1.
    ``batch`` is how many (pose, piece) pairs are bounded together.
    """
    if method not in METHODS:
        raise ValueError(f"unknown bound method {method!r}; choose one of {', '.join(METHODS)}")
    edges = uniform_edges(pieces) if np.isscalar(pieces) else np.asarray(pieces, dtype=np.float64)
    if edges.ndim != 1 or edges[0] != 0.0 or edges[-1] != 1.0 or np.any(np.diff(edges) <= 0):
        raise ValueError("piece edges must increase strictly from 0 to 1")
    require_frames_match(tuple(family.clear.shape[1:]), network)
    prep = prepared or PreparedNetwork.of(network)
    dev = prep.compiled.device
    P, n = family.P, len(edges) - 1
    a = np.broadcast_to(edges[:-1], (P, n)).copy()
    b = np.broadcast_to(edges[1:], (P, n)).copy()
    # the first block is affine: z1_p(s) = alpha_p + s beta_p, computed once per pose
    first = prep.compiled.blocks[0]
    with torch.no_grad():
        alpha = first.apply(family.clear.to(dev)).reshape(P, -1)
        beta = first.apply_linear(family.delta.to(dev)).reshape(P, -1)
    mid = torch.as_tensor((a + b) / 2, device=dev).reshape(-1)
    rad = torch.as_tensor((b - a) / 2, device=dev).reshape(-1)
    pose_of = torch.arange(P, device=dev).repeat_interleave(n)
    out = {k: torch.empty(P * n, dtype=torch.float64, device=dev)
           for k in ("lo", "hi", "lo_w", "lo_k", "hi_w", "hi_k")}
    stats = {"unstable": None, "backward_rows": None}
    t0 = time.perf_counter()
    starts = range(0, P * n, batch)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=P * n, desc=f"bounds {family.condition}", unit="piece", leave=False)
    vacuous = family.vacuous  # every segment is a point: the bound is the forward value
    with torch.no_grad():
        for st in ([] if vacuous else starts):
            sl = slice(st, min(st + batch, P * n))
            p = pose_of[sl]
            K1 = alpha[p] + mid[sl, None] * beta[p]
            W1 = rad[sl, None] * beta[p]
            bb = propagate(prep.compiled, method=method, max_elems=max_elems, first=(K1, W1))
            for k in out:
                out[k][sl] = getattr(bb, k)
            for k in stats:
                v = np.asarray(bb.stats.get(k, []), dtype=np.int64)
                stats[k] = v if stats[k] is None else stats[k] + v
            if bar:
                bar.update(sl.stop - sl.start)
        f0 = prep.network.forward(family.clear.to(dev))
        f1 = prep.network.forward(family.cond.to(dev))
        if vacuous:
            point = f0.repeat_interleave(n)
            for k in ("lo", "hi", "lo_k", "hi_k"):
                out[k][:] = point
            out["lo_w"][:] = 0.0
            out["hi_w"][:] = 0.0
    if bar:
        bar.close()
    m = prep.margin
    r = (b - a).reshape(-1) / 2
    c = (a + b).reshape(-1) / 2

    def to_s(w, k):
        w, k = w.cpu().numpy(), k.cpu().numpy()
        slope = np.divide(w, r, out=np.zeros_like(w), where=r > 0)
        return np.stack([slope, k - slope * c], axis=-1).reshape(P, n, 2)

    lin_lo = to_s(out["lo_w"], out["lo_k"])
    lin_hi = to_s(out["hi_w"], out["hi_k"])
    lin_lo[..., 1] -= m
    lin_hi[..., 1] += m
    stats = {k: (v.tolist() if v is not None else []) for k, v in stats.items()}
    stats.update(seconds=time.perf_counter() - t0, removed_units=prep.removed_units,
                 simplify_error=prep.simplify_error)
    return PiecewiseBounds(
        condition=family.condition, a=a, b=b,
        lo=out["lo"].cpu().numpy().reshape(P, n) - m,
        hi=out["hi"].cpu().numpy().reshape(P, n) + m,
        lin_lo=lin_lo, lin_hi=lin_hi,
        f0=f0.cpu().numpy(), f1=f1.cpu().numpy(),
        margin=m, method=method, stats=stats,
    )
