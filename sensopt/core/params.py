"""Checks for every parameter where it enters (CLI, study TOML, Python API).

Each check returns the value in its canonical type or raises :class:`ParameterError`, one
line naming the parameter, what it must be and what it got. Sizes that decide an
allocation are checked against a memory estimate before anything is allocated
(:func:`require_memory`, the one rule: half the memory this process may use). Every input
file is read through :func:`read_input_bytes`: a regular file (links resolved) within its
size cap, checked before reading; TOML and JSON inputs nest at most :data:`MAX_NESTING` deep.
"""
from __future__ import annotations

import math
import os
import re
import stat
from numbers import Integral, Real
from typing import Callable, Optional

import numpy as np

from .errors import SensoptError


class ParameterError(SensoptError, ValueError):
    """A parameter outside its domain: one line naming it."""


#: The memory limit when the machine's memory cannot be read (see memory_limit).
FALLBACK_MEMORY_LIMIT = 8 * 2**30


def _cgroup_memory_limit() -> Optional[int]:
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path, encoding="ascii") as f:
                text = f.read(64).strip()
        except (OSError, UnicodeDecodeError):
            continue
        if text.isdigit() and 0 < int(text) < 2**62:  # "max" or a huge number: no limit
            return int(text)
    return None


def memory_limit() -> int:
    """The most memory one array, one file read or one stage may plan to claim, in bytes.

    Half of the smallest of: the physical RAM (``SC_PHYS_PAGES * SC_PAGE_SIZE``), the
    container's cgroup memory limit and the process's soft ``RLIMIT_AS``, where each can
    be read; :data:`FALLBACK_MEMORY_LIMIT` (8 GiB) when none can.
    """
    bounds = []
    try:
        bounds.append(int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE")))
    except (AttributeError, OSError, ValueError):
        pass
    cgroup = _cgroup_memory_limit()
    if cgroup is not None:
        bounds.append(cgroup)
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
        if soft not in (resource.RLIM_INFINITY, -1) and soft > 0:
            bounds.append(int(soft))
    except (ImportError, AttributeError, OSError, ValueError):
        pass
    bounds = [b for b in bounds if b > 0]
    return min(bounds) // 2 if bounds else FALLBACK_MEMORY_LIMIT


def gib(n: float) -> str:
    """A byte count in GiB, as messages print it (a count too large for a float: inf)."""
    try:
        x = n / (1 << 30)
    except OverflowError:
        x = math.inf
    return f"{x:.3g} GiB"


def require_memory(what: str, nbytes: float, error: Callable = ParameterError) -> None:
    """Refuse, before allocating, a stage whose estimated memory exceeds :func:`memory_limit`
    (``error(message)`` is raised: a stage's own error class)."""
    limit = memory_limit()
    if not nbytes <= limit:
        raise error(f"{what} would need about {gib(nbytes)}, more than the "
                    f"{gib(limit)} allowed (half of the memory this process may use)")


def whole(name: str, value, low: int = 1, high: int | None = None) -> int:
    """A whole number in [low, high]."""
    ok = isinstance(value, Integral) and not isinstance(value, bool)
    if not ok and isinstance(value, Real) and not isinstance(value, bool):
        ok = math.isfinite(value) and float(value).is_integer()
    if not ok:
        raise ParameterError(f"{name} must be a whole number, got {value!r}")
    value = int(value)
    if value < low or (high is not None and value > high):
        span = f">= {low}" if high is None else f"between {low} and {high}"
        raise ParameterError(f"{name} must be {span}, got {value}")
    return value


def positive(name: str, value, unit: str = "", allow_inf: bool = False) -> float:
    """A number > 0, finite unless ``allow_inf``."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = float("nan")
    if isinstance(value, bool) or not x > 0 or (math.isinf(x) and not allow_inf):
        what = "a positive number" if allow_inf else "a positive, finite number"
        raise ParameterError(f"{name} must be {what}{' of ' + unit if unit else ''}, got {value!r}")
    return x


_DEVICE = re.compile(r"^(cpu|auto|cuda(:\d+)?)$")


def device(name: str) -> str:
    """cpu, cuda, cuda:N or auto (auto: cuda when available); refuses a device not here."""
    if not isinstance(name, str) or not _DEVICE.match(name):
        raise ParameterError(f"device must be cpu, cuda, cuda:N or auto, got {name!r}")
    if name == "cpu":
        return name
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if not torch.cuda.is_available():
        raise ParameterError(f"device {name}: no CUDA device is available here")
    if ":" in name and int(name.split(":")[1]) >= torch.cuda.device_count():
        raise ParameterError(f"device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return name


# bytes a (pose, piece) pair holds while a case is certified: the bound arrays, the piece
# set and its copies in branch and bound, the criterion's candidate tables (an estimate
# with room to spare, measured at about 100 bytes per piece on the highway study)
BYTES_PER_PIECE = 512


# bytes one worker process holds before its first case: measured at 224 MiB after importing
# torch and sensopt (a case adds its own, checked by the other estimates)
BYTES_PER_WORKER = 256 * 2**20


def workers(n: int) -> int:
    """``n`` worker processes (each imports torch), checked against the memory estimate
    before any is started."""
    n = whole("workers", n, 1)
    require_memory(f"workers {n} ({n} processes of about {BYTES_PER_WORKER >> 20} MiB each)",
                   float(n) * BYTES_PER_WORKER)
    return n


def pieces(value, poses: int) -> int:
    """Pieces per pose, with the whole case's piece arrays checked against memory."""
    n = whole("pieces", value, 1)
    require_memory(f"pieces {n} on {poses} poses", float(n) * poses * BYTES_PER_PIECE)
    return n


def batch(value, width: int) -> int | None:
    """(pose, piece) pairs bounded together; ``width`` is the widest layer of the network.
    None stays None: the bound engine sizes the batch to the network itself."""
    if value is None:
        return None
    n = whole("batch", value, 1)
    # a bounded batch holds about a dozen tensors of (batch, width) float64
    require_memory(f"batch {n} on a network {width} units wide", float(n) * width * 8 * 12)
    return n


# ------------------------------------------------------------------ input files


#: the most bytes one text input may hold: a TOML file (run, study, architecture,
#: preprocess spec), a JSON record (result, closed-loop record, resume part, world file) or
#: a CSV table. The largest JSON sensopt ships (studies/highway/closedloop.json) is 245 KB,
#: so 64 MiB is more than 100 times it. Binary inputs (captures, checkpoints, ONNX files)
#: are capped by :func:`memory_limit` instead.
TEXT_CAP = 64 * 2**20

#: the deepest nesting of arrays and tables (objects) a TOML or JSON input may have; the
#: files sensopt writes nest 6 deep
MAX_NESTING = 100


class InputFileError(SensoptError, ValueError):
    """An input that is not a regular file within its size cap, checked before reading."""


_NOT_REGULAR = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                (stat.S_ISSOCK, "a socket"))


