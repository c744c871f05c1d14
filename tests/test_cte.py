"""The CTE criterion's mathematics: the free-profile bound against brute force, every class
sound against sampled members and never below its exhibited value, and the error model
against closed forms of the ideal kinematic loop on a straight."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sensopt.bounds import PieceSet
from sensopt.criterion.cte import CteProblem, brute_force_free
from sensopt.criterion.profile import parse_profile


def synthetic(seed, K=7, n=3, knots=4, decay=None):
    """A random lower-triangular response (decaying as exp(-(k - j) / decay) when given, so
    the coupled classes' horizon cuts it), and per tick a random piecewise-linear deviation
    D_j(s) (D_j(0) = 0) with exact box bounds on each of n equal pieces (flat linear bounds)."""
    rng = np.random.default_rng(seed)
    H = np.tril(rng.normal(size=(K + 1, K)), -1)
    if decay:
        lag = np.arange(K + 1)[:, None] - np.arange(K)[None, :]
        H *= np.exp(-np.maximum(lag, 0) / decay)
    cte0 = rng.normal(scale=0.1, size=K + 1)
    xs = np.unique(np.concatenate([np.linspace(0, 1, n + 1), rng.uniform(0, 1, knots)]))
    ys = rng.normal(scale=0.05, size=(K, xs.size))
    ys[:, 0] = 0.0

    def D(s):
        s = np.asarray(s, dtype=np.float64)
        return np.array([np.interp(s[j], xs, ys[j]) for j in range(K)])

    edges = np.linspace(0, 1, n + 1)
    lo, hi = np.empty((K, n)), np.empty((K, n))
    for i in range(n):
        m = (xs >= edges[i]) & (xs <= edges[i + 1])
        lo[:, i], hi[:, i] = ys[:, m].min(axis=1), ys[:, m].max(axis=1)
    a, b = np.tile(edges[:-1], K), np.tile(edges[1:], K)
    flat = lambda v: np.stack([np.zeros(v.size), v.reshape(-1)], axis=1)  # noqa: E731
    ps = PieceSet("synthetic", K, np.repeat(np.arange(K), n), a, b, lo.reshape(-1), hi.reshape(-1),
                  flat(lo), flat(hi), np.zeros(K), ys[:, -1].copy(), 0.0, "exact")
    grid = np.linspace(0, 1, 9)
    dgrid = np.stack([D(np.full(K, g)) for g in grid], axis=1)
    prob = CteProblem(H, cte0, np.zeros(K + 1), ps, (grid, dgrid), D, ticks_per_pose=2)
    prob.bounder = ExactBoxes(xs, ys)
    return prob, D, lo.min(axis=1), hi.max(axis=1), rng


class ExactBoxes:
    """A bounder for the synthetic deviations: the box of each piecewise-linear D_j on any
    [a, b] (its knots inside and its values at the ends), widened by ``loose`` times the
    piece's width (so cutting a piece tightens it, as with a real engine), flat."""

    def __init__(self, xs, ys, loose=0.0):
        self.xs, self.ys, self.loose = xs, ys, loose

    def bound(self, pose, a, b):
        lo, hi = np.empty(len(pose)), np.empty(len(pose))
        for i, (j, x0, x1) in enumerate(zip(pose, a, b)):
            inside = (self.xs > x0) & (self.xs < x1)
            v = np.concatenate([self.ys[j][inside], np.interp([x0, x1], self.xs, self.ys[j])])
            lo[i], hi[i] = v.min() - self.loose * (x1 - x0), v.max() + self.loose * (x1 - x0)
        z = np.zeros(len(pose))
        return {"lo": lo, "hi": hi, "lin_lo": np.stack([z, lo], 1), "lin_hi": np.stack([z, hi], 1)}


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_free_profile_bound_equals_brute_force(seed):
    prob, _, lo, hi, _ = synthetic(seed)
    out = prob.triangle()
    bhi, blo = brute_force_free(prob.H, prob.cte0, lo, hi)
    assert out.hi.certified == pytest.approx(bhi, abs=1e-12)
    assert out.lo.certified == pytest.approx(blo, abs=1e-12)


def members(cls, K, rng, count=40):
    """Random profiles of a class on a chain of K ticks (rate per tick = R / 2)."""
    out = []
    for _ in range(count):
        if cls.kind == "single":
            s = np.full(K, rng.uniform())
        elif cls.kind == "free":
            s = rng.uniform(size=K)
        elif cls.kind == "circle":
            s = np.ones(K)
        elif cls.kind == "rate":
            r = cls.param / 2
            s = np.clip(rng.uniform() + np.cumsum(rng.uniform(-r, r, K)) - rng.uniform(-r, r), 0, 1)
            s = np.concatenate([[s[0]], s[0] + np.cumsum(np.clip(np.diff(s), -r, r))])
            s = np.clip(s, 0, 1)
        elif cls.kind == "segments":
            cuts = np.sort(rng.choice(np.arange(1, K), size=min(cls.param - 1, K - 1), replace=False))
            s = np.concatenate([np.full(len(p), rng.uniform()) for p in np.split(np.arange(K), cuts)])
        else:  # monotone
            s = np.sort(rng.uniform(size=K))
            s = s if rng.uniform() < 0.5 else s[::-1]
        out.append(s)
    return out


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["circle", "square", "triangle", "rate:0.3",
                                                   "segments:2", "monotone"]))
