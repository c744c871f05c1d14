"""The figures of sensopt.report.figures and the report folder of sensopt.report.pages, on hand-made records:
every figure is a valid PNG, the drawn data are the records' numbers, and a report embeds
every figure it drew and says which it skipped and why."""
import base64
import json
import re
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from sensopt.results.records import stamp

TOL = 0.012011003952118
PNG = b"\x89PNG\r\n\x1a\n"
P = 5


def _class(lo, hi, elo, ehi, verdict, wlo, whi, s_star=None):
    d = {"certified": [lo * TOL, hi * TOL], "exhibited": [elo * TOL, ehi * TOL],
         "certified_rel": [lo, hi], "exhibited_rel": [elo, ehi],
         "gap": max(hi - ehi, elo - lo) * TOL, "gap_rel": max(hi - ehi, elo - lo),
         "verdict": verdict, "status": ["converged", "converged"], "initial_certified_rel": [lo, hi],
         "pieces": 80, "witness_lo": list(wlo), "witness_hi": list(whi)}
    if s_star is not None:
        d["s_star"] = s_star
    return d


def _case(model, condition, scale, verdict, passed):
    w0, w1 = [0.0, 0.3, 1.0, 0.6, 0.2], [1.0, 0.0, 0.4, 1.0, 0.8]
    k = {
        "circle": _class(-0.5 * scale, -0.5 * scale, -0.5 * scale, -0.5 * scale, verdict, [1.0] * P, [1.0] * P),
        "square": _class(-0.7 * scale, 0.0, -0.69 * scale, 0.0, verdict, [0.8] * P, [0.0] * P, s_star=0.8),
        "triangle": _class(-0.9 * scale, 0.2 * scale, -0.88 * scale, 0.19 * scale, verdict, w0, w1),
        "rate:0.1": _class(-0.75 * scale, 0.05 * scale, -0.74 * scale, 0.04 * scale, verdict, w0, w1),
    }
    return {"model": model, "condition": condition, "vacuous": False, "verdict": verdict, "tol": TOL,
            "poses": P, "classes": k, "closed_loop": {"passed": passed, "worst_cte_after_1s_m": 0.3}}


def _cte_record(with_trace=True):
    K = 12
    st = np.linspace(0.0, 22.0, K + 1)
    st[-1] = 0.5  # the lap's end wraps past 0
    clear = 0.1 * np.sin(np.arange(K + 1) / 2.0)
    lap = {"direction": "forward", "ticks": K, "validation": None}
    if with_trace:
        lap["trace"] = {"station_m": st.tolist(), "clear_cte_m": clear.tolist(),
                        "certified_hi_m": (clear + 0.3).tolist(), "certified_lo_m": (clear - 0.25).tolist(),
                        "exhibited_m": (clear + 0.2).tolist(), "exhibited_class": "triangle",
                        "exhibited_side": "hi", "driven_cte_m": {"square": (clear + 0.1)[:9].tolist()}}
    cls = {"certified_worst_cte_m": 0.4, "exhibited_worst_cte_m": 0.3, "gap_m": 0.1, "direction": "forward",
           "driven": {"passed": True, "worst_cte_m": 0.21, "steps": 9}}
    return {"student": "m1", "condition": "fog", "vacuous": False, "verdict": "certified", "budget_m": 0.668,
            "certified_worst_cte_m": 0.4, "exhibited_worst_cte_m": 0.3, "driven_worst_cte_m": 0.21,
            "driven_leaves_lane": False, "margin_m": 0.268, "classes": {"triangle": cls, "square": dict(cls)},
            "nonlinear": None, "laps": [lap]}


@pytest.fixture
def result():
    cases = [_case("m1", "fog", 1.0, "certified", True), _case("m1", "night", 3.0, "violated", False),
             {**_case("m1", "clear", 0.0, "certified", True), "vacuous": True}]
    return stamp({"what": "test result", "tol": TOL, "study": "handmade", "cases": cases,
                  "provenance": {"created": "now", "parameters": {"tolerance_inputs": {
                      "wheelbase": 3.005, "vehicle_width": 2.164, "lane_width": 3.5, "speed": 8.9408,
                      "t_cl": 1.85, "delta_max_deg": 70.0}}}})


@pytest.fixture
def captures():
    rng = np.random.default_rng(0)
    clear = rng.random((P, 3, 8, 24))
    conds = {"fog": np.clip(clear * 0.5 + 0.4, 0, 1), "night": clear * 0.2}
    t = np.linspace(0, 2 * np.pi, P, endpoint=False)
    pose = np.stack([50 * np.cos(t), 30 * np.sin(t), t], axis=1)
    return SimpleNamespace(clear=clear, conditions=conds, pose=pose, station=np.arange(P) * 10.0, P=P)


