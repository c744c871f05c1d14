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
from sensopt.vehicle.presets import PRESETS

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
    assert len(rec["columns"]) == 1 and not any(any(c["changed"]) for c in rec["cases"])
    assert "no alternative given" in same and "--vs" in same
    # the old single-change form is one alternative against the result's inputs
    rc, text, err = run(["whatif", str(table), "--speed", "12", "--out", str(tmp_path / "fast.json")], capsys)
    assert rc == 0, err
    rec = json.loads((tmp_path / "fast.json").read_text())["whatif"]
    changed = {c["name"] for c in rec["cases"] if c["changed"][1]}
    assert changed == {"close"}  # tol falls as 1/v^2: 0.555 tol at 12 m/s, "safe" needs 0.5
    assert rec["changes"] == {"speed=12": ["close"]} and "read as --vs speed=12" in text


def test_whatif_compares_a_baseline_with_alternatives_side_by_side(table, tmp_path, capsys):
    """Two vehicles and a speed in one command: each column's tol, its change from the
    baseline and every case's verdict under it (a preset no longer replaces the nominal)."""
    out = tmp_path / "w.json"
    rc, text, err = run(["whatif", str(table), "--baseline", "tesla_model3", "--vs", "delivery_van",
                         "--vs", "speed=25mph", "--out", str(out)], capsys)
    assert rc == 0, err
    rec = json.loads(out.read_text())
    cols = rec["whatif"]["columns"]
    assert [c["label"] for c in cols] == ["tesla_model3", "delivery_van", "speed=25mph"]
    van = linear_tolerance(PRESETS["delivery_van"].inputs())
    fast = linear_tolerance(PRESETS["tesla_model_3"].inputs(speed=25 * 0.44704))
    assert cols[0]["tol"] == pytest.approx(TOL) and cols[1]["tol"] == pytest.approx(van)
    assert cols[2]["tol"] == pytest.approx(fast) and cols[2]["changed"] == {"speed": [8.9408, 25 * 0.44704]}
    assert cols[1]["changed"]["wheelbase"] == [3.005, 3.3]
    rows = {c["name"]: c for c in rec["whatif"]["cases"]}
    # "close" (0.9 tol) certifies on the van (tol 1.48x) and not at 25 mph (0.64x); no witness: never violated
    assert rows["close"]["verdicts"] == ["certified", "certified", "inconclusive"]
    assert rows["close"]["changed"] == [False, False, True]
    assert rows["bad"]["verdicts"] == ["inconclusive", "inconclusive", "inconclusive"]
    # tol ~ 1/v^2 and ~ 1/T^2: each column's highest certified speed and longest certified T_cl
    assert rows["close"]["max_speed"][1] == pytest.approx(8.9408 * (van / (0.9 * TOL)) ** 0.5, rel=1e-9)
    assert rows["close"]["max_tcl"][2] == pytest.approx(1.85 * (fast / (0.9 * TOL)) ** 0.5, rel=1e-9)
    assert rec["whatif"]["changes"] == {"delivery_van": [], "speed=25mph": ["close"]}
    assert f"tol {van:.6g} (+{van - TOL:.6g}" in text and "11.18 m/s = 25 mph" in text
    flat = " ".join(text.split())  # the notes are wrapped
    for words in ("baseline", "bound", "witness", "steering units", "certified while tol >= bound",
                  "violated while tol < witness", "verdict differs from the baseline's"):
        assert words in flat
    assert rec["provenance"]["parameters"]["alternatives"] == ["delivery_van", "speed=25mph"]


def test_whatif_vehicle_alone_is_an_alternative_not_a_new_nominal(table, tmp_path, capsys):
    """The issue's symptom: --vehicle delivery_van printed 'what if nothing: tol 0.022715 ->
    0.022715' (the preset replaced the nominal). Now it is compared with the result's inputs."""
    rc, text, err = run(["whatif", str(table), "--vehicle", "delivery_van", "--out", str(tmp_path / "v.json")],
                        capsys)
    assert rc == 0, err
    cols = json.loads((tmp_path / "v.json").read_text())["whatif"]["columns"]
    assert cols[0]["tol"] == pytest.approx(TOL) and cols[0]["inputs"]["wheelbase"] == 3.005
    assert cols[1]["tol"] == pytest.approx(linear_tolerance(PRESETS["delivery_van"].inputs()))
    assert "what if nothing" not in text and "read as --vs vehicle=delivery_van" in " ".join(text.split())


