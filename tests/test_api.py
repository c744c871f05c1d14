"""The public surface: the README's example runs, every name resolves and says what it is,
``import sensopt`` stays light, and the stage timer counts what it claims."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sensopt

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    text = README.read_text()
    m = re.search(r"<!-- example -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README.md has no <!-- example --> python block"
    return m.group(1)


def test_the_readme_example_runs_in_five_lines(capsys):
    code = _example()
    lines = [line for line in code.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert len(lines) <= 5, lines
    names = {}
    exec(compile(code, "README.md example", "exec"), names)
    out = capsys.readouterr().out
    lo, hi, tol = map(float, re.findall(r"-?\d+\.\d+(?:e-?\d+)?", out)[:3])
    assert lo <= 0 <= hi and tol == pytest.approx(sensopt.linear_tolerance())
    # the bound is printed in units of tol (issue 24), not raw steering units
    raw = names["result"].case("clear-trained/fog").classes["triangle"].certified
    assert (lo, hi) == pytest.approx((raw[0] / tol, raw[1] / tol), rel=1e-9) and "in tol" in out


def test_every_public_name_resolves_with_a_docstring():
    for name in sensopt.__all__:
        obj = getattr(sensopt, name)
        if name != "__version__":
            assert (obj.__doc__ or "").strip(), f"sensopt.{name} has no docstring"
    with pytest.raises(AttributeError, match="no attribute 'certify_study'"):
        sensopt.certify_study  # noqa: B018 (internal: use sensopt.certify)
    assert sensopt.bounds.bound_family is not None  # the lower levels stay reachable


def test_import_sensopt_and_the_help_do_not_import_torch():
    code = ("import sys, sensopt, sensopt.cli; sensopt.CertifyOptions(); sensopt.cli.build_parser(); "
            "bad = [m for m in ('torch', 'casadi', 'highspy', 'matplotlib') if m in sys.modules]; "
            "assert not bad, bad")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


def test_stage_times_count_the_stages_of_a_case():
    from sensopt.certification.branch import Budget
    from sensopt.certification.run import certify_case
    from sensopt.family import make_family
    from test_criterion import case_spec, random_network

    rng = np.random.default_rng(0)
    net = random_network(rng, 0)
    fam = make_family(rng.uniform(size=(3,) + net.input_shape), rng.uniform(size=(3,) + net.input_shape), "c")
    with sensopt.stage_times() as st:
        case = certify_case(net, fam, case_spec(fam, 1e-2, pieces=2, budget=Budget(gap=1e-6, max_pieces=24)))
    assert st.calls["bounds"] == 1 and st.calls["criterion"] > 0 and st.calls["replay"] > 0
    # every split replaces its pieces by two children each: N grows by what it cut
    assert case.pieces.N == 3 * 2 + st.counts["split_pieces"] // 2
    assert 0 <= st.since("refine", "replay")[1] <= st.calls["replay"]
    assert all(v >= 0 for v in st.seconds.values())
    with sensopt.stage_times() as quiet:
        pass
    assert not quiet.calls  # nothing ran inside


def test_window_of_a_result(tmp_path):
    from helpers import CLI_ARCH, cli_inputs

    files = cli_inputs(tmp_path)
    net = sensopt.load_network(files["model"], CLI_ARCH)
    caps = sensopt.read_captures(files["captures"])
    result = sensopt.certify(net, caps, sensopt.CertifyOptions(pieces=2, profiles="square,triangle",
                                                               window="off", refine=False))
    assert isinstance(result, sensopt.StudyResult) and result.schema_version == 1
    w = sensopt.window(result)
    assert "T_cl" in w.format()
    path = result.write(tmp_path / "r.json")
    # the file is the result with its input paths relative to itself (provenance.input_paths)
    back = sensopt.read_result(path).to_dict()
    assert back == result.located(path).to_dict()
    assert {k: v for k, v in back["provenance"].items() if k != "input_paths"} == result.to_dict()["provenance"]


def test_branch_and_bound_shows_a_progress_bar_per_class_and_side(capsys):
    from test_criterion import case_spec, random_network

    from sensopt.certification.branch import Budget
    from sensopt.certification.run import certify_case
    from sensopt.family import make_family

    rng = np.random.default_rng(1)
    net = random_network(rng, 0)
    fam = make_family(rng.uniform(size=(3,) + net.input_shape), rng.uniform(size=(3,) + net.input_shape), "c")
    certify_case(net, fam, case_spec(fam, 1e-2, pieces=1, budget=Budget(gap=1e-9, max_pieces=12)), progress=True)
    err = capsys.readouterr().err
    assert "triangle hi" in err and "triangle lo" in err and "rounds" in err


def test_the_closed_loop_has_verbs_typed_and_documented(tmp_path):
    """The drive and the CTE workflows existed only inside the command line; the API has
    verbs for them, refusing in one line what they cannot drive."""
    from types import SimpleNamespace

    from helpers import CLI_ARCH, cli_inputs

    for verb in (sensopt.drive, sensopt.confirm, sensopt.certify_cte):
        assert verb.__doc__ and verb.__name__ in sensopt.__all__
    assert sensopt.CteOptions().model_error == "validated"
    synthetic = SimpleNamespace(config=SimpleNamespace(kind="synthetic", name="syn"), captures=lambda: None)
    with pytest.raises(sensopt.SensoptError, match="'syn' is not a world study"):
        sensopt.drive(synthetic, "m", "fog", 0.5)
    files = cli_inputs(tmp_path)
    result = sensopt.certify(sensopt.load_network(files["model"], CLI_ARCH), sensopt.read_captures(files["captures"]),
                             sensopt.CertifyOptions(pieces=1, profiles="square,triangle", window="off", refine=False),
                             conditions=["fog"])
    world = SimpleNamespace(config=SimpleNamespace(kind="world", name="w"), captures=lambda: SimpleNamespace(sha256="0" * 64))
    for verb in (sensopt.confirm, sensopt.certify_cte):
        with pytest.raises(sensopt.SensoptError, match="not certified on study 'w''s captures"):
            verb(result, world)
