"""The exact restriction of a ReLU network to each segment of a family.

Along x_p(s) = clear_p + s (cond_p - clear_p), s in [0, 1], the network output
f_p(s) = f(x_p(s)) is continuous and piecewise linear. :func:`line_restriction` finds,
for every pose, the breakpoints 0 = s_0 < ... < s_m = 1 where some ReLU changes phase and
the value of f at each of them, in float64; between consecutive breakpoints f_p is linear.

The walk goes layer by layer. Before the ReLU after block k, the breakpoints found so far
make every pre-activation of block k affine between consecutive breakpoints (true for the
first block with {0, 1}). The pre-activations are evaluated at the breakpoints (a batched
forward pass of the prefix of the network); where one changes sign inside an interval, its
crossing is the root of the linear interpolation between the interval's ends, which is
exact since it is affine there. With those crossings added, every post-activation of
block k is affine between breakpoints, and the next block is handled the same way.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..family import Family, require_frames_match
from ..network.errors import NetworkError
from ..network.model import Network
from ..solvers.dp import PiecewiseUpper
from .compiled import CompiledNetwork, compile_network
from .output_map import split_output

DEDUP = 1e-12  # crossings closer than this to a kept breakpoint are merged into it


@dataclass(frozen=True)
class LineRestriction:
    """f_p(s) for every pose p: exact breakpoints and values (linear in between)."""

    breakpoints: list  # list[np.ndarray]: per pose, sorted, 0 first and 1 last
    values: list  # list[np.ndarray]: f at every breakpoint
    stats: dict = field(default_factory=dict, compare=False)

    @property
    def P(self) -> int:
        return len(self.breakpoints)

    def regions(self, p: int) -> int:
        """Number of linear pieces of f_p on [0, 1]."""
        return int(len(self.breakpoints[p]) - 1)

    def region_counts(self) -> np.ndarray:
        return np.array([self.regions(p) for p in range(self.P)], dtype=np.int64)

    def f0(self) -> np.ndarray:
        """f at s = 0 (the clear frame) for every pose."""
        return np.array([v[0] for v in self.values], dtype=np.float64)

    def evaluate(self, s) -> np.ndarray:
        """f_p(s[p, j]) by linear interpolation between breakpoints: (P, M) -> (P, M)."""
        s = np.asarray(s, dtype=np.float64)
        if s.ndim == 1:
            s = np.broadcast_to(s, (self.P, s.shape[0]))
        if s.shape[0] != self.P:
            raise ValueError(f"strength array has {s.shape[0]} rows for {self.P} poses")
        if not np.all(np.isfinite(s)) or np.any(s < 0) or np.any(s > 1):
            raise ValueError("strengths must be finite and in [0, 1]")
        return np.stack([np.interp(s[p], self.breakpoints[p], self.values[p])
                         for p in range(self.P)])

    def _pieces(self, a, b):
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if a.ndim == 1:
            a = np.broadcast_to(a, (self.P, a.shape[0]))
        if b.ndim == 1:
            b = np.broadcast_to(b, (self.P, b.shape[0]))
        if a.shape != b.shape or a.shape[0] != self.P:
            raise ValueError(f"piece arrays {a.shape} and {b.shape} must be (P={self.P}, n)")
        if np.any(a < 0) or np.any(b > 1) or np.any(a > b):
            raise ValueError("pieces must satisfy 0 <= a <= b <= 1")
        return a, b

    def extremes(self, a, b) -> tuple[np.ndarray, np.ndarray]:
        """Exact (min, max) of f_p over every piece [a[p, i], b[p, i]]: two (P, n) arrays.

        On a piece the extremes of a piecewise linear function are at its ends or at the
        breakpoints strictly inside it.
        """
        a, b = self._pieces(a, b)
        lo = np.empty(a.shape)
        hi = np.empty(a.shape)
        for p in range(self.P):
            bp, v = self.breakpoints[p], self.values[p]
            fa = np.interp(a[p], bp, v)
            fb = np.interp(b[p], bp, v)
            i0 = np.searchsorted(bp, a[p], side="right")  # first breakpoint > a
            i1 = np.searchsorted(bp, b[p], side="left")  # first breakpoint >= b
            lo[p] = np.minimum(fa, fb)
            hi[p] = np.maximum(fa, fb)
            for i in np.nonzero(i1 > i0)[0]:
                inner = v[i0[i]:i1[i]]
                lo[p, i] = min(lo[p, i], inner.min())
                hi[p, i] = max(hi[p, i], inner.max())
        return lo, hi

    def deviation_extremes(self, a, b) -> tuple[np.ndarray, np.ndarray]:
        """Exact (min, max) of D_p(s) = f_p(s) - f_p(0) over every piece."""
        lo, hi = self.extremes(a, b)
        f0 = self.f0()[:, None]
        return lo - f0, hi - f0


def not_piecewise_linear(compiled: CompiledNetwork, maps=()) -> str | None:
    """Why the exact line restriction does not apply to a network compiled as ``compiled``
    and ending in the output ``maps``: a smooth map at its end or inside it; None when it is
    piecewise linear."""
    if maps:
        return f"this one ends in {maps[0].kind()}"
    smooth = [gap.layer.kind() for gap in compiled.gaps if not gap.relu]
    return f"this one has {smooth[0]} inside" if smooth else None


def _compiled(network_or_compiled) -> CompiledNetwork:
    obj, maps = network_or_compiled, ()
    if isinstance(obj, CompiledNetwork):
        compiled = obj
    elif isinstance(obj, Network):
        maps = split_output(obj)[1]
        compiled = compile_network(obj.to(dtype=torch.float64))
    elif isinstance(getattr(obj, "compiled", None), CompiledNetwork):  # PreparedNetwork
        compiled, maps = obj.compiled, obj.maps
    else:
        raise TypeError(f"expected a Network or CompiledNetwork, got {type(obj).__name__}")
    why = not_piecewise_linear(compiled, maps)
    if why:
        raise NetworkError(f"the exact line restriction is for piecewise-linear networks; {why}, which is "
                           "not (certify without --exact)")
    if compiled.dtype != torch.float64:
        raise ValueError(f"the exact line restriction needs a float64 network, got {compiled.dtype}")
    return compiled


def _prefix(compiled: CompiledNetwork, x: torch.Tensor, k: int) -> torch.Tensor:
    """Output of block k (before its ReLU), flattened: (N, size_k)."""
    for j in range(k + 1):
        if j:
            x = torch.relu(x)
        x = compiled.blocks[j].apply(x)
    return x.reshape(x.shape[0], -1)


def _blend(clear, cond, pose, s):
    """Images clear + s (cond - clear) for (pose[i], s[i]), as Family.images writes them."""
    w = torch.as_tensor(s, dtype=clear.dtype, device=clear.device)[:, None, None, None]
    idx = torch.as_tensor(pose, dtype=torch.long, device=clear.device)
    return (1 - w) * clear[idx] + w * cond[idx]


def _merge(points: np.ndarray, new: np.ndarray, tol: float) -> np.ndarray:
    if new.size == 0:
        return points
    u = np.unique(np.concatenate([points, new]))
    inner = u[(u > tol) & (u < 1.0 - tol)]
    if inner.size:
        keep = np.concatenate([[True], np.diff(inner) > tol])
        inner = inner[keep]
        if inner[0] - 0.0 <= tol:
            inner = inner[1:]
    return np.concatenate([[0.0], inner, [1.0]])


def line_restriction(network_or_compiled, family: Family, batch: int = 2048,
                     tol: float = DEDUP) -> LineRestriction:
    """The exact piecewise linear f_p(s) on [0, 1] for every pose of ``family``.

    ``network_or_compiled``: a :class:`~sensopt.network.model.Network` (compiled in float64,
    without simplification), a float64 :class:`CompiledNetwork`, or a PreparedNetwork
    (its simplified float64 network). ``batch`` is how many images one forward pass takes.
    """
    compiled = _compiled(network_or_compiled)
    require_frames_match(tuple(family.clear.shape[1:]), compiled)
    if batch < 2:
        raise ValueError("batch must be at least 2")
    t0 = time.perf_counter()
    dev = compiled.device
    clear = family.clear.to(device=dev, dtype=torch.float64)
    cond = family.cond.to(device=dev, dtype=torch.float64)
    P = family.P
    points = [np.array([0.0, 1.0]) for _ in range(P)]
    per_layer = []
    with torch.no_grad():
        for k in range(compiled.depth - 1):  # every block followed by a ReLU
            pose = np.concatenate([np.full(len(pt), p) for p, pt in enumerate(points)])
            s_all = np.concatenate(points)
            N = s_all.size
            found = [[] for _ in range(P)]
            # chunks of points overlapping by one, so every interval lies in one chunk
            for st in range(0, N - 1, batch - 1):
                sl = slice(st, min(st + batch, N))
                ps, ss = pose[sl], s_all[sl]
                z = _prefix(compiled, _blend(clear, cond, ps, ss), k)
                za, zb = z[:-1], z[1:]
                same = torch.as_tensor(ps[:-1] == ps[1:], device=dev)
                cross = (((za > 0) & (zb < 0)) | ((za < 0) & (zb > 0))) & same[:, None]
                iv, unit = torch.nonzero(cross, as_tuple=True)
                if iv.numel() == 0:
                    continue
                a0, b0 = za[iv, unit], zb[iv, unit]
                t = (a0 / (a0 - b0)).cpu().numpy()
                iv = iv.cpu().numpy()
                s0, s1 = ss[iv], ss[iv + 1]
                sc = np.clip(s0 + (s1 - s0) * t, s0, s1)
                pc = ps[iv]
                order = np.argsort(pc, kind="stable")
                pc, sc = pc[order], sc[order]
                cuts = np.searchsorted(pc, np.arange(P + 1))
                for p in range(P):
                    if cuts[p + 1] > cuts[p]:
                        found[p].append(np.unique(sc[cuts[p]:cuts[p + 1]]))
            before = sum(len(pt) for pt in points)
            points = [_merge(points[p], np.concatenate(found[p]) if found[p] else np.empty(0), tol)
                      for p in range(P)]
            per_layer.append(sum(len(pt) for pt in points) - before)
        # f at every breakpoint
        pose = np.concatenate([np.full(len(pt), p) for p, pt in enumerate(points)])
        s_all = np.concatenate(points)
        out = np.empty(s_all.size)
        for st in range(0, s_all.size, batch):
            sl = slice(st, min(st + batch, s_all.size))
            x = _blend(clear, cond, pose[sl], s_all[sl])
            out[sl] = compiled.forward(x).cpu().numpy()
    cuts = np.cumsum([0] + [len(pt) for pt in points])
    values = [out[cuts[p]:cuts[p + 1]].copy() for p in range(P)]
    regions = [len(pt) - 1 for pt in points]
    stats = {"seconds": time.perf_counter() - t0, "regions": regions,
             "total_regions": int(sum(regions)), "new_breakpoints_per_layer": per_layer}
    return LineRestriction(points, values, stats)


def as_upper(lr: LineRestriction, sign: float = 1.0):
    """sign * D_p(s) as the criterion's piecewise-linear input (pieces between breakpoints,
    no cap), so every profile class can be maximised exactly on the true deviation."""
    pose, a, b, slope, icpt = [], [], [], [], []
    for p in range(lr.P):
        bp, v = lr.breakpoints[p], sign * (lr.values[p] - lr.values[p][0])
        k = np.diff(v) / np.diff(bp)
        pose.append(np.full(bp.size - 1, p))
        a.append(bp[:-1])
        b.append(bp[1:])
        slope.append(k)
        icpt.append(v[:-1] - k * bp[:-1])
    cat = np.concatenate
    icpts = cat(icpt)
    slopes = cat(slope)
    no_cap = np.abs(slopes) + np.abs(icpts) + 1.0  # above the line on all of [0, 1]: no kink
    return PiecewiseUpper(lr.P, cat(pose), cat(a), cat(b), slopes, icpts, no_cap)
