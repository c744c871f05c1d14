"""Captures in ``.npz`` archives: read (checked on every header first) and written.

An archive holds ``clear``, one array per condition and optionally ``pose`` and
``station``. It is untrusted: member names are checked before anything else is read,
nothing is unpickled, and an array whose declared size exceeds
:func:`sensopt.core.params.memory_limit` (half of the memory this process may use) is
refused before it is allocated.
"""
from __future__ import annotations

import hashlib
import io
import math
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..core import params
from ..core.storage import write_npz
from .preprocess import unit_clip
from .record import (RESERVED_KEYS, Captures, CapturesError, PathLike, check_condition_name, check_condition_names,
                     over_limit, shown)

__all__ = ["read_npz", "write_captures"]


_READ_ERRORS = (
    zipfile.BadZipFile,
    zipfile.LargeZipFile,
    zlib.error,
    ValueError,
    OSError,
    EOFError,
    KeyError,
    NotImplementedError,  # zipfile: an unsupported compression method
    RuntimeError,  # zipfile: an encrypted member
    struct.error,
    UnicodeDecodeError,
)
_NPY_MAGIC = b"\x93NUMPY"


def _npy_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo, key: str, where: str):
    """(shape, dtype, header length) of one .npy member, read without reading its data."""
    fmt = np.lib.format
    with zf.open(info) as fp:
        version = fmt.read_magic(fp)
        if version == (1, 0):
            shape, _, dtype = fmt.read_array_header_1_0(fp)
        elif version == (2, 0):
            shape, _, dtype = fmt.read_array_header_2_0(fp)
        else:
            raise CapturesError(
                where, f"{key} is in .npy format version {version[0]}.{version[1]} "
                "(sensopt reads 1.0 and 2.0)"
            )
        return tuple(shape), dtype, fp.tell()


