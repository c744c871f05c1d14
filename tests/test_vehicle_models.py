"""Vehicle presets and the linear / kinematic / dynamic tolerance models (sensopt.vehicle)."""
from __future__ import annotations

import dataclasses
import math
import time

import casadi as ca
import numpy as np
import pytest

from sensopt.vehicle.inputs import ToleranceError, ToleranceInputs, linear_tolerance
from sensopt.vehicle import (MODELS, PRESETS, TolResult, Vehicle, get_vehicle, horizon_for, speed_for, tolerance, tolerance_grid)
from sensopt.vehicle.models import DYNAMIC_PARAMETERS, PARAMETERS, THETA_PEAK
from helpers import one_line_error as _one_line_error

DEFAULTS = ToleranceInputs()
TESLA = PRESETS["tesla_model_3"]


def with_(inputs=DEFAULTS, **changes) -> ToleranceInputs:
    return dataclasses.replace(inputs, **changes)


def budget(b, inputs=DEFAULTS) -> ToleranceInputs:
    """The inputs with a CTE budget of b metres."""
    return with_(inputs, lane_width=inputs.vehicle_width + 2 * b)


def one_line_error(match, fn, *args, **kwargs) -> str:
    return _one_line_error(match, fn, *args, exc=ToleranceError, **kwargs)


# ------------------------------------------------------------------ presets


def test_presets_validate_and_say_where_their_numbers_come_from():
    assert set(PRESETS) == {"tesla_model_3", "compact_car", "suv", "delivery_van"}
    for name, veh in PRESETS.items():
        assert veh.name == name
        assert isinstance(veh, Vehicle)
        assert dataclasses.replace(veh) == veh  # re-runs the checks
        assert veh.source.strip()
        assert "placeholder" not in veh.source
        inp = veh.inputs()
        assert inp.vehicle_width == veh.vehicle_width and inp.wheelbase == veh.wheelbase
        assert 0 < veh.cg_to_front < veh.wheelbase
        # every preset understeers a little (stable at any speed), 0.5-2 deg/g
        assert 0.5 < veh.understeer_gradient_deg_per_g < 2.0, name


def test_one_vehicle_record_with_one_set_of_names():
    """The simulator, the presets, the tolerance inputs and models share one Vehicle record
    and its field names (issue 22)."""
    from sensopt.sim.plant import LoopSpec
    from sensopt.sim.vehicle import VehicleParams
    from sensopt.vehicle import GEOMETRY, NOMINAL, ToleranceInputs

    world = VehicleParams()
    assert world.vehicle is NOMINAL is TESLA and LoopSpec().dynamics() is TESLA
    inp = ToleranceInputs.of(PRESETS["suv"], speed=12.0)
    fields = {f.name for f in dataclasses.fields(Vehicle)}
    for k in GEOMETRY:  # the same numbers under the same names, everywhere
        assert k in fields and k in inp.as_dict()
        assert getattr(world, k) == getattr(TESLA, k) == getattr(DEFAULTS, k)
        assert getattr(inp, k) == getattr(PRESETS["suv"], k)
    assert inp == PRESETS["suv"].inputs(speed=12.0)
    # what results record (provenance.parameters.tolerance_inputs): the same keys, in order
    assert list(inp.as_dict()) == ["wheelbase", "vehicle_width", "lane_width", "speed", "t_cl", "delta_max_deg"]
    # dynamics where known: a vehicle without them serves every model but the dynamic one
    bare = Vehicle("bare", 3.005, 2.164, 70.0)
    assert not bare.has_dynamics
    assert tolerance(vehicle=bare).tol == tolerance().tol
    assert tolerance(model="kinematic", vehicle=bare, grad=False).tol == tolerance(model="kinematic", grad=False).tol
    one_line_error("has no single-track dynamics", tolerance, None, "dynamic", bare)
    one_line_error("or none; missing yaw_inertia", Vehicle, "half", 3.0, 2.0, 30.0, mass=1500.0,
                   cg_to_front=1.2, cornering_front=1e5, cornering_rear=1e5)


