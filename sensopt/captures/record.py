"""Camera captures: the clear and weather frames that span the disturbance family.

At each of P poses along a route the camera saw a clear frame and one frame per weather
condition (``fog``, ``night``, ...), all from the same camera pose. The family certified
at pose p for condition c is the segment ``clear[p] + s * (cond[p] - clear[p])``,
``s`` in [0, 1]. A :class:`Captures` record holds those frames as float64 arrays in
[0, 1], shaped (P, C, H, W), with the optional route pose and arc length of every frame.

Captures come from an ``.npz`` archive (:func:`read_captures`, :func:`write_captures`),
from a folder of PNG frames (optionally cropped and area-downsampled by a
:class:`Preprocess`), or from arrays in memory (:func:`captures_from_arrays`). Every
route leads through the same validation (:func:`_normalize`), and every problem is
reported as a one-line :class:`CapturesError` that names the file.

Captures files are untrusted. Condition names (npz keys, PNG subfolder names, mapping
keys) must pass :func:`check_condition_name` before anything else is read, so a name can
be printed and used as one path component. Nothing is unpickled. An npz member's header
is read first and an array whose declared size exceeds :func:`sensopt.core.params.memory_limit` (half
of the memory this process may use) is refused before it is allocated; a PNG frame's
size is read from its header and refused above :data:`MAX_FRAME_PIXELS` before decoding.
"""
from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import re
import struct
import warnings
import zipfile
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Mapping, Optional, Union

import numpy as np

from ..core import params
from ..core.compat import read_toml
from ..core.names import SAFE_NAME, one_line
from ..core.errors import SensoptError

__all__ = [
    "CONDITION_NAME_RE",
    "Captures",
    "CapturesError",
    "MAX_FRAME_PIXELS",
    "Preprocess",
    "area_weights",
    "captures_from_arrays",
    "check_condition_name",
    "read_captures",
    "write_captures",
]

PathLike = Union[str, "os.PathLike[str]"]

#: npz keys (and in-memory names) that are not weather conditions.
RESERVED_KEYS = ("clear", "pose", "station")

#: What a condition name must be, in full: :data:`sensopt.core.names.SAFE_NAME` (1 to 64 ASCII
#: letters, digits and ``_ . + -``, starting with a letter or a digit), and none of the
#: reserved keys (:func:`check_condition_name`).
CONDITION_NAME_RE = SAFE_NAME

#: Most pixels (W x H) one PNG frame may declare; checked on its header before decoding.
#: 2**26 = 8192 x 8192, below Pillow's own decompression-bomb limit.
MAX_FRAME_PIXELS = 1 << 26
#: the largest pixel index or size a preprocess spec may name (sizes are then checked
#: against memory before anything is allocated)
MAX_PIXELS_PER_SIDE = 1 << 20

_IN_MEMORY = "in-memory captures"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_INDEX_STEM = re.compile(r"[0-9]+")  # used with fullmatch: "$" would pass a trailing newline
_PLAIN_FILE_NAME = re.compile(r"[A-Za-z0-9_.+-]{1,128}")


class CapturesError(SensoptError, ValueError):
    """Captures that sensopt cannot use. The message is one line naming the file.

    Whitespace runs (newlines included) become one space and any other non-printable
    character is escaped, so a hostile name can neither break the line nor reach the
    terminal as an escape sequence.
    """

    def __init__(self, where: str, problem: Optional[str] = None):
        if problem is None:  # one argument: the whole message (also how pickle rebuilds it)
            where, problem = "", where
        text = f"{where}: {problem}" if where else str(problem)
        super().__init__(one_line(text))


def _shown(name, limit: int = 80) -> str:
    """An untrusted name as it may appear in a message: ``ascii()``, cut to ``limit``."""
    text = ascii(name) if isinstance(name, str) else f"of type {type(name).__name__}"
    return text if len(text) <= limit else text[: limit - 4] + "...'"


def _file_label(name: str) -> str:
    """A file name from a folder listing: as is when plain, else its ``ascii()`` form."""
    return name if _PLAIN_FILE_NAME.fullmatch(name) else _shown(name)


def check_condition_name(name, where: str = "") -> str:
    """Return ``name`` when it may name a weather condition, else raise CapturesError.

    A condition name matches :data:`CONDITION_NAME_RE` in full and is none of
    :data:`RESERVED_KEYS` (in any letter case: ``Clear/`` and ``clear/`` are one folder on
    some file systems). The error names the offending name through ``ascii()``, so control
    characters are never printed raw. ``where`` prefixes the message (e.g. a file name).
    """
    if not isinstance(name, str):
        raise CapturesError(where, f"condition name {_shown(name)} is not a string")
    if not CONDITION_NAME_RE.fullmatch(name):
        raise CapturesError(
            where,
            f"condition name {_shown(name)} is not allowed (use 1 to 64 characters "
            "A-Z a-z 0-9 _ . + -, starting with a letter or digit)",
        )
    if name.lower() in RESERVED_KEYS:
        raise CapturesError(
            where, f"condition name {name!r} is reserved ({', '.join(RESERVED_KEYS)})"
        )
    return name


