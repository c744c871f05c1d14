"""Values in units of tol are attributes of the records (issue 24, item 6): a class's
``certified_rel``, ``exhibited_rel``, ``gap_rel``, a case's (its triangle class's), read from
files that record them (checked) and from files that do not (computed), and never a record
that contradicts itself."""
import copy
import json

import pytest

from helpers import cli_inputs
from sensopt import cli
from sensopt.results.checks import InconsistentResult
from sensopt.results.records import StudyResult, json_schema, schema_path


@pytest.fixture(scope="module")
def doc(tmp_path_factory):
    files = cli_inputs(tmp_path_factory.mktemp("rel"))
    out = files["dir"] / "r.json"
    assert cli.main(["certify", "--model", str(files["model"]), "--arch", files["arch"], "--captures",
                     str(files["captures"]), "--pieces", "2", "--no-refine", "--window", "off", "--quiet",
                     "--fail-on", "never", "--out", str(out)]) == 0
    return json.loads(out.read_text())


def test_tol_units_are_attributes_of_class_and_case(doc):
    result = StudyResult.from_dict(copy.deepcopy(doc))
    case = next(c for c in result.cases if not c.vacuous)
    tol = case.tol
    for k in case.classes.values():
        assert k.tol == tol
        assert k.certified_rel == pytest.approx(tuple(v / tol for v in k.certified), rel=1e-12)
        assert k.exhibited_rel == pytest.approx(tuple(v / tol for v in k.exhibited), rel=1e-12)
        assert k.gap_rel == pytest.approx(k.gap / tol, rel=1e-12)
        assert k.initial_certified_rel == pytest.approx(tuple(v / tol for v in k.initial_certified), rel=1e-12)
        assert k.worst_rel() == pytest.approx(k.worst() / tol, rel=1e-12)
    tri = case.classes["triangle"]
    assert case.certified_rel == tri.certified_rel and case.exhibited_rel == tri.exhibited_rel
    assert case.gap_rel == tri.gap_rel
    # the file keeps them, as written
    again = result.to_dict()["cases"][1]["classes"]["triangle"]
    assert again["certified_rel"] == pytest.approx(list(tri.certified_rel)) and "gap_rel" in again


def test_a_file_without_them_reads_and_is_written_back_as_it_was(doc):
    old = copy.deepcopy(doc)  # an older writer's file: no *_rel fields in the classes
    for c in old["cases"]:
        for k in c["classes"].values():
            for key in ("certified_rel", "exhibited_rel", "gap_rel"):
                k.pop(key)
    result = StudyResult.from_dict(copy.deepcopy(old))
    tri = result.cases[1].classes["triangle"]
    assert tri.certified_rel == pytest.approx(tuple(v / result.tol for v in tri.certified), rel=1e-12)
    written = result.to_dict()["cases"][1]["classes"]["triangle"]
    assert "certified_rel" not in written and list(written) == list(old["cases"][1]["classes"]["triangle"])


@pytest.mark.parametrize("key, value", [("certified_rel", [-1.0, 1.0]), ("gap_rel", 0.5)])
def test_a_class_whose_tol_units_contradict_it_is_refused(doc, key, value):
    bad = copy.deepcopy(doc)
    bad["cases"][1]["classes"]["triangle"][key] = value
    with pytest.raises(InconsistentResult, match=f"{key} .* is not {key[:-4]} / tol"):
        StudyResult.from_dict(bad)


def test_the_shipped_schema_declares_them():
    assert json.loads(schema_path().read_text()) == json_schema()
    props = json_schema()["$defs"]["ClassOutcome"]["properties"]
    assert {"certified_rel", "exhibited_rel", "gap_rel"} <= set(props)
