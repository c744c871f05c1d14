"""The activation kinds beside ReLU: the smooth output maps (tanh, sigmoid, atan) and the clamp.

**Output maps** (:class:`Tanh`, :class:`Sigmoid`, :class:`Atan`) compute
``y = scale * g(z) + shift`` elementwise, ``g`` increasing with a derivative that is largest
at 0 and falls with |z| on either side. They are the steering maps PilotNet variants end in
(``tanh``, ``2 * atan``). As a Network's last layer (a reshape may follow) the bound
engine bounds the network before the map and carries the bounds through it
(``sensopt/bounds/output_map.py``), soundly and exactly at the interval's ends. Inside a
network, g is a gap between two blocks of the engine, as a ReLU is, relaxed by two
parallel lines (``bounds/relu.py``'s ``smooth_relaxation``); the exact line restriction does
not apply to such a network (it is not piecewise linear).

**Clamp** (``torch.clamp``, ``nn.Hardtanh``, ``nn.ReLU6``, ONNX ``Clip``) is piecewise
linear: ``clamp(x, lo, hi) = lo + relu(x - lo) - relu(x - hi)``, an identity the kind lowers
to exactly (two stacked affine maps and a ReLU between, :class:`BoundStack`), so every bound
method and the exact line restriction take it anywhere in a network, with no new relaxation.
A one-sided clamp is one ReLU: ``lo + relu(x - lo)`` or ``hi - relu(hi - x)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import NetworkError
from ..ops import BoundAffine
from .base import Layer


def _number(kind: str, name: str, v) -> float:
    if isinstance(v, torch.Tensor) and v.numel() == 1:
        v = v.item()
    if isinstance(v, bool) or not isinstance(v, Real) or math.isnan(float(v)):
        raise NetworkError(f"{kind} {name} must be a number, got {v!r}")
    return float(v)


class _Elementwise(nn.Module):
    """An elementwise kind's own forward as a torch module (tests; it holds no tensors)."""

    def __init__(self, layer):
        super().__init__()
        self.layer = layer

    def forward(self, x):
        return self.layer.forward(x)


