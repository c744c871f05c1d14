"""The vehicle (exact kinematic bicycle), the pure-pursuit expert and closed-loop laps."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sensopt.sim.laps import LAP_OFFSETS, STOP_AT, LapResult, drive, expert_policy, start_states
from sensopt.sim.expert import default_lookahead, pure_pursuit
from sensopt.sim.roads import get_route
from sensopt.sim.vehicle import VehicleParams, cte_budget, step, wrap_angle
from helpers import one_line_error

P = VehicleParams()
BUDGET = cte_budget()
ROUTES = ("highway", "arterial")


@pytest.fixture(scope="module", params=ROUTES)
def route(request):
    return get_route(request.param)


def angle_diff(a, b):
    return wrap_angle(np.asarray(a) - np.asarray(b))


# ------------------------------------------------------------------ parameters
def test_defaults_and_budget():
    assert (P.wheelbase, P.vehicle_width, P.speed, P.dt, P.delta_max_deg) == (3.005, 2.164, 8.9408, 0.2, 70.0)
    assert BUDGET == pytest.approx(0.668, abs=1e-12)
    assert cte_budget(3.7, P) == pytest.approx((3.7 - 2.164) / 2)
    one_line_error("must exceed", cte_budget, 2.0, P)


@pytest.mark.parametrize("field, value, match", [
    ("wheelbase", 0.0, "wheelbase"), ("vehicle_width", -1.0, "vehicle_width"), ("speed", float("nan"), "speed"),
    ("dt", float("inf"), "dt"), ("delta_max_deg", True, "delta_max_deg"), ("speed", "9", "speed"),
    ("delta_max_deg", 90.0, "below 90"),
])
def test_bad_params_one_line(field, value, match):
    if field in ("speed", "dt"):  # how the vehicle is driven
        one_line_error(match, dataclasses.replace, P, **{field: value})
    else:  # the vehicle's own numbers, checked by its record
        one_line_error(match, dataclasses.replace, P.vehicle, **{field: value})


def test_bad_inputs_one_line():
    s = np.zeros((2, 3))
    one_line_error("states", step, np.zeros((2, 2)), np.zeros(2), P)
    one_line_error("steer", step, s, np.zeros(3), P)
    one_line_error("bias", step, s, np.zeros(2), P, np.zeros(3))
    one_line_error("finite", step, s, np.array([0.0, np.nan]), P)
    r = get_route("highway")
    pol = expert_policy(r, P)
    one_line_error("states0", drive, r, pol, np.zeros((0, 3)))
    one_line_error("stop_at", drive, r, pol, start_states(r), budget=1.0, stop_at=0.5)
    one_line_error("policy returned", drive, r, lambda x, i: np.zeros(1), start_states(r), max_steps=2)
    one_line_error("lookahead", pure_pursuit, r, s, P, -1.0)
    one_line_error("offsets", start_states, r, [(0.0, 0.0, 0.0)])


# ------------------------------------------------------------------ the bicycle, exactly
@pytest.mark.parametrize("steer", [1.0, 0.37, 0.05, -0.2, -1.0])
def test_constant_steer_follows_its_circle(steer):
    delta = steer * P.delta_max
    radius = P.wheelbase / math.tan(delta)  # signed: positive turns left
    rate = P.speed * P.dt * math.tan(delta) / P.wheelbase  # yaw change per step
    x0, y0, psi0 = 12.5, -3.0, 0.7
    cx, cy = x0 - radius * math.sin(psi0), y0 + radius * math.cos(psi0)
    s = np.array([[x0, y0, psi0]])
    for n in range(1, 60):
        s = step(s, np.array([steer]), P)
        x, y, psi = s[0]
        assert math.hypot(x - cx, y - cy) == pytest.approx(abs(radius), abs=1e-9)
        assert abs(angle_diff(psi, psi0 + n * rate)) < 1e-9
        # on the circle at the angle the heading implies
        assert x == pytest.approx(cx + radius * math.sin(psi0 + n * rate), abs=1e-9)
        assert y == pytest.approx(cy - radius * math.cos(psi0 + n * rate), abs=1e-9)


def test_zero_steer_is_a_straight_line():
    s0 = np.array([[1.0, 2.0, -2.5], [0.0, 0.0, 0.0], [-4.0, 7.0, math.pi / 2]])
    s = s0.copy()
    for n in range(1, 40):
        s = step(s, np.zeros(3), P)
        d = n * P.speed * P.dt
        np.testing.assert_allclose(s[:, 0], s0[:, 0] + d * np.cos(s0[:, 2]), atol=1e-9)
        np.testing.assert_allclose(s[:, 1], s0[:, 1] + d * np.sin(s0[:, 2]), atol=1e-9)
        np.testing.assert_allclose(angle_diff(s[:, 2], s0[:, 2]), 0.0, atol=1e-15)


def test_tiny_delta_is_continuous():
    """Across the series switch and down to 0 the step is smooth and matches the arc formula."""
    s0 = np.array([[0.0, 0.0, 0.4]])
    straight = step(s0, np.zeros(1), P)[0]
    for steer in [1e-300, 1e-15, 1e-9, 1e-7, 3e-6, 1e-5, 2e-5, 3e-5, 1e-4, 1e-3, 1e-2]:
        got = step(s0, np.array([steer]), P)[0]
        assert np.all(np.isfinite(got))
        # displacement from straight is ~ (v dt)^2 k / 2 to first order
        k = math.tan(steer * P.delta_max) / P.wheelbase
        dist = P.speed * P.dt
        lateral = (got[0] - straight[0]) * -math.sin(0.4) + (got[1] - straight[1]) * math.cos(0.4)
        assert lateral == pytest.approx(dist * dist * k / 2, rel=1e-3, abs=1e-15)
        if steer >= 1e-3:  # the naive arc formula has no cancellation trouble here
            r = 1 / k
            x = r * (math.sin(0.4 + dist * k) - math.sin(0.4))
            y = -r * (math.cos(0.4 + dist * k) - math.cos(0.4))
            assert got[:2] == pytest.approx([x, y], abs=1e-11)
    # a sign flip of a tiny steer is symmetric about the straight line
    a = step(s0, np.array([1e-8]), P)[0]
    b = step(s0, np.array([-1e-8]), P)[0]
    np.testing.assert_allclose((a[:2] + b[:2]) / 2, straight[:2], atol=1e-14)


@settings(max_examples=60, deadline=None)
@given(steer=st.floats(-1.2, 1.2), yaw=st.floats(-3.1, 3.1))
def test_step_keeps_speed_and_yaw_rate(steer, yaw):
    """Every step moves along an arc of length v dt: chord = 2 R sin(dpsi/2)."""
    s0 = np.array([[0.0, 0.0, yaw]])
    s = step(s0, np.array([steer]), P)[0]
    dpsi = P.speed * P.dt * math.tan(np.clip(steer, -1, 1) * P.delta_max) / P.wheelbase
    assert abs(angle_diff(s[2], yaw + dpsi)) < 1e-12
    half = dpsi / 2
    chord = P.speed * P.dt * (math.sin(half) / half if half else 1.0)
    assert math.hypot(s[0], s[1]) == pytest.approx(abs(chord), abs=1e-12)


def test_steer_bias_and_clip():
    s0 = np.array([[0.0, 0.0, 0.3], [5.0, 1.0, -1.0]])
    np.testing.assert_array_equal(step(s0, np.array([0.1, -0.2]), P, bias=0.05),
                                  step(s0, np.array([0.15, -0.15]), P))
    np.testing.assert_array_equal(step(s0, np.array([0.1, -0.2]), P, bias=np.array([0.05, -0.1])),
                                  step(s0, np.array([0.15, -0.3]), P))
    # the clip is on steer + bias
    np.testing.assert_array_equal(step(s0, np.array([0.8, -0.9]), P, bias=0.5),
                                  step(s0, np.array([1.0, -0.4]), P))
    np.testing.assert_array_equal(step(s0, np.array([7.0, -7.0]), P), step(s0, np.array([1.0, -1.0]), P))
    assert not np.shares_memory(step(s0, np.zeros(2), P), s0)


# ------------------------------------------------------------------ the expert and laps
def test_start_states(route):
    s = start_states(route)
    assert s.shape == (len(LAP_OFFSETS), 3)
    st_, cte, head, _ = route.project(s[:, 0], s[:, 1])
    np.testing.assert_allclose(cte, [o[0] for o in LAP_OFFSETS], atol=1e-12)
    np.testing.assert_allclose(angle_diff(s[:, 2], head), [o[1] for o in LAP_OFFSETS], atol=1e-12)
    np.testing.assert_allclose(np.minimum(st_, route.length - st_), 0.0, atol=1e-9)


def test_expert_drives_in_clear_within_budget(route):
    laps = drive(route, expert_policy(route, P), start_states(route, LAP_OFFSETS), P)
    nominal = math.ceil(route.length / (P.speed * P.dt))
    for lap, off in zip(laps, LAP_OFFSETS):
        assert isinstance(lap, LapResult)
        assert lap.passed and lap.fail_step is None
        assert lap.worst_cte < 0.3, (route.name, off, lap.worst_cte)
        assert lap.worst_cte == pytest.approx(np.max(np.abs(lap.cte)))
        assert lap.worst_cte >= abs(off[0])
        assert abs(lap.steps - nominal) <= 2
        assert lap.cte.shape == lap.station.shape == (lap.steps + 1,)
    # on the centre line the only error is cutting in at changes of curvature
    assert laps[1].worst_cte < 0.15


def test_lap_ends_after_exactly_one_traversal(route):
    laps = drive(route, expert_policy(route, P), start_states(route, LAP_OFFSETS), P)
    L = route.length
    for lap in laps:
        inc = np.mod(np.diff(lap.station) + L / 2, L) - L / 2
        assert np.all(inc > 0)
        progress = np.cumsum(inc)
        assert progress[-1] >= L > progress[-2]
        assert np.all((lap.station >= 0) & (lap.station < L))


def test_policy_sees_only_running_laps():
    r = get_route("arterial")
    seen = []

    def pol(states, idx):
        seen.append(idx.copy())
        assert states.shape == (idx.size, 3)
        return np.zeros(idx.size)

    s0 = start_states(r, [(0.0, 0.0), (0.0, 0.3)])  # the second heads off the road at once
    laps = drive(r, pol, s0, P, max_steps=100)
    assert seen[0].tolist() == [0, 1]
    assert seen[-1].tolist() == [0]
    assert laps[1].steps < laps[0].steps


@pytest.mark.parametrize("bias", [0.3, -0.3])
def test_large_bias_fails_and_trace_stops_past_3ft(route, bias):
    laps = drive(route, expert_policy(route, P), start_states(route, [(0.0, 0.0)]), P, bias=bias)
    lap = laps[0]
    assert not lap.passed and lap.fail_step is not None
    assert np.all(np.abs(lap.cte[: lap.fail_step]) <= BUDGET)
    assert abs(lap.cte[lap.fail_step]) > BUDGET
    assert lap.worst_cte == pytest.approx(abs(lap.cte[lap.fail_step]))
    assert abs(lap.cte[-1]) > STOP_AT and np.all(np.abs(lap.cte[:-1]) <= STOP_AT)
    assert lap.steps == len(lap.cte) - 1 < 100
    assert np.sign(lap.cte[-1]) == np.sign(bias)  # a left bias drifts left


def test_drive_bias_equals_policy_bias():
    r = get_route("highway")
    pol = expert_policy(r, P)
    s0 = start_states(r)
    a = drive(r, pol, s0, P, bias=0.02)
    b = drive(r, lambda s, i: pol(s, i) + 0.02, s0, P)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.cte, y.cte)
        assert x.fail_step == y.fail_step and x.steps == y.steps
    # a per-lap bias applies to its own lap only
    c = drive(r, pol, s0, P, bias=np.array([0.02, 0.0, 0.0]))
    np.testing.assert_array_equal(c[0].cte, a[0].cte)
    np.testing.assert_array_equal(c[1].cte, drive(r, pol, s0[1:2], P)[0].cte)


def test_small_bias_is_absorbed_by_the_expert(route):
    lap = drive(route, expert_policy(route, P), start_states(route, [(0.0, 0.0)]), P, bias=0.01)[0]
    assert lap.passed and lap.worst_cte < BUDGET


def test_failed_lap_that_recovers_still_fails():
    """A lap that leaves the budget but never reaches 3 ft is traced to the end and fails."""
    r = get_route("highway")
    lap = drive(r, expert_policy(r, P), start_states(r, [(0.75, 0.0)]), P)[0]
    assert lap.fail_step == 0 and not lap.passed
    assert lap.worst_cte == pytest.approx(0.75)
    assert abs(lap.steps - math.ceil(r.length / (P.speed * P.dt))) <= 2


def test_unfinished_lap_does_not_pass():
    r = get_route("highway")
    lap = drive(r, expert_policy(r, P), start_states(r, [(0.0, 0.0)]), P, max_steps=10)[0]
    assert lap.steps == 10 and lap.fail_step is None and not lap.passed


def test_pure_pursuit_on_the_centreline_of_an_arc():
    """On an arc, away from its ends, pure pursuit returns exactly the arc's steering."""
    r = get_route("arterial")
    ld = default_lookahead(P)
    for s in (r._starts[1][0] + 5.0, r._starts[7][0] + 10.0):  # inside a left and a right arc
        x, y, psi, k = r.centre(np.array([s]))
        u = pure_pursuit(r, np.stack([x, y, psi], axis=1), P, ld)
        assert u[0] == pytest.approx(math.atan(P.wheelbase * k[0]) / P.delta_max, abs=1e-9)


