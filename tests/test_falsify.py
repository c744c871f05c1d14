"""The falsifier that drives: beam search over a profile class in the real closed loop, on
the tiny world study with the handmade student (tests/test_world_drive.py)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from helpers import build_tiny_study
from sensopt.closedloop.drive import CACHE, _frames
from sensopt.closedloop.falsify import FalsifyOptions, falsify, replay
from sensopt.sim.conditions import get_condition
from sensopt.sim.laps import LAP_OFFSETS, drive, start_states
from sensopt.sim.render import Camera
from sensopt.sim.roads import get_route
from test_world_drive import TOML, handmade_student

FAST = FalsifyOptions(beam=2, every=40)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("falsify")
    _, built = build_tiny_study(root, "tinydrive", TOML, train=handmade_student)
    return built, root


@pytest.fixture(scope="module")
def world(tiny):
    built, _ = tiny
    spec = built.config.spec
    route = get_route(spec.route)
    start = start_states(route, [LAP_OFFSETS[1]])[0]
    return spec, built.network("handmade"), route, start


def test_a_constant_profile_is_the_lap_the_world_drives(world):
    """The falsifier's own stepping is sim.laps.drive's: s = 1 at every tick, searched as the
    circle class, gives the lap drive() gives with the condition rendered, tick for tick."""
    spec, net, route, start = world
    found = falsify(spec, net, route, "fog", "circle", start, FAST)
    assert np.all(found.s == 1.0)
    cond, cam = get_condition("fog"), Camera()

    def policy(states, active):
        x = _frames(route, states, np.ones(len(states)), get_condition("clear"), cond, spec.crop, cam, False, CACHE)
        with torch.no_grad():
            return net(torch.as_tensor(x)).numpy().reshape(-1)

    (lap,) = drive(route, policy, start[None, :], spec.params, loop=spec.loop)
    assert len(found.cte) == len(lap.cte) > 10  # both end where the car leaves the road
    assert np.array_equal(found.cte, lap.cte)


def test_the_worst_found_replays_and_is_never_below_one_strength(world):
    """What the search reports is driven again tick for tick; the free class's worst is at
    least the square's (one strength), which is at least both constant laps."""
    spec, net, route, start = world
    free = falsify(spec, net, route, "fog", "triangle", start, FAST)
    again = replay(spec, net, route, "fog", free.s, start)
    assert np.array_equal(again, free.cte)
    assert free.worst_cte_m == pytest.approx(np.max(np.abs(free.cte)), abs=0)
    single = falsify(spec, net, route, "fog", "square", start, FAST)
    assert len(set(single.s.tolist())) == 1  # one strength for the whole lap
    ones = replay(spec, net, route, "fog", np.ones(single.steps), start)
    zeros = replay(spec, net, route, "fog", np.zeros(single.steps), start)
    assert single.worst_cte_m >= max(np.abs(ones).max(), np.abs(zeros).max()) - 1e-12
    assert free.worst_cte_m >= single.worst_cte_m - 1e-12
    assert set(np.unique(free.s).tolist()) <= {0.0, 1.0}  # the piece ends only


@pytest.mark.parametrize("kw,needle", [({"beam": 0}, "beam"), ({"levels": (0.0, 2.0)}, "levels"),
                                       ({"levels": ()}, "levels"), ({"every": 0}, "every")])
def test_bad_options_are_one_line_errors(kw, needle):
    with pytest.raises(ValueError, match=needle):
        FalsifyOptions(**kw)


@pytest.mark.parametrize("name", ["rate:0.5", "segments:2", "monotone", "onset", "clearing"])
def test_every_class_s_search_stays_in_its_class(world, name):
    """The profile found, read per decision (a pose), is a member of the class, and the
    search is never below the constant laps (members of every class)."""
    from sensopt.criterion.profile import parse_profile

    spec, net, route, start = world
    found = falsify(spec, net, route, "night", name, start, FAST)
    per_pose = found.s[::FAST.every]
    assert parse_profile(name).contains(per_pose), per_pose
    assert np.all(found.s == np.repeat(per_pose, FAST.every)[: found.steps])  # held between decisions
    ones = replay(spec, net, route, "night", np.ones(found.steps), start)
    assert found.worst_cte_m >= np.abs(ones).max() - 1e-12


def test_windowed_classes_are_refused_by_name(world):
    from sensopt.criterion.profile import parse_profile

    spec, net, route, start = world
    with pytest.raises(ValueError, match="window"):
        falsify(spec, net, route, "fog", parse_profile("triangle").windowed(3), start, FAST)


