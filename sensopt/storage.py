"""Files on disk: atomic, lossless writes and JSON records that carry their own digest.

Every file sensopt writes goes through :func:`write_atomic`: the bytes go to a uniquely
named temporary file in the target folder, are flushed to disk, and replace the target in
one ``os.replace``, so a reader sees the old file or the new one, never a half-written
one, and concurrent writers never share a temporary name. A failed write removes its
temporary file and raises :class:`OutputError`, one line naming the path and the reason.

JSON records written by :func:`write_json` carry ``integrity``: the sha256 of the
canonical JSON of every other field, together with the sensopt version and git commit that
wrote it (the ``code`` entry, which the digest covers too). :func:`read_json` recomputes it
and refuses a file whose content was changed since it was written. The digest detects
edits and corruption; it is not a signature: whoever can run sensopt can write a file
with a matching digest.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np
from .errors import SensoptError
from .params import MAX_NESTING, TEXT_CAP, bracket_depth, read_input_text

INTEGRITY = "integrity"


class OutputError(SensoptError):
    """A file could not be written: one line naming the path and the reason."""


class IntegrityError(ValueError):
    """A record does not verify against its digest, or has none (``reason`` says which)."""

    def __init__(self, where: str, reason: str, hint: str = ""):
        self.where, self.reason = where, reason
        super().__init__(f"{where}: {reason}" + (f"; {hint}" if hint else ""))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_MODE = 0o666 & ~_umask()  # what open() would give a new file


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc) or type(exc).__name__


def check_target(path) -> Path:
    """Refuse, before any work, an output path that can never be written: a directory, or
    one below a regular file. (Permissions and space are found out when writing.)"""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"cannot write {path}: it is a directory")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"cannot write {path}: {parent} is a file, not a folder")
            break
    return path


def write_atomic(path, write: Callable, *, suffix: str = "") -> Path:
    """Write ``path`` through ``write(binary_file)`` atomically; returns the path.

    ``suffix`` is kept on the temporary name for writers that look at it (``np.savez``
    appends ``.npz`` to a name without it).
    """
    path = check_target(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: cannot create its folder ({_reason(exc)})") from None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + suffix, dir=path.parent)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {_reason(exc)}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _MODE)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise OutputError(f"cannot write {path}: {_reason(exc)}") from None
        raise
    _fsync_folder(path.parent)
    return path


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable where the platform allows it."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_bytes(path, data: bytes) -> Path:
    return write_atomic(path, lambda f: f.write(data))


def write_text(path, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def write_npz(path, compressed: bool = True, **arrays) -> Path:
    save = np.savez_compressed if compressed else np.savez
    return write_atomic(path, lambda f: save(f, **arrays))


# ------------------------------------------------------------------------ JSON records


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot write {type(o).__name__} to JSON")


@functools.lru_cache(maxsize=1)
def code_version() -> dict:
    """The sensopt release and git commit of this process (computed once)."""
    from . import __version__
    from .provenance import git_commit

    return {"sensopt": __version__, **git_commit()}


def _canonical(payload) -> bytes:
    return json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=True,
                      ensure_ascii=True).encode("ascii")


def digest_of(payload: dict, code: dict) -> str:
    """sha256 of the record without its integrity entry, with the code that wrote it."""
    body = {k: v for k, v in payload.items() if k != INTEGRITY}
    return hashlib.sha256(_canonical({"body": body, "code": code})).hexdigest()


def seal(payload: dict) -> dict:
    """The record as JSON will read it back, with its integrity entry added."""
    plain = json.loads(json.dumps(payload, allow_nan=True, default=_json_default))
    plain.pop(INTEGRITY, None)
    code = code_version()
    plain[INTEGRITY] = {"sha256": digest_of(plain, code), "code": code,
                        "covers": "the canonical JSON of every other field, and code"}
    return plain


def json_text(payload: dict, *, sealed: bool = True) -> str:
    """The text :func:`write_json` writes: the record, sealed with its digest."""
    record = seal(payload) if sealed else payload
    return json.dumps(record, indent=1, allow_nan=True, default=_json_default) + "\n"


def write_json(path, payload: dict, *, sealed: bool = True) -> Path:
    """Write a JSON record atomically, sealed with its digest (``sealed=False``: as is)."""
    return write_text(path, json_text(payload, sealed=sealed))


def verify(payload, where: str) -> dict:
    """The record's code entry when its digest matches; IntegrityError otherwise."""
    if not isinstance(payload, dict):
        raise IntegrityError(where, "is not a sensopt record (a JSON object)")
    seal_ = payload.get(INTEGRITY)
    if not isinstance(seal_, dict) or not isinstance(seal_.get("sha256"), str):
        raise IntegrityError(where, "has no integrity digest (written by hand or by an older sensopt)")
    code = seal_.get("code")
    if not isinstance(code, dict) or digest_of(payload, code) != seal_["sha256"]:
        raise IntegrityError(where, "does not match its digest: it was edited after sensopt wrote it")
    return code


def read_json(path, *, trust_edited: bool = False, what: str = "file") -> dict:
    """Read a sealed JSON record; refuse an edited or unsealed one unless ``trust_edited``.

    The file must be a regular file of at most :data:`~sensopt.params.TEXT_CAP` bytes
    (checked before reading). Errors are one line (:class:`IntegrityError`, a
    ``ValueError``) naming the path.
    """
    path = Path(path)
    if not os.path.lexists(path):
        raise IntegrityError(str(path), f"no such {what}")
    text = read_input_text(path, what, TEXT_CAP, lambda problem: IntegrityError(str(path), problem))
    return parse_json(text, str(path), trust_edited=trust_edited)


def load_json_text(text: str, where: str):
    """The JSON value in ``text``, its nesting checked (at most
    :data:`~sensopt.params.MAX_NESTING` deep) before it is parsed, so a deeply nested
    document is one line, not a RecursionError; text that is not JSON raises
    :class:`IntegrityError` at ``where`` (and the line)."""
    too_deep = f"arrays and objects nested more than {MAX_NESTING} deep (sensopt reads at most {MAX_NESTING})"
    if bracket_depth(_JSON_STRING.sub("", text)) > MAX_NESTING:
        raise IntegrityError(where, too_deep)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise IntegrityError(f"{where}:{e.lineno}", f"not JSON ({e.msg})") from None
    except RecursionError:
        raise IntegrityError(where, too_deep) from None


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def parse_json(text: str, where: str, *, trust_edited: bool = False) -> dict:
    """A sealed JSON record from its text (read by the caller); the checks of :func:`read_json`."""
    payload = load_json_text(text, where)
    if not trust_edited:
        try:
            verify(payload, where)
        except IntegrityError as exc:
            raise IntegrityError(exc.where, exc.reason, "pass --trust-edited to read it anyway") from None
    return payload


__all__ = ["IntegrityError", "OutputError", "check_target", "code_version", "digest_of", "load_json_text",
           "parse_json", "read_json", "seal",
           "verify", "write_atomic", "write_bytes", "write_json", "write_npz", "write_text"]
