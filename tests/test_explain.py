"""Output that explains itself (issue 24, item 3): the tables define their columns and give
metres where the README speaks metres, the summary says what is true of a violated case,
a command that exits 1 or 3 says why, the report states only what its result holds."""
from __future__ import annotations

import numpy as np
import pytest

from sensopt import cli
from sensopt.cli.common import exit_reason
from sensopt.report.tables import FEET, format_classes, format_table, columns, summary
from sensopt.results.records import stamp
from helpers import CLI_ARCH, cli_inputs
from test_figures import TOL, _case


def _result(cases):
    return stamp({"what": "test result", "tol": TOL, "study": "handmade", "cases": cases,
                  "provenance": {"created": "now", "parameters": {"tolerance_inputs": {
                      "wheelbase": 2.9, "vehicle_width": 2.164, "lane_width": 3.5, "speed": 8.9408,
                      "t_cl": 1.85, "delta_max_deg": 70.0}}}})


def _lines(cases):
    table = format_table(cases, columns(cases))
    head, rows = table.splitlines()[0], table.splitlines()[2:2 + len(cases)]
    return table, head, rows


def test_table1_gives_the_closed_loop_cte_in_metres_with_feet_beside():
    cases = [_case("m1", "fog", 1.0, "certified", True), _case("m1", "night", 3.0, "violated", False)]
    table, head, rows = _lines(cases)
    assert "(ft)" not in head and "after 1 s, m" in head
    assert "0.300 (0.98 ft)" in rows[0]
    assert f"{0.3 / FEET:.2f} ft" == "0.98 ft"
    assert "exceeds" not in table  # a failed lap: its worst |CTE| and that it left the lane
    assert "0.300 (0.98 ft), left the lane" in rows[1]


def test_every_column_of_table1_and_every_class_is_defined_under_the_table():
    cases = [_case("m1", "fog", 1.0, "certified", True)]
    table, head, _ = _lines(cases)
    notes = "\n".join(table.splitlines()[2 + len(cases):])
    for cls, words in (("circle", "s = 1 at every pose"), ("square", "one strength for the whole road"),
                       ("triangle", "any strength per pose")):
        assert f"{cls}: {words}" in notes, notes
    for word in ("s* =", "cert =", "exh =", "verdict", "certified =", "violated =", "inconclusive =",
                 "closed loop:", "worst |CTE| after 1 s, m:", "metres", "tol ="):
        assert word in notes, (word, notes)
    classes = format_classes(cases)
    assert "rate:0.1: |s[p+1] - s[p]| <= 0.1" in classes  # every class the table lists


def test_summary_of_a_violated_case_speaks_of_its_bound_and_its_witness():
    violated = _case("m1", "night", 3.0, "violated", False)
    text = summary([violated])
    assert "largest certified road-averaged deviation" not in text
    assert "Of the certified cases" not in text
    assert "m1/night: a witness the network evaluates reaches -2.64 tol, outside [-1, 1]" in text
    assert "certified bound (-2.70 tol) says no profile of the class goes further" in text
    both = summary([_case("m1", "fog", 1.0, "certified", True), violated])
    assert "the largest certified bound is -0.90 tol (m1/fog)" in both
    assert "Of the violated cases, the worst is m1/night" in both


def test_exit_reason_names_the_cases_that_make_the_exit_code():
    ok = {"model": "m", "condition": "fog", "vacuous": False, "verdict": "certified"}
    bad = {"model": "m", "condition": "night", "vacuous": False, "verdict": "violated"}
    open_ = {"model": "m", "condition": "low_sun", "vacuous": False, "verdict": "inconclusive"}
    cte = {"model": "m", "condition": "rain", "vacuous": False, "verdict": "certified", "cte": {"verdict": "violated"}}
    assert exit_reason([ok]) is None
    line = exit_reason([ok, bad, open_, cte])
    assert line.startswith("exit 1: 2 cases violated") and line.count("m/") == 2
    assert "m/night" in line and "m/rain" in line and "m/low_sun" not in line
    line = exit_reason([ok, open_])
    assert line.startswith("exit 3: 1 case not decided") and "m/low_sun" in line
    assert exit_reason([ok, open_], "violated") is None and exit_reason([bad], "never") is None