def test_one_bicycle_the_dynamic_models_linear_part_is_its_linearisation():
    """models.py integrates the single-track matrix exactly; the plant and the nonlinear check
    integrate the rates it linearises: one bicycle (sensopt.vehicle.bicycle)."""
    from sensopt.sim.plant import LoopSpec, Plant
    from sensopt.sim.vehicle import VehicleParams
    from sensopt.vehicle.bicycle import rear_axle_velocity, single_track_matrix, single_track_rates

    veh, v = TESLA, 13.0
    dyn = (v, veh.cg_to_front, veh.cg_to_rear, veh.mass, veh.yaw_inertia, veh.cornering_front, veh.cornering_rear)
    s = ca.SX.sym("s", 3)  # v_y, r, delta
    rates = ca.vertcat(*single_track_rates(s[0], s[1], s[2], *dyn))
    jac = np.array(ca.Function("rates_jacobian", [s], [ca.jacobian(rates, s)])(np.array([0.3, -0.1, 0.05])))
    np.testing.assert_allclose(jac, np.array(single_track_matrix(*dyn)), rtol=1e-12, atol=1e-12)
    # the plant's derivative is the bicycle's, on numpy arrays
    plant = Plant(LoopSpec(), dataclasses.replace(VehicleParams(speed=v), dt=LoopSpec().dt))
    yaw, vy, r, d = np.array([0.2]), np.array([0.3]), np.array([-0.1]), np.array([0.05])
    got = plant._deriv(yaw, vy, r, d)
    want = (*rear_axle_velocity(yaw, vy, r, v, veh.cg_to_rear), r, *single_track_rates(vy, r, d, *dyn))
    assert all(np.array_equal(a, b) for a, b in zip(got, want))


def test_estimated_dynamics_follow_the_stated_rules():
    """Iz = 0.95 m a b and Cf, Cr = coefficient/deg x axle load, as presets.py says."""
    g = 9.81
    rules = {"tesla_model_3": (0.20, 0.25), "compact_car": (0.20, 0.25), "delivery_van": (0.15, 0.18)}
    for name, (cf, cr) in rules.items():
        v = PRESETS[name]
        a, b, L = v.cg_to_front, v.cg_to_rear, v.wheelbase
        assert v.yaw_inertia == pytest.approx(0.95 * v.mass * a * b, rel=5e-3)
        assert v.cornering_front == pytest.approx(math.degrees(cf) * v.mass * g * b / L, rel=5e-3)
        assert v.cornering_rear == pytest.approx(math.degrees(cr) * v.mass * g * a / L, rel=5e-3)
        assert "estimate" in v.source
    srx = PRESETS["suv"]  # published (Althoff & Dolan 2014): taken as is
    assert (srx.mass, srx.yaw_inertia, srx.cg_to_front, srx.cg_to_rear) == pytest.approx(
        (2278.0, 3210.0, 1.292, 1.515))
    assert "Althoff" in srx.source


def test_tesla_geometry_is_the_seed_papers():
    assert TESLA.inputs() == DEFAULTS


def test_vehicle_lookup():
    assert get_vehicle("Delivery-Van") is PRESETS["delivery_van"]
    assert get_vehicle(TESLA) is TESLA
    one_line_error("unknown vehicle", get_vehicle, "tractor")
    one_line_error("unknown vehicle", tolerance, None, "linear", "tractor")
    one_line_error("cg_to_front", dataclasses.replace, TESLA, cg_to_front=4.0)
    one_line_error("mass", dataclasses.replace, TESLA, mass=-1.0)


# ------------------------------------------------------------------ the numbers


def test_linear_model_is_the_seed_papers_value():
    r = tolerance()
    assert isinstance(r, TolResult)
    assert r.model == "linear" and r.vehicle == "tesla_model_3" and r.inputs == DEFAULTS
    assert abs(r.tol - 0.012011) < 1e-6
    assert r.tol == pytest.approx(linear_tolerance(), rel=1e-14)
    assert MODELS == ("linear", "kinematic", "dynamic")


def test_inputs_default_to_the_vehicles_geometry():
    for name, veh in PRESETS.items():
        r = tolerance(vehicle=name)
        assert r.inputs == veh.inputs()
        assert r.tol == pytest.approx(linear_tolerance(veh.inputs()), rel=1e-14)


