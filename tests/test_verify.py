"""``sensopt verify``: a certificate re-derived from its hash-checked inputs, in one line."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from helpers import CLI_ARCH, SELF_CONTRADICTIONS, cli_inputs, state_dict
from sensopt import cli
from sensopt.core.storage import write_json

HIGHWAY = Path(__file__).resolve().parents[1] / "studies" / "highway"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A real certificate of the tiny student (2 pieces, three classes and a rate class)."""
    folder = tmp_path_factory.mktemp("verify")
    files = cli_inputs(folder)
    out = folder / "r.json"
    argv = ["certify", "--model", str(files["model"]), "--arch", CLI_ARCH, "--captures", str(files["captures"]),
            "--pieces", "2", "--profiles", "square,triangle,rate:0.5", "--window", "off", "--quiet",
            "--out", str(out)]
    assert cli.main(argv) in (0, 1, 3)
    return {"path": out, "doc": json.loads(out.read_text()), "files": files, "dir": folder}


def resealed(tiny, tmp_path, edit, name="edited.json") -> Path:
    """The tiny certificate edited by ``edit`` and sealed again (its digest matches)."""
    doc = json.loads(json.dumps(tiny["doc"]))
    doc.pop("integrity")
    edit(doc)
    return write_json(tmp_path / name, doc)


def verify_line(argv, capsys) -> tuple:
    """(exit code, the one line on stdout, stderr)."""
    rc = cli.main(["verify", *map(str, argv)])
    out, err = capsys.readouterr()
    lines = out.strip().splitlines()
    assert len(lines) == (1 if rc in (0, 1) else 0), out
    return rc, (lines[0] if lines else ""), err


def test_a_real_certificate_stands(tiny, capsys):
    rc, line, err = verify_line([tiny["path"], "--quiet"], capsys)
    assert rc == 0 and err == "", err
    assert line.startswith(f"{tiny['path']}: the certificate stands: 3 cases and 12 classes re-derived "
                           "(crown, 2 pieces, stride 1), 24 witnesses replayed"), line
    assert "not re-checked" not in line


@pytest.mark.parametrize("change, needle", [c[1:] for c in SELF_CONTRADICTIONS], ids=[c[0] for c in SELF_CONTRADICTIONS])
def test_a_self_contradicting_certificate_does_not_stand(tiny, tmp_path, capsys, change, needle):
    bad = resealed(tiny, tmp_path, change)
    rc, line, _ = verify_line([bad, "--quiet"], capsys)
    assert rc == 1, line
    assert line.startswith(f"{bad}: the certificate does not stand: ") and needle in line, line


def _tighten(d):
    """A coherent lie: the fog case's triangle shown and proved 0.1 closer to zero below
    (still violated; the self-check cannot tell)."""
    k = d["cases"][1]["classes"]["triangle"]
    for key in ("certified", "exhibited"):
        k[key][0] += 0.1
        k[key + "_rel"] = [v / d["tol"] for v in k[key]]


def _drop_class(d):
    del d["cases"][1]["classes"]["rate:0.5"]


COHERENT_LIES = [
    ("tightened", _tighten, "case 2 (student/fog): class 'triangle': certified ["),
    ("another witness", lambda d: d["cases"][1]["classes"]["square"].update(witness_lo=[0.0, 0.0, 0.0]),
     "case 2 (student/fog): class 'square': witness_lo replays to "),
    ("a witness outside its class", lambda d: d["cases"][1]["classes"]["square"].update(witness_hi=[0.0, 0.5, 1.0]),
     "case 2 (student/fog): class 'square': witness_hi is not a member of the class (one strength for the whole road)"),
    ("pieces", lambda d: d["provenance"]["parameters"].update(pieces=64),
     "provenance.parameters.pieces: recorded 64, the recorded options give 2"),
    ("a class left out", _drop_class, "case 2 (student/fog): no class 'rate:0.5', which the recorded options certify"),
]


@pytest.mark.parametrize("change, needle", [c[1:] for c in COHERENT_LIES], ids=[c[0] for c in COHERENT_LIES])
def test_a_coherent_lie_is_found_by_re_deriving_it(tiny, tmp_path, capsys, change, needle):
    from sensopt.results.records import read_result

    bad = resealed(tiny, tmp_path, change)
    read_result(bad)  # it agrees with itself
    rc, line, _ = verify_line([bad, "--quiet"], capsys)
    assert rc == 1 and f"does not stand: {needle}" in line, line


def test_the_tightened_bound_is_named_with_both_intervals_and_the_replay_disagrees_too(tiny, tmp_path):
    import sensopt

    v = sensopt.verify(resealed(tiny, tmp_path, _tighten))
    assert not v.stands
    assert re.search(r"certified \[-?[\d.e-]+, [\d.e-]+\], re-derived \[-?[\d.e-]+, [\d.e-]+\], which it does not hold",
                     v.first), v.first
    assert any("witness_lo replays to" in d for d in v.discrepancies), v.discrepancies
    assert "more discrepanc" in v.line()