def _png(path):
    from matplotlib.image import imread

    data = path.read_bytes()
    assert data[:8] == PNG and len(data) > 2000
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    return img


def _close(fig):
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_importing_figures_imports_neither_matplotlib_nor_torch():
    code = "import sys, sensopt.report.figures, sensopt.report.pages; print('matplotlib' in sys.modules, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_certificates_draw_one_bar_per_case_and_class_spanning_the_certified_interval(result, tmp_path):
    from sensopt.report import figures as F

    fig = F.certificates_figure(result["cases"])
    try:
        bars = {p.get_gid(): p for ax in fig.axes for p in ax.patches if p.get_gid()}
        live = [c for c in result["cases"] if not c["vacuous"]]
        assert set(bars) == {f"{c['model']}/{c['condition']}:{n}" for c in live for n in c["classes"]}
        for c in live:
            for n, k in c["classes"].items():
                b = bars[f"{c['model']}/{c['condition']}:{n}"]
                assert b.get_x() == pytest.approx(k["certified_rel"][0], abs=1e-12)
                assert b.get_x() + b.get_width() == pytest.approx(k["certified_rel"][1], abs=1e-12)
        ax = fig.axes[0]
        # the witness markers sit at the exhibited values of their class, one marker each
        marks = {ln.get_marker(): ln.get_xdata() for ln in ax.lines if ln.get_marker() not in ("|", "None", None)}
        k = live[0]["classes"]
        assert set(marks) >= {"o", "s", "^", "D"}
        assert list(marks["^"]) == pytest.approx(k["triangle"]["exhibited_rel"])
        assert list(marks["D"]) == pytest.approx(k["rate:0.1"]["exhibited_rel"])
        labels = [t.get_text() for t in ax.get_yticklabels()]
        assert "square (s* = 0.800)" in labels  # s* shown with its class
        assert ax.get_title(loc="left").endswith("certified") and fig.axes[1].get_title(loc="left").endswith("violated")
        lo, hi = ax.get_xlim()
        assert lo < -1 and hi > 1  # the corridor is always in view
    finally:
        _close(fig)
    _png(F.certificates(result["cases"], tmp_path / "c.png"))


def test_family_strip_shows_every_condition_and_the_blends(captures, tmp_path):
    from sensopt.report import figures as F

    fig = F.family_strip_figure(captures.clear, captures.conditions, 2, "fog", steps=5)
    try:
        shown = [ax for ax in fig.axes if ax.images]
        assert [ax.get_title() for ax in shown[:3]] == ["clear", "fog", "night"]
        blends = shown[3:]
        assert [ax.get_title() for ax in blends] == ["s = 0.00", "s = 0.25", "s = 0.50", "s = 0.75", "s = 1.00"]
        c0, c1 = captures.clear[2], captures.conditions["fog"][2]
        want = np.transpose(c0 + 0.5 * (c1 - c0), (1, 2, 0))
        assert np.allclose(np.asarray(blends[2].images[0].get_array()), want)
    finally:
        _close(fig)
    _png(F.family_strip(captures.clear, captures.conditions, tmp_path / "f.png", 2, "night"))
    with pytest.raises(ValueError, match="no condition"):
        F.family_strip_figure(captures.clear, captures.conditions, 0, "rain")


def test_route_colours_each_pose_by_its_value_in_units_of_tol(captures, tmp_path):
    from sensopt.report import figures as F

    dev = np.array([0.1, -0.3, 0.5, 0.0, -0.2]) * TOL
    fig = F.route_figure(captures.pose[:, :2], dev, TOL)
    try:
        (sc,) = fig.axes[0].collections
        assert np.allclose(sc.get_array(), dev / TOL)
        assert np.allclose(sc.get_offsets(), captures.pose[:, :2])
        assert sc.get_clim() == pytest.approx((-0.5, 0.5))  # diverging, symmetric
        assert "tol" in fig.axes[1].get_ylabel()  # the colourbar says the units
    finally:
        _close(fig)
    _png(F.route(captures.pose[:, :2], dev, tmp_path / "r.png", TOL))
    xy = F.route_xy([0.0, 500.0, 1100.0], "highway", ("forward", "reverse"))
    assert xy.shape == (3, 2) and np.allclose(xy[0], 0.0)
    with pytest.raises(ValueError, match="values for 5 poses"):
        F.route_figure(captures.pose[:, :2], dev[:3], TOL)


