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

from .. import studies

from ..certification.options import CertifyOptions
from ..core.compat import read_toml
from ..core.params import TEXT_CAP, ParameterError, read_input_text
from ..captures.npz import write_captures
from ..captures.read import read_captures
from ..core.names import check_name, safe_text
from ..network.load import code_of, load_network, refuse_code_from_file
from ..core.provenance import file_sha256, spec_digest
from ..core.storage import check_folder, copy_file, load_json_text, same_file, write_atomic, write_text
from ..sim.build import StudentSpec, WorldSpec, build_world, laps_current, manifest
from ..sim.plant import LoopSpec
from ..sim.training import TrainSpec
from .synthetic import SyntheticSpec, build_captures, train_student
from ..core.errors import SensoptError

STUDIES_DIR = Path(studies.__file__).resolve().parent


class StudyError(SensoptError, ValueError):
    """A study that cannot be found, read or built (one-line message)."""


@dataclass(frozen=True)
class StudyConfig:
    name: str
    spec: object  # SyntheticSpec or sensopt.sim.build.WorldSpec
    certify: CertifyOptions  # the study's [certify] table over the defaults
    path: Path

    @property
    def kind(self) -> str:
        return "synthetic" if isinstance(self.spec, SyntheticSpec) else "world"


@dataclass(frozen=True)
class BuiltStudy:
    config: StudyConfig
    folder: Path
    captures_path: Path
    model_path: Path  # the first student's
    arch: str
    manifest: dict
    students: tuple = ()  # (name, path, arch) for every student
    closed_loop: dict | None = None  # world studies: the closed-loop record

    def captures(self):
        return read_captures(self.captures_path)

    def network(self, name: str | None = None):
        for student, path, arch in self.students or (("", self.model_path, self.arch),):
            if name in (None, student):
                # a built study's students are student architectures (their specs refuse a
                # torch class), and a class named by its files would stay unimported all the same
                refuse_code_from_file(arch, f"study {self.config.name}",
                                      "certify the checkpoint with --model FILE --arch CLASS")
                return load_network(path, arch)
        raise StudyError(f"study {self.config.name} has no student {name!r}")


def available_studies() -> list[str]:
    return sorted(p.stem for p in STUDIES_DIR.glob("*.toml"))


def load_study(name_or_path) -> StudyConfig:
    """A study's definition: a name from ``studies/`` (highway, arterial, synthetic) or a
    ``.toml`` path; every table and key checked (one-line :class:`StudyError`)."""
    path = Path(name_or_path)
    if not path.suffix:
        path = STUDIES_DIR / f"{name_or_path}.toml"
    if not path.exists():
        raise StudyError(f"unknown study {name_or_path!r}; available: {', '.join(available_studies())}")
    doc = read_toml(path, StudyError, what="study file")
    for table, allowed in (("", {"study", "synthetic", "world", "students", "certify"}),
                           ("study", {"name", "kind"})):
        keys = doc if not table else doc.get(table, {})
        if not isinstance(keys, dict):
            raise StudyError(f"{path}: [{table}] must be a table")
        unknown = sorted(set(keys) - allowed)
        if unknown:
            where = f"[{table}] keys" if table else "tables"
            raise StudyError(f"{path}: unknown {where} {', '.join(unknown)}")
    try:  # the name becomes a folder name: no path may leave the cache or studies/
        check_name(doc.get("study", {}).get("name", path.stem), "[study] name")
    except ValueError as exc:
        raise StudyError(f"{path}: {exc}") from None
    kind = doc.get("study", {}).get("kind")
    if kind == "world":
        return _load_world(path, doc)
    if kind != "synthetic":
        raise StudyError(f"{path}: study kind {kind!r} is not supported (supported: 'synthetic', 'world')")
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
    return StudyConfig(doc.get("study", {}).get("name", path.stem), spec,
                       _certify_table(path, doc), path)


def _certify_table(path, doc) -> CertifyOptions:
    """The study's ``[certify]`` table: any option of :class:`CertifyOptions`."""
    try:
        return CertifyOptions.from_mapping(doc.get("certify", {}), f"{path}: [certify]", from_file=True)
    except ParameterError as exc:
        raise StudyError(str(exc)) from None


