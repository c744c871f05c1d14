"""CertifyOptions: one record, defaults stated once, the same checks from every door."""
from __future__ import annotations

import dataclasses
import json

import pytest

from sensopt import cli
from sensopt.vehicle import defaults
from sensopt.certification.options import DEFAULTS, CertifyOptions
from sensopt.core.params import ParameterError
from sensopt.vehicle.inputs import ToleranceInputs, linear_tolerance


def test_defaults_are_the_seed_papers():
    o = CertifyOptions()
    assert (o.pieces, o.stride, o.method, o.gap, o.solver, o.time_limit) == (16, 1, "crown", 1e-3, "dp", 600.0)
    assert o.tolerance == ToleranceInputs()
    assert ToleranceInputs().t_cl == defaults.T_CL_S and ToleranceInputs().wheelbase == defaults.WHEELBASE_M
    assert o.tol == pytest.approx(0.0120, abs=5e-5) == linear_tolerance()


def test_the_world_vehicle_and_the_presets_read_the_same_numbers():
    from sensopt.vehicle import get_vehicle
    from sensopt.sim.vehicle import VehicleParams

    v = VehicleParams()
    tesla = get_vehicle("tesla_model_3")
    assert (v.wheelbase, v.vehicle_width, v.speed, v.delta_max_deg) == (
        defaults.WHEELBASE_M, defaults.VEHICLE_WIDTH_M, defaults.SPEED_MS, defaults.DELTA_MAX_DEG)
    assert tesla.inputs() == ToleranceInputs()


def test_the_record_is_frozen_and_normalised():
    o = CertifyOptions(profiles="square, triangle", check_solvers="highs", window="none", pieces=8.0)
    assert o.profiles == ("square", "triangle") and o.check_solvers == ("highs",)
    assert o.window == "off" and o.pieces == 8 and isinstance(o.pieces, int)
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.pieces = 3


@pytest.mark.parametrize("changes, named", [
    ({"pieces": 0}, "pieces"), ({"gap": 1.5}, "gap"), ({"gap": "0.01"}, "gap"), ({"gap": True}, "gap"),
    ({"method": "ibp"}, "method"), ({"solver": "gurobi"}, "solver"), ({"profiles": "triangle,zigzag"}, "zigzag"),
    ({"window": "soon"}, "window"), ({"time_limit": -1}, "time_limit"), ({"refine": 1}, "refine"),
    ({"device": "tpu"}, "device"), ({"workers": 0}, "workers"), ({"check_solvers": "cplex"}, "cplex"),
    ({"tolerance": {"t_cl": 0}}, "t_cl"), ({"tolerance": {"tcl": 2}}, "tcl"), ({"peices": 3}, "peices"),
])
def test_a_bad_value_is_one_line_naming_the_field(changes, named):
    with pytest.raises(ParameterError) as err:
        CertifyOptions.from_mapping(changes, "run.toml: [certify]")
    msg = str(err.value)
    assert named in msg and "\n" not in msg and msg.startswith("run.toml: [certify]")


def test_replace_keeps_the_rest_and_merges_tolerance_inputs():
    o = DEFAULTS.replace(pieces=4, tolerance={"t_cl": 2.0})
    assert o.pieces == 4 and o.gap == DEFAULTS.gap
    assert o.tolerance == ToleranceInputs(t_cl=2.0)
    assert o.replace(tolerance={"speed": 10.0}).tolerance == ToleranceInputs(t_cl=2.0, speed=10.0)