def test_a_case_is_searched_from_every_start_of_the_study_s_laps(world, tmp_path):
    """falsify_case: per class the worst over the study's directions x start offsets, with
    where it started; the classes nest (circle in square in triangle), and so do their worsts."""
    import json

    from sensopt.closedloop.falsify import falsify_case

    spec, net, route, start = world
    built = SimpleNamespace(config=SimpleNamespace(spec=spec, name="tinydrive"), manifest={"digest": "d"},
                            network=lambda name=None: net)
    rec = falsify_case(built, net, "night", options=FAST)
    json.dumps(rec)  # JSON-ready
    k = rec["classes"]
    assert set(k) == {"circle", "square", "triangle"}
    assert k["triangle"]["worst_cte_m"] >= k["square"]["worst_cte_m"] >= k["circle"]["worst_cte_m"]
    one = falsify(spec, net, route, "night", "triangle", start, FAST)
    assert k["triangle"]["worst_cte_m"] >= one.worst_cte_m  # the centre start is among the starts
    assert rec["provenance"]["parameters"]["options"]["beam"] == FAST.beam


def test_the_worst_profile_found_drives_again_with_world_drive(tiny, tmp_path):
    """The CSV written for a class's worst lap is a profile world drive reads: the lap at the
    same direction and start is the lap the search found, tick for tick (the student reads
    the knot at its tick's station exactly), and the study's other laps are driven too."""
    from sensopt.closedloop.drive import drive_profile
    from sensopt.closedloop.falsify import falsify_case, profile_csv

    built, _ = tiny
    rec = falsify_case(built, "handmade", "night", ["triangle"], FalsifyOptions(beam=2, every=20))
    r = rec["classes"]["triangle"]
    assert r["leaves_lane"] and set(r["s"]) == {0.0, 1.0}  # it switches: not one strength
    assert len(r["station_m"]) == len(r["s"]) == r["steps"]
    path = tmp_path / "worst.csv"
    path.write_text(profile_csv(built.config.spec.tour, r["direction"], r["station_m"], r["s"]))
    res = drive_profile(built, "handmade", "night", str(path))
    off = (r["offset"]["lateral_m"], r["offset"]["heading_rad"])
    (lap,) = [lap for lap in res.laps if lap.direction == r["direction"] and tuple(lap.offset) == off]
    assert len(lap.cte) == len(r["cte_m"])
    assert np.max(np.abs(np.asarray(lap.cte) - np.asarray(r["cte_m"]))) < 1e-5  # the record rounds to 1e-6
    # the search's worst runs to the lap's end; world drive's stops at the first tick out of the lane
    assert np.max(np.abs(lap.cte)) == pytest.approx(r["worst_cte_m"], abs=1e-9)
    assert lap.fail_step == r["fail_step"] and lap.worst_cte_m == pytest.approx(r["worst_cte_to_fail_m"], abs=1e-9)
    assert np.array_equal(np.asarray(lap.s[: r["steps"]]), np.asarray(r["s"]))


def test_profile_csv_refuses_what_is_not_a_profile(tiny):
    from sensopt.closedloop.falsify import profile_csv

    tour = tiny[0].config.spec.tour
    with pytest.raises(ValueError, match="direction"):
        profile_csv(tour, "sideways", [0.0], [1.0])
    with pytest.raises(ValueError, match="one station per strength"):
        profile_csv(tour, tour.directions[0], [0.0, 1.0], [1.0])
    with pytest.raises(ValueError, match="twice"):
        profile_csv(tour, tour.directions[0], [2.0, 2.0], [1.0, 0.0])


def test_cli_falsify_writes_the_record_and_drivable_profiles(tiny, tmp_path, capsys, monkeypatch):
    from sensopt.cli import main
    from sensopt.core.storage import read_json

    built, root = tiny
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    out, folder = tmp_path / "f.json", tmp_path / "worst"
    argv = ["world", "falsify", str(built.config.path), "--student", "handmade", "--condition", "night",
            "--profiles", "circle,triangle", "--beam", "2", "--every", "40", "--to", str(folder),
            "--out", str(out), "--quiet"]
    assert main(argv) == 1  # a lap left the lane: a violation, with its profile
    text = capsys.readouterr().out
    assert "LEAVES THE LANE" in text and "not a proof" in text
    rec = read_json(out)  # sealed
    assert set(rec["classes"]) == {"circle", "triangle"}
    assert rec["provenance"]["inputs"]["student"]["sha256"] == built.manifest["files"]["handmade.pt"]
    assert rec["provenance"]["parameters"]["options"] == {"beam": 2, "levels": [0.0, 1.0], "every": 40}
    assert (folder / "triangle.csv").is_file() and rec["classes"]["triangle"]["profile_csv"] == str(folder / "triangle.csv")
    assert main(["world", "drive", str(built.config.path), "--student", "handmade", "--condition", "night",
                 "--profile", str(folder / "triangle.csv"), "--quiet"]) == 0  # drive reports, exit 0
    assert f"{rec['classes']['triangle']['worst_cte_to_fail_m']:.3f} m" in capsys.readouterr().out


