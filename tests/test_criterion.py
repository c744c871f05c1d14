"""The seed paper's three profile classes end to end on random tiny networks, on uniform
pieces without branch and bound (``test_branch.py`` covers the refined criterion).

certified (circle / square / triangle bounds read from PiecewiseBounds), exhibited
(witness search then float64 replay) and the verdict rules, checked against independent
recomputation: exact algebra on the bound arrays, fresh forward passes and brute force.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sensopt.bounds import bound_family
from sensopt.certification.run import CaseResult, Outcome, certify_case
from sensopt.criterion import PROFILE_CLASSES, certified
from sensopt.family import make_family
from sensopt.network import Conv2d, Flatten, Linear, ReLU, network_from_layers
from sensopt.certification.branch import Budget
from sensopt.certification.options import CertifyOptions
from sensopt.certification.spec import CaseSpec
from sensopt.core.verdict import CERTIFIED, INCONCLUSIVE, TIMEOUT, VIOLATED, SoundnessError, decide

SEEDS = list(range(8))
# the witness search ranks candidates on a float32 copy of the network, so it may settle on
# a point whose float64 value is below the best float64 grid value by float32 rounding
SEARCH_SLACK = 1e-5


# ------------------------------------------------------------------ random tiny cases


def _w(rng, *shape, fan_in):
    return torch.tensor(rng.normal(size=shape) * (1.5 / math.sqrt(fan_in)))


def random_network(rng, kind: int):
    """A tiny ReLU network with one output: an MLP, one conv or two convs."""
    if kind == 0:
        shape = (1, 3, 4)
        n, h1, h2 = 12, int(rng.integers(3, 7)), int(rng.integers(2, 5))
        layers = [Flatten(), Linear(_w(rng, h1, n, fan_in=n), _w(rng, h1, fan_in=1) * 0.3), ReLU(),
                  Linear(_w(rng, h2, h1, fan_in=h1), _w(rng, h2, fan_in=1) * 0.3), ReLU(),
                  Linear(_w(rng, 1, h2, fan_in=h2), _w(rng, 1, fan_in=1) * 0.3)]
    elif kind == 1:
        shape = (2, 5, 6)
        c = int(rng.integers(2, 4))
        conv = Conv2d(_w(rng, c, 2, 3, 3, fan_in=18), _w(rng, c, fan_in=1) * 0.3, (2, 2))
        flat = c * 2 * 2
        layers = [conv, ReLU(), Flatten(), Linear(_w(rng, 4, flat, fan_in=flat), _w(rng, 4, fan_in=1) * 0.3),
                  ReLU(), Linear(_w(rng, 1, 4, fan_in=4), _w(rng, 1, fan_in=1) * 0.3)]
    else:
        shape = (3, 7, 9)
        w1 = _w(rng, 3, 3, 3, 3, fan_in=27)
        w1[2] = 1e-40  # a dead filter: exercises the sound simplification
        layers = [Conv2d(w1, _w(rng, 3, fan_in=1) * 0.3, (2, 2)), ReLU(),
                  Conv2d(_w(rng, 2, 3, 2, 2, fan_in=12), _w(rng, 2, fan_in=1) * 0.3, (1, 1)), ReLU(),
                  Flatten(), Linear(_w(rng, 3, 2 * 2 * 3, fan_in=12), _w(rng, 3, fan_in=1) * 0.3), ReLU(),
                  Linear(_w(rng, 1, 3, fan_in=3), _w(rng, 1, fan_in=1) * 0.3)]
    return network_from_layers(layers, shape, name=f"tiny{kind}")


@dataclass(frozen=True)
class Tiny:
    network: object
    family: object
    case: CaseResult
    tol: float
    pieces: object


def _pieces(rng, seed):
    if seed % 4 == 3:  # uneven edges
        inner = np.sort(rng.choice(np.arange(1, 16), size=int(rng.integers(1, 4)), replace=False)) / 16
        return np.concatenate([[0.0], inner, [1.0]])
    return int(rng.integers(1, 6))


@lru_cache(maxsize=None)
def tiny(seed: int) -> Tiny:
    rng = np.random.default_rng(1000 + seed)
    net = random_network(rng, seed % 3)
    P = int(rng.integers(2, 7))
    clear = rng.uniform(size=(P,) + net.input_shape)
    if seed % 2:
        cond = rng.uniform(size=clear.shape)  # a strong disturbance
    else:
        cond = np.clip(clear + rng.normal(scale=0.25, size=clear.shape), 0, 1)  # a mild one
    fam = make_family(clear, cond, f"cond{seed}")
    tol = float(rng.uniform(0.01, 0.3))
    pieces = _pieces(rng, seed)
    return Tiny(net, fam, certify_case(net, fam, case_spec(fam, tol, budget=unrefined(tol)).replace(pieces=pieces)),
                tol, pieces)


def unrefined(tol):
    return Budget(gap=1e-3 * tol, refine=False)


def case_spec(fam, tol, *, budget=None, window=None, **options):
    """A hand-made case's spec: ``options`` (CertifyOptions fields) over the paper's three
    classes, for ``fam``'s poses at ``tol``, the window and the budget as given."""
    options.setdefault("profiles", "circle,square,triangle")
    return CaseSpec.of(CertifyOptions(**options), fam.P, tol=tol, window=window, budget=budget)


