"""The pooling kinds, AvgPool2d and MaxPool2d (no dilation, floor mode).

AvgPool2d (``count_include_pad=True``: one fixed linear map) lowers to one window operator.
MaxPool2d is lowered exactly to window operators and ReLUs, for the bound engine:

The engine bounds chains of affine blocks separated by ReLUs, so a max pool is rewritten as
such a chain computing the same function, with the identity

    max(a, b) = relu(a - b) + b.

The window's entries are paired in a tree: each level forms, per pair, the pre-activations
``a - b`` and ``b``, a ReLU follows, and the next level adds them back (``relu(b) = b``
because every value in the tree is nonnegative). An odd entry out goes through as
``relu(a) = a``. A k x k window takes ``ceil(log2 k^2)`` levels, so a 2 x 2 pool adds two
ReLU layers. Each level is one grouped convolution (one group per channel): the first
gathers the window with the pool's stride and padding, the others are 1 x 1 mixes.

The tree needs nonnegative inputs, which a pool right after a ReLU has. Other inputs:

* a pool followed by a ReLU is swapped with it first (``relu(max(x)) = max(relu(x))``);
* otherwise the tree carries ``b`` as ``relu(b) - relu(-b)``, which is exact for any sign,
  and a padded pool is refused (zero padding equals the pool's -inf padding only for
  nonnegative inputs).

Zero padding is exact for nonnegative inputs as long as every window holds at least one
real entry, which ``MaxPool2d`` checks (padding at most half the kernel).

What this costs in tightness: the line restriction (``bounds/exact.py``) is exact, since the
lowered chain is the same function; CROWN relaxes the tree's ReLUs like any other. The
carried ``relu(b)`` units are known to be nonnegative, and ``bounds/compiled.py`` marks every unit
that is a nonnegative combination of its block's (nonnegative) inputs so that the engine
raises their lower bounds to zero, which keeps those carries exact in the relaxation.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import NetworkError
from ..ops import BoundAvgPool2d, BoundConv2d
from ..tensors import one_line
from .base import Layer, pair, whole_pair


@dataclass(frozen=True)
class _Pool2d(Layer):
    """What both pooling kinds share: kernel, stride and padding (floor mode), checked as
    torch's pooling checks them, the output shape and the signature. Not a kind itself."""

    kernel: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int] = (0, 0)

    def __post_init__(self):
        # a kernel >= 1, a stride >= 1 and a padding >= 0 of at most half the kernel
        kind = type(self).__name__
        object.__setattr__(self, "kernel", whole_pair(kind, "kernel", self.kernel, 1))
        object.__setattr__(self, "stride", whole_pair(kind, "stride", self.stride, 1))
        object.__setattr__(self, "padding", whole_pair(kind, "padding", self.padding, 0))
        if 2 * self.padding[0] > self.kernel[0] or 2 * self.padding[1] > self.kernel[1]:
            raise NetworkError(f"{kind} padding {self.padding} is more than half its kernel {self.kernel}")

    def out_shape(self, shape):
        c, h, w = shape
        ho = (h + 2 * self.padding[0] - self.kernel[0]) // self.stride[0] + 1
        wo = (w + 2 * self.padding[1] - self.kernel[1]) // self.stride[1] + 1
        if ho < 1 or wo < 1:
            raise NetworkError(f"{type(self).__name__} kernel {self.kernel} does not fit a {h}x{w} input")
        return (c, ho, wo)

    def signature(self) -> str:
        return (f"{type(self).__name__}(k={tuple(self.kernel)},"
                f"stride={tuple(self.stride)},padding={tuple(self.padding)})")

    def nonneg_after(self, nonneg):
        return nonneg  # averages and maxima of non-negative values

    def magnitude(self, h):
        return self.forward(h)

    @staticmethod
    def _torch_windows(m):
        """(kernel, stride, padding) of a torch pooling module (stride None: the kernel)."""
        kernel = pair(m.kernel_size)
        return kernel, (pair(m.stride) if m.stride is not None else kernel), pair(m.padding)


def _sig_max_pool2d(input, kernel_size, stride=None, padding=0, dilation=1, ceil_mode=False,
                    return_indices=False):
    pass


def _sig_avg_pool2d(input, kernel_size, stride=None, padding=0, ceil_mode=False,
                    count_include_pad=True, divisor_override=None):
    pass


def _functional(cls, reader, sig, make, args, kwargs, where):
    """The record of an ``F.max_pool2d`` or ``F.avg_pool2d`` call, through the module it
    stands for (so every reader checks a pool's options in one place)."""
    a = reader.bind(sig, args, kwargs, where)
    stride = a["stride"] if a["stride"] not in (None, (), []) else None
    try:
        m = make(a, stride)
    except Exception as exc:
        raise NetworkError(f"{where}: {one_line(exc)}") from None
    reader.chain.layer(cls.from_torch(m, where), where)


