"""Provenance: what a result was computed from, so that it can be checked and redone."""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import platform
import subprocess
from pathlib import Path

import numpy as np

from .. import __version__
from .params import check_input_file


def file_sha256(path) -> str:
    """The sha256 of a regular file's bytes; anything else (a FIFO, a device) is refused
    before it is read (:class:`~sensopt.core.params.InputFileError`): it would block or never end."""
    check_input_file(path, "file to hash", cap=1 << 62)
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_record(path, network, source: dict, sha256: str | None = None, **extra) -> dict:
    """What a result records of a model file: its path and sha256 (hashed here unless
    given), the network's fingerprint and how it was read (``source`` from
    :func:`sensopt.network.model.load_model`: format, arch)."""
    return {"path": str(path), "sha256": sha256 or file_sha256(path),
            "fingerprint": network.fingerprint(), **source, **extra}


def array_sha256(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def spec_digest(spec) -> str:
    """A short content hash of a config record (a dataclass), for cache folder names."""
    from dataclasses import asdict

    record = spec.as_dict() if hasattr(spec, "as_dict") else asdict(spec)
    blob = json.dumps(record, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def git_commit() -> dict:
    """The commit of the sensopt source tree, and whether it had uncommitted changes."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                                text=True, timeout=10)
        if commit.returncode != 0:
            return {"commit": None, "dirty": None}
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=root, capture_output=True, text=True, timeout=10)
        return {"commit": commit.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


OPTIONAL = ("highspy", "casadi", "cvxpy", "clarabel", "auto_LiRPA")  # back ends whose version can matter


def _torch_version() -> str | None:
    """The torch that runs (its own version string, local build tag included) when it is
    loaded; else the installed distribution's, so a record of a run that needed no network
    does not import torch to say which one is installed."""
    import sys

    if "torch" in sys.modules:
        return sys.modules["torch"].__version__
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("torch")
    except PackageNotFoundError:
        return None


def versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {
        "sensopt": __version__,
        "python": platform.python_version(),
        "torch": _torch_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
    }
    for name in OPTIONAL:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def provenance(inputs: dict, parameters: dict) -> dict:
    """inputs: name -> {path, sha256}; parameters: everything that can change a verdict."""
    return {
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "inputs": inputs,
        "parameters": parameters,
        "versions": versions(),
        "git": git_commit(),
    }
