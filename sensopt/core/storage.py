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

Outputs never replace inputs or special files (:func:`check_target`, :func:`check_folder`,
:func:`check_run_files`): an output is a regular file or a new one (never a directory, a
device such as ``/dev/null``, a FIFO, a socket or a link to one), an output folder is a
real folder or a new one (never a link), and no output is the same file as an input of the
run or as another output. The command line checks every path it is given before any work;
inside :func:`protecting`, :func:`write_atomic` also refuses, at the last moment, to replace
a file that :func:`protect` named as an input.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import shutil
import stat
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
from .. import __version__
from .errors import SensoptError
from .params import MAX_NESTING, TEXT_CAP, bracket_depth, read_input_text
from .provenance import git_commit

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


def _not_regular(mode: int) -> str | None:
    """What a file of this mode is, when it is not a regular file; None for a regular file."""
    for test, what in ((stat.S_ISREG, None), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "not a regular file"


def _parents_are_folders(path: Path) -> None:
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"cannot write {path}: {parent} is a file, not a folder")
            break


def check_target(path) -> Path:
    """Refuse, before any work, an output path that can never be written or must not be:
    one below a regular file, or an existing path that is not a regular file (a directory,
    a device such as /dev/null, a FIFO, a socket, or a link to one of them): an output is a
    regular file or a new one. (Permissions and space are found out when writing.)"""
    path = Path(path)
    try:
        st = os.stat(path)  # through a link: what the name stands for
    except (FileNotFoundError, NotADirectoryError):
        st = None  # new (or a dangling link, which the write replaces)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {_reason(exc)}") from None
    if st is not None:
        what = _not_regular(st.st_mode)
        if what is not None:
            link = f" (a link to {os.path.realpath(path)})" if path.is_symlink() else ""
            raise OutputError(f"cannot write {path}: it is {what}{link}; an output must be a regular "
                              f"file or a new one")
    _parents_are_folders(path)
    return path


def check_folder(path) -> Path:
    """Refuse an output folder that is a symbolic link (what is written into it would land
    outside it) or an existing path that is not a folder; a new one is fine."""
    path = Path(path)
    if path.is_symlink():
        raise OutputError(f"cannot write into {path}: it is a symbolic link (to {os.path.realpath(path)}); "
                          f"an output folder must be a real folder or a new one")
    if path.exists() and not path.is_dir():
        raise OutputError(f"cannot write into {path}: it is not a folder")
    _parents_are_folders(path)
    return path


def same_file(a, b) -> bool:
    """Whether two paths name the same file once links are resolved (the same device and
    inode when both exist; the same resolved path otherwise)."""
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return os.path.realpath(a) == os.path.realpath(b)


def check_run_files(outputs, inputs) -> None:
    """Refuse, before any work, a run whose outputs could replace one of its inputs or each
    other. ``outputs``: ``(label, path, is_folder)`` of every path the run writes;
    ``inputs``: ``(label, path)`` of every file or folder it reads. Every output must also
    pass :func:`check_target` (a file) or :func:`check_folder` (a folder)."""
    outputs = [(label, Path(p), bool(folder)) for label, p, folder in outputs]
    inputs = [(label, Path(p)) for label, p in inputs]
    for i, (label, path, folder) in enumerate(outputs):
        (check_folder if folder else check_target)(path)
        for in_label, in_path in inputs:
            if same_file(path, in_path):
                raise OutputError(f"{label} {path} is the same file as {in_label} {in_path}: an output "
                                  f"never replaces an input; write it elsewhere")
        for other_label, other, _ in outputs[:i]:
            if same_file(path, other):
                raise OutputError(f"{label} {path} is the same file as {other_label} {other}: give each "
                                  f"output its own path")


_PROTECTED: list = []  # (label, path) of the inputs of the running command (see protecting)


@contextmanager
def protecting():
    """While it lasts, the paths given to :func:`protect` are never replaced by
    :func:`write_atomic` (the command line wraps every command in it)."""
    saved = list(_PROTECTED)
    try:
        yield
    finally:
        _PROTECTED[:] = saved


def protect(label: str, path) -> None:
    """Name ``path`` an input of the running command: no write replaces it (within
    :func:`protecting`)."""
    _PROTECTED.append((label, Path(path)))


def _refuse_protected(path: Path) -> None:
    for label, p in _PROTECTED:
        if same_file(path, p):
            raise OutputError(f"cannot write {path}: it is the same file as {label} {p}, an input of "
                              f"this run (an output never replaces an input)")


def write_atomic(path, write: Callable, *, suffix: str = "") -> Path:
    """Write ``path`` through ``write(binary_file)`` atomically; returns the path.

    ``suffix`` is kept on the temporary name for writers that look at it (``np.savez``
    appends ``.npz`` to a name without it).
    """
    path = check_target(path)
    _refuse_protected(path)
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


def copy_file(source, path) -> Path:
    """Copy ``source`` to ``path`` as every write goes: atomically, never through a link."""
    def write(f):
        with open(source, "rb") as src:
            shutil.copyfileobj(src, f)

    return write_atomic(path, write)


def save_fallback(failed: str, what: str, tag: str, write, *, suffix: str = "") -> OutputError:
    """The error for a computed ``what`` that could not be written where asked (``failed``,
    the first error's line): the data is saved through ``write(binary_file)`` to
    ``sensopt-WHAT-TAG{suffix}`` in the temporary folder, and the one line names it (or says
    that keeping it failed too)."""
    target = Path(tempfile.gettempdir()) / f"sensopt-{what}-{tag}{suffix}"
    try:
        write_atomic(target, write, suffix=suffix)
    except OutputError as again:
        return OutputError(f"{failed}; keeping the {what} failed too ({again})")
    return OutputError(f"{failed}; kept the computed {what} in {target} instead")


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

    The file must be a regular file of at most :data:`~sensopt.core.params.TEXT_CAP` bytes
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
    :data:`~sensopt.core.params.MAX_NESTING` deep) before it is parsed, so a deeply nested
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


__all__ = ["IntegrityError", "OutputError", "check_folder", "check_run_files", "check_target", "code_version",
           "copy_file", "digest_of", "load_json_text", "parse_json", "protect", "protecting", "read_json", "same_file",
           "save_fallback", "seal", "verify", "write_atomic", "write_bytes", "write_json", "write_npz", "write_text"]
