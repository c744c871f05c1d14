"""Typed, versioned results: one reader, a shipped JSON Schema, exit codes, show, --csv, --out -."""
from __future__ import annotations

import csv
import importlib.util
import io
import json

import pytest

from helpers import CLI_ARCH, SELF_CONTRADICTIONS, cli_inputs
from sensopt import cli
from sensopt.results.records import (KIND, SCHEMA_VERSION, ResultError, StudyResult, json_schema, read_result, schema_path)
from sensopt.core.storage import write_json


@pytest.fixture(scope="module")
def certified(tmp_path_factory):
    """A real certificate of the tiny student (2 pieces, three classes and a rate class)."""
    folder = tmp_path_factory.mktemp("results")
    files = cli_inputs(folder)
    out = folder / "r.json"
    argv = ["certify", "--model", str(files["model"]), "--arch", CLI_ARCH, "--captures", str(files["captures"]),
            "--pieces", "2", "--profiles", "square,triangle,rate:0.5", "--window", "off", "--quiet",
            "--out", str(out), "--csv", str(folder / "r.csv")]
    rc = cli.main(argv)
    return {"path": out, "csv": folder / "r.csv", "rc": rc, "argv": argv, "dir": folder, "files": files}


def test_a_written_result_reads_back_typed_and_loses_nothing(certified):
    doc = json.loads(certified["path"].read_text())
    assert doc["schema_version"] == SCHEMA_VERSION and doc["kind"] == KIND
    r = read_result(certified["path"])
    assert [c.name for c in r.cases] == [f"student/{k}" for k in ("clear", "fog", "night")]
    fog = r.case("student/fog")
    assert set(fog.classes) >= {"circle", "square", "triangle", "rate:0.5"}
    t = fog.classes["triangle"]
    assert t.certified[0] <= t.exhibited[0] <= t.exhibited[1] <= t.certified[1]
    assert len(t.witness_lo) == fog.poses == 3 and t.gap >= 0
    assert r.tolerance_inputs().t_cl == 1.85
    doc.pop("integrity")
    again = r.to_dict()
    for case, back in zip(doc["cases"], again["cases"]):  # every field kept, in value
        assert json.loads(json.dumps(back)) == json.loads(json.dumps(case))
    assert StudyResult.from_dict(again).to_dict() == again


def test_the_shipped_schema_is_the_generated_one_and_a_real_result_validates(certified):
    jsonschema = pytest.importorskip("jsonschema")
    shipped = json.loads(schema_path().read_text())
    assert shipped == json_schema(), "regenerate: python -m sensopt.results.records > sensopt/results/schema/result-v1.json"
    doc = json.loads(certified["path"].read_text())
    jsonschema.validate(doc, shipped)
    doc["cases"][1]["classes"]["triangle"]["certified"] = [0.1]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(doc, shipped)