def _size_text(n: int) -> str:
    return f"{n} bytes" if n < 2**20 else f"{n / 2**20:.3g} MiB" if n < 2**30 else gib(n)


def _input_error(path, error: Optional[Callable]):
    return error if error is not None else (lambda problem: InputFileError(f"{path}: {problem}"))


def _check_mode(st: os.stat_result, what: str, cap: int, fail) -> int:
    if not stat.S_ISREG(st.st_mode):
        kind = next((k for test, k in _NOT_REGULAR if test(st.st_mode)), "not a regular file")
        return fail(f"the {what} is not a regular file but {kind}")
    if st.st_size > cap:
        return fail(f"the {what} is {_size_text(st.st_size)}, over the limit of {_size_text(cap)}"
                    f"{' (half of the memory this process may use)' if cap == memory_limit() else ''}")
    return st.st_size


def check_input_file(path, what: str = "file", cap: Optional[int] = None,
                     error: Optional[Callable] = None) -> int:
    """The size of the input ``path`` when it is a regular file (links resolved) of at
    most ``cap`` bytes (default :func:`memory_limit`); otherwise raise ``error(problem)``
    (default :class:`InputFileError` with the path in front), before anything is read: a
    FIFO would block the reader, a device such as /dev/zero never ends."""
    fail_with = _input_error(path, error)

    def fail(problem):
        raise fail_with(problem)

    cap = memory_limit() if cap is None else int(cap)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        fail("cannot read: no such file")
    except OSError as exc:
        fail(f"cannot read ({exc.strerror or exc})")
    return _check_mode(st, what, cap, fail)