def _npz_arrays(data: bytes, where: str, limit: int) -> dict[str, np.ndarray]:
    """The arrays of an npz archive held in ``data``, each checked on its header first.

    Member names are checked (``NAME.npy``, NAME a reserved key or a valid condition name,
    no name twice), every header is read and its dtype (no objects: nothing is unpickled)
    and declared size checked against ``limit`` before any array is allocated.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as e:
        if data.startswith(_NPY_MAGIC):
            raise CapturesError(where, "not an npz archive (a single .npy array or another format)") from None
        detail = str(e) if data.startswith(b"PK") else "neither a zip archive nor an .npy array"
        raise CapturesError(where, f"not a readable npz archive, truncated or another format ({detail})") from None
    members: list[tuple[str, zipfile.ZipInfo]] = []
    with zf:
        seen = set()
        for info in zf.infolist():
            name = info.filename
            if not name.endswith(".npy") or info.is_dir():
                raise CapturesError(where, f"archive member {shown(name)} is not an .npy array")
            key = name[: -len(".npy")]
            if key in seen:
                raise CapturesError(where, f"archive member {shown(name)} appears twice")
            seen.add(key)
            if key not in RESERVED_KEYS:
                check_condition_name(key, where)
            members.append((key, info))
        check_condition_names(where, [k for k, _ in members if k not in RESERVED_KEYS])
        need = len(data)  # the file's bytes stay in memory while the arrays are read
        for key, info in members:
            shape, dtype, offset = _npy_header(zf, info, key, where)
            if dtype.hasobject:
                raise CapturesError(
                    where,
                    f"{key} has unsupported dtype object (frames must be uint8 or a float dtype; "
                    "sensopt never unpickles)",
                )
            if any(d < 0 for d in shape):
                raise CapturesError(where, f"{key} declares a negative dimension in shape {shape}")
            count = math.prod(shape)
            nbytes = count * dtype.itemsize
            what = f"{key} declares shape {shape} of {dtype} ="
            if nbytes > limit:
                raise CapturesError(where, over_limit(what, nbytes, limit))
            if info.file_size < offset + nbytes:
                raise CapturesError(
                    where,
                    f"{what} {nbytes} bytes of data but its archive member holds only "
                    f"{max(info.file_size - offset, 0)} (truncated or corrupt)",
                )
            need += nbytes + 8 * count  # as stored, plus the float64 copy Captures keeps
        if need > limit:
            raise CapturesError(
                where, over_limit("reading these arrays (stored and as float64) needs", need, limit)
            )
        arrays: dict[str, np.ndarray] = {}
        for key, info in members:
            with zf.open(info) as fp:
                arrays[key] = np.lib.format.read_array(fp, allow_pickle=False)
    return arrays


def read_npz(path: Path, preprocess) -> Captures:
    where = str(path)
    limit = params.memory_limit()
    data = params.read_input_bytes(path, "file", limit, lambda problem: CapturesError(where, problem))
    digest = hashlib.sha256(data).hexdigest()
    try:
        arrays = _npz_arrays(data, where, limit)
    except CapturesError:
        raise
    except MemoryError:
        raise CapturesError(where, "not enough memory to read the arrays") from None
    except _READ_ERRORS as e:
        detail = str(e) or type(e).__name__
        if "pickle" in detail:  # numpy's hint would suggest unpickling; never do that
            detail = "an array needs unpickling"
        raise CapturesError(
            where, f"not a readable npz archive, truncated or another format ({detail})"
        ) from None
    if "clear" not in arrays:
        keys = ", ".join(arrays) or "none"
        raise CapturesError(where, f"missing 'clear' array (keys: {keys})")
    conditions = {k: v for k, v in arrays.items() if k not in RESERVED_KEYS}
    if not conditions:
        raise CapturesError(where, "no condition array (need one key besides clear, pose, station)")
    caps = Captures(
        clear=arrays["clear"],
        conditions=conditions,
        pose=arrays.get("pose"),
        station=arrays.get("station"),
        source=where,
        sha256=digest,
    )
    if preprocess is None:
        return caps
    # the preprocessed arrays accumulate: their claims together (an upper bound), before the first
    preprocess.require_memory([caps.clear.shape] * (1 + len(caps.conditions)), where)
    return Captures(
        clear=unit_clip(preprocess.apply(caps.clear, where)),
        conditions={n: unit_clip(preprocess.apply(a, where)) for n, a in caps.conditions.items()},
        pose=caps.pose,
        station=caps.station,
        source=where,
        sha256=digest,
    )


_WRITE_DTYPES = {np.dtype(np.float64): "float64", np.dtype(np.float32): "float32", np.dtype(np.uint8): "uint8"}


def write_captures(path: PathLike, captures: Captures, dtype=np.float64, compress: bool = True) -> Path:
    """Write ``captures`` to an npz archive at ``path`` (exactly that name).

    Frames are stored as ``dtype``: float64 (default, exact), float32 (within 6e-8) or
    uint8 (``round(255 x)``; exact only for frames that came from uint8). ``pose`` and
    ``station`` are stored as float64 when present. The file is written to a temporary
    name in the same folder and then renamed over ``path``.
    """
    path = Path(path)
    where = str(path)
    if not isinstance(captures, Captures):
        raise CapturesError(where, f"write_captures needs a Captures, got {type(captures).__name__}")
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise CapturesError(where, f"unsupported frame dtype {dtype!r} (use float64, float32 or uint8)") from None
    if dt not in _WRITE_DTYPES:
        raise CapturesError(where, f"unsupported frame dtype {dt} (use float64, float32 or uint8)")

    def frames(a: np.ndarray) -> np.ndarray:
        if dt == np.uint8:
            return np.rint(a * 255.0).astype(np.uint8)
        return a.astype(dt)

    out = {"clear": frames(captures.clear)}
    for name, arr in captures.conditions.items():
        out[name] = frames(arr)
    if captures.pose is not None:
        out["pose"] = captures.pose
    if captures.station is not None:
        out["station"] = captures.station
    return write_npz(path, compressed=compress, **out)  # atomic; OutputError names the path
