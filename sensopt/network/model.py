"""The network under verification: a plain sequence of concrete layers.

A :class:`Network` is what every later stage reads. Its layers are small frozen records
holding float64 tensors; ``Network.forward`` is the reference evaluation that witnesses
are replayed on. Loading (state dicts, torch modules, architecture specs) lives below the
data model in this file.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from numbers import Integral, Real
from typing import Sequence, Union

import torch
import torch.nn.functional as F
from ..core import params
from ..core.errors import SensoptError


class NetworkError(SensoptError, ValueError):
    """A network, architecture or checkpoint that sensopt cannot use (one-line message).

    Whitespace runs (newlines included) become one space and any other non-printable
    character is escaped, so text from a hostile file cannot break the line or reach the
    terminal as an escape sequence.
    """

    def __init__(self, message="", *rest):
        from ..core.names import one_line

        super().__init__(one_line(message), *rest)


def _pair(v) -> tuple[int, int]:
    if isinstance(v, int):
        return (v, v)
    a, b = v
    return (int(a), int(b))


def _whole_pair(kind: str, name: str, v, low: int) -> tuple[int, int]:
    """``v`` (a whole number or a pair of them) as a pair of ints >= ``low``, else NetworkError."""
    pair = (v, v) if isinstance(v, (Integral, Real)) else v
    try:
        a, b = pair
    except (TypeError, ValueError):
        raise NetworkError(f"{kind} {name} must be a whole number or a pair of them, got {v!r}") from None
    out = []
    for x in (a, b):
        if isinstance(x, torch.Tensor) and x.numel() == 1:
            x = x.item()
        ok = isinstance(x, Integral) and not isinstance(x, bool)
        if not ok and isinstance(x, Real) and not isinstance(x, bool):
            ok = math.isfinite(x) and float(x).is_integer()
        if not ok or x < low:
            raise NetworkError(f"{kind} {name} must be whole numbers >= {low}, got {_shown(v)}")
        out.append(int(x))
    return (out[0], out[1])


def _shown(v) -> str:
    return str(tuple(v)) if isinstance(v, (tuple, list)) else repr(v)


def _check_affine(kind: str, weight, bias, rank: int) -> None:
    """A weight of ``rank`` dimensions, none empty, and a bias of one entry per output (the
    types are checked where tensors are taken in: :func:`network_from_layers`)."""
    w, b = getattr(weight, "shape", None), getattr(bias, "shape", None)
    if w is None or b is None:
        return
    if len(w) != rank or min(w) < 1:
        raise NetworkError(f"{kind} weight must have {rank} dimensions of sizes >= 1, got shape {tuple(w)}")
    if tuple(b) != (w[0],):
        raise NetworkError(f"{kind} bias has shape {tuple(b)}, for {w[0]} outputs")


@dataclass(frozen=True, eq=False)
class Conv2d:
    """A 2-D convolution (group 1, dilation 1); the constructor checks the weight, a stride
    >= 1 and a padding >= 0, so every reader (state dicts, modules, ONNX, traces) gets them."""

    weight: torch.Tensor  # (out, in, kh, kw)
    bias: torch.Tensor  # (out,)
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)

    def __post_init__(self):
        _check_affine("Conv2d", self.weight, self.bias, 4)
        object.__setattr__(self, "stride", _whole_pair("Conv2d", "stride", self.stride, 1))
        object.__setattr__(self, "padding", _whole_pair("Conv2d", "padding", self.padding, 0))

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

    def __post_init__(self):
        _check_affine("Linear", self.weight, self.bias, 2)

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


def _check_pool(pool) -> None:
    """A kernel >= 1, a stride >= 1 and a padding >= 0 of at most half the kernel (what
    torch's pooling accepts)."""
    kind = type(pool).__name__
    object.__setattr__(pool, "kernel", _whole_pair(kind, "kernel", pool.kernel, 1))
    object.__setattr__(pool, "stride", _whole_pair(kind, "stride", pool.stride, 1))
    object.__setattr__(pool, "padding", _whole_pair(kind, "padding", pool.padding, 0))
    if 2 * pool.padding[0] > pool.kernel[0] or 2 * pool.padding[1] > pool.kernel[1]:
        raise NetworkError(f"{kind} padding {pool.padding} is more than half its kernel {pool.kernel}")


def _pooled_shape(pool, shape) -> tuple[int, int, int]:
    """The output shape of a pooling record (kernel, stride, padding; floor mode)."""
    c, h, w = shape
    ho = (h + 2 * pool.padding[0] - pool.kernel[0]) // pool.stride[0] + 1
    wo = (w + 2 * pool.padding[1] - pool.kernel[1]) // pool.stride[1] + 1
    if ho < 1 or wo < 1:
        raise NetworkError(f"{type(pool).__name__} kernel {pool.kernel} does not fit a {h}x{w} input")
    return (c, ho, wo)


@dataclass(frozen=True)
class AvgPool2d:
    kernel: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int] = (0, 0)

    def __post_init__(self):
        _check_pool(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # count_include_pad=True keeps the layer one fixed linear map.
        return F.avg_pool2d(x, self.kernel, self.stride, self.padding, count_include_pad=True)

    def out_shape(self, shape):
        return _pooled_shape(self, shape)


@dataclass(frozen=True)
class MaxPool2d:
    """Max over windows (no dilation, floor mode); padding counts as -inf, as in torch."""

    kernel: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int] = (0, 0)

    def __post_init__(self):
        _check_pool(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(x, self.kernel, self.stride, self.padding)

    def out_shape(self, shape):
        return _pooled_shape(self, shape)


def _require_sample_memory(what: str, shape) -> None:
    """One sample of ``shape`` in float64 must fit the memory rule; the bound engine holds
    many such per batch, so a shape that does not is refused before anything is made."""
    n = 1
    for d in shape:
        n *= int(d)
    params.require_memory(f"{what}, one sample of shape {tuple(shape)} in float64,", 8 * n, NetworkError)


Layer = Union[Conv2d, Linear, ReLU, Flatten, AvgPool2d, MaxPool2d]
LAYER_TYPES = (Conv2d, Linear, ReLU, Flatten, AvgPool2d, MaxPool2d)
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
        if min(shape) < 1:
            raise NetworkError(f"input_shape must be (C,H,W) of sizes >= 1, got {self.input_shape}")
        shapes = [shape]
        _require_sample_memory("the input", shape)
        for i, layer in enumerate(self.layers):
            if not isinstance(layer, LAYER_TYPES):
                kind = type(layer)
                raise NetworkError(
                    f"unsupported layer {kind.__name__} at {i} ({kind.__module__}.{kind.__qualname__}); "
                    "a Network holds sensopt.network.model Conv2d, Linear, ReLU, Flatten, AvgPool2d and MaxPool2d records"
                )
            shape = layer.out_shape(shape)
            _require_sample_memory(f"the output of layer {i} ({type(layer).__name__})", shape)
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

    def fingerprint(self) -> str:
        """sha256 of the layer structure and all parameters (float64); see weights_sha256."""
        return weights_sha256(self)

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
    for i, layer in enumerate(layers):
        if isinstance(layer, (Conv2d, Linear)):
            label = f"{type(layer).__name__} at {i}"
            weight = _checked_kind(f"{label} weight", layer.weight)
            bias = _checked_kind(f"{label} bias", layer.bias)
            weight = weight.detach().to(device="cpu", dtype=torch.float64).clone()
            bias = bias.detach().to(device="cpu", dtype=torch.float64).clone()
            if isinstance(layer, Conv2d):
                layer = Conv2d(weight, bias, _pair(layer.stride), _pair(layer.padding))
            else:
                layer = Linear(weight, bias)
        out.append(layer)
    return Network(tuple(out), tuple(input_shape), name)


# ---------------------------------------------------------------------------------------
# Loading: checkpoint files, state dicts checked against an architecture, torch modules.
# ---------------------------------------------------------------------------------------

import hashlib  # noqa: E402
import io  # noqa: E402
import os  # noqa: E402
import pickle  # noqa: E402
import pickletools  # noqa: E402
import re  # noqa: E402
import struct  # noqa: E402
import zipfile  # noqa: E402
from collections.abc import Mapping  # noqa: E402
from pathlib import Path  # noqa: E402

from torch import nn  # noqa: E402

_WRAPPER_KEYS = ("state_dict", "model_state_dict")


def _key_text(key, limit: int = 80) -> str:
    """An untrusted state-dict key as it may appear in a message (``ascii()``, cut short)."""
    text = ascii(key)
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return text if isinstance(key, str) else f"{text} ({type(key).__name__})"


def _key_list(keys, shown: int = 6) -> str:
    keys = list(keys)
    text = ", ".join(
        k if isinstance(k, str) and _PLAIN_KEY.fullmatch(k) else _key_text(k) for k in keys[:shown]
    )
    return text + (f" (and {len(keys) - shown} more)" if len(keys) > shown else "")


_PLAIN_KEY = re.compile(r"[A-Za-z0-9_.]{1,80}")


def _check_unpacked_size(path: Path) -> None:
    """Refuse a checkpoint that would unpack to more than the memory limit.

    A torch checkpoint is a zip; its members may be deflated, so a small file can inflate
    to any size. The sizes come from the zip directory, before torch reads anything.
    """
    import zipfile

    limit = params.memory_limit()
    try:
        size = path.stat().st_size
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as zf:
                size = max(size, sum(info.file_size for info in zf.infolist()))
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, EOFError):
        return  # torch.load reports an unreadable file
    if size > limit:
        raise NetworkError(
            f"checkpoint {path} unpacks to {size / 2**30:.3g} GiB, over the memory limit of "
            f"{limit / 2**30:.3g} GiB (half of the memory this process may use)"
        )