def _load_world(path: Path, doc: dict) -> StudyConfig:
    world = dict(doc.get("world", {}))
    known = {f.name for f in fields(WorldSpec)} - {"students"}
    unknown = sorted(set(world) - known)
    if unknown:
        raise StudyError(f"{path}: unknown [world] keys {', '.join(unknown)}")
    train_keys = {f.name for f in fields(TrainSpec)}
    students = []
    for i, entry in enumerate(doc.get("students", [])):
        entry = dict(entry)
        name = entry.pop("name", None)
        try:
            check_name(name, f"[[students]] entry {i + 1}: name")
        except ValueError as exc:
            raise StudyError(f"{path}: {exc}") from None
        if "train_conditions" in entry:
            entry["conditions"] = entry.pop("train_conditions")
        bad = sorted(set(entry) - train_keys)
        if bad:
            raise StudyError(f"{path}: unknown keys in student {name}: {', '.join(bad)}")
        if "conditions" in entry:
            entry["conditions"] = tuple(entry["conditions"])
        try:
            students.append(StudentSpec(name, TrainSpec(**entry)))
        except TypeError as exc:
            raise StudyError(f"{path}: student {name}: {exc}") from None
    try:
        for key in ("crop_rows", "size", "conditions", "directions"):
            if key in world:
                world[key] = tuple(world[key])
        if "loop" in world:
            if not isinstance(world["loop"], dict):
                raise ValueError("[world.loop] must be a table")
            world["loop"] = LoopSpec.from_dict(world["loop"])
        spec = WorldSpec(students=tuple(students), **world)
        spec.validate()
    except (TypeError, ValueError) as exc:
        raise StudyError(f"{path}: {exc}") from None
    return StudyConfig(doc.get("study", {}).get("name", path.stem), spec, _certify_table(path, doc), path)


def cache_root() -> Path:
    """Where built studies and identified models are kept: ``$SENSOPT_CACHE``, else the
    user's cache folder (``~/.cache/sensopt`` on Linux)."""
    env = os.environ.get("SENSOPT_CACHE")
    if env:
        return Path(env)
    from platformdirs import user_cache_dir

    return Path(user_cache_dir("sensopt", appauthor=False))


def results_root() -> Path:
    """Where commands write results nobody named: ``$SENSOPT_RESULTS``, else ``results``
    under the user's data folder (``~/.local/share/sensopt/results`` on Linux)."""
    env = os.environ.get("SENSOPT_RESULTS")
    if env:
        return Path(env)
    from platformdirs import user_data_dir

    return Path(user_data_dir("sensopt", appauthor=False)) / "results"


def build_study(config: StudyConfig, cache: Path | None = None, log=None, into: Path | None = None) -> BuiltStudy:
    """The study's captures and students: the shipped copy when it matches the definition,
    else the cache's (``cache``, default :func:`cache_root`), built there (or finished from
    what an interrupted build left) when missing. ``into``: also copy the build there."""
    log = log or (lambda msg: print(msg, file=sys.stderr))
    if config.kind == "world":
        return _build_world(config, cache, log, into)
    folder = (cache or cache_root()) / f"{config.name}-{config.spec.digest()}"
    cap_path, man_path = folder / "captures.npz", folder / "manifest.json"
    model_path = folder / f"synthetic_{re.sub(r'[^A-Za-z0-9_.-]+', '_', config.spec.arch)}.pt"
    if man_path.exists():
        try:
            manifest = _read_record(man_path)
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
        write_atomic(model_path, lambda f: torch.save(state, f))
    manifest = {
        "study": config.name, "config": str(config.path), "digest": spec.digest(),
        "captures_sha256": file_sha256(cap_path), "student_sha256": file_sha256(model_path),
        "arch": spec.arch, "torch": torch.__version__, "threads": torch.get_num_threads(),
    }
    write_text(man_path, json.dumps(manifest, indent=1))
    return BuiltStudy(config, folder, cap_path, model_path, spec.arch, manifest)


def _read_record(path: Path):
    """A JSON file of a built study (its manifest, its closed-loop record): a regular file
    within the text cap, nested at most MAX_NESTING deep; a ValueError otherwise."""
    return load_json_text(read_input_text(path, "study record", TEXT_CAP), str(path))


def shipped_folder(config: StudyConfig) -> Path:
    """Where a pre-built copy of a study ships in the repository: studies/<name>/."""
    return STUDIES_DIR / config.name


def _world_built(config, folder: Path, digest: str):
    """The built study in ``folder`` if its manifest matches the config and its files."""
    man_path = folder / "manifest.json"
    if not man_path.exists():
        return None
    try:
        manifest = _read_record(man_path)
        ok = manifest["digest"] == digest and all(
            file_sha256(folder / f) == h for f, h in manifest["files"].items())
    except (OSError, ValueError, KeyError):
        ok = False
    if not ok:
        return False
    students = tuple((s.name, folder / f"{s.name}.pt", s.train.arch) for s in config.spec.students)
    return BuiltStudy(config, folder, folder / "captures.npz", students[0][1], students[0][2],
                      manifest, students, _read_record(folder / "closedloop.json"))


