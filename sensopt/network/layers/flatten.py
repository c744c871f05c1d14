"""The Flatten kind: one sample (C, H, W) as a vector, channel-major; values unchanged."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..errors import NetworkError
from ..ops import BoundFlatten
from .base import BATCH, Layer


@dataclass(frozen=True)
class Flatten(Layer):
    torch_types = (nn.Flatten,)
    onnx_ops = {"Flatten": {"axis"}}
    reshape_only = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(1)

    def out_shape(self, shape):
        n = 1
        for d in shape:
            n *= d
        return (n,)

    @classmethod
    def from_torch(cls, module: nn.Flatten, where):
        if module.start_dim != 1 or module.end_dim != -1:
            raise NetworkError(
                f"Flatten at {where}: start_dim={module.start_dim}, end_dim={module.end_dim} "
                "is not supported (only 1, -1)"
            )
        return cls()

    @classmethod
    def trace_module(cls, reader, module, at, where):
        reader.flatten(module.start_dim, module.end_dim, where)  # a flatten of it all squeezes

    @classmethod
    def read_onnx(cls, r, node, ins, attrs, where):
        rank = len(r.chain.shape) + 1
        axis = int(attrs.get("axis", 1))
        if not -rank <= axis < rank or axis % rank != 1:
            raise NetworkError(f"{where}: axis={axis} is not supported (only 1: per sample)")
        r.chain.reshape([BATCH, -1], where)

    def carry_input(self, a, b):
        return a.reshape(-1), b.reshape(-1)

    def lower(self, in_shape, out_shape, nonneg, device, dtype):
        return [[BoundFlatten(in_shape, out_shape)]]

    def nonneg_after(self, nonneg):
        return nonneg

    def torch_module(self, device=None, dtype=None):
        return nn.Flatten()

    def onnx_nodes(self, w, cur, i):
        w.node("Flatten", [cur], [f"h{i}"], name=f"flatten{i}", axis=1)
        return f"h{i}"

    def float_error(self, st):
        st.linear(lambda t: t.flatten(1))  # exact, moves values

    def magnitude(self, h):
        return self.forward(h)

    def abs_apply(self, err):
        return self.forward(err)

    def expand_units(self, values, in_shape):
        """Per channel of a (C, H, W) input to per column of the output (channel-major)."""
        if len(in_shape) != 3:
            return None
        return values.repeat_interleave(in_shape[1] * in_shape[2])


__all__ = ["Flatten"]
