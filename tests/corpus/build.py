"""A hostile-input corpus for sensopt, generated (no committed binaries).

``build(folder)`` writes every hostile file once and returns ``{name: path}``;
``python3 tests/corpus/build.py DIR`` writes the same files for manual use, e.g.::

    python3 tests/corpus/build.py /tmp/hostile
    sensopt certify --model /tmp/hostile/model.pt --arch 'student:c=2,2;k=3,3;s=2,2;fc=4;in=3x9x11' \\
        --captures /tmp/hostile/caps_huge.npz

Everything is tiny (3 poses of 3x9x11 frames, the student of ``tests/test_cli.py``), except
what a file *declares*: ``caps_huge.npz`` declares a 35 GiB float64 ``clear`` in a valid npy
header but carries a few bytes of data.

Names (see ``DESCRIPTIONS``): a valid ``captures`` npz and ``model`` checkpoint to start
from; hostile captures ``caps_*`` (npz) and ``png_*`` (PNG folders); hostile checkpoints
``ckpt_*``. ``malicious_marker`` is the file the malicious pickles would create if they were
ever unpickled with code execution; it must never exist.
"""
from __future__ import annotations

import io
import os
import pickle
import shlex
import sys
import zipfile
from pathlib import Path

import numpy as np
import torch

_TESTS = Path(__file__).resolve().parents[1]
if str(_TESTS) not in sys.path:  # run as a script: reuse the tests' helpers
    sys.path.insert(0, str(_TESTS))

from helpers import CLI_ARCH as ARCH, state_dict  # noqa: E402  (the CLI tests' tiny student)

P = 3  # poses of the CLI tests' captures

from sensopt.captures import captures_from_arrays, write_captures  # noqa: E402

FRAME = (3, 9, 11)  # the frame the tiny student takes (ARCH's in=3x9x11)

#: A condition name that walks out of any folder it is joined to.
TRAVERSAL = "../../../../tmp/x"
NEWLINE = "fog\nrain"
ANSI = "\x1b[31mfog"

#: The declared (not stored) shape of caps_huge.npz's clear: 35 GiB of float64.
HUGE_SHAPE = (35, 1024, 1024, 128)

DESCRIPTIONS = {
    "captures": "valid: 3 poses, fog and night, stations 5 m apart",
    "model": "valid: the tiny student's state dict",
    "captures_window": "valid: 5 poses of fog on which a windowed witness is not trivially one strength",
    "caps_traversal": f"a condition named {TRAVERSAL!r}",
    "caps_newline": f"a condition named {NEWLINE!r}",
    "caps_ansi": f"a condition named {ANSI!r}",
    "caps_huge": "clear declares shape (35, 1024, 1024, 128) float64 (35 GiB), holds 64 bytes",
    "caps_nan": "a NaN in fog",
    "caps_range": "fog pixels up to 1.5 and down to -0.25",
    "caps_shape": "fog frames 3x9x10 against clear 3x9x11",
    "caps_zero_poses": "clear and fog with P = 0",
    "caps_object": "clear and fog stored as object arrays (a pickle inside the npz)",
    "png_newline": "a PNG folder whose condition subfolder is named 'fog\\nrain'",
    "png_ansi": "a PNG folder whose condition subfolder is named '\\x1b[31mfog'",
    "ckpt_sparse": "fc.0.weight is a sparse COO tensor",
    "ckpt_meta": "conv.0.weight is a meta tensor (no data)",
    "ckpt_int": "conv.0.weight is an int32 tensor",
    "ckpt_nan": "fc.2.weight holds a NaN",
    "ckpt_missing_key": "no fc.2.bias",
    "ckpt_wrong_shape": "fc.0.weight has shape (4, 5) instead of (4, 4)",
    "ckpt_list": "the top level is a list of tensors, not a mapping",
    "ckpt_random": "4 KiB of random bytes",
    "ckpt_truncated": "the first half of a valid checkpoint",
    "ckpt_malicious": "torch.save of an object whose __reduce__ calls os.system (creates malicious_marker)",
    "ckpt_malicious_raw": "the same object as a bare pickle (protocol 2), no zip container",
}


class _Exploit:
    """Unpickling this runs ``os.system(command)``. Pickling it runs nothing."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


# ------------------------------------------------------------------ npz by hand


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=True)
    return buf.getvalue()


def _npy_header_only(shape, dtype="<f8", payload: bytes = b"\0" * 64) -> bytes:
    """A valid npy (format 2.0) header declaring ``shape``, followed by ``payload`` only."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_2_0(
        buf, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": tuple(shape)})
    return buf.getvalue() + payload


