"""A result records its input paths relative to the result file (issue 24, item 2), so it
reads from any folder: `sensopt verify` / `sensopt export` run elsewhere find the inputs
although nothing moved; older results (paths relative to the working folder) still read
from their folder; the sha256s stay the check."""
import json
import shutil

import pytest

from helpers import cli_inputs
from sensopt import cli
from sensopt.core.storage import write_json
from sensopt.export.piece import ExportError, load_inputs
from sensopt.results.records import PATHS_KEY, PATHS_RELATIVE, read_result


@pytest.fixture
def project(tmp_path, monkeypatch):
    """A user's folder with student.pt and caps.npz, certified from inside it with relative
    paths into out/result.json; the test then runs from ``tmp_path / "elsewhere"``."""
    home = tmp_path / "project"
    files = cli_inputs(home)
    monkeypatch.chdir(home)
    assert cli.main(["certify", "--model", "student.pt", "--arch", files["arch"], "--captures", "caps.npz",
                     "--conditions", "fog", "--pieces", "1", "--no-refine", "--window", "off", "--quiet",
                     "--fail-on", "never", "--out", "out/result.json"]) == 0
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    return home


def test_paths_are_recorded_relative_to_the_result_file(project):
    d = json.loads((project / "out" / "result.json").read_text())
    assert d["provenance"][PATHS_KEY] == PATHS_RELATIVE
    assert d["provenance"]["inputs"]["model"]["path"] == "../student.pt"
    assert d["provenance"]["inputs"]["captures"]["path"] == "../caps.npz"


def test_verify_and_export_from_another_folder_find_the_inputs(project, capsys):
    result = project / "out" / "result.json"
    r = read_result(result)
    # export's loader: before, "model student.pt (as the result records it) not found"
    network, caps, record = load_inputs(r, r.case("student/fog"))
    assert caps.sha256 == r.provenance["inputs"]["captures"]["sha256"]
    assert record["model"]["path"] == str(project / "student.pt")
    assert cli.main(["verify", str(result), "--quiet"]) == 0, capsys.readouterr()


def test_a_folder_moved_whole_still_reads(project, tmp_path):
    moved = shutil.move(str(project), str(tmp_path / "moved"))
    r = read_result(f"{moved}/out/result.json")
    _, _, record = load_inputs(r, r.case("student/fog"))
    assert record["model"]["path"].startswith(moved)


def test_an_older_result_reads_from_its_own_folder(project, monkeypatch):
    # written as before: paths relative to the working folder of the run, no input_paths
    r = read_result(project / "out" / "result.json")
    old = r.to_dict()
    old["provenance"] = {k: v for k, v in old["provenance"].items() if k != PATHS_KEY}
    old["provenance"]["inputs"]["model"]["path"] = "student.pt"
    old["provenance"]["inputs"]["captures"]["path"] = "caps.npz"
    write_json(project / "old.json", old)
    monkeypatch.chdir(project)
    r_old = read_result("old.json")
    _, caps, record = load_inputs(r_old, r_old.case("student/fog"))
    assert record["model"]["path"] == "student.pt"
    # a result read back and written again records its paths relative to the new file
    r_old.write(project / "out" / "again.json")
    again = json.loads((project / "out" / "again.json").read_text())["provenance"]
    assert again[PATHS_KEY] == PATHS_RELATIVE and again["inputs"]["model"]["path"] == "../student.pt"


def test_a_file_whose_hash_does_not_match_is_refused(project):
    (project / "student.pt").write_bytes(b"not the network")
    r = read_result(project / "out" / "result.json")
    with pytest.raises(ExportError, match="sha256 .* is not the result's"):
        load_inputs(r, r.case("student/fog"))



def test_report_from_another_folder_reads_the_recorded_captures(project):
    # what `sensopt report` draws the frame figures from when no study is named (before: skipped)
    from sensopt.captures import captures_from_arrays, write_captures
    from sensopt.cli.results import _recorded_captures

    r = read_result(project / "out" / "result.json")
    caps, why = _recorded_captures(r)
    assert why is None and caps.sha256 == r.provenance["inputs"]["captures"]["sha256"]
    write_captures(project / "caps.npz", captures_from_arrays(caps.clear * 0.5, {"fog": caps.clear}))
    caps, why = _recorded_captures(r)  # another file: not drawn from, and said
    assert caps is None and "caps.npz" in why and "sha256" in why


def test_a_result_read_back_and_written_elsewhere_keeps_finding_its_inputs(project):
    r = read_result(project / "out" / "result.json").checked()  # a copy keeps where it was read from
    r.write(project / "deeper" / "again" / "r.json")
    r2 = read_result(project / "deeper" / "again" / "r.json")
    assert r2.provenance["inputs"]["model"]["path"] == "../../student.pt"
    assert r2.input_path(r2.provenance["inputs"]["model"]["path"]) == project / "student.pt"
