"""``sensopt world drive``: a student drives the study's laps through a strength profile.

The study is a tiny world study built by the real builder (expert lap, captures, closed
loop, manifest) whose one student is *not trained*: training even the smallest student
takes over a minute, so ``train_student`` is replaced by a hand-made one, a Braitenberg
steerer in the student architecture. Its first convolution measures greenness
``G - (R + B) / 2`` (grass), the others average it, and the read-out steers by the balance
of grass in the two right-most columns of the crop, which tracks the grass edge right of
the lane. It stays in lane for 20-40 ticks in every condition and leaves the lane on a
different tick in each, so every lap below is short (cheap) and tells the conditions
apart. The crop is a band of 56 rows below the horizon (no sky), downsampled to 77 x 21,
which keeps a render at a few milliseconds.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from helpers import build_tiny_study, one_line_error
from sensopt.cli import main
from sensopt.core.storage import read_json, write_json
from sensopt.certification.options import CertifyOptions
from sensopt.study.studies import load_study
from sensopt.closedloop import drive as wd
from sensopt.sim.laps import LAP_OFFSETS, drive, start_states, student_policy
from sensopt.sim.conditions import get_condition
from sensopt.sim.render import render_crop
from sensopt.sim.roads import get_route
from sensopt.sim.vehicle import cte_budget

STUDENT = "handmade"
ARCH = "student:c=2,2,2;fc=4;in=3x21x77"
TOML = f"""
[study]
name = "tinydrive"
kind = "world"

[world]
route = "tiny"
crop_rows = [250, 306]
size = [77, 21]
capture_every = 20
conditions = ["fog", "night"]
laps = 2

[world.loop]
latency_ticks = 0
actuator_tau_s = 0.1
rate_limit_deg_s = "inf"
vehicle_model = "kinematic"
substeps = 2

[[students]]
name = "{STUDENT}"
arch = "{ARCH}"
train_conditions = ["clear"]
bc_poses = 8
epochs = 1
dagger_rounds = 0

[certify]
pieces = 2
"""


def handmade_student(route, train, crop, work, params, log, loop=None):
    """Stands in for training: the state dict of the grass-balance steerer (see above)."""
    from sensopt.network.architecture import parse_arch

    sd = {k: torch.zeros_like(v) for k, v in parse_arch(train.arch).torch_module().state_dict().items()}
    sd["conv.0.weight"][0, 1] = 1 / 25  # greenness, 5 x 5 mean
    sd["conv.0.weight"][0, 0] = sd["conv.0.weight"][0, 2] = -0.5 / 25
    sd["conv.0.bias"][0] = 1.0  # keeps it positive: the ReLUs pass it unchanged
    sd["conv.2.weight"][0, 0] = 1 / 25
    sd["conv.4.weight"][0, 0] = 1 / 9
    w6, w7 = 3.4, -3.0  # greenness of column 6 against column 7: zero on the straight's centre
    sd["fc.0.weight"][0, 6], sd["fc.0.weight"][0, 7] = w6, w7
    sd["fc.0.bias"][0] = 10.0
    sd["fc.2.weight"][0, 0] = 1.0
    sd["fc.2.bias"][0] = -10.0 - (w6 + w7)  # the +1 offset of both features cancelled
    return sd, [{"stage": "handmade"}]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("drive")
    _, built = build_tiny_study(root, "tinydrive", TOML, train=handmade_student)
    return built, root


@pytest.fixture(scope="module")
def reference(study):
    """The study's laps driven by closedloop.student_policy in one condition (cached)."""
    built, _ = study
    spec = built.config.spec
    route = get_route(spec.route)
    laps = {}

    def get(condition):
        if condition not in laps:
            policy = student_policy(route, built.network(STUDENT), spec.crop, condition)
            laps[condition] = drive(route, policy, start_states(route, LAP_OFFSETS[: spec.laps]),
                                    spec.params, budget=cte_budget(params=spec.params), loop=spec.loop)
        return laps[condition]

    return get


