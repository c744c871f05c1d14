"""A small end-to-end world build: tiny route, few poses, tiny students; resume and errors."""
from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from helpers import build_tiny_study
from sensopt.captures import read_captures
from sensopt.cli import exit_code, main
from sensopt.study.studies import StudyError, build_study, load_study
from sensopt.sim.conditions import get_condition
from sensopt.sim.render import render_crop
from sensopt.sim.roads import get_route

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
directions = ["forward", "reverse"]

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
    config, b = build_tiny_study(root, "tinyworld", TINY)
    return config, b, root


def test_build_writes_every_stage(built):
    config, b, _ = built
    names = {p.name for p in b.folder.iterdir()}
    for f in ("expert.npz", "captures.npz", "closedloop.json", "manifest.json", "clear-trained.pt"):
        assert f in names
    loop = b.closed_loop
    assert set(loop["cases"]) == {"clear-trained/clear", "clear-trained/fog"}
    for case in loop["cases"].values():  # one lap in each direction
        assert [lap["direction"] for lap in case["laps"]] == ["forward", "reverse"]
        assert isinstance(case["passed"], bool)


def test_captures_are_rendered_at_the_same_poses_of_both_directions(built):
    config, b, _ = built
    caps = read_captures(b.captures_path)
    tour = config.spec.tour
    assert [r.name for r in tour.routes] == ["tiny", "tiny-reverse"]
    with np.load(b.folder / "expert.npz") as z:
        poses = [z[d][::config.spec.capture_every] for d in tour.directions]
    assert np.array_equal(caps.pose, np.concatenate(poses))
    with np.load(b.captures_path) as z:
        stored = {k: z[k] for k in ("clear", "fog")}
    assert all(v.dtype == np.uint8 for v in stored.values())  # a camera's eight bits
    at = 0
    for k, (route, p) in enumerate(zip(tour.routes, poses)):
        rows = slice(at, at + len(p))
        # tour stations: the reverse loop's poses come after the forward loop's length
        assert np.array_equal(caps.station[rows], tour.offsets[k] + route.project(p[:, 0], p[:, 1])[0])
        # a part of the study, re-rendered: its stored eight bits exactly, within 0.5 / 255
        for name in ("clear", "fog"):
            again = render_crop(route, p[:2], get_condition(name), config.spec.crop)
            assert np.array_equal(np.rint(again * 255).astype(np.uint8), stored[name][rows][:2])
            seen = caps.clear if name == "clear" else caps.conditions[name]
            assert np.max(np.abs(again - seen[rows][:2])) <= 0.5 / 255 + 1e-15
        at += len(p)
    assert at == caps.P
    assert tour.offsets[1] == get_route("tiny").length
    assert np.all(caps.station[len(poses[0]):] >= tour.offsets[1])


def test_rebuild_is_free_and_resumes(built, monkeypatch):
    config, b, root = built
    import sensopt.sim.build as wb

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
    assert "closed loop" in table and "worst |CTE| after 1 s, m" in table and "clear-trained" in table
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

    import sensopt.sim.training as tr

    config, b, _ = built
    st = config.spec.students[0]
    monkeypatch.setattr(tr, "_fit", lambda *a, **k: pytest.fail("a finished stage was retrained"))
    spec = config.spec
    sd, history = tr.train_student(spec.tour.routes, st.train, spec.crop, b.folder / st.name,
                                   spec.params, loop=spec.loop)
    shipped = torch.load(b.folder / f"{st.name}.pt", map_location="cpu", weights_only=True)
    assert all(torch.equal(sd[k], shipped[k]) for k in shipped)
    assert [h["stage"] for h in history] == ["bc", "dagger1"]
    # a work folder gathered on both directions does not resume training on one
    with pytest.raises(ValueError, match="gathered on 2 routes"):
        tr.train_student(get_route("tiny"), st.train, spec.crop, b.folder / st.name, spec.params,
                         loop=spec.loop)