def _drop_corrupt(folder: Path, digest: str, log) -> None:
    """Remove what a mismatching manifest says is stale, and what was built from it."""
    man = folder / "manifest.json"
    try:
        old = _read_record(man)
        files, same_config = old["files"], old["digest"] == digest
    except (OSError, ValueError, KeyError):
        files, same_config = {}, True
    if not same_config:
        log(f"study folder {folder} was built from another config: rebuilding it")
        shutil.rmtree(folder)
        return
    bad = [f for f, h in files.items()
           if not (folder / f).exists() or file_sha256(folder / f) != h]
    if "expert.npz" in bad:
        bad.append("captures.npz")
    if any(f.endswith(".pt") for f in bad):
        bad.append("closedloop.json")
    log(f"study folder {folder}: {', '.join(sorted(set(bad))) or 'manifest'} do not match; "
        f"rebuilding those")
    for f in set(bad):
        (folder / f).unlink(missing_ok=True)
    man.unlink(missing_ok=True)


def _reuse_students(shipped: BuiltStudy, folder: Path, log) -> None:
    """Start an empty cache folder from the shipped copy whose only stale part is its
    closed-loop laps: its expert lap, captures and students (hash-checked against its
    manifest) and its build timings, so that only the laps are driven again."""
    files = [f for f in shipped.manifest["files"] if f != "closedloop.json"]
    if folder.exists() and any((folder / f).exists() for f in files + ["closedloop.json"]):
        return  # a build of its own is under way there: not mixed with the shipped one
    log(f"the shipped {shipped.config.name} study's closed-loop laps were not driven in float64: "
        f"driving them again in {folder} (its expert lap, captures and students kept)")
    folder.mkdir(parents=True, exist_ok=True)
    for f in files:
        shutil.copyfile(shipped.folder / f, folder / f)
    seconds = {k: v for k, v in (shipped.manifest.get("build_seconds") or {}).items()
               if not k.startswith("closedloop_")}
    write_text(folder / "timings.json", json.dumps(seconds, indent=1))


def _build_world(config: StudyConfig, cache, log, into) -> BuiltStudy:
    """Use the shipped copy when it matches; else build (or finish) in the cache.

    With ``into``, the finished study's files (those its manifest lists) are copied there,
    e.g. ``studies/<name>`` to refresh the copy that ships with the repository.
    """
    digest = spec_digest(config.spec)
    shipped = _world_built(config, shipped_folder(config), digest)
    if into is None and shipped and laps_current(shipped.closed_loop):
        return shipped
    folder = (cache or cache_root()) / f"{config.name}-{digest}"
    found = _world_built(config, folder, digest)
    if found and not laps_current(found.closed_loop):
        found = None  # laps driven otherwise (float32): build_world drives them again
    if not found:
        if found is False:
            _drop_corrupt(folder, digest, log)
        if shipped and not laps_current(shipped.closed_loop):
            _reuse_students(shipped, folder, log)
        build_world(config.spec, folder, log=log)
        write_text(folder / "manifest.json", json.dumps(manifest(config.spec, folder, digest), indent=1))
        found = _world_built(config, folder, digest)
    if into is None:
        return found
    dest = check_folder(into)  # a link would put the copy elsewhere
    if dest.exists() and same_file(dest, folder):
        return found
    for f in list(found.manifest["files"]) + ["manifest.json"]:
        copy_file(folder / f, dest / f)  # atomic, and never through a link in the folder
    return _world_built(config, dest, digest)


def built_copy(config: StudyConfig) -> BuiltStudy | None:
    """The built world study when a copy that matches its definition is at hand (the
    shipped one, else the cache's); None when there is none. Nothing is built or removed."""
    if config.kind != "world":
        return None
    digest = spec_digest(config.spec)
    for folder in (shipped_folder(config), cache_root() / f"{config.name}-{digest}"):
        found = _world_built(config, folder, digest)
        if found:
            return found
    return None


