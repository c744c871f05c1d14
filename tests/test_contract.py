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
from sensopt.closedloop.contract import (ContractOptions, deviation_band, displacement, fit_contract,
                                         hull_pieces, road_pieces)
from sensopt.closedloop.feedback import offset_poses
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
    moved = offset_poses(pose, off[:, None, :])[:, 0]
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


def _tube(**kw):
    base = dict(inside=True, rate_inactive=True, clip_inactive=True, certified_worst_m=0.5)
    return SimpleNamespace(**{**base, **kw})


@pytest.mark.parametrize("kw,leaves,violations,verdict,needle", [
    ({}, False, 0, "certified", "under the perception contract"),
    ({"certified_worst_m": 0.7}, False, 0, "inconclusive", "exceeds the budget"),
    ({}, True, 0, "violated", "leaves the lane"),
    ({"inside": False}, True, 0, "violated", "leaves the lane"),
    ({"inside": False}, False, 0, "inconclusive", "boxes"),
    ({"rate_inactive": False}, False, 0, "inconclusive", "rate limit"),
    ({"clip_inactive": False}, False, 0, "inconclusive", "clip"),
    ({}, False, 3, "inconclusive", "broken on 3 driven ticks"),
])
def test_a_verdict_is_certified_only_when_every_check_closes(kw, leaves, violations, verdict, needle):
    from sensopt.closedloop.contract import verdict_of

    v, why = verdict_of(_tube(**kw), 0.668, leaves, violations)
    assert v == verdict and needle in why



@pytest.fixture(scope="module")
def dynamic_world(tmp_path_factory):
    """The tiny world with the dynamic vehicle, a latency tick and a rate limit."""
    from helpers import build_tiny_study
    from test_world_drive import TOML, handmade_student

    root = tmp_path_factory.mktemp("contract")
    text = (TOML.replace('vehicle_model = "kinematic"', 'vehicle_model = "dynamic"')
            .replace("latency_ticks = 0", "latency_ticks = 1").replace('rate_limit_deg_s = "inf"', "rate_limit_deg_s = 20.8"))
    _, built = build_tiny_study(root, "tinydyn", text, train=handmade_student)
    return built, root


def test_cli_contract_runs_the_tube_and_checks_the_driven_laps(dynamic_world, tmp_path, capsys, monkeypatch):
    """On the tiny world the handmade student leaves the lane even in the clear: the falsifier's
    lap leaves it, so the verdict is violated (exit 1), never certified; every driven tick was
    checked against the contract, and the record is sealed with its parameters."""
    from sensopt.cli import main
    from sensopt.core.storage import read_json

    built, root = dynamic_world
    monkeypatch.setenv("SENSOPT_CACHE", str(root / "cache"))
    out = tmp_path / "c.json"
    argv = ["world", "contract", str(built.config.path), "--student", "handmade", "--condition", "fog",
            "--pieces", "2", "--fresh", "2", "--d-poses", "1", "--rounds", "1", "--beam", "1", "--every", "40", "--out", str(out), "--quiet"]
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert "VIOLATED" in text and "renders per tick" in text and "falsified (driven)" in text
    rec = read_json(out)
    (d,) = rec["directions"]
    assert d["verdict"] == "violated" and d["driven"]["triangle"]["leaves_lane"]
    assert d["driven"]["triangle"]["monitored"]["ticks"] >= d["driven"]["triangle"]["steps"]
    assert rec["provenance"]["parameters"]["contract"]["fresh"] == 2
    assert rec["provenance"]["parameters"]["contract"]["rounds"] == 1 and d["box_rounds"] == 1
    assert rec["provenance"]["inputs"]["student"]["sha256"] == built.manifest["files"]["handmade.pt"]
    kept = sorted((root / "cache" / "contract").glob("contract-*.json"))
    assert kept  # the fits are kept (they do not depend on the condition)
    stamps = [f.stat().st_mtime_ns for f in kept]
    assert main(argv[:-3] + ["--quiet"]) == 1
    assert [f.stat().st_mtime_ns for f in kept] == stamps  # taken back, not fitted again


def test_the_contract_tube_refuses_the_kinematic_vehicle():
    from sensopt.closedloop.contract import contract_tube

    spec = SimpleNamespace(loop=SimpleNamespace(vehicle_model="kinematic"))
    with pytest.raises(ValueError, match="kinematic"):
        contract_tube(spec, None, SimpleNamespace(K=1), "fog")