def test_gradient_names():
    for model in MODELS:
        g = tolerance(model=model).grad
        want = set(PARAMETERS) | (set(DYNAMIC_PARAMETERS) if model == "dynamic" else set())
        assert set(g) == want
        assert all(math.isfinite(x) for x in g.values())
    assert tolerance(model="dynamic", grad=False).grad == {}


def test_kinematic_model_tends_to_the_linear_one_as_the_error_vanishes():
    # the nonlinearity is set by the heading at T, about 2 B / (v T): shrink B, or lengthen T
    rel = [tolerance(budget(b), "kinematic").tol / tolerance(budget(b)).tol - 1
           for b in (0.3, 0.03, 0.003)]
    assert rel[0] > rel[1] > rel[2] > 0
    assert rel[1] < 1e-5 and rel[2] < 1e-7
    rel_t = [tolerance(with_(t_cl=t), "kinematic").tol / tolerance(with_(t_cl=t)).tol - 1
             for t in (1.85, 5.0, 20.0)]
    assert rel_t[0] > rel_t[1] > rel_t[2] > 0 and rel_t[2] < 1e-5


def test_kinematic_model_matches_its_closed_form_geometry():
    # independent: bisect v T (1 - cos th) / th = B on the rising branch, e = atan(th L / (v T)) / dmax
    for inp in (DEFAULTS, with_(speed=3.0, t_cl=1.0), budget(1.2, with_(speed=2.0, t_cl=1.5))):
        v, T, L, B = inp.speed, inp.t_cl, inp.wheelbase, inp.cte_budget
        lo, hi = 1e-12, THETA_PEAK
        for _ in range(200):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if v * T * (1 - math.cos(mid)) / mid < B else (lo, mid)
        e = math.atan(lo * L / (v * T)) / inp.delta_max
        assert tolerance(inp, "kinematic").tol == pytest.approx(e, rel=1e-10)


def test_dynamic_model_tends_to_the_kinematic_one_with_stiff_tyres():
    rel = []
    for k in (10.0, 100.0, 1000.0):
        stiff = dataclasses.replace(TESLA, cornering_front=TESLA.cornering_front * k,
                                    cornering_rear=TESLA.cornering_rear * k)
        rel.append(abs(tolerance(None, "dynamic", stiff).tol / tolerance(None, "kinematic", stiff).tol - 1))
    assert rel[0] > rel[1] > rel[2]
    assert rel[2] < 5e-4  # what is left is tan(delta) against delta, ~delta^2 / 3
    # and with a tiny budget as well, to the linear one
    stiff = dataclasses.replace(TESLA, cornering_front=TESLA.cornering_front * 1e4,
                                cornering_rear=TESLA.cornering_rear * 1e4)
    assert tolerance(budget(0.003), "dynamic", stiff).tol == pytest.approx(
        tolerance(budget(0.003)).tol, rel=5e-5)


def test_dynamic_model_tends_to_the_kinematic_one_at_low_speed():
    # same distance driven (v T fixed): the tyres' lag shrinks with v
    rel = []
    for v in (4.0, 1.0, 0.5):
        inp = with_(speed=v, t_cl=DEFAULTS.speed * DEFAULTS.t_cl / v)
        rel.append(tolerance(inp, "dynamic").tol / tolerance(inp, "kinematic").tol - 1)
    assert rel[0] > rel[1] > rel[2] > 0 and rel[2] < 1e-3


def test_dynamic_integration_is_converged_and_matches_cvodes():
    """tol moves < 1e-9 when the steps double; y_rear(T) at tol equals B under an independent
    CVODES integration of the stated equations."""
    for name, veh in PRESETS.items():
        for inp in (veh.inputs(), with_(veh.inputs(), speed=3.0, t_cl=3.0)):
            r = tolerance(inp, "dynamic", veh, grad=False)
            r2 = tolerance(inp, "dynamic", veh, grad=False, nq=256)
            assert abs(r2.tol / r.tol - 1) < 1e-9, name
            L = inp.wheelbase
            a = veh.cg_to_front * L / veh.wheelbase
            b = L - a
            m, Iz, Cf, Cr, v = veh.mass, veh.yaw_inertia, veh.cornering_front, veh.cornering_rear, inp.speed
            d = r.tol * inp.delta_max
            x = ca.SX.sym("x", 4)
            vy, rr, psi = x[0], x[1], x[2]
            af, ar = d - (vy + a * rr) / v, -(vy - b * rr) / v
            ode = ca.vertcat((Cf * af + Cr * ar) / m - v * rr, (a * Cf * af - b * Cr * ar) / Iz, rr,
                             v * ca.sin(psi) + vy * ca.cos(psi))
            F = ca.integrator("F", "cvodes", {"x": x, "ode": ode}, 0, inp.t_cl,
                              {"abstol": 1e-14, "reltol": 1e-13, "max_num_steps": 100000})
            xf = np.asarray(F(x0=[0, 0, 0, 0])["xf"]).ravel()
            assert (xf[3] - b * math.sin(xf[2])) / inp.cte_budget == pytest.approx(1, abs=1e-9), name