def road(network, family, S) -> np.ndarray:
    """Fresh float64 road averages mean_p (f(x_p(S[p, m])) - f(x_p(0))) for S (P, M)."""
    S = np.asarray(S, dtype=np.float64)
    with torch.no_grad():
        f0 = network.forward(family.clear).numpy()
        f = network.forward(family.images(S)).numpy().reshape(S.shape)
    return (f - f0[:, None]).mean(axis=0)


# ------------------------------------------------------------------ certified: exact algebra


@pytest.mark.parametrize("seed", SEEDS)
def test_triangle_is_the_mean_of_per_pose_extreme_pieces(seed):
    t = tiny(seed)
    pb = t.case.bounds
    lo = math.fsum(min(pb.lo[p, i] - pb.f0[p] for i in range(pb.pieces)) for p in range(pb.P)) / pb.P
    hi = math.fsum(max(pb.hi[p, i] - pb.f0[p] for i in range(pb.pieces)) for p in range(pb.P)) / pb.P
    o = t.case.outcomes["triangle"]
    # the exact programme reads min(line, box) per piece: the box, up to rounding and its pad
    assert o.cert_lo == pytest.approx(lo, abs=1e-11, rel=1e-14)
    assert o.cert_hi == pytest.approx(hi, abs=1e-11, rel=1e-14)
    assert (o.cert_lo, o.cert_hi) == (certified("triangle", pb).lo, certified("triangle", pb).hi)


@pytest.mark.parametrize("seed", SEEDS)
def test_circle_is_the_endpoint_forward_pass_widened_by_the_margin(seed):
    t = tiny(seed)
    pb = t.case.bounds
    o = t.case.outcomes["circle"]
    value = road(t.network, t.family, np.ones((pb.P, 1)))[0]
    assert o.exact
    assert o.cert_lo == pytest.approx(value - pb.margin, abs=1e-13)
    assert o.cert_hi == pytest.approx(value + pb.margin, abs=1e-13)
    assert 0 < pb.margin < 1e-6


@pytest.mark.parametrize("seed", SEEDS)
def test_square_is_the_best_common_strength_of_the_per_pose_bounds(seed):
    """By hand: the mean over poses of min(line, box), at every piece edge and kink (where
    pieces meet, each pose may take either piece), maximised over the common strength."""
    t = tiny(seed)
    pb = t.case.bounds
    pts = [np.concatenate([pb.a[0], pb.b[0]])]
    for side in (pb.lin_hi, pb.lin_lo):
        for box in (pb.hi, pb.lo):
            with np.errstate(divide="ignore", invalid="ignore"):
                k = (box - side[..., 1]) / side[..., 0]
            pts.append(k[np.isfinite(k) & (k > pb.a) & (k < pb.b)])
    S = np.unique(np.concatenate(pts))

    def best(lin, box, sign):
        vals = []
        for s in S:
            per_pose = []
            for p in range(pb.P):
                inside = [i for i in range(pb.pieces) if pb.a[p, i] <= s <= pb.b[p, i]]
                per_pose.append(max(min(sign * (lin[p, i, 0] * s + lin[p, i, 1] - pb.f0[p]),
                                        sign * (box[p, i] - pb.f0[p])) for i in inside))
            vals.append(np.mean(per_pose))
        return sign * max(vals)

    o = t.case.outcomes["square"]
    assert o.cert_hi == pytest.approx(best(pb.lin_hi, pb.hi, 1.0), abs=1e-11)
    assert o.cert_lo == pytest.approx(best(pb.lin_lo, pb.lo, -1.0), abs=1e-11)


