"""One rule for every record sensopt keeps between runs: resume parts, drives, CTE caches.

A kept record is a sealed JSON file (:func:`sensopt.core.storage.write_json`) named by the
digest of what it is computed from, its *identity* (the inputs' hashes and every parameter
that changes it, as plain JSON; never where the files lie), and it records that identity
(under :data:`ENTRY`). It is taken back only when

1. its file verifies against its digest (not edited, truncated or replaced by another file);
2. this sensopt wrote it (release and git commit, :func:`~sensopt.core.storage.code_version`):
   another version may compute another record from the same inputs;
3. the identity it records is the one asked for (a file renamed from another run's folder,
   or resealed with another identity's name, is not).

The caller may refuse it still (the record's own self-check). Anything else is recomputed,
and :func:`load` says why. The same rule serves the certification's resume parts
(``OUT.parts/KEY.json``), the driven witnesses (``OUT.drive.parts/drive-KEY.json``), the
CTE criterion's models and records (``$SENSOPT_CACHE/cte``) and the strength sweep's points.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from .storage import INTEGRITY, IntegrityError, code_version, json_text, read_json, write_json

#: the field of a kept record that holds its key and identity
ENTRY = "part_of"


def plain(identity) -> object:
    """``identity`` as plain JSON (what a kept record records and is compared with)."""
    return json.loads(json.dumps(identity, sort_keys=True, default=str))


def json_value(record):
    """``record`` as the JSON it is written as (numpy numbers as Python's, tuples as lists):
    what reading it back gives, so a record computed now equals one taken from a file."""
    return json.loads(json_text(record, sealed=False))


def key_of(identity, digits: int = 20) -> str:
    """The first ``digits`` hex digits of the SHA-256 of ``identity`` (sorted-key JSON)."""
    blob = json.dumps(plain(identity), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:digits]


def first_difference(got, want, at: str = "") -> str:
    """The first field (dotted path) where two plain JSON records differ."""
    if isinstance(got, dict) and isinstance(want, dict):
        for k in sorted(set(got) | set(want), key=str):
            if k not in got or k not in want or got[k] != want[k]:
                return first_difference(got.get(k), want.get(k), f"{at}.{k}" if at else str(k))
    return at or "the record"


@dataclass(frozen=True)
class Entry:
    """Where the record of one identity is kept (``path`` None: nowhere, computed each time)."""

    path: Path | None
    key: str
    identity: object  # plain JSON

    @property
    def name(self) -> str:
        return self.path.name if self.path is not None else self.key


def entry(folder, identity, *, prefix: str = "", digits: int = 20) -> Entry:
    """The entry of ``identity`` in ``folder`` (None: no folder): ``PREFIXKEY.json``."""
    ident = plain(identity)
    key = key_of(ident, digits)
    return Entry(Path(folder) / f"{prefix}{key}.json" if folder else None, key, ident)


def load(e: Entry, what: str = "kept record") -> tuple[dict | None, str | None]:
    """(the record, None) when ``e``'s file is one to take (see the module note), else
    (None, why not); (None, None) when there is no file."""
    if e.path is None or not e.path.exists():
        return None, None
    try:
        d = read_json(e.path, what=what)
    except IntegrityError as exc:
        return None, exc.reason
    rec = d.get(ENTRY)
    if d[INTEGRITY].get("code") != code_version():
        return None, "was written by another sensopt version or commit"
    if not isinstance(rec, dict) or "identity" not in rec:
        return None, "does not record what it was computed from (written by an older sensopt)"
    if rec["identity"] != e.identity:
        return None, (f"was computed from other inputs ({first_difference(rec['identity'], e.identity)} "
                      "differs from this run's)")
    return {k: v for k, v in d.items() if k not in (INTEGRITY, ENTRY)}, None


def store(e: Entry, record: dict) -> None:
    """Keep ``record`` at ``e`` (sealed, with its key and identity); nothing without a path."""
    if e.path is None:
        return
    e.path.parent.mkdir(parents=True, exist_ok=True)
    write_json(e.path, {**record, ENTRY: {"key": e.key, "identity": e.identity}})


def cached(e: Entry, compute, what: str = "kept record", log=None, accept=None) -> dict:
    """The record kept at ``e`` when :func:`load` takes it (and ``accept(record)``, if given,
    returns None rather than a reason), else ``compute()``, kept there. ``log``: told why a
    kept file is not taken."""
    rec, why = load(e, what)
    if rec is not None and accept is not None:
        why = accept(rec)
        rec = None if why else rec
    if rec is not None:
        return rec
    if why and log:
        log(f"{what} {e.name} not reused: it {why}; computing it again")
    rec = compute()
    store(e, rec)
    return rec


__all__ = ["ENTRY", "Entry", "cached", "entry", "first_difference", "json_value", "key_of", "load", "plain", "store"]
