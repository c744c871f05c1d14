"""Profile classes and their exact criterion: the dynamic programme, the MILP and the LP
relaxation against brute force on tiny instances, and against each other."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import sensopt.solvers as solvers
from sensopt.criterion.profile import ProfileClass, maximise, parse_profile, parse_profiles
from sensopt.solvers import dp
from sensopt.solvers.dp import PiecewiseUpper

GRID = 8  # breakpoints, kinks and rate limits on multiples of 1/8: brute force is exact
CLASSES = ["square", "triangle", "rate:0.125", "rate:0.25", "rate:0.5", "segments:2",
           "segments:3", "onset", "clearing", "monotone"]


@st.composite
def uppers(draw, max_poses=4):
    """Random piecewise-linear functions whose breakpoints all lie on the 1/8 grid."""
    P = draw(st.integers(1, max_poses))
    pose, a, b, slope, icpt, cap = [], [], [], [], [], []
    for p in range(P):
        cuts = sorted(draw(st.sets(st.integers(1, GRID - 1), max_size=3)))
        edges = [0] + cuts + [GRID]
        for lo, hi in zip(edges[:-1], edges[1:]):
            k = draw(st.floats(-3, 3, allow_nan=False))
            c = draw(st.floats(-1, 1, allow_nan=False))
            if draw(st.booleans()) and hi - lo >= 2:  # a kink on the grid inside the piece
                at = draw(st.integers(lo + 1, hi - 1)) / GRID
                cp = k * at + c
            else:
                cp = 1e6
            pose.append(p)
            a.append(lo / GRID)
            b.append(hi / GRID)
            slope.append(k)
            icpt.append(c)
            cap.append(cp)
    arr = lambda v: np.array(v, dtype=np.float64)  # noqa: E731
    return PiecewiseUpper(P, np.array(pose), arr(a), arr(b), arr(slope), arr(icpt), arr(cap))


def brute(g: PiecewiseUpper, cls: ProfileClass) -> float:
    """Max of the mean over every profile on the 1/8 grid that belongs to the class."""
    grid = np.arange(GRID + 1) / GRID
    V = g.evaluate(grid)  # (P, 9)
    P = g.P
    W = P if cls.window is None else min(cls.window, P)
    best = -np.inf
    for combo in itertools.product(range(GRID + 1), repeat=W):
        s = grid[list(combo)]
        if not cls.base.contains(s):
            continue
        for st_ in range(P - W + 1):
            best = max(best, float(V[np.arange(st_, st_ + W), list(combo)].mean()))
    return best


settings_small = settings(max_examples=60, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])


# found by a random run: the rate candidates hold 0.12499999999999989 (the kink at
# 0.8749999999999999 less 6 r) beside the edge 0.125, and the maximiser steps through it
KINK_BESIDE_EDGE = PiecewiseUpper(
    3, np.array([0, 1, 1, 1, 1, 2]), np.array([0.0, 0.0, 0.125, 0.25, 0.375, 0.0]),
    np.array([1.0, 0.125, 0.25, 0.375, 1.0, 1.0]), np.array([0.0, 0.0, 0.0, 0.0, 1e-11, 0.0]),
    np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0]), np.array([1e6, 1e6, 1e6, 1e6, 8.749999999999999e-12, 1e6]))


@settings_small
@given(uppers(), st.sampled_from(CLASSES))
@example(KINK_BESIDE_EDGE, "rate:0.125")
def test_dp_equals_brute_force(g, name):
    cls = parse_profile(name)
    m = maximise(g, cls, "dp")
    want = brute(g, cls)
    assert m.value == pytest.approx(want, abs=1e-9)
    assert m.value >= want  # padded upwards, never below
    # the maximiser attains the value and belongs to the class up to the programme's 1e-12
    # relaxation (DPResult.profile): projecting it moves it by no more than rounding. g is
    # evaluated at the maximiser itself, since g may jump at a piece edge, and a move of
    # 1e-16 across one (a kink at 0.8749999999999999 less 6 r) changes g's value there.
    got = g.value_at(m.profile).mean()
    assert got == pytest.approx(m.value, abs=1e-9)
    prof = cls.project(m.profile)
    assert cls.contains(prof)
    assert np.max(np.abs(prof - m.profile)) <= 1e-12


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(uppers(max_poses=5), st.sampled_from(CLASSES), st.integers(1, 3))
def test_windowed_dp_equals_brute_force(g, name, W):
    cls = parse_profile(name).windowed(W)
    m = maximise(g, cls, "dp")
    assert m.value == pytest.approx(brute(g, cls), abs=1e-9)
    if W < g.P:
        st_, en = m.window
        assert en - st_ == W
        assert np.all(m.profile[:st_] == 0) and np.all(m.profile[en:] == 0)


needs_highs = pytest.mark.skipif("highs" not in solvers.available(), reason="highspy not installed")
needs_clarabel = pytest.mark.skipif("clarabel" not in solvers.available(),
                                    reason="cvxpy with clarabel not installed")


@needs_highs
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(uppers(), st.sampled_from(CLASSES))
def test_milp_equals_dp(g, name):
    cls = parse_profile(name)
    exact = maximise(g, cls, "dp").value
    m = maximise(g, cls, "highs")
    assert m.status == "optimal"
    assert m.value >= exact - 1e-9  # the dual bound is an upper bound
    assert m.value == pytest.approx(exact, abs=1e-6)
    assert cls.contains(cls.project(m.profile))


@needs_clarabel
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(uppers(max_poses=3), st.sampled_from(CLASSES))
def test_lp_relaxation_bounds_the_exact_value(g, name):
    cls = parse_profile(name)
    exact = maximise(g, cls, "dp").value
    try:
        m = maximise(g, cls, "clarabel")
    except solvers.SolverError as exc:  # an interior-point "inaccurate" end gives no bound
        assert "no bound" in str(exc)
        return
    assert m.info["relaxed"] or not np.any(g.pose)  # z relaxed (nothing to relax if one piece)
    assert m.value >= exact - 1e-6


def test_rate_limit_uses_shifted_candidates():
    # pose 0 peaks at s = 1/2; pose 1 rewards s near 0 steeply: with r = 0.2 the optimum
    # puts s_1 = 0.3, a point that is a breakpoint of neither function
    g = PiecewiseUpper(2, np.array([0, 0, 1]), np.array([0.0, 0.5, 0.0]), np.array([0.5, 1.0, 1.0]),
                       np.array([2.0, -2.0, -1.0]), np.array([0.0, 2.0, 0.0]), np.full(3, 1e6))
    m = maximise(g, parse_profile("rate:0.2"), "dp")
    assert m.value * 2 == pytest.approx(1.0 - 0.3, abs=1e-9)
    assert m.profile == pytest.approx([0.5, 0.3])


def test_dp_refuses_a_candidate_set_beyond_its_limit():
    g = PiecewiseUpper(1, np.zeros(4, dtype=int), np.array([0, .25, .5, .75]), np.array([.25, .5, .75, 1.]),
                       np.ones(4), np.zeros(4), np.full(4, 1e6))
    with pytest.raises(dp.TooLarge):
        dp.maximise(g, "rate", 1e-4, limit=1000)
    if "highs" in solvers.available():  # maximise falls back to the MILP and says so
        m = maximise(g, parse_profile("rate:0.0001"), "dp", dp_limit=1000)
        assert "MILP" in m.info["dp"] and m.value == pytest.approx(1.0, abs=1e-6)


def test_pieces_must_tile_the_unit_interval():
    with pytest.raises(ValueError, match="tile"):
        PiecewiseUpper(1, np.array([0, 0]), np.array([0.0, 0.6]), np.array([0.5, 1.0]),
                       np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        PiecewiseUpper(1, np.array([0]), np.array([0.0]), np.array([1.0]), np.array([np.nan]),
                       np.zeros(1), np.zeros(1))


@pytest.mark.parametrize("spec, name", [
    ("square", "square"), ("single", "square"), ("free", "triangle"), ("rate:0", "square"),
    ("rate:1", "triangle"), ("rate:0.10", "rate:0.1"), ("segments:1", "square"),
    ("segments:4", "segments:4"), ("monotone", "monotone"), ("onset@window3", "onset@window3"),
    ("triangle@window2", "triangle@window2"), ("circle", "circle"),
])
def test_profile_specs_parse_to_canonical_names(spec, name):
    assert parse_profile(spec).name == name


@pytest.mark.parametrize("spec", ["rate:-1", "rate:x", "segments:0", "segments:2.5", "wiggly",
                                  "square@windowx", "square@window0"])
def test_bad_profile_specs_are_refused(spec):
    with pytest.raises(ValueError):
        parse_profile(spec)


def test_default_profiles_and_dedup():
    names = [c.name for c in parse_profiles("square,single,triangle")]
    assert names == ["square", "triangle"]
    assert [c.name for c in parse_profiles(None)][:3] == ["circle", "square", "triangle"]


@given(st.lists(st.floats(0, 1), min_size=1, max_size=12),
       st.sampled_from(["square", "rate:0.1", "onset", "clearing", "monotone", "segments:2"]))
def test_projection_lands_in_the_class(s, name):
    cls = parse_profile(name)
    assert cls.contains(cls.project(np.array(s)))


# ------------------------------------------------------------------ class parameters where they enter


@pytest.mark.parametrize("spec", ["rate:5", "rate:1.5", "segments:1e300", "segments:1e20"])
def test_class_parameters_outside_their_range_are_refused(spec):
    with pytest.raises(ValueError, match="profile class"):
        parse_profile(spec)


@pytest.mark.parametrize("text", [",,,", "", " , "])
def test_a_list_naming_no_class_is_an_error_not_the_defaults(text):
    with pytest.raises(ValueError, match="no profile class"):
        parse_profiles(text)


@given(uppers(max_poses=3))
@settings(max_examples=30, deadline=None)
def test_segments_at_or_beyond_the_poses_is_the_free_class(g):
    free = dp.maximise(g, "free")
    for k in (g.P, g.P + 1, 10**8):
        r = dp.maximise(g, "segments", k)
        assert r.value == free.value


def test_segments_beyond_the_poses_allocates_no_table():
    """The table of segments:K is (P, K, candidates): 10**6 runs on 3 poses held 100 MB."""
    import tracemalloc

    g = PiecewiseUpper(3, np.array([0, 0, 1, 2]), np.array([0, 0.5, 0, 0]), np.array([0.5, 1, 1, 1]),
                       np.array([1.0, -1.0, 0.5, -0.5]), np.zeros(4), np.full(4, 1e6))
    tracemalloc.start()
    try:
        value = dp.maximise(g, "segments", 10**6).value
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert value == dp.maximise(g, "free").value
    assert peak < 4 * 2**20, f"{peak / 2**20:.0f} MiB"


@given(st.integers(0, 2**31 - 1))
def test_window_members_are_the_windows_contains_accepts(seed):
    from sensopt.criterion.profile import parse_profile

    rng = np.random.default_rng(seed)
    P = int(rng.integers(1, 12))
    levels = np.array([0.0, 0.25, 0.5, 1.0])
    s = levels[rng.integers(0, 4, P)] if rng.random() < 0.7 else rng.uniform(0, 1, P)
    if rng.random() < 0.2:
        s[rng.integers(P)] = 1.5  # outside [0, 1]
    for name in ("circle", "square", "triangle", "rate:0.3", "onset", "clearing", "monotone", "segments:2"):
        cls = parse_profile(name)
        for W in range(1, P + 2):
            want = [cls.contains(s[st:st + W]) for st in range(P - W + 1)]
            assert cls.window_members(s, W).tolist() == want, (name, W, s)


@given(uppers(max_poses=5), st.sampled_from(["square", "triangle", "onset", "monotone", "segments:2",
                                            "rate:0.3"]), st.integers(1, 4))
def test_windows_on_the_routes_grid_have_the_same_maximum(g, name, W):
    """The windowed criterion evaluates every window on the whole route's grid (a superset
    of each window's own candidates): the same maxima as each window solved alone."""
    from dataclasses import replace

    cls = parse_profile(name)
    if W >= g.P:
        return
    got = maximise(g, replace(cls, window=W))
    alone = max(maximise(g.subset(np.arange(st_, st_ + W)), cls).value for st_ in range(g.P - W + 1))
    assert got.value == pytest.approx(alone, rel=1e-12, abs=1e-12)
