"""Nothing dropped in silence (issue 24, item 4): an option that cannot apply as given is a
one-line error (exit 2) before any work, or, where the run still does what was asked under
another name, a printed note that the result records (``parameters.option_notes``)."""
import json

import numpy as np
import pytest

from helpers import cli_fails as fails, cli_inputs, one_line_error, run_cli as run
from sensopt import cli
from sensopt.captures import captures_from_arrays
from sensopt.certification.options import CertifyOptions
from sensopt.certification.spec import profile_notes, study_window
from sensopt.core.params import ParameterError

ARCH = "student:c=2,2;k=3,3;s=2,2;fc=4;in=3x9x11"


@pytest.fixture
def files(tmp_path):
    return cli_inputs(tmp_path)  # 3 poses, stations 5 m apart


def base(files, *extra):
    return ["certify", "--model", str(files["model"]), "--arch", ARCH, "--captures", str(files["captures"]),
            "--pieces", "1", "--no-refine", "--conditions", "fog", "--quiet", "--fail-on", "never", *extra]


def _caps(P, spacing):
    rng = np.random.default_rng(0)
    clear = rng.uniform(size=(P, 3, 9, 11))
    return captures_from_arrays(clear, {"fog": clear * 0.5}, station=np.arange(P) * spacing)


# ------------------------------------------------------------------ the window


def test_a_window_of_every_pose_or_more_is_an_error():
    # before: min(30, 24) and every windowed class quietly became its whole-route class
    caps = _caps(24, 1.0)
    msg = one_line_error("the run has 24 poses", study_window, CertifyOptions(window=30), caps, exc=ParameterError)
    assert "--window" in msg and "off" in msg
    one_line_error("the run has 24 poses", study_window, CertifyOptions(window=24), caps, exc=ParameterError)
    assert study_window(CertifyOptions(window=23), caps) == (23, "set by the user")


def test_window_30_on_the_command_line_exits_2(files, capsys):
    fails(base(files, "--window", "30"), capsys, "window 30", "3 poses")


def test_an_auto_window_longer_than_the_route_is_a_note_the_result_records(files, capsys):
    # auto: ceil(8.94 m/s x 1.85 s / 5 m) = 4 poses, more than the 3 captured
    W, rule = study_window(CertifyOptions(), _caps(3, 5.0))
    assert W is None and "= 4" in rule and "3 poses" in rule and "no windowed classes" in rule
    out = files["dir"] / "r.json"
    rc, _, err = run([a for a in base(files, "--out", str(out)) if a != "--quiet"], capsys)
    assert rc == 0, err
    assert "note: windowed criterion auto" in err
    p = json.loads(out.read_text())["provenance"]["parameters"]
    assert p["window_poses"] is None
    assert any("no windowed classes" in n for n in p["option_notes"])


# ------------------------------------------------------------------ profile classes


def test_a_class_named_by_another_name_is_a_recorded_note(files, capsys):
    # before: rate:1 is the triangle class, folded into its row without a word
    assert profile_notes(("triangle", "rate:0.5"), 10) == []
    notes = profile_notes(("triangle", "rate:1", "segments:1", "segments:10"), 10)
    assert len(notes) == 3 and "rate:1 is the triangle class" in notes[0] and "square" in notes[1]
    assert "10 segments on 10 poses" in notes[2] and profile_notes(("segments:9",), 10) == []
    out = files["dir"] / "r.json"
    argv = base(files, "--window", "off", "--profiles", "triangle,rate:1", "--out", str(out))
    rc, _, err = run([a for a in argv if a != "--quiet"], capsys)
    assert rc == 0, err
    assert "note: profile class rate:1 is the triangle class" in err
    d = json.loads(out.read_text())
    assert any("rate:1" in n for n in d["provenance"]["parameters"]["option_notes"])
    assert "triangle" in d["cases"][0]["classes"]
    rc, out_, _ = run(["show", str(out)], capsys)  # and said again where the result is read
    assert rc in (0, 1, 3) and "note: profile class rate:1 is the triangle class" in out_


def test_a_class_windowed_over_the_whole_route_is_an_error(files, capsys):
    one_line_error("window of 3 covers the whole route", profile_notes, ("triangle@window3",), 3,
                   exc=ParameterError)
    fails(base(files, "--window", "off", "--profiles", "square,triangle@window5"), capsys, "triangle@window5")


@pytest.mark.parametrize("flag, value, needle", [
    ("--profiles", ",,,", "names no profile class"),
    ("--check-solvers", ",,,", "names no back end"),
    ("--check-solvers", "", "names no back end"),
    ("--conditions", ",", "names no condition"),
])
def test_an_empty_list_is_an_error_not_the_defaults(files, capsys, flag, value, needle):
    fails(base(files, flag, value), capsys, flag, needle)