def test_cte_trace_draws_the_records_per_tick_values_against_the_budget(tmp_path):
    from sensopt.report import figures as F

    rec = _cte_record()
    t = rec["laps"][0]["trace"]
    fig = F.cte_trace_figure(rec)
    try:
        ax = fig.axes[0]
        lines = {ln.get_label(): ln for ln in ax.lines}
        assert np.allclose(lines["clear lap"].get_ydata(), t["clear_cte_m"])
        assert np.allclose(lines["driven square witness"].get_ydata(), t["driven_cte_m"]["square"])
        x = lines["clear lap"].get_xdata()
        assert np.all(np.diff(x) > 0) and x[-1] > 22.0  # the wrapped end unwrapped
        budget = [ln.get_ydata()[0] for ln in ax.lines if ln.get_linestyle() == "--"]
        assert sorted(budget) == pytest.approx([-0.668, 0.668])
        (env,) = [c for c in ax.collections if "envelope" in c.get_label()]
        verts = env.get_paths()[0].vertices
        assert verts[:, 1].max() == pytest.approx(max(t["certified_hi_m"]))
        assert verts[:, 1].min() == pytest.approx(min(t["certified_lo_m"]))
    finally:
        _close(fig)
    _png(F.cte_trace(rec, tmp_path / "t.png"))
    assert not F.has_traces(_cte_record(with_trace=False))


def test_tcl_window_figure_follows_each_cases_flip_horizons(tmp_path):
    from sensopt.report import figures as F
    from sensopt.sensitivity import CaseBounds, tcl_window

    tol_of = lambda t: TOL * (1.85 / t) ** 2  # noqa: E731  tol ~ T^-2 like the linear model
    cases = [CaseBounds("a/fog", -0.5 * TOL, 0.1 * TOL, -0.45 * TOL, 0.05 * TOL, True),
             CaseBounds("a/night", -3 * TOL, 0.0, -2.9 * TOL, 0.0, False)]
    w = tcl_window(cases, tol_of).as_dict()
    fig = F.tcl_window_figure(w)
    try:
        ax = fig.axes[0]
        bars = {p.get_gid(): p for p in ax.patches if p.get_gid()}
        h = {x["name"]: x for x in w["horizons"]}
        cert = bars["a/fog:certified"]
        assert cert.get_x() + cert.get_width() == pytest.approx(h["a/fog"]["t_cert"])
        viol = bars["a/night:violated"]
        assert viol.get_x() == pytest.approx(h["a/night"]["t_viol"])
        assert ax.get_xscale() == "log"
        assert any(ln.get_xdata()[0] == pytest.approx(1.85) for ln in ax.lines)  # the nominal T_cl
        assert w["found"] and any(ln.get_xdata()[0] == pytest.approx(w["lo"]) for ln in ax.lines)
    finally:
        _close(fig)
    _png(F.tcl_window(w, tmp_path / "w.png"))


def test_report_embeds_every_figure_it_drew_and_says_what_it_skipped(result, captures, tmp_path):
    from sensopt.report.pages import write_report

    result["cases"][0]["cte"] = _cte_record()
    result["cases"][1]["cte"] = _cte_record(with_trace=False) | {"condition": "night"}
    out = write_report(json.loads(json.dumps(result)), tmp_path / "rep", captures=captures)
    assert out == tmp_path / "rep"
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert figs == ["certificates.png", "cte_m1_fog.png", "family_strip.png", "route.png", "tcl_window.png"]
    for name in figs:
        _png(out / "figures" / name)
    md = (out / "report.md").read_text()
    for name in figs:
        assert f"](figures/{name})" in md
    assert "model" in md and "m1" in md and "triangle cert" in md  # Table 1
    assert "rate:0.1" in md  # the per-class table
    assert "CTE criterion" in md and "certified |CTE|" in md  # the CTE table
    assert "## Skipped figures" in md and "cte_m1_night.png" in md and "no per-tick traces" in md
    assert "T_cl window" in md
    page = (out / "report.html").read_text()
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(uris) == len(figs)
    assert sorted(base64.b64decode(u) for u in uris) == sorted((out / "figures" / n).read_bytes() for n in figs)
    assert "<link" not in page and "<script" not in page and "http" not in page  # self-contained
    assert "<pre>" in page and "Skipped figures" in page


def test_report_without_captures_or_cte_skips_those_figures_with_the_reason(result, tmp_path):
    from sensopt.report.pages import write_report

    result["provenance"] = {}
    out = write_report(result, tmp_path / "rep")
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert figs == ["certificates.png"]
    md = (out / "report.md").read_text()
    assert "`family_strip.png`: no captures given" in md and "`route.png`: no captures given" in md
    assert "`cte_*.png`: no case has a CTE record" in md
    assert "`tcl_window.png`: cannot compute the T_cl window: result: no provenance.parameters.tolerance_inputs" in md
    assert "no captures given" in (out / "report.html").read_text()
