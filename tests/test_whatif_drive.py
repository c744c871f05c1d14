"""``sensopt whatif --drive``: the laps of a world study's student driven again on each
column's vehicle and at its speed, on the tiny world study with the handmade student
(tests/test_world_drive.py)."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from helpers import build_tiny_study
from sensopt.cli import main
from sensopt.closedloop import drive as wd
from sensopt.closedloop.redrive import world_setup
from sensopt.core.storage import read_json, write_json
from sensopt.sim.plant import LoopSpec, Plant
from sensopt.sim.vehicle import VehicleParams
from sensopt.vehicle.inputs import ToleranceInputs
from sensopt.vehicle.presets import PRESETS
from test_world_drive import STUDENT, TOML, handmade_student


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny study and a certificate of its student in fog (as test_world_drive's)."""
    from sensopt.certification.options import CertifyOptions
    from sensopt.certification.run import certify_study
    from sensopt.core.provenance import file_sha256

    root = tmp_path_factory.mktemp("whatif")
    _, built = build_tiny_study(root, "tinywhatif", TOML.replace("laps = 2", "laps = 1")
                                .replace('name = "tinydrive"', 'name = "tinywhatif"'), train=handmade_student)
    caps = built.captures()
    inputs = {"captures": {"path": str(built.captures_path), "sha256": caps.sha256},
              "model": {"sha256": file_sha256(built.model_path)}}
    opts = CertifyOptions(pieces=2, profiles="square,triangle", window="off", max_pieces=4 * caps.P, time_limit=20)
    out = root / "result.json"
    write_json(out, certify_study(built.network(STUDENT), caps, opts, conditions=["fog"], inputs=inputs))
    return built, root, out


def test_whatif_drive_redrives_each_column_and_says_whether_the_lap_holds(tiny, tmp_path, capsys, monkeypatch):
    built, root, result = tiny
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    out = tmp_path / "w.json"
    rc = main(["whatif", str(result), "--drive", "--study", str(built.config.path), "--quiet",
               "--vs", "speed=30mph", "--vs", "delivery_van", "--vs", "lane_width=3.2",
               "--out", str(out)])
    text, err = capsys.readouterr()
    assert rc == 0, err
    assert "driven:" in text and "worst |CTE| / lane budget, m" in text and "not a proof" in text
    assert "C not driven: lane width 3.2 m" in text
    assert "tol (steering units)" in text
    rec = read_json(out)
    per = rec["driven"][f"{STUDENT}/fog"]
    base, fast, van, lane = (per[c["label"]] for c in rec["whatif"]["columns"])
    # the baseline at the recorded inputs is the study's own lap at s = 1, bit for bit
    own = wd.drive_profile(built, STUDENT, "fog", "1")
    assert base["worst_cte_m"] == own.worst_cte_m and base["verdict"] == own.verdict
    assert [lap["steps"] for lap in base["laps"]] == [lap.steps for lap in own.laps]
    # another speed is another lap; the van's budget is its own (lane - width) / 2
    assert fast["speed_m_s"] == pytest.approx(30 * 0.44704) and fast["worst_cte_m"] != base["worst_cte_m"]
    assert [lap["steps"] for lap in fast["laps"]] != [lap["steps"] for lap in base["laps"]]
    assert van["budget_m"] == pytest.approx((3.5 - PRESETS["delivery_van"].vehicle_width) / 2)
    assert van["vehicle"]["wheelbase"] == PRESETS["delivery_van"].wheelbase
    assert van["budget_m"] < base["budget_m"] == pytest.approx((3.5 - 2.164) / 2)
    assert "lane width 3.2 m" in lane["not_driven"]
    for d in (base, fast, van):
        assert d["verdict"] in ("pass", "fail", "unfinished", "within reproducibility margin")
        assert d["margin_m"] == min(lap["margin_m"] for lap in d["laps"])
    prov = rec["provenance"]
    assert prov["inputs"]["study"]["students"][STUDENT] == built.manifest["files"][f"{STUDENT}.pt"]
    assert prov["parameters"]["alternatives"] == ["speed=30mph", "delivery_van", "lane_width=3.2"]