def _check_condition_names(where: str, names) -> None:
    """Every name is a valid condition name and no two differ only in letter case."""
    seen: dict[str, str] = {}
    for name in names:
        check_condition_name(name, where)
        other = seen.setdefault(name.lower(), name)
        if other != name:
            raise CapturesError(
                where, f"condition names {other!r} and {name!r} differ only in letter case"
            )


def _over_limit(what: str, need: int, limit: int) -> str:
    return (
        f"{what} {params.gib(need)}, over the memory limit of {params.gib(limit)} "
        "(half of the memory this process may use); refusing to allocate it"
    )


# --------------------------------------------------------------------------------------
# Validation: the one place where frames, pose and station are checked and normalized.
# --------------------------------------------------------------------------------------


def _frame_kind(where: str, name: str, arr: np.ndarray) -> str:
    """'f' for a float array, 'u8' for uint8; anything else is refused."""
    dt = arr.dtype
    if dt.kind == "f":
        return "f"
    if dt == np.uint8:
        return "u8"
    raise CapturesError(
        where, f"{name} has unsupported dtype {dt} (frames must be uint8 or a float dtype)"
    )


def _check_float_frames(where: str, name: str, arr: np.ndarray) -> None:
    nan = int(np.count_nonzero(np.isnan(arr)))
    inf = int(np.count_nonzero(np.isinf(arr)))
    if nan or inf:
        raise CapturesError(
            where, f"{name} holds {nan + inf} non-finite values ({nan} NaN, {inf} inf)"
        )
    lo, hi = float(arr.min()), float(arr.max())
    if lo < 0.0 or hi > 1.0:
        raise CapturesError(where, f"{name} values outside [0, 1]: min {lo:.6g}, max {hi:.6g}")


def _to_unit_float64(arr: np.ndarray, kind: str) -> np.ndarray:
    if kind == "u8":
        return arr.astype(np.float64) / 255.0
    return np.array(arr, dtype=np.float64, order="C", copy=True)


def _route_array(where: str, name: str, value, shape: tuple[int, ...], layout: str) -> np.ndarray:
    arr = _as_array(where, name, value)
    if arr.dtype.kind not in "iuf":
        raise CapturesError(where, f"{name} has unsupported dtype {arr.dtype} (need real numbers)")
    if arr.shape != shape:
        raise CapturesError(
            where, f"{name} must have shape {layout} = {shape}, got {tuple(arr.shape)}"
        )
    arr = np.array(arr, dtype=np.float64, order="C", copy=True)
    bad = int(np.count_nonzero(~np.isfinite(arr)))
    if bad:
        raise CapturesError(where, f"{name} holds {bad} non-finite values (NaN or inf)")
    return arr


def _as_array(where: str, name: str, value) -> np.ndarray:
    try:
        return np.asarray(value)
    except (TypeError, ValueError) as e:
        raise CapturesError(where, f"{name} is not an array ({e})") from None


def _normalize(where, clear, conditions, pose, station):
    """Check everything and return (clear, conditions, pose, station) as float64 arrays."""
    clear = _as_array(where, "clear", clear)
    kind = _frame_kind(where, "clear", clear)
    if clear.ndim != 4:
        raise CapturesError(
            where, f"clear must be 4-D (P, C, H, W), got {clear.ndim}-D shape {tuple(clear.shape)}"
        )
    if clear.shape[0] == 0:
        raise CapturesError(where, f"clear holds no poses (P = 0, shape {tuple(clear.shape)})")
    if any(n == 0 for n in clear.shape[1:]):
        raise CapturesError(where, f"clear has an empty frame shape {tuple(clear.shape)}")
    if not isinstance(conditions, Mapping):
        raise CapturesError(where, "conditions must be a mapping name -> array")
    if len(conditions) == 0:
        raise CapturesError(
            where, "no condition array (need at least one weather condition besides clear)"
        )
    _check_condition_names(where, list(conditions))
    arrays = {}
    for name, value in conditions.items():
        arr = _as_array(where, name, value)
        ckind = _frame_kind(where, name, arr)
        if ckind != kind:
            raise CapturesError(
                where,
                f"dtype mismatch: {name} has dtype {arr.dtype} but clear has {clear.dtype} "
                "(frames must be all uint8 or all float)",
            )
        if arr.shape != clear.shape:
            raise CapturesError(
                where,
                f"shape mismatch: {name} has shape {tuple(arr.shape)} but clear has "
                f"{tuple(clear.shape)}",
            )
        arrays[name] = arr
    if kind == "f":
        _check_float_frames(where, "clear", clear)
        for name, arr in arrays.items():
            _check_float_frames(where, name, arr)
    P = clear.shape[0]
    clear64 = _to_unit_float64(clear, kind)
    conds64 = {name: _to_unit_float64(arr, kind) for name, arr in arrays.items()}
    pose64 = None if pose is None else _route_array(where, "pose", pose, (P, 3), "(P, 3)")
    station64 = (
        None if station is None else _route_array(where, "station", station, (P,), "(P,)")
    )
    return clear64, conds64, pose64, station64