def _one_line(text: str, limit: int = 200) -> str:
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(text))
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _load_error(path: Path, exc: BaseException) -> NetworkError:
    msg = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))
    if isinstance(exc, pickle.UnpicklingError):
        found = re.search(r"GLOBAL\s+(\S+)", msg)
        if found:
            return NetworkError(
                f"checkpoint {path} holds a non-tensor object ({found.group(1)}); "
                "sensopt only loads tensors (weights_only=True)"
            )
        found = re.search(r"Unpickler error:(.*)", msg, flags=re.DOTALL)
        tail = found.group(1) if found else ""
        lines = [line.strip() for line in tail.splitlines() if line.strip()]
        detail = _one_line(lines[0]) if lines else "unpickling failed"
        return NetworkError(
            f"cannot read checkpoint {path}: corrupt or not a torch.save file ({detail})"
        )
    if isinstance(exc, EOFError):
        return NetworkError(f"cannot read checkpoint {path}: the file is empty or truncated")
    detail = _one_line(msg) or type(exc).__name__
    return NetworkError(f"cannot read checkpoint {path}: {detail}")


# torch's weights-only unpickler reads the opcodes of pickle protocol 2 (torch.save's
# default); a checkpoint saved with ``pickle_protocol=3, 4 or 5`` is rewritten to protocol 2
# first, opcode for opcode with the same meaning, and still read by that unpickler only.
_STRING_OPS = {"SHORT_BINUNICODE": 2, "BINUNICODE": 5, "BINUNICODE8": 9}  # name -> header bytes
_MEMO_PUT_OPS = ("MEMOIZE", "BINPUT", "LONG_BINPUT")
_MEMO_GET_OPS = ("BINGET", "LONG_BINGET")
# opcodes of protocols 3 to 5 with no protocol 2 spelling that torch's unpickler reads
_UNREAD_OPS = ("BINBYTES", "SHORT_BINBYTES", "BINBYTES8", "ADDITEMS", "FROZENSET", "NEWOBJ_EX",
               "BYTEARRAY8", "NEXT_BUFFER", "READONLY_BUFFER")


