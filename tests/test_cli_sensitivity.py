"""sensopt window / sweep / whatif from the command line, on a CSV of bounds and on a
sensopt result file."""
from __future__ import annotations

import json

import numpy as np
import pytest

from sensopt import cli
from sensopt.report.tables import write_json
from sensopt.results.records import stamp
from sensopt.vehicle.inputs import linear_tolerance

TOL = linear_tolerance()
CSV = f"""case,lo,hi,truth
safe,{-0.2 * TOL},{0.5 * TOL},pass
close,{-0.9 * TOL},{0.3 * TOL},pass
bad,{-3.0 * TOL},{1.0 * TOL},fail
"""


@pytest.fixture
def table(tmp_path):
    p = tmp_path / "bounds.csv"
    p.write_text(CSV)
    return p


def run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def test_window_on_a_csv_matches_the_closed_form(table, tmp_path, capsys):
    out = tmp_path / "w.json"
    rc, text, err = run(["window", str(table), "--tolerance-models", "linear", "--out", str(out)], capsys)
    assert rc == 0, err
    rec = json.loads(out.read_text())
    w = rec["windows"]["linear"]
    # tol ~ 1/T^2: "close" (m = 0.9 tol) stops being certified at T = 1.85 / sqrt(0.9);
    # "bad" is never violated (no witnesses in a CSV), it only must not certify: T > 1.85/sqrt(3)
    assert w["hi"] == pytest.approx(1.85 / np.sqrt(0.9), rel=1e-9)
    assert w["lo"] == pytest.approx(1.85 / np.sqrt(3.0), rel=1e-9)
    assert rec["provenance"]["inputs"]["cases"]["sha256"]
    assert rec["provenance"]["parameters"]["tolerance_inputs"]["t_cl"] == 1.85
    assert "T_cl window" in text


def test_window_under_every_model(table, capsys):
    rc, text, err = run(["window", str(table)], capsys)
    assert rc == 0, err
    for model in ("linear", "kinematic", "dynamic"):
        assert f"model {model}" in text