def _frozen(arr: Optional[np.ndarray]) -> Optional[np.ndarray]:
    if arr is not None:
        arr.setflags(write=False)
    return arr


def _array_digest(clear, conditions, pose, station) -> str:
    """Digest of normalized (float64) content: names, shapes and bytes, in order."""
    h = hashlib.sha256(b"sensopt-captures-v1\0")
    items = [("clear", clear), *conditions.items(), ("pose", pose), ("station", station)]
    for name, arr in items:
        if arr is None:
            continue
        a = np.ascontiguousarray(arr, dtype="<f8")
        h.update(name.encode("utf-8") + b"\0")
        h.update(repr(tuple(a.shape)).encode("ascii") + b"\0")
        h.update(a.tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------------------
# The record.
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, repr=False)
class Captures:
    """Clear and per-condition frames at P poses, float64 in [0, 1], shape (P, C, H, W).

    Constructing one validates and normalizes its arguments (uint8 frames are divided by
    255; every array is copied to float64 and made read-only). ``sha256`` left empty is
    filled with a digest of the array content.
    """

    clear: np.ndarray
    conditions: dict
    pose: Optional[np.ndarray] = None
    station: Optional[np.ndarray] = None
    source: str = ""
    sha256: str = ""

    def __post_init__(self):
        source = str(self.source) if self.source is not None else ""
        where = source or _IN_MEMORY
        clear, conds, pose, station = _normalize(
            where, self.clear, self.conditions, self.pose, self.station
        )
        for arr in (clear, *conds.values(), pose, station):
            _frozen(arr)
        sha = self.sha256 or _array_digest(clear, conds, pose, station)
        if not isinstance(sha, str):
            raise CapturesError(where, f"sha256 must be a hex string, got {type(sha).__name__}")
        object.__setattr__(self, "clear", clear)
        object.__setattr__(self, "conditions", conds)
        object.__setattr__(self, "pose", pose)
        object.__setattr__(self, "station", station)
        object.__setattr__(self, "source", source)
        object.__setattr__(self, "sha256", sha)

    @property
    def P(self) -> int:
        """Number of poses."""
        return int(self.clear.shape[0])

    @property
    def condition_names(self) -> tuple[str, ...]:
        """Condition names in insertion (file) order."""
        return tuple(self.conditions)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of every frame."""
        c, h, w = self.clear.shape[1:]
        return (int(c), int(h), int(w))

    def _where(self) -> str:
        return self.source or _IN_MEMORY

    def _require(self, name) -> None:
        if name not in self.conditions:
            raise CapturesError(
                self._where(),
                f"unknown condition {name!r}; available: {', '.join(self.conditions)}",
            )

    def segment(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(clear, cond) arrays, each (P, C, H, W), for the condition ``name``."""
        self._require(name)
        return self.clear, self.conditions[name]

    def select(self, stride: int = 1, conditions: Union[str, Iterable[str], None] = None) -> "Captures":
        """Every ``stride``-th pose (starting at pose 0) and only the named conditions.

        ``conditions`` is None (all, in their order), one name, or an iterable of names
        (kept in the order given). The result keeps ``source``; its ``sha256`` is the
        source digest when nothing was dropped, otherwise a digest of the selected arrays.
        """
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise CapturesError(self._where(), f"stride must be a positive integer, got {stride!r}")
        stride = int(stride)
        if conditions is None:
            names = list(self.conditions)
        elif isinstance(conditions, str):
            names = [conditions]
        else:
            names = list(conditions)
        for name in names:
            self._require(name)
        if len(set(names)) != len(names):
            raise CapturesError(self._where(), f"condition listed twice in {names}")
        if not names:
            raise CapturesError(self._where(), "select needs at least one condition")
        take = slice(None, None, stride)
        same = stride == 1 or self.P == 1
        same = same and names == list(self.conditions)
        return Captures(
            clear=self.clear[take],
            conditions={n: self.conditions[n][take] for n in names},
            pose=None if self.pose is None else self.pose[take],
            station=None if self.station is None else self.station[take],
            source=self.source,
            sha256=self.sha256 if same else "",
        )

    def __repr__(self) -> str:
        c, h, w = self.frame_shape
        extra = "".join(
            f", {k}" for k, v in (("pose", self.pose), ("station", self.station)) if v is not None
        )
        return (
            f"Captures(P={self.P}, frame={c}x{h}x{w}, conditions={list(self.conditions)}"
            f"{extra}, source={self.source!r}, sha256={self.sha256[:12]}...)"
        )


