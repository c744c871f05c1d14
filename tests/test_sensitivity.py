"""Sensitivity of the verdicts to the tolerance inputs: flip horizons, the T_cl window,
sweeps and what-ifs, checked against the linear model's closed form (tol ~ 1/T^2, so a
threshold x is crossed at T = T0 sqrt(tol0 / x))."""
from __future__ import annotations

import dataclasses
import json
import math
import sys

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from sensopt.report.tables import write_json
from sensopt.results.records import KIND, SCHEMA_VERSION
from sensopt.sensitivity import (INVALID, T_MAX, CaseBounds, SensitivityError, SweepResult, flip_horizons, plot_sweep, read_cases, sweep, tcl_window, tol_of_tcl, verdict_at, whatif)
from sensopt.vehicle.inputs import ToleranceInputs, linear_tolerance

BASE = ToleranceInputs()
T0 = BASE.t_cl
TOL0 = linear_tolerance(BASE)
LINEAR = tol_of_tcl(BASE, "linear")


def t_at(x: float) -> float:
    """The T_cl at which the linear tolerance equals x."""
    return T0 * math.sqrt(TOL0 / x)


def close(a, b, rel=1e-9):
    return a == b or math.isclose(a, b, rel_tol=rel)


def case(name, m, e=None, truth=None, sign=1):
    """A case with certified threshold m (bounds [-m/3, m] flipped by sign) and exhibited e."""
    lo, hi = (-m / 3, m) if sign > 0 else (-m, m / 3)
    if e is None:
        return CaseBounds(name, lo, hi, None, None, truth)
    el, eh = (-e / 3, e) if sign > 0 else (-e, e / 3)
    return CaseBounds(name, lo, hi, el, eh, truth)


# ------------------------------------------------------------------ verdicts and flip horizons


def test_verdict_rule():
    c = CaseBounds("a", -0.01, 0.02, -0.005, 0.015)
    assert verdict_at(c, 0.02) == "certified"
    assert verdict_at(c, 0.019) == "inconclusive"
    assert verdict_at(c, 0.015) == "inconclusive"
    assert verdict_at(c, 0.0149) == "violated"
    only_cert = CaseBounds("b", -0.01, 0.02)
    assert verdict_at(only_cert, 1e-9) == "inconclusive"  # never violated without witnesses
    assert verdict_at(only_cert, math.inf) == "certified"
    with pytest.raises(SensitivityError):
        verdict_at(c, float("nan"))


def test_flip_horizons_invert_the_linear_tolerance():
    for m, e in [(0.02, 0.015), (0.001, 0.0009), (0.3, 0.1), (TOL0, TOL0 / 2)]:
        h = flip_horizons(case("x", m, e), LINEAR)
        assert close(h.t_cert, t_at(m)) and close(h.t_viol, t_at(e))
        assert close(LINEAR(h.t_cert), m) and close(LINEAR(h.t_viol), e)
        assert h.tol_decreasing
    # the same through the model name
    h = flip_horizons(case("x", 0.02, 0.015), model="linear", inputs=BASE)
    assert close(h.t_cert, t_at(0.02))


def test_flip_horizons_invert_a_fake_model():
    def fake(p: ToleranceInputs) -> float:  # decreasing, not a power law
        return 0.05 / (p.t_cl + 0.3 * p.t_cl ** 3) * (10 / p.speed)

    tol_of = tol_of_tcl(BASE, fake)
    for m, e in [(0.02, 0.01), (0.5, 0.2), (1e-4, 5e-5)]:
        h = flip_horizons(case("x", m, e), tol_of)
        assert close(tol_of(h.t_cert), m, 1e-10) and close(tol_of(h.t_viol), e, 1e-10)
    h = flip_horizons(case("y", 0.02, 0.01), model=fake, inputs=BASE)
    assert close(tol_of(h.t_cert), 0.02, 1e-10)