class _Item:
    """One stack item in the rewrite's symbolic run of a pickle."""

    __slots__ = ("text", "memo", "names_global")

    def __init__(self, text=None):
        self.text = text  # the string it is, when a string opcode or a memo read pushed it
        self.memo = []  # the opcodes (indices) that memoized it
        self.names_global = False  # taken by a STACK_GLOBAL as its module or name


def _protocol_2_pickle(data: bytes) -> bytes:
    """``data``, a pickle of protocol 3, 4 or 5, as the same pickle in protocol 2 opcodes.

    FRAME (a read-ahead hint) is dropped; SHORT_BINUNICODE and BINUNICODE8 become BINUNICODE;
    MEMOIZE becomes BINPUT of the index it stands for; STACK_GLOBAL of two strings becomes
    GLOBAL of the same module and name, and the opcodes that only pushed (or memoized) those
    strings for it are left out. Every other opcode is copied as it is, so what torch's
    weights-only unpickler refuses in the original it refuses in the copy. ValueError for a
    stream that cannot be rewritten so (malformed, or a global named by a computed value).
    """
    ops = list(pickletools.genops(data))
    ends = [pos for _, _, pos in ops[1:]] + [ops[-1][2] + 1]
    mark = object()
    stack, memo = [], {}
    pushed, memo_index, read_from, globals_at = {}, {}, {}, {}
    for i, (op, arg, _) in enumerate(ops):
        name = op.name
        if name in _STRING_OPS:
            pushed[i] = _Item(arg)
            stack.append(pushed[i])
        elif name in _MEMO_PUT_OPS:
            if not stack or stack[-1] is mark:
                raise ValueError(f"{name} with nothing to memoize")
            memo_index[i] = len(memo) if name == "MEMOIZE" else arg
            memo[memo_index[i]] = stack[-1]
            stack[-1].memo.append(i)
        elif name in _MEMO_GET_OPS:
            if arg not in memo:
                raise ValueError(f"{name} of memo entry {arg}, which was never stored")
            read_from[i] = memo[arg]
            pushed[i] = _Item(memo[arg].text)
            stack.append(pushed[i])
        elif name == "STACK_GLOBAL":
            if len(stack) < 2 or mark in stack[-2:]:
                raise ValueError("STACK_GLOBAL without a module and a name")
            module, qualname = stack[-2], stack[-1]
            del stack[-2:]
            if not (isinstance(module.text, str) and isinstance(qualname.text, str)) \
                    or "\n" in module.text + qualname.text:
                raise ValueError("a global named by a computed value")
            module.names_global = qualname.names_global = True
            globals_at[i] = (module.text, qualname.text)
            stack.append(_Item())
        elif name == "MARK":
            stack.append(mark)
        elif name in _UNREAD_OPS:
            raise ValueError(f"opcode {name} has no form torch's weights-only loader reads")
        elif name not in ("FRAME", "PROTO", "STOP"):
            # what the opcode takes (a slice down to the mark, the mark too), then what it makes
            before = [s.name for s in op.stack_before]
            if "mark" in before:
                if mark not in stack:
                    raise ValueError(f"{name} without a mark")
                while stack.pop() is not mark:
                    pass
                before = before[: before.index("mark")]
            if len(stack) < len(before):
                raise ValueError(f"{name} on a stack of {len(stack)} items")
            del stack[len(stack) - len(before):]
            stack.extend(_Item() for _ in op.stack_after)
    # an item that only names a global is not pushed at all, nor memoized: every later read
    # of it must name a global too (and is left out the same way)
    dropped = {i for i, item in pushed.items() if item.names_global}
    dropped.update([j for i in dropped for j in pushed[i].memo])
    for j, item in read_from.items():
        if item.names_global and j not in dropped:
            raise ValueError("a string names a global and is read again as data")
    out = bytearray()
    for i, (op, arg, pos) in enumerate(ops):
        name, raw = op.name, data[pos:ends[i]]
        if i in dropped or name == "FRAME":
            continue
        if name == "PROTO":
            out += b"\x80\x02"
        elif name in _STRING_OPS:
            text = raw[_STRING_OPS[name]:]
            if len(text) >= 2**32:
                raise ValueError("a string of 4 GiB or more")
            out += b"X" + struct.pack("<I", len(text)) + text
        elif name == "MEMOIZE":
            k = memo_index[i]
            out += (b"q" + struct.pack("<B", k)) if k < 256 else (b"r" + struct.pack("<I", k))
        elif name == "STACK_GLOBAL":
            module, qualname = globals_at[i]
            out += b"c" + f"{module}\n{qualname}\n".encode("utf-8", "surrogatepass")
        else:
            out += raw
    return bytes(out)


def _readable_by_torch(path: Path):
    """``path``, or for a zip checkpoint whose pickle is of protocol 3 to 5 an in-memory copy
    with that pickle rewritten to protocol 2 (:func:`_protocol_2_pickle`), which torch's
    weights-only unpickler reads. Anything that is not such a file is returned as ``path``,
    for torch to read or refuse."""
    try:
        if not zipfile.is_zipfile(path):
            with open(path, "rb") as f:
                head = f.read(2)
            if head[:1] == b"\x80" and head[1:] in (b"\x04", b"\x05"):  # 2 and 3 torch reads
                raise NetworkError(
                    f"cannot read checkpoint {path}: torch's legacy (not zip) format with pickle "
                    f"protocol {head[1]}; save it again with torch.save's default format")
            return path
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            pickles = [i for i in infos if i.filename.endswith("/data.pkl") and i.filename.count("/") == 1]
            if len(pickles) != 1:
                return path
            with zf.open(pickles[0]) as f:
                head = f.read(2)
            if not (head[:1] == b"\x80" and head[1:] in (b"\x03", b"\x04", b"\x05")):
                return path
            try:
                rewritten = _protocol_2_pickle(zf.read(pickles[0]))
            except (ValueError, EOFError, IndexError) as exc:
                raise NetworkError(f"cannot read checkpoint {path} (pickle protocol {head[1]}): "
                                   f"{exc}") from None
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as out:
                for info in infos:
                    out.writestr(info.filename, rewritten if info is pickles[0] else zf.read(info))
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile, EOFError):
        return path  # torch.load reports an unreadable file
    buf.seek(0)
    return buf


