"""Checks for every parameter where it enters (CLI, study TOML, Python API).

Each check returns the value in its canonical type or raises :class:`ParameterError`, one
line naming the parameter, what it must be and what it got. Sizes that decide an
allocation are checked against a memory estimate before anything is allocated.
"""
from __future__ import annotations

import math
import os
import re
from numbers import Integral, Real
from typing import Optional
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
    """A byte count in GiB, as messages print it."""
    return f"{n / (1 << 30):.3g} GiB"


def require_memory(what: str, nbytes: float) -> None:
    """Refuse, before allocating, a stage whose estimated memory exceeds :func:`memory_limit`."""
    limit = memory_limit()
    if not nbytes <= limit:
        raise ParameterError(f"{what} would need about {gib(nbytes)}, more than the "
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


__all__ = ["BYTES_PER_PIECE", "FALLBACK_MEMORY_LIMIT", "ParameterError", "batch", "device", "gib",
           "memory_limit", "pieces", "positive", "require_memory", "whole"]