def test_certify_that_exits_1_says_why_on_its_last_line(tmp_path, capsys):
    files = cli_inputs(tmp_path)
    argv = ["certify", "--model", str(files["model"]), "--arch", CLI_ARCH, "--captures", str(files["captures"]),
            "--pieces", "3", "--quiet", "--profiles", "square,triangle", "--window", "off", "--no-refine"]
    assert cli.main(argv) == 1  # the tiny student is violated in fog and night
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("exit 1: 2 cases violated") and "student/fog, student/night" in last
    assert cli.main(argv + ["--fail-on", "never"]) == 0
    assert "exit 1" not in capsys.readouterr().out


# ------------------------------------------------------------------ the report


def _two_pass_inputs(folder):
    """The tiny student and 6 poses of fog captured on one road driven both ways (3 poses
    each way, the heading turned round between them): a user's own captures."""
    import numpy as np
    import torch

    from sensopt.captures import captures_from_arrays, write_captures
    from helpers import state_dict

    rng = np.random.default_rng(3)
    clear = rng.uniform(size=(6, 3, 9, 11))
    x = np.array([0.0, 10.0, 20.0, 20.0, 10.0, 0.0])
    heading = np.array([0.0, 0.0, 0.0, np.pi, np.pi, np.pi])
    pose = np.stack([x, np.zeros(6), heading], axis=1)
    caps = folder / "caps.npz"
    write_captures(caps, captures_from_arrays(clear, {"fog": np.clip(0.6 * clear + 0.32, 0, 1)}, pose=pose,
                                              station=np.arange(6) * 10.0))
    model = folder / "pilot.pt"
    torch.save(state_dict(CLI_ARCH), model)
    return model, caps


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    """A user's result (no study, no closed loop) and its reports, written once for the
    module's tests: ``plain`` (no flags), ``captures`` (--captures) and ``model`` (--model,
    the route figure's inputs recorded as ``route``)."""
    import matplotlib.pyplot as plt

    from sensopt.report import figures as F

    root = tmp_path_factory.mktemp("user")
    model, caps = _two_pass_inputs(root)
    out = root / "result.json"
    assert cli.main(["certify", "--model", str(model), "--arch", CLI_ARCH, "--captures", str(caps),
                     "--pieces", "3", "--quiet", "--profiles", "square,triangle", "--window", "off",
                     "--no-refine", "--fail-on", "never", "--out", str(out)]) == 0
    seen = {}
    real = F.route_directions_figure

    def spy(xy, panels, directions, **kw):
        fig = real(xy, panels, directions, **kw)
        shown = [ax for ax in fig.axes if ax.get_visible() and ax.get_xlabel()]
        seen.update(xy=xy, panels=panels, directions=directions, **kw, titles=[ax.get_title() for ax in shown],
                    legend=[t.get_text() for t in fig.legends[0].get_texts()],
                    labels={(ax.get_xlabel(), ax.get_ylabel()) for ax in shown})
        return fig

    def unrendered(fig, path):  # every figure is built; rendering PNGs is tests/test_figures.py's
        plt.close(fig)
        path.write_bytes(b"\x89PNG\r\n\x1a\n")
        return path

    folders = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(F, "_save", unrendered)
        flat = _flat_report(root / "rep-flat")
        mp.setattr(F, "route_directions_figure", spy)
        for name, extra in (("plain", []), ("captures", ["--captures", str(caps)]),
                            ("model", ["--model", str(model)])):
            folders[name] = root / f"rep-{name}"
            hidden = caps.with_name("hidden-" + caps.name)
            if name == "plain":  # the recorded captures are not where the result says: skipped
                caps.rename(hidden)
            try:
                assert cli.main(["report", str(out), "--to", str(folders[name]), "--quiet", *extra]) == 0
            finally:
                if name == "plain":
                    hidden.rename(caps)
    return {"result": out, "model_file": model, "captures_file": caps, "route": seen, "root": root,
            "flat": flat,
            **{k: (v / "report.md").read_text() for k, v in folders.items()},
            "html": (folders["plain"] / "report.html").read_text(),
            "figures": {k: {p.name for p in (v / "figures").glob("*.png")} for k, v in folders.items()}}


