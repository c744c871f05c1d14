"""Study configs, the cached study build, the synthetic renderer and `sensopt demo`."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import sensopt.study.studies
from sensopt import cli
from sensopt.captures import read_captures
from sensopt.core.provenance import file_sha256
from sensopt.certification.options import CertifyOptions
from sensopt.study.studies import StudyError, available_studies, build_study, cache_root, load_study
from sensopt.study.synthetic import CONDITIONS, SyntheticSpec, build_captures, render, route_scenes

TINY_ARCH = "student:c=2,2;k=3,3;s=2,2;fc=4;in=3x9x11"
TINY_TOML = f"""
[study]
name = "tiny"
kind = "synthetic"

[synthetic]
poses = 4
seed = 3
size = [11, 9]
train_frames = 64
train_epochs = 1
arch = "{TINY_ARCH}"

[certify]
pieces = 3
stride = 1
method = "crown"
"""


def write_toml(tmp_path, text, name="tiny.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    monkeypatch.setenv("SENSOPT_CACHE", str(tmp_path / "cache"))
    return load_study(write_toml(tmp_path, TINY_TOML))


def study_error(fn, *needles):
    with pytest.raises(StudyError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg, msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


def forbid(monkeypatch, *names):
    def boom(*a, **k):
        raise AssertionError("the cached study was rebuilt")

    for name in names:
        monkeypatch.setattr(sensopt.study.studies, name, boom)


# ------------------------------------------------------------------ configs


def test_load_the_shipped_synthetic_study():
    config = load_study("synthetic")
    assert "synthetic" in available_studies()
    assert config.name == "synthetic"
    assert config.path.name == "synthetic.toml" and config.path.exists()
    spec = config.spec
    assert spec.poses == 60 and spec.seed == 0
    assert spec.conditions == ("fog", "night", "low_sun")
    assert spec.train_frames == 1536 and spec.train_epochs == 12
    assert spec.arch == "s_clear_84x28"
    assert spec.size == (84, 28)
    assert config.certify == CertifyOptions(pieces=16, stride=1, method="crown")
    assert load_study(config.path).spec == spec  # by path as well as by name


def test_load_a_custom_study(tiny):
    assert tiny.name == "tiny"
    s = tiny.spec
    assert (s.poses, s.seed, s.size, s.train_frames, s.train_epochs) == (4, 3, (11, 9), 64, 1)
    assert s.arch == TINY_ARCH
    assert s.conditions == CONDITIONS  # default
    assert tiny.certify.pieces == 3


def test_study_name_defaults_to_the_file_stem(tmp_path):
    text = TINY_TOML.replace('name = "tiny"\n', "")
    assert load_study(write_toml(tmp_path, text, "roadside.toml")).name == "roadside"


@pytest.mark.parametrize("name", ["../../../tmp/escape", "a/b", ".hidden", "x\ny", "\x1b[31m", ""])
def test_a_study_name_never_becomes_a_path_outside_the_cache(tmp_path, name):
    text = TINY_TOML.replace('name = "tiny"', f"name = {json.dumps(name)}")
    msg = study_error(lambda: load_study(write_toml(tmp_path, text)), "[study] name", "not a safe name")
    assert "\x1b" not in msg


def test_digest_follows_the_spec(tmp_path):
    a = load_study(write_toml(tmp_path, TINY_TOML)).spec
    b = load_study(write_toml(tmp_path, TINY_TOML.replace("seed = 3", "seed = 4"), "b.toml")).spec
    assert a.digest() == SyntheticSpec(**{**a.__dict__}).digest()
    assert a.digest() != b.digest()


def test_unknown_study_name():
    study_error(lambda: load_study("no_such_study"), "no_such_study", "synthetic")


def test_missing_study_file(tmp_path):
    study_error(lambda: load_study(tmp_path / "absent.toml"), "absent.toml")


def test_unknown_synthetic_key(tmp_path):
    path = write_toml(tmp_path, TINY_TOML.replace("poses = 4", "poses = 4\nfrobnicate = 2"))
    study_error(lambda: load_study(path), "frobnicate")


def test_invalid_toml(tmp_path):
    study_error(lambda: load_study(write_toml(tmp_path, "[study\nkind=")), "TOML")


def test_unsupported_kind(tmp_path):
    path = write_toml(tmp_path, TINY_TOML.replace('kind = "synthetic"', 'kind = "carla"'))
    study_error(lambda: load_study(path), "carla")


def test_zero_poses(tmp_path):
    path = write_toml(tmp_path, TINY_TOML.replace("poses = 4", "poses = 0"))
    study_error(lambda: load_study(path), "poses")


def test_wrongly_typed_value(tmp_path):
    path = write_toml(tmp_path, TINY_TOML.replace("poses = 4", 'poses = "four"'))
    study_error(lambda: load_study(path), "poses")


def test_unknown_certify_key(tmp_path):
    path = write_toml(tmp_path, TINY_TOML.replace("pieces = 3", "peices = 3"))
    study_error(lambda: load_study(path), "peices")


@pytest.mark.parametrize("gap", ["0", "1.5", "true", '"0.01"'])
def test_certify_gap_must_be_a_fraction_of_tol(tmp_path, gap):
    path = write_toml(tmp_path, TINY_TOML + f"gap = {gap}\n")
    study_error(lambda: load_study(path), "[certify] gap")


def test_demo_takes_the_gap_from_the_study(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SENSOPT_CACHE", str(tmp_path / "cache"))
    toml = write_toml(tmp_path, TINY_TOML + "gap = 0.02\n")
    out = tmp_path / "demo.json"
    assert cli.main(["demo", "--study", str(toml), "--out", str(out), "--quiet"]) == 0
    prov = json.loads(out.read_text())["provenance"]["parameters"]
    assert prov["gap_rel"] == 0.02


@pytest.mark.parametrize("size", ["[20, 9]", "[12, 9]"])
def test_size_that_does_not_fit_the_arch(tmp_path, size):
    path = write_toml(tmp_path, TINY_TOML.replace("size = [11, 9]", f"size = {size}"))
    with pytest.raises(StudyError):
        build_study(load_study(path), cache=tmp_path / "cache", log=lambda m: None)


# ------------------------------------------------------------------ building and the cache


def test_cache_root_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("SENSOPT_CACHE", str(tmp_path / "c"))
    assert cache_root() == tmp_path / "c"


def test_build_once_then_reuse(tiny, tmp_path, monkeypatch):
    logs = []
    built = build_study(tiny, log=logs.append)
    assert built.folder.parent == tmp_path / "cache"
    assert built.folder.name == f"tiny-{tiny.spec.digest()}"
    assert any("training" in m for m in logs) and any("rendering" in m for m in logs)
    m = json.loads((built.folder / "manifest.json").read_text())
    assert m["captures_sha256"] == file_sha256(built.captures_path)
    assert m["student_sha256"] == file_sha256(built.model_path)
    caps, net = built.captures(), built.network()
    assert caps.P == 4 and caps.condition_names == CONDITIONS
    assert caps.frame_shape == net.input_shape == (3, 9, 11)

    forbid(monkeypatch, "train_student", "build_captures", "write_captures")
    logs.clear()
    again = build_study(tiny, log=logs.append)
    assert logs == []
    assert again.folder == built.folder and again.manifest == built.manifest
    assert again.network().fingerprint() == net.fingerprint()


def test_corrupt_captures_are_detected_and_rebuilt(tiny):
    built = build_study(tiny, log=lambda m: None)
    good = read_captures(built.captures_path)
    fingerprint = built.network().fingerprint()
    built.captures_path.write_bytes(b"this is not an npz archive" * 10)
    logs = []
    rebuilt = build_study(tiny, log=logs.append)
    assert any("corrupt" in m for m in logs), logs
    assert any("rendering" in m for m in logs)
    assert rebuilt.manifest["captures_sha256"] == file_sha256(rebuilt.captures_path)
    caps = rebuilt.captures()
    assert np.array_equal(caps.clear, good.clear)
    for name in CONDITIONS:
        assert np.array_equal(caps.conditions[name], good.conditions[name])
    assert rebuilt.network().fingerprint() == fingerprint  # seeded training reproduces it


def test_corrupt_model_is_detected_and_rebuilt(tiny):
    built = build_study(tiny, log=lambda m: None)
    built.model_path.write_bytes(b"\x00" * 64)
    logs = []
    rebuilt = build_study(tiny, log=logs.append)
    assert any("corrupt" in m for m in logs) and any("training" in m for m in logs)
    assert rebuilt.network().input_shape == (3, 9, 11)


def test_garbage_manifest_is_rebuilt(tiny):
    built = build_study(tiny, log=lambda m: None)
    (built.folder / "manifest.json").write_text("{not json")
    logs = []
    build_study(tiny, log=logs.append)
    assert any("corrupt" in m for m in logs)
    json.loads((built.folder / "manifest.json").read_text())


def test_interrupted_build_without_manifest_keeps_finished_files(tiny, monkeypatch):
    built = build_study(tiny, log=lambda m: None)
    (built.folder / "manifest.json").unlink()
    forbid(monkeypatch, "train_student", "build_captures")
    again = build_study(tiny, log=lambda m: None)
    assert again.manifest["student_sha256"] == built.manifest["student_sha256"]
    assert (built.folder / "manifest.json").exists()


# ------------------------------------------------------------------ the renderer


def test_renderer_is_deterministic(tiny):
    a, b = build_captures(tiny.spec), build_captures(tiny.spec)
    assert a.sha256 == b.sha256
    assert a.clear.tobytes() == b.clear.tobytes()
    for name in CONDITIONS:
        assert a.conditions[name].tobytes() == b.conditions[name].tobytes()
    assert a.pose.tobytes() == b.pose.tobytes()
    other = build_captures(SyntheticSpec(**{**tiny.spec.__dict__, "seed": 4}))
    assert other.clear.tobytes() != a.clear.tobytes()


@pytest.mark.parametrize("condition", ("clear",) + CONDITIONS)
def test_rendered_frames_are_in_unit_range_with_the_expected_shape(condition):
    spec = SyntheticSpec(poses=3, size=(20, 8), supersample=2)
    scene = route_scenes(3, np.random.default_rng(0))
    frames = render(scene, spec, condition)
    assert frames.shape == (3, 3, 8, 20)  # (n, C, H, W), size is W x H
    assert frames.dtype == np.float64
    assert frames.min() >= 0.0 and frames.max() <= 1.0
    assert frames.std() > 0.01  # a picture, not a flat field
    assert np.array_equal(frames, render(scene, spec, condition))


def test_conditions_change_the_picture():
    spec = SyntheticSpec(poses=2, size=(20, 8), supersample=1)
    scene = route_scenes(2, np.random.default_rng(1))
    clear = render(scene, spec, "clear")
    for c in CONDITIONS:
        assert not np.allclose(render(scene, spec, c), clear), c
    assert render(scene, spec, "night").mean() < clear.mean()


def test_render_refuses_an_unknown_condition():
    spec = SyntheticSpec(poses=1, size=(8, 4), supersample=1)
    with pytest.raises(ValueError, match="rain"):
        render(route_scenes(1, np.random.default_rng(0)), spec, "rain")


# ------------------------------------------------------------------ demo


def test_demo_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SENSOPT_CACHE", str(tmp_path / "cache"))
    toml = write_toml(tmp_path, TINY_TOML)
    out = tmp_path / "results" / "demo.json"
    assert cli.main(["demo", "--study", str(toml), "--out", str(out), "--quiet"]) == 0
    stdout = capsys.readouterr().out
    assert "study tiny: 4 poses" in stdout and f"wrote {out}" in stdout
    for name in ("clear",) + CONDITIONS:
        assert f" {name} " in stdout
    d = json.loads(out.read_text())
    assert not out.with_name(out.name + ".parts").exists()
    assert [c["condition"] for c in d["cases"]] == ["clear", *CONDITIONS]
    prov = d["provenance"]
    assert prov["inputs"]["study"]["config_sha256"] == file_sha256(toml)
    assert prov["inputs"]["study"]["name"] == "tiny"
    assert prov["parameters"]["pieces"] == 3 and prov["parameters"]["poses"] == 4
    assert all(c["poses"] == 4 and c["bounds"]["pieces"] == 3 for c in d["cases"])
    assert d["cases"][0]["vacuous"] and d["cases"][0]["verdict"] == "certified"
    # a second demo reuses the cached study
    forbid(monkeypatch, "train_student", "build_captures")
    assert cli.main(["demo", "--study", str(toml), "--out", str(out), "--quiet"]) == 0


def test_demo_unknown_study_exits_2(capsys, tmp_path):
    rc = cli.main(["demo", "--study", "no_such_study", "--out", str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0].startswith("sensopt: error: ") and "no_such_study" in err[0]


@pytest.mark.parametrize("old, new", [("poses = 4", "poses = 1000000000000"),
                                      ("train_frames = 64", "train_frames = 1000000000000"),
                                      ("poses = 4", "poses = 4\nsupersample = 100000")],
                         ids=["poses", "train_frames", "supersample"])
def test_synthetic_sizes_are_checked_by_the_memory_rule_when_loaded(tmp_path, old, new):
    """A synthetic study of 1e12 poses passed every check and failed in the renderer."""
    path = write_toml(tmp_path, TINY_TOML.replace(old, new))
    study_error(lambda: load_study(path), "tiny.toml", new.split()[-3] if "supersample" in new else old.split()[0],
                "GiB")