def captures_from_arrays(
    clear,
    conditions: Mapping[str, np.ndarray],
    pose=None,
    station=None,
    source: str = "",
) -> Captures:
    """Build and validate captures from arrays (uint8 or float in [0, 1])."""
    if isinstance(conditions, Mapping):
        conditions = dict(conditions)
    return Captures(clear=clear, conditions=conditions, pose=pose, station=station, source=source)


# --------------------------------------------------------------------------------------
# Preprocessing: crop, then exact area averaging (a linear map).
# --------------------------------------------------------------------------------------


@lru_cache(maxsize=64)
def _area_factors(n_in: int, n_out: int) -> tuple[np.ndarray, float]:
    """(M, d) with area weights M / d, shape (n_out, n_in).

    Output cell i covers input span [i * n_in / n_out, (i + 1) * n_in / n_out). Measured
    in units of 1 / n_out of an input pixel, the overlap with input pixel j is an
    integer; M holds overlap / n_out (0 or 1 for integer ratios, so block sums are exact)
    and d = n_in / n_out is the span of one output cell in input pixels.
    """
    edges_in = np.arange(n_in + 1, dtype=np.int64) * n_out  # input pixel j: [j n_out, (j+1) n_out)
    edges_out = np.arange(n_out + 1, dtype=np.int64) * n_in
    lo = np.maximum(edges_out[:-1, None], edges_in[None, :-1])
    hi = np.minimum(edges_out[1:, None], edges_in[None, 1:])
    overlap = np.clip(hi - lo, 0, None)
    m = overlap.astype(np.float64) / n_out
    m.setflags(write=False)
    return m, n_in / n_out


def area_weights(n_in: int, n_out: int) -> np.ndarray:
    """Area-averaging weights (n_out, n_in) along one axis; every row sums to 1."""
    for name, n in (("n_in", n_in), ("n_out", n_out)):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise CapturesError("area_weights", f"{name} must be a positive integer, got {n!r}")
    m, d = _area_factors(int(n_in), int(n_out))
    return m / d


def _int_pair(where: str, key: str, value, positive: bool) -> Optional[tuple[int, int]]:
    if value is None:
        return None
    try:
        a, b = value
    except (TypeError, ValueError):
        raise CapturesError(where, f"{key} must be a pair of integers, got {value!r}") from None
    out = []
    for v in (a, b):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise CapturesError(where, f"{key} must be a pair of integers, got {value!r}")
        if not -MAX_PIXELS_PER_SIDE <= v <= MAX_PIXELS_PER_SIDE:
            raise CapturesError(where, f"{key} {v} is beyond {MAX_PIXELS_PER_SIDE} pixels")
        out.append(int(v))
    if positive:
        if out[0] < 1 or out[1] < 1:
            raise CapturesError(where, f"{key} must be positive, got {tuple(out)}")
    elif out[0] < 0 or out[1] <= out[0]:
        raise CapturesError(where, f"{key} must be [start, stop) with 0 <= start < stop, got {tuple(out)}")
    return (out[0], out[1])