def test_sweep_writes_csv_json_and_figure(table, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    args = ["sweep", str(table), "--grid", "t_cl=1:3:5", "--grid", "speed=5,8.9408,15",
            "--csv", str(tmp_path / "s.csv"), "--plot", str(tmp_path / "s.png"),
            "--out", str(tmp_path / "s.json")]
    rc, text, err = run(args, capsys)
    assert rc == 0, err
    rows = (tmp_path / "s.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 5 * 3
    assert (tmp_path / "s.png").stat().st_size > 1000
    assert json.loads((tmp_path / "s.json").read_text())["provenance"]["parameters"]["grids"]["t_cl"][0] == 1.0


def test_whatif_marks_changes_and_unchanged_inputs_change_nothing(table, tmp_path, capsys):
    rc, same, err = run(["whatif", str(table), "--out", str(tmp_path / "same.json")], capsys)
    assert rc == 0, err
    rec = json.loads((tmp_path / "same.json").read_text())["whatif"]
    assert not any(c["changed"] for c in rec["cases"])
    rc, text, err = run(["whatif", str(table), "--speed", "12", "--out", str(tmp_path / "fast.json")], capsys)
    assert rc == 0, err
    rec = json.loads((tmp_path / "fast.json").read_text())["whatif"]
    changed = {c["name"] for c in rec["cases"] if c["changed"]}
    assert changed == {"close"}  # tol falls as 1/v^2: 0.555 tol at 12 m/s, "safe" needs 0.5


def test_whatif_reads_a_result_file(tmp_path, capsys):
    result = stamp({"tol": TOL, "provenance": {"parameters": {"tolerance_inputs": {
        "wheelbase": 3.005, "vehicle_width": 2.164, "lane_width": 3.5, "speed": 8.9408,
        "t_cl": 1.85, "delta_max_deg": 70.0}}},
        "cases": [{"model": "m", "condition": "fog", "vacuous": False, "closed_loop": {"passed": True},
                   "verdict": "certified", "tol": TOL,
                   "classes": {"triangle": {"certified": [-0.5 * TOL, 0.5 * TOL],
                                            "exhibited": [-0.4 * TOL, 0.4 * TOL], "verdict": "certified"}}}]})
    p = tmp_path / "r.json"
    write_json(p, result)
    rc, text, err = run(["whatif", str(p), "--vehicle", "suv", "--tolerance-model", "dynamic"], capsys)
    assert rc == 0, err
    assert "m/fog" in text
    # a result edited after it was written, or never sealed, is refused unless trusted
    edited = json.loads(p.read_text())
    edited["cases"][0]["classes"]["triangle"]["certified"] = [-0.45 * TOL, 0.45 * TOL]
    for text_ in (json.dumps(edited), json.dumps(result)):
        p.write_text(text_)
        rc, _, err = run(["whatif", str(p)], capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1, err
        assert "digest" in err and "--trust-edited" in err, err
        rc, _, err = run(["whatif", str(p), "--trust-edited"], capsys)
        assert rc == 0, err


@pytest.mark.parametrize("extra, needle", [
    (("--speed", "-3"), "speed"),
    (("--lane-width", "2.0"), "lane_width"),
    (("--t-cl", "0"), "t_cl"),
    (("--vehicle", "tractor"), "tractor"),
    (("--tolerance-model", "quantum"), "quantum"),
])
def test_bad_parameters_get_one_line_errors(table, capsys, extra, needle):
    rc, out, err = run(["whatif", str(table), *extra], capsys)
    assert rc == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], err


def test_bad_grid_and_missing_source(table, capsys):
    rc, _, err = run(["sweep", str(table), "--grid", "t_cl=1:2"], capsys)
    assert rc == 2 and "--grid" in err
    rc, _, err = run(["window", "no-such-thing"], capsys)
    assert rc == 2 and "neither a file nor a study" in err


def test_world_calibrate_on_the_shipped_highway(tmp_path, capsys):
    out = tmp_path / "cal.json"
    rc, text, err = run(["world", "calibrate", "highway", "--precision", "0.05", "--quiet",
                         "--out", str(out)], capsys)
    assert rc == 0, err
    rec = json.loads(out.read_text())
    expert = rec["calibration"]["policies"]["expert"]
    for sign in ("+", "-"):
        r = expert["signs"][sign]
        assert r["status"] == "found" and 0 < r["b_crit"] < 1
        lin = r["t_cl"]["linear"]["t_cl_s"]
        # the linear model's closed form: T = sqrt(2 L B / (v^2 delta_max b))
        assert lin == pytest.approx(np.sqrt(2 * 3.005 * 0.668 / (8.9408**2 * np.radians(70) * r["b_crit"])), rel=1e-3)
    assert "implied T_cl" in text
    rc, _, err = run(["world", "calibrate", "highway", "--which", "nobody", "--quiet"], capsys)
    assert rc == 2 and "nobody" in err


def test_sweep_plot_along_one_grid_parameter(table, tmp_path, capsys):
    """issue 24: one grid parameter ran the whole sweep, then the figure failed."""
    pytest.importorskip("matplotlib")
    rc, text, err = run(["sweep", str(table), "--grid", "t_cl=1:3:5", "--plot", str(tmp_path / "one.png")], capsys)
    assert rc == 0, err
    assert (tmp_path / "one.png").stat().st_size > 1000


@pytest.mark.parametrize("grid, plot, needle", [
    (["--grid", "speed=5"], "s.png", "--plot: the figure needs a grid parameter with at least two values"),
    (["--grid", "speed=5,9"], "s.nosuchformat", "cannot write .nosuchformat files"),
])
def test_sweep_plot_that_cannot_be_drawn_is_refused_before_any_work(tmp_path, capsys, grid, plot, needle):
    """The refusal comes before the source is read: a source that does not exist is not
    what the error names."""
    pytest.importorskip("matplotlib")
    rc, text, err = run(["sweep", str(tmp_path / "absent.json"), *grid, "--plot", str(tmp_path / plot),
                         "--csv", str(tmp_path / "s.csv")], capsys)
    assert rc == 2 and text == "" and needle in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "s.csv").exists()
