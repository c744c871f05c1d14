"""PNG frames decoded to float64 RGB in [0, 1], 8 and 16 bits per sample.

A frame's size is read from its header and refused above :data:`MAX_FRAME_PIXELS` before
it is decoded; Pillow (imported when a frame is decoded) does the decoding, with the
16-bit colour samples it would cut to their high byte read in full.
"""
from __future__ import annotations

import io
import struct
import warnings

import numpy as np

from .record import CapturesError

__all__ = ["MAX_FRAME_PIXELS", "decode_png", "png_size"]

#: Most pixels (W x H) one PNG frame may declare; checked on its header before decoding.
#: 2**26 = 8192 x 8192, below Pillow's own decompression-bomb limit.
MAX_FRAME_PIXELS = 1 << 26

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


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


def png_size(data: bytes, where: str) -> tuple[int, int]:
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


def decode_png(data: bytes, where: str) -> np.ndarray:
    """PNG bytes -> (3, H, W) float64 in [0, 1]."""
    from PIL import Image

    png_size(data, where)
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