@dataclass(frozen=True)
class Preprocess:
    """Crop rows [r0, r1) and columns [c0, c1) (None = all), then area-average to ``size``.

    ``size`` is (W, H) of the output; None keeps the cropped size. The whole map is
    linear (a row and a column averaging matrix), so blending frames before or after
    preprocessing gives the same result to float precision. ``Preprocess()`` is the
    identity.
    """

    crop_rows: Optional[tuple[int, int]] = None
    crop_cols: Optional[tuple[int, int]] = None
    size: Optional[tuple[int, int]] = None

    _KEYS = ("crop_rows", "crop_cols", "size")

    def __post_init__(self):
        where = "preprocess"
        object.__setattr__(self, "crop_rows", _int_pair(where, "crop_rows", self.crop_rows, False))
        object.__setattr__(self, "crop_cols", _int_pair(where, "crop_cols", self.crop_cols, False))
        object.__setattr__(self, "size", _int_pair(where, "size", self.size, True))

    @classmethod
    def from_dict(cls, d: Mapping, where: str = "preprocess") -> "Preprocess":
        """From a mapping with any of the keys crop_rows, crop_cols, size."""
        if not isinstance(d, Mapping):
            raise CapturesError(where, f"preprocess spec must be a table, got {type(d).__name__}")
        unknown = [k for k in d if k not in cls._KEYS]
        if unknown:
            raise CapturesError(
                where, f"unknown preprocess key(s) {', '.join(map(str, unknown))}; allowed: {', '.join(cls._KEYS)}"
            )
        try:
            return cls(**{k: d[k] for k in cls._KEYS if k in d})
        except CapturesError as e:
            raise CapturesError(where, str(e)) from None

    @classmethod
    def from_toml(cls, path: PathLike) -> "Preprocess":
        """From a TOML file with top-level keys crop_rows, crop_cols, size."""
        where = str(path)
        data = read_toml(path, CapturesError, what="preprocess spec")
        return cls.from_dict(data, where=where)

    def output_shape(self, height: int, width: int, where: str = "preprocess") -> tuple[int, int]:
        """(H, W) that a (height, width) frame becomes; checks the crop fits."""
        r0, r1 = self.crop_rows or (0, height)
        c0, c1 = self.crop_cols or (0, width)
        if r1 > height:
            raise CapturesError(where, f"crop_rows {(r0, r1)} reach past the frame height {height}")
        if c1 > width:
            raise CapturesError(where, f"crop_cols {(c0, c1)} reach past the frame width {width}")
        if self.size is None:
            return (r1 - r0, c1 - c0)
        return (self.size[1], self.size[0])

    def memory(self, shape, where: str = "preprocess") -> int:
        """Bytes that :meth:`apply` claims on frames of ``shape`` (N, C, H, W): the float64
        input, the averaging matrices (and their integer temporaries), the half-averaged
        frames and the output. The size is checked (and the crop) before anything is made."""
        n, c, height, width = (int(d) for d in shape)
        h_out, w_out = self.output_shape(height, width, where)
        r0, r1 = self.crop_rows or (0, height)
        c0, c1 = self.crop_cols or (0, width)
        h_in, w_in = r1 - r0, c1 - c0
        frames = n * c * (height * width + h_out * w_in + h_out * w_out)
        return 8 * frames + 4 * 8 * (h_out * h_in + w_out * w_in)

    def require_memory(self, shapes, where: str = "preprocess") -> None:
        """Refuse, by the memory rule (:func:`sensopt.core.params.require_memory`), frames of
        ``shapes`` that this spec would turn into more than the memory allowed."""
        shapes = [tuple(s) for s in shapes]
        total = sum(self.memory(s, where) for s in shapes)
        if shapes:
            n, c, height, width = shapes[0]
            h, w = self.output_shape(height, width, where)
            what = (f"preprocessing {len(shapes)} array(s) of {n}x{c}x{height}x{width} frames "
                    f"to {w}x{h} (W x H)")
            params.require_memory(what, total, lambda msg: CapturesError(where, msg))

    def apply(self, frames: np.ndarray, where: str = "preprocess") -> np.ndarray:
        """(N, C, Hfull, Wfull) -> (N, C, H, W) float64."""
        shape = np.shape(frames)
        if len(shape) != 4:
            raise CapturesError(where, f"preprocess expects (N, C, H, W) frames, got shape {tuple(shape)}")
        self.require_memory([shape], where)
        x = np.asarray(frames, dtype=np.float64)
        height, width = x.shape[2], x.shape[3]
        h_out, w_out = self.output_shape(height, width, where)
        r0, r1 = self.crop_rows or (0, height)
        c0, c1 = self.crop_cols or (0, width)
        x = x[:, :, r0:r1, c0:c1]
        h_in, w_in = r1 - r0, c1 - c0
        if (h_in, w_in) == (h_out, w_out):
            return np.array(x, dtype=np.float64, order="C", copy=True)
        mh, dh = _area_factors(h_in, h_out)
        mw, dw = _area_factors(w_in, w_out)
        y = np.matmul(np.matmul(mh, x), mw.T)
        return y / (dh * dw)


def _unit_clip(x: np.ndarray) -> np.ndarray:
    """Clamp the ulp-sized overshoot of an area average of [0, 1] data back into [0, 1]."""
    return np.clip(x, 0.0, 1.0)


