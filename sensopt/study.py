"""Study definitions (``studies/*.toml``) and how they are built, cached by a hash of the config.

A built study is a folder ``<cache>/<name>-<digest>/`` holding ``captures.npz``,
``synthetic_<arch>.pt`` (a state dict, read back with weights_only=True) and ``manifest.json``; the manifest is written
last, so a folder without one (an interrupted build) is rebuilt, and one whose files do
not match the manifest's hashes is reported as corrupt and rebuilt.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import sys
from dataclasses import dataclass, fields
from pathlib import Path

import torch

import studies

from .bounds import METHODS
from .captures import read_captures, write_captures
from .network import load_network
from .provenance import file_sha256
from .synthetic import SyntheticSpec, build_captures, train_student

STUDIES_DIR = Path(studies.__file__).resolve().parent


class StudyError(ValueError):
    """A study that cannot be found, read or built (one-line message)."""


@dataclass(frozen=True)
class StudyConfig:
    name: str
    spec: SyntheticSpec
    certify: dict
    path: Path


@dataclass(frozen=True)
class BuiltStudy:
    config: StudyConfig
    folder: Path
    captures_path: Path
    model_path: Path
    arch: str
    manifest: dict

    def captures(self):
        return read_captures(self.captures_path)

    def network(self):
        return load_network(self.model_path, self.arch)


def available_studies() -> list[str]:
    return sorted(p.stem for p in STUDIES_DIR.glob("*.toml"))


def load_study(name_or_path) -> StudyConfig:
    import tomllib

    path = Path(name_or_path)
    if not path.suffix:
        path = STUDIES_DIR / f"{name_or_path}.toml"
    if not path.exists():
        raise StudyError(f"unknown study {name_or_path!r}; available: {', '.join(available_studies())}")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{path}: not valid TOML ({exc})") from None
    for table, allowed in (("", {"study", "synthetic", "certify"}), ("study", {"name", "kind"}),
                           ("certify", {"pieces", "stride", "method"})):
        keys = doc if not table else doc.get(table, {})
        if not isinstance(keys, dict):
            raise StudyError(f"{path}: [{table}] must be a table")
        unknown = sorted(set(keys) - allowed)
        if unknown:
            where = f"[{table}] keys" if table else "tables"
            raise StudyError(f"{path}: unknown {where} {', '.join(unknown)}")
    kind = doc.get("study", {}).get("kind")
    if kind != "synthetic":
        raise StudyError(f"{path}: study kind {kind!r} is not supported (supported: 'synthetic')")
    known = {f.name for f in fields(SyntheticSpec)}
    raw = dict(doc.get("synthetic", {}))
    unknown = sorted(set(raw) - known)
    if unknown:
        raise StudyError(f"{path}: unknown [synthetic] keys {', '.join(unknown)}")
    try:
        for key in ("size", "conditions"):
            if key in raw:
                raw[key] = tuple(raw[key])
        spec = SyntheticSpec(**raw)
        spec.validate()
    except (TypeError, ValueError) as exc:
        raise StudyError(f"{path}: {exc}") from None
    certify = dict(doc.get("certify", {}))
    for key in ("pieces", "stride"):
        v = certify.get(key, 1)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise StudyError(f"{path}: [certify] {key} must be a positive integer, got {v!r}")
    if certify.get("method", "crown") not in METHODS:
        raise StudyError(f"{path}: [certify] method must be one of {', '.join(METHODS)}")
    name = doc.get("study", {}).get("name", path.stem)
    return StudyConfig(name, spec, certify, path)


def cache_root() -> Path:
    return Path(os.environ.get("SENSOPT_CACHE", ".sensopt-cache"))


def build_study(config: StudyConfig, cache: Path | None = None, log=None) -> BuiltStudy:
    log = log or (lambda msg: print(msg, file=sys.stderr))
    folder = (cache or cache_root()) / f"{config.name}-{config.spec.digest()}"
    cap_path, man_path = folder / "captures.npz", folder / "manifest.json"
    model_path = folder / f"synthetic_{re.sub(r'[^A-Za-z0-9_.-]+', '_', config.spec.arch)}.pt"
    if man_path.exists():
        try:
            manifest = json.loads(man_path.read_text())
            ok = (file_sha256(cap_path) == manifest["captures_sha256"]
                  and file_sha256(model_path) == manifest["student_sha256"])
        except (OSError, ValueError, KeyError):
            ok = False
        if ok:
            return BuiltStudy(config, folder, cap_path, model_path, config.spec.arch, manifest)
        log(f"study cache {folder} is corrupt (files do not match its manifest): rebuilding")
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    spec = config.spec
    if not cap_path.exists():
        log(f"building study {config.name}: rendering {spec.poses} poses x {len(spec.conditions) + 1} conditions")
        write_captures(cap_path, build_captures(spec))
    if not model_path.exists():
        log(f"building study {config.name}: training the student ({spec.train_frames} frames, "
            f"{spec.train_epochs} epochs)")
        _, state = train_student(spec)
        tmp = model_path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, model_path)
    manifest = {
        "study": config.name, "config": str(config.path), "digest": spec.digest(),
        "captures_sha256": file_sha256(cap_path), "student_sha256": file_sha256(model_path),
        "arch": spec.arch, "torch": torch.__version__, "threads": torch.get_num_threads(),
    }
    tmp = man_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, man_path)
    return BuiltStudy(config, folder, cap_path, model_path, spec.arch, manifest)
