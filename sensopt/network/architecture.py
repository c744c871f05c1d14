"""Architecture specs for the seed paper's steering students.

A student is ``n`` convolutions (no padding, square kernels and strides), each followed by
a ReLU, then a flatten, then fully connected layers each followed by a ReLU, then one
final ``Linear(., 1)``. Checkpoints hold only weights, so the strides and the input size
have to be declared; :class:`StudentArch` is that declaration.

Three ways to write one (all accepted by :func:`parse_arch`):

* a preset name: ``s_clear_84x28``, ``s_mixed_84x28``, ``s_clear_168x56``, ``s_mixed_168x56``;
* one short string: ``student:c=8,16,16;fc=32`` with optional ``k=5,5,3``, ``s=2,2,2``
  and ``in=3x28x84`` (these defaults are the paper's);
* a path to a ``.toml`` file with a ``[student]`` table (``channels``, ``kernels``,
  ``strides``, ``fc``, ``input``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Union

import torch

from ..core.compat import read_toml
from .checkpoint import key_list
from .errors import NetworkError
from .layers import Conv2d, Flatten, Linear, ReLU
from .model import Network
from .tensors import checked_float64, checked_kind, shape_str

__all__ = ["StudentArch", "PRESETS", "from_state_dict", "parse_arch", "parse_arch_string", "load_arch_toml"]


def _int_tuple(what: str, value, *, allow_empty: bool = False) -> tuple[int, ...]:
    if isinstance(value, (int, str)) and not isinstance(value, bool):
        value = (value,)
    try:
        items = tuple(value)
    except TypeError:
        raise NetworkError(f"{what} must be a list of positive integers, got {value!r}") from None
    out = []
    for v in items:
        if isinstance(v, bool) or not isinstance(v, int):
            raise NetworkError(f"{what} must hold positive integers, got {v!r}")
        if v < 1:
            raise NetworkError(f"{what} must hold positive integers, got {v}")
        out.append(int(v))
    if not out and not allow_empty:
        raise NetworkError(f"{what} must not be empty")
    return tuple(out)


@dataclass(frozen=True)
class StudentArch:
    """The student family: conv layers (+ReLU), flatten, FC layers (+ReLU), Linear(., 1)."""

    channels: tuple[int, ...]
    kernels: tuple[int, ...] = (5, 5, 3)
    strides: tuple[int, ...] = (2, 2, 2)
    fc: tuple[int, ...] = (32,)
    input_shape: tuple[int, int, int] = (3, 28, 84)

    def __post_init__(self):
        channels = _int_tuple("channels", self.channels)
        kernels = _int_tuple("kernels", self.kernels)
        strides = _int_tuple("strides", self.strides)
        fc = _int_tuple("fc", self.fc, allow_empty=True)
        shape = _int_tuple("input_shape", self.input_shape)
        if len(kernels) != len(channels):
            raise NetworkError(
                f"kernels has {len(kernels)} entries but channels has {len(channels)}"
            )
        if len(strides) != len(channels):
            raise NetworkError(
                f"strides has {len(strides)} entries but channels has {len(channels)}"
            )
        if len(shape) != 3:
            raise NetworkError(f"input must be C,H,W (3 numbers), got {len(shape)}")
        for name, value in (
            ("channels", channels),
            ("kernels", kernels),
            ("strides", strides),
            ("fc", fc),
            ("input_shape", shape),
        ):
            object.__setattr__(self, name, value)
        self.conv_shapes()  # raises when the input is too small for the kernels

    # -- geometry -------------------------------------------------------------------------

    def conv_shapes(self) -> tuple[tuple[int, int, int], ...]:
        """Output shape (C,H,W) of every convolution, in order."""
        _, h, w = self.input_shape
        out = []
        for i, (c, k, s) in enumerate(zip(self.channels, self.kernels, self.strides)):
            if h < k or w < k:
                raise NetworkError(
                    f"input {_shape_text(self.input_shape)} is too small: conv layer {i + 1} "
                    f"(kernel {k}) gets a {h}x{w} map"
                )
            h = (h - k) // s + 1
            w = (w - k) // s + 1
            out.append((c, h, w))
        return tuple(out)

    @property
    def flat_features(self) -> int:
        c, h, w = self.conv_shapes()[-1]
        return c * h * w

    def relu_count(self) -> int:
        return sum(c * h * w for c, h, w in self.conv_shapes()) + sum(self.fc)

    def state_dict_layout(self) -> dict[str, tuple[int, ...]]:
        """Expected state dict: key -> shape, keys ``conv.{2i}.*`` and ``fc.{2j}.*``."""
        layout: dict[str, tuple[int, ...]] = {}
        c_in = self.input_shape[0]
        for i, (c, k) in enumerate(zip(self.channels, self.kernels)):
            layout[f"conv.{2 * i}.weight"] = (c, c_in, k, k)
            layout[f"conv.{2 * i}.bias"] = (c,)
            c_in = c
        n_in = self.flat_features
        for j, n in enumerate(self.fc + (1,)):
            layout[f"fc.{2 * j}.weight"] = (n, n_in)
            layout[f"fc.{2 * j}.bias"] = (n,)
            n_in = n
        return layout

    def spec(self) -> str:
        """The canonical one-line string form (parses back to an equal StudentArch)."""
        def join(t):
            return ",".join(str(v) for v in t)

        fc = join(self.fc) if self.fc else "none"
        return (
            f"student:c={join(self.channels)};k={join(self.kernels)};s={join(self.strides)};"
            f"fc={fc};in={_shape_text(self.input_shape)}"
        )

    # -- weights --------------------------------------------------------------------------

    def torch_module(self) -> torch.nn.Module:
        """A trainable float32 torch module whose ``state_dict`` has exactly this layout."""
        return _StudentModule(self)

    def build(self, state_dict: Mapping[str, torch.Tensor], name: str = "") -> Network:
        """Check ``state_dict`` against :meth:`state_dict_layout` and build the Network."""
        return from_state_dict(state_dict, self, name=name)

    def _assemble(self, tensors: Mapping[str, torch.Tensor], name: str = "") -> Network:
        # ``tensors`` has already been checked and converted by from_state_dict.
        layers: list = []
        for i, s in enumerate(self.strides):
            key = f"conv.{2 * i}"
            conv = Conv2d(tensors[f"{key}.weight"], tensors[f"{key}.bias"], (s, s), (0, 0))
            layers += [conv, ReLU()]
        layers.append(Flatten())
        n_fc = len(self.fc)
        for j in range(n_fc + 1):
            key = f"fc.{2 * j}"
            layers.append(Linear(tensors[f"{key}.weight"], tensors[f"{key}.bias"]))
            if j < n_fc:
                layers.append(ReLU())
        return Network(tuple(layers), self.input_shape, name)


class _StudentModule(torch.nn.Module):
    def __init__(self, arch: StudentArch):
        super().__init__()
        conv, c_in = [], arch.input_shape[0]
        for c, k, s in zip(arch.channels, arch.kernels, arch.strides):
            conv += [torch.nn.Conv2d(c_in, c, k, s), torch.nn.ReLU()]
            c_in = c
        fc, n_in = [], arch.flat_features
        for n in arch.fc:
            fc += [torch.nn.Linear(n_in, n), torch.nn.ReLU()]
            n_in = n
        fc.append(torch.nn.Linear(n_in, 1))
        self.conv = torch.nn.Sequential(*conv)
        self.fc = torch.nn.Sequential(*fc)

    def forward(self, x):
        return self.fc(self.conv(x).flatten(1)).squeeze(1)


def _shape_text(shape) -> str:
    return "x".join(str(d) for d in shape)


PRESETS: dict[str, StudentArch] = {
    "s_clear_84x28": StudentArch(channels=(8, 16, 16), fc=(32,)),
    "s_mixed_84x28": StudentArch(channels=(24, 48, 48), fc=(96,)),
    "s_clear_168x56": StudentArch(channels=(16, 32, 32), fc=(64,), input_shape=(3, 56, 168)),
    "s_mixed_168x56": StudentArch(channels=(32, 64, 64), fc=(128,), input_shape=(3, 56, 168)),
}

_STRING_KEYS = {"c": "channels", "k": "kernels", "s": "strides", "fc": "fc", "in": "input_shape"}


def _numbers(key: str, text: str, sep: str) -> tuple[int, ...]:
    parts = [p.strip() for p in text.split(sep)]
    out = []
    for p in parts:
        if not (p.isascii() and p.isdigit()):
            raise NetworkError(f"bad number {p!r} in {key}={text}")
        out.append(int(p))
    return tuple(out)


def parse_arch_string(text: str) -> StudentArch:
    """Parse ``student:c=8,16,16;fc=32[;k=5,5,3][;s=2,2,2][;in=3x28x84]``."""
    head, sep, body = text.strip().partition(":")
    if not sep or head.strip().lower() != "student":
        raise NetworkError(f"architecture string must start with 'student:', got {text!r}")
    fields: dict[str, tuple[int, ...]] = {}
    for item in body.split(";"):
        item = item.strip()
        if not item:
            continue
        key, eq, value = item.partition("=")
        key = key.strip().lower()
        value = value.strip()
        if not eq:
            raise NetworkError(f"expected key=value in architecture string, got {item!r}")
        if key not in _STRING_KEYS:
            raise NetworkError(f"unknown key {key!r} in architecture string (use c, k, s, fc, in)")
        name = _STRING_KEYS[key]
        if name in fields:
            raise NetworkError(f"key {key!r} given twice in architecture string")
        if key == "fc" and value.lower() == "none":
            fields[name] = ()
        elif key == "in":
            dims = _numbers(key, value, "x")
            if len(dims) != 3:
                raise NetworkError(f"in must be CxHxW, got in={value}")
            fields[name] = dims
        else:
            fields[name] = _numbers(key, value, ",")
    if "channels" not in fields:
        raise NetworkError("architecture string needs c=... (conv channels)")
    return StudentArch(**fields)


_TOML_KEYS = {"channels", "kernels", "strides", "fc", "input"}


def load_arch_toml(path: Union[str, os.PathLike]) -> StudentArch:
    """Read a ``[student]`` table (channels, kernels, strides, fc, input) from a TOML file."""
    path = Path(path)
    if not os.path.lexists(path):
        raise NetworkError(f"architecture file {path} not found")
    data = read_toml(path, NetworkError, what="architecture file", invalid="invalid TOML")
    table = data.get("student")
    if not isinstance(table, dict):
        raise NetworkError(f"{path}: needs a [student] table")
    unknown = sorted(set(table) - _TOML_KEYS)
    if unknown:
        raise NetworkError(
            f"{path}: unknown key(s) {', '.join(unknown)} in [student] "
            f"(use {', '.join(sorted(_TOML_KEYS))})"
        )
    if "channels" not in table:
        raise NetworkError(f"{path}: [student] needs channels")
    fields = {("input_shape" if k == "input" else k): v for k, v in table.items()}
    try:
        return StudentArch(**fields)
    except NetworkError as exc:
        raise NetworkError(f"{path}: {exc}") from None


def parse_arch(spec: Union[str, os.PathLike, StudentArch]) -> StudentArch:
    """A StudentArch from a preset name, a ``student:...`` string or a ``.toml`` path."""
    if isinstance(spec, StudentArch):
        return spec
    if isinstance(spec, os.PathLike):
        return load_arch_toml(spec)
    if not isinstance(spec, str):
        raise NetworkError(
            f"an architecture is a preset, a string or a .toml path, got {type(spec).__name__}"
        )
    text = spec.strip()
    if text.lower().endswith(".toml"):
        return load_arch_toml(text)
    if ":" in text or "=" in text:
        return parse_arch_string(text)
    preset = PRESETS.get(text.lower())
    if preset is None:
        raise NetworkError(
            f"unknown architecture preset {text!r} (presets: {', '.join(PRESETS)}; "
            f"or 'student:c=...;fc=...', or a .toml file)"
        )
    return preset


def from_state_dict(state_dict: Mapping[str, torch.Tensor], arch, name: str = "") -> Network:
    """Check ``state_dict`` against ``arch`` (StudentArch, preset, string or .toml path).

    Every expected key must be present, no other key may be, every shape must match and
    every value must be finite; tensors are copied to float64 on the CPU.
    """
    arch = parse_arch(arch)
    layout = arch.state_dict_layout()
    if not isinstance(state_dict, Mapping):
        raise NetworkError(f"a state dict is a mapping of tensors, got {type(state_dict).__name__}")
    missing = [k for k in layout if k not in state_dict]
    unexpected = [k for k in state_dict if k not in layout]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append("missing " + key_list(missing))
        if unexpected:
            parts.append("unexpected " + key_list(unexpected))
        raise NetworkError(f"state dict does not match {arch.spec()}: " + "; ".join(parts))
    wrong = []
    for key, expected in layout.items():
        value = checked_kind(f"tensor {key}", state_dict[key])
        if value.requires_grad:
            raise NetworkError(
                f"tensor {key} requires grad (an nn.Parameter or part of an autograd graph); "
                "save or pass detached tensors, e.g. model.state_dict()"
            )
        if tuple(value.shape) != tuple(expected):
            wrong.append((key, expected, tuple(value.shape)))
    if wrong:
        key, expected, found = wrong[0]
        more = f" (and {len(wrong) - 1} more mismatched tensors)" if len(wrong) > 1 else ""
        raise NetworkError(
            f"tensor {key}: expected shape {shape_str(expected)}, found {shape_str(found)}"
            f" for {arch.spec()}{more}"
        )
    tensors = {key: checked_float64(f"tensor {key}", state_dict[key]) for key in layout}
    return arch._assemble(tensors, name)