def test_dynamic_wheelbase_what_if_scales_the_centre_of_mass():
    L2 = 3.3
    scaled = dataclasses.replace(TESLA, wheelbase=L2, cg_to_front=TESLA.cg_to_front * L2 / TESLA.wheelbase)
    inp = with_(wheelbase=L2)
    assert tolerance(inp, "dynamic", TESLA).tol == pytest.approx(tolerance(inp, "dynamic", scaled).tol, rel=1e-12)


def test_preset_table():
    """The table in docs/vehicles.md (tol at each preset's own geometry, 3.5 m lane, 20 mph,
    T_cl 1.85 s)."""
    table = {"tesla_model_3": (0.012011, 0.012017, 0.014581),
             "compact_car": (0.023925, 0.023940, 0.029211),
             "suv": (0.024227, 0.024239, 0.030217),
             "delivery_van": (0.017727, 0.017731, 0.022715)}
    for name, want in table.items():
        got = tuple(tolerance(model=m, vehicle=name, grad=False).tol for m in MODELS)
        assert got == pytest.approx(want, abs=6e-7), name


# ------------------------------------------------------------------ derivatives


def _fd(model, inputs, veh, name, rel_step=1e-5):
    if name in PARAMETERS:
        x = getattr(inputs, name)
        h = rel_step * x
        up = tolerance(with_(inputs, **{name: x + h}), model, veh, grad=False).tol
        dn = tolerance(with_(inputs, **{name: x - h}), model, veh, grad=False).tol
    else:
        x = getattr(veh, name)
        h = rel_step * x
        up = tolerance(inputs, model, dataclasses.replace(veh, **{name: x + h}), grad=False).tol
        dn = tolerance(inputs, model, dataclasses.replace(veh, **{name: x - h}), grad=False).tol
    return (up - dn) / (2 * h)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("case", ["tesla", "van_fast"])
def test_ad_gradient_equals_central_differences(model, case):
    veh = TESLA if case == "tesla" else PRESETS["delivery_van"]
    inp = veh.inputs() if case == "tesla" else with_(veh.inputs(), speed=22.0, t_cl=1.2)
    r = tolerance(inp, model, veh)
    for name, ad in r.grad.items():
        fd = _fd(model, inp, veh, name)
        assert ad == pytest.approx(fd, rel=1e-5), (model, name, ad, fd)


# ------------------------------------------------------------------ grids and inverses


@pytest.mark.parametrize("model", MODELS)
def test_grid_equals_pointwise_calls(model):
    T = np.linspace(0.8, 3.0, 4)
    v = np.linspace(4.0, 30.0, 5)
    g = tolerance_grid(model=model, grad=True, t_cl=T[:, None], speed=v[None, :])
    assert g.tol.shape == (4, 5) and set(g.swept) == {"t_cl", "speed"}
    for i in (0, 3):
        for j in (0, 2, 4):
            r = tolerance(with_(t_cl=T[i], speed=v[j]), model)
            assert g.tol[i, j] == pytest.approx(r.tol, rel=1e-12)
            for k, x in r.grad.items():
                assert g.grad[k][i, j] == pytest.approx(x, rel=1e-9)