def test_flip_horizons_at_the_domain_ends():
    h = flip_horizons(CaseBounds("zero", 0.0, 0.0, 0.0, 0.0), LINEAR)
    assert h.t_cert == math.inf and h.t_viol is None  # certified everywhere, never violated
    h = flip_horizons(CaseBounds("bounds only", -0.1, 0.1), LINEAR)
    assert close(h.t_cert, t_at(0.1)) and h.t_viol is None
    tiny = TOL0 * (T0 / 100) ** 2  # crossed at 100 s, beyond the domain
    h = flip_horizons(case("tiny", tiny, tiny / 2), LINEAR)
    assert h.t_cert == math.inf and h.t_viol == math.inf
    huge = TOL0 * (T0 / 1e-4) ** 2  # crossed at 0.1 ms, below the domain
    h = flip_horizons(case("huge", huge, huge), LINEAR)
    assert h.t_cert is None and h.t_viol == 0.0
    # a non-monotone tolerance is flagged
    h = flip_horizons(case("x", 0.01, 0.005), lambda t: 0.02 * (1 + math.sin(t)) / t)
    assert not h.tol_decreasing


# ------------------------------------------------------------------ the T_cl window


def test_window_equals_the_closed_form():
    cases = [
        case("pass-a", 0.5 * TOL0, 0.4 * TOL0, True),   # certified up to T0 sqrt 2
        case("pass-b", 0.3 * TOL0, 0.1 * TOL0, True, sign=-1),
        case("fail-a", 3 * TOL0, 2 * TOL0, False),      # violated beyond T0 / sqrt 2
        case("fail-b", 5 * TOL0, 4 * TOL0, False, sign=-1),
    ]
    w = tcl_window(cases, LINEAR, T0)
    assert w.at_nominal and w.found and not w.mismatches
    assert close(w.lo, T0 / math.sqrt(2)) and close(w.hi, T0 * math.sqrt(2)) and close(w.ratio, 2.0)
    assert w.lo_end.cases == ["fail-a"] and "fail-a stops being violated" in w.lo_end.why[0]
    assert w.hi_end.cases == ["pass-a"] and "pass-a stops being certified" in w.hi_end.why[0]
    assert w.expected == {"pass-a": "certified", "pass-b": "certified", "fail-a": "violated", "fail-b": "violated"}
    assert "pass-a" in w.format()
    # the same through the model name
    w2 = tcl_window(cases, inputs=BASE, model="linear")
    assert close(w2.lo, w.lo) and close(w2.hi, w.hi) and w2.model == "linear"


def test_window_cases_without_truth_keep_their_nominal_verdict():
    cases = [
        case("certified", 0.25 * TOL0, 0.1 * TOL0),      # certified below 2 T0
        case("inconclusive", 1.5 * TOL0, 0.6 * TOL0),    # certified below T0/sqrt1.5, violated above T0/sqrt0.6
        case("violated", 9 * TOL0, 4 * TOL0),            # violated beyond T0 / 2
    ]
    w = tcl_window(cases, LINEAR, T0)
    assert w.nominal_verdicts == {"certified": "certified", "inconclusive": "inconclusive", "violated": "violated"}
    assert close(w.lo, t_at(1.5 * TOL0)) and close(w.hi, t_at(0.6 * TOL0))
    assert w.lo_end.cases == ["inconclusive"] and "stops being inconclusive (certified below" in w.lo_end.why[0]
    assert w.hi_end.cases == ["inconclusive"] and "(violated above" in w.hi_end.why[0]


def test_window_open_below_and_up_to_the_domain_end():
    w = tcl_window([CaseBounds("z", 0.0, 0.0, 0.0, 0.0, True), case("p", 1e-6, None, True)], LINEAR)
    assert w.lo == 0.0 and w.hi == T_MAX and w.ratio == math.inf
    assert w.lo_end.cases == [] and w.hi_end.cases == []


def test_window_without_exhibited_values_a_failure_agrees_when_not_certified():
    cases = [case("pass", 0.5 * TOL0, None, True), case("fail", 2 * TOL0, None, False)]
    w = tcl_window(cases, LINEAR, T0)
    assert w.expected["fail"] == "not certified"
    assert close(w.lo, T0 / math.sqrt(2)) and close(w.hi, T0 * math.sqrt(2))
    assert "fail stops being inconclusive (certified below" in w.lo_end.why[0]


def test_window_elsewhere_when_the_nominal_disagrees():
    # pass certified only below T0/sqrt2, fail violated only above T0/2: agreement on [T0/2, T0/sqrt2]
    cases = [case("pass", 2 * TOL0, TOL0, True), case("fail", 5 * TOL0, 4 * TOL0, False)]
    w = tcl_window(cases, LINEAR, T0)
    assert not w.at_nominal and w.found and w.mismatches == ["pass"]
    assert close(w.lo, T0 / 2) and close(w.hi, T0 / math.sqrt(2))
    assert w.lo_end.cases == ["fail"] and w.hi_end.cases == ["pass"]
    assert "disagree with the truth" in w.format()