def _as_preprocess(spec, where: str) -> Optional[Preprocess]:
    if spec is None or isinstance(spec, Preprocess):
        return spec
    if isinstance(spec, Mapping):
        return Preprocess.from_dict(spec, where=where)
    raise CapturesError(where, f"preprocess must be a Preprocess or a mapping, got {type(spec).__name__}")


# --------------------------------------------------------------------------------------
# npz archives.
# --------------------------------------------------------------------------------------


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
                raise CapturesError(where, f"archive member {_shown(name)} is not an .npy array")
            key = name[: -len(".npy")]
            if key in seen:
                raise CapturesError(where, f"archive member {_shown(name)} appears twice")
            seen.add(key)
            if key not in RESERVED_KEYS:
                check_condition_name(key, where)
            members.append((key, info))
        _check_condition_names(where, [k for k, _ in members if k not in RESERVED_KEYS])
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
                raise CapturesError(where, _over_limit(what, nbytes, limit))
            if info.file_size < offset + nbytes:
                raise CapturesError(
                    where,
                    f"{what} {nbytes} bytes of data but its archive member holds only "
                    f"{max(info.file_size - offset, 0)} (truncated or corrupt)",
                )
            need += nbytes + 8 * count  # as stored, plus the float64 copy Captures keeps
        if need > limit:
            raise CapturesError(
                where, _over_limit("reading these arrays (stored and as float64) needs", need, limit)
            )
        arrays: dict[str, np.ndarray] = {}
        for key, info in members:
            with zf.open(info) as fp:
                arrays[key] = np.lib.format.read_array(fp, allow_pickle=False)
    return arrays


def _read_npz(path: Path, preprocess) -> Captures:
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
        clear=_unit_clip(preprocess.apply(caps.clear, where)),
        conditions={n: _unit_clip(preprocess.apply(a, where)) for n, a in caps.conditions.items()},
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
    from ..core.storage import write_npz

    return write_npz(path, compressed=compress, **out)  # atomic; OutputError names the path


# --------------------------------------------------------------------------------------
# PNG folders.
# --------------------------------------------------------------------------------------


class _UnexpectedTile(Exception):
    """Pillow laid the PNG out in a way the 16-bit decoder below does not know."""


def _png16_with_rawmode(data: bytes, expected: str, rawmode: str) -> np.ndarray:
    """Decode a 16-bit PNG with Pillow's own unfiltering but another unpacker.

    Pillow keeps only the high byte of 16-bit colour samples. Its PNG tile decodes the
    whole scanline stream with a filter stride set by the raw mode's bit count; asking
    for a little-endian unpacker of the same width hands back the low bytes instead.
    """
    from PIL import Image

    im = Image.open(io.BytesIO(data))
    tiles = list(im.tile)
    if len(tiles) != 1 or tiles[0][0] != "zip" or tiles[0][3] != expected:
        raise _UnexpectedTile(f"unexpected PNG tile {tiles!r}")
    t = tiles[0]
    im.tile = [t._replace(args=rawmode) if hasattr(t, "_replace") else (t[0], t[1], t[2], rawmode)]
    im.load()
    return np.asarray(im)


def _png_size(data: bytes, where: str) -> tuple[int, int]:
    """(W, H) from a PNG's IHDR chunk, refused when empty or over MAX_FRAME_PIXELS."""
    if data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR" or len(data) < 26:
        raise CapturesError(where, "unreadable PNG (not a PNG file)")
    w, h = struct.unpack(">II", data[16:24])
    if w == 0 or h == 0:
        raise CapturesError(where, f"unreadable PNG (header declares an empty {w}x{h} image)")
    if w * h > MAX_FRAME_PIXELS:
        raise CapturesError(
            where,
            f"PNG frame of {w}x{h} pixels (W x H) is too large to decode safely "
            f"(at most {MAX_FRAME_PIXELS} pixels)",
        )
    return int(w), int(h)


def _decode_png(data: bytes, where: str) -> np.ndarray:
    """PNG bytes -> (3, H, W) float64 in [0, 1]."""
    from PIL import Image

    _png_size(data, where)
    depth, ctype = data[24], data[25]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            return _decode_png_pixels(data, depth, ctype, where)
    except CapturesError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        raise CapturesError(
            where, f"PNG frame too large to decode safely (Pillow: {e})"
        ) from None
    except MemoryError:
        raise CapturesError(where, "PNG frame: not enough memory to decode it") from None