def test_grid_marks_missing_tolerances_nan_and_is_quick():
    v = np.linspace(0.5, 30.0, 50)
    T = np.linspace(0.3, 4.0, 50)
    t0 = time.perf_counter()
    g = tolerance_grid(model="kinematic", t_cl=T[:, None], speed=v[None, :])
    assert time.perf_counter() - t0 < 2.0
    assert np.isnan(g.tol[0, 0])  # 0.5 m/s for 0.3 s: even full lock stays in the lane
    assert np.isfinite(g.tol[-1, -1])
    with pytest.raises(ToleranceError):
        tolerance(with_(t_cl=T[0], speed=v[0]), "kinematic")
    g = tolerance_grid(model="dynamic", vehicle="suv", speed=np.linspace(5, 30, 6),
                       mass=np.array([1800.0, 2278.0, 2800.0])[:, None])
    assert g.tol.shape == (3, 6) and np.all(np.isfinite(g.tol))
    assert np.all(np.diff(g.tol, axis=1) < 0)  # tol falls with speed


def test_grid_rejects_bad_parameters():
    one_line_error("speed", tolerance_grid, speed=np.array([5.0, -1.0]))
    one_line_error("lane_width", tolerance_grid, lane_width=np.array([3.5, 2.0]))
    one_line_error("cannot sweep", tolerance_grid, model="linear", mass=np.array([1.0]))
    one_line_error("cannot sweep", tolerance_grid, model="dynamic", colour=np.array([1.0]))


@pytest.mark.parametrize("model", MODELS)
def test_horizon_and_speed_invert_the_tolerance(model):
    for veh in (TESLA, PRESETS["compact_car"]):
        inp = veh.inputs()
        tol0 = tolerance(inp, model, veh, grad=False).tol
        assert horizon_for(tol0, inp, model, veh) == pytest.approx(inp.t_cl, rel=1e-9)
        assert speed_for(tol0, inp, model, veh) == pytest.approx(inp.speed, rel=1e-9)
        for x in (0.4 * tol0, 3 * tol0):
            T = horizon_for(x, inp, model, veh)
            assert tolerance(with_(inp, t_cl=T), model, veh).tol == pytest.approx(x, rel=1e-8)
            v = speed_for(x, inp, model, veh)
            assert tolerance(with_(inp, speed=v), model, veh).tol == pytest.approx(x, rel=1e-8)
            # the highest such speed: just above it the tolerance is smaller
            assert tolerance(with_(inp, speed=1.01 * v), model, veh).tol < x
            assert tolerance(with_(inp, speed=0.99 * v), model, veh).tol > x


def test_horizon_and_speed_errors():
    one_line_error("no horizon", horizon_for, 1e-6)  # linear: T_cl ~ 200 s
    one_line_error("no horizon", horizon_for, 1e-6, model="kinematic")
    one_line_error("tol_value", horizon_for, -0.1)
    one_line_error("tol_value", speed_for, float("nan"), model="dynamic")
    one_line_error("exceeds the steering limit", speed_for, 1.5, model="kinematic")


# ------------------------------------------------------------------ bad parameters


def test_bad_parameters_are_tolerance_errors():
    for model in MODELS:
        one_line_error("speed", lambda: tolerance(with_(speed=-1.0), model))
        one_line_error("lane_width", lambda: tolerance(with_(lane_width=2.0), model))
        one_line_error("t_cl", lambda: tolerance(with_(t_cl=0.0), model))
        one_line_error("t_cl", lambda: tolerance(with_(t_cl=-1.0), model))
    one_line_error("unknown tolerance model", tolerance, None, "quadratic")
    one_line_error("unknown tolerance model", tolerance_grid, None, "quadratic")
    one_line_error("unknown tolerance model", horizon_for, 0.01, None, "quadratic")
    one_line_error("ToleranceInputs", tolerance, {"speed": 3.0})


def test_no_tolerance_is_a_tolerance_error_that_says_why():
    # full lock cannot reach the budget in time: the tolerance would exceed the limit
    for model in ("kinematic", "dynamic"):
        one_line_error("steering limit", tolerance, with_(speed=0.5), model)
    # a huge budget, reachable only after the car has turned around
    one_line_error("turns around", tolerance, budget(2.5, with_(speed=2.0, t_cl=1.5)), "kinematic")


# ------------------------------------------------------------------ speed


def test_calls_are_fast_after_the_first():
    for model in MODELS:
        tolerance(model=model)
        t0 = time.perf_counter()
        for _ in range(20):
            tolerance(with_(speed=9.5), model)
        assert (time.perf_counter() - t0) / 20 < 0.05, model
