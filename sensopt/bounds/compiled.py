"""A network prepared for bounding: affine blocks separated by ReLUs.

``compile_network`` turns a :class:`~sensopt.network.Network` into blocks
``z_1 = A_1 x``, ``z_k = A_k relu(z_{k-1})``, the output being ``z_K``. Each block is a
chain of bounded affine operators (``affine.py``); consecutive affine layers belong to one
block, so the first block is exact on a segment: ``z_1(s) = A_1 clear + s A_1' (cond - clear)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..network import AFFINE, Network, NetworkError, ReLU
from .affine import BoundAffine, BoundAvgPool2d, BoundConv2d, BoundFlatten, bound_affine


@dataclass
class Block:
    ops: list  # list[BoundAffine]
    in_shape: tuple
    out_shape: tuple

    @property
    def size(self) -> int:
        n = 1
        for d in self.out_shape:
            n *= d
        return n

    @property
    def spatial(self) -> bool:
        """Only window operators (Conv2d, AvgPool2d): backward passes can stay windowed."""
        return bool(self.ops) and all(isinstance(op, (BoundConv2d, BoundAvgPool2d)) for op in self.ops)

    def backward_window(self, lam, window):
        """Windowed ``backward``: lam (R, C, h, w) on an output window -> input window."""
        const = lam.new_zeros(lam.shape[0])
        for op in reversed(self.ops):
            const = const + op.bias_dot(lam)
            lam, window = op.vjp_window(lam, window)
        return lam, window, const

    @property
    def chained(self) -> bool:
        """More than one operator that changes values (Flatten only reshapes)."""
        return sum(not isinstance(op, BoundFlatten) for op in self.ops) > 1

    def apply(self, x):
        for op in self.ops:
            x = op.apply(x)
        return x

    def apply_linear(self, x):
        for op in self.ops:
            x = op.apply_linear(x)
        return x

    def apply_abs(self, x):
        for op in self.ops:
            x = op.apply_abs(x)
        return x

    def backward(self, lam):
        """lam (R, *out_shape) -> (lam A, lam . bias) with lam A shaped (R, *in_shape)."""
        const = lam.new_zeros(lam.shape[0])
        for op in reversed(self.ops):
            const = const + op.bias_dot(lam)
            lam = op.vjp(lam)
        return lam, const

    def fan_in(self) -> int:
        n = 1
        for op in self.ops:
            n = max(n, op.fan_in())
        return n


@dataclass
class CompiledNetwork:
    blocks: list  # list[Block]; a ReLU follows every block but the last
    input_shape: tuple
    device: torch.device
    dtype: torch.dtype

    @property
    def depth(self) -> int:
        return len(self.blocks)

    def forward(self, x):
        for i, block in enumerate(self.blocks):
            x = block.apply(x)
            if i < len(self.blocks) - 1:
                x = torch.relu(x)
        return x.reshape(x.shape[0])


def compile_network(network: Network) -> CompiledNetwork:
    device, dtype = network.device, network.dtype
    blocks: list[Block] = []
    ops: list[BoundAffine] = []
    block_in = network.shapes[0]
    for layer, in_shape, out_shape in zip(network.layers, network.shapes[:-1], network.shapes[1:]):
        if isinstance(layer, ReLU):
            if not ops and blocks:
                continue  # relu(relu(z)) = relu(z)
            blocks.append(Block(ops, block_in, in_shape))
            ops, block_in = [], in_shape
        elif isinstance(layer, AFFINE):
            ops.append(bound_affine(layer, in_shape, out_shape, device, dtype))
        else:  # Network already refuses these; keep the engine honest anyway
            raise NetworkError(f"unsupported layer {type(layer).__name__}")
    blocks.append(Block(ops, block_in, network.shapes[-1]))
    return CompiledNetwork(blocks, network.shapes[0], device, dtype)
