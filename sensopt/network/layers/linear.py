"""The Linear kind: a fully connected layer on a flattened sample."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import NetworkError
from ..ops import BoundLinear
from ..tensors import module_tensor
from .base import Layer, check_affine


@dataclass(frozen=True, eq=False)
class Linear(Layer):
    weight: torch.Tensor  # (out, in)
    bias: torch.Tensor  # (out,)

    tensor_fields = ("weight", "bias")
    torch_types = (nn.Linear,)
    onnx_ops = {"Gemm": {"alpha", "beta", "transA", "transB"}, "MatMul": set()}
    prunable = True
    absorbs_input = True

    def __post_init__(self):
        check_affine("Linear", self.weight, self.bias, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias)

    def out_shape(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        if len(shape) != 1 or shape[0] != self.weight.shape[1]:
            raise NetworkError(
                f"Linear expects {self.weight.shape[1]} inputs, gets shape {tuple(shape)}"
            )
        return (self.weight.shape[0],)

    def signature(self) -> str:
        return f"Linear(out={self.weight.shape[0]},in={self.weight.shape[1]})"

    def describe(self) -> str:
        return f"Linear({self.weight.shape[1]},{self.weight.shape[0]})"

    # -- readers -----------------------------------------------------------------------------

    @classmethod
    def from_torch(cls, m: nn.Linear, where: str) -> "Linear":
        label = f"Linear at {where}"
        weight = module_tensor(f"{label} weight", m.weight)
        bias = (
            module_tensor(f"{label} bias", m.bias)
            if m.bias is not None
            else torch.zeros(weight.shape[0], dtype=torch.float64)
        )
        return cls(weight, bias)

    @classmethod
    def read_onnx(cls, r, node, ins, attrs, where):
        if node.op_type == "Gemm":
            if attrs.get("transA", 0) != 0:
                raise NetworkError(f"{where}: transA={attrs['transA']} is not supported (only 0)")
            if len(ins) < 2:
                raise NetworkError(f"{where}: needs a tensor and a weight")
            if ins[0] in r.consts:
                raise NetworkError(f"{where}: multiplies a constant by the tensor (the tensor must be A)")
            r.needs_vector(where)
            b = r.float_const(ins[1], "weight B", where)
            if b.dim() != 2:
                raise NetworkError(f"{where}: B of shape {tuple(b.shape)} is not a matrix")
            weight = (b if attrs.get("transB", 0) else b.T) * float(attrs.get("alpha", 1.0))
            r.chain.layer(cls(weight.contiguous(), torch.zeros(weight.shape[0], dtype=torch.float64)), where)
            if len(ins) > 2 and ins[2]:
                c = r.float_const(ins[2], "bias C", where) * float(attrs.get("beta", 1.0))
                r.chain.arithmetic("add", c, where)
            return
        # MatMul by a constant
        if len(ins) != 2:
            raise NetworkError(f"{where}: needs a tensor and a weight")
        if ins[0] in r.consts:
            raise NetworkError(f"{where}: multiplies a constant by the tensor (the tensor must come first)")
        r.needs_vector(where)
        b = r.float_const(ins[1], "weight", where)
        if b.dim() != 2:
            raise NetworkError(f"{where}: a weight of shape {tuple(b.shape)} is not a matrix")
        r.chain.layer(cls(b.T.contiguous(), torch.zeros(b.shape[1], dtype=torch.float64)), where)

    # -- the chain's folds -------------------------------------------------------------------

    def absorb_affine(self, a, b, where):
        return Linear(a[:, None] * self.weight, a * self.bias + b)

    def absorb_input(self, a, b, where):
        a, b = a.reshape(-1), b.reshape(-1)
        return Linear(self.weight * a[None, :], self.bias + self.weight @ b)

    # -- bounds, torch, export ---------------------------------------------------------------

    def lower(self, in_shape, out_shape, nonneg, device, dtype):
        return [[BoundLinear(self.weight, self.bias, in_shape, out_shape)]]

    def torch_module(self, device=None, dtype=None):
        m = nn.Linear(self.weight.shape[1], self.weight.shape[0], device=device, dtype=dtype)
        with torch.no_grad():
            m.weight.copy_(self.weight)
            m.bias.copy_(self.bias)
        return m

    def onnx_nodes(self, w, cur, i):
        out = f"h{i}"
        w.node("Gemm", [cur, w.const(f"fc{i}.weight", self.weight.double().numpy()),
                        w.const(f"fc{i}.bias", self.bias.double().numpy())], [out], name=f"fc{i}", transB=1)
        return out

    def float_error(self, st):
        W, b = self.weight.double(), self.bias.double()
        st.affine(lambda y, w: F.linear(y, w), W, b[None], b.abs()[None], int(W.shape[1]))

    # -- simplification ----------------------------------------------------------------------

    def magnitude(self, h):
        return F.linear(h, self.weight.abs(), self.bias.abs())

    def abs_apply(self, err):
        return F.linear(err, self.weight.abs())

    def dead_outputs(self, threshold: float):
        return self.weight.flatten(1).abs().amax(dim=1) <= threshold

    def dead_reach(self, mag, dead):
        """|pre-activation - bias| of each dead output unit."""
        return F.linear(mag, self.weight[dead].abs()).amax(dim=0)

    def keep_outputs(self, keep):
        return Linear(self.weight[keep].contiguous(), self.bias[keep].contiguous())

    def absorb_inputs(self, dead, const, e):
        """Input columns ``dead`` replaced by the constants ``const`` (each within ``e``):
        (record, error injected into each output, the columns kept)."""
        wd = self.weight[:, dead]
        bias = self.bias + wd @ const
        inj = wd.abs() @ e
        return Linear(self.weight[:, ~dead].contiguous(), bias), inj, ~dead


__all__ = ["Linear"]