def _flat_report(folder) -> str:
    """report.md of a hand-made case whose triangle witness is s = 1 at every pose."""
    from types import SimpleNamespace

    from sensopt.report.pages import write_report
    from test_figures import P, _case as case

    c = case("m1", "fog", 1.0, "certified", True)
    c["classes"]["triangle"]["witness_lo"] = [1.0] * P
    c["classes"]["triangle"]["witness_hi"] = [1.0] * P
    clear = np.random.default_rng(0).random((P, 3, 8, 24))
    pose = np.stack([np.arange(P) * 10.0, np.zeros(P), np.zeros(P)], axis=1)
    caps = SimpleNamespace(clear=clear, conditions={"fog": clear * 0.5}, pose=pose, station=None, P=P)
    return (write_report(_result([c]), folder, captures=caps) / "report.md").read_text()


def _sections(md: str) -> list:
    return [line for line in md.splitlines() if line.startswith("## ")]


def test_report_of_a_result_without_a_closed_loop_claims_none(reports):
    for md in (reports["plain"], reports["model"]):
        assert "agrees with the closed loop" not in md
        assert "every lap-mean verdict stays what it is at the nominal T_cl" in md
        assert "no closed-loop laps" in md


def test_report_puts_the_figures_before_the_tables(reports):
    md, page = reports["plain"], reports["html"]
    assert md.index("figures/certificates.png") < md.index("<pre>")
    assert page.index("data:image/png") < page.index("<pre>")
    assert _sections(md)[:2] == ["## Summary", "## Figures"]


def test_report_names_the_flag_that_makes_each_skipped_figure(reports):
    md = reports["plain"]
    assert "captures=" not in md and "built=" not in md  # Python keywords the command has no flag for
    assert "`family_strip.png`: no captures given (pass --captures FILE" in md
    assert "`route.png`: no captures given (pass --captures FILE" in md
    assert "certify --cte STUDY" in md
    assert "family_strip.png" not in reports["figures"]["plain"]
    # and the flag does make them
    assert {"family_strip.png", "route.png"} <= reports["figures"]["captures"]
    assert "pass --model FILE" in reports["captures"]  # what would colour the route by the deviation
    assert "pass --model FILE" not in reports["model"]