def load_state_dict_file(path: Union[str, os.PathLike]) -> dict[str, torch.Tensor]:
    """Read a checkpoint's tensors onto the CPU, never unpickling code.

    Accepts a plain state dict or a dict holding one under ``state_dict`` or
    ``model_state_dict`` (the first of those keys present wins); a leading ``module.``
    (DataParallel) is stripped from every key that has it.
    """
    path = Path(path)
    if not path.exists():
        raise NetworkError(f"checkpoint {path} not found")
    if not path.is_file():
        raise NetworkError(f"checkpoint {path} is not a file")
    params.check_input_file(path, "checkpoint", params.memory_limit(),
                            lambda problem: NetworkError(f"checkpoint {path}: {problem}"))
    _check_unpacked_size(path)
    source = _readable_by_torch(path)
    try:
        obj = torch.load(source, map_location="cpu", weights_only=True)
    except MemoryError:
        raise NetworkError(f"cannot read checkpoint {path}: not enough memory") from None
    except Exception as exc:  # torch raises many types for bad files; report them as one
        raise _load_error(path, exc) from None
    if not isinstance(obj, Mapping):
        raise NetworkError(
            f"checkpoint {path} holds a {type(obj).__name__}, not a mapping of tensors"
        )
    for key in _WRAPPER_KEYS:
        if isinstance(obj.get(key), Mapping):
            obj = obj[key]
            break
    out: dict[str, torch.Tensor] = {}
    for key, value in obj.items():
        if not isinstance(key, str):
            raise NetworkError(f"checkpoint {path} has a non-string key {_key_text(key)}")
        if not isinstance(value, torch.Tensor):
            raise NetworkError(
                f"checkpoint {path}: entry {_key_text(key)} is a {type(value).__name__}, not a tensor"
            )
        name = key[len("module."):] if key.startswith("module.") else key
        if name in out:
            raise NetworkError(
                f"checkpoint {path}: key {_key_text(name)} appears with and without 'module.'"
            )
        out[name] = value
    if not out:
        raise NetworkError(f"checkpoint {path} holds no tensors")
    return out


def _checked_kind(what: str, t) -> torch.Tensor:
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


def _checked_float64(what: str, t: torch.Tensor) -> torch.Tensor:
    _checked_kind(what, t)
    t = t.detach().to(device="cpu", dtype=torch.float64).clone()
    bad = (~torch.isfinite(t)).sum().item()
    if bad:
        raise NetworkError(f"{what} holds {bad} NaN/inf value(s) of {t.numel()}")
    return t


def _shape_str(shape) -> str:
    return "(" + ", ".join(str(int(d)) for d in shape) + ")"


def from_state_dict(state_dict: Mapping[str, torch.Tensor], arch, name: str = "") -> Network:
    """Check ``state_dict`` against ``arch`` (StudentArch, preset, string or .toml path).

    Every expected key must be present, no other key may be, every shape must match and
    every value must be finite; tensors are copied to float64 on the CPU.
    """
    from .architecture import parse_arch

    arch = parse_arch(arch)
    layout = arch.state_dict_layout()
    if not isinstance(state_dict, Mapping):
        raise NetworkError(f"a state dict is a mapping of tensors, got {type(state_dict).__name__}")
    missing = [k for k in layout if k not in state_dict]
    unexpected = [k for k in state_dict if k not in layout]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append("missing " + _key_list(missing))
        if unexpected:
            parts.append("unexpected " + _key_list(unexpected))
        raise NetworkError(f"state dict does not match {arch.spec()}: " + "; ".join(parts))
    wrong = []
    for key, expected in layout.items():
        value = _checked_kind(f"tensor {key}", state_dict[key])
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
            f"tensor {key}: expected shape {_shape_str(expected)}, found {_shape_str(found)}"
            f" for {arch.spec()}{more}"
        )
    tensors = {key: _checked_float64(f"tensor {key}", state_dict[key]) for key in layout}
    return arch._assemble(tensors, name)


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
        from .onnx_reader import read_onnx

        return read_onnx(path), {"format": "onnx", "arch": None}
    if arch is None:
        raise NetworkError(
            f"{path.name} is read as a state dict, which does not say its architecture: "
            f"give it (--arch): {_ARCH_HELP}"
        )
    ref = _class_ref(arch)
    if ref is not None:
        return _load_class_checkpoint(path, ref), {"format": "state_dict", "arch": ref.text}
    from .architecture import parse_arch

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
        raise NetworkError(f"{named_by} names the torch class {_key_text(text)} as the architecture; "
                           f"sensopt never imports code a file names: {how} to run it")


def _import_class(ref: _ClassRef) -> type:
    """The class ``ref`` names: from a .py file (imported under a private name) or a module."""
    import importlib
    import importlib.util
    import sys

    label = f"arch {_key_text(ref.text)}"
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
                               f"{_one_line(exc)}") from None
    else:
        if not _DOTTED.fullmatch(ref.where):
            raise NetworkError(f"{label}: {_key_text(ref.where)} is neither a .py file nor a module name")
        try:
            module = importlib.import_module(ref.where)
        except Exception as exc:
            raise NetworkError(f"{label}: importing {ref.where} failed: {type(exc).__name__}: "
                               f"{_one_line(exc)}") from None
    cls = getattr(module, ref.name, None)
    if cls is None:
        raise NetworkError(f"{label}: {ref.where} has no {ref.name}")
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        raise NetworkError(f"{label}: {ref.name} is not a torch.nn.Module subclass")
    return cls


