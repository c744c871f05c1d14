"""The BatchNorm kind: BatchNorm in eval semantics, folded where it can be and a layer
of its own where it cannot.

The readers fold it into the Conv2d or Linear right before it, or, before the first one,
take it as the input normalisation (the chain's rule). Anywhere else (first in an
``nn.Sequential``, after a ReLU or a pool) it stays a layer: y = scale * x + shift per
channel (a (C, H, W) sample, ``rank`` 3) or per feature (a (C,) sample, ``rank`` 1), with
scale = gamma / sqrt(var + eps) and shift = beta - mean * scale computed once, in float64,
from the statistics the record holds (running mean and variance, gamma, beta, eps). That
map is the layer's function: its forward, its lowering (:class:`BoundScale`), its torch
module and its ONNX form all compute it with the same two constants per channel.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from numbers import Real

import torch
from torch import nn

from ..errors import NetworkError
from ..ops import BoundAffine
from ..tensors import module_tensor
from .base import Layer
from .conv import Conv2d
from .linear import Linear


@dataclass(frozen=True, eq=False)
class BatchNorm(Layer):
    mean: torch.Tensor  # (C,)
    var: torch.Tensor  # (C,)
    gamma: torch.Tensor  # (C,)
    beta: torch.Tensor  # (C,)
    eps: float = 1e-5
    rank: int = 3  # of one sample: 3 for (C, H, W) (BatchNorm2d), 1 for (C,) (BatchNorm1d)
    label: str = field(default="", compare=False)  # how messages name it: as a reader met it

    tensor_fields = ("mean", "var", "gamma", "beta")
    torch_types = (nn.BatchNorm2d, nn.BatchNorm1d)
    onnx_ops = {"BatchNormalization": {"epsilon", "momentum", "training_mode", "spatial"}}

    def __post_init__(self):
        if self.rank not in (1, 3):
            raise NetworkError(f"BatchNorm rank must be 1 (features) or 3 (channels), got {self.rank!r}")
        eps = self.eps
        if isinstance(eps, bool) or not isinstance(eps, Real):
            raise NetworkError(f"{self.name()}: eps must be a number, got {eps!r}")
        stats = self.tensors()
        shapes = [tuple(getattr(t, "shape", (None,))) for t in stats]
        if len(shapes[0]) != 1 or shapes[0][0] is None or shapes[0][0] < 1 or len(set(shapes)) != 1:
            raise NetworkError(f"{self.name()}: running_mean, running_var, weight and bias must be "
                               f"vectors of one length >= 1, got shapes {shapes}")
        scale = shift = None
        if all(isinstance(t, torch.Tensor) for t in stats):  # network_from_layers checks the rest
            scale = self.gamma / torch.sqrt(self.var + float(eps))
            if not torch.isfinite(scale).all():
                raise NetworkError(f"{self.name()}: running_var + eps is not positive")
            shift = self.beta - self.mean * scale
            if not torch.isfinite(shift).all():
                raise NetworkError(f"{self.name()}: its shift (bias - running_mean * scale) overflows")
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "shift", shift)

    def name(self, where: str = "") -> str:
        """How messages name it: as the reader met it (``BatchNorm2d at 3``), else ``where``."""
        return self.label or where or self.describe()

    @property
    def features(self) -> int:
        return int(self.mean.numel())

    def describe(self) -> str:
        return "BatchNorm2d" if self.rank == 3 else "BatchNorm1d"

    def _view(self, t):
        """A per-channel tensor shaped to broadcast over one sample (or a batch of them)."""
        return t.reshape((-1,) + (1,) * (self.rank - 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self._view(self.scale) + self._view(self.shift)

    def out_shape(self, shape) -> tuple:
        shape = tuple(shape)
        if len(shape) != self.rank:
            raise NetworkError(f"{self.name()} gets a per-sample shape {shape}")
        if shape[0] != self.features:
            raise NetworkError(f"{self.name()} has {self.features} features, its input has {shape[0]}")
        return shape

    def signature(self) -> str:
        return f"BatchNorm(rank={self.rank},features={self.features},eps={float(self.eps)!r})"

    # -- readers -----------------------------------------------------------------------------

    @classmethod
    def from_torch(cls, m, where: str) -> "BatchNorm":
        kind = "BatchNorm2d" if isinstance(m, nn.BatchNorm2d) else "BatchNorm1d"
        label = f"{kind} at {where}"
        if m.running_mean is None or m.running_var is None:
            raise NetworkError(f"{label} has no running statistics (track_running_stats=False)")
        mean = module_tensor(f"{label} running_mean", m.running_mean)
        var = module_tensor(f"{label} running_var", m.running_var)
        if m.affine:
            gamma = module_tensor(f"{label} weight", m.weight)
            beta = module_tensor(f"{label} bias", m.bias)
        else:
            gamma = torch.ones_like(mean)
            beta = torch.zeros_like(mean)
        if m.num_features != mean.numel():
            raise NetworkError(f"{label} has num_features {m.num_features} but {mean.numel()} running means")
        return cls(mean, var, gamma, beta, float(m.eps), 3 if kind == "BatchNorm2d" else 1, label)

    @classmethod
    def trace_module(cls, reader, module, at, where):
        record = cls.from_torch(module, at)
        if len(reader.chain.shape) != record.rank:
            raise NetworkError(f"{where}: gets a per-sample shape {reader.chain.shape}")
        reader.chain.layer(record, where)

    @classmethod
    def read_onnx(cls, r, node, ins, attrs, where):
        if attrs.get("training_mode", 0) != 0:
            raise NetworkError(f"{where}: training_mode=1 is not supported (inference only)")
        if attrs.get("spatial", 1) != 1:
            raise NetworkError(f"{where}: spatial=0 is not supported")
        if len(ins) != 5:
            raise NetworkError(f"{where}: needs scale, bias, mean and variance")
        names = ("scale", "bias", "mean", "variance")
        gamma, beta, mean, var = (r.float_const(n, w, where) for n, w in zip(ins[1:], names))
        if not (gamma.dim() == 1 and gamma.shape == beta.shape == mean.shape == var.shape):
            raise NetworkError(f"{where}: scale, bias, mean and variance must be vectors of one length")
        if len(r.chain.shape) not in (1, 3):
            raise NetworkError(f"{where}: gets one sample of shape {r.chain.shape}")
        eps = float(attrs.get("epsilon", 1e-5))
        r.chain.layer(cls(mean, var, gamma, beta, eps, len(r.chain.shape), where), where)

    # -- the chain's folds -------------------------------------------------------------------

    def fold_into(self, prev, where):
        """Into the Conv2d (``rank`` 3) or Linear (``rank`` 1) right before it, if there is one."""
        label = self.name(where)
        target = Conv2d if self.rank == 3 else Linear
        if not isinstance(prev, target):
            return None  # a layer of its own
        n = prev.weight.shape[0]
        if self.features != n:
            raise NetworkError(f"{label} has {self.features} features, the layer before has {n}")
        shape = (n,) + (1,) * (prev.weight.dim() - 1)
        weight = prev.weight * self.scale.reshape(shape)
        bias = (prev.bias - self.mean) * self.scale + self.beta
        if isinstance(prev, Conv2d):
            return Conv2d(weight, bias, prev.stride, prev.padding)
        return Linear(weight, bias)

    def input_affine(self, shape, where):
        """Before the first Conv/Linear: the input normalisation x -> scale * x + shift."""
        label = self.name(where)
        if self.features != shape[0]:
            raise NetworkError(f"{label} has {self.features} features, its input has {shape[0]}")
        view = (-1,) + (1,) * (len(shape) - 1)
        return (self.scale.reshape(view).expand(shape).clone(),
                self.shift.reshape(view).expand(shape).clone())

    # -- bounds, torch, export ---------------------------------------------------------------

    def lower(self, in_shape, out_shape, nonneg, device, dtype):
        return [[BoundScale(self.scale, self.shift, in_shape)]]

    def nonneg_after(self, nonneg):
        return bool(nonneg and (self.scale >= 0).all() and (self.shift >= 0).all())

    def torch_module(self, device=None, dtype=None):
        """A 1 x 1 convolution with one group per channel (rank 3) or a diagonal Linear
        (rank 1): the same two constants per channel as :meth:`forward`."""
        n = self.features
        if self.rank == 3:
            m = nn.Conv2d(n, n, 1, groups=n, device=device, dtype=dtype)
            weight = self.scale.reshape(n, 1, 1, 1)
        else:
            m = nn.Linear(n, n, device=device, dtype=dtype)
            weight = torch.diag(self.scale)
        with torch.no_grad():
            m.weight.copy_(weight)
            m.bias.copy_(self.shift)
        return m

    def onnx_nodes(self, w, cur, i):
        """Mul then Add by per-channel constants (shaped to broadcast over (N, C, H, W))."""
        view = (-1,) + (1,) * (self.rank - 1)
        w.node("Mul", [cur, w.const(f"bn{i}.scale", self.scale.double().numpy().reshape(view))], [f"h{i}.scaled"],
               name=f"bn{i}_scale")
        w.node("Add", [f"h{i}.scaled", w.const(f"bn{i}.shift", self.shift.double().numpy().reshape(view))],
               [f"h{i}"], name=f"bn{i}")
        return f"h{i}"

    def float_error(self, st):
        """An affine operator of one term per output (one product, one sum)."""
        scale, shift = self._view(self.scale.double())[None], self._view(self.shift.double())[None]
        st.affine(lambda y, w: y * w, scale, shift, shift.abs(), 1)

    # -- simplification ----------------------------------------------------------------------

    def magnitude(self, h):
        return h * self._view(self.scale).abs() + self._view(self.shift).abs()

    def abs_apply(self, err):
        return err * self._view(self.scale).abs()


class BoundScale(BoundAffine):
    """x -> scale * x + shift per channel of (C, H, W) or per entry of (C,): BatchNorm's
    operator for the bound engine (diagonal, so its transpose is itself)."""

    def __init__(self, scale, shift, in_shape):
        self.in_shape = self.out_shape = tuple(in_shape)
        view = (-1,) + (1,) * (len(self.in_shape) - 1)
        self.scale, self.shift = scale.reshape(view), shift.reshape(view)
        self.abs_scale = self.scale.abs()
        self.bias = shift  # one per channel, as a convolution's (abs_bias, bias_vector)
        self.windowed = len(self.in_shape) == 3  # an output window reads the same input window

    def apply(self, x):
        return x * self.scale + self.shift

    def apply_linear(self, x):
        return x * self.scale

    def apply_abs(self, x):
        return x * self.abs_scale

    def vjp(self, lam):
        return lam * self.scale

    def vjp_unclipped(self, lam):  # elementwise: the window stays where it is
        return lam * self.scale

    def window_origin(self, y, x):
        return y, x

    def bias_dot(self, lam):
        return (lam * self.shift).reshape(lam.shape[0], -1).sum(dim=1)

    def fan_in(self):
        return 2  # one product and the shift

    def abs_vjp(self, a):
        return a * self.abs_scale

    def nonneg_reach(self, bad):
        # negative where the input can be (and the scale is not 0), the scale or the shift is
        return self.apply_abs(bad) + (-self.scale).clamp(min=0) * torch.ones_like(bad) + (-self.shift).clamp(min=0)


__all__ = ["BatchNorm", "BoundScale"]
