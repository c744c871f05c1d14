"""The lane tolerance from the linearised kinematic bicycle, and its input checks."""
from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sensopt.vehicle.inputs import ToleranceError, ToleranceInputs, linear_tolerance

DEFAULTS = ToleranceInputs()


def with_(**changes) -> ToleranceInputs:
    return dataclasses.replace(DEFAULTS, **changes)


def tolerance_error(match: str, **changes) -> str:
    with pytest.raises(ToleranceError) as info:
        with_(**changes)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert match in msg, f"{match!r} not in {msg!r}"
    return msg


# ------------------------------------------------------------------ the number


def test_default_tolerance_is_the_seed_papers_value():
    tol = linear_tolerance()
    assert round(tol, 6) == 0.012011
    assert abs(tol - 0.0120110) < 5e-7


def test_default_call_equals_explicit_defaults():
    assert linear_tolerance() == linear_tolerance(ToleranceInputs())


def test_defaults_are_the_tesla_model_3_at_20_mph():
    d = DEFAULTS.as_dict()
    assert d == {"wheelbase": 3.005, "vehicle_width": 2.164, "lane_width": 3.5,
                 "speed": 8.9408, "t_cl": 1.85, "delta_max_deg": 70.0}
    assert math.isclose(d["speed"], 20 * 0.44704)  # 20 mph in m/s


def test_formula_by_hand():
    L, w_v, w_l, v, T, deg = 2.7, 1.9, 3.7, 12.0, 1.2, 35.0
    p = ToleranceInputs(L, w_v, w_l, v, T, deg)
    budget = (3.7 - 1.9) / 2  # 0.9 m of cross-track error either side
    assert math.isclose(p.cte_budget, budget, rel_tol=1e-15)
    assert math.isclose(p.delta_max, 35.0 * math.pi / 180.0, rel_tol=1e-15)
    by_hand = 2 * 2.7 * 0.9 / (12.0 ** 2 * 1.2 ** 2 * (35.0 * math.pi / 180.0))
    assert math.isclose(linear_tolerance(p), by_hand, rel_tol=1e-13)


def test_default_formula_by_hand():
    by_hand = 2 * 3.005 * ((3.5 - 2.164) / 2) / (8.9408 ** 2 * 1.85 ** 2 * math.radians(70.0))
    assert math.isclose(linear_tolerance(), by_hand, rel_tol=1e-13)


def test_integers_are_accepted():
    p = ToleranceInputs(3, 2, 4, 10, 2, 45)
    assert math.isclose(linear_tolerance(p), 2 * 3 * 1 / (100 * 4 * math.radians(45)))


# ------------------------------------------------------------------ bad inputs


@pytest.mark.parametrize("speed", [0.0, -1.0, -8.9408, 0])
def test_speed_must_be_positive(speed):
    tolerance_error("speed", speed=speed)


@pytest.mark.parametrize("t_cl", [0.0, -0.5, 0])
def test_t_cl_must_be_positive(t_cl):
    tolerance_error("t_cl", t_cl=t_cl)


@pytest.mark.parametrize("name", ["wheelbase", "vehicle_width", "lane_width", "speed", "t_cl",
                                  "delta_max_deg"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 0.0, -1.0, "3.0", None])
def test_every_parameter_refuses_non_positive_or_non_finite(name, bad):
    tolerance_error(name, **{name: bad})


@pytest.mark.parametrize("lane", [2.164, 2.0, 1.0])
def test_lane_must_be_wider_than_the_vehicle(lane):
    msg = tolerance_error("lane_width", lane_width=lane)
    assert "vehicle_width" in msg


def test_vehicle_wider_than_lane():
    msg = tolerance_error("vehicle_width", vehicle_width=3.6)
    assert "lane_width" in msg


@pytest.mark.parametrize("deg", [90.0, 90, 120.0, 360.0])
def test_steering_limit_must_be_below_90_degrees(deg):
    tolerance_error("delta_max_deg", delta_max_deg=deg)


def test_steering_limit_just_below_90_is_accepted():
    assert linear_tolerance(with_(delta_max_deg=89.999)) > 0


def test_tolerance_error_is_a_value_error():
    assert issubclass(ToleranceError, ValueError)


# ------------------------------------------------------------------ scaling