def test_whatif_drive_the_witness_of_the_class(tiny, tmp_path, capsys, monkeypatch):
    """--drive-profile witness drives the case's witness of --profile-class (worse side), as
    world drive --profile RESULT:CASE:CLASS does."""
    built, root, result = tiny
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    out = tmp_path / "w.json"
    rc = main(["whatif", str(result), "--drive", "--study", str(built.config.path), "--quiet",
               "--drive-profile", "witness", "--profile-class", "square", "--out", str(out)])
    text, err = capsys.readouterr()
    assert rc == 0, err
    (d,) = read_json(out)["driven"][f"{STUDENT}/fog"].values()
    own = wd.drive_profile(built, STUDENT, "fog", f"{result}:{STUDENT}/fog:square")
    assert d["worst_cte_m"] == own.worst_cte_m and d["profile"] == own.profile.describe()
    assert "square" in d["profile"] and "no alternative given" in text
    # a rerun takes the kept drive ($SENSOPT_CACHE/whatif) and drives nothing

    def no_drive(*a, **k):
        raise AssertionError("drove again")

    monkeypatch.setattr("sensopt.closedloop.redrive.drive_profile", no_drive)
    again = tmp_path / "again.json"
    assert main(["whatif", str(result), "--drive", "--study", str(built.config.path), "--quiet",
                 "--drive-profile", "witness", "--profile-class", "square", "--out", str(again)]) == 0, \
        capsys.readouterr().err
    assert read_json(again)["driven"] == read_json(out)["driven"]
    assert list((root / "cache" / "whatif").glob("whatif-drive-*.json"))


def test_world_setup_is_the_studys_own_at_its_inputs_and_refuses_what_cannot_be_driven():
    spec = SimpleNamespace(params=LoopSpec().params(VehicleParams()), loop=LoopSpec())  # the dynamic loop
    params, loop = world_setup(spec, ToleranceInputs())
    assert params == spec.params and loop == spec.loop
    assert world_setup(spec, ToleranceInputs(t_cl=2.5)) == (params, loop)  # T_cl is not in the loop
    van = PRESETS["delivery_van"]
    params, loop = world_setup(spec, van.inputs(speed=12.0), "delivery_van")
    assert params.vehicle == van and params.speed == 12.0 and loop.vehicle == "delivery_van"
    Plant(loop, params)  # the dynamics are the van's own: the plant takes them
    with pytest.raises(wd.DriveError, match="wheelbase 3.2 m"):
        world_setup(spec, ToleranceInputs(wheelbase=3.2))
    with pytest.raises(wd.DriveError, match="lane width 3.7 m"):
        world_setup(spec, ToleranceInputs(lane_width=3.7))
    kinematic = SimpleNamespace(params=spec.params, loop=LoopSpec.ideal())
    params, _ = world_setup(kinematic, ToleranceInputs(wheelbase=3.2, delta_max_deg=35.0))
    assert (params.wheelbase, params.delta_max_deg) == (3.2, 35.0)


@pytest.mark.parametrize("extra, needle", [
    (["--drive"], "names no world study; pass --study"),
    (["--student", "x"], "--student is for --drive"),
    (["--drive", "--study", "synthetic"], "not a world study"),
    (["--drive", "--drive-profile", "2"], "--drive-profile '2'"),
    (["--drive", "--drive-profile", "witness"], "holds no witness"),
])
def test_whatif_drive_bad_input_is_one_line(tmp_path, capsys, extra, needle):
    p = tmp_path / "b.csv"
    p.write_text("case,lo,hi\nm/fog,-0.001,0.002\n")
    assert main(["whatif", str(p), "--vs", "speed=10", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