# ----- a study of many models on one capture set (certify --study) ---------------------------
@dataclass(frozen=True)
class ModelsStudy:
    """A TOML listing checkpoints (a seed sweep) to certify on one capture set::

        [inputs]
        captures = "captures.npz"       # relative to the TOML
        conditions = ["fog", "night"]   # default: all, plus the vacuous clear row
        preprocess = "pre.toml"         # PNG folders only

        [[models]]
        path = "seed0.pt"
        arch = "s_clear_84x28"          # as --arch; none for an .onnx file
        name = "seed0"                  # default: the file's stem

        [certify]                       # any option (CertifyOptions), as in every study
        pieces = 16

    A model whose arch is a torch class (``file.py:Class``, ``package.module:Class``) is
    code: :func:`load_models_study` refuses it unless its file or module is allowed by name.
    """

    path: Path
    captures: Path
    conditions: tuple | None
    preprocess: Path | None
    models: tuple  # (name, path, arch) for every model
    certify: CertifyOptions


def _allowed(code: str, allow_code) -> bool:
    """``code`` (a .py path or a module name a study's arch imports) is one the user named:
    the same file (after resolving links) or the same dotted module name."""
    for allowed in allow_code:
        allowed = str(allowed)
        if code.endswith(".py"):
            if allowed.endswith(".py") and Path(allowed).resolve() == Path(code).resolve():
                return True
        elif allowed == code:
            return True
    return False


def load_models_study(path, allow_code=()) -> ModelsStudy:
    """Read a models study (:class:`ModelsStudy`); every table and key checked, paths
    relative to the file, model names unique (one-line :class:`StudyError`).

    ``allow_code``: the ``.py`` files and modules (``package.module``) whose torch classes the
    study may name as an arch (``certify --study --allow-code``); a torch class from any other
    is refused, since loading it would import and run code the study file names.
    """
    path = Path(path)
    doc = read_toml(path, StudyError, what="study file")
    if "study" in doc:
        raise StudyError(f"{path}: a built study's definition ([study]); certify it with sensopt demo --study")
    unknown = sorted(set(doc) - {"inputs", "models", "certify"})
    if unknown:
        raise StudyError(f"{path}: unknown tables {', '.join(unknown)} (a models study has [inputs], "
                         "[[models]] and [certify])")
    inputs = doc.get("inputs")
    if not isinstance(inputs, dict) or not isinstance(inputs.get("captures"), str):
        raise StudyError(f"{path}: [inputs] needs captures = \"FILE\" (an .npz or a folder of PNGs)")
    bad = sorted(set(inputs) - {"captures", "conditions", "preprocess"})
    if bad:
        raise StudyError(f"{path}: unknown [inputs] keys {', '.join(bad)}")
    here = path.parent
    conditions = inputs.get("conditions")
    if conditions is not None:
        if (not isinstance(conditions, list) or not conditions
                or not all(isinstance(c, str) and c.strip() for c in conditions)):
            raise StudyError(f"{path}: [inputs] conditions must be a list of condition names, got {conditions!r}")
        conditions = tuple(c.strip() for c in conditions)
    pre = inputs.get("preprocess")
    if pre is not None and not isinstance(pre, str):
        raise StudyError(f"{path}: [inputs] preprocess must be a file name, got {pre!r}")
    models = doc.get("models")
    if not isinstance(models, list) or not models:
        raise StudyError(f"{path}: no [[models]] (each with path, and arch unless it is .onnx)")
    out, seen = [], set()
    for i, m in enumerate(models):
        where = f"{path}: [[models]] {i + 1}"
        if not isinstance(m, dict) or not isinstance(m.get("path"), str) or not isinstance(m.get("arch", ""), str):
            raise StudyError(f"{where} needs path = \"FILE\" and, unless FILE is .onnx, arch = \"ARCH\"")
        bad = sorted(set(m) - {"path", "arch", "name"})
        if bad:
            raise StudyError(f"{where}: unknown keys {', '.join(bad)}")
        file = here / m["path"]
        name = m.get("name", file.stem)
        try:
            check_name(name, "name")
        except ValueError as exc:
            raise StudyError(f"{where}: {exc}") from None
        if name in seen:
            raise StudyError(f"{where}: the name {name!r} is taken by another model (set name = ...)")
        seen.add(name)
        arch = m.get("arch")
        if arch is not None and arch.endswith(".toml"):
            arch = str(here / arch)
        elif arch is not None and ".py:" in arch:  # a torch class in a file beside the study
            arch = str(here / arch)
        code = code_of(arch)
        if code is not None and not _allowed(code, allow_code):
            try:
                refuse_code_from_file(arch, where, f"pass --allow-code {safe_text(code)} "
                                                   "(load_models_study(..., allow_code=[...]) from Python)")
            except ValueError as exc:
                raise StudyError(str(exc)) from None
        out.append((name, file, arch))
    return ModelsStudy(path, here / inputs["captures"], conditions, None if pre is None else here / pre,
                       tuple(out), _certify_table(path, doc))