_ONNX_POOL = {"auto_pad", "ceil_mode", "dilations", "kernel_shape", "pads", "strides"}


def _onnx_pool(r, attrs, where):
    if attrs.get("ceil_mode", 0) != 0:
        raise NetworkError(f"{where}: ceil_mode=1 is not supported")
    if any(d != 1 for d in attrs.get("dilations", [1, 1])):
        raise NetworkError(f"{where}: dilations={list(attrs['dilations'])} is not supported (only 1)")
    if "kernel_shape" not in attrs:
        raise NetworkError(f"{where}: has no kernel_shape")
    kernel = r.ints(attrs, "kernel_shape", (), where)
    stride = r.ints(attrs, "strides", (1, 1), where)
    return kernel, stride, r.pads(attrs, where)


def _onnx_pool_nodes(pool, w, cur, i, op, name, **extra):
    p = list(pool.padding)
    w.node(op, [cur], [f"h{i}"], name=f"{name}{i}", kernel_shape=list(pool.kernel),
           strides=list(pool.stride), pads=p + p, **extra)
    return f"h{i}"


@dataclass(frozen=True)
class AvgPool2d(_Pool2d):
    torch_types = (nn.AvgPool2d,)
    torch_calls = (F.avg_pool2d,)
    onnx_ops = {"AveragePool": _ONNX_POOL | {"count_include_pad"}}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # count_include_pad=True keeps the layer one fixed linear map.
        return F.avg_pool2d(x, self.kernel, self.stride, self.padding, count_include_pad=True)

    @classmethod
    def from_torch(cls, m: nn.AvgPool2d, where):
        label = f"AvgPool2d at {where}"
        if m.ceil_mode:
            raise NetworkError(f"{label}: ceil_mode=True is not supported")
        if not m.count_include_pad:
            raise NetworkError(f"{label}: count_include_pad=False is not supported")
        if m.divisor_override is not None:
            raise NetworkError(f"{label}: divisor_override={m.divisor_override} is not supported")
        return cls(*cls._torch_windows(m))

    @classmethod
    def from_call(cls, reader, name, args, kwargs, where):
        _functional(cls, reader, _sig_avg_pool2d, lambda a, stride: nn.AvgPool2d(
            a["kernel_size"], stride, a["padding"], a["ceil_mode"], a["count_include_pad"],
            a["divisor_override"]), args, kwargs, where)

    @classmethod
    def read_onnx(cls, r, node, ins, attrs, where):
        kernel, stride, pads = _onnx_pool(r, attrs, where)
        if any(pads) and attrs.get("count_include_pad", 0) != 1:
            raise NetworkError(
                f"{where}: count_include_pad=0 with pads {list(pads)} averages fewer values at "
                "the borders; sensopt's AvgPool2d counts the padding (count_include_pad=1)"
            )
        if 2 * pads[0] > kernel[0] or 2 * pads[1] > kernel[1]:
            raise NetworkError(f"{where}: pads {list(pads)} are more than half the kernel {list(kernel)}")
        r.chain.layer(r.record(cls, where, kernel, stride, pads), where)

    def lower(self, in_shape, out_shape, nonneg, device, dtype):
        return [[BoundAvgPool2d(self.kernel, self.stride, self.padding, in_shape, out_shape, device, dtype)]]

    def torch_module(self, device=None, dtype=None):
        return nn.AvgPool2d(self.kernel, self.stride, self.padding, count_include_pad=True)

    def onnx_nodes(self, w, cur, i):
        return _onnx_pool_nodes(self, w, cur, i, "AveragePool", "avgpool", count_include_pad=1)

    def float_error(self, st):
        st.affine(lambda y, w: F.avg_pool2d(y, self.kernel, self.stride, self.padding, count_include_pad=True),
                  None, None, 0.0, self.kernel[0] * self.kernel[1])

    def abs_apply(self, err):
        return self.forward(err)  # positive weights