def _decode_png_pixels(data: bytes, depth: int, ctype: int, where: str) -> np.ndarray:
    from PIL import Image

    try:
        im = Image.open(io.BytesIO(data))
        if depth == 16 and ctype in (2, 4, 6):
            hi = np.asarray(im).astype(np.uint32)
            if ctype == 2:
                lo = _png16_with_rawmode(data, "RGB;16B", "RGB;16L")
                rgb = hi * 256 + lo
            elif ctype == 6:
                lo = _png16_with_rawmode(data, "RGBA;16B", "RGBA;16L")
                rgb = hi[..., :3] * 256 + lo[..., :3]
            else:  # grey + alpha: the ARGB unpacker's R is the low grey byte
                lo = _png16_with_rawmode(data, "LA;16B", "ARGB")
                grey = hi[..., 0] * 256 + lo[..., 0]
                rgb = np.repeat(grey[..., None], 3, axis=2)
            scale = 65535.0
        elif depth == 16 and ctype == 0:
            im.load()
            grey = np.asarray(im).astype(np.uint32)
            rgb = np.repeat(grey[..., None], 3, axis=2)
            scale = 65535.0
        else:
            rgb = np.asarray(im.convert("RGB"))
            scale = 255.0
    except (CapturesError, Image.DecompressionBombError, Image.DecompressionBombWarning, MemoryError):
        raise
    except _UnexpectedTile as e:
        raise CapturesError(where, f"unreadable PNG (16-bit colour not decodable with this Pillow: {e})") from None
    except Exception as e:  # Pillow raises OSError, SyntaxError, ValueError, zlib.error, ...
        raise CapturesError(where, f"unreadable PNG ({type(e).__name__}: {e})") from None
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise CapturesError(where, f"unreadable PNG (decoded to shape {rgb.shape})")
    return np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float64) / scale


def _frame_files(folder: Path, label: str, where: str) -> dict[str, Path]:
    """Zero-padded index PNGs in ``folder``: file name -> path, in index order."""
    found = []
    for p in folder.iterdir():
        if p.name.startswith(".") or not p.is_file() or p.suffix.lower() != ".png":
            continue
        if not _INDEX_STEM.fullmatch(p.stem):
            raise CapturesError(
                where, f"{label}/{_file_label(p.name)} is not named by a frame index (0000.png, 0001.png, ...)"
            )
        found.append((int(p.stem), p.name, p))
    found.sort()
    for (i, a, _), (j, b, _) in zip(found, found[1:]):
        if i == j:
            raise CapturesError(where, f"{label}/{a} and {label}/{b} carry the same frame index {i}")
    return {name: p for _, name, p in found}