# ------------------------------------------------------------------ verdicts and their margin
def _zero(states, idx):
    return np.zeros(idx.size)


def test_every_lap_carries_its_margin_to_the_budget():
    """margin = budget - max |cte| over every traced tick: positive for a lap that kept the
    lane, negative (past the failing tick) for one that left it."""
    r = get_route("arterial")
    laps = drive(r, expert_policy(r, P), start_states(r, [(0.0, 0.0)]), P, max_steps=30)
    laps += drive(r, _zero, start_states(r, [(0.0, 0.3)]), P, max_steps=30)  # heads off the road
    kept, left = laps
    for lap in laps:
        assert lap.margin == BUDGET - np.max(np.abs(lap.cte))
    assert kept.margin > 0 and kept.verdict == "unfinished" and not kept.passed
    assert left.margin < -0.2 and left.verdict == "fail" and left.fail_step is not None
    tiny = get_route("tiny")
    full = drive(tiny, expert_policy(tiny, P), start_states(tiny, [(0.0, 0.0)]), P)[0]
    assert full.passed and full.margin > 0 and full.verdict == "pass"


def test_a_lap_within_the_reproducibility_margin_is_neither_pass_nor_fail():
    """The same drive judged against a budget just above, just below and beyond its worst
    |CTE|: within REPRODUCIBILITY_MARGIN_M of it the verdict is neither pass nor fail,
    whatever the lap gave in this run."""
    from sensopt.sim.laps import REPRODUCIBILITY_MARGIN_M as M, WITHIN_MARGIN

    r = get_route("tiny")
    s0 = start_states(r, [(0.1, 0.0)])
    worst = drive(r, expert_policy(r, P), s0, P)[0].worst_cte
    seen = {}
    for shift in (-2 * M, -0.5 * M, 0.0, 0.5 * M, 2 * M):
        lap = drive(r, expert_policy(r, P), s0, P, budget=worst + shift)[0]
        assert lap.margin == pytest.approx(shift, abs=1e-15)
        assert lap.passed == (shift >= 0)  # what this run gave
        seen[shift] = lap.verdict
    assert seen == {-2 * M: "fail", -0.5 * M: WITHIN_MARGIN, 0.0: WITHIN_MARGIN, 0.5 * M: WITHIN_MARGIN,
                    2 * M: "pass"}


def test_verdict_rules():
    from sensopt.sim.laps import REPRODUCIBILITY_MARGIN_M as M, WITHIN_MARGIN, case_verdict, lap_verdict

    assert lap_verdict(True, None, 0.3) == "pass"
    assert lap_verdict(False, 12, -0.3) == "fail"
    assert lap_verdict(False, None, 0.3) == "unfinished"
    assert lap_verdict(True, None, M) == lap_verdict(False, 3, -M) == WITHIN_MARGIN
    assert lap_verdict(True, None, float("nan")) == WITHIN_MARGIN
    assert lap_verdict(True, None, M, reproducibility=0.0) == "pass"
    assert case_verdict(["pass", WITHIN_MARGIN, "fail"]) == "fail"  # one lap out beyond the margin
    assert case_verdict(["pass", WITHIN_MARGIN, "unfinished"]) == WITHIN_MARGIN
    assert case_verdict(["pass", "unfinished"]) == "unfinished"
    assert case_verdict(["pass", "pass"]) == "pass"