@pytest.mark.parametrize("change, needle", [
    (lambda d: d.pop("schema_version"), "no schema_version"),
    (lambda d: d.update(schema_version=0), "schema_version 0"),
    (lambda d: d.update(schema_version=SCHEMA_VERSION + 1), "newer sensopt"),
    (lambda d: d.update(kind="sensopt.window"), "not a certificate"),
    (lambda d: d["cases"][1].pop("verdict"), "case 2 (student/fog): no field 'verdict'"),
    (lambda d: d["cases"][1]["classes"]["triangle"].update(certified="wide"), "class 'triangle': certified"),
    (lambda d: d["cases"][1]["classes"]["square"].update(witness_hi=[0.5, 2.0, 0.1]), "witness_hi"),
    (lambda d: d["cases"][2].update(tol=float("nan")), "tol must be a finite number"),
])
def test_every_reader_refuses_a_foreign_result_in_one_line(certified, tmp_path, capsys, change, needle):
    doc = json.loads(certified["path"].read_text())
    doc.pop("integrity")
    change(doc)
    bad = write_json(tmp_path / "bad.json", doc)  # sealed: only the content is foreign
    with pytest.raises(ResultError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        read_result(bad)
    for argv in (["show", str(bad)], ["window", str(bad)], ["whatif", str(bad), "--t-cl", "2"],
                 ["sweep", str(bad), "--grid", "t_cl=1:2:3"]):
        rc = cli.main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1 and needle.split(":")[0] in err, (argv, err)


def test_exit_code_follows_the_verdicts(certified, capsys):
    r = read_result(certified["path"])
    verdicts = {c.verdict for c in r.cases if not c.vacuous}
    expect = 1 if "violated" in verdicts else 3 if verdicts & {"inconclusive", "timeout"} else 0
    assert certified["rc"] == expect
    assert cli.main(["show", str(certified["path"])]) == expect
    assert cli.main(["show", str(certified["path"]), "--fail-on", "never"]) == 0
    cases = [c.to_dict() for c in r.cases]
    assert cli.exit_code(cases, "violated") == (1 if "violated" in verdicts else 0)
    fake = [{"vacuous": True, "verdict": "violated"}, {"vacuous": False, "verdict": "certified"}]
    assert cli.exit_code(fake) == 0  # a vacuous row never decides
    fake.append({"vacuous": False, "verdict": "timeout"})
    assert cli.exit_code(fake) == 3 and cli.exit_code(fake, "violated") == 0
    fake[1]["cte"] = {"verdict": "violated"}  # the CTE criterion counts too
    assert cli.exit_code(fake) == 1
    capsys.readouterr()


def test_show_reprints_the_tables_without_torch(certified):
    import subprocess
    import sys

    code = ("import sys; from sensopt.cli import main; rc = main(['show', sys.argv[1]]); "
            "assert 'torch' not in sys.modules, 'show imported torch'; sys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code, str(certified["path"])], capture_output=True, text=True)
    assert p.returncode == certified["rc"], p.stderr
    assert "student" in p.stdout and "triangle" in p.stdout and "rate:0.5" in p.stdout


@pytest.mark.parametrize("command", [["window", "--tolerance-models", "linear"], ["whatif", "--t-cl", "2"],
                                     ["sweep", "--grid", "t_cl=1:2:3"]])
def test_commands_on_a_result_evaluate_no_network_and_import_no_torch(certified, command):
    import subprocess
    import sys

    code = ("import sys; from sensopt.cli import main; rc = main([sys.argv[1], sys.argv[2]] + sys.argv[3:]); "
            "assert 'torch' not in sys.modules, 'imported torch'; sys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code, command[0], str(certified["path"]), *command[1:]],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


def test_csv_is_one_row_per_case_and_class(certified):
    rows = list(csv.DictReader(io.StringIO(certified["csv"].read_text())))
    r = read_result(certified["path"])
    assert len(rows) == sum(len(c.classes) for c in r.cases)
    assert list(rows[0]) == list(StudyResult.COLUMNS)
    fog = next(x for x in rows if x["condition"] == "fog" and x["class"] == "triangle")
    t = r.case("student/fog").classes["triangle"]
    assert float(fog["certified_lo"]) == t.certified[0] and float(fog["exhibited_hi"]) == t.exhibited[1]
    assert float(fog["certified_lo_rel"]) == pytest.approx(t.certified[0] / r.tol)


def test_out_dash_writes_the_json_to_stdout_and_tables_to_stderr(certified, capsys):
    argv = [a for a in certified["argv"]]
    i = argv.index("--out")
    argv[i + 1] = "-"
    del argv[argv.index("--csv"):argv.index("--csv") + 2]
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    assert rc == certified["rc"]
    doc = json.loads(out)  # nothing but the JSON on stdout
    assert doc["schema_version"] == SCHEMA_VERSION and "triangle" in err
    assert not (certified["dir"] / "-").exists()
    from sensopt.core.storage import verify

    verify(doc, "stdout")  # sealed like a file


def test_report_writes_the_folder_from_a_result(certified, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    folder = tmp_path / "rep"
    assert cli.main(["report", str(certified["path"]), "--to", str(folder), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert (folder / "report.md").exists() and (folder / "report.html").exists()
    assert (folder / "figures" / "certificates.png").exists()
    md = (folder / "report.md").read_text()
    assert "Table 1" in md and "Skipped figures" in md  # the route: these captures have no poses
    # no study, but the frames are at hand: the result's recorded captures, hash-checked (issue 24)
    assert (folder / "figures" / "family_strip.png").exists() and "no study to read frames" not in out
    html = (folder / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(list((folder / "figures").glob("*.png")))


# ----- a certificate checks itself on every read (digest or not) -------------------------------
@pytest.mark.parametrize("change, needle", [c[1:] for c in SELF_CONTRADICTIONS], ids=[c[0] for c in SELF_CONTRADICTIONS])
def test_a_resealed_result_that_contradicts_itself_is_refused_by_every_reader(certified, tmp_path, capsys,
                                                                              change, needle):
    import re

    from sensopt.results.records import InconsistentResult

    doc = json.loads(certified["path"].read_text())
    doc.pop("integrity")
    change(doc)
    bad = write_json(tmp_path / "bad.json", doc)  # resealed: the digest matches the edit
    with pytest.raises(ResultError, match=re.escape(needle)) as info:
        read_result(bad)
    assert isinstance(info.value, InconsistentResult) and "\n" not in str(info.value)
    readers = [["show", str(bad)], ["show", str(bad), "--trust-edited"], ["window", str(bad)],
               ["whatif", str(bad), "--t-cl", "2"], ["sweep", str(bad), "--grid", "t_cl=1:2:3"],
               ["report", str(bad), "--to", str(tmp_path / "rep"), "--quiet"]]
    if importlib.util.find_spec("onnx") is not None:  # export says a missing onnx first
        readers.append(["export", str(bad), "--case", "student/fog", "--pose", "0", "--piece", "0",
                        "--to", str(tmp_path / "x")])
    for argv in readers:
        rc = cli.main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1 and needle in err, (argv, err)
    assert not (tmp_path / "rep").exists() and not (tmp_path / "x").exists()


def test_the_self_check_reads_every_consistent_writer_output(certified):
    """The writers (certify in process, --csv, the typed records) produce what the self-check
    takes: the record read back and written again reads again."""
    r = read_result(certified["path"])
    again = StudyResult.from_dict(json.loads(json.dumps(r.to_dict())))
    assert again.to_dict() == r.to_dict()


# ----- the closed loop's sections, typed ----------------------------------------------------
LOOP = {"student": "student", "condition": "fog", "passed": False, "verdict": "fail", "laps": [{"steps": 8}],
        "worst_cte_m": 0.9, "worst_cte_after_1s_m": None, "seconds": 2}
DRIVEN = {"summary": "confirmed by driving square at s* = 0.60", "condition_passed": True, "between_test_cases": True,
          "driven": [{"class": "square", "side": "hi", "s_range": [0.6, 0.6], "s_star": 0.6, "passed": False,
                      "verdict": "fail", "worst_cte_m": 0.9, "worst_cte_after_1s_m": 0.8}]}
CTE = {"student": "student", "condition": "fog", "vacuous": False, "verdict": "violated", "budget_m": 0.5,
       "certified_worst_cte_m": 0.7, "exhibited_worst_cte_m": 0.6, "driven_worst_cte_m": 0.65,
       "driven_leaves_lane": True, "margin_m": -0.2, "classes": {"triangle": {
           "certified_worst_cte_m": 0.7, "exhibited_worst_cte_m": 0.6, "gap_m": 0.1, "direction": "forward",
           "driven": {"passed": False, "verdict": "fail", "margin_m": -0.15, "worst_cte_m": 0.65, "fail_step": 7,
                      "steps": 8}, "tick": 3}},
       "nonlinear": None, "laps": [], "an_extra": [1, 2]}


def test_the_closed_loops_sections_are_typed_records_of_the_very_json(certified):
    """closed_loop, driven and cte were dicts the CLI edited in place; now typed records
    (sensopt.results.sections) that read and write exactly the JSON, nulls and ints kept."""
    from sensopt.results.records import CaseRecord

    r = read_result(certified["path"])
    fog = r.case("student/fog")
    case = fog.with_sections(closed_loop=LOOP, driven=DRIVEN, cte=CTE)
    assert fog.closed_loop is None and "cte" not in fog.other  # a new record: the old one is as it was
    assert case.closed_loop.passed is False and case.closed_loop.worst_cte_after_1s_m is None
    assert case.closed_loop.outcome == "fail" and not case.closed_loop.passed_beyond_margin
    w = case.driven.driven[0]
    assert (w.profile_class, w.s_range, w.outcome) == ("square", (0.6, 0.6), "fail")
    assert case.driven.cell() == "confirmed by driving square at s* = 0.60 \u2021"
    tri = case.cte.classes["triangle"]
    assert case.cte.verdict == "violated" and tri.driven.leaves_lane and tri.other["tick"] == 3
    again = CaseRecord.from_dict(json.loads(json.dumps(case.to_dict())), "case", r.tol)
    assert json.dumps(again.to_dict()) == json.dumps(case.to_dict())  # the same keys, in the same order
    assert again.to_dict()["closed_loop"] == LOOP and again.to_dict()["cte"] == CTE
    assert json.dumps(again.to_dict()["cte"]) == json.dumps(CTE)
    with pytest.raises(ResultError, match="closed_loop: passed must be true or false"):
        fog.with_sections(closed_loop={"passed": "yes"})
    with pytest.raises(ResultError, match=r"cte: verdict 'certified', but its certified worst"):
        fog.with_sections(cte={**CTE, "verdict": "certified"})
    with pytest.raises(ResultError, match=r"driven: driven\[0\]: s_range must be \[lo, hi\]"):
        fog.with_sections(driven={**DRIVEN, "driven": [{"s_range": [0.6]}]})


def test_show_json_prints_the_result_as_it_was_written(certified, capsys):
    """show --json rewrote a result's cases in the reader's own key order; now as written."""
    doc = json.loads(certified["path"].read_text())
    doc.pop("integrity")
    cli.main(["show", "--json", str(certified["path"]), "--fail-on", "never"])
    assert capsys.readouterr().out == json.dumps(doc, indent=1) + "\n"


def test_joining_the_closed_loop_makes_a_new_result_and_changes_none(certified):
    from sensopt.closedloop.cases import join_closed_loop

    r = read_result(certified["path"])
    before = json.dumps(r.to_dict())
    loop = {"cases": {"student/fog": {**LOOP, "traces": [[0.0, 0.1]]}}}
    new = join_closed_loop(r, loop)
    assert json.dumps(r.to_dict()) == before
    assert new.case("student/fog").closed_loop.to_dict() == LOOP  # without its traces
    assert new.case("student/night").closed_loop is None and new.to_dict()["cases"][2]["closed_loop"] is None
    assert list(new.to_dict()["cases"][1])[-1] == "closed_loop"
