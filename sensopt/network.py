"""The network under verification: a plain sequence of concrete layers.

A :class:`Network` is what every later stage reads. Its layers are small frozen records
holding float64 tensors; ``Network.forward`` is the reference evaluation that witnesses
are replayed on. Loading (state dicts, torch modules, architecture specs) lives below the
data model in this file.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence, Union

import torch
import torch.nn.functional as F


class NetworkError(ValueError):
    """A network, architecture or checkpoint that sensopt cannot use (one-line message)."""


def _pair(v) -> tuple[int, int]:
    if isinstance(v, int):
        return (v, v)
    a, b = v
    return (int(a), int(b))


@dataclass(frozen=True, eq=False)
class Conv2d:
    weight: torch.Tensor  # (out, in, kh, kw)
    bias: torch.Tensor  # (out,)
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)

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


@dataclass(frozen=True, eq=False)
class Linear:
    weight: torch.Tensor  # (out, in)
    bias: torch.Tensor  # (out,)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias)

    def out_shape(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        if len(shape) != 1 or shape[0] != self.weight.shape[1]:
            raise NetworkError(
                f"Linear expects {self.weight.shape[1]} inputs, gets shape {tuple(shape)}"
            )
        return (self.weight.shape[0],)


@dataclass(frozen=True)
class ReLU:
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x)

    def out_shape(self, shape):
        return tuple(shape)


@dataclass(frozen=True)
class Flatten:
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(1)

    def out_shape(self, shape):
        n = 1
        for d in shape:
            n *= d
        return (n,)


@dataclass(frozen=True)
class AvgPool2d:
    kernel: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int] = (0, 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # count_include_pad=True keeps the layer one fixed linear map.
        return F.avg_pool2d(x, self.kernel, self.stride, self.padding, count_include_pad=True)

    def out_shape(self, shape):
        c, h, w = shape
        ho = (h + 2 * self.padding[0] - self.kernel[0]) // self.stride[0] + 1
        wo = (w + 2 * self.padding[1] - self.kernel[1]) // self.stride[1] + 1
        if ho < 1 or wo < 1:
            raise NetworkError(f"AvgPool2d kernel {self.kernel} does not fit a {h}x{w} input")
        return (c, ho, wo)


Layer = Union[Conv2d, Linear, ReLU, Flatten, AvgPool2d]
AFFINE = (Conv2d, Linear, AvgPool2d, Flatten)


@dataclass(frozen=True, eq=False)
class Network:
    """A feed-forward ReLU network with one scalar output (steering, network units)."""

    layers: tuple
    input_shape: tuple[int, int, int]
    name: str = ""
    shapes: tuple = field(init=False, repr=False)

    def __post_init__(self):
        if not self.layers:
            raise NetworkError("a network needs at least one layer")
        shape = tuple(int(d) for d in self.input_shape)
        if len(shape) != 3:
            raise NetworkError(f"input_shape must be (C,H,W), got {self.input_shape}")
        shapes = [shape]
        for layer in self.layers:
            if not isinstance(layer, (Conv2d, Linear, ReLU, Flatten, AvgPool2d)):
                raise NetworkError(f"unsupported layer {type(layer).__name__}")
            shape = layer.out_shape(shape)
            shapes.append(shape)
        n_out = 1
        for d in shape:
            n_out *= d
        if n_out != 1:
            raise NetworkError(f"the network must end in one output, it ends in shape {shape}")
        object.__setattr__(self, "input_shape", shapes[0])
        object.__setattr__(self, "shapes", tuple(shapes))

    @property
    def device(self) -> torch.device:
        for layer in self.layers:
            if hasattr(layer, "weight"):
                return layer.weight.device
        return torch.device("cpu")

    @property
    def dtype(self) -> torch.dtype:
        for layer in self.layers:
            if hasattr(layer, "weight"):
                return layer.weight.dtype
        return torch.float64

    def relu_count(self) -> int:
        n = 0
        for layer, shape in zip(self.layers, self.shapes[1:]):
            if isinstance(layer, ReLU):
                k = 1
                for d in shape:
                    k *= d
                n += k
        return n

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Evaluate on a batch (N,C,H,W); returns (N,) in the network's dtype."""
        if x.dim() == 3:
            x = x.unsqueeze(0)
        if tuple(x.shape[1:]) != self.input_shape:
            raise NetworkError(
                f"input of shape {tuple(x.shape[1:])} does not match the network's {self.input_shape}"
            )
        x = x.to(device=self.device, dtype=self.dtype)
        for layer in self.layers:
            x = layer.forward(x)
        return x.reshape(x.shape[0])

    __call__ = forward

    def to(self, device=None, dtype=None) -> "Network":
        def move(t):
            return t.to(device=device or t.device, dtype=dtype or t.dtype)

        layers = []
        for layer in self.layers:
            if isinstance(layer, Conv2d):
                layer = Conv2d(move(layer.weight), move(layer.bias), layer.stride, layer.padding)
            elif isinstance(layer, Linear):
                layer = Linear(move(layer.weight), move(layer.bias))
            layers.append(layer)
        return Network(tuple(layers), self.input_shape, self.name)

    def describe(self) -> str:
        parts = []
        for layer in self.layers:
            if isinstance(layer, Conv2d):
                o, i, kh, kw = layer.weight.shape
                parts.append(f"Conv2d({i},{o},{kh}x{kw},s{layer.stride[0]})")
            elif isinstance(layer, Linear):
                parts.append(f"Linear({layer.weight.shape[1]},{layer.weight.shape[0]})")
            else:
                parts.append(type(layer).__name__)
        return " ".join(parts)


def network_from_layers(layers: Sequence[Layer], input_shape, name: str = "") -> Network:
    """Build a float64 Network from layer records (tensors are copied to float64)."""
    out = []
    for layer in layers:
        if isinstance(layer, Conv2d):
            layer = Conv2d(
                layer.weight.detach().to(torch.float64).clone(),
                layer.bias.detach().to(torch.float64).clone(),
                _pair(layer.stride),
                _pair(layer.padding),
            )
        elif isinstance(layer, Linear):
            layer = Linear(
                layer.weight.detach().to(torch.float64).clone(),
                layer.bias.detach().to(torch.float64).clone(),
            )
        out.append(layer)
    return Network(tuple(out), tuple(input_shape), name)
