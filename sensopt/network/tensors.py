"""Tensors taken in from files, modules and graphs: checked before any layer holds them,
and the small text helpers every reader's messages share."""
from __future__ import annotations

import re

import torch
from torch import nn

from .errors import NetworkError


def checked_kind(what: str, t) -> torch.Tensor:
    """``t`` when it is a dense real floating-point tensor holding data, else NetworkError."""
    if not isinstance(t, torch.Tensor):
        raise NetworkError(f"{what} is a {type(t).__name__}, not a tensor")
    if t.is_nested:
        raise NetworkError(f"{what} is a nested tensor; only dense tensors are supported")
    if t.layout != torch.strided:
        raise NetworkError(
            f"{what} is a sparse tensor (layout {t.layout}); only dense tensors are supported"
        )
    if t.is_meta or t.device.type == "meta":
        raise NetworkError(f"{what} is a meta tensor (a shape without data)")
    if t.is_quantized:
        raise NetworkError(
            f"{what} is a quantized tensor (dtype {t.dtype}); expected a floating-point tensor"
        )
    if not t.is_floating_point():
        raise NetworkError(f"{what} has dtype {t.dtype}, expected a floating-point tensor")
    return t


def checked_float64(what: str, t: torch.Tensor) -> torch.Tensor:
    """``t`` (checked by :func:`checked_kind`) copied to float64 on the CPU, all finite."""
    checked_kind(what, t)
    t = t.detach().to(device="cpu", dtype=torch.float64).clone()
    bad = (~torch.isfinite(t)).sum().item()
    if bad:
        raise NetworkError(f"{what} holds {bad} NaN/inf value(s) of {t.numel()}")
    return t


def module_tensor(what: str, t: torch.Tensor) -> torch.Tensor:
    """A torch module's parameter or buffer as :func:`checked_float64` takes it; a lazy
    module's uninitialized parameter is refused by name."""
    if isinstance(t, (nn.parameter.UninitializedParameter, nn.parameter.UninitializedBuffer)):
        raise NetworkError(f"{what} is uninitialized (lazy module never run)")
    return checked_float64(what, t)


def shape_str(shape) -> str:
    return "(" + ", ".join(str(int(d)) for d in shape) + ")"


def numel(shape) -> int:
    n = 1
    for d in shape:
        n *= int(d)
    return n


def one_line(text: str, limit: int = 200) -> str:
    """An exception's text as one short line (terminal colours dropped, cut at ``limit``)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(text))
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


__all__ = ["checked_float64", "checked_kind", "module_tensor", "numel", "one_line", "shape_str"]
