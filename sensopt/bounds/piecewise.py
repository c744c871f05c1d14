"""Per-pose, per-piece bounds on f(x_p(s)): the record every criterion reads.

``bound_family`` cuts [0, 1] into pieces, bounds the network on every (pose, piece) in
batches, adds the floating-point margin outward, and returns :class:`PiecewiseBounds`.
Each bound says which interval of s it is sound on: piece i of pose p is [a[p,i], b[p,i]].
"""
from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..core import params
from ..core.timing import count, timed
from ..family import Family, require_frames_match
from ..network.model import Network
from ..solvers.dp import PiecewiseUpper
from .auto_lirpa import AutoLirpaBounder, require, version
from .compiled import compile_network
from .crown import propagate
from .margin import point_error, safety_factor, safety_margin
from .methods import ENGINE_METHODS, METHODS
from .output_map import apply_maps, margin_through, split_output, through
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
    margin: float  # the largest outward margin included in lo, hi and the intercepts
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
    """A network compiled for bounding, with its simplification and margin.

    A network that ends in an output map (tanh, sigmoid, atan) is compiled without it:
    ``compiled``, ``search`` and ``simplified`` are the network before the map, ``maps`` the
    map, which :func:`~sensopt.bounds.output_map.through` carries the bounds through."""

    network: Network
    compiled: object  # simplified, float64: what the bounds are computed on
    margin: float  # a priori, for any input in [0, 1]; bounds use their own (margin.py)
    simplify_error: float
    removed_units: int
    search: object  # simplified, float32: fast forward passes for witness search only
    simplified: Network | None = None  # the float64 Network ``compiled`` is compiled from
    maps: tuple = ()  # the output maps after ``compiled``
    before_maps: Network | None = None  # the unsimplified network before ``maps``

    @staticmethod
    def of(network: Network, simplify_units: bool = True, threshold: float = 1e-30):
        net = network.to(dtype=torch.float64)
        if net.device.type == "cuda":
            # cuDNN may pick FFT or Winograd convolutions, whose rounding is not the
            # per-dot-product error the margin model charges; CUDA's own kernels are
            torch.backends.cudnn.enabled = False
        pre, maps = split_output(net)
        err, removed = 0.0, 0
        if simplify_units:
            s = simplify(pre, threshold)
            net_b, err, removed = s.network, s.error, s.removed_total
        else:
            net_b = pre
        compiled = compile_network(net_b)
        search = compile_network(net_b.to(dtype=torch.float32))
        return PreparedNetwork(net, compiled, margin_through(maps, safety_margin(compiled, err)), err, removed,
                               search, net_b, maps, pre)

    def original(self):
        """The unsimplified network before its output maps compiled in float64 (what the
        rounding of ``f0``, ``f1`` and witnesses is bounded on)."""
        if not self.removed_units:
            return self.compiled
        kept = self.__dict__.get("_original")
        if kept is None:
            kept = compile_network(self.before_maps if self.before_maps is not None else self.network)
            object.__setattr__(self, "_original", kept)
        return kept

    def search_forward(self, x: torch.Tensor) -> torch.Tensor:
        """The float32 search network with the output maps: proposes profiles only."""
        return apply_maps(self.maps, self.search.forward(x))


BATCH_VALUES = 1 << 19  # values per (batch, widest layer) tensor when the batch is sized