@dataclass(frozen=True)
class OutputMap(Layer):
    """``scale * g(z) + shift`` elementwise: the output map at the network's end, a relaxed gap
    of the engine inside it."""

    scale: float = 1.0
    shift: float = 0.0

    #: the ONNX op of g
    onnx_op = ""
    #: sup |g'| (its Lipschitz constant), sup |g|, g(0) and the range of g
    lipschitz = 1.0
    g_sup = 1.0
    g_zero = 0.0
    g_range = (-1.0, 1.0)
    output_only = True  # at the network's end, bounds are carried through it exactly at the ends
    lirpa_ok = False  # inside a network (at its end it is stripped before the back end sees it)

    def __post_init__(self):
        scale = _number(self.kind(), "scale", self.scale)
        shift = _number(self.kind(), "shift", self.shift)
        if scale == 0.0 or not math.isfinite(scale) or not math.isfinite(shift):
            raise NetworkError(f"{self.kind()} scale must be finite and nonzero and shift finite, "
                               f"got scale {scale!r}, shift {shift!r}")
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "shift", shift)

    # each kind (Tanh, Sigmoid, Atan) defines g and g_prime, static methods on tensors

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.g(x)
        return y * self.scale + self.shift if (self.scale, self.shift) != (1.0, 0.0) else y

    def out_shape(self, shape):
        return tuple(shape)

    def signature(self) -> str:
        return f"{self.kind()}(scale={self.scale!r},shift={self.shift!r})"

    def describe(self) -> str:
        if (self.scale, self.shift) == (1.0, 0.0):
            return self.kind()
        return f"{self.scale:g}*{self.kind()}{self.shift:+g}" if self.shift else f"{self.scale:g}*{self.kind()}"

    def min_slope(self, p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """A lower bound on g' over [p, q] (elementwise, p <= q): g' falls with |z|, so its
        least value is at the end farther from 0; taken a little low against rounding."""
        return self.g_prime(torch.where(p.abs() > q.abs(), p, q)) * (1 - 1e-9)

    def g_bound(self, h):
        """A bound on |g(z)| for |z| <= h (a number or a tensor): L h + |g(0)|, at most sup|g|."""
        if isinstance(h, (int, float)):
            return min(self.lipschitz * h + abs(self.g_zero), self.g_sup)
        return torch.clamp(self.lipschitz * h + abs(self.g_zero), max=self.g_sup)

    # -- readers -----------------------------------------------------------------------------

    @classmethod
    def from_torch(cls, module, where):
        return cls()

    @classmethod
    def from_call(cls, reader, name, args, kwargs, where):
        bound = reader.bind(lambda input, *, out=None: None, args, kwargs, where)
        if bound["input"] is not reader.LIVE or bound["out"] is not None:
            raise NetworkError(f"unsupported {where}")
        reader.chain.layer(cls(), where)

    @classmethod
    def read_onnx(cls, r, node, ins, attrs, where):
        r.chain.layer(cls(), where)

    def absorb_affine(self, a, b, where):
        """``c * y + d`` after the map, on the one output: folded into scale and shift."""
        if a.numel() != 1 or b.numel() != 1:
            return None
        c, d = float(a.reshape(-1)[0]), float(b.reshape(-1)[0])
        return type(self)(self.scale * c, self.shift * c + d)

    # -- the bound engine ---------------------------------------------------------------------
    # at the output, bounds are carried through the map (bounds/output_map.py); inside, g is
    # the gap between two stages (relaxed by bounds/relu.py's smooth_relaxation), then the scale

    def lower(self, in_shape, out_shape, nonneg, device, dtype):
        if (self.scale, self.shift) == (1.0, 0.0):
            return [[], []]
        return [[], [BoundStack([self.scale], [self.shift], in_shape, in_shape, True)]]

    def gap_map(self):
        return self

    def nonneg_after(self, nonneg):
        return min(self.scale * g for g in self.g_range) + self.shift >= 0

    # -- torch, export -----------------------------------------------------------------------

    def torch_module(self, device=None, dtype=None):
        return _Elementwise(self)

    def onnx_nodes(self, w, cur, i):
        w.node(self.onnx_op, [cur], [f"g{i}"], name=f"{self.onnx_op.lower()}{i}")
        out = f"g{i}"
        if self.scale != 1.0:
            w.node("Mul", [out, w.const(f"scale{i}", [self.scale])], [f"gs{i}"], name=f"scale{i}")
            out = f"gs{i}"
        if self.shift != 0.0:
            w.node("Add", [out, w.const(f"shift{i}", [self.shift])], [f"gb{i}"], name=f"shift{i}")
            out = f"gb{i}"
        return out

    def float_error(self, st):
        """``|scale| g`` is nondecreasing with slope in [0, L |scale|]; the graph computes g, the
        product and the sum, erring by at most 64 units in the last place of sup|g| for g
        (runtimes compute tanh, sigmoid and atan by polynomial approximations of a few) and
        by one rounding of the output's magnitude for each of the other two (a negative
        scale makes the map nonincreasing)."""
        mag = abs(self.scale) * self.g_sup + abs(self.shift)
        error = abs(self.scale) * 64 * st.u * self.g_sup + 4 * st.u * mag + 4 * st.tiny
        st.elementwise(lambda z: self.scale * self.g(z), self.lipschitz * abs(self.scale), error,
                       decreasing=self.scale < 0)
        if self.shift:  # the exact values move; the sum's rounding is in ``error``
            st.c = st.c + self.shift

    # -- simplification ----------------------------------------------------------------------

    def magnitude(self, h):
        return abs(self.scale) * self.g_bound(h) + abs(self.shift)

    def abs_apply(self, err):
        return self.lipschitz * abs(self.scale) * err


@dataclass(frozen=True)
class Tanh(OutputMap):
    torch_types = (nn.Tanh,)
    torch_calls = (torch.tanh, F.tanh)
    torch_tensor_methods = ("tanh",)
    onnx_ops = {"Tanh": set()}
    onnx_op = "Tanh"

    @staticmethod
    def g(z):
        return torch.tanh(z)

    @staticmethod
    def g_prime(z):
        return 1.0 - torch.tanh(z) ** 2


@dataclass(frozen=True)
class Sigmoid(OutputMap):
    torch_types = (nn.Sigmoid,)
    torch_calls = (torch.sigmoid, F.sigmoid)
    torch_tensor_methods = ("sigmoid",)
    onnx_ops = {"Sigmoid": set()}
    onnx_op = "Sigmoid"
    lipschitz = 0.25
    g_zero = 0.5
    g_range = (0.0, 1.0)

    @staticmethod
    def g(z):
        return torch.sigmoid(z)

    @staticmethod
    def g_prime(z):
        s = torch.sigmoid(z)
        return s * (1.0 - s)


@dataclass(frozen=True)
class Atan(OutputMap):
    torch_calls = (torch.atan, torch.arctan)
    torch_tensor_methods = ("atan", "arctan")
    onnx_ops = {"Atan": set()}
    onnx_op = "Atan"
    g_sup = math.pi / 2
    g_range = (-math.pi / 2, math.pi / 2)

    @staticmethod
    def g(z):
        return torch.atan(z)

    @staticmethod
    def g_prime(z):
        return 1.0 / (1.0 + z * z)


# ----- the clamp ----------------------------------------------------------------------------------
def _weighted(coef, parts):
    """sum_j coef_j parts_j."""
    out = None
    for c, part in zip(coef, parts):
        out = c * part if out is None else out + c * part
    return out


class BoundStack(BoundAffine):
    """Entrywise affine maps stacked along the first per-sample axis: ``k`` copies
    ``a_j x + b_j`` of the input (``combine`` False), or their sum ``sum_j a_j x_j + b``
    over ``k`` stacked parts (``combine`` True). The clamp's two stages."""

    def __init__(self, coef, bias, in_shape, out_shape, combine: bool):
        self.coef = [float(c) for c in coef]
        self.bias_values = [float(b) for b in bias]
        self.combine = combine
        self.in_shape, self.out_shape = tuple(in_shape), tuple(out_shape)
        self.k = len(self.coef)
        self.part = self.out_shape if combine else self.in_shape

    def _parts(self, x):
        return x.reshape((x.shape[0], self.k) + self.part).unbind(1)

    def _bias_tensor(self, like):
        if self.combine:
            return torch.full_like(like, self.bias_values[0])
        vals = torch.tensor(self.bias_values, dtype=like.dtype, device=like.device)
        return vals.repeat_interleave(like[0].numel() // self.k).reshape(like.shape[1:]).expand_as(like)

    def _linear(self, x, coef):
        if self.combine:
            return _weighted(coef, self._parts(x))
        return torch.stack([c * x for c in coef], 1).reshape((x.shape[0],) + self.out_shape)

    def apply(self, x):
        y = self._linear(x, self.coef)
        return y + self._bias_tensor(y)

    def apply_linear(self, x):
        return self._linear(x, self.coef)

    def apply_abs(self, x):
        return self._linear(x, [abs(c) for c in self.coef])

    def _transpose(self, lam, coef):
        if self.combine:  # the input is k parts, each coef_j times lam
            return torch.stack([c * lam for c in coef], 1).reshape((lam.shape[0],) + self.in_shape)
        return _weighted(coef, lam.reshape((lam.shape[0], self.k) + self.in_shape).unbind(1))

    def vjp(self, lam):
        return self._transpose(lam, self.coef)

    def abs_vjp(self, a):
        return self._transpose(a, [abs(c) for c in self.coef])

    def bias_dot(self, lam):
        return (lam * self._bias_tensor(lam)).reshape(lam.shape[0], -1).sum(dim=1)

    def fan_in(self):
        return self.k + 1 if self.combine else 2

    def abs_bias(self, like):
        return self._bias_tensor(like[:1]).abs()[0]

    def bias_vector(self, size):
        like = torch.zeros((1,) + self.out_shape, dtype=torch.float64)
        return self._bias_tensor(like).abs().reshape(-1)

    def nonneg_reach(self, bad):
        if self.combine:
            out = None
            for c, part in zip(self.coef, self._parts(bad)):
                term = part if c >= 0 else torch.ones_like(part)
                out = term if out is None else out + term
            return out + (self.bias_values[0] < 0)
        return torch.stack([bad if c >= 0 and b >= 0 else torch.ones_like(bad)
                            for c, b in zip(self.coef, self.bias_values)], 1).reshape((1,) + self.out_shape)


def _stacked(shape, k: int) -> tuple:
    return (k * shape[0],) + tuple(shape[1:])


@dataclass(frozen=True)
class Clamp(Layer):
    """``clamp(x, lo, hi)`` elementwise (either end may be infinite, not both)."""

    lo: float = -1.0
    hi: float = 1.0

    torch_types = (nn.Hardtanh,)  # ReLU6 is a Hardtanh
    lirpa_ok = False
    torch_calls = (torch.clamp, torch.clip, F.hardtanh, F.relu6)
    torch_tensor_methods = ("clamp", "clip", "clamp_", "clip_")
    onnx_ops = {"Clip": {"min", "max"}}

    def __post_init__(self):
        lo, hi = _number("Clamp", "lo", self.lo), _number("Clamp", "hi", self.hi)
        if not lo < hi or (math.isinf(lo) and math.isinf(hi)):
            raise NetworkError(f"Clamp needs lo < hi, at least one finite, got [{lo!r}, {hi!r}]")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    def forward(self, x):
        return torch.clamp(x, None if math.isinf(self.lo) else self.lo, None if math.isinf(self.hi) else self.hi)

    def out_shape(self, shape):
        return tuple(shape)

    def signature(self) -> str:
        return f"Clamp(lo={self.lo!r},hi={self.hi!r})"

    def describe(self) -> str:
        return f"Clamp({self.lo:g},{self.hi:g})"

    # -- readers -----------------------------------------------------------------------------

    @classmethod
    def from_torch(cls, module, where):
        return cls(module.min_val, module.max_val)

    @classmethod
    def from_call(cls, reader, name, args, kwargs, where):
        if name is F.hardtanh:
            a = reader.bind(lambda input, min_val=-1.0, max_val=1.0, inplace=False: None, args, kwargs, where)
            lo, hi = a["min_val"], a["max_val"]
        elif name is F.relu6:
            a = reader.bind(lambda input, inplace=False: None, args, kwargs, where)
            lo, hi = 0.0, 6.0
        else:
            a = reader.bind(lambda input, min=None, max=None, *, out=None: None, args, kwargs, where)
            if a["out"] is not None:
                raise NetworkError(f"unsupported {where}: out=")
            lo = -math.inf if a["min"] is None else a["min"]
            hi = math.inf if a["max"] is None else a["max"]
        if a["input"] is not reader.LIVE:
            raise NetworkError(f"unsupported {where}")
        for v in (lo, hi):
            if isinstance(v, torch.Tensor) and v.numel() != 1:
                raise NetworkError(f"{where}: a clamp to tensor bounds is not supported (only numbers)")
        try:
            record = cls(lo, hi)
        except NetworkError as exc:
            raise NetworkError(f"{where}: {exc}") from None
        reader.chain.layer(record, where)

    @classmethod
    def read_onnx(cls, r, node, ins, attrs, where):
        lo, hi = attrs.get("min", -math.inf), attrs.get("max", math.inf)  # opset 6
        for k, name in ((1, "min"), (2, "max")):
            if len(ins) > k and ins[k]:
                v = r.float_const(ins[k], name, where)
                if v.numel() != 1:
                    raise NetworkError(f"{where}: its {name} must be one number")
                if k == 1:
                    lo = float(v.reshape(-1)[0])
                else:
                    hi = float(v.reshape(-1)[0])
        try:
            record = cls(lo, hi)
        except NetworkError as exc:
            raise NetworkError(f"{where}: {exc}") from None
        r.chain.layer(record, where)

    # -- the bound engine --------------------------------------------------------------------

    def lower(self, in_shape, out_shape, nonneg, device, dtype):
        """lo + relu(x - lo) - relu(x - hi), or the one-sided forms: the same function."""
        lo, hi = self.lo, self.hi
        if math.isinf(hi):  # lo + relu(x - lo)
            return [[BoundStack([1.0], [-lo], in_shape, in_shape, False)],
                    [BoundStack([1.0], [lo], in_shape, in_shape, True)]]
        if math.isinf(lo):  # hi - relu(hi - x)
            return [[BoundStack([-1.0], [hi], in_shape, in_shape, False)],
                    [BoundStack([-1.0], [hi], in_shape, in_shape, True)]]
        mid = _stacked(in_shape, 2)
        return [[BoundStack([1.0, 1.0], [-lo, -hi], in_shape, mid, False)],
                [BoundStack([1.0, -1.0], [lo], mid, in_shape, True)]]

    def nonneg_after(self, nonneg):
        return self.lo >= 0 or (nonneg and self.hi >= 0)

    # -- torch, export -----------------------------------------------------------------------

    def torch_module(self, device=None, dtype=None):
        return _Elementwise(self)

    def onnx_nodes(self, w, cur, i):
        lo = w.const(f"clip_lo{i}", self.lo) if math.isfinite(self.lo) else ""
        hi = w.const(f"clip_hi{i}", self.hi) if math.isfinite(self.hi) else ""
        w.node("Clip", [cur, lo, hi], [f"h{i}"], name=f"clip{i}")
        return f"h{i}"

    def float_error(self, st):
        """Nondecreasing, 1-Lipschitz and exact in floating point."""
        st.elementwise(self.forward, 1.0, 0.0)

    # -- simplification ----------------------------------------------------------------------

    def magnitude(self, h):
        return torch.maximum(self.forward(h).abs(), self.forward(-h).abs())

    def abs_apply(self, err):
        return err


__all__ = ["Atan", "BoundStack", "Clamp", "OutputMap", "Sigmoid", "Tanh"]