def test_a_drive_covers_both_directions_and_s0_is_the_clear_lap_bit_for_bit(built):
    from sensopt.closedloop import drive as wd
    from sensopt.sim.laps import LAP_OFFSETS, drive, start_states, student_policy
    from sensopt.sim.vehicle import cte_budget

    config, b, _ = built
    spec = config.spec
    res = wd.drive_profile(b, "clear-trained", "fog", "0")
    assert [lap.direction for lap in res.laps] == ["forward", "reverse"]
    for lap, route in zip(res.laps, spec.tour.routes):
        policy = student_policy(route, b.network("clear-trained"), spec.crop, "clear")
        ref = drive(route, policy, start_states(route, LAP_OFFSETS[: spec.laps]), spec.params,
                    budget=cte_budget(params=spec.params), loop=spec.loop)[0]
        assert np.array_equal(lap.cte, ref.cte) and np.array_equal(lap.station, ref.station)
    # a witness has one strength per captured pose of both loops, at their tour stations
    caps = b.captures()
    w = np.linspace(0.0, 1.0, caps.P).tolist()
    p = wd.witness_profile(b, w, "w")
    assert p.s_at(caps.station).tolist() == w and p.loops == spec.tour.lengths


def test_demo_drive_adds_the_driven_witness_column(built, capsys, monkeypatch):
    config, b, root = built
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    # the longest horizon and the highest speed a tolerance input may have: the band (tol ~ 9e-8)
    # holds no real deviation, so fog is not certified
    run = root / "tight.toml"
    run.write_text("[certify.tolerance]\nt_cl = 60.0\nspeed = 100.0\n")
    out = root / "demo-drive.json"
    argv = ["demo", "--study", str(config.path), "--drive", "--out", str(out), "--quiet", "--config", str(run)]
    rc = main(argv)
    table = capsys.readouterr().out
    assert "driven witnesses" in table
    cases = json.loads(out.read_text())["cases"]
    assert any(c["verdict"] != "certified" for c in cases)
    assert rc == exit_code(cases) != 0  # a case that is not certified fails the run
    for c in cases:
        if c["vacuous"]:
            assert c["driven"] is None
        else:  # every whole-route class but the condition itself; square and triangle if certified
            want = {k for k in c["classes"] if k != "circle" and "@" not in k}
            if c["verdict"] == "certified":
                want = {"square", "triangle"}
            assert {d["class"] for d in c["driven"]["driven"]} == want
    assert not (root / "demo-drive.json.drive.parts").exists()


def test_into_never_writes_through_a_link_nor_into_a_linked_folder(built, tmp_path):
    """--into copies atomically: a link in the folder is replaced, its target untouched
    (shutil.copyfile wrote through it), and a folder that is a link is refused."""
    from sensopt.core.storage import OutputError

    config, b, root = built
    outside = tmp_path / "outside.npz"
    outside.write_bytes(b"not sensopt's")
    dest = tmp_path / "copy"
    dest.mkdir()
    (dest / "captures.npz").symlink_to(outside)
    got = build_study(config, cache=root / "cache", log=lambda m: None, into=dest)
    assert outside.read_bytes() == b"not sensopt's"
    assert not (dest / "captures.npz").is_symlink() and got.captures().sha256 == b.captures().sha256
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    (tmp_path / "elsewhere").mkdir()
    with pytest.raises(OutputError, match="symbolic link"):
        build_study(config, cache=root / "cache", log=lambda m: None, into=link)
    assert not list((tmp_path / "elsewhere").iterdir())


