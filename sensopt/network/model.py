"""The network under verification: a plain sequence of concrete layers.

A :class:`Network` is what every later stage reads. Its layers are the frozen records of
``sensopt.network.layers`` (float64 tensors); ``Network.forward`` is the reference
evaluation that witnesses are replayed on, and :func:`weights_sha256` its fingerprint.
The readers (state dicts, torch modules, torch.fx, ONNX) live in their own modules.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Sequence

import torch

from ..core import params
from .errors import NetworkError
from .layers import KINDS, LAYER_TYPES, Layer, names
from .tensors import numel


def _require_sample_memory(what: str, shape) -> None:
    """One sample of ``shape`` in float64 must fit the memory rule; the bound engine holds
    many such per batch, so a shape that does not is refused before anything is made."""
    params.require_memory(f"{what}, one sample of shape {tuple(shape)} in float64,", 8 * numel(shape),
                          NetworkError)


@dataclass(frozen=True, eq=False)
class Network:
    """A feed-forward network (ReLU and the other activation kinds, identity skips) with one scalar
    output (steering, network units)."""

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
        if min(shape) < 1:
            raise NetworkError(f"input_shape must be (C,H,W) of sizes >= 1, got {self.input_shape}")
        shapes = [shape]
        _require_sample_memory("the input", shape)
        for i, layer in enumerate(self.layers):
            if not isinstance(layer, LAYER_TYPES):
                kind = type(layer)
                raise NetworkError(
                    f"unsupported layer {kind.__name__} at {i} ({kind.__module__}.{kind.__qualname__}); "
                    f"a Network holds sensopt.network.layers {names()} records"
                )
            shape = layer.out_shape(shape)
            _require_sample_memory(f"the output of layer {i} ({type(layer).__name__})", shape)
            shapes.append(shape)
        if numel(shape) != 1:
            raise NetworkError(f"the network must end in one output, it ends in shape {shape}")
        object.__setattr__(self, "input_shape", shapes[0])
        object.__setattr__(self, "shapes", tuple(shapes))

    def _first_tensor(self):
        for layer in self.layers:
            tensors = layer.tensors()
            if tensors:
                return tensors[0]
        return None

    @property
    def device(self) -> torch.device:
        t = self._first_tensor()
        return torch.device("cpu") if t is None else t.device

    @property
    def dtype(self) -> torch.dtype:
        t = self._first_tensor()
        return torch.float64 if t is None else t.dtype

    def relu_count(self) -> int:
        return sum(layer.relu_units(shape) for layer, shape in zip(self.layers, self.shapes))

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
        return Network(tuple(layer.to(device, dtype) for layer in self.layers), self.input_shape, self.name)

    def fingerprint(self) -> str:
        """sha256 of the layer structure and all parameters (float64); see weights_sha256."""
        return weights_sha256(self)

    def describe(self) -> str:
        return " ".join(layer.describe() for layer in self.layers)


def network_from_layers(layers: Sequence[Layer], input_shape, name: str = "") -> Network:
    """Build a float64 Network from layer records (tensors are copied to float64)."""
    out = []
    for i, layer in enumerate(layers):
        if isinstance(layer, LAYER_TYPES):
            layer = layer.as_float64(f"{type(layer).__name__} at {i}")
        out.append(layer)
    return Network(tuple(out), tuple(input_shape), name)


def weights_sha256(network: Network) -> str:
    """Hex sha256 over the input shape, each layer's structure and its parameters.

    Parameters enter in layer order (for each layer its ``tensor_fields``: weight, then
    bias) as little-endian float64 bytes, so the digest does not depend on device or
    storage dtype, only on the values. The network's name is not part of it.
    """
    h = hashlib.sha256()
    h.update(b"sensopt-network-v1\n")
    h.update(f"input={tuple(network.input_shape)}\n".encode())
    for layer in network.layers:
        h.update(layer.signature().encode() + b"\n")
        for t in layer.tensors():
            arr = t.detach().to(device="cpu", dtype=torch.float64).contiguous().numpy()
            h.update(arr.astype("<f8", copy=False).tobytes())
    return h.hexdigest()


__all__ = ["KINDS", "LAYER_TYPES", "Network", "NetworkError", "network_from_layers", "weights_sha256"]