def test_window_none_exists():
    # pass needs T <= T0/sqrt2, fail needs T > T0 sqrt2
    cases = [case("pass", 2 * TOL0, TOL0, True), case("fail", 0.6 * TOL0, 0.5 * TOL0, False)]
    w = tcl_window(cases, LINEAR, T0)
    assert not w.at_nominal and not w.found and w.lo is None and w.ratio is None
    assert sorted(w.mismatches) == ["fail", "pass"]
    assert "no T_cl" in w.format()


def test_window_rejects_a_nominal_outside_the_domain():
    with pytest.raises(SensitivityError, match="outside"):
        tcl_window([case("a", 0.01)], LINEAR, 100.0)


RATIO = st.floats(0.01, 100.0).filter(lambda r: not 0.8 < r < 1.25)


@st.composite
def tables(draw):
    out = []
    for i in range(draw(st.integers(1, 6))):
        truth = draw(st.sampled_from([True, False, None]))
        s = draw(st.floats(0.0, 0.95))
        if truth is True:  # certified at the nominal
            m = TOL0 * draw(st.floats(0.01, 0.8))
            e = m * s
        elif truth is False:  # violated at the nominal
            e = TOL0 * draw(st.floats(1.25, 100.0))
            m = e * draw(st.floats(1.0, 3.0))
        else:
            m = TOL0 * draw(RATIO)
            e = m * s
            assume(not 0.8 < e / TOL0 < 1.25)
        out.append(case(f"c{i}", m, e if e > 0 else None, truth, sign=draw(st.sampled_from([1, -1]))))
    return out


@settings(max_examples=40, deadline=None)
@given(tables())
def test_window_closed_form_on_random_tables(cases):
    lows, highs = [(0.0, None)], [(T_MAX, None)]
    for c in cases:
        m, e = c.cert_threshold, c.viol_threshold
        nominal = verdict_at(c, TOL0)
        want = {True: "certified", False: "violated", None: nominal}[c.truth]
        if want == "certified":
            highs.append((t_at(m), c.name))
        elif want == "violated":
            lows.append((t_at(e), c.name))
        else:  # inconclusive: above the certified flip, below the violated one
            lows.append((t_at(m), c.name))
            if e is not None:
                highs.append((t_at(e), c.name))
    lo, hi = max(t for t, _ in lows), min(min(t for t, _ in highs), T_MAX)
    w = tcl_window(cases, LINEAR, T0)
    assert w.at_nominal and w.found
    assert close(w.lo, lo) and close(w.hi, hi)
    # every case at the bound ends the window there (equal thresholds: several)
    assert set(w.lo_end.cases) == {n for t, n in lows if n and t == lo}
    assert set(w.hi_end.cases) == {n for t, n in highs if n and t == hi}


# ------------------------------------------------------------------ what if


def test_whatif_unchanged_changes_nothing():
    cases = [case("a", 0.5 * TOL0, 0.2 * TOL0, True), case("b", 2 * TOL0, 1.5 * TOL0, False),
             case("c", 1.2 * TOL0, 0.9 * TOL0), case("d", 3 * TOL0)]
    r = whatif(cases, BASE, BASE)
    assert r.changes == [] and r.changed_inputs == {} and r.tol_new == r.tol_nominal
    assert [c.verdict_new for c in r.cases] == [c.verdict_nominal for c in r.cases]
    assert "verdict changed (0 of 4)" in r.format()


def test_whatif_marks_changes_and_finds_the_limits():
    cases = [case("a", 0.5 * TOL0, 0.2 * TOL0, True), case("b", 0.9 * TOL0, 0.5 * TOL0)]
    new = dataclasses.replace(BASE, speed=12.0)
    r = whatif(cases, BASE, new)
    tol_new = linear_tolerance(new)
    assert close(r.tol_new, tol_new)
    assert r.changed_inputs == {"speed": [BASE.speed, 12.0]}
    a, b = r.cases
    assert not a.changed and b.changed and r.changes == ["b"]
    assert (b.verdict_nominal, b.verdict_new) == ("certified", "inconclusive")
    for c, m in ((a, 0.5 * TOL0), (b, 0.9 * TOL0)):  # tol ~ 1/v^2 and ~ 1/T^2
        assert close(c.max_speed, 12.0 * math.sqrt(tol_new / m))
        assert close(c.max_tcl, T0 * math.sqrt(tol_new / m))
    assert "* b" in r.format()