@pytest.mark.parametrize("seed", SEEDS)
def test_classes_nest(seed):
    o = tiny(seed).case.outcomes
    c, s, t = o["circle"], o["square"], o["triangle"]
    # certified: square inside triangle
    assert t.cert_lo <= s.cert_lo and s.cert_hi <= t.cert_hi
    # the circle's profile is a square profile (s = 1)
    assert s.cert_lo <= c.exh_lo and c.exh_hi <= s.cert_hi
    # exhibited: a smaller class's witness belongs to every larger class
    assert c.exh_hi <= s.exh_hi <= t.exh_hi
    assert c.exh_lo >= s.exh_lo >= t.exh_lo
    for x in (c, s, t):
        assert x.cert_lo <= x.exh_lo <= x.exh_hi <= x.cert_hi
        assert x.gap >= 0


@pytest.mark.parametrize("seed", SEEDS)
def test_piecewise_bounds_hold_at_samples(seed):
    t = tiny(seed)
    pb = t.case.bounds
    rng = np.random.default_rng(seed)
    for i in range(pb.pieces):
        s = np.concatenate([[pb.a[0, i], pb.b[0, i]], rng.uniform(pb.a[0, i], pb.b[0, i], 14)])
        S = np.tile(s, (pb.P, 1))
        with torch.no_grad():
            f = t.network.forward(t.family.images(S)).numpy().reshape(S.shape)
        assert np.all(pb.lo[:, i, None] <= f) and np.all(f <= pb.hi[:, i, None])
        lin_lo = pb.lin_lo[:, i, 0, None] * s + pb.lin_lo[:, i, 1, None]
        lin_hi = pb.lin_hi[:, i, 0, None] * s + pb.lin_hi[:, i, 1, None]
        assert np.all(lin_lo <= f) and np.all(f <= lin_hi)


# ------------------------------------------------------------------ soundness of the criteria


@pytest.mark.parametrize("seed", SEEDS)
def test_free_profiles_stay_inside_the_triangle_certificate(seed):
    t = tiny(seed)
    P = t.family.P
    rng = np.random.default_rng(seed + 7)
    S = rng.uniform(size=(P, 300))
    S[:, :40] = rng.integers(0, 2, size=(P, 40))  # corners of [0, 1]^P
    edges = np.unique(np.concatenate([t.case.bounds.a[0], t.case.bounds.b[0]]))
    S[:, 40:80] = rng.choice(edges, size=(P, 40))  # piece edges
    values = road(t.network, t.family, S)
    o = t.case.outcomes["triangle"]
    assert np.all(o.cert_lo <= values) and np.all(values <= o.cert_hi)


@pytest.mark.parametrize("seed", SEEDS)
def test_common_strengths_stay_inside_the_square_certificate(seed):
    t = tiny(seed)
    P = t.family.P
    s = np.concatenate([np.linspace(0, 1, 101), np.random.default_rng(seed).uniform(size=200)])
    values = road(t.network, t.family, np.tile(s, (P, 1)))
    o = t.case.outcomes["square"]
    assert np.all(o.cert_lo <= values) and np.all(values <= o.cert_hi)


# ------------------------------------------------------------------ witnesses


@pytest.mark.parametrize("seed", SEEDS)
def test_exhibited_values_are_fresh_replays_of_their_witnesses(seed):
    t = tiny(seed)
    P = t.family.P
    for cls, o in t.case.outcomes.items():
        for side in ("lo", "hi"):
            w = getattr(o, "witness_" + side)
            assert w.shape == (P,)
            assert np.all((0 <= w) & (w <= 1)), (cls, side, w)
            value = road(t.network, t.family, w[:, None])[0]
            assert abs(value - getattr(o, "exh_" + side)) <= 1e-12, (cls, side)


@pytest.mark.parametrize("seed", SEEDS)
def test_witness_shapes_per_class(seed):
    o = tiny(seed).case.outcomes
    assert np.all(o["circle"].witness_lo == 1) and np.all(o["circle"].witness_hi == 1)
    assert o["circle"].exh_lo == o["circle"].exh_hi
    sq = o["square"]
    for w in (sq.witness_lo, sq.witness_hi):
        assert np.all(w == w[0])
    assert sq.s_star() in (float(sq.witness_lo[0]), float(sq.witness_hi[0]))
    assert o["triangle"].s_star() is None and o["circle"].s_star() is None