def _class_input_shape(cls: type, ref: _ClassRef) -> tuple:
    label = f"arch {_key_text(ref.text)}"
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
            f"{ref.name}.input_shape {_shape_str(declared)}"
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
        raise NetworkError(f"arch {_key_text(ref.text)}: {ref.name}() with no arguments failed: "
                           f"{type(exc).__name__}: {_one_line(exc)}") from None
    if not isinstance(module, nn.Module):
        raise NetworkError(f"arch {_key_text(ref.text)}: {ref.name}() is not a torch.nn.Module")
    state_dict = load_state_dict_file(path)
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    if missing or unexpected:
        parts = (["missing " + _key_list(missing)] if missing else []) + (
            ["unexpected " + _key_list(unexpected)] if unexpected else [])
        raise NetworkError(f"{path.name}: state dict does not match {ref.name}: " + "; ".join(parts))
    for key, want in expected.items():
        value = state_dict[key]
        if want.is_floating_point():
            _checked_kind(f"{path.name}: tensor {key}", value)
        if tuple(value.shape) != tuple(want.shape):
            raise NetworkError(
                f"{path.name}: tensor {key}: expected shape {_shape_str(want.shape)}, found "
                f"{_shape_str(value.shape)} for {ref.name}"
            )
    try:
        with torch.no_grad():
            module.load_state_dict(state_dict, strict=True)
    except Exception as exc:
        raise NetworkError(f"{path.name}: loading it into {ref.name} failed: {type(exc).__name__}: "
                           f"{_one_line(exc)}") from None
    try:
        return from_module(module, shape, name=path.stem)
    except NetworkError as exc:
        raise NetworkError(f"{path.name}: {exc}") from None


# -- torch modules --------------------------------------------------------------------------


def _plain(module: nn.Module, base: type) -> bool:
    """``module`` is a ``base`` whose evaluation has not been overridden by a subclass."""
    if not isinstance(module, base):
        return False
    cls = type(module)
    if cls.forward is not base.forward:
        return False
    if base is nn.Conv2d and cls._conv_forward is not nn.Conv2d._conv_forward:
        return False
    return True


# Identity at eval time; dropped.
_DROPPED_PLAIN = (
    nn.Identity,
    nn.Dropout,
    nn.Dropout1d,
    nn.Dropout2d,
    nn.Dropout3d,
    nn.AlphaDropout,
    nn.FeatureAlphaDropout,
)


def _tensor(what: str, t: torch.Tensor) -> torch.Tensor:
    if isinstance(t, (nn.parameter.UninitializedParameter, nn.parameter.UninitializedBuffer)):
        raise NetworkError(f"{what} is uninitialized (lazy module never run)")
    return _checked_float64(what, t)