@pytest.mark.parametrize("spec, vehicle, values", [
    ("delivery_van", "delivery_van", {}),
    ("vehicle=SUV", "suv", {}),
    ("tesla_model3", "tesla_model_3", {}),  # a missing underscore is forgiven
    ("speed=25mph", None, {"speed": 25 * 0.44704}),
    ("speed=36km/h", None, {"speed": 10.0}),
    ("speed=12 m/s", None, {"speed": 12.0}),
    ("t-cl=2500ms", None, {"t_cl": 2.5}),
    ("lane=12ft", None, {"lane_width": 12 * 0.3048}),
    ("compact_car, wheelbase=2.7, delta_max=30", "compact_car", {"wheelbase": 2.7, "delta_max_deg": 30.0}),
])
def test_a_change_reads_presets_parameters_and_units(spec, vehicle, values):
    from sensopt.sensitivity.whatif import Change

    c = Change.parse(spec)
    assert c.vehicle == vehicle
    assert dict(c.values) == pytest.approx(values)


def test_compare_applies_each_alternative_to_the_baseline_and_reads_its_own_dynamics():
    """A preset replaces the column's geometry (not the nominal), parameters apply after it,
    and the dynamic model reads the column's preset (its own, else the baseline's)."""
    from sensopt.sensitivity.whatif import compare
    from sensopt.vehicle.models import tolerance
    from sensopt.vehicle.presets import PRESETS

    cases = [case("a", 0.9 * TOL0, 0.5 * TOL0), case("b", 2 * TOL0, 1.2 * TOL0)]
    r = compare(cases, BASE, ["delivery_van", "speed=12"], baseline="suv", model="dynamic", limits=False)
    suv, van = PRESETS["suv"], PRESETS["delivery_van"]
    base, a, b = r.columns
    assert base.inputs == suv.inputs() and base.vehicle == "suv"
    assert a.inputs == van.inputs() and a.vehicle == "delivery_van"
    assert b.inputs == suv.inputs(speed=12.0) and b.vehicle == "suv" and b.changed == {"speed": [BASE.speed, 12.0]}
    assert close(a.tol, tolerance(van.inputs(), "dynamic", van, grad=False).tol)
    assert close(b.tol, tolerance(suv.inputs(speed=12.0), "dynamic", suv, grad=False).tol)
    for row, c in zip(r.rows, cases):
        assert row.verdicts == [verdict_at(c, col.tol) for col in r.columns]
        assert row.changed == [v != row.verdicts[0] for v in row.verdicts]
    assert r.as_dict()["changes"] == {col.label: r.changes(i + 1) for i, col in enumerate(r.alternatives)}
    assert all(row.max_speed == row.max_tcl == [] for row in r.rows) and "not looked for" in r.format()
    with pytest.raises(SensitivityError, match="lane_width"):
        compare(cases, BASE, ["lane_width=2"])


def test_whatif_with_a_fake_model():
    def fake(p):
        return 0.03 * math.exp(-p.t_cl) * 9 / p.speed

    r = whatif([case("a", 0.004, 0.002)], BASE, dataclasses.replace(BASE, t_cl=1.0), model=fake)
    c = r.cases[0]
    new = dataclasses.replace(BASE, t_cl=1.0)
    assert close(fake(dataclasses.replace(new, speed=c.max_speed)), 0.004, 1e-10)
    assert close(fake(dataclasses.replace(new, t_cl=c.max_tcl)), 0.004, 1e-10)
    assert r.model == "fake"


# ------------------------------------------------------------------ sweeps