def same_laps(result, ref):
    assert len(result.laps) == len(ref)
    for lap, r in zip(result.laps, ref):
        assert np.array_equal(lap.cte, r.cte)  # bit for bit
        assert np.array_equal(lap.station, r.station)
        assert (lap.passed, lap.fail_step, lap.steps, lap.worst_cte_m) == (r.passed, r.fail_step, r.steps, r.worst_cte)


def test_the_conditions_drive_apart(reference):
    clear, fog = reference("clear"), reference("fog")
    assert all(len(lap.cte) > 15 for lap in clear + fog)
    assert not all(np.array_equal(a.cte, b.cte) for a, b in zip(clear, fog))


def test_s0_is_the_clear_lap_and_s1_the_condition_lap_bit_for_bit(study, reference):
    built, _ = study
    r0 = wd.drive_profile(built, STUDENT, "fog", wd.parse_profile_spec("0", built))
    same_laps(r0, reference("clear"))
    assert all(np.all(lap.s == 0.0) for lap in r0.laps)
    r1 = wd.drive_profile(built, STUDENT, "fog", wd.parse_profile_spec("1", built))
    same_laps(r1, reference("fog"))
    assert all(np.all(lap.s == 1.0) for lap in r1.laps)
    d = r1.as_dict()
    assert d["laps"][0]["cte_m"] == np.round(reference("fog")[0].cte, 4).tolist()
    assert len(d["laps"][0]["s"]) == len(d["laps"][0]["cte_m"]) == r1.laps[0].steps + 1
    json.dumps(d)  # JSON-ready


def test_physical_s1_is_the_condition_lap_and_s0_the_clear_lap(study, reference):
    built, _ = study
    same_laps(wd.drive_profile(built, STUDENT, "fog", "1", physical=True), reference("fog"))
    # s = 0: every parameter at its clear end; the crop (below the horizon) is the clear crop
    same_laps(wd.drive_profile(built, STUDENT, "fog", "0", physical=True), reference("clear"))


@pytest.mark.parametrize("condition", ["fog", "night", "low_sun"])
def test_physical_ends_render_the_clear_and_the_condition_crop_exactly(study, condition):
    built, _ = study
    crop = built.config.spec.crop
    route = get_route("tiny")
    x, y, psi, _ = route.centre(np.array([0.0, 70.0, 300.0]))  # a straight and two arcs
    poses = np.stack([x, y + 0.3, psi + 0.02], axis=1)
    assert wd.physical_condition(condition, 1.0) == get_condition(condition)
    assert np.array_equal(render_crop(route, poses, wd.physical_condition(condition, 1.0), crop),
                          render_crop(route, poses, get_condition(condition), crop))
    clear = render_crop(route, poses, get_condition("clear"), crop)
    assert np.array_equal(render_crop(route, poses, wd.physical_condition(condition, 0.0), crop), clear)
    half = render_crop(route, poses, wd.physical_condition(condition, 0.5), crop)
    assert not np.array_equal(half, clear)


def test_physical_mapping_moves_each_parameter(study):
    fog, night, sun = (wd.physical_condition(c, 0.25) for c in ("fog", "night", "low_sun"))
    assert fog.density == 0.25 * get_condition("fog").density
    assert night.ambient == pytest.approx(0.75 + 0.25 * get_condition("night").ambient)
    assert night.headlight_power == 0.25 * get_condition("night").headlight_power
    assert sun.altitude_deg == pytest.approx(0.75 * 90 + 0.25 * get_condition("low_sun").altitude_deg)
    z = wd.physical_condition("low_sun", 0.0)
    assert (z.altitude_deg, z.shadow, z.tint) == (90.0, 1.0, (1.0, 1.0, 1.0))
    one_line_error("outside [0, 1]", wd.physical_condition, "fog", 1.5)