def test_report_refuses_captures_that_are_not_the_results(reports, tmp_path, capsys):
    from sensopt.captures import captures_from_arrays, read_captures, write_captures

    c = read_captures(reports["captures_file"])
    wrong = tmp_path / "wrong.npz"
    write_captures(wrong, captures_from_arrays(c.clear[::-1].copy(), c.conditions, pose=c.pose, station=c.station))
    assert cli.main(["report", str(reports["result"]), "--to", str(tmp_path / "rep"), "--captures", str(wrong)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--captures" in err[0] and "not the result's" in err[0]
    assert not (tmp_path / "rep").exists()


def test_report_route_draws_each_direction_on_its_own(reports):
    """The route's panels: one per case and pass (the two passes of one road are never drawn
    on one another), axes in metres, a legend entry for every mark."""
    seen = reports["route"]
    assert [(name, list(idx)) for name, idx, _ in seen["directions"]] == [("pass 1", [0, 1, 2]),
                                                                          ("pass 2", [3, 4, 5])]
    assert seen["label"] == "D_p(s_p) / tol"  # --model: the deviation, not the strength
    assert len(seen["titles"]) == 2 * len(seen["panels"])
    assert seen["labels"] == {("x (m)", "y (m)")}
    assert any("captured pose" in t for t in seen["legend"]) and any("first pose" in t for t in seen["legend"])
    assert "each of the 2 directions (pass 1, pass 2) in its own panel" in reports["model"]


def test_a_route_panel_whose_value_is_the_same_everywhere_says_so(reports):
    import matplotlib.pyplot as plt

    from sensopt.report import figures as F

    seen = reports["route"]
    fig = F.route_directions_figure(seen["xy"], {"m / fog": np.ones(6)}, seen["directions"],
                                    label="witness strength s_p", title="t", diverging=False)
    try:
        shown = [ax for ax in fig.axes if ax.get_visible() and ax.get_xlabel()]
        assert len(shown) == 2 and all("witness strength s_p = 1 at every pose" in ax.get_title() for ax in shown)
    finally:
        plt.close(fig)


def test_report_caption_says_when_the_witness_strength_is_the_same_everywhere(reports):
    assert "the witness strength is 1 at every pose of every case" in reports["flat"]
    assert "the same at every pose" not in reports["captures"]  # the tiny student's witness varies


@pytest.mark.parametrize("study", ["highway", "arterial"])
def test_passes_found_from_the_poses_alone_are_the_studys_directions(study):
    """A user's captures made from the shipped frames carry no study: the route figure finds
    the directions from the poses (the loop closing, the heading turning round), and they
    are the tour's own."""
    from sensopt.captures import read_captures
    from sensopt.report.figures import split_directions
    from sensopt.study.studies import STUDIES_DIR, load_study

    caps = read_captures(STUDIES_DIR / study / "captures.npz")
    k, _ = load_study(study).spec.tour.split(caps.station)
    found = split_directions(caps.pose)
    assert [name for name, _ in found] == ["pass 1", "pass 2"]
    for i, (_, idx) in enumerate(found):
        assert list(idx) == list(np.flatnonzero(k == i))


@pytest.mark.parametrize("truth", [True, None])
def test_tcl_window_figure_says_what_expected_and_the_hatching_mean(truth):
    """issue 24: the T_cl figure said "expected" without saying expected by what, and drew a
    hatched window without a legend entry; without a closed loop "expected" is the nominal
    verdict and the figure says so."""
    import matplotlib.pyplot as plt

    from sensopt.report import figures as F
    from sensopt.sensitivity import CaseBounds, tcl_window

    tol_of = lambda t: TOL * (1.85 / t) ** 2  # noqa: E731
    cases = [CaseBounds("a/fog", -0.5 * TOL, 0.1 * TOL, -0.45 * TOL, 0.05 * TOL, truth)]
    w = tcl_window(cases, tol_of).as_dict() | {"truth": {"a/fog": truth}}
    fig = F.tcl_window_figure(w)
    try:
        ax = fig.axes[0]
        legend = [t.get_text() for t in ax.get_legend().get_texts()]
        assert any(t.startswith("window: every verdict equals its expected one") for t in legend)
        assert "nominal T_cl = 1.85 s" in legend
        words = " ".join(t.get_text() for t in fig.texts)
        if truth is None:
            assert "the nominal verdict: the result has no closed-loop laps" in words
            assert any(t.get_text() == "certified *" for t in ax.texts)
        else:
            assert "the closed-loop truth" in words and "no closed-loop laps" not in words
        assert ax.get_xlabel().startswith("T_cl (s")
    finally:
        plt.close(fig)


def test_certificates_legend_names_the_corridor():
    import matplotlib.pyplot as plt

    from sensopt.report import figures as F
    from test_figures import _case as case

    fig = F.certificates_figure([case("m1", "fog", 1.0, "certified", True)])
    try:
        legend = [t.get_text() for t in fig.legends[0].get_texts()]
        assert "the corridor [-1, 1] (within tol)" in legend and "triangle witness" in legend
        assert "/ tol" in fig.axes[-1].get_xlabel()
    finally:
        plt.close(fig)