def _conv_record(m: nn.Conv2d, where: str) -> Conv2d:
    label = f"Conv2d at {where}"
    if tuple(m.dilation) != (1, 1):
        raise NetworkError(f"{label}: dilation={tuple(m.dilation)} is not supported (only 1)")
    if m.groups != 1:
        raise NetworkError(f"{label}: groups={m.groups} is not supported (only 1)")
    if m.padding_mode != "zeros":
        raise NetworkError(
            f"{label}: padding_mode={m.padding_mode!r} is not supported (only 'zeros')"
        )
    kh, kw = m.kernel_size
    if isinstance(m.padding, str):
        if m.padding == "valid":
            padding = (0, 0)
        elif kh % 2 == 1 and kw % 2 == 1:  # 'same' with odd kernels pads symmetrically
            padding = ((kh - 1) // 2, (kw - 1) // 2)
        else:
            raise NetworkError(f"{label}: padding='same' with an even kernel pads asymmetrically")
    else:
        padding = _pair(m.padding)
    weight = _tensor(f"{label} weight", m.weight)
    bias = (
        _tensor(f"{label} bias", m.bias)
        if m.bias is not None
        else torch.zeros(weight.shape[0], dtype=torch.float64)
    )
    return Conv2d(weight, bias, _pair(m.stride), padding)


def _linear_record(m: nn.Linear, where: str) -> Linear:
    label = f"Linear at {where}"
    weight = _tensor(f"{label} weight", m.weight)
    bias = (
        _tensor(f"{label} bias", m.bias)
        if m.bias is not None
        else torch.zeros(weight.shape[0], dtype=torch.float64)
    )
    return Linear(weight, bias)


def _pool_record(m: nn.AvgPool2d, where: str) -> AvgPool2d:
    label = f"AvgPool2d at {where}"
    if m.ceil_mode:
        raise NetworkError(f"{label}: ceil_mode=True is not supported")
    if not m.count_include_pad:
        raise NetworkError(f"{label}: count_include_pad=False is not supported")
    if m.divisor_override is not None:
        raise NetworkError(f"{label}: divisor_override={m.divisor_override} is not supported")
    kernel = _pair(m.kernel_size)
    stride = _pair(m.stride) if m.stride is not None else kernel
    return AvgPool2d(kernel, stride, _pair(m.padding))


def _maxpool_record(m: nn.MaxPool2d, where: str) -> MaxPool2d:
    label = f"MaxPool2d at {where}"
    if m.ceil_mode:
        raise NetworkError(f"{label}: ceil_mode=True is not supported")
    if _pair(m.dilation) != (1, 1):
        raise NetworkError(f"{label}: dilation={m.dilation} is not supported (only 1)")
    if m.return_indices:
        raise NetworkError(f"{label}: return_indices=True is not supported")
    kernel = _pair(m.kernel_size)
    stride = _pair(m.stride) if m.stride is not None else kernel
    try:
        return MaxPool2d(kernel, stride, _pair(m.padding))
    except NetworkError as exc:
        raise NetworkError(f"{label}: {exc}") from None


def _batchnorm_stats(m, label: str):
    """A BatchNorm module's running mean and variance, scale, shift and eps (float64)."""
    if m.running_mean is None or m.running_var is None:
        raise NetworkError(f"{label} has no running statistics (track_running_stats=False)")
    mean = _tensor(f"{label} running_mean", m.running_mean)
    var = _tensor(f"{label} running_var", m.running_var)
    if m.affine:
        gamma = _tensor(f"{label} weight", m.weight)
        beta = _tensor(f"{label} bias", m.bias)
    else:
        gamma = torch.ones_like(mean)
        beta = torch.zeros_like(mean)
    return mean, var, gamma, beta, float(m.eps)


def _batchnorm_affine(mean, var, gamma, beta, eps: float, label: str):
    """BatchNorm in eval semantics as y = scale * x + shift, per feature."""
    scale = gamma / torch.sqrt(var + eps)
    if not torch.isfinite(scale).all():
        raise NetworkError(f"{label}: running_var + eps is not positive")
    return scale, beta - mean * scale


def _fold_bn(prev, target: type, stats, label: str):
    """BatchNorm (``stats`` from _batchnorm_stats) folded into ``prev``, a ``target`` record."""
    if not isinstance(prev, target):
        after = "nothing" if prev is None else type(prev).__name__
        raise NetworkError(
            f"{label} has no preceding {target.__name__} to fold into (it follows {after})"
        )
    mean, var, gamma, beta, eps = stats
    n = prev.weight.shape[0]
    if mean.numel() != n:
        raise NetworkError(f"{label} has {mean.numel()} features, the layer before has {n}")
    scale, _ = _batchnorm_affine(mean, var, gamma, beta, eps, label)
    shape = (n,) + (1,) * (prev.weight.dim() - 1)
    weight = prev.weight * scale.reshape(shape)
    bias = (prev.bias - mean) * scale + beta
    if isinstance(prev, Conv2d):
        return Conv2d(weight, bias, prev.stride, prev.padding)
    return Linear(weight, bias)


def _fold_batchnorm(prev, m, kind: str, where: str):
    label = f"{kind} at {where}"
    target = Conv2d if kind == "BatchNorm2d" else Linear
    if not isinstance(prev, target):
        _fold_bn(prev, target, None, label)  # raises, naming what it follows
    if m.num_features != prev.weight.shape[0]:
        raise NetworkError(
            f"{label} has {m.num_features} features, the layer before has {prev.weight.shape[0]}"
        )
    return _fold_bn(prev, target, _batchnorm_stats(m, label), label)


def _walk(module: nn.Module, where: str, out: list) -> None:
    if getattr(module, "_forward_hooks", None) or getattr(module, "_forward_pre_hooks", None):
        # e.g. the old-style weight_norm recomputes the weight in a pre-hook
        raise NetworkError(
            f"{type(module).__name__} at {where or '<root>'} has forward hooks, "
            "which a converted network would not run"
        )
    if _plain(module, nn.Sequential):
        for child_name, child in module.named_children():
            _walk(child, f"{where}.{child_name}" if where else child_name, out)
        return
    at = where or "<root>"
    if _plain(module, nn.Conv2d):
        out.append(_conv_record(module, at))
    elif _plain(module, nn.Linear):
        out.append(_linear_record(module, at))
    elif _plain(module, nn.ReLU):
        out.append(ReLU())
    elif _plain(module, nn.Flatten):
        if module.start_dim != 1 or module.end_dim != -1:
            raise NetworkError(
                f"Flatten at {at}: start_dim={module.start_dim}, end_dim={module.end_dim} "
                "is not supported (only 1, -1)"
            )
        out.append(Flatten())
    elif _plain(module, nn.AvgPool2d):
        out.append(_pool_record(module, at))
    elif _plain(module, nn.MaxPool2d):
        out.append(_maxpool_record(module, at))
    elif any(_plain(module, base) for base in _DROPPED_PLAIN):
        return
    elif _plain(module, nn.BatchNorm2d) or _plain(module, nn.BatchNorm1d):
        kind = "BatchNorm2d" if isinstance(module, nn.BatchNorm2d) else "BatchNorm1d"
        prev = out.pop() if out else None
        out.append(_fold_batchnorm(prev, module, kind, at))
    else:
        raise NetworkError(f"unsupported layer {type(module).__name__} at {at}")


def from_module(module: nn.Module, input_shape, name: str = "") -> Network:
    """Convert a torch module to a float64 Network, in eval semantics.

    A (possibly nested) ``nn.Sequential`` is walked module by module. Accepted: Conv2d
    (dilation 1, groups 1, zero padding), Linear, ReLU, Flatten (from dim 1), AvgPool2d
    (count_include_pad=True, ceil_mode=False), MaxPool2d (ceil_mode=False, dilation 1),
    Identity and Dropout (dropped), BatchNorm2d / BatchNorm1d (folded into the Conv2d /
    Linear right before them, with their running statistics). Any other module (one with
    its own ``forward``) is traced with torch.fx (:func:`sensopt.network.tracing.from_traced`).
    The module itself is not modified.
    """
    if not isinstance(module, nn.Module):
        raise NetworkError(f"from_module needs a torch.nn.Module, got {type(module).__name__}")
    if not _plain(module, nn.Sequential):
        from .tracing import from_traced

        return from_traced(module, input_shape, name)
    layers: list = []
    with torch.no_grad():
        _walk(module, "", layers)
    if not layers:
        raise NetworkError("the module has no layers left after dropping Identity/Dropout")
    try:
        return Network(tuple(layers), tuple(input_shape), name)
    except NetworkError as exc:
        raise NetworkError(f"module does not fit input {tuple(input_shape)}: {exc}") from None


# -- graphs read as a chain (sensopt.network.onnx_reader, sensopt.network.tracing) ------------------------

#: the batch entry of a reshape target (the readers translate theirs to it)
BATCH = "batch"


def _numel(shape) -> int:
    n = 1
    for d in shape:
        n *= int(d)
    return n


class LayerChain:
    """Layer records gathered from a graph read node by node, in order, with the shape of
    one sample of the live tensor; ``finish`` makes the Network. Both graph readers
    (ONNX files and torch.fx traces) build their networks here, so every fold is written
    once:

    - arithmetic with a constant (add, sub, mul, div; a scalar, per channel or per
      element) before the first Conv2d/Linear is the input normalisation x -> a*x + b,
      kept pending and folded into that layer exactly: into a Linear always, into a
      Conv2d when a and b are per channel and, if the Conv2d pads, b is 0 (the zero
      padding of the normalised input is not a zero of the raw input, so a shift would
      change the border outputs: that is refused, never approximated);
    - the same arithmetic right after a Conv2d/Linear is folded into its weight and bias;
    - BatchNorm is folded into the Conv2d/Linear right before it, or is a normalisation
      when it comes before the first one.

    ``where`` names the node in every message (its op type and position).
    """

    def __init__(self, input_shape):
        self.input_shape = tuple(int(d) for d in input_shape)
        if len(self.input_shape) != 3 or min(self.input_shape) < 1:
            raise NetworkError(f"input_shape must be (C,H,W) of positive sizes, got {input_shape}")
        # a normalisation keeps a few tensors of one sample: checked before any is made
        params.require_memory(f"the input, one sample of shape {self.input_shape} in float64 (with its "
                              "normalisation),", 8 * 4 * _numel(self.input_shape), NetworkError)
        self.shape = self.input_shape  # one sample of the live tensor
        self.layers: list = []
        self.pending = None  # (a, b), tensors of self.shape: the input normalisation so far
        self.squeezed = None  # where the output was squeezed to (batch,): nothing may follow

    def _open(self, where: str) -> None:
        if self.squeezed is not None:
            raise NetworkError(f"{where} comes after the output was squeezed ({self.squeezed})")

    def _before_layers(self) -> bool:
        return all(isinstance(layer, Flatten) for layer in self.layers)

    def _constant(self, value, where: str) -> torch.Tensor:
        """``value`` (a number or a tensor) broadcast to one sample, float64."""
        if isinstance(value, bool) or not isinstance(value, (int, float, torch.Tensor)):
            raise NetworkError(f"{where}: a constant of type {type(value).__name__} is not supported")
        if isinstance(value, torch.Tensor):
            if value.dtype == torch.bool or value.is_complex():
                raise NetworkError(f"{where}: a constant of dtype {value.dtype} is not supported")
            if not value.is_floating_point():
                value = value.to(torch.float64)
            value = _checked_float64(f"{where}: constant", value)
        else:
            value = torch.tensor(float(value), dtype=torch.float64)
            if not torch.isfinite(value):
                raise NetworkError(f"{where}: the constant {float(value)} is not finite")
        target = (1,) + self.shape
        try:
            ok = torch.broadcast_shapes(value.shape, target) == torch.Size(target)
        except RuntimeError:
            ok = False
        if not ok:
            raise NetworkError(
                f"{where}: a constant of shape {_shape_str(value.shape)} does not broadcast "
                f"over one sample of shape {_shape_str(self.shape)}"
            )
        return value.expand(target)[0].clone()

    def arithmetic(self, op: str, value, where: str, constant_first: bool = False) -> None:
        """The live tensor ``op`` (add, sub, mul, div) a constant (``constant_first``:
        the constant ``op`` the tensor)."""
        self._open(where)
        c = self._constant(value, where)
        one, zero = torch.ones_like(c), torch.zeros_like(c)
        if op == "add":
            a, b = one, c
        elif op == "sub":
            a, b = (-one, c) if constant_first else (one, -c)
        elif op == "mul":
            a, b = c, zero
        elif op == "div":
            if constant_first:
                raise NetworkError(f"{where}: a constant divided by the tensor is not affine")
            if (c == 0).any():
                raise NetworkError(f"{where}: divides by zero")
            a, b = 1.0 / c, zero
        else:
            raise NetworkError(f"{where}: unsupported arithmetic {op!r}")
        self._affine(a, b, where)

    def _affine(self, a: torch.Tensor, b: torch.Tensor, where: str) -> None:
        """x -> a*x + b on the live tensor (a, b of its per-sample shape)."""
        if self._before_layers():
            if self.pending is not None:
                pa, pb = self.pending
                a, b = a * pa, a * pb + b
            if not (torch.isfinite(a).all() and torch.isfinite(b).all()):
                raise NetworkError(f"{where}: the input normalisation overflows")
            self.pending = (a, b)
            return
        last = self.layers[-1]
        if isinstance(last, Linear):
            record = Linear(a[:, None] * last.weight, a * last.bias + b)
        elif isinstance(last, Conv2d):
            ac = self._per_channel(a, where, "scale")
            bc = self._per_channel(b, where, "shift")
            record = Conv2d(ac[:, None, None, None] * last.weight, ac * last.bias + bc,
                            last.stride, last.padding)
        else:
            raise NetworkError(
                f"{where}: arithmetic with a constant after {type(last).__name__} is not supported "
                "(only on the input, before the first Conv/Linear, or right after a Conv/Linear)"
            )
        if not (torch.isfinite(record.weight).all() and torch.isfinite(record.bias).all()):
            raise NetworkError(f"{where}: folding the constant into the layer before overflows")
        self.layers[-1] = record

    @staticmethod
    def _per_channel(t: torch.Tensor, where: str, what: str) -> torch.Tensor:
        """``t`` of shape (C,H,W) as (C,) when it is constant over each channel."""
        per = t[:, :1, :1]
        if not torch.equal(t, per.expand_as(t)):
            raise NetworkError(
                f"{where}: the {what} varies across pixels; only a scalar or per-channel "
                "constant folds into a Conv"
            )
        return per.reshape(-1).clone()

    def _fold_input(self, record, where: str):
        """The pending normalisation folded into ``record``, the first Conv2d/Linear."""
        a, b = self.pending
        if isinstance(record, Linear):
            a, b = a.reshape(-1), b.reshape(-1)
            return Linear(record.weight * a[None, :], record.bias + record.weight @ b)
        a = self._per_channel(a, where, "input normalisation's scale")
        b = self._per_channel(b, where, "input normalisation's shift")
        if tuple(record.padding) != (0, 0) and (b != 0).any():
            raise NetworkError(
                f"{where}: the input normalisation shifts the input and this Conv pads it with "
                f"zeros (padding {tuple(record.padding)}); folding the shift into the Conv would "
                "change its border outputs, so it is refused (normalise before the network, "
                "or use padding 0)"
            )
        weight = record.weight * a[None, :, None, None]
        bias = record.bias + (record.weight * b[None, :, None, None]).sum(dim=(1, 2, 3))
        return Conv2d(weight, bias, record.stride, record.padding)

    def layer(self, record, where: str) -> None:
        """Append a layer record (float64 tensors)."""
        self._open(where)
        if self.pending is not None and not isinstance(record, (Conv2d, Linear, Flatten)):
            raise NetworkError(
                f"{where}: the input normalisation must be followed by the first Conv or "
                f"Linear layer, not by {type(record).__name__}"
            )
        try:
            shape = record.out_shape(self.shape)
        except NetworkError as exc:
            raise NetworkError(f"{where}: {exc}") from None
        if self.pending is not None:
            if isinstance(record, Flatten):
                self.pending = (self.pending[0].reshape(-1), self.pending[1].reshape(-1))
            else:
                record = self._fold_input(record, where)
                self.pending = None
                if not (torch.isfinite(record.weight).all() and torch.isfinite(record.bias).all()):
                    raise NetworkError(f"{where}: folding the input normalisation overflows")
        self.layers.append(record)
        self.shape = shape

    def batchnorm(self, stats, where: str) -> None:
        """BatchNorm in eval semantics (``stats``: mean, var, gamma, beta, eps)."""
        self._open(where)
        mean = stats[0]
        features = self.shape[0]
        if self._before_layers():
            if mean.numel() != features:
                raise NetworkError(
                    f"{where} has {mean.numel()} features, its input has {features}"
                )
            scale, shift = _batchnorm_affine(*stats, label=where)
            view = (-1,) + (1,) * (len(self.shape) - 1)
            a = scale.reshape(view).expand(self.shape).clone()
            self._affine(a, shift.reshape(view).expand(self.shape).clone(), where)
            return
        target = Conv2d if len(self.shape) == 3 else Linear
        self.layers[-1] = _fold_bn(self.layers[-1], target, stats, where)

    def reshape(self, dims, where: str) -> None:
        """A reshape to ``dims`` (ints, -1 and BATCH): a flatten to (batch, -1), or the one
        output per sample to (batch,)."""
        self._open(where)
        dims = list(dims)
        n = _numel(self.shape)
        if n == 1 and len(dims) == 1 and dims[0] in (-1, BATCH):
            self.squeeze(where)
            return
        first_ok = len(dims) == 2 and (dims[0] == BATCH or (dims[0] == -1 and dims[1] == n))
        if not (first_ok and dims[1] in (-1, n)):
            shown = "(" + ", ".join(str(d) for d in dims) + ")"
            raise NetworkError(
                f"{where}: a reshape to {shown} is not supported; only a flatten of one sample "
                f"of shape {_shape_str(self.shape)} to (batch, -1) or (batch, {n})"
            )
        self.layer(Flatten(), where)

    def squeeze(self, where: str) -> None:
        """The one output per sample squeezed to (batch,); nothing may follow it."""
        self._open(where)
        if _numel(self.shape) != 1:
            raise NetworkError(
                f"{where}: squeezes one sample of shape {_shape_str(self.shape)}; only the "
                "single output may be squeezed"
            )
        self.squeezed = where

    def finish(self, name: str = "") -> Network:
        if self.pending is not None:
            raise NetworkError("the input normalisation is not followed by a Conv or Linear layer")
        if self._before_layers():
            raise NetworkError("there is no Conv or Linear layer between the input and the output")
        return Network(tuple(self.layers), self.input_shape, name)


# -- provenance -----------------------------------------------------------------------------


def _layer_signature(layer) -> str:
    if isinstance(layer, Conv2d):
        o, i, kh, kw = layer.weight.shape
        return (
            f"Conv2d(out={o},in={i},k={kh}x{kw},"
            f"stride={tuple(layer.stride)},padding={tuple(layer.padding)})"
        )
    if isinstance(layer, Linear):
        return f"Linear(out={layer.weight.shape[0]},in={layer.weight.shape[1]})"
    if isinstance(layer, MaxPool2d):
        return (
            f"MaxPool2d(k={tuple(layer.kernel)},"
            f"stride={tuple(layer.stride)},padding={tuple(layer.padding)})"
        )
    if isinstance(layer, AvgPool2d):
        return (
            f"AvgPool2d(k={tuple(layer.kernel)},"
            f"stride={tuple(layer.stride)},padding={tuple(layer.padding)})"
        )
    return type(layer).__name__


def weights_sha256(network: Network) -> str:
    """Hex sha256 over the input shape, each layer's structure and its parameters.

    Parameters enter in layer order (weight, then bias) as little-endian float64 bytes,
    so the digest does not depend on device or storage dtype, only on the values. The
    network's name is not part of it.
    """
    h = hashlib.sha256()
    h.update(b"sensopt-network-v1\n")
    h.update(f"input={tuple(network.input_shape)}\n".encode())
    for layer in network.layers:
        h.update(_layer_signature(layer).encode() + b"\n")
        for t in (getattr(layer, "weight", None), getattr(layer, "bias", None)):
            if t is not None:
                arr = t.detach().to(device="cpu", dtype=torch.float64).contiguous().numpy()
                h.update(arr.astype("<f8", copy=False).tobytes())
    return h.hexdigest()