def _write_npz(path: Path, members: dict) -> Path:
    """An npz whose member ``NAME.npy`` holds ``members[NAME]`` (an array or raw npy bytes);
    names are written exactly as given (zipfile keeps '..', newlines and escapes)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as z:
        for name, value in members.items():
            data = value if isinstance(value, bytes) else _npy_bytes(np.asarray(value))
            z.writestr(zipfile.ZipInfo(name + ".npy", date_time=(2020, 1, 1, 0, 0, 0)), data)
    return path


def _frames(seed: int = 3):
    rng = np.random.default_rng(seed)
    clear = rng.uniform(size=(P, *FRAME))
    fog = np.clip(0.6 * clear + 0.4 * 0.8, 0, 1)
    night = np.clip(0.2 * clear + rng.normal(0, 0.02, clear.shape), 0, 1)
    return clear, fog, night


def _write_png_folder(folder: Path, names: list) -> Path:
    from PIL import Image

    clear, fog, _ = _frames()
    for label, arr in [("clear", clear)] + [(n, fog) for n in names]:
        d = folder / label
        d.mkdir(parents=True, exist_ok=True)
        for i, frame in enumerate(arr):
            img = np.rint(frame.transpose(1, 2, 0) * 255).astype(np.uint8)
            Image.fromarray(img, "RGB").save(d / f"{i:04d}.png")
    return folder


# ------------------------------------------------------------------ the corpus


def build(folder) -> dict:
    """Write every corpus file into ``folder`` (created if needed); return ``{name: path}``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out: dict = {}
    clear, fog, night = _frames()
    station = np.arange(P) * 5.0

    # ---- captures
    out["captures"] = write_captures(folder / "captures.npz",
                                     captures_from_arrays(clear, {"fog": fog, "night": night},
                                                          station=station))
    rng = np.random.default_rng(0)
    wclear = rng.uniform(size=(5, *FRAME))
    wfog = np.clip(0.6 * wclear + 0.4 * rng.uniform(size=wclear.shape), 0, 1)
    out["captures_window"] = write_captures(folder / "captures_window.npz",
                                            captures_from_arrays(wclear, {"fog": wfog},
                                                                 station=np.arange(5) * 5.0))
    for key, name in (("caps_traversal", TRAVERSAL), ("caps_newline", NEWLINE), ("caps_ansi", ANSI)):
        out[key] = _write_npz(folder / f"{key}.npz", {"clear": clear, name: fog, "station": station})
    out["caps_huge"] = _write_npz(folder / "caps_huge.npz",
                                  {"clear": _npy_header_only(HUGE_SHAPE), "fog": fog})
    bad = fog.copy()
    bad[1, 0, 2, 3] = np.nan
    out["caps_nan"] = _write_npz(folder / "caps_nan.npz", {"clear": clear, "fog": bad})
    bad = fog.copy()
    bad[0, 0, 0, 0], bad[2, 1, 3, 4] = 1.5, -0.25
    out["caps_range"] = _write_npz(folder / "caps_range.npz", {"clear": clear, "fog": bad})
    out["caps_shape"] = _write_npz(folder / "caps_shape.npz", {"clear": clear, "fog": fog[..., :-1]})
    out["caps_zero_poses"] = _write_npz(folder / "caps_zero_poses.npz",
                                        {"clear": clear[:0], "fog": fog[:0]})
    obj_clear = np.empty(clear.shape, dtype=object)
    obj_clear[...] = clear
    obj_fog = np.empty(fog.shape, dtype=object)
    obj_fog[...] = fog
    out["caps_object"] = _write_npz(folder / "caps_object.npz", {"clear": obj_clear, "fog": obj_fog})
    out["png_newline"] = _write_png_folder(folder / "png_newline", [NEWLINE])
    out["png_ansi"] = _write_png_folder(folder / "png_ansi", [ANSI])

    # ---- checkpoints
    good = state_dict(ARCH)
    out["model"] = folder / "model.pt"
    torch.save(good, out["model"])

    def ckpt(key, obj):
        out[key] = folder / f"{key}.pt"
        torch.save(obj, out[key])

    ckpt("ckpt_sparse", {**good, "fc.0.weight": good["fc.0.weight"].to_sparse()})
    ckpt("ckpt_meta", {**good, "conv.0.weight": torch.empty(good["conv.0.weight"].shape, device="meta")})
    ckpt("ckpt_int", {**good, "conv.0.weight": (good["conv.0.weight"] * 10).to(torch.int32)})
    nan = good["fc.2.weight"].clone()
    nan[0, 1] = float("nan")
    ckpt("ckpt_nan", {**good, "fc.2.weight": nan})
    ckpt("ckpt_missing_key", {k: v for k, v in good.items() if k != "fc.2.bias"})
    ckpt("ckpt_wrong_shape", {**good, "fc.0.weight": torch.randn(4, 5, generator=torch.Generator().manual_seed(1))})
    ckpt("ckpt_list", list(good.values()))
    out["ckpt_random"] = folder / "ckpt_random.pt"
    out["ckpt_random"].write_bytes(np.random.default_rng(7).bytes(4096))
    buf = io.BytesIO()
    torch.save(good, buf)
    out["ckpt_truncated"] = folder / "ckpt_truncated.pt"
    out["ckpt_truncated"].write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])

    marker = folder / "malicious_marker"
    out["malicious_marker"] = marker  # never written: its existence means code ran
    exploit = _Exploit(f"touch {shlex.quote(str(marker))}")
    ckpt("ckpt_malicious", {**good, "fc.2.bias": exploit})
    out["ckpt_malicious_raw"] = folder / "ckpt_malicious_raw.pt"
    out["ckpt_malicious_raw"].write_bytes(pickle.dumps({**good, "fc.2.bias": exploit}, protocol=2))
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python3 tests/corpus/build.py DIR", file=sys.stderr)
        return 2
    files = build(argv[0])
    width = max(map(len, files))
    for name, path in files.items():
        print(f"{name:{width}s}  {path}  {DESCRIPTIONS.get(name, '')!s}".rstrip())
    return 0


if __name__ == "__main__":
    sys.exit(main())