def _read_poses_csv(path: Path, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    where = str(path)
    want = ["station", "x", "y", "yaw"]
    cap = 1024 + 256 * n_frames  # a row of four numbers is far shorter
    size = params.check_input_file(path, "pose table", None, lambda problem: CapturesError(where, problem))
    if size > cap:
        raise CapturesError(where, f"file of {size} bytes is too large for {n_frames} pose rows (station,x,y,yaw)")
    text = params.read_input_text(path, "pose table", cap, lambda problem: CapturesError(where, problem),
                                  encoding="utf-8")
    try:
        rows = [r for r in csv.reader(io.StringIO(text, newline=""))]
    except csv.Error as e:
        raise CapturesError(where, f"cannot read ({e})") from None
    numbered = [(i + 1, r) for i, r in enumerate(rows) if any(c.strip() for c in r)]
    if not numbered:
        raise CapturesError(where, "empty file (need a header station,x,y,yaw and one row per frame)")
    header = [c.strip() for c in numbered[0][1]]
    if sorted(header) != sorted(want):
        raise CapturesError(where, f"header must name the columns station,x,y,yaw, got {','.join(header)}")
    col = {name: header.index(name) for name in want}
    values = []
    for line, row in numbered[1:]:
        if len(row) != 4:
            raise CapturesError(where, f"line {line} has {len(row)} fields, expected 4")
        try:
            values.append([float(row[col[name]]) for name in want])
        except ValueError:
            raise CapturesError(where, f"line {line} holds a non-number: {','.join(row)}") from None
    if len(values) != n_frames:
        raise CapturesError(where, f"{len(values)} pose rows but {n_frames} frames (need one row per frame)")
    table = np.array(values, dtype=np.float64).reshape(n_frames, 4)
    return table[:, 1:4].copy(), table[:, 0].copy()


def _read_folder(folder: Path, preprocess: Optional[Preprocess]) -> Captures:
    where = str(folder)
    clear_dir = folder / "clear"
    if not clear_dir.is_dir():
        raise CapturesError(where, "no clear/ subfolder (need clear/ and one subfolder per condition)")
    cond_names = sorted(
        p.name for p in folder.iterdir() if p.is_dir() and p.name != "clear" and not p.name.startswith(".")
    )
    if not cond_names:
        raise CapturesError(where, "no condition folder (need e.g. fog/ next to clear/)")
    _check_condition_names(where, cond_names)  # before any frame is read
    spec_where = where
    # present but not a regular file (a FIFO, a link to a device): refused when read, not skipped
    if preprocess is None and os.path.lexists(folder / "preprocess.toml"):
        spec_where = str(folder / "preprocess.toml")
        preprocess = Preprocess.from_toml(spec_where)

    labels = ["clear", *cond_names]
    files = {label: _frame_files(folder / label, label, where) for label in labels}
    names = list(files["clear"])
    if not names:
        raise CapturesError(where, "clear/ holds no PNG frames (P = 0)")
    for label in cond_names:
        theirs = files[label]
        missing = [(n, label) for n in names if n not in theirs]
        missing += [(n, "clear") for n in theirs if n not in files["clear"]]
        if missing:
            missing.sort(key=lambda m: (int(Path(m[0]).stem), m[0]))
            name, lacking = missing[0]
            other = "clear" if lacking == label else label
            raise CapturesError(
                where, f"missing frame {lacking}/{name} (present in {other}/; every subfolder needs the same file names)"
            )

    # Digest: clear/ first, then the conditions in name order, files in index order.
    limit = params.memory_limit()
    digest = hashlib.sha256(b"sensopt-png-folder-v1\0")
    ref = None  # (label/name, H, W) of the first frame
    stacks: dict[str, np.ndarray] = {}
    for label in labels:
        out = None
        for i, name in enumerate(names):
            rel = f"{label}/{name}"
            path = folder / rel
            # a PNG frame file over a quarter of the memory limit is not a camera frame
            raw = params.read_input_bytes(path, "PNG file", limit // 4,
                                          lambda problem, at=str(path): CapturesError(at, problem))
            digest.update(rel.encode("utf-8") + b"\0" + str(len(raw)).encode("ascii") + b"\0")
            digest.update(raw)
            w, h = _png_size(raw, str(path))  # from the header: checked before decoding
            if ref is None:
                ref = (rel, h, w)
                h_out, w_out = (h, w) if preprocess is None else preprocess.output_shape(h, w, spec_where)
                count = len(labels) * len(names) * 3
                need = 8 * count * h_out * w_out + 8 * 3 * h * w * 4  # stacks, one frame decoding
                if need > limit:
                    raise CapturesError(
                        where,
                        _over_limit(
                            f"{len(names)} poses x {len(labels)} folders of {w}x{h} frames "
                            f"(as {w_out}x{h_out} float64) need", need, limit
                        ),
                    )
            elif (h, w) != ref[1:]:
                raise CapturesError(
                    str(path), f"frame size {w}x{h} differs from {ref[0]} ({ref[2]}x{ref[1]}, W x H)"
                )
            frame = _decode_png(raw, str(path))
            if frame.shape[1:] != (h, w):
                raise CapturesError(
                    str(path), f"unreadable PNG (decoded to {frame.shape[2]}x{frame.shape[1]}, header says {w}x{h})"
                )
            if preprocess is not None:
                frame = preprocess.apply(frame[None], str(path))[0]
            if out is None:
                out = np.empty((len(names),) + frame.shape, dtype=np.float64)
            out[i] = frame
        stacks[label] = out

    pose = station = None
    if os.path.lexists(folder / "poses.csv"):
        pose, station = _read_poses_csv(folder / "poses.csv", len(names))
    clear = _unit_clip(stacks.pop("clear"))
    conditions = {label: _unit_clip(stacks[label]) for label in cond_names}
    return Captures(clear=clear, conditions=conditions, pose=pose, station=station,
                    source=where, sha256=digest.hexdigest())


# --------------------------------------------------------------------------------------
# Entry point.
# --------------------------------------------------------------------------------------


def read_captures(path: PathLike, preprocess: Union[Preprocess, Mapping, None] = None) -> Captures:
    """Read captures from an ``.npz`` archive or a folder of PNG frames.

    A folder holds ``clear/`` and one subfolder per condition with the same frame files;
    ``preprocess`` (or, when None, the folder's ``preprocess.toml``) is applied to every
    full-resolution frame. For an npz the spec, when given, is applied to its frames.
    """
    p = Path(path)
    where = str(path)
    spec = _as_preprocess(preprocess, where)
    if p.is_dir():
        return _read_folder(p, spec)
    if not p.exists():
        raise CapturesError(where, "no such file or folder")
    return _read_npz(p, spec)