@pytest.mark.parametrize("extra,needle", [(["--profiles", "triangle@window3"], "whole-lap"),
                                          (["--levels", "0,x"], "--levels"),
                                          (["--beam", "0"], "beam"),
                                          (["--condition", "snow"], "snow")])
def test_cli_falsify_bad_input_is_one_line_exit_2(tiny, capsys, monkeypatch, extra, needle):
    from sensopt.cli import main

    built, root = tiny
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    argv = ["world", "falsify", str(built.config.path), "--student", "handmade", "--condition", "night", *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err


def test_the_falsifier_sweep_judges_a_sweep_s_verdicts_against_the_class(tiny, tmp_path, capsys, monkeypatch):
    """world strengths --falsify-beam: the falsifier at every point (kept, resumed), and a
    sweep record's verdicts counted against the falsifier's class verdict point by point."""
    from sensopt.cli import main
    from sensopt.closedloop.strengths import SWEEP
    from sensopt.core.storage import read_json, write_json

    built, root = tiny
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    values = SWEEP["fog"][1]
    # a made-up sweep: the CTE certifies the two lightest fogs, every fixed-strength lap passes
    pts = [{"student": "handmade", "kind": "fog", "parameter": "density", "value": v,
            "cte": {"certified": i < 2, "certified_worst_cte_m": 0.1 if i < 2 else 5.0},
            "passed": True, "driven_worst_cte_m": 0.2, "lap_mean": {"certified_worst": 0.001 * (i + 1)}}
           for i, v in enumerate(values)]
    sweep = tmp_path / "sweep.json"
    write_json(sweep, {"what": "made up", "points": pts})
    out = tmp_path / "f.json"
    argv = ["world", "strengths", str(built.config.path), "--students", "handmade", "--conditions", "fog",
            "--falsify-beam", "1", "--falsify-every", "40", "--against", str(sweep), "--out", str(out), "--quiet"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "6 points searched" in text and "agreement with the class verdict" in text
    rec = read_json(out)
    s = rec["against"]
    assert s["points"] == 6
    keeps = [not r["leaves_lane"] for r in rec["points"]]
    assert s["falsifier_keeps_lane"] == sum(keeps)
    assert s["cte_agrees"] == sum(k == (i < 2) for i, k in enumerate(keeps))
    assert s["class_keeps_lane"] == sum(keeps)  # every made-up sweep lap passed: the falsifier decides
    assert s["fixed_strength_agrees_with_class"] == sum(keeps)
    worst = [max(r["worst_cte_m"], 0.2) for r in rec["points"]]  # the class worst: the sweep's laps too
    assert s["certified_below_class_worst"] == sum((0.1 if i < 2 else 5.0) < w for i, w in enumerate(worst))
    assert s["certified_within_1.25x"] == sum((0.1 if i < 2 else 5.0) <= 1.25 * w for i, w in enumerate(worst))
    assert rec["provenance"]["inputs"]["against"]["sha256"]
    assert main(argv) == 0  # resumed: every point taken back from its part


def test_the_strength_sweep_keeps_each_point_and_resumes(tiny, tmp_path, monkeypatch):
    """run_sweep (the CTE sweep) and the falsifier sweep share one resumable runner: every
    point is computed once, kept, and taken back on a rerun (the point's work stubbed here:
    the runner is what is tested)."""
    import sensopt.closedloop.strengths as ss

    built, _ = tiny
    calls = []

    def point(built_, student, kind, param, value, parts=None, **opts):
        calls.append((kind, value))
        return {"student": student, "kind": kind, "parameter": param, "value": value, "passed": value < 0.02,
                "cte": {"certified": value < 0.01, "certified_worst_cte_m": 1.0}, "driven_worst_cte_m": 0.5,
                "lap_mean": {"certified_worst": value}, "seconds": 0.0}

    monkeypatch.setattr(ss, "sweep_point", point)
    monkeypatch.setattr(ss, "_models", lambda *a: None)
    first = ss.run_sweep(built, ["handmade"], ["fog"], tmp_path / "parts", cte_pieces=2)
    assert len(calls) == len(ss.SWEEP["fog"][1]) == first["summary"]["points"]
    again = ss.run_sweep(built, ["handmade"], ["fog"], tmp_path / "parts", cte_pieces=2)
    assert len(calls) == len(ss.SWEEP["fog"][1])  # nothing computed again
    assert [r["value"] for r in again["points"]] == [r["value"] for r in first["points"]]
    assert again["summary"]["cte_agrees"] == first["summary"]["cte_agrees"]
    ss.run_sweep(built, ["handmade"], ["fog"], tmp_path / "parts", cte_pieces=3)  # other options: computed
    assert len(calls) == 2 * len(ss.SWEEP["fog"][1])
