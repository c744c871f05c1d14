"""Preprocessing of captured frames: crop, then exact area averaging (a linear map).

:class:`Preprocess` (a study's or a folder's ``preprocess.toml``, or ``--preprocess``)
crops rows and columns and area-averages to an output size; :func:`area_weights` is the
averaging matrix along one axis, which the world's renderer (:mod:`sensopt.sim.render`)
uses too, so rendering a crop equals cropping and downsampling the full frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping, Optional

import numpy as np

from ..core import params
from ..core.compat import read_toml
from .record import CapturesError, PathLike

__all__ = ["MAX_PIXELS_PER_SIDE", "Preprocess", "area_weights", "as_preprocess", "unit_clip"]

#: the largest pixel index or size a preprocess spec may name (sizes are then checked
#: against memory before anything is allocated)
MAX_PIXELS_PER_SIDE = 1 << 20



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


def unit_clip(x: np.ndarray) -> np.ndarray:
    """Clamp the ulp-sized overshoot of an area average of [0, 1] data back into [0, 1]."""
    return np.clip(x, 0.0, 1.0)


def as_preprocess(spec, where: str) -> Optional[Preprocess]:
    if spec is None or isinstance(spec, Preprocess):
        return spec
    if isinstance(spec, Mapping):
        return Preprocess.from_dict(spec, where=where)
    raise CapturesError(where, f"preprocess must be a Preprocess or a mapping, got {type(spec).__name__}")