def test_a_run_file_sets_every_option(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('[certify]\npieces = 5\nprofiles = ["square", "triangle"]\nwindow = 3\n'
                    'time_limit = 30.0\nrefine = false\n\n[certify.tolerance]\nt_cl = 1.5\n')
    o = CertifyOptions.from_toml(path)
    assert (o.pieces, o.profiles, o.window, o.time_limit, o.refine) == (5, ("square", "triangle"), 3, 30.0, False)
    assert o.tolerance.t_cl == 1.5
    assert CertifyOptions(**{k: v for k, v in o.as_dict().items()}) == o  # as_dict round-trips


@pytest.mark.parametrize("text, named", [
    ("[certify]\npeices = 5\n", "peices"), ("[certfy]\npieces = 5\n", "certfy"),
    ("[certify\n", "TOML"), ("[certify]\npieces = 0\n", "pieces"),
])
def test_a_bad_run_file_is_one_line(tmp_path, text, named):
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(ParameterError, match=named) as err:
        CertifyOptions.from_toml(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_cli_flags_override_the_config_which_overrides_the_defaults(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text("[certify]\npieces = 5\ngap = 0.01\n\n[certify.tolerance]\nt_cl = 1.5\n")
    base = ["certify", "--model", "m.pt", "--arch", "a", "--captures", "c.npz", "--config", str(path)]
    o = cli._options(cli.build_parser().parse_args(base + ["--pieces", "7", "--speed", "10", "--no-refine"]))
    assert (o.pieces, o.gap, o.refine) == (7, 0.01, False)
    assert o.tolerance == ToleranceInputs(t_cl=1.5, speed=10.0)
    o = cli._options(cli.build_parser().parse_args(base))
    assert (o.pieces, o.gap, o.refine) == (5, 0.01, True)


def test_a_bad_flag_is_named_as_the_flag():
    args = cli.build_parser().parse_args(["certify", "--model", "m", "--arch", "a", "--captures", "c",
                                          "--gap", "0"])
    with pytest.raises(ParameterError, match="^--gap: "):
        cli._options(args)


def test_certify_with_a_config_file_records_its_options(tmp_path, capsys):
    from helpers import cli_inputs

    files = cli_inputs(tmp_path)
    run = tmp_path / "run.toml"
    run.write_text('[certify]\npieces = 2\nprofiles = ["square", "triangle"]\nwindow = "off"\n')
    out = tmp_path / "r.json"
    rc = cli.main(["certify", "--model", str(files["model"]), "--arch", files["arch"],
                   "--captures", str(files["captures"]), "--config", str(run), "--quiet", "--out", str(out)])
    assert rc in (0, 1, 3), capsys.readouterr().err
    params = json.loads(out.read_text())["provenance"]["parameters"]
    assert params["pieces"] == 2 and params["options"]["pieces"] == 2
    assert params["options"]["profiles"] == ["square", "triangle"]


@pytest.mark.parametrize("profiles", [",,,", "", [], " , "])
def test_a_profile_list_naming_nothing_is_refused_not_the_defaults(profiles):
    """--profiles ,,, used to certify the default classes in silence."""
    with pytest.raises(ParameterError, match="profiles .* names no profile class"):
        CertifyOptions(profiles=profiles)


# ----- one case spec, resolved once from the options --------------------------------------
def test_a_case_is_certified_with_one_spec_resolved_once_from_the_options():
    """certify_case took 16 parameters, its own defaults beside the options' (pieces 16,
    the paper's classes, a budget of 1e-3 tol); now one CaseSpec, every value resolved from
    the options record, the one workers and the cluster receive."""
    import inspect
    import pickle
    from dataclasses import MISSING, fields

    from sensopt.certification.branch import Budget
    from sensopt.certification.case import certify_case
    from sensopt.certification.spec import CaseSpec
    from sensopt.core.params import ParameterError

    o = CertifyOptions(pieces=3, profiles="square", window=4, gap=1e-2, time_limit=30)
    spec = CaseSpec.of(o, 10, tol=0.5, window=4)
    assert spec.pieces == 3 and spec.tol == 0.5 and spec.window == 4
    assert [c.name for c in spec.classes] == ["square", "circle", "triangle", "square@window4", "circle@window4",
                                              "triangle@window4"]
    assert spec.budget == Budget(gap=5e-3, max_pieces=None, time_limit=30.0, refine=True)
    assert pickle.loads(pickle.dumps(spec)) == spec  # plain data: a worker gets the very spec
    assert CaseSpec.of(o, 3, tol=0.5, window=4).classes[3:] == ()  # a window of every pose is the route
    assert CaseSpec.of(o.replace(tolerance={"t_cl": 2.0}), 10, window=None).tol == o.replace(
        tolerance={"t_cl": 2.0}).tol
    assert all(f.default is MISSING and f.default_factory is MISSING for f in fields(CaseSpec))
    assert list(inspect.signature(certify_case).parameters) == ["network", "family", "spec", "prepared",
                                                                "progress", "blocks"]
    with pytest.raises(ParameterError, match="pieces 1000000000 on 1000000 poses"):  # checked here, once
        CaseSpec.of(CertifyOptions(pieces=10**9), 10**6, tol=1.0, window=None)
    with pytest.raises(ParameterError, match="window auto"):  # worked out from the captures' stations
        CaseSpec.of(CertifyOptions(), 10)
    with pytest.raises(ParameterError, match="CaseSpec"):
        certify_case(None, None, o)
