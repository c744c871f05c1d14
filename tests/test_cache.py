"""One cache and resume rule (sensopt/core/cache.py) for resume parts, drives, the CTE
criterion's records and the strength sweep: a kept record is taken back only when its file
verifies, this sensopt wrote it and it records the very inputs asked for."""
from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from sensopt.cli import common
from sensopt.core import cache
from sensopt.core.storage import write_json


def test_a_kept_record_is_taken_back_only_under_the_one_rule(tmp_path, monkeypatch):
    e = cache.entry(tmp_path, {"what": "x", "inputs": {"model": "a"}}, prefix="x-")
    calls = []

    def compute():
        calls.append(1)
        return {"value": 3}

    assert cache.cached(e, compute) == {"value": 3} and cache.cached(e, compute) == {"value": 3}
    assert len(calls) == 1  # the second is taken back
    assert cache.load(cache.entry(tmp_path / "none", {"what": "x"})) == (None, None)  # no file: nothing to say
    # a file renamed into another identity's name
    other = cache.entry(tmp_path, {"what": "x", "inputs": {"model": "b"}}, prefix="x-")
    other.path.write_bytes(e.path.read_bytes())
    rec, why = cache.load(other)
    assert rec is None and "other inputs (inputs.model differs" in why
    # edited, and edited then resealed with another identity
    d = json.loads(e.path.read_text())
    d["value"] = 4
    e.path.write_text(json.dumps(d))
    assert cache.load(e)[0] is None and "digest" in cache.load(e)[1]
    d.pop("integrity")
    d[cache.ENTRY]["identity"] = {"what": "y"}
    write_json(e.path, d)
    assert "other inputs" in cache.load(e)[1]
    # written by another sensopt (version or commit)
    cache.store(e, {"value": 3})
    monkeypatch.setattr(cache, "code_version", lambda: {"sensopt": "0.0.0", "commit": "another"})
    rec, why = cache.load(e)
    assert rec is None and why == "was written by another sensopt version or commit"
    lines = []
    assert cache.cached(e, compute, "kept record", lines.append) == {"value": 3} and len(calls) == 2
    assert "another sensopt version" in lines[0]


def test_the_cte_records_cache_keeps_the_rule_the_resume_parts_keep(tmp_path, monkeypatch):
    """The CTE criterion's cache took back any record that read, whichever sensopt wrote it:
    now it is recomputed when another version or commit wrote it, as a resume part is."""
    from sensopt.closedloop import cte
    from sensopt.core.verdict import CERTIFIED

    built = SimpleNamespace(config=SimpleNamespace(name="tiny"), manifest={"digest": "d"})
    monkeypatch.setattr(cte, "lap_models", lambda *a, **k: ["the lap models"])
    monkeypatch.setattr(cte, "_student_sha", lambda built, student: "sha")
    monkeypatch.setattr(cte, "calibrated_t_cl", lambda built, models: {"b_crit": None, "t_cl_s": None})
    calls = []

    def certify_cte(built, student, condition, options, models, parts, log):
        calls.append(condition)
        return {"student": student, "condition": condition, "vacuous": False, "verdict": CERTIFIED,
                "budget_m": 0.5, "certified_worst_cte_m": 0.3, "exhibited_worst_cte_m": 0.2, "margin_m": 0.2,
                "classes": {"triangle": {"certified_worst_cte_m": 0.3, "exhibited_worst_cte_m": 0.2}}}

    monkeypatch.setattr(cte, "certify_cte", certify_cte)
    tri = {"certified": [-0.001, 0.001], "exhibited": [0.0, 0.0], "verdict": CERTIFIED}
    case = {"model": "m", "condition": "fog", "verdict": CERTIFIED, "vacuous": False, "tol": 0.01,
            "classes": {"triangle": tri}}
    for _ in range(2):
        sections = cte.cte_cases(built, [case], cte.CteOptions(), tmp_path)
    assert calls == ["fog"]  # kept, and taken back
    assert sections["m/fog"]["cte"].classes["triangle"].certified_worst_cte_m == 0.3
    assert sections["m/fog"]["lap_mean_calibrated"] is None and "cte" not in case  # the case is not changed
    monkeypatch.setattr(cache, "code_version", lambda: {"sensopt": "0.0.0", "commit": "another"})
    cte.cte_cases(built, [case], cte.CteOptions(), tmp_path)
    assert calls == ["fog", "fog"]
    assert [p.name.split("-")[0] for p in tmp_path.glob("*.json")] == ["cte"]


@pytest.mark.parametrize("prefix, digits", [("", 16), ("drive-", 20)])
def test_the_parts_a_finished_run_removes_are_the_ones_the_rule_names(tmp_path, prefix, digits):
    e = cache.entry(tmp_path, {"case": 1}, prefix=prefix, digits=digits)
    assert common._PART.fullmatch(e.name)
    assert not common._PART.fullmatch(f"{prefix}{e.key}x.json")
