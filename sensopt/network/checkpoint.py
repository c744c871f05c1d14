"""Checkpoint files read safely: tensors only, never code.

:func:`load_state_dict_file` reads a torch checkpoint with ``weights_only=True`` after
checking the file (a regular file within the memory limit, whose zip members do not
inflate beyond it). torch's weights-only unpickler reads pickle protocol 2 only; a
checkpoint saved with protocol 3 to 5 is rewritten to protocol 2 first, opcode for opcode
(:func:`_protocol_2_pickle`), and still read by that unpickler only.
"""
from __future__ import annotations

import io
import os
import pickle
import pickletools
import re
import struct
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Union

import torch

from ..core import params
from .errors import NetworkError
from .tensors import one_line

_WRAPPER_KEYS = ("state_dict", "model_state_dict")


def key_text(key, limit: int = 80) -> str:
    """An untrusted state-dict key as it may appear in a message (``ascii()``, cut short)."""
    text = ascii(key)
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return text if isinstance(key, str) else f"{text} ({type(key).__name__})"


def key_list(keys, shown: int = 6) -> str:
    keys = list(keys)
    text = ", ".join(
        k if isinstance(k, str) and _PLAIN_KEY.fullmatch(k) else key_text(k) for k in keys[:shown]
    )
    return text + (f" (and {len(keys) - shown} more)" if len(keys) > shown else "")


_PLAIN_KEY = re.compile(r"[A-Za-z0-9_.]{1,80}")


def _check_unpacked_size(path: Path) -> None:
    """Refuse a checkpoint that would unpack to more than the memory limit.

    A torch checkpoint is a zip; its members may be deflated, so a small file can inflate
    to any size. The sizes come from the zip directory, before torch reads anything.
    """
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
        detail = one_line(lines[0]) if lines else "unpickling failed"
        return NetworkError(
            f"cannot read checkpoint {path}: corrupt or not a torch.save file ({detail})"
        )
    if isinstance(exc, EOFError):
        return NetworkError(f"cannot read checkpoint {path}: the file is empty or truncated")
    detail = one_line(msg) or type(exc).__name__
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
            raise NetworkError(f"checkpoint {path} has a non-string key {key_text(key)}")
        if not isinstance(value, torch.Tensor):
            raise NetworkError(
                f"checkpoint {path}: entry {key_text(key)} is a {type(value).__name__}, not a tensor"
            )
        name = key[len("module."):] if key.startswith("module.") else key
        if name in out:
            raise NetworkError(
                f"checkpoint {path}: key {key_text(name)} appears with and without 'module.'"
            )
        out[name] = value
    if not out:
        raise NetworkError(f"checkpoint {path} holds no tensors")
    return out




__all__ = ["key_list", "key_text", "load_state_dict_file"]
