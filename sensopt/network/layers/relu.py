"""The ReLU kind: what the bound engine puts between its blocks and relaxes (``bounds/relu.py``), as it
relaxes the smooth maps of ``activation.py``."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import NetworkError
from ..tensors import numel
from .base import Layer


def _sig_relu(input, inplace=False):
    pass


@dataclass(frozen=True)
class ReLU(Layer):
    torch_types = (nn.ReLU,)
    torch_calls = (torch.relu, F.relu, torch.relu_, F.relu_)
    torch_tensor_methods = ("relu", "relu_")
    onnx_ops = {"Relu": set()}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x)

    def out_shape(self, shape):
        return tuple(shape)

    @classmethod
    def from_torch(cls, module, where):
        return cls()

    @classmethod
    def from_call(cls, reader, name, args, kwargs, where):
        if reader.bind(_sig_relu, args, kwargs, where)["input"] is not reader.LIVE:
            raise NetworkError(f"unsupported {where}")
        reader.chain.layer(cls(), where)

    @classmethod
    def read_onnx(cls, r, node, ins, attrs, where):
        r.chain.layer(cls(), where)

    def lower(self, in_shape, out_shape, nonneg, device, dtype):
        return [[], []]  # no operator: the ReLU between two stages

    def nonneg_after(self, nonneg):
        return True

    def relu_units(self, in_shape):
        return numel(in_shape)

    def torch_module(self, device=None, dtype=None):
        return nn.ReLU()

    def onnx_nodes(self, w, cur, i):
        w.node("Relu", [cur], [f"h{i}"], name=f"relu{i}")
        return f"h{i}"

    def float_error(self, st):
        st.relu()

    def magnitude(self, h):
        return self.forward(h)

    def abs_apply(self, err):
        return self.forward(err)  # 1-Lipschitz


__all__ = ["ReLU"]