def test_sweep_shapes_values_and_csv_round_trip(tmp_path):
    cases = [case("a/x", 0.5 * TOL0, 0.2 * TOL0, True), case("b/y", 2 * TOL0)]
    grids = {"t_cl": [1.0, 1.85, 2.5], "speed": np.array([5.0, 8.9408]), "lane_width": [2.0, 3.5]}
    r = sweep(cases, BASE, grids)
    assert r.shape == (3, 2, 2) and r.tol.shape == (3, 2, 2)
    assert set(r.verdicts) == {"a/x", "b/y"} and all(v.shape == (3, 2, 2) for v in r.verdicts.values())
    p = dataclasses.replace(BASE, t_cl=2.5, speed=5.0, lane_width=3.5)
    assert close(r.tol[2, 0, 1], linear_tolerance(p))
    assert r.verdicts["a/x"][2, 0, 1] == verdict_at(cases[0], linear_tolerance(p))
    # lane 2.0 m is narrower than the car: the model rejects it
    assert np.isnan(r.tol[:, :, 0]).all() and (r.verdicts["b/y"][:, :, 0] == INVALID).all()
    assert r.verdicts["b/y"][1, 1, 1] == "inconclusive"
    path = r.to_csv(tmp_path / "sweep.csv")
    lines = path.read_text().splitlines()
    assert lines[0] == "t_cl,speed,lane_width,tol,a/x,b/y" and len(lines) == 13
    back = SweepResult.from_csv(path)
    assert back.params == r.params and back.values == [[float(v) for v in vs] for vs in r.values]
    np.testing.assert_array_equal(back.tol, r.tol)  # exact: repr of a float reads back
    for k in r.verdicts:
        np.testing.assert_array_equal(back.verdicts[k], r.verdicts[k])
    d = json.loads(write_json(tmp_path / "sweep.json", r.as_dict()).read_text())
    assert d["params"] == ["t_cl", "speed", "lane_width"] and len(d["tol"]) == 3


def test_sweep_rejects_bad_grids():
    with pytest.raises(SensitivityError, match="unknown parameter 'speeed'"):
        sweep([case("a", 0.01)], BASE, {"speeed": [1.0]})
    with pytest.raises(SensitivityError, match="empty"):
        sweep([case("a", 0.01)], BASE, {"speed": []})
    with pytest.raises(SensitivityError, match="clash"):
        sweep([case("tol", 0.01)], BASE, {"speed": [1.0]})


def test_plot_sweep_without_matplotlib(tmp_path, monkeypatch):
    r = sweep([case("a", 0.01)], BASE, {"t_cl": [1.0, 2.0], "speed": [5.0, 9.0]})
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(SensitivityError, match="needs matplotlib"):
        plot_sweep(r, tmp_path / "s.png")


def test_plot_sweep(tmp_path):
    pytest.importorskip("matplotlib")
    cases = [case("a", 0.5 * TOL0, 0.2 * TOL0, True), case("b", 2 * TOL0, 1.5 * TOL0, False)]
    r = sweep(cases, BASE, {"t_cl": np.linspace(0.5, 3, 6), "speed": np.linspace(4, 15, 5),
                            "lane_width": [3.5, 3.7]})
    out = plot_sweep(r, tmp_path / "s.png")
    assert out.exists() and out.stat().st_size > 1000
    with pytest.raises(SensitivityError, match="a grid parameter with at least two values"):
        plot_sweep(sweep(cases, BASE, {"t_cl": [1.0], "speed": [9.0]}), tmp_path / "t.png")


def test_plot_sweep_along_one_grid_parameter_draws_each_verdict_with_units(tmp_path):
    """One grid parameter (issue 24: the sweep ran, then the figure failed): tol along it and
    each case's verdict per grid point, the axes in the parameter's units."""
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    from sensopt.sensitivity import sweep_figure

    cases = [case("a", 0.5 * TOL0, 0.2 * TOL0, True), case("b", 2 * TOL0, 1.5 * TOL0, False)]
    t = np.linspace(0.5, 3, 11)
    r = sweep(cases, BASE, {"t_cl": t, "speed": [BASE.speed]})  # speed held: one value
    fig = sweep_figure(r)
    try:
        tol_ax, verdict_ax = fig.axes[:2]
        assert verdict_ax.get_xlabel() == "t_cl (s)" and "steering units" in tol_ax.get_ylabel()
        assert np.allclose(tol_ax.lines[0].get_ydata(), r.tol[:, 0])
        bars = {p.get_gid() for p in verdict_ax.patches if p.get_gid()}
        assert {f"b:{v}" for v in r.verdicts["b"][:, 0]} <= bars and "b:violated" in bars
        legend = [x.get_text() for x in fig.legends[0].get_texts()]
        assert "the result's own inputs" in legend and any("edge of violated" in x for x in legend)
        assert "speed = " in fig._suptitle.get_text()
    finally:
        plt.close(fig)
    assert plot_sweep(r, tmp_path / "one.png").stat().st_size > 1000