def test_closed_loop_record_is_the_float64_drive_with_verdicts_and_margins(built):
    """The record says how its laps were driven (float64) and gives every lap its verdict and
    margin; an s = 0 drive (the float64 student, as drives and certificates use it) is the
    clear case's laps: the same traces, verdicts and margins."""
    from sensopt.closedloop import drive as wd
    from sensopt.sim.build import TRACE_DECIMALS
    from sensopt.sim.laps import REPRODUCIBILITY_MARGIN_M

    config, b, _ = built
    rec = b.closed_loop
    assert rec["precision"] == "float64" and rec["reproducibility_margin_m"] == REPRODUCIBILITY_MARGIN_M
    case = rec["cases"]["clear-trained/clear"]
    res = wd.drive_profile(b, "clear-trained", "fog", "0")
    for lap, stored, trace in zip(res.laps, case["laps"], case["traces"]):
        assert np.round(lap.cte, TRACE_DECIMALS).tolist() == trace
        assert (lap.verdict, lap.margin_m, lap.fail_step) == (stored["verdict"], stored["margin_m"], stored["fail_step"])
    assert res.verdict == case["verdict"]


def _as_float32_record(folder):
    """Make the folder's closed-loop record one an earlier (float32) build wrote: no
    precision, no verdicts or margins, and a manifest that matches it."""
    from sensopt.core.provenance import file_sha256

    rec = json.loads((folder / "closedloop.json").read_text())
    for key in ("precision", "reproducibility_margin_m"):
        rec.pop(key)
    for case in rec["cases"].values():
        case.pop("verdict")
        for lap in case["laps"]:
            lap.pop("verdict"), lap.pop("margin_m")
    (folder / "closedloop.json").write_text(json.dumps(rec))
    man = json.loads((folder / "manifest.json").read_text())
    man["files"]["closedloop.json"] = file_sha256(folder / "closedloop.json")
    (folder / "manifest.json").write_text(json.dumps(man))
    return man


def test_float32_laps_are_driven_again_and_the_students_kept(built, monkeypatch):
    import sensopt.sim.build as wb

    config, b, root = built
    old = _as_float32_record(b.folder)
    monkeypatch.setattr(wb, "train_student", lambda *a, **k: pytest.fail("retrained"))
    logs = []
    again = build_study(config, cache=root / "cache", log=logs.append)
    assert again.folder == b.folder
    assert again.closed_loop["precision"] == "float64"
    assert all("verdict" in c for c in again.closed_loop["cases"].values())
    assert any("driving them again" in m for m in logs)
    for f in ("expert.npz", "captures.npz", "clear-trained.pt"):
        assert again.manifest["files"][f] == old["files"][f]


def test_a_shipped_copy_with_float32_laps_gives_its_students_to_the_cache(built, tmp_path, monkeypatch):
    """A shipped copy whose only stale part is its float32 laps is not used as it is, nor
    rebuilt from scratch: the cache starts from its expert lap, captures and students and
    drives only the laps. The shipped copy itself is left as it was."""
    import shutil

    import sensopt.study.studies as ss
    import sensopt.sim.build as wb

    config, b, _ = built
    ship = tmp_path / "shipped"
    ship.mkdir()
    for f in list(b.manifest["files"]) + ["manifest.json"]:
        shutil.copyfile(b.folder / f, ship / f)
    man = _as_float32_record(ship)
    before = {f: (ship / f).read_bytes() for f in list(man["files"]) + ["manifest.json"]}
    monkeypatch.setattr(ss, "shipped_folder", lambda c: ship)
    monkeypatch.setattr(wb, "train_student", lambda *a, **k: pytest.fail("retrained"))
    got = build_study(config, cache=tmp_path / "cache", log=lambda m: None)
    assert got.folder.parent == tmp_path / "cache" and got.closed_loop["precision"] == "float64"
    for f in ("expert.npz", "captures.npz", "clear-trained.pt"):
        assert got.manifest["files"][f] == man["files"][f]
    assert got.manifest["build_seconds"].get("expert_s") == man["build_seconds"].get("expert_s")
    assert {f: (ship / f).read_bytes() for f in before} == before
    # an up-to-date shipped copy is used as it is
    for f in list(got.manifest["files"]) + ["manifest.json"]:
        shutil.copyfile(got.folder / f, ship / f)
    assert build_study(config, cache=tmp_path / "other", log=lambda m: None).folder == ship