def test_whatif_verdicts_flip_at_the_bound_and_at_the_witness(tmp_path, capsys):
    """A verdict flips where tol crosses the certified bound (certified <-> not) or the
    exhibited witness value (violated <-> not): T_cl chosen around both thresholds."""
    p = tmp_path / "w.csv"
    p.write_text(f"case,lo,hi,exh_lo,exh_hi\nc,{-0.5 * TOL},{0.8 * TOL},{-0.2 * TOL},{0.6 * TOL}\n")
    t = [1.85 / (r ** 0.5) for r in (0.81, 0.79, 0.61, 0.59)]  # tol = r TOL: just above/below each threshold
    rc, text, err = run(["whatif", str(p), *[f"--vs=t_cl={x!r}" for x in t], "--out", str(tmp_path / "f.json")],
                        capsys)
    assert rc == 0, err
    row = json.loads((tmp_path / "f.json").read_text())["whatif"]["cases"][0]
    assert row["verdicts"] == ["certified", "certified", "inconclusive", "inconclusive", "violated"]
    assert row["bound"] == pytest.approx(0.8 * TOL) and row["witness"] == pytest.approx(0.6 * TOL)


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
    # --no-limits: the dynamic model's scans take seconds a column (test_window_under_every_model scans it)
    rc, text, err = run(["whatif", str(p), "--vehicle", "suv", "--tolerance-model", "dynamic", "--no-limits"], capsys)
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


def test_whatif_says_the_cte_criterion_is_not_rederived(tmp_path, capsys):
    """A result with the CTE criterion: its verdicts are of the study's own vehicle and
    speed, and whatif moves only tol, so it says it leaves them (nothing dropped silently)."""
    cte = {"verdict": "certified", "budget_m": 0.668, "certified_worst_cte_m": 0.4, "margin_m": 0.268,
           "driven_leaves_lane": False,
           "classes": {"triangle": {"certified_worst_cte_m": 0.4, "exhibited_worst_cte_m": 0.3}}}
    result = stamp({"tol": TOL, "provenance": {"parameters": {"tolerance_inputs": {
        "wheelbase": 3.005, "vehicle_width": 2.164, "lane_width": 3.5, "speed": 8.9408,
        "t_cl": 1.85, "delta_max_deg": 70.0}}},
        "cases": [{"model": "m", "condition": "fog", "vacuous": False, "verdict": "certified", "tol": TOL, "cte": cte,
                   "classes": {"triangle": {"certified": [-0.5 * TOL, 0.5 * TOL],
                                            "exhibited": [-0.4 * TOL, 0.4 * TOL], "verdict": "certified"}}}]})
    p = tmp_path / "r.json"
    write_json(p, result)
    rc, text, err = run(["whatif", str(p), "--vs", "delivery_van", "--no-limits"], capsys)
    assert rc == 0, err
    assert "CTE criterion (certified on the validated model" in " ".join(text.split())


@pytest.mark.parametrize("extra, needle", [
    (("--speed", "-3"), "speed"),
    (("--lane-width", "2.0"), "lane_width"),
    (("--t-cl", "0"), "t_cl"),
    (("--vehicle", "tractor"), "tractor"),
    (("--tolerance-model", "quantum"), "quantum"),
    (("--vs", "tractor"), "unknown vehicle 'tractor'"),
    (("--vs", "speed=fast"), "speed='fast' is not a number"),
    (("--vs", "gearbox=5"), "unknown parameter 'gearbox'"),
    (("--vs", "suv,compact_car"), "names two vehicles"),
    (("--vs", "speed=10,speed=12"), "speed is given twice"),
    (("--vs", "lane_width=7ft"), "lane_width"),
    (("--baseline", "suv", "--speed", "12"), "--vs speed=12"),
    (("--vs", "suv", "--vs", "suv"), "given twice"),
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