@pytest.mark.parametrize("seed", SEEDS)
def test_search_beats_its_own_grid(seed):
    """The triangle's exhibited value is at least the per-pose best of the search grid."""
    t = tiny(seed)
    pb = t.case.bounds
    edges = np.concatenate([pb.a[0], pb.b[0, -1:]])
    grid = np.unique(np.concatenate([np.linspace(edges[i], edges[i + 1], 5)
                                     for i in range(len(edges) - 1)]))
    P = pb.P
    with torch.no_grad():
        f = t.network.forward(t.family.images(np.tile(grid, (P, 1)))).numpy().reshape(P, -1)
    D = f - pb.f0[:, None]
    o = t.case.outcomes["triangle"]
    assert D.max(axis=1).mean() <= o.exh_hi + SEARCH_SLACK
    assert D.min(axis=1).mean() >= o.exh_lo - SEARCH_SLACK


def test_brute_force_two_poses():
    rng = np.random.default_rng(42)
    net = random_network(rng, 0)
    clear = rng.uniform(size=(2,) + net.input_shape)
    cond = rng.uniform(size=clear.shape)
    fam = make_family(clear, cond, "fog")
    pieces = 4
    case = certify_case(net, fam, case_spec(fam, 0.05, pieces=pieces))
    tri, sq = case.outcomes["triangle"], case.outcomes["square"]

    def per_pose(grid):
        with torch.no_grad():
            f = net.forward(fam.images(np.tile(grid, (2, 1)))).numpy().reshape(2, -1)
            f0 = net.forward(fam.clear).numpy()
        return f - f0[:, None]

    # fine grid: the road average over every (s1, s2) stays inside the certificates
    fine = np.linspace(0, 1, 201)
    D = per_pose(fine)
    avg = (D[0][:, None] + D[1][None, :]) / 2  # avg[i, j] at (s1, s2) = (fine[i], fine[j])
    assert avg.max() <= tri.cert_hi and avg.min() >= tri.cert_lo
    diag = np.diag(avg)
    assert diag.max() <= sq.cert_hi and diag.min() >= sq.cert_lo
    # the joint evaluation agrees with the separable one
    pick = rng.integers(0, len(fine), size=(20, 2))
    joint = road(net, fam, fine[pick].T)
    assert np.allclose(joint, avg[pick[:, 0], pick[:, 1]], atol=1e-14)
    # branch and bound closes the gap: no grid point beats a witness by more than it (the
    # witnesses are replayed maximisers, not grid points, so a grid point may beat them
    # by less)
    gap = case.budget.gap
    for o, values in ((tri, avg), (sq, diag)):
        assert o.cert_hi - o.exh_hi <= gap + 1e-15 and o.exh_lo - o.cert_lo <= gap + 1e-15
        assert values.max() <= o.exh_hi + gap and values.min() >= o.exh_lo - gap
    # and the witness is close to the fine-grid optimum: the search zooms in on its best
    # grid point with steps far below the fine grid's spacing, so it misses at most a
    # narrow peak between grid points (none here: the fine optimum is near the witness)
    assert tri.exh_hi >= avg.max() - 0.05 * (tri.cert_hi - tri.cert_lo)
    assert tri.exh_lo <= avg.min() + 0.05 * (tri.cert_hi - tri.cert_lo)


# ------------------------------------------------------------------ verdict rules


def test_decide_certified_inside_the_tolerance():
    assert decide(-0.1, 0.1, -0.05, 0.05, 0.1) == CERTIFIED
    assert decide(-0.09, 0.02, 0.0, 0.0, 0.1) == CERTIFIED


def test_decide_violated_when_an_exhibited_side_leaves():
    assert decide(-0.5, 0.5, -0.05, 0.2, 0.1) == VIOLATED
    assert decide(-0.5, 0.5, -0.2, 0.05, 0.1) == VIOLATED


def test_decide_not_certified_otherwise():
    assert decide(-0.5, 0.5, -0.05, 0.05, 0.1) == INCONCLUSIVE
    assert decide(-0.05, 0.11, 0.0, 0.1, 0.1) == INCONCLUSIVE  # exhibited on the edge


def test_decide_timeout_when_the_budget_ran_out_undecided():
    assert decide(-0.5, 0.5, -0.05, 0.05, 0.1, timed_out=True) == TIMEOUT
    assert decide(-0.05, 0.05, -0.01, 0.01, 0.1, timed_out=True) == CERTIFIED
    assert decide(-0.5, 0.5, -0.05, 0.2, 0.1, timed_out=True) == VIOLATED


def test_decide_edges_are_inclusive():
    assert decide(-0.1, 0.1, -0.1, 0.1, 0.1) == CERTIFIED
    assert decide(-0.3, 0.3, -0.1, 0.1, 0.1) == INCONCLUSIVE