def test_sweep_figure_axes_carry_units_and_every_mark_a_legend_entry():
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    from sensopt.sensitivity import sweep_figure

    r = sweep([case("a", 0.5 * TOL0, 0.2 * TOL0, True)], BASE,
              {"t_cl": np.linspace(0.5, 3, 6), "speed": np.linspace(4, 15, 5)})
    fig = sweep_figure(r)
    try:
        shown = [ax for ax in fig.axes if ax.get_visible() and ax.get_xlabel()]
        assert {(ax.get_xlabel(), ax.get_ylabel()) for ax in shown} == {("t_cl (s)", "speed (m/s)")}
        legend = [x.get_text() for x in fig.legends[0].get_texts()]
        for word in ("certified", "inconclusive", "violated", "the result's own inputs",
                     "tol = the case's certified bound m (edge of certified)"):
            assert word in legend, legend
    finally:
        plt.close(fig)


# ------------------------------------------------------------------ reading cases


def test_read_cases_csv(tmp_path):
    p = tmp_path / "published.csv"
    p.write_text("# numbers from another tool\nCase, lo, hi, truth\n"
                 "A/fog,-0.01,0.002,pass\nA/night,-0.2,0.1,FAIL\n\nB/fog,0,0.004,\nB/rain,-1e-3,1e-3,1\n")
    cs = read_cases(p)
    assert [c.name for c in cs] == ["A/fog", "A/night", "B/fog", "B/rain"]
    assert [c.truth for c in cs] == [True, False, None, True]
    assert cs[1].lo == -0.2 and cs[1].hi == 0.1 and not cs[1].has_exhibited
    p2 = tmp_path / "with_exh.csv"
    p2.write_text("case,lo,hi,exh_lo,exh_hi\nA,-0.01,0.02,-0.005,0.015\nB,-0.01,0.01,,\n")
    a, b = read_cases(p2)
    assert (a.exh_lo, a.exh_hi) == (-0.005, 0.015) and not b.has_exhibited and a.truth is None


#: what a certificate records of its tolerance (the reader checks its tol against it)
PROVENANCE = {"parameters": {"tolerance_inputs": BASE.as_dict()}}


def result_json(tmp_path):
    def cls(cert, exh, verdict):
        return {"certified": cert, "exhibited": exh, "verdict": verdict}

    payload = {"schema_version": SCHEMA_VERSION, "kind": KIND, "provenance": PROVENANCE,
               "what": "sensopt certificate", "tol": TOL0, "cases": [
        {"model": "m1", "condition": "clear", "vacuous": True, "tol": TOL0, "verdict": "certified",
         "classes": {"triangle": cls([0.0, 0.0], [0.0, 0.0], "certified")}, "closed_loop": {"passed": True}},
        {"model": "m1", "condition": "fog", "vacuous": False, "tol": TOL0, "verdict": "violated",
         "classes": {"triangle": cls([-0.08, 1e-6], [-0.07, 0.0], "violated"),
                     "square": cls([-0.05, 0.0], [-0.04, 0.0], "violated")},
         "closed_loop": {"passed": False, "laps": []}},
        {"model": "m2", "condition": "fog", "vacuous": False, "tol": TOL0, "verdict": "certified",
         "classes": {"triangle": cls([-0.006, 0.002], [-0.0059, 0.0019], "certified"),
                     "square": cls([-0.005, 0.001], [-0.004, 0.001], "certified")},
         "closed_loop": None},
        {"model": "m2", "condition": "night", "vacuous": False, "tol": TOL0, "verdict": "inconclusive",
         "classes": {"triangle": cls([-0.001, 0.013], [-0.001, 0.011], "inconclusive"),
                     "square": cls([-0.001, 0.012], [-0.001, 0.011], "certified")}},
    ]}
    p = write_json(tmp_path / "result.json", payload)
    return p, payload


def test_read_cases_json(tmp_path):
    p, payload = result_json(tmp_path)
    cs = read_cases(p)
    assert [c.name for c in cs] == ["m1/fog", "m2/fog", "m2/night"]  # the vacuous case is skipped
    assert [c.truth for c in cs] == [False, None, None]
    assert (cs[0].lo, cs[0].hi, cs[0].exh_lo, cs[0].exh_hi) == (-0.08, 1e-6, -0.07, 0.0)
    # the recorded verdicts are reproduced at the recorded tol
    for c, rec in zip(cs, payload["cases"][1:]):
        assert verdict_at(c, rec["tol"]) == rec["classes"]["triangle"]["verdict"]
    sq = read_cases(p, profile_class="square")
    assert sq[2].hi == 0.012 and verdict_at(sq[2], 0.012) == "certified"
    with pytest.raises(SensitivityError, match=r"result\.json: case 2 \(m1/fog\): no profile class 'circle'"):
        read_cases(p, profile_class="circle")


