"""Camera captures: the clear and weather frames that span the disturbance family.

At each of P poses along a route the camera saw a clear frame and one frame per weather
condition (``fog``, ``night``, ...), all from the same camera pose. The family certified
at pose p for condition c is the segment ``clear[p] + s * (cond[p] - clear[p])``,
``s`` in [0, 1]. A :class:`Captures` record holds those frames as float64 arrays in
[0, 1], shaped (P, C, H, W), with the optional route pose and arc length of every frame.

This module is the record and its one validation (:func:`_normalize`), through which
every way of making captures goes: from arrays in memory (:func:`captures_from_arrays`),
from an ``.npz`` archive (:mod:`.npz`) or from a folder of PNG frames (:mod:`.folder`,
decoded by :mod:`.png`), optionally cropped and area-downsampled (:mod:`.preprocess`);
:func:`sensopt.captures.read_captures` picks the reader. Every problem is reported as a
one-line :class:`CapturesError` that names the file.

Captures files are untrusted. Condition names (npz keys, PNG subfolder names, mapping
keys) must pass :func:`check_condition_name` before anything else is read, so a name can
be printed and used as one path component.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from typing import Iterable, Mapping, Optional, Union

import numpy as np

from ..core import params
from ..core.errors import SensoptError
from ..core.names import SAFE_NAME, one_line

__all__ = ["CONDITION_NAME_RE", "Captures", "CapturesError", "RESERVED_KEYS", "captures_from_arrays",
           "check_condition_name"]

PathLike = Union[str, "os.PathLike[str]"]

#: npz keys (and in-memory names) that are not weather conditions.
RESERVED_KEYS = ("clear", "pose", "station")

#: What a condition name must be, in full: :data:`sensopt.core.names.SAFE_NAME` (1 to 64 ASCII
#: letters, digits and ``_ . + -``, starting with a letter or a digit), and none of the
#: reserved keys (:func:`check_condition_name`).
CONDITION_NAME_RE = SAFE_NAME

_IN_MEMORY = "in-memory captures"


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


def shown(name, limit: int = 80) -> str:
    """An untrusted name as it may appear in a message: ``ascii()``, cut to ``limit``."""
    text = ascii(name) if isinstance(name, str) else f"of type {type(name).__name__}"
    return text if len(text) <= limit else text[: limit - 4] + "...'"



def check_condition_name(name, where: str = "") -> str:
    """Return ``name`` when it may name a weather condition, else raise CapturesError.

    A condition name matches :data:`CONDITION_NAME_RE` in full and is none of
    :data:`RESERVED_KEYS` (in any letter case: ``Clear/`` and ``clear/`` are one folder on
    some file systems). The error names the offending name through ``ascii()``, so control
    characters are never printed raw. ``where`` prefixes the message (e.g. a file name).
    """
    if not isinstance(name, str):
        raise CapturesError(where, f"condition name {shown(name)} is not a string")
    if not CONDITION_NAME_RE.fullmatch(name):
        raise CapturesError(
            where,
            f"condition name {shown(name)} is not allowed (use 1 to 64 characters "
            "A-Z a-z 0-9 _ . + -, starting with a letter or digit)",
        )
    if name.lower() in RESERVED_KEYS:
        raise CapturesError(
            where, f"condition name {name!r} is reserved ({', '.join(RESERVED_KEYS)})"
        )
    return name


def check_condition_names(where: str, names) -> None:
    """Every name is a valid condition name and no two differ only in letter case."""
    seen: dict[str, str] = {}
    for name in names:
        check_condition_name(name, where)
        other = seen.setdefault(name.lower(), name)
        if other != name:
            raise CapturesError(
                where, f"condition names {other!r} and {name!r} differ only in letter case"
            )


def over_limit(what: str, need: int, limit: int) -> str:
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
    check_condition_names(where, list(conditions))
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