def test_inputs_that_are_missing_or_not_the_recorded_ones_are_bad_input(tiny, tmp_path, capsys):
    model = tiny["files"]["model"]
    moved = tmp_path / "moved.pt"
    shutil.copyfile(model, moved)
    saved = model.read_bytes()
    try:
        model.unlink()
        rc, _, err = verify_line([tiny["path"]], capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "not found: pass --model" in err, err
        import torch

        torch.save(state_dict(CLI_ARCH, seed=7), model)  # another network in its place
        rc, _, err = verify_line([tiny["path"]], capsys)
        assert rc == 2 and "sha256" in err and "is not the result's" in err, err
    finally:
        model.write_bytes(saved)
    rc, line, _ = verify_line([tiny["path"], "--model", moved, "--quiet"], capsys)  # the moved file
    assert rc == 0 and "the certificate stands" in line, line
    rc, _, err = verify_line([tiny["path"], "--captures", tmp_path / "nowhere.npz"], capsys)
    assert rc == 2 and "nowhere.npz" in err, err
    no_options = resealed(tiny, tmp_path, lambda d: d["provenance"]["parameters"].pop("options"))
    rc, _, err = verify_line([no_options], capsys)
    assert rc == 2 and "no provenance.parameters.options" in err, err
    rc, _, err = verify_line([tmp_path / "missing.json"], capsys)
    assert rc == 2 and "missing.json" in err, err


def test_sections_it_does_not_re_derive_are_named(tiny, tmp_path, capsys):
    def sections(d):
        fog = d["cases"][1]
        fog["closed_loop"] = {"passed": False, "laps": []}
        fog["driven"] = {"summary": "leaves the lane", "between_test_cases": False}
        fog["cte"] = {"verdict": "inconclusive", "budget_m": 0.5, "certified_worst_cte_m": 0.7, "margin_m": -0.2,
                      "driven_leaves_lane": False,
                      "classes": {"triangle": {"certified_worst_cte_m": 0.7, "exhibited_worst_cte_m": 0.3}}}

    rc, line, _ = verify_line([resealed(tiny, tmp_path, sections), "--quiet"], capsys)
    assert rc == 0, line
    assert line.split("; not re-checked: ")[1].startswith(
        "closed-loop laps of 1 cases (no built study to compare them with), driven witnesses of 1 cases "
        "(drive them again: certify --drive), CTE sections of 1 cases (certify --cte again)"), line


def test_the_python_verb_returns_a_typed_record(tiny, tmp_path):
    import sensopt

    assert "verify" in sensopt.__all__ and "Verification" in sensopt.__all__
    v = sensopt.verify(tiny["path"])
    assert isinstance(v, sensopt.Verification) and v.stands and v.first is None
    assert (v.cases, v.classes, v.witnesses) == (3, 12, 24) and v.seconds > 0
    assert v.as_dict()["stands"] is True and v.line() == v.line().strip()
    bad = sensopt.verify(resealed(tiny, tmp_path, SELF_CONTRADICTIONS[0][1]))
    assert not bad.stands and SELF_CONTRADICTIONS[0][2] in bad.first


def test_a_small_highway_certificate_is_re_checked_with_its_closed_loop(tmp_path, capsys):
    """The shipped highway study's mixed-trained student in fog, every 36th pose, 2 pieces:
    it stands, with its closed-loop laps compared with the study's; edited laps do not."""
    if not (HIGHWAY / "manifest.json").exists():
        pytest.skip("no shipped highway study")
    out = tmp_path / "hw.json"
    rc = cli.main(["certify", "--model", str(HIGHWAY / "mixed-trained.pt"), "--arch", "s_mixed_84x28",
                   "--captures", str(HIGHWAY / "captures.npz"), "--conditions", "fog", "--stride", "36",
                   "--pieces", "2", "--no-refine", "--window", "off", "--profiles", "triangle",
                   "--closed-loop", str(HIGHWAY / "closedloop.json"), "--quiet", "--out", str(out)])
    capsys.readouterr()
    assert rc == 0
    doc = json.loads(out.read_text())
    doc.pop("integrity")
    doc["study"] = "highway"  # as demo and certify --drive record it
    write_json(out, doc)
    rc, line, _ = verify_line([out, "--quiet"], capsys)
    assert rc == 0, line
    assert "the certificate stands: 1 cases and 3 classes re-derived (crown, 2 pieces, stride 36, " \
           "no branch and bound), 6 witnesses replayed; closed-loop laps of 1 cases are study highway's" in line
    doc["cases"][0]["closed_loop"]["passed"] = not doc["cases"][0]["closed_loop"]["passed"]
    write_json(out, doc)
    rc, line, _ = verify_line([out, "--quiet"], capsys)
    assert rc == 1 and "case 1 (mixed-trained/fog): closed_loop is not study highway's record" in line, line
