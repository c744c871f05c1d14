"""The layer kinds and their registry.

Each kind is one class in one module of this package (``conv.py``, ``linear.py``,
``relu.py``, ``flatten.py``, ``pool.py``, ...), deriving from :class:`~.base.Layer`: the
record with its checks, forward and shape, its fingerprint line, how the readers recognise
it, how the chain folds it, how the bound engine lowers it, its torch module, its ONNX
form and float error for export, and its simplification rules (``base.py`` lists them).
Nothing outside a kind's module tests for that kind: every stage asks the record.

This module is the registry: :data:`KINDS` lists the kinds a Network holds, in the order
the readers try them. Adding a kind is a module here and one entry in :data:`KINDS`; the readers, the Network, the bound engine, the auto_LiRPA
back end and export find it through the lookups below and the record's own methods.
"""
from __future__ import annotations

from torch import nn

from .base import BATCH, Layer, plain
from .batchnorm import BatchNorm
from .conv import Conv2d
from .flatten import Flatten
from .linear import Linear
from .pool import AvgPool2d, MaxPool2d
from .activation import Atan, Clamp, Sigmoid, Tanh
from .relu import ReLU
from .residual import Concat, Residual

#: the layer kinds a Network holds
KINDS = (Conv2d, Linear, ReLU, Flatten, AvgPool2d, MaxPool2d, BatchNorm, Clamp, Tanh, Sigmoid, Atan, Residual, Concat)
#: torch modules that are the identity at eval time: every reader drops them
DROPPED = (nn.Identity, nn.Dropout, nn.Dropout1d, nn.Dropout2d, nn.Dropout3d, nn.AlphaDropout,
           nn.FeatureAlphaDropout)

LAYER_TYPES = KINDS  # what isinstance checks of a Network's layers take
#: every record the readers make, in the order they try them
READ = KINDS


def kind_named(name: str):
    """The kind (or folded record) called ``name`` (its class name), or None."""
    for kind in READ:
        if kind.kind() == name:
            return kind
    return None


def module_kind(module: nn.Module):
    """The kind that reads ``module`` (a plain instance of one of its ``torch_types``), or None."""
    for kind in READ:
        if any(plain(module, base, kind.torch_methods) for base in kind.torch_types):
            return kind
    return None


def dropped(module: nn.Module) -> bool:
    """``module`` is a plain Identity or Dropout (the identity at eval time)."""
    return any(plain(module, base) for base in DROPPED)


def torch_leaves() -> tuple:
    """Every module class a torch.fx trace keeps as one node."""
    return tuple(base for kind in READ for base in kind.torch_types) + DROPPED


def call_kind(target):
    """The kind a torch function ``target`` computes (``torch_calls``), or None."""
    for kind in READ:
        for fn in kind.torch_calls:
            if fn is target:
                return kind
    return None


def method_kind(name: str):
    """The kind a tensor method ``name`` computes (``torch_tensor_methods``), or None."""
    for kind in READ:
        if name in kind.torch_tensor_methods:
            return kind
    return None


def onnx_kind(op_type: str):
    """The kind that reads the ONNX op ``op_type``, or None."""
    for kind in READ:
        if op_type in kind.onnx_ops:
            return kind
    return None


def onnx_attributes() -> dict:
    """ONNX op type -> the attributes it may carry, for every op a kind reads."""
    return {op: attrs for kind in READ for op, attrs in kind.onnx_ops.items()}


def names() -> str:
    """The kinds a Network holds, for messages: 'Conv2d, Linear, ... and MaxPool2d'."""
    shown = [kind.kind() for kind in KINDS]
    return ", ".join(shown[:-1]) + " and " + shown[-1]


__all__ = ["BATCH", "DROPPED", "KINDS", "LAYER_TYPES", "READ", "Atan", "AvgPool2d", "BatchNorm", "Clamp",
           "Concat", "Conv2d", "Flatten", "Layer", "Linear", "MaxPool2d", "ReLU", "Residual", "Sigmoid", "Tanh", "call_kind", "dropped", "kind_named",
           "method_kind", "module_kind", "names", "onnx_attributes", "onnx_kind", "torch_leaves"]
