"""torch modules converted to a Network: a plain ``nn.Sequential`` walked module by module,
anything else traced with torch.fx (``tracing.py``)."""
from __future__ import annotations

import torch
from torch import nn

from . import layers
from .errors import NetworkError
from .layers.base import plain
from .model import Network
from .tracing import from_traced


def _walk(module: nn.Module, where: str, out: list) -> None:
    if getattr(module, "_forward_hooks", None) or getattr(module, "_forward_pre_hooks", None):
        # e.g. the old-style weight_norm recomputes the weight in a pre-hook
        raise NetworkError(
            f"{type(module).__name__} at {where or '<root>'} has forward hooks, "
            "which a converted network would not run"
        )
    if plain(module, nn.Sequential):
        for child_name, child in module.named_children():
            _walk(child, f"{where}.{child_name}" if where else child_name, out)
        return
    at = where or "<root>"
    kind = layers.module_kind(module)
    if kind is None:
        if layers.dropped(module):
            return
        raise NetworkError(f"unsupported layer {type(module).__name__} at {at}")
    record = kind.from_torch(module, at)
    merged = record.fold_into(out[-1] if out else None, at)
    if merged is not None:
        out[-1] = merged
    else:
        out.append(record)


def from_module(module: nn.Module, input_shape, name: str = "") -> Network:
    """Convert a torch module to a float64 Network, in eval semantics.

    A (possibly nested) ``nn.Sequential`` is walked module by module, each read by the
    layer kind whose torch module it is (``sensopt.network.layers``). Accepted: Conv2d
    (dilation 1, groups 1, zero padding), Linear, ReLU, Flatten (from dim 1), AvgPool2d
    (count_include_pad=True, ceil_mode=False), MaxPool2d (ceil_mode=False, dilation 1),
    Identity and Dropout (dropped), BatchNorm2d / BatchNorm1d (their running statistics,
    folded into the Conv2d / Linear right before them; ``layers/batchnorm.py`` says what
    else). Any other module (one with
    its own ``forward``) is traced with torch.fx (:func:`sensopt.network.tracing.from_traced`).
    The module itself is not modified.
    """
    if not isinstance(module, nn.Module):
        raise NetworkError(f"from_module needs a torch.nn.Module, got {type(module).__name__}")
    if not plain(module, nn.Sequential):
        return from_traced(module, input_shape, name)
    records: list = []
    with torch.no_grad():
        _walk(module, "", records)
    if not records:
        raise NetworkError("the module has no layers left after dropping Identity/Dropout")
    try:
        return Network(tuple(records), tuple(input_shape), name)
    except NetworkError as exc:
        raise NetworkError(f"module does not fit input {tuple(input_shape)}: {exc}") from None


__all__ = ["from_module"]
