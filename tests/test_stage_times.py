"""Stage times in a case's record and on ``sensopt -v``'s log (issue 25, item 4)."""
from __future__ import annotations

import json
import re

import pytest

from sensopt.core.timing import STAGES, add_stages, format_stages
from helpers import CLI_ARCH, cli_inputs, run_cli as run

STEPS = ("bounds_s", "witness_s", "refine_s")


def _certify(files, out, *flags):
    return ["certify", "--model", files["model"], "--arch", CLI_ARCH, "--captures", files["captures"],
            "--pieces", "3", "--fail-on", "never", "--out", out, *flags]


@pytest.fixture
def verbose_run(tmp_path, capsys):
    files = cli_inputs(tmp_path)
    out = tmp_path / "cert.json"
    rc, _, err = run(["-v", *_certify(files, out)], capsys)
    assert rc == 0, err
    return files, out, err


def test_verbose_certify_prints_a_stages_line_after_every_case_and_a_total(verbose_run):
    _, _, err = verbose_run
    lines = err.splitlines()
    for who in ("student/fog", "student/night", "student/clear"):
        i = next(k for k, line in enumerate(lines) if line.startswith(f"{who}: "))
        assert lines[i + 1].startswith("  stages: bounds "), lines[i:i + 2]
        assert all(f"{s} " in lines[i + 1] for s in STAGES + ("other",)) and "pieces)" in lines[i + 1]
    total = [line for line in lines if line.startswith("stages, 3 case(s): bounds ")]
    assert len(total) == 1 and "CPU " in total[0] and "s in this process" in total[0]


def test_the_result_holds_each_cases_stage_times_and_still_reads_back(verbose_run, capsys):
    _, out, _ = verbose_run
    d = json.loads(out.read_text())
    for case in d["cases"]:
        t = case["timings"]
        assert all(k in t for k in STEPS + ("bounder_s",))  # the old keys are kept
        st = t["stages"]
        assert set(st["seconds"]) == set(STAGES) | {"other"} and set(st["calls"]) == set(STAGES)
        assert all(v >= 0 for v in st["seconds"].values())
        # the stages and "other" are the case's three steps, split up
        assert sum(st["seconds"].values()) == pytest.approx(sum(t[k] for k in STEPS), abs=1e-6)
        assert isinstance(st["counts"].get("split_pieces", 0), int)
        if case["condition"] != "clear":
            assert st["calls"]["bounds"] == 1 and st["calls"]["criterion"] > 0
    for command in (["verify", out], ["show", out, "--fail-on", "never"], ["report", out, "--to", out.parent / "rep"]):
        rc, _, err = run(command, capsys)
        assert rc == 0, (command, err)


def test_without_v_no_stages_line(tmp_path, capsys):
    files = cli_inputs(tmp_path)
    rc, _, err = run(_certify(files, tmp_path / "c.json"), capsys)
    assert rc == 0, err
    assert "student/fog: " in err and "stages" not in err


def test_stage_lines_add_up_and_tolerate_a_case_without_them():
    a = {"seconds": {"bounds": 1.0, "split": 2.0, "criterion": 0.25, "replay": 0.5, "other": 0.25},
         "calls": {"bounds": 1, "split": 3, "criterion": 9, "replay": 4}, "counts": {"split_pieces": 1204}}
    b = {"seconds": {"bounds": 0.5, "other": 1.0}, "calls": {"bounds": 1}, "counts": {}}
    total = add_stages([a, b, None])
    assert total["seconds"]["bounds"] == 1.5 and total["seconds"]["other"] == 1.25
    assert total["calls"]["bounds"] == 2 and total["counts"]["split_pieces"] == 1204
    assert format_stages(a) == ("bounds 1.0 s, split 2.0 s (1,204 pieces), criterion 0.2 s, "
                                "replay 0.5 s, other 0.2 s")
    assert format_stages(None) == "not recorded"


def test_verbose_demo_prints_every_cases_stages_and_their_total(tmp_path, monkeypatch, capsys):
    from test_study import TINY_TOML, write_toml

    monkeypatch.setenv("SENSOPT_CACHE", str(tmp_path / "cache"))
    toml = write_toml(tmp_path, TINY_TOML)
    rc, _, err = run(["-v", "demo", "--study", toml, "--workers", "1", "--out", tmp_path / "demo.json"], capsys)
    assert rc == 0, err
    lines = err.splitlines()
    done = re.compile(r"^\S+/\S+: (certified|violated|inconclusive|timeout) in [0-9.]+ s$")
    cases = [i for i, line in enumerate(lines) if done.match(line)]
    assert len(cases) == 4 and all(lines[i + 1].startswith("  stages: bounds ") for i in cases)
    total = [line for line in lines if line.startswith("stages, ")]
    assert len(total) == 1 and f"{len(cases)} case(s)" in total[0] and "CPU " in total[0]