def test_the_student_sees_the_pixel_blend(study):
    built, _ = study
    spec = built.config.spec
    net = built.network(STUDENT)
    seen = []

    def recording(x):
        seen.append(x.numpy().copy())
        return net(x)

    recording.name = STUDENT
    res = wd.drive_profile(built, recording, "fog", "0.41", max_steps=2)
    route = get_route(spec.route)
    poses = start_states(route, LAP_OFFSETS[: spec.laps])
    clear = render_crop(route, poses, get_condition("clear"), spec.crop)
    fog = render_crop(route, poses, get_condition("fog"), spec.crop)
    assert np.array_equal(seen[0], (1 - 0.41) * clear + 0.41 * fog)
    assert all(np.all(lap.s == 0.41) for lap in res.laps) and len(seen) == 2
    assert all(lap.steps == 2 and not lap.passed for lap in res.laps)


def test_csv_profile_interpolates_along_station_and_wraps(study, tmp_path):
    built, _ = study
    L = get_route("tiny").length
    path = tmp_path / "p.csv"
    path.write_text("station,s\n10,0.2\n110,0.8\n")
    p = wd.parse_profile_spec(str(path), built)
    assert p.s_at(np.array([10.0, 110.0])).tolist() == [0.2, 0.8]  # exactly at the knots
    assert p.s_at(60.0) == pytest.approx(0.5, abs=1e-15)
    wrap = 0.8 + (0.2 - 0.8) * (L - 110) / (L - 100)  # from 110 round the end of the loop to 10
    assert p.s_at(np.array([0.0, L - 1e-9, L, L + 60])) == pytest.approx([wrap, wrap, wrap, 0.5], abs=1e-9)
    assert p.s_at(L - 40) == pytest.approx(0.8 + (0.2 - 0.8) * (L - 150) / (L - 100), abs=1e-12)
    res = wd.drive_profile(built, STUDENT, "fog", p, max_steps=12)
    for lap in res.laps:
        assert np.array_equal(lap.s, p.s_at(lap.station))
    centre = res.laps[1]  # starts on the centre line at station 0: the wrapped value
    assert centre.station[0] == 0.0 and centre.s[0] == pytest.approx(wrap, abs=1e-12)
    assert len(set(np.round(centre.s, 6))) > 5  # s changes along the lap
    phys = wd.drive_profile(built, STUDENT, "night", p, physical=True, max_steps=6)  # a strength per lap
    for lap in phys.laps:
        assert np.array_equal(lap.s, p.s_at(lap.station)) and lap.steps == 6
    assert phys.laps[0].s[1] != phys.laps[1].s[1]
    one = tmp_path / "one.csv"
    one.write_text("station,s\n200,0.3\n")
    assert wd.parse_profile_spec(str(one), built).s_at(np.array([0.0, 200.0, 360.0])).tolist() == [0.3] * 3


@pytest.fixture(scope="module")
def result_json(study):
    """A real certify result on the study's captures (small: two classes, two pieces)."""
    from sensopt.certification.run import certify_study
    from sensopt.core.provenance import file_sha256

    built, root = study
    caps = built.captures()
    inputs = {"captures": {"path": str(built.captures_path), "sha256": caps.sha256},
              "model": {"sha256": file_sha256(built.model_path)}}
    opts = CertifyOptions(pieces=2, profiles="square,triangle", window="off",
                          max_pieces=4 * caps.P, time_limit=20)
    payload = certify_study(built.network(STUDENT), caps, opts, conditions=["fog"], inputs=inputs)
    out = root / "result.json"
    write_json(out, payload)
    return out, payload


def test_witness_profile_hits_the_witness_at_the_captured_stations(study, result_json):
    built, _ = study
    path, payload = result_json
    case = next(c for c in payload["cases"] if c["condition"] == "fog")
    station = built.captures().station
    for cls in ("square", "triangle"):
        k = case["classes"][cls]
        lo, hi = k["exhibited"]
        worst = k["witness_hi"] if abs(hi) >= abs(lo) else k["witness_lo"]
        p = wd.parse_profile_spec(f"{path}:{STUDENT}/fog:{cls}", built)
        assert p.s_at(station).tolist() == worst
        for side in ("lo", "hi"):
            q = wd.parse_profile_spec(f"{path}:{STUDENT}/fog:{cls}:{side}", built)
            assert q.s_at(station).tolist() == k[f"witness_{side}"]
            assert q.source["side"] == side
    # between two captured poses: linear in station
    p = wd.parse_profile_spec(f"{path}:{STUDENT}/fog:triangle:hi", built)
    w = case["classes"]["triangle"]["witness_hi"]
    mid = 0.25 * station[2] + 0.75 * station[3]
    assert p.s_at(mid) == pytest.approx(0.25 * w[2] + 0.75 * w[3], abs=1e-12)


