"""T_cl calibration: b_crit by bisection on the closed-loop laps, and the T_cl it implies."""
from __future__ import annotations

import json
import math
import types

import numpy as np
import pytest

import sensopt.vehicle
from sensopt.sim.build import WorldSpec
from sensopt.closedloop.calibrate import (CalibrationError, calibrate, calibrate_study, implied_t_cl, linear_t_cl, solve_t_cl, tolerance_inputs)
from sensopt.sim.laps import LAP_OFFSETS, drive, expert_policy, start_states
from sensopt.sim.roads import LANE_WIDTH, get_route
from sensopt.sim.vehicle import VehicleParams, cte_budget

P = VehicleParams()
TINY = get_route("tiny")


@pytest.fixture(scope="module")
def expert_cal():
    return calibrate(TINY, expert_policy(TINY, P), P)


def laps_at(bias):
    return drive(TINY, expert_policy(TINY, P), start_states(TINY), P, bias=bias)


@pytest.mark.parametrize("sign", ["+", "-"])
def test_expert_b_crit_brackets_the_failure(expert_cal, sign):
    r = expert_cal.signs[sign]
    assert expert_cal.passes_at_zero and r.status == "found"
    assert 0 < r.b_pass < r.b_crit <= r.b_pass + 1e-4
    assert r.failing_laps and r.laps >= r.evaluations >= 1
    sgn = 1.0 if sign == "+" else -1.0
    assert all(lap.passed for lap in laps_at(0.9 * sgn * r.b_crit))
    assert not all(lap.passed for lap in laps_at(1.1 * sgn * r.b_crit))
    # the ends of the final bracket themselves, with the default stop_at
    assert all(lap.passed for lap in laps_at(sgn * r.b_pass))
    assert not all(lap.passed for lap in laps_at(sgn * r.b_crit))


@pytest.mark.parametrize("sign", ["+", "-"])
def test_implied_linear_t_cl_is_the_closed_form(expert_cal, sign):
    r = expert_cal.signs[sign]
    t = r.t_cl["linear"]["t_cl_s"]
    assert t == pytest.approx(linear_t_cl(r.b_crit, P, LANE_WIDTH), rel=1e-10)
    L, B, v, d = P.wheelbase, cte_budget(LANE_WIDTH, P), P.speed, math.radians(P.delta_max_deg)
    assert t == pytest.approx(math.sqrt(2 * L * B / (v ** 2 * d * r.b_crit)), rel=1e-10)
    assert r.t_cl["linear"]["tol_check"] == pytest.approx(r.b_crit, rel=1e-10)


def test_calibration_is_json_ready_with_provenance(expert_cal):
    d = json.loads(json.dumps(expert_cal.as_dict()))
    assert d["route"] == "tiny" and d["offsets"] == [list(o) for o in LAP_OFFSETS]
    assert d["params"]["speed"] == P.speed and d["budget"] == cte_budget(LANE_WIDTH, P)
    assert d["laps"] == 3 + d["signs"]["+"]["laps"] + d["signs"]["-"]["laps"]
    assert set(d["models"]) == set(sensopt.vehicle.MODELS)


def test_policy_failing_at_zero_is_reported():
    calls = []

    def hard_left(states, active):
        calls.append(len(active))
        return np.ones(len(active))

    cal = calibrate(TINY, hard_left, P)
    assert not cal.passes_at_zero
    assert "fails at b = 0" in cal.note and "\n" not in cal.note
    for r in cal.signs.values():
        assert r.status == "fails_at_zero" and r.b_crit is None and r.laps == 0
        assert r.failing_laps == [0, 1, 2]
    assert cal.laps == 3 and len(calls) < 20  # only the b = 0 laps, ended as they leave the lane
    assert json.loads(json.dumps(cal.as_dict()))["passes_at_zero"] is False


def test_no_failure_up_to_b_max_is_reported():
    cal = calibrate(TINY, expert_policy(TINY, P), P, b_start=1e-3, b_max=2e-3)
    for r in cal.signs.values():
        assert r.status == "no_failure" and r.b_crit is None and r.b_pass == 2e-3
        assert [h[0] for h in r.history] == [1e-3, 2e-3]
    assert "no lap fails" in cal.note


def test_solve_t_cl_against_known_curves():
    for b in (1e-3, 0.1, 0.9, 30.0):
        t, note = solve_t_cl(b, lambda t: t ** -3.0)
        assert note == "" and t == pytest.approx(b ** (-1 / 3), rel=1e-11)
        t, _ = solve_t_cl(b, lambda t: 2.0 * math.exp(-t))  # decreasing, bounded above by 2
        if b < 2.0:
            assert t == pytest.approx(math.log(2.0 / b), rel=1e-10)
        else:
            assert t is None
    t, note = solve_t_cl(5.0, lambda t: 1.0 / (1.0 + t))  # tol < 1 everywhere
    assert t is None and "stays below" in note
    t, note = solve_t_cl(0.5, lambda t: t)  # increasing
    assert t is None and "increases" in note
    with pytest.raises(CalibrationError):
        solve_t_cl(0.0, lambda t: 1 / t)