def test_every_class_is_sound_and_never_below_its_exhibited_value(seed, name):
    import sensopt.criterion.cte as cte

    prob, D, _, _, rng = synthetic(seed, K=24, decay=1.5)
    cls = parse_profile(name)
    saved = cte.TAIL_M
    cte.TAIL_M = 0.02  # a short horizon, so the programmes' free remainder carries weight
    try:
        out = prob.solve(cls)
    finally:
        cte.TAIL_M = saved
    for side in (out.hi, out.lo):
        assert np.all((side.witness >= 0) & (side.witness <= 1))
    assert out.hi.certified >= out.hi.exhibited - 1e-12
    assert out.lo.certified <= out.lo.exhibited + 1e-12
    # the exhibited side is a real member's modelled CTE
    per_tick = parse_profile(name)
    if per_tick.kind == "rate":
        assert np.all(np.abs(np.diff(out.hi.witness)) <= per_tick.param / 2 * (1 + 1e-9) + 1e-12)
    for s in members(cls, prob.K, rng):
        c = prob.response(D(s))
        assert c.max() <= out.hi.certified + 1e-12
        assert c.min() >= out.lo.certified - 1e-12


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_refining_tightens_the_triangle_and_stays_sound(seed):
    from sensopt.bounds import PieceSet

    prob, D, _, _, rng = synthetic(seed, K=12, n=2, knots=8)
    bounder = ExactBoxes(prob.bounder.xs, prob.bounder.ys, loose=0.05)
    ps = prob.pieces
    loose = bounder.bound(ps.pose, ps.a, ps.b)  # the same pieces, bounded loosely
    prob._reset(PieceSet(ps.condition, ps.P, ps.pose, ps.a, ps.b, loose["lo"], loose["hi"], loose["lin_lo"],
                         loose["lin_hi"], ps.f0, ps.f1, ps.margin, ps.method))
    before = prob.triangle()
    info = prob.refine(bounder, rounds=4, per_round=6, parts=2, gap=0.0)
    after = prob.triangle()
    # four rounds, unless the worst ticks' pieces have no slack left (then the rest is envelope)
    assert info["pieces"] > 24 and 1 <= info["rounds"] <= 4
    assert info["rounds"] == 4 or info["stopped"] == "no slack", info
    # each side's worst tick was worked on: both sides strictly tighter, never looser
    assert after.hi.certified < before.hi.certified - 1e-6
    assert after.lo.certified > before.lo.certified + 1e-6
    for s in members(parse_profile("triangle"), prob.K, rng):
        c = prob.response(D(s))
        assert c.max() <= after.hi.certified + 1e-12 and c.min() >= after.lo.certified - 1e-12
    # the coupled classes read the refined (ragged) pieces too
    out = prob.solve(parse_profile("monotone"))
    assert out.hi.certified <= after.hi.certified + 1e-9


def test_a_windowed_class_is_refused_with_a_reason():
    prob, *_ = synthetic(1)
    with pytest.raises(ValueError, match="no windowed classes"):
        prob.solve(parse_profile("square@window2"))