positive = st.floats(min_value=0.05, max_value=50.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(t1=positive, t2=positive)
def test_tolerance_scales_as_inverse_square_of_t_cl(t1, t2):
    a = linear_tolerance(with_(t_cl=t1))
    b = linear_tolerance(with_(t_cl=t2))
    assert math.isclose(a / b, (t2 / t1) ** 2, rel_tol=1e-12)
    assert math.isclose(a * t1 ** 2, b * t2 ** 2, rel_tol=1e-12)


@settings(max_examples=60, deadline=None)
@given(v1=positive, v2=positive)
def test_tolerance_scales_as_inverse_square_of_speed(v1, v2):
    a = linear_tolerance(with_(speed=v1))
    b = linear_tolerance(with_(speed=v2))
    assert math.isclose(a / b, (v2 / v1) ** 2, rel_tol=1e-12)


@settings(max_examples=40, deadline=None)
@given(L=positive, v=positive, t=positive, deg=st.floats(0.5, 89.5),
       w_v=st.floats(0.5, 3.0), extra=st.floats(0.01, 3.0))
def test_tolerance_is_positive_and_linear_in_wheelbase_and_budget(L, v, t, deg, w_v, extra):
    p = ToleranceInputs(L, w_v, w_v + extra, v, t, deg)
    tol = linear_tolerance(p)
    assert tol > 0 and math.isfinite(tol)
    assert math.isclose(linear_tolerance(dataclasses.replace(p, wheelbase=2 * L)), 2 * tol,
                        rel_tol=1e-12)
    assert math.isclose(tol * v ** 2 * t ** 2 * math.radians(deg) / (2 * L), extra / 2,
                        rel_tol=1e-9)


# ------------------------------------------------------------------ physical ranges


@pytest.mark.parametrize("name, bad", [("t_cl", 1e-200), ("t_cl", 1e200), ("t_cl", 61.0), ("speed", 1e-200),
                                       ("speed", 1e200), ("speed", 100.5), ("wheelbase", 1e300),
                                       ("delta_max_deg", 1e-300), ("vehicle_width", 1e-300),
                                       ("lane_width", 1e300)])
def test_every_input_is_in_its_physical_range(name, bad):
    """1e-200 s and 1e200 s used to divide by zero or overflow; every input has a range."""
    msg = tolerance_error(name, **{name: bad})
    assert "must be" in msg


def test_the_ranges_ends_are_accepted_and_give_a_finite_tol():
    from sensopt.vehicle.inputs import RANGES

    for name, (lo, hi, _) in RANGES.items():
        top = math.nextafter(hi, 0) if name == "delta_max_deg" else hi
        for v in (lo, top):
            changes = {name: v}
            if name == "vehicle_width":
                changes["lane_width"] = v + 1.0
            if name == "lane_width":  # wider than the narrowest vehicle
                changes = {name: max(v, 2 * RANGES["vehicle_width"][0]),
                           "vehicle_width": RANGES["vehicle_width"][0]}
            tol = linear_tolerance(with_(**changes))
            assert math.isfinite(tol) and tol > 0, (name, v, tol)


def test_grids_are_checked_by_the_same_rule():
    import numpy as np

    from sensopt.vehicle.inputs import check_inputs

    d = DEFAULTS.as_dict()
    check_inputs({**d, "t_cl": np.array([1.0, 2.0])})
    with pytest.raises(ToleranceError, match=r"t_cl must be between .* got 1e\+200 \(grid point 1\)"):
        check_inputs({**d, "t_cl": np.array([1.0, 1e200])})
    with pytest.raises(ToleranceError, match="lane_width"):
        check_inputs({**d, "lane_width": np.array([3.5, 2.0])})


def test_vehicle_models_grids_use_the_one_rule():
    import numpy as np

    from sensopt.vehicle import tolerance_grid

    with pytest.raises(ToleranceError, match="speed must be between"):
        tolerance_grid(speed=np.array([5.0, 1e200]))


def test_window_poses_refuses_a_spacing_that_is_not_a_distance():
    from sensopt.vehicle.inputs import window_poses

    assert window_poses(DEFAULTS, 14.3) == 2
    for spacing in (5e-324, 1e-9, 0.0, -5.0, math.nan, math.inf):
        with pytest.raises(ToleranceError, match="spacing"):
            window_poses(DEFAULTS, spacing)