def test_implied_t_cl_linear_matches_tolerance_roundtrip():
    for t_cl in (0.3, 1.0, 1.85, 4.0):
        b = sensopt.vehicle.tolerance(tolerance_inputs(P, LANE_WIDTH, t_cl), "linear").tol
        got = implied_t_cl(b, P, LANE_WIDTH, models=["linear"])["linear"]["t_cl_s"]
        assert got == pytest.approx(t_cl, rel=1e-10)
        assert got == pytest.approx(linear_t_cl(b, P), rel=1e-10)


def test_models_are_looked_up_at_call_time(monkeypatch):
    real = sensopt.vehicle.tolerance

    def fake(inputs, model="linear", vehicle=None, grad=True):
        if model == "quartic":
            return types.SimpleNamespace(tol=inputs.t_cl ** -4.0)
        return real(inputs, model, vehicle, grad)

    monkeypatch.setattr(sensopt.vehicle, "MODELS", tuple(sensopt.vehicle.MODELS) + ("quartic",))
    monkeypatch.setattr(sensopt.vehicle, "tolerance", fake)
    out = implied_t_cl(0.0625, P)
    assert set(out) == set(sensopt.vehicle.MODELS)
    assert out["quartic"]["t_cl_s"] == pytest.approx(2.0, rel=1e-11)
    with pytest.raises(CalibrationError, match="unknown tolerance model"):
        implied_t_cl(0.1, P, models=["cubic"])


def test_bad_inputs_fail_before_driving():
    def never(states, active):
        raise AssertionError("driven")

    for kw, match in (({"models": ["nope"]}, "unknown tolerance model"), ({"tol": 0}, "tol"),
                      ({"b_max": -1.0}, "b_max")):
        with pytest.raises(CalibrationError, match=match):
            calibrate(TINY, never, P, **kw)


def test_calibrate_study_record():
    spec = WorldSpec(route="tiny", laps=2)
    built = types.SimpleNamespace(config=types.SimpleNamespace(name="stub", spec=spec),
                                  folder="nowhere", manifest={"digest": "abc", "files": {}},
                                  students=())
    with pytest.raises(CalibrationError, match="no policy"):
        calibrate_study(built, which=("expert", "ghost"))
    seen = []
    rec = calibrate_study(built, log=seen.append, tol=1e-2)
    rec = json.loads(json.dumps(rec))
    assert rec["route"] == "tiny" and rec["offsets"] == [list(o) for o in LAP_OFFSETS[:2]]
    assert rec["digest"] == "abc" and rec["params"]["wheelbase"] == P.wheelbase
    exp = rec["policies"]["expert"]
    assert list(rec["policies"]) == ["expert"] and exp["kind"] == "expert"
    assert exp["signs"]["+"]["status"] == "found" and len(exp["zero_laps"]) == 2
    assert any(m.startswith("expert: ") for m in seen)


def test_implied_t_cl_agrees_with_horizon_for_under_every_model(expert_cal):
    horizon_for = getattr(sensopt.vehicle, "horizon_for", None)
    if horizon_for is None:
        pytest.skip("sensopt.vehicle has no horizon_for to compare with")
    r = expert_cal.signs["+"]
    assert set(r.t_cl) == set(sensopt.vehicle.MODELS)
    for model, got in r.t_cl.items():
        want = horizon_for(r.b_crit, tolerance_inputs(P, LANE_WIDTH), model)
        assert got["note"] == "" and got["t_cl_s"] == pytest.approx(want, rel=1e-9), model


def test_a_precision_below_the_floor_fails_before_driving():
    """Bisection to 1e-300 never ended: halving stops making progress at float64's spacing."""
    def never(states, active):
        raise AssertionError("driven")

    for tol in (1e-300, 1e-10):
        with pytest.raises(CalibrationError, match="at least 1e-09"):
            calibrate(TINY, never, P, tol=tol)


def test_cli_precision_below_the_floor_is_one_line_before_the_build(monkeypatch, capsys):
    import sensopt.study.studies
    import sensopt.closedloop.calibrate as wc
    from sensopt import cli

    def never(*a, **k):
        raise AssertionError("the study was built or calibrated before --precision was checked")

    monkeypatch.setattr(sensopt.study.studies, "build_study", never)
    monkeypatch.setattr(wc, "calibrate_study", never)
    rc = cli.main(["world", "calibrate", "highway", "--precision", "1e-300", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "--precision" in err and "1e-09" in err, err