def test_cli_drives_a_witness_and_writes_a_sealed_record(study, result_json, tmp_path, capsys, monkeypatch):
    built, root = study
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    path, _ = result_json
    out = tmp_path / "run.json"
    spec = f"{path}:{STUDENT}/fog:triangle"
    assert main(["world", "drive", str(built.config.path), "--student", STUDENT, "--condition", "fog",
                 "--profile", spec, "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "worst |CTE| after 1 s" in text and "lap" in text and f"wrote {out}" in text
    rec = read_json(out)  # verifies its seal
    d, prov = rec["drive"], rec["provenance"]
    assert d["student"] == STUDENT and d["condition"] == "fog" and not d["physical"]
    assert len(d["laps"]) == built.config.spec.laps
    for lap in d["laps"]:
        assert len(lap["cte_m"]) == len(lap["s"]) == lap["steps"] + 1
        assert {"passed", "worst_cte_m", "worst_cte_after_1s_m", "fail_step"} <= set(lap)
    files = built.manifest["files"]
    assert prov["inputs"]["student"]["sha256"] == files[f"{STUDENT}.pt"]
    assert prov["inputs"]["captures"]["sha256"] == files["captures.npz"] == built.captures().sha256
    assert prov["inputs"]["study"]["digest"] == built.manifest["digest"]
    from sensopt.core.provenance import file_sha256

    assert prov["inputs"]["result"]["sha256"] == file_sha256(path)
    p = prov["parameters"]
    assert p["profile"] == spec and p["condition"] == "fog" and p["physical"] is False
    assert p["loop"] == built.config.spec.loop.as_dict() and p["laps"] == 2
    assert p["budget_m"] == cte_budget(params=built.config.spec.params)


def test_worst_cte_after_1s_leaves_out_the_first_second():
    cte = np.array([0.6, -0.5, 0.4, 0.3, 0.2, -0.12, 0.1, 0.05, 0.9, 0.95])
    assert wd.worst_cte_after(cte, None, 0.2) == 0.95  # ticks 0..4 (the first 1 / dt) left out
    assert wd.worst_cte_after(cte[:8], None, 0.2) == 0.12
    assert wd.worst_cte_after(cte, 8, 0.2) == 0.9  # up to the failing tick, like worst_cte
    assert wd.worst_cte_after(cte, 3, 0.2) is None  # failed within the first second
    assert wd.worst_cte_after(cte[:8], None, 0.5) == 0.4  # 2 Hz: two ticks left out


def test_drive_reports_worst_cte_after_1s(study, reference):
    built, _ = study
    res = wd.drive_profile(built, STUDENT, "fog", "0")
    assert res.dt_s == 0.2
    for lap in res.laps:
        end = lap.fail_step if lap.fail_step is not None else lap.steps
        assert lap.skip == 5
        assert lap.worst_cte_after_1s_m == np.abs(lap.cte[5: end + 1]).max()
    start = res.laps[0]  # the -0.15 m lap: its start offset is left out
    assert abs(start.cte[0]) == pytest.approx(0.15)


def _edit(path, tmp_path, fn, name="edited.json"):
    d = json.loads(path.read_text())
    fn(d)
    out = tmp_path / name
    out.write_text(json.dumps(d))
    return out


def _resealed(path, tmp_path, fn, name):
    d = read_json(path)
    d.pop("integrity")
    fn(d)
    out = tmp_path / name
    write_json(out, d)
    return out


def test_every_bad_profile_spec_is_one_line(study, result_json, tmp_path):
    built, _ = study
    path, _ = result_json

    def bad(spec, needle, **kw):
        one_line_error(needle, wd.parse_profile_spec, spec, built, **kw)

    bad("1.5", "outside [0, 1]")
    bad("-0.1", "outside [0, 1]")
    bad("nan", "NaN")
    bad("inf", "outside [0, 1]")
    bad("", "a number in [0, 1]")
    bad("wobbly", "not a number")
    bad(str(tmp_path / "missing.csv"), "no such file")
    bad(f"{tmp_path / 'missing.json'}:{STUDENT}/fog:square", "no such result file")
    cases = {
        "empty.csv": ("", "empty CSV"),
        "blank.csv": ("\n\n", "empty CSV"),
        "header.csv": ("station,s\n", "no rows"),
        "noheader.csv": ("10,0.2\n20,0.3\n", "header must be 'station,s'"),
        "text.csv": ("station,s\n10,abc\n", "not numeric"),
        "unsorted.csv": ("station,s\n10,0.2\n5,0.3\n", "strictly increasing"),
        "repeated.csv": ("station,s\n10,0.2\n10,0.3\n", "strictly increasing"),
        "high.csv": ("station,s\n10,1.2\n", "outside [0, 1]"),
        "nan.csv": ("station,s\n10,nan\n", "NaN"),
        "fields.csv": ("station,s\n10,0.2,3\n", "two fields"),
        "long.csv": ("station,s\n0,0.2\n400,0.3\n", "route length"),
    }
    for name, (text, needle) in cases.items():
        f = tmp_path / name
        f.write_text(text)
        bad(str(f), needle)
    bad(str(path), "needs its case and class")
    bad(f"{path}:nobody/fog:square", "no case 'nobody/fog'")
    bad(f"{path}:{STUDENT}/fog:segments:3", "no class 'segments:3'")
    bad(f"{path}:{STUDENT}/fog:square:mid", "unknown side 'mid'")
    bad(f"{path}:{STUDENT}/fog", "RESULT.json:MODEL/CONDITION:CLASS")
    # an edited result is refused unless trusted
    edited = _edit(path, tmp_path, lambda d: d["cases"][0]["classes"]["square"].update(description="edited by hand"))
    bad(f"{edited}:{STUDENT}/fog:square", "--trust-edited")
    assert wd.parse_profile_spec(f"{edited}:{STUDENT}/fog:square", built, trust_edited=True).kind == "witness"
    # another study's captures: fewer poses, or another captures digest
    def fewer(d):
        for k in d["cases"][0]["classes"].values():
            k["witness_lo"], k["witness_hi"] = k["witness_lo"][:-1], k["witness_hi"][:-1]
        d["cases"][0]["poses"] -= 1

    bad(f"{_resealed(path, tmp_path, fewer, 'fewer.json')}:{STUDENT}/fog:square", "poses")
    other = _resealed(path, tmp_path, lambda d: d["provenance"]["inputs"]["captures"].update(sha256="0" * 64),
                      "other.json")
    bad(f"{other}:{STUDENT}/fog:square", "other captures")
    outside = _resealed(path, tmp_path, lambda d: d["cases"][0]["classes"]["square"].update(
        witness_hi=[1.5] * len(d["cases"][0]["classes"]["square"]["witness_hi"]),
        exhibited=[0.0, 1.0]), "outside.json")
    bad(f"{outside}:{STUDENT}/fog:square", "outside [0, 1]")
    nocases = tmp_path / "nocases.json"
    write_json(nocases, {"what": "not a result"})
    bad(f"{nocases}:{STUDENT}/fog:square", "no schema_version")


def test_bad_student_condition_and_study_are_one_line(study):
    built, _ = study
    one_line_error("no student 'nobody'", wd.drive_profile, built, "nobody", "fog", "0.5")
    one_line_error("unknown condition 'rain'", wd.drive_profile, built, STUDENT, "rain", "0.5")
    synthetic = type("Built", (), {"config": load_study("synthetic")})()
    one_line_error("not a world study", wd.parse_profile_spec, "0.5", synthetic)
    one_line_error("not a world study", wd.drive_profile, synthetic, STUDENT, "fog", "0.5")


@pytest.mark.parametrize("argv,needle", [
    (["--profile", "2"], "outside [0, 1]"),
    (["--profile", "nope.csv"], "no such file"),
    (["--student", "nobody"], "no student 'nobody'"),
    (["--condition", "rain"], "unknown condition 'rain'"),
])
def test_cli_errors_are_one_line_exit_2(study, capsys, monkeypatch, argv, needle):
    built, root = study
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    args = {"--student": STUDENT, "--condition": "fog", "--profile": "0.5"}
    args.update(dict(zip(argv[::2], argv[1::2])))
    cmd = ["world", "drive", str(built.config.path)] + [x for kv in args.items() for x in kv] + ["--quiet"]
    assert main(cmd) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sensopt: error:") and "\n" not in err and needle in err


def test_cli_refuses_a_study_that_is_not_a_world_study(capsys):
    assert main(["world", "drive", "synthetic", "--student", "x", "--condition", "fog", "--profile", "0"]) == 2
    assert "not a world study" in capsys.readouterr().err


def test_render_cache_reuses_crops_bit_for_bit(study):
    built, _ = study
    spec = built.config.spec
    route = get_route(spec.route)
    cache = wd.RenderCache(max_bytes=10 * 3 * 21 * 77 * 8)
    poses = start_states(route, LAP_OFFSETS)
    cam = wd.Camera()
    a = cache.crops(route, poses, get_condition("fog"), spec.crop, cam)
    b = cache.crops(route, poses[::-1], get_condition("fog"), spec.crop, cam)
    assert np.array_equal(a[::-1], b) and cache.hits == 3 and cache.misses == 3
    assert np.array_equal(a, render_crop(route, poses, get_condition("fog"), spec.crop))
    cache.crops(route, poses, wd.physical_condition("fog", 0.5), spec.crop, cam)  # another key
    assert cache.misses == 6
    for i in range(12):  # beyond its size: the oldest go
        cache.crops(route, np.array([[poses[0, 0], poses[0, 1], 0.01 * (i + 1)]]), get_condition("clear"), spec.crop, cam)
    assert cache._bytes <= cache.max_bytes
    assert math.isfinite(float(cache._bytes))


# ------------------------------------------------------------------ certify --drive

TIGHT_T_CL = "60"  # a horizon so long that the band (tol ~ 1e-5) holds no real deviation


@pytest.fixture(scope="module")
def tight_result(study):
    from sensopt.certification.run import certify_study
    from sensopt.vehicle.inputs import ToleranceInputs

    built, _ = study
    caps = built.captures()
    opts = CertifyOptions(pieces=2, profiles="square,triangle", window="off", max_pieces=4 * caps.P,
                          time_limit=20, tolerance=ToleranceInputs(t_cl=float(TIGHT_T_CL)))
    return certify_study(built.network(STUDENT), caps, opts, conditions=["fog"],
                         inputs={"captures": {"sha256": caps.sha256}})


def test_confirm_drives_every_witness_of_a_case_that_is_not_certified(study, tight_result, tmp_path, monkeypatch):
    from sensopt.closedloop import confirm as wc
    from sensopt.report.tables import driven_column

    built, _ = study
    payload = tight_result
    cases = json.loads(json.dumps(payload["cases"]))
    fog = next(c for c in cases if c["condition"] == "fog")
    assert fog["verdict"] != "certified"  # the hand-made steerer is not certifiable
    confs = wc.confirm_cases(built, cases, tmp_path / "parts")
    conf = confs[f"{STUDENT}/fog"]
    assert [d.profile_class for d in conf.driven] == ["square", "triangle"]  # circle is the record's lap
    station = built.captures().station
    for d in conf.driven:
        k = fog["classes"][d.profile_class]
        w = k[f"witness_{d.side}"]
        lo, hi = k["exhibited"]
        assert d.side == ("hi" if abs(hi) >= abs(lo) else "lo")
        spec = w[0] if d.profile_class == "square" else wd.witness_profile(built, w, "w")
        again = wd.drive_profile(built, STUDENT, "fog", spec)
        assert (again.passed, again.worst_cte_m) == (d.passed, d.worst_cte_m)
        if d.profile_class == "square":
            assert d.s_star == w[0] and all(v == w[0] for v in w)
        else:
            assert wd.witness_profile(built, w, "w").s_at(station).tolist() == w
    assert conf.condition_passed == built.closed_loop["cases"][f"{STUDENT}/fog"]["passed"]
    assert conf.between_test_cases == (bool(conf.failures) and conf.condition_passed)
    assert conf.record().to_dict() == conf.as_dict()  # the case's driven section
    fog["driven"] = conf.as_dict()  # (confirm_cases changes no case: drive_witnesses attaches it)
    cell = driven_column(fog)
    assert cell.startswith("confirmed by driving" if conf.failures else "drives clean")
    # resumed: every drive is read back from the parts folder, none is driven again
    monkeypatch.setattr(wc, "drive_profile", lambda *a, **k: pytest.fail("drove again"))
    assert wc.confirm_cases(built, json.loads(json.dumps(payload["cases"])), tmp_path / "parts")[
        f"{STUDENT}/fog"] == conf


def test_confirmation_words_and_the_failure_between_test_cases():
    from sensopt.closedloop.confirm import Confirmation, DrivenWitness

    fail = DrivenWitness("square", "hi", 0.6, 0.6, 0.6, False, 0.9, 0.9)
    clean = DrivenWitness("triangle", "hi", 0.0, 1.0, None, True, 0.2, 0.1)
    assert Confirmation("m", "fog", "violated", True, (clean, fail)).summary == \
        "confirmed by driving square at s* = 0.60"
    assert Confirmation("m", "fog", "violated", True, (clean, fail)).between_test_cases
    assert not Confirmation("m", "fog", "violated", False, (fail,)).between_test_cases  # s = 1 fails too
    assert Confirmation("m", "fog", "inconclusive", True, (clean,)).summary == "drives clean"
    assert Confirmation("m", "fog", "certified", True, (clean,)).summary == "drives clean"
    assert Confirmation("m", "fog", "certified", True, (fail,)).summary == \
        "but square at s* = 0.60 leaves the lane"
    assert not Confirmation("m", "fog", "inconclusive", True, (clean,)).between_test_cases
    assert DrivenWitness("rate:0.1", "lo", 0, 1, None, False, 1, 1).label() == "rate:0.1 witness"


def test_a_witness_within_the_reproducibility_margin_neither_confirms_nor_drives_clean():
    """A driven witness whose worst |CTE| is within the reproducibility margin of the budget
    is no failure (no 'confirmed', no failure between the test cases) and no clean drive."""
    from sensopt.sim.laps import WITHIN_MARGIN
    from sensopt.closedloop.confirm import Confirmation, DrivenWitness

    edge = DrivenWitness("square", "hi", 0.6, 0.6, 0.6, False, 0.668, 0.668, WITHIN_MARGIN)
    clean = DrivenWitness("triangle", "hi", 0.0, 1.0, None, True, 0.2, 0.1, "pass")
    conf = Confirmation("m", "fog", "violated", True, (clean, edge))
    assert conf.failures == [] and not conf.between_test_cases
    assert conf.summary == "square at s* = 0.60 ends within the reproducibility margin of the lane edge"
    assert conf.as_dict()["driven"][1]["verdict"] == WITHIN_MARGIN
    assert DrivenWitness("square", "hi", 0.6, 0.6, 0.6, False, 0.9, 0.9).outcome == "fail"  # an old record


def test_a_drive_reports_each_laps_verdict_and_margin(study):
    built, _ = study
    res = wd.drive_profile(built, STUDENT, "fog", "0.5", max_steps=3)
    assert res.verdict == "unfinished"  # three ticks in the lane
    for lap in res.laps:
        assert lap.margin_m == cte_budget(params=built.config.spec.params) - np.max(np.abs(lap.cte))
        assert lap.as_dict()["verdict"] == lap.verdict and lap.as_dict()["margin_m"] == lap.margin_m
    table = wd.format_drive(res)
    assert "margin" in table and "reproducibility margin" in table
    assert all(f"{lap.margin_m:+.6f} m" in table for lap in res.laps)


def test_certify_drive_puts_the_driven_witnesses_beside_the_certificate(study, tmp_path, capsys, monkeypatch):
    built, root = study
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    out = tmp_path / "r.json"
    argv = ["certify", "--model", str(built.model_path), "--arch", ARCH, "--captures",
            str(built.captures_path), "--conditions", "fog", "--pieces", "2", "--profiles",
            "square,triangle", "--t-cl", TIGHT_T_CL, "--drive", str(built.config.path), "--out", str(out),
            "--quiet", "--fail-on", "never"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "driven witnesses" in text and "closed loop" in text
    rec = read_json(out)
    fog = next(c for c in rec["cases"] if c["condition"] == "fog")
    assert fog["driven"]["summary"] in text
    assert {d["class"] for d in fog["driven"]["driven"]} == {"square", "triangle"}
    assert not (tmp_path / "r.json.drive.parts").exists()  # finished: the parts are gone
    # a model that is not the study's student, or other captures: one line, exit 2
    other = tmp_path / "other.pt"
    sd = torch.load(built.model_path, weights_only=True)
    sd = {k: v + 0.01 for k, v in sd.items()}
    torch.save(sd, other)
    bad = list(argv)
    bad[bad.index("--model") + 1] = str(other)
    assert main(bad) == 2
    assert "none of the study's students" in capsys.readouterr().err


def test_a_profile_on_a_tour_wraps_each_loop_on_its_own_knots():
    L1, L2 = 100.0, 60.0
    p = wd.Profile("t", "witness", stations=(10.0, 50.0, 110.0, 140.0), values=(0.2, 0.6, 1.0, 0.0),
                   length=L1 + L2, loops=(L1, L2))
    assert p.s_at(np.array([10.0, 50.0, 110.0, 140.0])).tolist() == [0.2, 0.6, 1.0, 0.0]
    assert p.s_at(30.0) == pytest.approx(0.4)
    # the first loop wraps from 50 round its end (100) to 10: never into the second loop's knots
    assert p.s_at(np.array([75.0, 0.0])) == pytest.approx([0.6 - 0.4 * 25 / 60, 0.6 - 0.4 * 50 / 60])
    # the second loop, [100, 160): 140 -> round its end -> 110 (= 170 one loop on)
    assert p.s_at(np.array([155.0, 100.0])) == pytest.approx([0.5, 2 / 3])
    assert p.s_at(125.0) == pytest.approx(0.5)
    with pytest.raises(wd.DriveError, match="no knot on the tour's loop"):
        wd.Profile("t", "witness", stations=(10.0,), values=(0.5,), length=L1 + L2, loops=(L1, L2))
    with pytest.raises(wd.DriveError, match="do not sum"):
        wd.Profile("t", "witness", stations=(10.0, 120.0), values=(0.5, 0.5), length=L1 + L2, loops=(L1, 50.0))


def test_the_api_drives_a_profile_and_confirms_a_certificate(study, tight_result, tmp_path):
    """sensopt.drive and sensopt.confirm: the closed loop's workflows as verbs, typed results."""
    import sensopt

    built, _ = study
    lap = sensopt.drive(built, STUDENT, "fog", "0.5")
    assert lap.as_dict() | {"seconds": 0, "renders": {}} == \
        wd.drive_profile(built, STUDENT, "fog", "0.5").as_dict() | {"seconds": 0, "renders": {}}
    result = sensopt.read_result(write_json(tmp_path / "r.json", tight_result))
    confirmed = sensopt.confirm(result, built, parts=tmp_path / "parts")
    fog = confirmed.case(f"{STUDENT}/fog")
    assert result.case(f"{STUDENT}/fog").driven is None  # the certificate read is not changed
    assert fog.closed_loop.to_dict() == {k: v for k, v in built.closed_loop["cases"][f"{STUDENT}/fog"].items()
                                         if k != "traces"}
    assert [d.profile_class for d in fog.driven.driven] == ["square", "triangle"] and confirmed.study == built.config.name
    assert sorted(p.name[:6] for p in (tmp_path / "parts").iterdir()) == ["drive-", "drive-"]