# ------------------------------------------------------------------ flags that would change nothing


def test_flags_that_cannot_apply_are_errors(files, capsys):
    fails(base(files, "--cte-model-error", "envelope"), capsys, "--cte-model-error", "--cte")
    fails(base(files, "--gap", "0.01"), capsys, "--gap", "--no-refine")
    fails(base(files, "--max-pieces", "9"), capsys, "--max-pieces", "--no-refine")
    fails(["demo", "--study", "synthetic", "--cte-model-error", "none"], capsys, "--cte-model-error")
    one_line_error("has its own workers", CertifyOptions, scheduler="tcp://127.0.0.1:9", workers=4,
                   exc=ParameterError)
    assert CertifyOptions(scheduler="local", workers=4).workers == 4


def test_world_commands_refuse_an_empty_list(capsys):
    fails(["world", "falsify", "highway", "--student", "clear-trained", "--condition", "fog",
           "--profiles", ",,,"], capsys, "--profiles", "names no profile class")
    fails(["world", "calibrate", "highway", "--which", ","], capsys, "--which", "names no policy")


def test_world_flags_that_cannot_apply_are_errors(capsys):
    fails(["world", "strengths", "highway", "--against", "sweep.json"], capsys, "--against", "--falsify-beam")
    fails(["world", "strengths", "highway", "--falsify-every", "4"], capsys, "--falsify-every")
    fails(["world", "contract", "highway", "--student", "clear-trained", "--condition", "fog", "--beam", "0",
           "--every", "4"], capsys, "--every", "--beam 0")


def test_report_cte_on_a_result_file_is_an_error(tmp_path, capsys):
    path = tmp_path / "r.json"
    path.write_text("{}")
    fails(["report", str(path), "--cte", "--to", str(tmp_path / "rep")], capsys, "--cte", "study name")


@pytest.fixture
def bounds_csv(tmp_path):
    path = tmp_path / "bounds.csv"
    path.write_text("case,lo,hi\na,-0.001,0.002\nb,-0.003,0.001\n")
    return path


def test_sensitivity_flags_that_cannot_apply_are_errors(bounds_csv, tmp_path, capsys):
    src = str(bounds_csv)
    fails(["window", src, "--profile-class", "square"], capsys, "--profile-class", "CSV")
    fails(["window", src, "--tolerance-models", ","], capsys, "--tolerance-models", "names no")
    fails(["sweep", src, "--grid", "t_cl=0.5:3:4", "--t-cl", "2"], capsys, "--t-cl", "--grid t_cl")
    plot = tmp_path / "s.png"
    fails(["sweep", src, "--grid", "t_cl=2", "--plot", str(plot)], capsys, "--plot", "at least two values")
    assert not plot.exists()
    rc, out, err = run(["sweep", src, "--grid", "t_cl=0.5:3:4", "--speed", "10"], capsys)
    assert rc == 0 and "4 points" in out, err


def test_an_older_result_with_a_whole_route_window_still_verifies(files, tmp_path, capsys):
    # written before a window of every pose was refused: window 3 on 3 poses, the route's classes
    from sensopt.core.storage import write_json

    out = tmp_path / "r.json"
    assert cli.main(base(files, "--window", "off", "--profiles", "square,triangle", "--out", str(out))) == 0
    d = json.loads(out.read_text())
    p = d["provenance"]["parameters"]
    p.pop("option_notes")
    p.update(window_poses=3, window_rule="set by the user")
    p["options"]["window"] = 3
    d.pop("integrity", None)
    write_json(tmp_path / "old.json", d)
    capsys.readouterr()
    rc, out_, err = run(["verify", str(tmp_path / "old.json"), "--quiet"], capsys)
    assert rc == 0 and "stands" in out_, (out_, err)


def test_certify_study_shows_the_classes_asked_for(files, capsys):
    # before: only Table 1 (circle, square, triangle), so no rate:0.2 row was shown
    toml = files["dir"] / "sweep.toml"
    toml.write_text('[inputs]\ncaptures = "caps.npz"\nconditions = ["fog"]\n'
                    f'[[models]]\npath = "student.pt"\narch = "{ARCH}"\n'
                    '[certify]\npieces = 1\nrefine = false\nwindow = "off"\n')
    rc, out, err = run(["certify", "--study", str(toml), "--profiles", "triangle,rate:0.2", "--quiet",
                        "--fail-on", "never"], capsys)
    assert rc == 0, err
    assert "rate:0.2" in out
