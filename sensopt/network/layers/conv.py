"""The Conv2d kind: a 2-D convolution (group 1, dilation 1, zero padding)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import NetworkError
from ..ops import BoundConv2d
from ..tensors import module_tensor
from .base import Layer, check_affine, pair, whole_pair


def per_channel(t: torch.Tensor, where: str, what: str) -> torch.Tensor:
    """``t`` of shape (C,H,W) as (C,) when it is constant over each channel."""
    per = t[:, :1, :1]
    if not torch.equal(t, per.expand_as(t)):
        raise NetworkError(
            f"{where}: the {what} varies across pixels; only a scalar or per-channel "
            "constant folds into a Conv"
        )
    return per.reshape(-1).clone()


@dataclass(frozen=True, eq=False)
class Conv2d(Layer):
    """A 2-D convolution (group 1, dilation 1); the constructor checks the weight, a stride
    >= 1 and a padding >= 0, so every reader (state dicts, modules, ONNX, traces) gets them."""

    weight: torch.Tensor  # (out, in, kh, kw)
    bias: torch.Tensor  # (out,)
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)

    tensor_fields = ("weight", "bias")
    torch_types = (nn.Conv2d,)
    torch_methods = ("forward", "_conv_forward")
    onnx_ops = {"Conv": {"auto_pad", "dilations", "group", "kernel_shape", "pads", "strides"}}
    prunable = True
    absorbs_input = True

    def __post_init__(self):
        check_affine("Conv2d", self.weight, self.bias, 4)
        object.__setattr__(self, "stride", whole_pair("Conv2d", "stride", self.stride, 1))
        object.__setattr__(self, "padding", whole_pair("Conv2d", "padding", self.padding, 0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x, self.weight, self.bias, self.stride, self.padding)

    def out_shape(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        c, h, w = shape
        o, i, kh, kw = self.weight.shape
        if c != i:
            raise NetworkError(f"Conv2d expects {i} input channels, gets {c}")
        ho = (h + 2 * self.padding[0] - kh) // self.stride[0] + 1
        wo = (w + 2 * self.padding[1] - kw) // self.stride[1] + 1
        if ho < 1 or wo < 1:
            raise NetworkError(f"Conv2d kernel {kh}x{kw} does not fit a {h}x{w} input")
        return (o, ho, wo)

    def signature(self) -> str:
        o, i, kh, kw = self.weight.shape
        return (
            f"Conv2d(out={o},in={i},k={kh}x{kw},"
            f"stride={tuple(self.stride)},padding={tuple(self.padding)})"
        )

    def describe(self) -> str:
        o, i, kh, kw = self.weight.shape
        return f"Conv2d({i},{o},{kh}x{kw},s{self.stride[0]})"

    # -- readers -----------------------------------------------------------------------------

    @classmethod
    def from_torch(cls, m: nn.Conv2d, where: str) -> "Conv2d":
        label = f"Conv2d at {where}"
        if tuple(m.dilation) != (1, 1):
            raise NetworkError(f"{label}: dilation={tuple(m.dilation)} is not supported (only 1)")
        if m.groups != 1:
            raise NetworkError(f"{label}: groups={m.groups} is not supported (only 1)")
        if m.padding_mode != "zeros":
            raise NetworkError(
                f"{label}: padding_mode={m.padding_mode!r} is not supported (only 'zeros')"
            )
        kh, kw = m.kernel_size
        if isinstance(m.padding, str):
            if m.padding == "valid":
                padding = (0, 0)
            elif kh % 2 == 1 and kw % 2 == 1:  # 'same' with odd kernels pads symmetrically
                padding = ((kh - 1) // 2, (kw - 1) // 2)
            else:
                raise NetworkError(f"{label}: padding='same' with an even kernel pads asymmetrically")
        else:
            padding = pair(m.padding)
        weight = module_tensor(f"{label} weight", m.weight)
        bias = (
            module_tensor(f"{label} bias", m.bias)
            if m.bias is not None
            else torch.zeros(weight.shape[0], dtype=torch.float64)
        )
        return cls(weight, bias, pair(m.stride), padding)

    @classmethod
    def read_onnx(cls, r, node, ins, attrs, where):
        if len(ins) < 2:
            raise NetworkError(f"{where}: needs a tensor and a weight")
        weight = r.float_const(ins[1], "weight", where)
        if weight.dim() != 4:
            raise NetworkError(f"{where}: a weight of shape {tuple(weight.shape)}; only 2-D convolutions")
        if attrs.get("group", 1) != 1:
            raise NetworkError(f"{where}: group={attrs['group']} is not supported (only 1)")
        if any(d != 1 for d in attrs.get("dilations", [1, 1])):
            raise NetworkError(f"{where}: dilations={list(attrs['dilations'])} is not supported (only 1)")
        kernel = r.ints(attrs, "kernel_shape", weight.shape[2:], where)
        if kernel != tuple(weight.shape[2:]):
            raise NetworkError(f"{where}: kernel_shape {list(kernel)} differs from the weight's {list(weight.shape[2:])}")
        bias = r.float_const(ins[2], "bias", where) if len(ins) > 2 and ins[2] else \
            torch.zeros(weight.shape[0], dtype=torch.float64)
        if tuple(bias.shape) != (weight.shape[0],):
            raise NetworkError(f"{where}: a bias of shape {tuple(bias.shape)} for {weight.shape[0]} channels")
        stride = r.ints(attrs, "strides", (1, 1), where)
        r.chain.layer(r.record(cls, where, weight, bias, stride, r.pads(attrs, where)), where)

    # -- the chain's folds -------------------------------------------------------------------

    def absorb_affine(self, a, b, where):
        ac = per_channel(a, where, "scale")
        bc = per_channel(b, where, "shift")
        return Conv2d(ac[:, None, None, None] * self.weight, ac * self.bias + bc, self.stride, self.padding)

    def absorb_input(self, a, b, where):
        a = per_channel(a, where, "input normalisation's scale")
        b = per_channel(b, where, "input normalisation's shift")
        if tuple(self.padding) != (0, 0) and (b != 0).any():
            raise NetworkError(
                f"{where}: the input normalisation shifts the input and this Conv pads it with "
                f"zeros (padding {tuple(self.padding)}); folding the shift into the Conv would "
                "change its border outputs, so it is refused (normalise before the network, "
                "or use padding 0)"
            )
        weight = self.weight * a[None, :, None, None]
        bias = self.bias + (self.weight * b[None, :, None, None]).sum(dim=(1, 2, 3))
        return Conv2d(weight, bias, self.stride, self.padding)

    # -- bounds, torch, export ---------------------------------------------------------------

    def lower(self, in_shape, out_shape, nonneg, device, dtype):
        return [[BoundConv2d(self.weight, self.bias, self.stride, self.padding, in_shape, out_shape)]]

    def torch_module(self, device=None, dtype=None):
        o, c, kh, kw = self.weight.shape
        m = nn.Conv2d(c, o, (kh, kw), self.stride, self.padding, device=device, dtype=dtype)
        with torch.no_grad():
            m.weight.copy_(self.weight)
            m.bias.copy_(self.bias)
        return m

    def onnx_nodes(self, w, cur, i):
        o, _, kh, kw = self.weight.shape
        p = list(self.padding)
        out = f"h{i}"
        w.node("Conv", [cur, w.const(f"conv{i}.weight", self.weight.double().numpy()),
                        w.const(f"conv{i}.bias", self.bias.double().numpy())], [out], name=f"conv{i}",
               kernel_shape=[int(kh), int(kw)], strides=list(self.stride), pads=p + p)
        return out

    def segment_fold(self, clear, delta, slack_of):
        W, b = self.weight.double(), self.bias.double()
        conv = lambda x, w, bias: F.conv2d(x, w, bias, self.stride, self.padding)  # noqa: E731
        cl = torch.tensor(np.array(clear, dtype=np.float64))[None]
        d = torch.tensor(np.array(delta, dtype=np.float64))[None]
        slack = slack_of(int(W[0].numel()))
        return {"C": conv(cl, W, b)[0], "D": conv(d, W, None)[0],
                "slack_c": slack * conv(cl.abs(), W.abs(), b.abs())[0],
                "slack_d": slack * conv(d.abs(), W.abs(), None)[0]}

    def float_error(self, st):
        W, b = self.weight.double(), self.bias.double()
        st.affine(lambda y, w: F.conv2d(y, w, None, self.stride, self.padding), W,
                  b.reshape(1, -1, 1, 1), b.abs().reshape(1, -1, 1, 1), int(W[0].numel()))

    # -- simplification ----------------------------------------------------------------------

    def magnitude(self, h):
        return F.conv2d(h, self.weight.abs(), self.bias.abs(), self.stride, self.padding)

    def abs_apply(self, err):
        return F.conv2d(err, self.weight.abs(), None, self.stride, self.padding)

    def dead_outputs(self, threshold: float):
        return self.weight.flatten(1).abs().amax(dim=1) <= threshold

    def dead_reach(self, mag, dead):
        """|pre-activation - bias| of each dead output unit, worst over positions."""
        return F.conv2d(mag, self.weight[dead].abs(), None, self.stride, self.padding).amax(dim=(0, 2, 3))

    def keep_outputs(self, keep):
        return Conv2d(self.weight[keep].contiguous(), self.bias[keep].contiguous(), self.stride, self.padding)

    def absorb_inputs(self, dead, const, e):
        """Input channels ``dead`` replaced by the constants ``const`` (each within ``e``):
        (record, error injected into each output channel, the input channels kept), or None
        when the zero padding would make the constant wrong at the border."""
        if self.padding != (0, 0):
            return None
        wd = self.weight[:, dead]
        bias = self.bias + (wd.sum(dim=(2, 3)) @ const)
        inj = (wd.abs().sum(dim=(2, 3)) @ e).reshape(-1, 1, 1)
        keep = ~dead
        return Conv2d(self.weight[:, keep].contiguous(), bias, self.stride, self.padding), inj, keep


__all__ = ["Conv2d", "per_channel"]
