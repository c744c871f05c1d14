"""Captures from a folder of PNG frames: ``clear/`` and one subfolder per condition.

Every subfolder holds the same frame files, named by a zero-padded index; an optional
``poses.csv`` (station,x,y,yaw) gives each frame's route pose and an optional
``preprocess.toml`` the crop and downsampling applied to every full-resolution frame.
Names are checked before any frame is read and the memory the stacks need before any
frame is decoded.
"""
from __future__ import annotations

import csv
import hashlib
import io
import os
import re
from pathlib import Path
from typing import Optional

import numpy as np

from ..core import params
from .png import decode_png, png_size
from .preprocess import Preprocess, unit_clip
from .record import Captures, CapturesError, check_condition_names, over_limit, shown

__all__ = ["read_folder"]

_INDEX_STEM = re.compile(r"[0-9]+")  # used with fullmatch: "$" would pass a trailing newline
_PLAIN_FILE_NAME = re.compile(r"[A-Za-z0-9_.+-]{1,128}")


def _file_label(name: str) -> str:
    """A file name from a folder listing: as is when plain, else its ``ascii()`` form."""
    return name if _PLAIN_FILE_NAME.fullmatch(name) else shown(name)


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


def read_folder(folder: Path, preprocess: Optional[Preprocess]) -> Captures:
    where = str(folder)
    clear_dir = folder / "clear"
    if not clear_dir.is_dir():
        raise CapturesError(where, "no clear/ subfolder (need clear/ and one subfolder per condition)")
    cond_names = sorted(
        p.name for p in folder.iterdir() if p.is_dir() and p.name != "clear" and not p.name.startswith(".")
    )
    if not cond_names:
        raise CapturesError(where, "no condition folder (need e.g. fog/ next to clear/)")
    check_condition_names(where, cond_names)  # before any frame is read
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
            w, h = png_size(raw, str(path))  # from the header: checked before decoding
            if ref is None:
                ref = (rel, h, w)
                h_out, w_out = (h, w) if preprocess is None else preprocess.output_shape(h, w, spec_where)
                count = len(labels) * len(names) * 3
                need = 8 * count * h_out * w_out + 8 * 3 * h * w * 4  # stacks, one frame decoding
                if need > limit:
                    raise CapturesError(
                        where,
                        over_limit(
                            f"{len(names)} poses x {len(labels)} folders of {w}x{h} frames "
                            f"(as {w_out}x{h_out} float64) need", need, limit
                        ),
                    )
            elif (h, w) != ref[1:]:
                raise CapturesError(
                    str(path), f"frame size {w}x{h} differs from {ref[0]} ({ref[2]}x{ref[1]}, W x H)"
                )
            frame = decode_png(raw, str(path))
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
    clear = unit_clip(stacks.pop("clear"))
    conditions = {label: unit_clip(stacks[label]) for label in cond_names}
    return Captures(clear=clear, conditions=conditions, pose=pose, station=station,
                    source=where, sha256=digest.hexdigest())
