"""Output that explains itself (issue 24, item 3): the tables define their columns and give
metres where the README speaks metres, the summary says what is true of a violated case,
a command that exits 1 or 3 says why, the report states only what its result holds."""
from __future__ import annotations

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
