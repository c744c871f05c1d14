"""The plant between command and road: latency, actuator, vehicle model, against closed forms."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sensopt.sim.laps import LAP_OFFSETS, drive, expert_policy, start_states
from sensopt.sim.plant import LoopSpec, Plant
from sensopt.sim.roads import get_route
from sensopt.sim.vehicle import VehicleError, VehicleParams, step
from sensopt.vehicle import get_vehicle
from helpers import one_line_error

P = VehicleParams()


def test_ideal_loop_steps_exactly_like_the_kinematic_bicycle():
    rng = np.random.default_rng(0)
    plant = Plant(LoopSpec.ideal(), P)
    poses = rng.normal(size=(50, 3))
    ps = plant.start(poses)
    for _ in range(5):
        u = rng.uniform(-1.2, 1.2, size=50)
        b = rng.normal(0, 0.1, size=50)
        want = step(ps.pose, u, P, b)
        ps = plant.step(ps, u, b)
        assert np.array_equal(ps.pose, want)


def _straight(loop, steer, ticks):
    """Poses of one car from the origin heading +x under a constant command."""
    plant = Plant(loop, P)
    ps = plant.start([[0.0, 0.0, 0.0]])
    out = [ps]
    for _ in range(ticks):
        ps = plant.step(ps, np.array([steer]))
        out.append(ps)
    return out


@pytest.mark.parametrize("latency", [0, 1, 3])
def test_a_constant_command_drifts_on_the_kinematic_circle_after_the_latency(latency):
    loop = LoopSpec(latency_ticks=latency, actuator_tau_s=0.0, rate_limit_deg_s=math.inf,
                    vehicle_model="kinematic", substeps=4)
    u = 0.02
    states = _straight(loop, u, 12)
    R = P.wheelbase / math.tan(u * P.delta_max)
    for k, ps in enumerate(states):
        t = max(k - latency, 0) * P.dt  # seconds the wheel has been turned
        phi = P.speed * t / R
        x, y, yaw = ps.pose[0]
        assert yaw == pytest.approx(phi, abs=1e-12)
        assert y == pytest.approx(R * (1 - math.cos(phi)), abs=1e-9)
        x0 = P.speed * min(k, latency) * P.dt  # straight while the command waits
        assert x == pytest.approx(x0 + R * math.sin(phi), abs=1e-9)


@pytest.mark.parametrize("tau,substeps", [(0.1, 1), (0.1, 10), (0.35, 7)])
def test_actuator_step_response_is_the_first_order_lag(tau, substeps):
    loop = LoopSpec(latency_ticks=0, actuator_tau_s=tau, rate_limit_deg_s=math.inf,
                    vehicle_model="kinematic", substeps=substeps)
    u = 0.05
    target = u * P.delta_max
    for k, ps in enumerate(_straight(loop, u, 10)):
        assert ps.delta[0] == pytest.approx(target * (1 - math.exp(-k * P.dt / tau)), rel=1e-12, abs=1e-15)


def test_rate_limit_ramps_the_wheel_at_its_rate():
    rate = 10.0  # deg/s
    loop = LoopSpec(latency_ticks=0, actuator_tau_s=0.0, rate_limit_deg_s=rate,
                    vehicle_model="kinematic", substeps=5)
    u = 0.1  # 7 deg: reached after 0.7 s
    target = u * P.delta_max
    for k, ps in enumerate(_straight(loop, u, 6)):
        assert ps.delta[0] == pytest.approx(min(math.radians(rate) * k * P.dt, target), abs=1e-12)


def test_dynamic_model_settles_at_the_single_track_steady_state_yaw_rate():
    veh = get_vehicle("tesla_model_3")
    loop = LoopSpec(latency_ticks=0, actuator_tau_s=0.0, rate_limit_deg_s=math.inf,
                    vehicle_model="dynamic", substeps=20)
    u = 0.01
    delta = u * P.delta_max
    a, b, L, v = veh.cg_to_front, veh.wheelbase - veh.cg_to_front, veh.wheelbase, P.speed
    K = veh.mass / L * (b / veh.cornering_front - a / veh.cornering_rear)  # rad / (m/s^2)
    r_ss = v * delta / (L + K * v * v)
    ps = _straight(loop, u, 60)[-1]  # 12 s: the yaw mode has long settled
    assert ps.r[0] == pytest.approx(r_ss, rel=1e-6)
    kinematic = v * math.tan(delta) / L
    assert ps.r[0] < kinematic  # an understeering car turns less than the kinematic bicycle


def test_honest_expert_keeps_its_lane_through_latency_actuator_and_tyres():
    for name in ("highway", "arterial", "highway-reverse", "arterial-reverse"):
        route = get_route(name)
        loop = LoopSpec()
        expert = expert_policy(route, P, loop=loop)
        laps = drive(route, expert, start_states(route, LAP_OFFSETS), P, loop=loop)
        assert all(lap.passed for lap in laps), name
        if name == "arterial":  # the predictor's memory starts afresh with every drive (one route says so)
            again = drive(route, expert, start_states(route, LAP_OFFSETS), P, loop=loop)
            assert all(np.array_equal(a.cte, b.cte) for a, b in zip(laps, again))


@pytest.mark.parametrize("field,value,needle", [
    ("rate_hz", 0, "rate_hz"), ("latency_ticks", -1, "latency_ticks"),
    ("latency_ticks", 1.5, "latency_ticks"), ("actuator_tau_s", math.nan, "actuator_tau_s"),
    ("rate_limit_deg_s", 0, "rate_limit_deg_s"), ("vehicle_model", "hovercraft", "vehicle_model"),
    ("vehicle", "tractor", "tractor"), ("substeps", 0, "substeps"),
])
def test_bad_loop_parameters_are_one_line_errors(field, value, needle):
    one_line_error(needle, LoopSpec, **{field: value})


def test_loop_record_round_trips_and_refuses_unknown_keys():
    loop = LoopSpec(latency_ticks=2, rate_limit_deg_s=math.inf)
    assert LoopSpec.from_dict(loop.as_dict()) == loop
    one_line_error("unknown [world.loop] keys", LoopSpec.from_dict, {"latency": 1})


def test_the_vehicle_period_must_be_the_loops():
    with pytest.raises(VehicleError, match="control period"):
        Plant(LoopSpec(rate_hz=10.0), P)


@pytest.mark.parametrize("name", ["highway", "arterial", "highway-reverse", "arterial-reverse"])
def test_the_teacher_keeps_its_lane_from_the_pose_alone_where_pure_pursuit_does_not(name):
    from sensopt.sim.expert import pure_pursuit, teacher

    route = get_route(name)
    loop = LoopSpec()
    starts = start_states(route, LAP_OFFSETS)
    taught = drive(route, lambda s, a: teacher(route, s, P, loop), starts, P, loop=loop)
    assert all(lap.passed for lap in taught), name
    # pure pursuit from the visible pose at its 0.6 s look-ahead: a tick of latency makes it
    # oscillate out of the lane (docs/closedloop.md): why the students need another teacher
    naive = drive(route, lambda s, a: pure_pursuit(route, s, P), starts, P, loop=loop)
    assert not any(lap.passed for lap in naive)


def test_under_the_ideal_loop_the_teacher_is_pure_pursuit_bit_for_bit():
    from sensopt.sim.expert import pure_pursuit, teacher

    route = get_route("arterial")
    x, y, psi, _ = route.centre(np.linspace(0, route.length, 50, endpoint=False))
    poses = np.stack([x + 0.3, y - 0.2, psi + 0.05], axis=1)
    assert np.array_equal(teacher(route, poses, P, LoopSpec.ideal()), pure_pursuit(route, poses, P))
    assert np.array_equal(teacher(route, poses, P, None), pure_pursuit(route, poses, P))
    assert not np.array_equal(teacher(route, poses, P, LoopSpec()), pure_pursuit(route, poses, P))
