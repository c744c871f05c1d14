"""The contract tube's parts: the hull of deviation bounds over sample poses (sound for every
family it joins), the contract's coordinates, the pooled fit on a policy that is exactly
linear, and the options' errors."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from sensopt.bounds import PieceSet, bound_family
from sensopt.closedloop.contract import (ContractOptions, _displaced, deviation_band, displacement, fit_contract,
                                         hull_pieces, road_pieces)
from sensopt.family import make_family
from sensopt.sim.roads import get_route
from test_bounds import SMALLER, build_mlp


@given(st.integers(0, 2**32 - 1), st.integers(1, 3), st.integers(1, 6), st.integers(1, 3))
@SMALLER
def test_the_hull_bounds_the_deviation_of_every_family_it_joins(seed, P, pieces, others):
    """D_F(s) = f(x_F(s)) - f(x_F(0)) of the nominal family and of every other lies within the
    hull's band at sampled strengths (the hull keeps the nominal f0: it bounds deviations)."""
    net, clear, cond = build_mlp(seed, (1, 1, 4), [6, 5], P=P)
    rng = np.random.default_rng(seed)
    fams = [make_family(clear, cond, "fog")]
    for _ in range(others):
        c2 = np.clip(clear + rng.normal(0, 0.05, clear.shape), 0, 1)
        d2 = np.clip(cond + rng.normal(0, 0.05, cond.shape), 0, 1)
        fams.append(make_family(c2, d2, "fog"))
    sets = [PieceSet.from_bounds(bound_family(net, f, pieces=pieces, method="fast")) for f in fams]
    hull = hull_pieces(sets[0], sets[1:])
    for s in np.concatenate([[0.0, 1.0], rng.random(12), np.linspace(0, 1, pieces + 1)]):
        lo, hi = deviation_band(hull, np.full(P, s))
        for f in fams:
            x0 = torch.as_tensor(f.clear)
            xs = torch.as_tensor(f.clear + s * (f.cond - f.clear))
            with torch.no_grad():
                d = (net(xs) - net(x0)).numpy().reshape(-1)
            assert np.all(lo <= d) and np.all(d <= hi), (s, lo, d, hi)


def test_the_hull_refuses_families_on_other_pieces():
    net, clear, cond = build_mlp(1, (1, 1, 3), [4], P=2)
    fam = make_family(clear, cond, "fog")
    a = PieceSet.from_bounds(bound_family(net, fam, pieces=2))
    b = PieceSet.from_bounds(bound_family(net, fam, pieces=3))
    with pytest.raises(ValueError, match="same pieces"):
        hull_pieces(a, [b])


def test_displacement_reads_back_the_offsets_it_was_moved_by():
    rng = np.random.default_rng(3)
    pose = np.column_stack([rng.normal(0, 50, 20), rng.normal(0, 50, 20), rng.uniform(-math.pi, math.pi, 20)])
    off = np.column_stack([rng.normal(0, 0.1, 20), rng.normal(0, 0.01, 20), rng.normal(0, 0.3, 20)])
    moved = _displaced(pose, off[:, None, :])[:, 0]
    assert np.allclose(displacement(pose, moved), off, atol=1e-12)


def test_a_linear_policy_is_fitted_exactly_and_its_residual_is_its_rounding():
    """On a policy exactly linear in the nominal frame's (e, psi, l), with gains constant on
    each road piece, the pooled fit finds the gains and the residual is rounding only."""
    route = get_route("tiny")
    K = 60
    station = np.linspace(0.0, route.length * 0.9, K + 1)
    x, y, yaw, _ = route.centre(station)
    pose = np.column_stack([x, y, yaw])
    piece = road_pieces(route, station[:K])
    gains = np.array([[0.3, 2.0, 0.01], [-0.2, 1.5, 0.02], [0.1, 0.5, -0.03], [0.4, 0.0, 0.0]])

    def respond(poses):
        # the nominal pose of each query is the one it was displaced from: nearest in order
        n = poses.shape[0] // K
        dp = displacement(np.repeat(pose[:K], n, axis=0), poses)
        g = gains[np.repeat(piece, n) % len(gains)]
        return 0.05 + np.einsum("ki,ki->k", g, dp)

    lap = SimpleNamespace(K=K, pose=pose, station=station, route=route, tour_offset=0.0, direction="forward")
    spec = SimpleNamespace()
    c = fit_contract(spec, respond, lap, (0.03, math.radians(0.15), 0.1), ContractOptions(fresh=4))
    assert np.allclose(c.gains, gains[piece % len(gains)], atol=1e-9)
    assert c.w.max() < 1e-12 and c.renders_per_tick == 11


@pytest.mark.parametrize("kw,needle", [({"box": (0.03, 0.0, 0.1)}, "box"), ({"box": (1.0, 2.0)}, "box"),
                                       ({"pool": -1}, "pool"), ({"rounds": 0}, "rounds"),
                                       ({"grow": 1.0}, "grow"), ({"fresh": 1.5}, "fresh")])
def test_bad_contract_options_are_one_line_errors(kw, needle):
    with pytest.raises(ValueError, match=needle):
        ContractOptions(**kw)
