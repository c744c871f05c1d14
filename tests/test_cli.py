"""The command line in-process: certify, bounds, their errors, and resuming a run."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

import sensopt.certification.run
from sensopt import cli
from sensopt.network.architecture import parse_arch
from sensopt.captures import captures_from_arrays, read_captures, write_captures
from sensopt.certification.run import certify_study
from sensopt.vehicle.inputs import ToleranceInputs, linear_tolerance
from helpers import CLI_ARCH, cli_fails as fails, cli_inputs, run_cli as run

ARCH = CLI_ARCH
CONDITIONS = ("fog", "night")
P = 3


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture
def files(tmp_path):
    return cli_inputs(tmp_path)


def base(files, command="certify", *extra):
    """A command on the tiny inputs; certify exits 0 whatever its verdicts (``--fail-on
    never``) so that a test reads the exit code as "did the work": the verdict codes have
    their own tests (``test_exit_code_follows_the_verdicts``)."""
    verdicts = ["--fail-on", "never"] if command == "certify" else []
    return [command, "--model", str(files["model"]), "--arch", ARCH,
            "--captures", str(files["captures"]), "--pieces", "3", "--quiet", *verdicts, *extra]


# ------------------------------------------------------------------ certify


def test_certify_prints_every_condition_and_the_vacuous_clear_row(files, capsys):
    rc, out, err = run(base(files), capsys)
    assert rc == 0, err
    lines = out.split("\n\n")[0].splitlines()  # the first table; the classes table follows
    head = lines[0].split()
    assert head[:2] == ["model", "condition"]
    rows = {line.split()[1]: line for line in lines[2:] if line.startswith("student ")}
    assert set(rows) == {"clear", *CONDITIONS}
    assert "\u2020" in rows["clear"]  # marked vacuous
    assert "certified" in rows["clear"]
    assert any(line.startswith("\u2020 vacuous") for line in lines)
    assert f"tol = {linear_tolerance():.6f}" in out


def test_certify_json_provenance(files, capsys):
    out = files["dir"] / "res" / "cert.json"
    rc, _, err = run(base(files, "certify", "--out", str(out), "--stride", "1"), capsys)
    assert rc == 0, err
    assert not out.with_name(out.name + ".parts").exists()  # finished: parts cleaned up
    d = json.loads(out.read_text())
    prov = d["provenance"]
    inputs = prov["inputs"]
    assert inputs["model"]["sha256"] == sha256(files["model"])
    assert inputs["captures"]["sha256"] == sha256(files["captures"])
    assert inputs["model"]["arch"] == parse_arch(ARCH).spec()
    params = prov["parameters"]
    assert params["pieces"] == 3 and params["stride"] == 1
    assert params["tolerance_inputs"] == ToleranceInputs().as_dict()
    assert params["tol"] == pytest.approx(linear_tolerance(), rel=1e-15)
    assert d["tol"] == params["tol"]
    assert params["conditions"] == ["clear", *CONDITIONS]
    assert params["poses"] == P
    for key in ("sensopt", "python", "torch", "numpy"):
        assert key in prov["versions"]
    assert set(prov["git"]) == {"commit", "dirty"}
    cases = {c["condition"]: c for c in d["cases"]}
    assert set(cases) == {"clear", *CONDITIONS}
    assert cases["clear"]["vacuous"] and not cases["fog"]["vacuous"]
    for c in cases.values():
        assert c["poses"] == P and c["bounds"]["pieces"] == 3
        for cls in ("circle", "square", "triangle"):
            k = c["classes"][cls]
            lo, hi = k["certified"]
            assert lo <= k["exhibited"][0] <= k["exhibited"][1] <= hi
            assert k["certified_rel"][1] == pytest.approx(hi / d["tol"])


def test_t_cl_override_changes_tol(files, capsys):
    a, b = files["dir"] / "a.json", files["dir"] / "b.json"
    assert run(base(files, "certify", "--out", str(a), "--conditions", "fog"), capsys)[0] == 0
    assert run(base(files, "certify", "--out", str(b), "--conditions", "fog", "--t-cl", "3.7"),
               capsys)[0] == 0
    da, db = json.loads(a.read_text()), json.loads(b.read_text())
    assert db["provenance"]["parameters"]["tolerance_inputs"]["t_cl"] == 3.7
    assert db["tol"] == pytest.approx(linear_tolerance(ToleranceInputs(t_cl=3.7)), rel=1e-15)
    assert db["tol"] == pytest.approx(da["tol"] / 4, rel=1e-12)  # 1 / T_cl^2
    assert db["cases"][0]["tol"] == db["tol"]
    assert [c["condition"] for c in db["cases"]] == ["fog"]  # --conditions: no clear row


def test_stride_selects_poses(files, capsys):
    out = files["dir"] / "s.json"
    assert run(base(files, "certify", "--out", str(out), "--stride", "2"), capsys)[0] == 0
    d = json.loads(out.read_text())
    assert d["provenance"]["parameters"]["poses"] == 2  # poses 0 and 2 of 3
    assert all(c["poses"] == 2 for c in d["cases"])


# ------------------------------------------------------------------ bounds


def test_bounds_writes_an_npz_with_per_condition_arrays(files, capsys):
    out = files["dir"] / "b" / "bounds.npz"
    rc, stdout, err = run(base(files, "bounds", "--out", str(out)), capsys)
    assert rc == 0, err
    assert f"wrote {out}" in stdout
    with np.load(out, allow_pickle=False) as z:
        keys = set(z.files)
        for name in CONDITIONS:
            for k in ("a", "b", "lo", "hi", "lin_lo", "lin_hi", "f0", "f1", "dev_lo", "dev_hi"):
                assert f"{name}/{k}" in keys
            assert z[f"{name}/lo"].shape == (P, 3)
            assert z[f"{name}/lin_hi"].shape == (P, 3, 2)
            assert np.all(z[f"{name}/lo"] <= z[f"{name}/hi"])
            assert np.allclose(z[f"{name}/dev_hi"], z[f"{name}/hi"] - z[f"{name}/f0"][:, None])
        prov = json.loads(str(z["provenance_json"]))
    assert prov["inputs"]["model"]["sha256"] == sha256(files["model"])
    assert prov["inputs"]["captures"]["sha256"] == sha256(files["captures"])
    assert prov["parameters"]["pieces"] == 3
    assert prov["parameters"]["conditions"] == list(CONDITIONS)
    assert "versions" in prov and "git" in prov


def test_bounds_conditions_subset(files, capsys):
    out = files["dir"] / "night.npz"
    assert run(base(files, "bounds", "--out", str(out), "--conditions", "night"), capsys)[0] == 0
    with np.load(out) as z:
        assert not any(k.startswith("fog/") for k in z.files)
        assert "night/lo" in z.files


# ------------------------------------------------------------------ errors


@pytest.mark.parametrize("command", ["certify", "bounds"])
def test_missing_model_file(files, capsys, command):
    argv = base(files, command, "--out", str(files["dir"] / "x.out"))
    argv[argv.index("--model") + 1] = str(files["dir"] / "nope.pt")
    fails(argv, capsys, "nope.pt", "not found")


@pytest.mark.parametrize("command", ["certify", "bounds"])
def test_wrong_arch_names_the_tensor_and_both_shapes(files, capsys, command):
    argv = base(files, command, "--out", str(files["dir"] / "x.out"))
    argv[argv.index("--arch") + 1] = "student:c=3,2;k=3,3;s=2,2;fc=4;in=3x9x11"
    fails(argv, capsys, "conv.0.weight", "(3, 3, 3, 3)", "(2, 3, 3, 3)")


@pytest.mark.parametrize("command", ["certify", "bounds"])
def test_captures_with_nan(files, capsys, command):
    bad = files["dir"] / "nan.npz"
    clear = np.random.default_rng(0).uniform(size=(P, 3, 9, 11))
    fog = clear.copy()
    fog[1, 0, 2, 3] = np.nan
    np.savez(bad, clear=clear, fog=fog)
    argv = base(files, command, "--out", str(files["dir"] / "x.out"))
    argv[argv.index("--captures") + 1] = str(bad)
    fails(argv, capsys, "nan.npz", "NaN")


def _small_frames(files):
    small = files["dir"] / "small.npz"
    clear = np.random.default_rng(0).uniform(size=(P, 3, 8, 10))
    write_captures(small, captures_from_arrays(clear, {"fog": clear * 0.5}))
    return small


def test_frames_of_another_size_certify(files, capsys):
    argv = base(files, "certify")
    argv[argv.index("--captures") + 1] = str(_small_frames(files))
    fails(argv, capsys, "(3, 8, 10)", "(3, 9, 11)")


def test_frames_of_another_size_bounds(files, capsys):
    argv = base(files, "bounds", "--out", str(files["dir"] / "x.npz"))
    argv[argv.index("--captures") + 1] = str(_small_frames(files))
    fails(argv, capsys, "(3, 8, 10)", "(3, 9, 11)")


@pytest.mark.parametrize("command", ["certify", "bounds"])
def test_unknown_condition(files, capsys, command):
    fails(base(files, command, "--out", str(files["dir"] / "x.out"), "--conditions", "fog,rain"),
          capsys, "rain", "fog, night")


@pytest.mark.parametrize("command", ["certify", "bounds"])
@pytest.mark.parametrize("stride", ["0", "-1"])
def test_bad_stride(files, capsys, command, stride):
    fails(base(files, command, "--out", str(files["dir"] / "x.out"), "--stride", stride),
          capsys, "--stride", stride)


def test_negative_speed(files, capsys):
    fails(base(files, "certify", "--speed", "-3"), capsys, "speed", "-3")


def test_narrow_lane(files, capsys):
    fails(base(files, "certify", "--lane-width", "2.0"), capsys, "lane_width", "vehicle_width")


def test_zero_pieces(files, capsys):
    fails(base(files, "certify", "--pieces", "0"), capsys, "pieces")


def test_no_json_written_on_error(files, capsys):
    out = files["dir"] / "never.json"
    fails(base(files, "certify", "--out", str(out), "--speed", "0"), capsys, "speed")
    assert not out.exists()


# ------------------------------------------------------------------ resume


def _study_from_cli_args(argv, checkpoint):
    """What an interrupted `certify --out` leaves behind: finished cases in OUT.parts/."""
    args = cli.build_parser().parse_args(argv)
    network, captures, inputs, conditions = cli._load_inputs(args)
    return certify_study(network, captures, cli._options(args), conditions=conditions,
                         inputs=inputs, checkpoint=checkpoint)


def test_resume_takes_finished_cases_from_the_parts_folder(files, capsys, monkeypatch):
    out = files["dir"] / "r.json"
    argv = base(files, "certify", "--out", str(out))
    argv.remove("--quiet")
    rc, _, err = run(argv, capsys)
    assert rc == 0, err
    first = json.loads(out.read_text())
    out.unlink()
    parts = out.with_name(out.name + ".parts")
    assert not parts.exists()

    payload = _study_from_cli_args(argv, parts)  # leaves every finished case in parts/
    assert len(list(parts.glob("*.json"))) == 1 + len(CONDITIONS)

    def boom(*a, **k):
        raise AssertionError("certify_case called although the case was finished")

    monkeypatch.setattr(sensopt.certification.run, "certify_case", boom)
    rc, stdout, err = run(argv, capsys)
    assert rc == 0, err
    resumed = [line for line in err.splitlines() if "resumed" in line]
    assert len(resumed) == 1 + len(CONDITIONS), err
    again = json.loads(out.read_text())
    assert again["cases"] == payload["cases"]
    def strip(cases):  # everything but the wall-clock times
        return [{k: ({n: {f: x for f, x in cl.items() if f != "seconds"} for n, cl in v.items()}
                     if k == "classes" else v) for k, v in c.items() if k != "timings"}
                for c in cases]

    assert strip(again["cases"]) == strip(first["cases"])
    assert not parts.exists()  # cleaned up after the finished run


def test_resume_recomputes_only_the_missing_case(files, capsys, monkeypatch):
    out = files["dir"] / "r.json"
    argv = base(files, "certify", "--out", str(out))
    parts = out.with_name(out.name + ".parts")
    _study_from_cli_args(argv, parts)
    missing = _part_of(parts, "night")
    missing.unlink()
    calls = _count_cases(monkeypatch)
    rc, _, err = run(argv, capsys)
    assert rc == 0, err
    assert calls == ["night"]
    assert [c["condition"] for c in json.loads(out.read_text())["cases"]] == ["clear", *CONDITIONS]


def _part_of(parts, condition):
    """The resume part of one condition; its file name is a hash, never the name itself."""
    found = [p for p in parts.glob("*.json") if json.loads(p.read_text()).get("condition") == condition]
    assert len(found) == 1 and condition not in found[0].name
    return found[0]


def _count_cases(monkeypatch) -> list:
    """Record the condition of every case that is computed (not resumed)."""
    calls = []
    real = sensopt.certification.run.certify_case

    def counting(network, family, *a, **k):
        calls.append(family.condition)
        return real(network, family, *a, **k)

    monkeypatch.setattr(sensopt.certification.run, "certify_case", counting)
    return calls


def test_changed_parameters_do_not_resume(files, capsys, monkeypatch):
    out = files["dir"] / "r.json"
    argv = base(files, "certify", "--out", str(out), "--conditions", "fog")
    parts = out.with_name(out.name + ".parts")
    _study_from_cli_args(argv, parts)
    calls = _count_cases(monkeypatch)
    assert run(argv + ["--t-cl", "2.5"], capsys)[0] == 0  # another tol: another key
    assert calls == ["fog"]


def _other_students_parts(files, argv, tmp):
    """The parts of the same run for another student, saved under the same file name
    (``student.pt``, so its cases are named ``student/...`` too): only its hash differs."""
    import torch

    from helpers import state_dict

    other = Path(tmp) / "other"
    other.mkdir()
    torch.save(state_dict(ARCH, seed=1), other / "student.pt")
    swapped = [str(other / "student.pt") if a == str(files["model"]) else a for a in argv]
    parts = other / "r.json.parts"
    _study_from_cli_args(swapped, parts)
    return parts


def test_a_part_from_another_models_run_renamed_into_the_parts_folder_is_recomputed(files, capsys, monkeypatch, caplog):
    out = files["dir"] / "r.json"
    argv = base(files, "certify", "--out", str(out), "--conditions", "fog")
    parts = out.with_name(out.name + ".parts")
    own = _study_from_cli_args(argv, parts)
    foreign = _other_students_parts(files, argv, files["dir"])
    mine = _part_of(parts, "fog")
    mine.write_bytes(_part_of(foreign, "fog").read_bytes())  # renamed into this run's folder
    assert json.loads(mine.read_text())["model"] == "student"  # the same name: only the hash tells
    calls = _count_cases(monkeypatch)
    caplog.set_level("WARNING")
    rc, _, err = run(argv, capsys)
    assert rc == 0, err
    assert calls == ["fog"]
    said = err.splitlines() + [r.getMessage() for r in caplog.records if r.levelno >= 30]
    assert any("fog" in m and "other inputs" in m and "inputs.model" in m and "recomputing" in m for m in said), said
    got = json.loads(out.read_text())["cases"][0]
    assert got["classes"]["triangle"]["certified"] == own["cases"][0]["classes"]["triangle"]["certified"]


def test_a_resealed_part_with_a_flipped_verdict_is_recomputed(files, capsys, monkeypatch, caplog):
    from sensopt.core.storage import write_json

    out = files["dir"] / "r.json"
    argv = base(files, "certify", "--out", str(out), "--conditions", "fog")
    parts = out.with_name(out.name + ".parts")
    own = _study_from_cli_args(argv, parts)
    part = _part_of(parts, "fog")
    d = json.loads(part.read_text())
    d.pop("integrity")
    flipped = "certified" if d["verdict"] != "certified" else "violated"
    d["verdict"] = d["classes"]["triangle"]["verdict"] = flipped
    write_json(part, d)  # resealed: its digest matches
    calls = _count_cases(monkeypatch)
    caplog.set_level("WARNING")
    rc, _, err = run(argv, capsys)
    assert rc == 0, err
    assert calls == ["fog"]
    said = err.splitlines() + [r.getMessage() for r in caplog.records if r.levelno >= 30]
    assert any("fog" in m and "does not agree with itself" in m and "verdict" in m for m in said), said
    assert json.loads(out.read_text())["cases"][0]["verdict"] == own["cases"][0]["verdict"] != flipped


def test_certify_study_checks_the_frame_shape(files):
    args = cli.build_parser().parse_args(base(files))
    network, _, _, _ = cli._load_inputs(args)
    small = read_captures(_small_frames(files))
    with pytest.raises(ValueError, match="network takes"):
        certify_study(network, small)


def test_tolerance_is_recorded_exactly(files, capsys):
    out = files["dir"] / "w.json"
    argv = base(files, "certify", "--out", str(out), "--conditions", "fog", "--speed", "13.4",
                "--wheelbase", "2.9", "--delta-max-deg", "35")
    assert run(argv, capsys)[0] == 0
    d = json.loads(out.read_text())
    ti = d["provenance"]["parameters"]["tolerance_inputs"]
    assert ti["speed"] == 13.4 and ti["wheelbase"] == 2.9 and ti["delta_max_deg"] == 35.0
    expected = 2 * 2.9 * (3.5 - 2.164) / 2 / (13.4 ** 2 * 1.85 ** 2 * math.radians(35))
    assert d["tol"] == pytest.approx(expected, rel=1e-13)


def test_certify_reports_every_profile_class_with_its_gap(files, capsys):
    out_json = files["dir"] / "classes.json"
    rc, out, err = run(base(files, "certify", "--conditions", "fog", "--profiles",
                            "square,triangle,rate:0.2,segments:2,monotone", "--gap", "0.01",
                            "--window", "2", "--check-solvers", "highs", "--exact",
                            "--out", str(out_json)), capsys)
    assert rc == 0, err
    payload = json.loads(out_json.read_text())
    case = payload["cases"][0]
    names = set(case["classes"])
    for want in ("circle", "square", "triangle", "rate:0.2", "segments:2", "monotone",
                 "triangle@window2", "rate:0.2@window2"):
        assert want in names, names
    tol = case["tol"]
    for name, k in case["classes"].items():
        assert k["gap"] <= 0.01 * tol + 1e-12 or k["verdict"] in ("certified", "violated"), name
        assert k["certified"][0] <= k["exhibited"][0] <= k["exhibited"][1] <= k["certified"][1]
        assert k["verdict"] in ("certified", "violated", "inconclusive", "timeout")
        assert len(k["witness_hi"]) == case["poses"]
    assert "highs" in case["classes"]["rate:0.2"]["cross_checks"]
    assert case["exact_restriction"]["regions_total"] >= case["poses"]
    prov = payload["provenance"]["parameters"]
    assert prov["gap_rel"] == 0.01 and prov["window_poses"] == 2
    assert "rate:0.2" in prov["profiles"] and prov["criterion_solver"] == "dp"
    assert "rate:0.2@window2" in out  # the classes table


@pytest.mark.parametrize("extra, needle", [
    (("--profiles", "hexagon"), "hexagon"),
    (("--profiles", "rate:-0.1"), "rate"),
    (("--gap", "0"), "--gap"),
    (("--window", "soon"), "--window"),
    (("--check-solvers", "gurobi"), "gurobi"),
])
def test_bad_criterion_options_get_one_line_errors(files, capsys, extra, needle):
    fails(base(files, "certify", *extra), capsys, needle)


# ------------------------------------------------------------------ workers


def test_workers_certify_the_conditions_in_processes(files, capsys):
    """Two worker processes: the same cases in the same order, the same verdicts, values
    within the gap of the in-process run, the parts written, and a rerun resumes them."""
    argv = base(files)
    args = cli.build_parser().parse_args(argv)
    network, captures, inputs, conditions = cli._load_inputs(args)
    opts = cli._options(args).replace(pieces=3)
    one = certify_study(network, captures, opts, inputs=inputs)
    parts = files["dir"] / "w.parts"
    two = certify_study(network, captures, opts.replace(workers=2), inputs=inputs, checkpoint=parts)
    assert two["provenance"]["parameters"]["workers"] == 2
    assert [c["condition"] for c in two["cases"]] == [c["condition"] for c in one["cases"]]
    gap = one["provenance"]["parameters"]["budget"]["gap"]
    for a, b in zip(one["cases"], two["cases"]):
        assert a["verdict"] == b["verdict"]
        for name, cls in a["classes"].items():
            other = b["classes"][name]
            assert np.allclose(cls["certified"], other["certified"], atol=2 * gap)
            assert np.allclose(cls["exhibited"], other["exhibited"], atol=2 * gap)
    assert len(list(parts.glob("*.json"))) == len(one["cases"])
    again = certify_study(network, captures, opts, inputs=inputs,
                          checkpoint=parts)  # workers is how, not what: resumed
    assert [c["classes"] for c in again["cases"]] == [c["classes"] for c in two["cases"]]


def test_workers_must_be_a_positive_whole_number(files, capsys):
    fails(base(files, "certify", "--workers", "0"), capsys, "workers")


def test_log_level_flags(files, capsys):
    """Stage lines go to stderr through the sensopt logger: on by default, off with -q."""
    argv = [a for a in base(files, "certify", "--conditions", "fog", "--profiles", "square,triangle",
                            "--window", "off", "--no-refine") if a != "--quiet"]
    rc, out, err = run(argv, capsys)
    assert rc == 0 and "fog:" in err and "in " in err
    rc, out, err = run(["-q"] + argv, capsys)
    assert rc == 0 and err == "" and "fog" in out  # the table still prints


def test_every_progress_line_names_the_student(files, capsys):
    """A run of one network names it in every case's progress line (issue 24: the demo's
    ``fog: violated in 12.7 s`` said nothing of which student)."""
    argv = [a for a in base(files, "certify", "--profiles", "square,triangle", "--window", "off",
                            "--no-refine") if a != "--quiet"]
    rc, out, err = run(argv, capsys)
    assert rc == 0, err
    lines = [line for line in err.splitlines() if " in " in line and line.split(":")[0].count("/") <= 1]
    cases = [line.split(":")[0] for line in lines if line.rstrip().endswith(" s")]
    assert sorted(cases) == ["student/clear", "student/fog", "student/night"], err
