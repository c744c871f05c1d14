"""A small end-to-end world build: tiny route, few poses, tiny students; resume and errors."""
from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from sensopt.captures import read_captures
from sensopt.cli import main
from sensopt.study import StudyError, build_study, load_study
from sensopt.world.conditions import get_condition
from sensopt.world.render import render_crop
from sensopt.world.roads import get_route

TINY = """
[study]
name = "tinyworld"
kind = "world"

[world]
route = "tiny"
size = [84, 28]
capture_every = 40
conditions = ["fog"]
laps = 1

[[students]]
name = "clear-trained"
arch = "student:c=2,2,2;fc=4"
train_conditions = ["clear"]
bc_poses = 64
epochs = 2
dagger_rounds = 1
dagger_epochs = 1

[certify]
pieces = 4
"""


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    toml = root / "tinyworld.toml"
    toml.write_text(TINY)
    config = load_study(toml)
    return config, build_study(config, cache=root / "cache", log=lambda m: None), root


def test_build_writes_every_stage(built):
    config, b, _ = built
    names = {p.name for p in b.folder.iterdir()}
    for f in ("expert.npz", "captures.npz", "closedloop.json", "manifest.json", "clear-trained.pt"):
        assert f in names
    loop = b.closed_loop
    assert set(loop["cases"]) == {"clear-trained/clear", "clear-trained/fog"}
    for case in loop["cases"].values():
        assert len(case["laps"]) == 1 and isinstance(case["passed"], bool)


def test_captures_are_rendered_at_the_same_poses(built):
    config, b, _ = built
    caps = read_captures(b.captures_path)
    with np.load(b.folder / "expert.npz") as z:
        lap = z["poses"]
    assert np.array_equal(caps.pose, lap[::config.spec.capture_every])
    route = get_route("tiny")
    # a part of the study, re-rendered, is bit for bit what was stored (float32 storage)
    for name, stored in (("clear", caps.clear), ("fog", caps.conditions["fog"])):
        again = render_crop(route, caps.pose[:2], get_condition(name), config.spec.crop)
        assert np.array_equal(again.astype(np.float32), stored[:2].astype(np.float32))
    assert np.array_equal(caps.station, route.project(caps.pose[:, 0], caps.pose[:, 1])[0])


def test_rebuild_is_free_and_resumes(built, monkeypatch):
    config, b, root = built
    import sensopt.world.build as wb

    monkeypatch.setattr(wb, "train_student", lambda *a, **k: pytest.fail("retrained"))
    again = build_study(config, cache=root / "cache", log=lambda m: None)
    assert again.folder == b.folder and again.manifest == b.manifest
    # a killed build: the closed-loop record lost one case, the manifest not yet written
    (b.folder / "manifest.json").unlink()
    rec = json.loads((b.folder / "closedloop.json").read_text())
    rec["cases"].pop("clear-trained/fog")
    (b.folder / "closedloop.json").write_text(json.dumps(rec))
    resumed = build_study(config, cache=root / "cache", log=lambda m: None)
    assert set(resumed.closed_loop["cases"]) == {"clear-trained/clear", "clear-trained/fog"}


def test_demo_prints_closed_loop_and_certificate(built, capsys, monkeypatch):
    config, b, root = built
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    out = root / "demo.json"
    assert main(["demo", "--study", str(config.path), "--out", str(out), "--quiet"]) == 0
    table = capsys.readouterr().out
    assert "closed loop" in table and "worst CTE (ft)" in table and "clear-trained" in table
    d = json.loads(out.read_text())
    assert {c["condition"] for c in d["cases"]} == {"clear", "fog"}
    assert all(c["closed_loop"] is not None for c in d["cases"])


@pytest.mark.parametrize("change,needle", [
    ('capture_every = 40', 'capture_every = 0'),
    ('route = "tiny"', 'route = "moon"'),
    ('conditions = ["fog"]', 'conditions = ["rain"]'),
    ('arch = "student:c=2,2,2;fc=4"', 'arch = "student:c=2,2,2;fc=4;in=3x56x168"'),
])
def test_inconsistent_config_is_one_line_error(tmp_path, change, needle):
    toml = tmp_path / "bad.toml"
    toml.write_text(TINY.replace(change, needle))
    with pytest.raises(StudyError) as e:
        load_study(toml)
    assert "\n" not in str(e.value)


def test_world_build_cli_reports_bad_route(tmp_path, capsys):
    toml = tmp_path / "bad.toml"
    toml.write_text(textwrap.dedent(TINY).replace('route = "tiny"', 'route = "moon"'))
    assert main(["world", "build", str(toml)]) == 2
    assert "moon" in capsys.readouterr().err


def test_corrupt_file_is_rebuilt(built):
    config, b, root = built
    good = b.manifest["files"]["captures.npz"]
    b.captures_path.write_bytes(b"garbage" * 10)
    again = build_study(config, cache=root / "cache", log=lambda m: None)
    assert again.manifest["files"]["captures.npz"] == good  # re-rendered, bit for bit


def test_certify_joins_a_closed_loop_record(built, capsys):
    config, b, root = built
    argv = ["certify", "--model", str(b.folder / "clear-trained.pt"), "--arch", "student:c=2,2,2;fc=4",
            "--captures", str(b.captures_path), "--pieces", "2", "--quiet",
            "--closed-loop", str(b.folder / "closedloop.json"), "--out", str(root / "j.json")]
    assert main(argv) == 0
    assert "closed loop" in capsys.readouterr().out
    cases = json.loads((root / "j.json").read_text())["cases"]
    assert all(c["closed_loop"]["condition"] == c["condition"] for c in cases)


def test_training_resumes_finished_stages(built, monkeypatch):
    import torch

    import sensopt.world.training as tr

    config, b, _ = built
    st = config.spec.students[0]
    monkeypatch.setattr(tr, "_fit", lambda *a, **k: pytest.fail("a finished stage was retrained"))
    sd, history = tr.train_student(get_route("tiny"), st.train, config.spec.crop, b.folder / st.name)
    shipped = torch.load(b.folder / f"{st.name}.pt", map_location="cpu", weights_only=True)
    assert all(torch.equal(sd[k], shipped[k]) for k in shipped)
    assert [h["stage"] for h in history] == ["bc", "dagger1"]