# ------------------------------------------------------------------------------ the model


def straight_lap(K=10, loop=None):
    """A nominal lap on the tiny route's first straight: centred, heading along x, u = 0."""
    from sensopt.closedloop.feedback import NominalLap
    from sensopt.sim.plant import LoopSpec, Plant
    from sensopt.sim.roads import get_route
    from sensopt.sim.vehicle import VehicleParams

    loop = loop or LoopSpec.ideal()
    params = loop.params(VehicleParams())
    plant = Plant(loop, params)
    st = plant.start([[0.0, 0.0, 0.0]])
    rows = [st]
    for _ in range(K):
        st = plant.step(st, np.zeros(1))
        rows.append(st)
    cat = lambda f: np.concatenate([getattr(r, f) for r in rows])  # noqa: E731
    pose = cat("pose")
    return NominalLap("forward", get_route("tiny"), 0.0, pose, cat("vy"), cat("r"), cat("delta"),
                      cat("queue"), np.zeros(K), pose[:, 1].copy(), pose[:, 0].copy(), True), plant, params


def test_linearised_ideal_step_is_the_kinematic_closed_form():
    from sensopt.closedloop.errormodel import linearize

    lap, plant, p = straight_lap(4)
    A, B = linearize(plant, lap)
    vdt, eps = p.speed * p.dt, p.speed * p.dt * p.delta_max / p.wheelbase
    # y' = y + v dt sin(yaw + dpsi / 2): dy'/dyaw = v dt, dy'/du = v dt eps / 2, dyaw'/du = eps
    assert np.allclose(A[:, 1, 2], vdt, rtol=1e-6)
    assert np.allclose(A[:, 1, 1], 1.0, atol=1e-9)
    assert np.allclose(B[:, 1], vdt * eps / 2, rtol=1e-6)
    assert np.allclose(B[:, 2], eps, rtol=1e-6)


def straight_model(K, loop=None, k_e=0.0, k_psi=0.0):
    """The error model of :func:`straight_lap` under constant gains: (model, lap, plant, params)."""
    from types import SimpleNamespace

    from sensopt.closedloop.errormodel import error_model
    from sensopt.closedloop.feedback import Feedback

    lap, plant, p = straight_lap(K, loop)
    z = np.zeros(K)
    fb = Feedback(np.full(K, k_e), np.full(K, k_psi), z, z, z, ())
    return error_model(SimpleNamespace(loop=plant.loop, params=p), lap, fb), lap, plant, p


def test_open_loop_impulse_response_is_the_closed_form():
    """No feedback, ideal loop, straight: a unit command at tick j turns the car by eps,
    so CTE_k = v dt eps (k - j - 1/2) for k > j."""
    K = 10
    m, _, _, p = straight_model(K)
    vdt, eps = p.speed * p.dt, p.speed * p.dt * p.delta_max / p.wheelbase
    k, j = np.meshgrid(np.arange(K + 1), np.arange(K), indexing="ij")
    want = np.where(k > j, vdt * eps * (k - j - 0.5), 0.0)
    assert np.allclose(m.H, want, rtol=1e-6, atol=1e-9)


def test_closed_loop_response_matches_a_direct_simulation_of_the_linear_loop():
    """With constant gains and the world's default loop (latency, actuator, tyres) the
    impulse response is the linear recursion driven tick by tick, and a stabilising gain
    brings a constant bias to a finite steady CTE."""
    from sensopt.closedloop.errormodel import linearize
    from sensopt.sim.plant import LoopSpec

    K = 20
    m, lap, plant, _ = straight_model(K, LoopSpec(), -0.05, -0.5)
    ke, kp = np.full(K, -0.05), np.full(K, -0.5)
    A, B = linearize(plant, lap)
    d = np.random.default_rng(0).normal(size=K)
    x = np.zeros(A.shape[1])
    cte = [0.0]
    for t in range(K):
        u = ke[t] * x[1] + kp[t] * x[2] + d[t]  # heading 0: e = dy, psi = dyaw
        x = A[t] @ x + B[t] * u
        cte.append(x[1])
    assert np.allclose(m.H @ d, cte, atol=1e-9)
    assert m.constant_gain()[-1] != 0
