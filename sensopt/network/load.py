"""Network files in: ``load_model`` / ``load_network`` for ONNX files and state dicts (of
a student architecture or of a torch class named by ``--arch``), and the rules for torch
classes (sensopt imports only code its user names, never code a file names)."""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Union

import torch
from torch import nn

from .architecture import from_state_dict, parse_arch
from .checkpoint import key_list, key_text, load_state_dict_file
from .errors import NetworkError
from .model import Network
from .modules import from_module
from .onnx_reader import read_onnx
from .tensors import checked_kind, one_line, shape_str

def load_network(path: Union[str, os.PathLike], arch=None) -> Network:
    """Load a network file (see :func:`load_model`); the name is the file's stem."""
    return load_model(path, arch)[0]


_ARCH_HELP = ("a preset such as s_clear_84x28, a 'student:...' spec, a .toml file, or a torch "
              "class as 'package.module:Class' or 'file.py:Class' (with '@CxHxW' unless the "
              "class has an input_shape attribute)")


def load_model(path: Union[str, os.PathLike], arch=None) -> tuple[Network, dict]:
    """Load a network file: ``(network, source)``, ``source`` saying how, for provenance
    (``{"format": "onnx" | "state_dict", "arch": str | None}``).

    - ``*.onnx``: read by :func:`sensopt.network.onnx_reader.read_onnx`; ``arch`` must be None.
    - anything else is a state dict, read with ``weights_only=True``, and ``arch`` says
      what it holds: a student architecture (a preset, a ``student:`` spec, a ``.toml``
      file or a StudentArch), or a torch class ``package.module:Class`` or
      ``path/to/file.py:Class``, optionally ``...:Class@CxHxW``. The class is imported,
      built with no arguments, given the state dict (every key, no other) and converted
      by :func:`from_module` (traced with torch.fx unless it is a plain nn.Sequential);
      its input shape is its ``input_shape`` attribute or the ``@CxHxW`` suffix.
    """
    path = Path(path)
    if path.suffix.lower() == ".onnx":
        if arch is not None:
            raise NetworkError(
                f"{path.name} is an ONNX file, which holds its own architecture: give no arch (--arch)"
            )
        return read_onnx(path), {"format": "onnx", "arch": None}
    if arch is None:
        raise NetworkError(
            f"{path.name} is read as a state dict, which does not say its architecture: "
            f"give it (--arch): {_ARCH_HELP}"
        )
    ref = _class_ref(arch)
    if ref is not None:
        return _load_class_checkpoint(path, ref), {"format": "state_dict", "arch": ref.text}
    arch = parse_arch(arch)
    state_dict = load_state_dict_file(path)
    try:
        network = from_state_dict(state_dict, arch, name=path.stem)
    except NetworkError as exc:
        raise NetworkError(f"{path.name}: {exc}") from None
    return network, {"format": "state_dict", "arch": arch.spec()}


# -- torch classes named by --arch ----------------------------------------------------------

_CLASS_REF = re.compile(
    r"(?P<where>[^@]+?):(?P<cls>[A-Za-z_][A-Za-z0-9_]*)(?:@(?P<shape>[0-9]+x[0-9]+x[0-9]+))?"
)
_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*")


@dataclass(frozen=True)
class _ClassRef:
    text: str  # as given
    where: str  # a dotted module name or a .py path
    name: str  # the class
    shape: tuple | None  # from '@CxHxW'


def _class_ref(arch) -> _ClassRef | None:
    """``arch`` as a torch class reference, or None when it names a student architecture."""
    if not isinstance(arch, str):
        return None
    text = arch.strip()
    if text.lower().startswith("student:"):
        return None
    found = _CLASS_REF.fullmatch(text)
    if found is None:
        return None
    shape = found.group("shape")
    shape = tuple(int(d) for d in shape.split("x")) if shape else None
    return _ClassRef(text, found.group("where"), found.group("cls"), shape)


def torch_class_of(arch) -> str | None:
    """The text of ``arch`` when it names a torch class (``file.py:Class`` or
    ``package.module:Class``, code that loading would import and run), else None."""
    ref = _class_ref(arch)
    return None if ref is None else ref.text


def code_of(arch) -> str | None:
    """What ``arch`` would import, as a user names it to allow it: the ``.py`` file or the
    module of a torch class; None for a student architecture (data)."""
    ref = _class_ref(arch)
    return None if ref is None else ref.where


def refuse_code_from_file(arch, named_by: str, how: str) -> None:
    """A NetworkError when ``arch``, read from a file (``named_by`` says which, e.g. "the
    result r.json"), names a torch class: sensopt imports only code its user names on the
    command line or in the Python call. ``how`` says how to name it (e.g. "pass --arch
    net.py:Net")."""
    text = torch_class_of(arch)
    if text is not None:
        raise NetworkError(f"{named_by} names the torch class {key_text(text)} as the architecture; "
                           f"sensopt never imports code a file names: {how} to run it")


