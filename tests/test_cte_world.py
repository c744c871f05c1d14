"""The CTE criterion in the world: the identified feedback, the error model against driven
laps on the straights and in the curves, certified >= exhibited on every class, the
nonlinear replay, and the CLI.

The student is the handmade grass-balance steerer of test_world_drive (a smooth policy: its
command is the difference of the verge's greenness left and right) driving the highway loop
through that study's loop (no latency, lagged actuator, kinematic bicycle), which it keeps
(worst |CTE| 0.60 m), so the model can be held to a tight error. The CLI test uses the tiny
study itself, whose 30 m arcs the handmade student does not take (its lap leaves the lane).
"""
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from helpers import build_tiny_study
from test_world_drive import ARCH, TOML, handmade_student


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(fake built study, network, lap, feedback, model) on the highway loop."""
    import torch

    from sensopt.network.architecture import parse_arch
    from sensopt.network import load_network
    from sensopt.study.studies import load_study
    from sensopt.closedloop.errormodel import error_model
    from sensopt.closedloop.feedback import identify, nominal_lap

    root = tmp_path_factory.mktemp("ctehw")
    toml = root / "hw.toml"
    toml.write_text(TOML.replace('route = "tiny"', 'route = "highway"'))
    spec = load_study(toml).spec
    sd, _ = handmade_student(None, SimpleNamespace(arch=ARCH), None, None, None, None)
    torch.save(sd, root / "h.pt")
    net = load_network(root / "h.pt", parse_arch(ARCH))
    built = SimpleNamespace(config=SimpleNamespace(spec=spec, name="hw"), network=lambda name=None: net)
    lap = nominal_lap(spec, net, 0)
    fb = identify(spec, net, lap)
    return built, net, lap, fb, error_model(spec, lap, fb)


def test_nominal_lap_replays_the_drive_and_the_feedback_fits(world):
    _, _, lap, fb, model = world
    assert lap.passed and lap.K > 500
    assert np.allclose(fb.f0, lap.u, rtol=0, atol=1e-12)  # the centre render is the lap's own frame
    assert np.median(fb.k_e) < 0 and np.median(fb.k_psi) < 0  # it corrects its errors
    assert fb.summary()["sound"] is False  # a fit, and it says so
    assert model.cte0.shape == (lap.K + 1,) and np.array_equal(model.cte0, lap.cte)


def smooth_pursuit(spec, route):
    """A state-feedback policy of the pose (no camera): the curvature averaged over 10 m
    centred 4 m ahead as feedforward (continuous in station), and gains on the lateral and
    heading errors (tuned to keep the world loop's lane, worst |CTE| 0.35 m). Smooth, so
    the linear model is held to a few per cent."""
    p = spec.params
    near = np.linspace(-5.0, 5.0, 21) + 4.0

    def respond(poses):
        st, cte, head, _ = route.project(poses[:, 0], poses[:, 1])
        k = route.centre(st[:, None] + near[None, :])[3].mean(axis=1)
        herr = np.mod(poses[:, 2] - head + math.pi, 2 * math.pi) - math.pi
        return np.arctan(p.wheelbase * k) / p.delta_max - 0.04 * cte - 0.7 * herr

    return respond


def compare(spec, policy, lap, model, fraction):
    """Driven constant and stepped biases against the model, on the straights and the arcs."""
    from sensopt.closedloop.errormodel import drive_bias

    K = lap.K
    b = fraction * min([v for v in model.critical_bias(0.668).values() if v] or [0.01])
    biases = np.array([np.full(K, b), np.where(np.arange(K) >= K // 2, -b, 0.0)])
    traces = drive_bias(spec, policy, lap, biases)
    curv = np.abs(lap.route.project(lap.pose[:, 0], lap.pose[:, 1])[3])
    out = []
    for d, driven in zip(biases, traces):
        pred = model.response(d)
        n = min(len(pred), len(driven))
        err = np.abs(pred[:n] - driven[:n])
        change = np.abs(pred[:n] - model.cte0[:n]).max()
        assert change > 0.03
        for where in (curv[:n] == 0, curv[:n] > 0):  # the straights and the arcs
            assert where.sum() > 50
            out.append(err[where].max() / change)
    return max(out)


@pytest.mark.parametrize("loop", ["world", "kinematic"])
def test_error_model_matches_the_world_for_a_smooth_policy_on_straights_and_curves(loop):
    """The world's own loop (latency, lagged and rate-limited actuator, linear tyres) and a
    kinematic one: the model's CTE within 10% of the bias's effect at every tick."""
    from sensopt.sim.build import WorldSpec
    from sensopt.closedloop.errormodel import error_model
    from sensopt.closedloop.feedback import identify, nominal_lap
    from sensopt.sim.plant import LoopSpec

    lp = LoopSpec() if loop == "world" else LoopSpec(latency_ticks=0, rate_limit_deg_s=math.inf,
                                                     vehicle_model="kinematic", substeps=2)
    spec = WorldSpec(route="highway", loop=lp)
    policy = smooth_pursuit(spec, spec.tour.routes[0])
    lap = nominal_lap(spec, policy, 0)
    assert lap.passed
    model = error_model(spec, lap, identify(spec, policy, lap))
    assert compare(spec, policy, lap, model, 0.3) < 0.1


def test_error_model_of_a_camera_policy_is_a_model_with_an_error(world):
    """The handmade student sees renders: its command is rough in the pose (pixels, texture
    cells), so the driven laps wander from the model by a third of the bias's effect; the
    criterion carries the validated error (or the fit's residual, an envelope) for that."""
    built, net, lap, fb, model = world
    assert compare(built.config.spec, net, lap, model, 0.5) < 0.5
    assert np.all(np.abs(model.H) @ fb.residual >= 0)


def test_every_class_certified_at_least_exhibited_and_the_verdict_follows_its_rule(world):
    from sensopt.closedloop.cte import CteOptions, LapModel, certify_cte

    built, _, lap, fb, model = world
    rec = certify_cte(built, "handmade", "fog", CteOptions(pieces=2, grid=5, model_error="envelope"),
                      [LapModel(lap, fb, model, None)])
    assert rec["model_error"]["rule"] == "envelope"
    tri = rec["classes"]["triangle"]
    for name, k in rec["classes"].items():
        assert k["certified_worst_cte_m"] >= k["exhibited_worst_cte_m"] - 1e-12, name
        assert k["certified_worst_cte_m"] <= tri["certified_worst_cte_m"] + 1e-9, name  # the triangle holds them all
    assert tri["driven"]["steps"] > 0 and rec["driven_worst_cte_m"] is not None
    assert rec["nonlinear"]["worst_difference_m"] < 0.05  # the vehicle's linearisation, worst case
    if rec["verdict"] == "certified":
        assert rec["certified_worst_cte_m"] <= rec["budget_m"]
    elif rec["verdict"] == "violated":
        assert rec["driven_leaves_lane"]
    else:
        assert rec["certified_worst_cte_m"] > rec["budget_m"] and not rec["driven_leaves_lane"]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("cte")
    _, built = build_tiny_study(root, "tinydrive", TOML, train=handmade_student)
    return built, root


def test_certify_cte_cli_joins_both_criteria_and_window_prints_the_margin(study, tmp_path, capsys, monkeypatch):
    from sensopt.cli import exit_code, main

    built, root = study
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    out = tmp_path / "r.json"
    rc = main(["certify", "--model", str(built.model_path), "--arch", built.arch, "--captures",
               str(built.captures_path), "--pieces", "2", "--conditions", "fog", "--cte", str(root / "tinydrive.toml"),
               "--out", str(out), "--quiet"])
    text = capsys.readouterr().out
    assert "CTE verdict" in text and "lap mean @ T_cl*" in text
    doc = json.loads(out.read_text())
    assert rc == exit_code(doc["cases"])  # the verdicts, the CTE one included, decide it
    case = doc["cases"][0]
    assert case["cte"]["verdict"] in ("certified", "violated", "inconclusive")
    assert case["cte"]["model_error"]["validated_margin_m"] >= 0  # measured on the driven bias laps
    assert "lap_mean_calibrated" in case  # None here: the tiny lap leaves the lane unbiased
    rc = main(["window", str(out), "--tolerance-models", "linear"])
    assert rc == 0
    assert "CTE criterion (no T_cl): margin" in capsys.readouterr().out


@pytest.mark.parametrize("argv, needle", [
    (["--students", "nobody"], "--students: study highway has"),
    (["--conditions", "rain"], "--conditions: choose from"),
    (["--cte-pieces", "0"], "--cte-pieces must be at least 1"),
    (["--refine-rounds", "-1"], "--refine-rounds must be at least 0"),
])
def test_strength_sweep_refuses_bad_options_in_one_line(argv, needle, capsys):
    from sensopt.cli import main

    assert main(["world", "strengths", "highway", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err


def test_sweep_points_interleave_kinds_and_cover_the_studies_own_strengths():
    from sensopt.sim.conditions import get_condition
    from sensopt.closedloop.strengths import SWEEP, points

    pts = points()
    assert len(pts) == 18 and [p[0] for p in pts[:3]] == list(SWEEP)
    for kind, (param, values) in SWEEP.items():
        assert len(values) >= 6 and getattr(get_condition(kind), param) in values