@pytest.mark.parametrize("args", [(-0.1, 0.1, -0.05, 0.2), (-0.1, 0.1, -0.2, 0.05),
                                  (0.0, 0.0, -1e-12, 0.0), (0.0, 0.0, 0.0, 1e-12)])
def test_decide_refuses_exhibited_outside_certified(args):
    with pytest.raises(SoundnessError, match="escapes"):
        decide(*args, 0.5)


finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(v=st.lists(finite, min_size=4, max_size=4), tol=st.floats(1e-6, 1.0))
def test_decide_rules(v, tol):
    cert_lo, exh_lo, exh_hi, cert_hi = sorted(v)
    verdict = decide(cert_lo, cert_hi, exh_lo, exh_hi, tol)
    inside = -tol <= cert_lo and cert_hi <= tol
    outside = exh_hi > tol or exh_lo < -tol
    assert not (inside and outside)
    assert verdict == (CERTIFIED if inside else VIOLATED if outside else INCONCLUSIVE)


@pytest.mark.parametrize("seed", SEEDS)
def test_outcome_verdicts_follow_the_rules(seed):
    t = tiny(seed)
    for o in t.case.outcomes.values():
        assert o.verdict == decide(o.cert_lo, o.cert_hi, o.exh_lo, o.exh_hi, t.tol)
    assert t.case.verdict == t.case.outcomes["triangle"].verdict
    assert set(t.case.outcomes) == set(PROFILE_CLASSES)


@pytest.mark.parametrize("seed", [1, 3])
def test_certify_case_verdicts_move_with_the_tolerance(seed):
    t = tiny(seed)
    o = t.case.outcomes["triangle"]
    big = 1.01 * max(abs(o.cert_lo), abs(o.cert_hi))
    run = lambda tol: certify_case(t.network, t.family,  # noqa: E731
                                   case_spec(t.family, tol, budget=unrefined(tol)).replace(pieces=t.pieces))
    assert run(big).verdict == CERTIFIED
    small = 0.5 * max(abs(o.exh_lo), abs(o.exh_hi))
    assert run(small).verdict == VIOLATED
    exh = max(abs(o.exh_lo), abs(o.exh_hi))
    cert = max(abs(o.cert_lo), abs(o.cert_hi))
    if cert > exh * 1.001:
        between = (exh + cert) / 2
        assert run(between).verdict == INCONCLUSIVE


# ------------------------------------------------------------------ vacuous


@pytest.mark.parametrize("kind", [0, 2])
def test_clear_against_clear_is_vacuous_and_certified(kind):
    rng = np.random.default_rng(kind)
    net = random_network(rng, kind)
    clear = rng.uniform(size=(3,) + net.input_shape)
    fam = make_family(clear, clear.copy(), "clear")
    assert fam.vacuous
    case = certify_case(net, fam, case_spec(fam, 1e-3, pieces=3))
    assert case.vacuous
    assert case.verdict == CERTIFIED
    assert case.evaluations <= 2 * fam.P  # nothing searched: the clear frames, replayed
    for cls, o in case.outcomes.items():
        assert o.exh_lo == 0.0 and o.exh_hi == 0.0, cls
        assert o.verdict == CERTIFIED, cls
        assert -case.bounds.margin * 4 <= o.cert_lo <= 0.0 <= o.cert_hi <= case.bounds.margin * 4
    assert np.all(case.outcomes["square"].witness_hi == 0)


def test_a_real_family_is_not_vacuous():
    assert not tiny(1).family.vacuous
    assert not tiny(1).case.vacuous


def test_outcome_helpers():
    z = np.zeros(2)
    o = Outcome("square", -0.3, 0.4, -0.1, 0.35, z + 0.2, z + 0.7, INCONCLUSIVE)
    assert o.gap == pytest.approx(0.2)
    assert o.worst("cert") == 0.4 and o.worst("exh") == 0.35
    assert o.s_star() == pytest.approx(0.7)
    o2 = Outcome("square", -0.5, 0.4, -0.45, 0.1, z + 0.2, z + 0.7, INCONCLUSIVE)
    assert o2.worst("cert") == -0.5 and o2.s_star() == pytest.approx(0.2)


def test_certified_refuses_an_unknown_class():
    with pytest.raises(ValueError, match="unknown profile class"):
        certified("hexagon", tiny(0).case.bounds)


def test_bound_family_matches_the_case_bounds():
    t = tiny(2)
    pb = bound_family(t.network, t.family, t.pieces)
    assert np.array_equal(pb.lo, t.case.bounds.lo) and np.array_equal(pb.hi, t.case.bounds.hi)
    assert np.array_equal(pb.f0, t.case.bounds.f0)