def _import_class(ref: _ClassRef) -> type:
    """The class ``ref`` names: from a .py file (imported under a private name) or a module."""
    label = f"arch {key_text(ref.text)}"
    if ref.where.endswith(".py"):
        file = Path(ref.where)
        if not file.is_file():
            raise NetworkError(f"{label}: {file} is not a file")
        key = hashlib.sha256(str(file.resolve()).encode()).hexdigest()[:16]
        mod_name = f"sensopt_arch_{key}"
        try:
            spec = importlib.util.spec_from_file_location(mod_name, file)
            module = importlib.util.module_from_spec(spec)
            sys.modules[mod_name] = module
            spec.loader.exec_module(module)
        except Exception as exc:  # the user's file: report whatever it raised as one line
            sys.modules.pop(mod_name, None)
            raise NetworkError(f"{label}: importing {file} failed: {type(exc).__name__}: "
                               f"{one_line(exc)}") from None
    else:
        if not _DOTTED.fullmatch(ref.where):
            raise NetworkError(f"{label}: {key_text(ref.where)} is neither a .py file nor a module name")
        try:
            module = importlib.import_module(ref.where)
        except Exception as exc:
            raise NetworkError(f"{label}: importing {ref.where} failed: {type(exc).__name__}: "
                               f"{one_line(exc)}") from None
    cls = getattr(module, ref.name, None)
    if cls is None:
        raise NetworkError(f"{label}: {ref.where} has no {ref.name}")
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        raise NetworkError(f"{label}: {ref.name} is not a torch.nn.Module subclass")
    return cls


def _class_input_shape(cls: type, ref: _ClassRef) -> tuple:
    label = f"arch {key_text(ref.text)}"
    declared = getattr(cls, "input_shape", None)
    if declared is not None:
        try:
            declared = tuple(int(d) for d in declared)
        except (TypeError, ValueError):
            declared = ()
        if len(declared) != 3 or min(declared) < 1:
            raise NetworkError(f"{label}: {ref.name}.input_shape must be (C, H, W) of positive ints")
    if declared is not None and ref.shape is not None and declared != ref.shape:
        raise NetworkError(
            f"{label}: the input {'x'.join(map(str, ref.shape))} differs from "
            f"{ref.name}.input_shape {shape_str(declared)}"
        )
    shape = ref.shape or declared
    if shape is None:
        raise NetworkError(
            f"{label}: give the input shape, as {ref.text}@CxHxW (e.g. @3x66x200) or as a "
            f"class attribute {ref.name}.input_shape"
        )
    if min(shape) < 1:
        raise NetworkError(f"{label}: the input shape must be positive, got {shape}")
    return shape


def _load_class_checkpoint(path: Path, ref: _ClassRef) -> Network:
    cls = _import_class(ref)
    shape = _class_input_shape(cls, ref)
    try:
        module = cls()
    except Exception as exc:
        raise NetworkError(f"arch {key_text(ref.text)}: {ref.name}() with no arguments failed: "
                           f"{type(exc).__name__}: {one_line(exc)}") from None
    if not isinstance(module, nn.Module):
        raise NetworkError(f"arch {key_text(ref.text)}: {ref.name}() is not a torch.nn.Module")
    state_dict = load_state_dict_file(path)
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    if missing or unexpected:
        parts = (["missing " + key_list(missing)] if missing else []) + (
            ["unexpected " + key_list(unexpected)] if unexpected else [])
        raise NetworkError(f"{path.name}: state dict does not match {ref.name}: " + "; ".join(parts))
    for key, want in expected.items():
        value = state_dict[key]
        if want.is_floating_point():
            checked_kind(f"{path.name}: tensor {key}", value)
        if tuple(value.shape) != tuple(want.shape):
            raise NetworkError(
                f"{path.name}: tensor {key}: expected shape {shape_str(want.shape)}, found "
                f"{shape_str(value.shape)} for {ref.name}"
            )
    try:
        with torch.no_grad():
            module.load_state_dict(state_dict, strict=True)
    except Exception as exc:
        raise NetworkError(f"{path.name}: loading it into {ref.name} failed: {type(exc).__name__}: "
                           f"{one_line(exc)}") from None
    try:
        return from_module(module, shape, name=path.stem)
    except NetworkError as exc:
        raise NetworkError(f"{path.name}: {exc}") from None



__all__ = ["code_of", "load_model", "load_network", "refuse_code_from_file", "torch_class_of"]