def test_case_bounds_are_a_view_of_the_result_records(tmp_path):
    """A result's CaseBounds is read off its typed CaseRecord and ClassOutcome (issue 22)."""
    from sensopt.results.records import read_result

    p, _ = result_json(tmp_path)
    result = read_result(p)
    for name, cls in (("m1/fog", "triangle"), ("m2/night", "square")):
        rec = result.case(name)
        b = CaseBounds.of(rec, cls)
        k = rec.classes[cls]
        assert (b.name, (b.lo, b.hi), (b.exh_lo, b.exh_hi)) == (rec.name, k.certified, k.exhibited)
    assert CaseBounds.of(result.case("m1/fog")).truth is False
    assert CaseBounds.of(result.case("m2/fog")).truth is None  # closed_loop: null
    assert read_cases(p) == [CaseBounds.of(c) for c in result.cases if not c.vacuous]
    with pytest.raises(SensitivityError, match=r"^m1/fog: no profile class 'circle' \(has: triangle, square\)$"):
        CaseBounds.of(result.case("m1/fog"), "circle")


def test_crossings_are_refined_by_scipy_brentq(monkeypatch):
    """The threshold crossings come from scipy's Brent (no root finder of sensopt's own),
    to the old xtol: the linear model's crossing T = T0 sqrt(tol0 / m) to 1e-13 in log T."""
    import scipy.optimize

    calls = []
    real = scipy.optimize.brentq

    def spy(f, a, b, **kw):
        calls.append(kw)
        return real(f, a, b, **kw)

    monkeypatch.setattr(scipy.optimize, "brentq", spy)
    c = CaseBounds("a", -0.01, 0.02, -0.005, 0.015)
    h = flip_horizons(c, inputs=BASE)
    assert calls and all(kw["xtol"] == 1e-13 for kw in calls)
    assert abs(math.log(h.t_cert / t_at(0.02))) < 1e-12 and abs(math.log(h.t_viol / t_at(0.015))) < 1e-12


def test_records_write_as_json(tmp_path):
    p, _ = result_json(tmp_path)
    cs = read_cases(p)
    w = tcl_window(cs, tol_of_tcl(dataclasses.replace(BASE, t_cl=1.85)), 1.85)
    payload = {"cases": [c.as_dict() for c in cs], "window": w.as_dict(),
               "whatif": whatif(cs, BASE, dataclasses.replace(BASE, t_cl=2.5)).as_dict(),
               "flips": [flip_horizons(c, LINEAR).as_dict() for c in cs]}
    back = json.loads(write_json(tmp_path / "out.json", payload).read_text())
    assert back["window"]["lo_end"]["t"] == w.lo_end.t and back["cases"][0]["name"] == "m1/fog"


BAD_CSV = [
    ("case,lo\nA,0.1\n", ":1: missing column(s) hi"),
    ("case,lo,hi,verdict\nA,0,1,x\n", ":1: unknown column(s) verdict"),
    ("case,lo,hi\nA,0,0.1\nB,nan,0.1\n", ":3: lo must be finite"),
    ("case,lo,hi\nA,0.2,0.1\n", ":2: A: lo 0.2 exceeds hi 0.1"),
    ("case,lo,hi,truth\nA,0,0.1,maybe\n", ":2: unknown truth 'maybe'"),
    ("case,lo,hi\nA,0,zero\n", ":2: hi 'zero' is not a number"),
    ("case,lo,hi\nA,0,0.1,3\n", ":2: 4 field(s), the header has 3"),
    ("case,lo,hi\nA,0,0.1\nA,0,0.2\n", ":3: case 'A' appears twice"),
    ("case,lo,hi\n,0,0.1\n", ":2: empty case name"),
    ("case,lo,hi,exh_lo,exh_hi\nA,0,0.1,0,0.2\n", ":2: A: exhibited [0.0, 0.2] escapes certified"),
    ("case,lo,hi,exh_lo\nA,0,0.1,0\n", ":1: give both exh_lo and exh_hi"),
    ("case,lo,hi\n", ": no cases"),
    ("", ": empty"),
]