@dataclass(frozen=True)
class MaxPool2d(_Pool2d):
    """Max over windows (no dilation, floor mode); padding counts as -inf, as in torch."""

    torch_types = (nn.MaxPool2d,)
    torch_calls = (F.max_pool2d, torch.max_pool2d)
    onnx_ops = {"MaxPool": _ONNX_POOL | {"storage_order"}}
    commutes_with_relu = True  # relu(max(x)) = max(relu(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(x, self.kernel, self.stride, self.padding)

    @classmethod
    def from_torch(cls, m: nn.MaxPool2d, where):
        label = f"MaxPool2d at {where}"
        if m.ceil_mode:
            raise NetworkError(f"{label}: ceil_mode=True is not supported")
        if pair(m.dilation) != (1, 1):
            raise NetworkError(f"{label}: dilation={m.dilation} is not supported (only 1)")
        if m.return_indices:
            raise NetworkError(f"{label}: return_indices=True is not supported")
        try:
            return cls(*cls._torch_windows(m))
        except NetworkError as exc:
            raise NetworkError(f"{label}: {exc}") from None

    @classmethod
    def from_call(cls, reader, name, args, kwargs, where):
        _functional(cls, reader, _sig_max_pool2d, lambda a, stride: nn.MaxPool2d(
            a["kernel_size"], stride, a["padding"], a["dilation"], a["return_indices"],
            a["ceil_mode"]), args, kwargs, where)

    @classmethod
    def read_onnx(cls, r, node, ins, attrs, where):
        kernel, stride, pads = _onnx_pool(r, attrs, where)
        r.chain.layer(r.record(cls, where, kernel, stride, pads), where)

    def torch_module(self, device=None, dtype=None):
        return nn.MaxPool2d(self.kernel, self.stride, self.padding)

    def onnx_nodes(self, w, cur, i):
        return _onnx_pool_nodes(self, w, cur, i, "MaxPool", "maxpool")

    def float_error(self, st):
        st.each(lambda y: F.max_pool2d(y, self.kernel, self.stride, self.padding))  # 1-Lipschitz, exact

    def abs_apply(self, err):
        return self.forward(err)

    def lower(self, in_shape, out_shape, nonneg: bool, device, dtype) -> list:
        """The stages of this pool: lists of bounded operators, a ReLU between consecutive ones.

        ``nonneg``: the pool's input is known to be nonnegative (it follows a ReLU). The first
        stage extends the current block, the last one starts the next block.
        """
        if not nonneg and any(self.padding):
            raise NetworkError(
                f"MaxPool2d with padding {tuple(self.padding)} on an input that can be negative "
                "is not supported by the bound engine (put it after a ReLU)"
            )
        c, h, w = in_shape
        _, ho, wo = out_shape
        kh, kw = self.kernel
        levels = _tree(kh * kw, signed=not nonneg)
        if not levels:  # a 1 x 1 window: a strided selection
            gather = torch.ones(1, 1, 1, 1, dtype=torch.float64)
            return [[_grouped(gather, c, (1, 1), self.stride, self.padding, in_shape, out_shape,
                              device, dtype)]]
        produce, _ = levels[0]
        gather = produce.reshape(produce.shape[0], 1, kh, kw)  # taps in row-major window order
        shape = (c * produce.shape[0], ho, wo)
        stages = [[_grouped(gather, c, (kh, kw), self.stride, self.padding, in_shape, shape,
                            device, dtype)]]
        for k in range(1, len(levels) + 1):
            combine = levels[k - 1][1]
            mix = combine if k == len(levels) else levels[k][0] @ combine
            nxt = (c * mix.shape[0], ho, wo)
            stages.append([_grouped(mix.reshape(mix.shape[0], mix.shape[1], 1, 1), c, (1, 1), (1, 1),
                                    (0, 0), shape, nxt, device, dtype)])
            shape = nxt
        return stages


def _tree(n: int, signed: bool):
    """The levels of a max over ``n`` values: per level (produce, combine), where
    ``produce`` (m_out, n_in) maps the level's values to its pre-activations and ``combine``
    (n_next, m_out) maps the ReLU outputs back to the next level's values."""
    levels = []
    while n > 1:
        rows, combine = [], []
        for i in range(0, n - 1, 2):
            a, b = [0.0] * n, [0.0] * n
            a[i], a[i + 1] = 1.0, -1.0
            b[i + 1] = 1.0
            first = len(rows)
            rows += [a, b]
            mix = {first: 1.0, first + 1: 1.0}
            if signed:
                rows.append([-v for v in b])
                mix[first + 2] = -1.0
            combine.append(mix)
        if n % 2:
            a = [0.0] * n
            a[n - 1] = 1.0
            first = len(rows)
            rows.append(a)
            mix = {first: 1.0}
            if signed:
                rows.append([-v for v in a])
                mix[first + 1] = -1.0
            combine.append(mix)
        produce = torch.tensor(rows, dtype=torch.float64)
        comb = torch.zeros(len(combine), len(rows), dtype=torch.float64)
        for r, mix in enumerate(combine):
            for j, v in mix.items():
                comb[r, j] = v
        levels.append((produce, comb))
        n = len(combine)
    return levels


def _grouped(weight_per_group: torch.Tensor, channels: int, kernel, stride, padding,
             in_shape, out_shape, device, dtype) -> BoundConv2d:
    """One grouped convolution: every channel applies ``weight_per_group`` (m, k_in, kh, kw)."""
    weight = weight_per_group.repeat(channels, 1, 1, 1).to(device=device, dtype=dtype)
    bias = torch.zeros(weight.shape[0], device=device, dtype=dtype)
    return BoundConv2d(weight, bias, stride, padding, in_shape, out_shape, groups=channels)


__all__ = ["AvgPool2d", "MaxPool2d"]
