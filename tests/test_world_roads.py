"""Route geometry: closure, the ODD numbers, curvature, projection and the CTE sign."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sensopt.sim.roads import Arc, RouteError, Straight, Tour, closed_route, get_route


@pytest.mark.parametrize("name", ["highway", "arterial", "tiny", "highway-reverse", "arterial-reverse"])
def test_routes_close(name):
    r = get_route(name)
    assert r.closure_error < 1e-9
    x0, y0, h0, _ = r.centre(np.array([0.0]))
    x1, y1, h1, _ = r.centre(np.array([r.length - 1e-9]))
    assert math.hypot(x1[0] - x0[0], y1[0] - y0[0]) < 1e-6
    assert abs(math.remainder(h1[0] - h0[0], 2 * math.pi)) < 1e-6


def test_odd_contrast_between_the_two_routes():
    hw, art = get_route("highway"), get_route("arterial")
    assert 45 <= hw.min_radius <= 63 and 0.51 <= hw.straight_fraction <= 0.56
    assert 22 <= art.min_radius <= 27 and 0.74 <= art.straight_fraction <= 0.79


@pytest.mark.parametrize("name", ["highway", "arterial"])
def test_curvature_is_the_heading_rate(name):
    r = get_route(name)
    s = np.linspace(0, r.length, 20001)[:-1]
    _, _, h, k = r.centre(s)
    dh = np.remainder(np.diff(h) + math.pi, 2 * math.pi) - math.pi
    ds = np.diff(s)
    inside = k[:-1] == k[1:]  # away from piece joins
    assert np.allclose(dh[inside] / ds[inside], k[:-1][inside], atol=1e-9)
    assert set(np.round(np.abs(k[k != 0]) ** -1, 6)) <= {p.radius for p in r.pieces if isinstance(p, Arc)}


@pytest.mark.parametrize("name", ["highway", "arterial"])
def test_projection_inverts_offsets_and_cte_is_positive_to_the_left(name):
    r = get_route(name)
    s = np.linspace(0, r.length, 3001)[:-1]
    x, y, h, _ = r.centre(s)
    for u in (-1.2, 0.0, 0.4, 1.7):
        st, cte, hh, _ = r.project(x - u * np.sin(h), y + u * np.cos(h))
        assert np.allclose(np.remainder(st - s + r.length / 2, r.length) - r.length / 2, 0, atol=1e-7)
        assert np.allclose(cte, u, atol=1e-9)  # left of travel is positive


def test_bad_routes_are_one_line_errors():
    with pytest.raises(RouteError, match="moon"):
        get_route("moon")
    with pytest.raises(RouteError, match="turn"):
        closed_route("x", [Straight(0.0), Arc(10.0, math.pi), Straight(0.0)], (0, 2))
    with pytest.raises(RouteError, match="parallel"):
        closed_route("x", [Straight(0.0), Arc(10.0, math.pi), Straight(0.0), Arc(10.0, math.pi)], (0, 2))


@pytest.mark.parametrize("name", ["highway", "arterial", "tiny"])
def test_the_reversed_loop_is_the_same_course_the_other_way_round(name):
    f, r = get_route(name), get_route(name + "-reverse")
    assert r.name == name + "-reverse" and r.reversed().pieces == f.pieces
    assert r.length == pytest.approx(f.length, abs=1e-9) and r.min_radius == f.min_radius
    assert isinstance(r.pieces[0], Straight)  # laps start on a straight in both directions
    L0 = f.pieces[0].length
    s = np.linspace(0.0, r.length, 997, endpoint=False) + 0.37
    inside = np.ones(s.shape, dtype=bool)
    for a in [0.0] + [st[0] for st in r.piece_starts] + [r.length]:  # away from piece joins
        inside &= np.abs(np.mod(s - a + r.length / 2, r.length) - r.length / 2) > 1e-6
    back = np.mod(L0 - s, f.length)
    # the curvature at reverse station s is minus the forward one at the same place
    assert np.array_equal(r.centre(s)[3][inside], -f.centre(back)[3][inside])
    turn = sum(p.angle for p in r.pieces if isinstance(p, Arc))
    assert turn == pytest.approx(-2 * math.pi)  # clockwise, where the forward loop is anticlockwise


def test_a_tour_lays_the_loops_end_to_end():
    t = Tour.of("tiny", ["forward", "reverse"])
    L = get_route("tiny").length
    assert t.offsets == (0.0, L) and t.length == pytest.approx(2 * L)
    k, st = t.split(np.array([0.0, L - 1e-9, L, 1.5 * L]))
    assert k.tolist() == [0, 0, 1, 1] and st == pytest.approx([0.0, L - 1e-9, 0.0, 0.5 * L])
    assert Tour.of("tiny", ["reverse"]).routes[0].name == "tiny-reverse"
    for bad in ([], ["forward", "forward"], ["sideways"], "forward"):
        with pytest.raises(RouteError, match="directions"):
            Tour.of("tiny", bad)