def auto_batch(compiled) -> int:
    """(pose, piece) pairs to bound together on this network: about 2^19 values in the
    widest layer's tensors (4 MB in float64). The engine is bound by memory traffic, and on
    2 cores 8-16 pieces of a 168x56 student run 2x faster per piece than 512."""
    widest = max(block.size for block in compiled.blocks)
    return int(min(512, max(4, BATCH_VALUES // max(widest, 1))))


class SegmentBounder:
    """Bounds f(x_p(s)) on any pieces [a, b] of any poses of one family, batched.

    The first block is affine, z1_p(s) = alpha_p + s beta_p, computed once per pose; every
    call then bounds the listed (pose, piece) pairs and adds each one's margin outward:
    ``margin.safety_factor`` times the larger of that piece's rounding bound and the one of
    its pose's forward passes at s = 0 and s = 1, plus the simplification's error.
    auto_LiRPA's methods (``auto_lirpa.py``) bound the same pieces of the same simplified
    network and get the same margin, from their own rounding bound.
    """

    def __init__(self, network, family: Family, method: str = "crown", batch: int | None = None,
                 prepared: PreparedNetwork | None = None, max_elems: int = 1 << 22):
        if method not in METHODS:
            raise ValueError(f"unknown bound method {method!r}; choose one of {', '.join(METHODS)}")
        if method not in ENGINE_METHODS:  # before any work: it may not be installed
            require(method)
        max_elems = params.whole("max_elems", max_elems, 1)
        require_frames_match(tuple(family.clear.shape[1:]), network)
        self.prep = prepared or PreparedNetwork.of(network)
        batch = auto_batch(self.prep.compiled) if batch is None else params.whole("batch", batch, 1)
        self.family, self.method, self.batch, self.max_elems = family, method, batch, max_elems
        dev = self.prep.compiled.device
        first = self.prep.compiled.blocks[0]
        with torch.no_grad():
            self.alpha = first.apply(family.clear.to(dev)).reshape(family.P, -1)
            self.beta = first.apply_linear(family.delta.to(dev)).reshape(family.P, -1)
            self.f0 = self.prep.network.forward(family.clear.to(dev)).cpu().numpy()
            self.f1 = self.prep.network.forward(family.cond.to(dev)).cpu().numpy()
            orig = self.prep.original()
            # the vacuous family's point value before the output maps (f0 itself without any)
            self.z0 = orig.forward(family.clear.to(dev)).cpu().numpy() if self.prep.maps else self.f0
            ends = torch.maximum(point_error(orig, family.clear.to(dev)),
                                 point_error(orig, family.cond.to(dev)))
        self.factor = safety_factor(self.prep.compiled)
        self.point_rounding = ends.cpu().numpy()  # (P,) at s = 0 and s = 1, the larger
        self.largest_margin = margin_through(self.prep.maps, float(
            self.margin_of(np.arange(family.P), np.zeros(family.P)).max()))
        self.pieces_bounded = 0
        self.seconds = 0.0
        self.stats = {"unstable": None, "backward_rows": None}
        self.backend = None  # auto_LiRPA's, when the method is one of its
        if method not in ENGINE_METHODS:
            self.backend = AutoLirpaBounder(method, self.prep, family.clear.to(dev),
                                            family.delta.to(dev))

    def sibling(self, method: str) -> "SegmentBounder":
        """A bounder of the same family and network with another engine method, sharing
        everything computed once per pose (first block, end-point values and rounding),
        with its own counts and time; this bounder itself for its own method."""
        if method == self.method:
            return self
        if method not in ENGINE_METHODS or self.backend is not None:
            raise ValueError(f"a sibling bounder runs an engine method ({', '.join(ENGINE_METHODS)}) "
                             f"beside an engine method, not {method!r} beside {self.method!r}")
        twin = copy.copy(self)
        twin.method, twin.pieces_bounded, twin.seconds = method, 0, 0.0
        twin.stats = {"unstable": None, "backward_rows": None}
        return twin

    @property
    def backend_name(self) -> str:
        """Which code computed the bounds: ``sensopt`` or ``auto_LiRPA <version>``."""
        if self.backend is None:
            return "sensopt"
        return f"auto_LiRPA {version() or '(version unknown)'}"

    @property
    def margin(self) -> float:
        """The largest margin of any piece bounded so far (and of the end-point passes)."""
        return self.largest_margin

    def margin_of(self, pose, rounding) -> np.ndarray:
        """Margins (N,) of pieces of ``pose`` whose computations round by ``rounding``."""
        e = np.maximum(np.asarray(rounding, dtype=np.float64), self.point_rounding[pose])
        return self.factor * e + self.prep.simplify_error

    def bound(self, pose, a, b, progress=None) -> dict:
        """lo, hi (N,) and lin_lo, lin_hi (N, 2: slope, intercept in s) for the pieces
        [a[i], b[i]] of poses pose[i], each sound on its closed piece, margin included."""
        pose = np.asarray(pose, dtype=np.int64)
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        N = pose.size
        t0 = time.perf_counter()
        dev = self.prep.compiled.device
        out = {k: torch.empty(N, dtype=torch.float64, device=dev)
               for k in ("lo", "hi", "lo_w", "lo_k", "hi_w", "hi_k", "rounding")}
        if self.family.vacuous:  # every segment is a point: the bound is the forward value
            point = torch.as_tensor(self.z0[pose], device=dev)
            for k in ("lo", "hi", "lo_k", "hi_k"):
                out[k][:] = point
            out["lo_w"][:] = 0.0
            out["hi_w"][:] = 0.0
            out["rounding"][:] = 0.0  # the end-point passes' own, taken below
        elif self.backend is not None:
            for p in np.unique(pose):
                rows = np.flatnonzero(pose == p)
                for st in range(0, rows.size, self.batch):
                    sl = rows[st:st + self.batch]
                    bb = self.backend.bound_pose(p, a[sl], b[sl])
                    idx = torch.as_tensor(sl, device=dev)
                    for k in out:
                        out[k][idx] = bb[k]
                    if progress:
                        progress(sl.size)
        else:
            mid = torch.as_tensor((a + b) / 2, device=dev)
            rad = torch.as_tensor((b - a) / 2, device=dev)
            pt = torch.as_tensor(pose, device=dev)
            with torch.no_grad():
                for st in range(0, N, self.batch):
                    sl = slice(st, min(st + self.batch, N))
                    p = pt[sl]
                    beta = self.beta[p]
                    K1 = torch.addcmul(self.alpha[p], mid[sl, None], beta)
                    W1 = beta.mul_(rad[sl, None])
                    bb = propagate(self.prep.compiled, method=self.method,
                                   max_elems=self.max_elems, first=(K1, W1))
                    for k in out:
                        out[k][sl] = getattr(bb, k)
                    for k in self.stats:
                        v = np.asarray(bb.stats.get(k, []), dtype=np.int64)
                        self.stats[k] = v if self.stats[k] is None else self.stats[k] + v
                    if progress:
                        progress(sl.stop - sl.start)
        m = self.margin_of(pose, out["rounding"].cpu().numpy())
        if N:
            self.largest_margin = max(self.largest_margin, margin_through(self.prep.maps, float(m.max())))
        r = (b - a) / 2
        c = (a + b) / 2

        def to_s(w, k):
            w, k = w.cpu().numpy(), k.cpu().numpy()
            slope = np.divide(w, r, out=np.zeros_like(w), where=r > 0)
            return np.stack([slope, k - slope * c], axis=-1)

        lin_lo = to_s(out["lo_w"], out["lo_k"])
        lin_hi = to_s(out["hi_w"], out["hi_k"])
        lin_lo[:, 1] -= m
        lin_hi[:, 1] += m
        self.pieces_bounded += N
        self.seconds += time.perf_counter() - t0
        return through(self.prep.maps, {"lo": out["lo"].cpu().numpy() - m, "hi": out["hi"].cpu().numpy() + m,
                                        "lin_lo": lin_lo, "lin_hi": lin_hi}, a, b)

    def block(self, pose, a, b) -> dict:
        """``bound`` of these pairs on a fresh bounder, with what ``adopt`` needs to make
        another bounder as if it had bounded them itself: plain arrays and numbers."""
        out = self.bound(pose, a, b)
        return {"out": out, "stats": dict(self.stats), "largest_margin": self.largest_margin,
                "pieces": int(np.asarray(pose).size), "seconds": self.seconds}

    def adopt(self, blocks, total: int) -> dict:
        """The outputs of ``block`` calls over consecutive ranges of ``total`` pairs, joined;
        this bounder's margin, statistics and counts then are those of one ``bound`` call
        over them all (a maximum and sums of whole numbers: exact in any order)."""
        blocks = list(blocks)
        if sum(blk["pieces"] for blk in blocks) != total:
            raise ValueError(f"pose blocks cover {sum(blk['pieces'] for blk in blocks)} pairs of {total}")
        out = {k: np.concatenate([blk["out"][k] for blk in blocks]) for k in ("lo", "hi", "lin_lo", "lin_hi")}
        for blk in blocks:
            for k, v in blk["stats"].items():
                if v is not None:
                    self.stats[k] = v if self.stats.get(k) is None else self.stats[k] + v
            self.largest_margin = max(self.largest_margin, blk["largest_margin"])
            self.pieces_bounded += blk["pieces"]
            self.seconds += blk["seconds"]
        return out


def uniform_pairs(P: int, pieces):
    """The (pose, piece) pairs of the initial bounds, pose by pose: (pose, a, b) flat and
    the (P, n) piece starts and ends. ``pieces``: a count or edges 0 = e_0 < ... < e_n = 1."""
    edges = uniform_edges(pieces) if np.isscalar(pieces) else np.asarray(pieces, dtype=np.float64)
    if edges.ndim != 1 or edges[0] != 0.0 or edges[-1] != 1.0 or np.any(np.diff(edges) <= 0):
        raise ValueError("piece edges must increase strictly from 0 to 1")
    n = len(edges) - 1
    a = np.broadcast_to(edges[:-1], (P, n)).copy()
    b = np.broadcast_to(edges[1:], (P, n)).copy()
    return np.repeat(np.arange(P), n), a.reshape(-1), b.reshape(-1), a, b


def pair_blocks(total: int, batch: int, chunks: int) -> list:
    """[start, stop) ranges of ``chunks`` whole batches each (the last one shorter): the
    pose blocks of the initial bounds. ``SegmentBounder.bound`` bounds its pairs batch by
    batch from the first, so a block starting on a batch boundary computes exactly the
    batches, bit for bit, that one call over every pair computes."""
    step = batch * chunks
    return [(st, min(st + step, total)) for st in range(0, total, step)]


@timed("bounds")
def bound_family(network, family: Family, pieces=16, method: str = "crown",
                 batch: int | None = None, progress=None, prepared: PreparedNetwork | None = None,
                 max_elems: int = 1 << 22, bounder: SegmentBounder | None = None,
                 blocks=None) -> PiecewiseBounds:
    """Sound bounds on f(x_p(s)) for every pose p and every piece of [0, 1].

    ``pieces`` is a count (equal pieces) or an array of edges 0 = e_0 < ... < e_n = 1.
    ``batch`` is how many (pose, piece) pairs are bounded together (default: ``auto_batch``).
    ``blocks``: the pairs already bounded elsewhere, in order (``SegmentBounder.block`` of
    each of :func:`pair_blocks`' ranges, e.g. on a cluster's workers): assembled, not bounded.
    """
    if np.isscalar(pieces):  # sized against memory before anything is allocated
        params.pieces(pieces, family.P)
    P = family.P
    pose, a_, b_, a, b = uniform_pairs(P, pieces)
    n = a.shape[1]
    sb = bounder or SegmentBounder(network, family, method, batch, prepared, max_elems)
    t0 = time.perf_counter()
    bar = None
    if progress and blocks is None:
        from tqdm import tqdm

        bar = tqdm(total=P * n, desc=f"bounds {family.condition}", unit="piece", leave=False)
    if blocks is None:
        out = sb.bound(pose, a_, b_, progress=bar.update if bar else None)
    else:
        out = sb.adopt(blocks, pose.size)
    if bar:
        bar.close()
    stats = {k: (v.tolist() if v is not None else []) for k, v in sb.stats.items()}
    stats.update(seconds=time.perf_counter() - t0, removed_units=sb.prep.removed_units,
                 backend=sb.backend_name,
                 simplify_error=sb.prep.simplify_error)
    return PiecewiseBounds(
        condition=family.condition, a=a, b=b,
        lo=out["lo"].reshape(P, n), hi=out["hi"].reshape(P, n),
        lin_lo=out["lin_lo"].reshape(P, n, 2), lin_hi=out["lin_hi"].reshape(P, n, 2),
        f0=sb.f0, f1=sb.f1, margin=sb.margin, method=sb.method, stats=stats,
    )


@dataclass(frozen=True)
class PieceSet:
    """Bounds on ragged pieces: every pose has its own pieces, which tile [0, 1].

    Flat arrays sorted by (pose, a). This is what branch and bound refines: pieces are split
    where the criterion needs them, and a child keeps whatever of its parent's bounds is
    tighter (both are sound on the child), so refining never loosens a bound.
    """

    condition: str
    P: int
    pose: np.ndarray  # (N,)
    a: np.ndarray
    b: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lin_lo: np.ndarray  # (N, 2): f >= slope * s + icpt on the piece
    lin_hi: np.ndarray
    f0: np.ndarray  # (P,)
    f1: np.ndarray
    margin: float
    method: str

    @staticmethod
    def from_bounds(pb: PiecewiseBounds) -> "PieceSet":
        P, n = pb.lo.shape
        return PieceSet(pb.condition, P, np.repeat(np.arange(P), n), pb.a.reshape(-1),
                        pb.b.reshape(-1), pb.lo.reshape(-1), pb.hi.reshape(-1),
                        pb.lin_lo.reshape(-1, 2), pb.lin_hi.reshape(-1, 2), pb.f0, pb.f1,
                        pb.margin, pb.method)

    @property
    def N(self) -> int:
        return int(self.pose.size)

    def counts(self) -> np.ndarray:
        return np.bincount(self.pose, minlength=self.P)

    def upper(self, sign: float):
        """sign * D_p(s) <= g_p(s), as :class:`solvers.dp.PiecewiseUpper` (the criterion's
        input): sign +1 bounds the deviation from above, -1 from below."""
        f0 = self.f0[self.pose]
        if sign > 0:
            slope, icpt, cap = self.lin_hi[:, 0], self.lin_hi[:, 1] - f0, self.hi - f0
        else:
            slope, icpt, cap = -self.lin_lo[:, 0], f0 - self.lin_lo[:, 1], f0 - self.lo
        return PiecewiseUpper(self.P, self.pose, self.a, self.b, slope, icpt, cap)

    @timed("split")
    def split(self, index, bounder: "SegmentBounder", parts: int = 2) -> "PieceSet":
        """Cut the pieces ``index`` into ``parts`` equal children each and bound them."""
        index = np.unique(np.asarray(index, dtype=np.int64))
        if index.size == 0:
            return self
        count("split_pieces", index.size * parts)
        t = np.linspace(0.0, 1.0, parts + 1)
        pa, pb_ = self.a[index], self.b[index]
        ca = (pa[:, None] + (pb_ - pa)[:, None] * t[None, :-1]).reshape(-1)
        cb = (pa[:, None] + (pb_ - pa)[:, None] * t[None, 1:]).reshape(-1)
        cb.reshape(-1, parts)[:, -1] = pb_  # exact parent ends, so the tiling stays exact
        cpose = np.repeat(self.pose[index], parts)
        parent = np.repeat(index, parts)
        new = bounder.bound(cpose, ca, cb)

        def keep(lin_c, lin_p, box_c, box_p, sign):
            # sign +1: upper bounds (smaller is tighter); -1: lower bounds (larger is tighter)
            at = lambda lin, s: lin[:, 0] * s + lin[:, 1]  # noqa: E731
            better = (sign * at(lin_p, ca) <= sign * at(lin_c, ca)) & (
                sign * at(lin_p, cb) <= sign * at(lin_c, cb))
            lin = np.where(better[:, None], lin_p, lin_c)
            ends = sign * np.maximum(sign * at(lin_p, ca), sign * at(lin_p, cb))
            box = sign * np.minimum(np.minimum(sign * box_c, sign * box_p), sign * ends)
            return lin, box

        lin_hi, hi = keep(new["lin_hi"], self.lin_hi[parent], new["hi"], self.hi[parent], 1.0)
        lin_lo, lo = keep(new["lin_lo"], self.lin_lo[parent], new["lo"], self.lo[parent], -1.0)
        keep_old = np.ones(self.N, dtype=bool)
        keep_old[index] = False
        cat = lambda old, add: np.concatenate([old[keep_old], add])  # noqa: E731
        pose, a = cat(self.pose, cpose), cat(self.a, ca)
        order = np.lexsort((a, pose))
        return PieceSet(
            self.condition, self.P, pose[order], a[order], cat(self.b, cb)[order],
            cat(self.lo, lo)[order], cat(self.hi, hi)[order], cat(self.lin_lo, lin_lo)[order],
            cat(self.lin_hi, lin_hi)[order], self.f0, self.f1, self.margin, self.method)


def time_crown(network, family, pieces: int = 16, poses=None, method: str = "auto_lirpa_crown",
               prepared=None):
    """(seconds, bounds) of ``bound_family`` with ``method`` on ``pieces`` equal pieces of
    the given poses (default all) of ``family``: auto_LiRPA's CROWN by default, and the same
    call with ``method="crown"`` times ours. The network's preparation (simplification,
    compilation) is outside the time when ``prepared`` is given."""
    if poses is not None:
        idx = torch.as_tensor(np.asarray(poses, dtype=np.int64), device=family.clear.device)
        family = Family(family.condition, family.clear[idx], family.cond[idx])
    t0 = time.perf_counter()
    pb = bound_family(network, family, pieces, method, prepared=prepared)
    return time.perf_counter() - t0, pb