@pytest.mark.parametrize("text,msg", BAD_CSV)
def test_bad_csv_rejected_with_a_clear_error(tmp_path, text, msg):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(SensitivityError) as info:
        read_cases(p)
    s = str(info.value)
    assert "\n" not in s and s.startswith(str(p)) and msg in s, s


def test_bad_json_rejected(tmp_path):
    p = tmp_path / "r.json"
    head = f'"schema_version": {SCHEMA_VERSION}, "kind": "{KIND}", "tol": 0.01, "provenance": {{}}'
    p.write_text('{' + head + ', "cases": [\n{"model": "m", "condition": "c", "verdict": "violated", '
                 '"vacuous": false, "tol": 0.01, "classes": {"triangle": {"certified": [0.2, 0.1], '
                 '"exhibited": [0.15, 0.1], "verdict": "violated"}}}]}')
    with pytest.raises(SensitivityError, match=r"r\.json: has no integrity digest"):
        read_cases(p)
    with pytest.raises(SensitivityError, match=r"r\.json: case 1 \(m/c\): .*lo 0.2 exceeds hi 0.1"):
        read_cases(p, trust_edited=True)
    p.write_text('{"cases": [\n{"model": "m",, }]}')
    with pytest.raises(SensitivityError, match=r"r\.json:2: not JSON"):
        read_cases(p)
    write_json(p, {"schema_version": SCHEMA_VERSION, "kind": KIND, "tol": TOL0, "provenance": PROVENANCE,
                   "cases": [{"model": "m", "condition": "c", "vacuous": True, "verdict": "certified",
                              "tol": TOL0, "classes": {}}]})
    with pytest.raises(SensitivityError, match="every case is vacuous"):
        read_cases(p)
    with pytest.raises(SensitivityError, match="cannot read"):
        read_cases(tmp_path / "missing.json")


# ------------------------------------------------------------------ domains and grids where they enter


@pytest.mark.parametrize("t_min, t_max", [(1e-300, 60.0), (1e-3, 1e200), (2.0, 1.0), (math.nan, 60.0)])
def test_window_and_flip_horizons_refuse_a_domain_outside_the_t_cl_range(t_min, t_max):
    """A domain reaching 1e200 s overflowed the tolerance (an OverflowError traceback)."""
    with pytest.raises(SensitivityError, match="t_cl domain"):
        tcl_window([case("a", 0.01)], nominal_tcl=1.0 if t_min < 1 else 1.5, inputs=BASE, t_min=t_min, t_max=t_max)
    with pytest.raises(SensitivityError, match="t_cl domain"):
        flip_horizons(case("a", 0.01), inputs=BASE, t_min=t_min, t_max=t_max)


@pytest.mark.parametrize("ranges", [{"speed_range": (0.1, 1e200)}, {"speed_range": (1e-300, 10.0)},
                                    {"tcl_range": (1e-3, 1e200)}, {"tcl_range": (5.0,)}])
def test_whatif_refuses_scan_ranges_outside_the_inputs_ranges(ranges):
    with pytest.raises(SensitivityError, match="domain|pair"):
        whatif([case("a", 0.004, 0.002)], BASE, BASE, **ranges)


def test_sweep_grid_values_must_lie_in_their_range():
    with pytest.raises(SensitivityError, match=r"the grid of t_cl: t_cl must be between .* got 1e\+200"):
        sweep([case("a", 0.01)], BASE, {"t_cl": [1.0, 1e200]})
    with pytest.raises(SensitivityError, match="the grid of speed"):
        sweep([case("a", 0.01)], BASE, {"speed": [5.0, "fast"]})


def test_sweep_point_cap_and_memory_rule():
    from sensopt.sensitivity import MAX_SWEEP_POINTS, require_sweep

    assert require_sweep({"t_cl": 1000, "speed": 1000}) == 10**6 <= MAX_SWEEP_POINTS
    with pytest.raises(SensitivityError, match="more than the 1000000"):
        require_sweep({"t_cl": 1001, "speed": 1000})
    with pytest.raises(SensitivityError, match="points"):
        sweep([case("a", 0.01)], BASE, {"t_cl": np.zeros(10**6 + 1)})