def read_input_bytes(path, what: str = "file", cap: Optional[int] = None,
                     error: Optional[Callable] = None) -> bytes:
    """The bytes of the input ``path``, checked as :func:`check_input_file` checks it. The
    file is opened without blocking and checked again on the open descriptor, so a FIFO
    swapped in after the first check cannot block the read, and at most ``cap`` bytes
    are read even if the file grows meanwhile."""
    fail_with = _input_error(path, error)

    def fail(problem):
        raise fail_with(problem)

    cap = memory_limit() if cap is None else int(cap)
    check_input_file(path, what, cap, error)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        fail("cannot read: no such file")
    except OSError as exc:
        fail(f"cannot read ({exc.strerror or exc})")
    try:
        size = _check_mode(os.fstat(fd), what, cap, fail)
        # one read of the whole file (a single allocation) in the usual case; more only for a
        # file over one read's 2 GiB or one that grew since it was checked (at most cap + 1)
        chunks, got, want = [], 0, min(size, cap) + 1
        while got <= cap:
            chunk = os.read(fd, min(want, cap + 1 - got, 0x7FFFF000))
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
            want = max(size + 1 - got, 1 << 16)  # the rest, or a probe for growth past the size
    except OSError as exc:
        fail(f"cannot read ({exc.strerror or exc})")
    except MemoryError:
        fail("not enough memory to read it")
    finally:
        os.close(fd)
    if got > cap:
        fail(f"the {what} grew past the limit of {_size_text(cap)} while it was read")
    return b"".join(chunks)


def read_input_text(path, what: str = "file", cap: int = TEXT_CAP, error: Optional[Callable] = None,
                    encoding: str = "utf-8-sig") -> str:
    """The text of the input ``path`` (:func:`read_input_bytes`, default cap
    :data:`TEXT_CAP`), decoded; text that is not ``encoding`` raises ``error``."""
    data = read_input_bytes(path, what, cap, error)
    try:
        return data.decode(encoding)
    except UnicodeDecodeError:
        raise _input_error(path, error)(f"cannot read (not {encoding.split('-sig')[0].upper()} text)") from None


def bracket_depth(text: str) -> int:
    """The deepest nesting of ``[``/``{`` in ``text`` (strings and comments already
    removed by the caller); counted without recursion, so any depth is safe to measure."""
    b = np.frombuffer(text.encode("utf-8", "surrogatepass"), dtype=np.uint8)
    where = np.flatnonzero((b == 91) | (b == 93) | (b == 123) | (b == 125))  # [ ] { }
    if where.size == 0:
        return 0
    step = np.where((b[where] == 91) | (b[where] == 123), 1, -1)
    return max(int(np.cumsum(step).max()), 0)


def data_depth(obj) -> int:
    """The nesting depth of dicts and lists in ``obj`` (a parsed document), without recursion."""
    best, stack = 0, [(obj, 1)]
    while stack:
        x, d = stack.pop()
        if isinstance(x, dict):
            values = x.values()
        elif isinstance(x, list):
            values = x
        else:
            continue
        if d > best:
            best = d
            if best > MAX_NESTING:
                return best
        stack.extend((v, d + 1) for v in values)
    return best


__all__ = ["BYTES_PER_PIECE", "BYTES_PER_WORKER", "FALLBACK_MEMORY_LIMIT", "InputFileError", "MAX_NESTING", "ParameterError",
           "TEXT_CAP", "batch", "bracket_depth", "check_input_file", "data_depth", "device", "gib",
           "memory_limit", "pieces", "positive", "read_input_bytes", "read_input_text", "require_memory",
           "whole", "workers"]
