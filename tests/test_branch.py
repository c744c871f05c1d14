"""Branch and bound over s: the requested gap is reached, every certified bound holds for
sampled members of its class, and the exact line restriction sits between U and L."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sensopt.bounds import PieceSet, SegmentBounder, bound_family
from sensopt.bounds.exact import as_upper, line_restriction
from sensopt.certification.branch import Budget
from sensopt.certification.case import certify_case
from sensopt.certification.options import CertifyOptions
from sensopt.certification.spec import CaseSpec
from sensopt.criterion.profile import maximise, parse_profile
from sensopt.family import make_family
from sensopt.core.verdict import CERTIFIED, INCONCLUSIVE, TIMEOUT, VIOLATED

try:
    from .test_criterion import random_network
except ImportError:  # run as rootdir-relative modules
    from test_criterion import random_network

PROFILES = "circle,square,triangle,rate:0.2,segments:2,monotone"


def case_spec(fam, tol, *, budget=None, window=None, **options):
    """A hand-made case's spec: ``options`` (CertifyOptions fields) over the paper's three
    classes, for ``fam``'s poses at ``tol``, the window and the budget as given."""
    options.setdefault("profiles", "circle,square,triangle")
    return CaseSpec.of(CertifyOptions(**options), fam.P, tol=tol, window=window, budget=budget)


@lru_cache(maxsize=None)
def refined(seed: int, window: int | None = 2):
    rng = np.random.default_rng(500 + seed)
    net = random_network(rng, seed % 3)
    P = int(rng.integers(3, 7))
    clear = rng.uniform(size=(P,) + net.input_shape)
    cond = rng.uniform(size=clear.shape)
    fam = make_family(clear, cond, "cond")
    tol = 0.05
    case = certify_case(net, fam, case_spec(fam, tol, pieces=2, profiles=PROFILES,
                                            budget=Budget(gap=1e-4, time_limit=60), window=window))
    return net, fam, case


def road(net, fam, S, window=None):
    """Road (or worst-window) averages of fresh float64 deviations for profiles S (P, M)."""
    with torch.no_grad():
        f0 = net.forward(fam.clear).numpy()
        f = net.forward(fam.images(S)).numpy().reshape(S.shape)
    D = f - f0[:, None]
    if window is None:
        return D.mean(axis=0), D.mean(axis=0)
    c = np.concatenate([np.zeros((1, D.shape[1])), np.cumsum(D, axis=0)])
    means = (c[window:] - c[:-window]) / window
    return means.min(axis=0), means.max(axis=0)


def members(cls, P, rng, n=200):
    """Random members of a profile class, corners and edges included."""
    out = []
    for _ in range(n):
        kind = rng.integers(3)
        s = rng.uniform(size=P) if kind == 0 else rng.integers(0, 2, size=P).astype(float)
        if kind == 2:
            s = np.round(rng.uniform(size=P) * 8) / 8
        out.append(cls.base.project(s) if cls.kind != "circle" else np.ones(P))
    S = np.array(out).T
    assert all(cls.base.contains(S[:, j]) for j in range(S.shape[1]))
    return S


@pytest.mark.parametrize("seed", range(6))
def test_gap_is_reached_and_bounds_hold_for_sampled_members(seed):
    net, fam, case = refined(seed)
    rng = np.random.default_rng(seed)
    for name, o in case.outcomes.items():
        assert o.cert_lo <= o.exh_lo <= o.exh_hi <= o.cert_hi, name
        assert o.gap <= 1e-4 + 1e-12, (name, o.gap, o.status)
        assert set(o.status) == {"converged"}, (name, o.status)
        cls = parse_profile(name)
        lo, hi = road(net, fam, members(cls, fam.P, rng), cls.window)
        assert np.all(lo >= o.cert_lo) and np.all(hi <= o.cert_hi), name
        # the witnesses are members, and replaying them gives the exhibited values
        for side, w, value in (("lo", o.witness_lo, o.exh_lo), ("hi", o.witness_hi, o.exh_hi)):
            win = o.window[0 if side == "lo" else 1]
            part = w if win is None else w[win[0]:win[1]]
            assert cls.base.contains(part), (name, side, w)
            got = road(net, fam, w[:, None], None if win is None else win[1] - win[0])
            if win is None:
                assert got[0][0] == pytest.approx(value, abs=1e-12)
            else:
                with torch.no_grad():
                    f = net.forward(fam.images(w[:, None])).numpy().reshape(-1)
                    f0 = net.forward(fam.clear).numpy()
                assert (f - f0)[win[0]:win[1]].mean() == pytest.approx(value, abs=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_exact_line_restriction_lies_between_certified_and_exhibited(seed):
    """Ground truth: every class's optimum on the exact piecewise-linear D_p."""
    net, fam, case = refined(seed)
    lr = line_restriction(net, fam)
    for name, o in case.outcomes.items():
        cls = parse_profile(name)
        if cls.kind == "circle":
            continue
        hi = maximise(as_upper(lr, 1.0), cls, "dp").value
        lo = -maximise(as_upper(lr, -1.0), cls, "dp").value
        assert o.exh_hi - 1e-9 <= hi <= o.cert_hi + 1e-9, name
        assert o.cert_lo - 1e-9 <= lo <= o.exh_lo + 1e-9, name


@pytest.mark.parametrize("seed", range(3))
def test_refining_never_loosens_the_initial_certificate(seed):
    _, _, case = refined(seed)
    for name, o in case.outcomes.items():
        lo0, hi0 = o.initial
        assert o.cert_hi <= hi0 + 1e-15 and o.cert_lo >= lo0 - 1e-15, name


def test_split_children_keep_their_parents_tighter_bounds():
    rng = np.random.default_rng(3)
    net = random_network(rng, 1)
    clear = rng.uniform(size=(3,) + net.input_shape)
    fam = make_family(clear, rng.uniform(size=clear.shape), "cond")
    sb = SegmentBounder(net, fam)
    pieces = PieceSet.from_bounds(bound_family(net, fam, 2, bounder=sb))
    child = pieces.split([0, 3], sb, parts=3)
    assert child.N == pieces.N + 4
    assert np.all(np.diff(child.pose) >= 0)
    for p in range(3):
        m = child.pose == p
        a, b = child.a[m], child.b[m]
        assert a[0] == 0.0 and b[-1] == 1.0 and np.all(a[1:] == b[:-1])
    # each child's box is inside its parent's
    for i in (0, 3):
        inside = (child.pose == pieces.pose[i]) & (child.a >= pieces.a[i]) & (child.b <= pieces.b[i])
        assert inside.sum() == 3
        assert np.all(child.hi[inside] <= pieces.hi[i]) and np.all(child.lo[inside] >= pieces.lo[i])
    # and the bounds hold at samples of every child
    s = np.linspace(child.a, child.b, 11, axis=-1)
    S = s.reshape(child.N, -1)
    with torch.no_grad():
        x = torch.cat([fam.images(S[i:i + 1], poses=np.array([child.pose[i]])) for i in range(child.N)])
        f = net.forward(x).numpy().reshape(child.N, -1)
    assert np.all(f <= child.hi[:, None]) and np.all(f >= child.lo[:, None])
    assert np.all(f <= child.lin_hi[:, 0, None] * S + child.lin_hi[:, 1, None])
    assert np.all(f >= child.lin_lo[:, 0, None] * S + child.lin_lo[:, 1, None])


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31 - 1), st.sampled_from(["square", "triangle", "rate:0.3", "onset",
                                                    "segments:2", "triangle@window2"]))
def test_property_refined_bounds_contain_samples(seed, name):
    rng = np.random.default_rng(seed)
    net = random_network(rng, int(rng.integers(3)))
    P = int(rng.integers(2, 5))
    clear = rng.uniform(size=(P,) + net.input_shape)
    fam = make_family(clear, rng.uniform(size=clear.shape), "c")
    cls = parse_profile(name)
    case = certify_case(net, fam, case_spec(fam, 0.1, pieces=int(rng.integers(1, 4)), profiles=[cls.name],
                                            budget=Budget(gap=1e-3, time_limit=30)))
    o = case.outcomes[cls.name if cls.window is None or cls.window < P else cls.base.name]
    lo, hi = road(net, fam, members(cls, P, rng, 100), cls.window if cls.window and cls.window < P else None)
    assert np.all(lo >= o.cert_lo) and np.all(hi <= o.cert_hi)
    assert o.cert_lo <= o.exh_lo <= o.exh_hi <= o.cert_hi


def test_budget_ends_the_search_with_a_timeout_verdict_and_its_gap():
    rng = np.random.default_rng(11)
    net = random_network(rng, 2)
    clear = rng.uniform(size=(4,) + net.input_shape)
    fam = make_family(clear, rng.uniform(size=clear.shape), "c")
    free = certify_case(net, fam, case_spec(fam, 1.0, pieces=1, budget=Budget(gap=1e-9)))
    o = free.outcomes["triangle"]
    assert o.verdict == CERTIFIED or o.gap <= 1e-9
    # a tolerance inside the gap of a starved budget: not decided, and it says so
    starved = certify_case(net, fam, case_spec(fam, 1.0, pieces=1, budget=Budget(gap=1e-9, max_pieces=4)))
    t = starved.outcomes["triangle"]
    assert "budget" in t.status
    tol = (t.exh_hi + t.cert_hi) / 2 if t.cert_hi - t.exh_hi > 1e-6 else None
    if tol and tol > max(abs(t.cert_lo), abs(t.exh_lo)):
        again = certify_case(net, fam, case_spec(fam, tol, pieces=1, budget=Budget(gap=1e-9, max_pieces=4)))
        assert again.outcomes["triangle"].verdict == TIMEOUT


def test_inconclusive_only_when_tol_lies_inside_a_closed_gap():
    net, fam, case = refined(0)
    o = case.outcomes["triangle"]
    # put tol between exhibited and certified: with the gap closed that is inconclusive
    if o.cert_hi - o.exh_hi > 0 and o.exh_hi > 0 and o.exh_hi > -o.cert_lo:
        tol = (o.cert_hi + o.exh_hi) / 2
        from sensopt.core.verdict import decide

        assert decide(o.cert_lo, o.cert_hi, o.exh_lo, o.exh_hi, tol) in (INCONCLUSIVE, VIOLATED)


# ------------------------------------------------------------------ real checkpoints

SHARED = Path(__file__).resolve().parents[2] / "shared"
STUDY = Path(__file__).resolve().parents[1] / "studies" / "highway" / "captures.npz"
CKPTS = {"s_clear_84x28": SHARED / "peer-checkpoints" / "S_clear_84x28.pth",
         "s_mixed_84x28": SHARED / "peer-checkpoints" / "S_mixed_84x28_w3.pth"}


@pytest.mark.parametrize("arch", list(CKPTS))
def test_requested_gap_is_reached_on_a_real_checkpoint(arch):
    if not CKPTS[arch].exists() or not STUDY.exists():
        pytest.skip("peer checkpoints or the shipped highway study are absent")
    from sensopt.captures import read_captures
    from sensopt.network import load_network

    net = load_network(CKPTS[arch], arch)
    caps = read_captures(STUDY).select(stride=8, conditions="night")
    fam = make_family(*caps.segment("night"), "night")
    tol = 0.012011
    case = certify_case(net, fam, case_spec(fam, tol, profiles="square,triangle,rate:0.1,monotone",
                                            budget=Budget(gap=1e-3 * tol, time_limit=120), window=2))
    for name, o in case.outcomes.items():
        assert o.gap <= 1e-3 * tol + 1e-12, (name, o.gap / tol, o.status)
        assert o.verdict in (CERTIFIED, VIOLATED), name  # a closed gap decides these cases


@pytest.mark.parametrize("seed", range(4))
def test_windowed_witnesses_are_members_over_the_whole_route(seed):
    """A windowed class's witness is a member of its base class on every pose (a 'one
    strength for the whole road' witness is one strength everywhere), and its replayed worst
    window is the exhibited value."""
    net, fam, case = refined(seed)
    windowed = [o for o in case.outcomes.values() if "@window" in o.profile_class]
    assert windowed
    for o in windowed:
        cls = parse_profile(o.profile_class)
        for w, exh, pick in ((o.witness_lo, o.exh_lo, 0), (o.witness_hi, o.exh_hi, 1)):
            assert cls.base.contains(w), (o.profile_class, w)
            worst = road(net, fam, np.asarray(w)[:, None], window=cls.window)[pick][0]
            assert worst == pytest.approx(exh, abs=1e-9), (o.profile_class, worst, exh)


def test_only_the_poses_that_carry_the_gap_are_split():
    from sensopt.certification.branch import worth_splitting

    gap = 1.0
    # one pose holds almost all the excess: splitting it alone leaves a mean of 0.3 < gap / 2
    e = np.array([0.3, 0.3, 9.0, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3])
    assert worth_splitting(e, gap).tolist() == [i == 2 for i in range(10)]
    # every pose above half the gap, none alone enough: the largest go first until the rest
    # keep their mean within gap / 2
    e = np.array([0.6, 0.9, 0.8, 0.7])
    want = worth_splitting(e, gap)
    assert want.tolist() == [False, True, True, False]
    assert e[~want].sum() <= gap * e.size / 2 < e[~want].sum() + e[want].min()
    # nothing to gain anywhere: still the largest, so a round always splits something
    assert worth_splitting(np.array([0.0, -1e-12, 0.0]), gap).sum() == 1


def test_crown_cases_refine_with_fast_children_and_say_so():
    net, fam, case = refined(0)
    assert case.record().other["bounds"]["method"] == "crown"
    assert case.record().other["bounds"]["refine_method"] == "fast"
    # the sibling shares the per-pose work and bounds the same pieces as a fresh fast bounder
    from sensopt.bounds import SegmentBounder

    crown = SegmentBounder(net, fam, "crown")
    fast = crown.sibling("fast")
    assert fast.method == "fast" and crown.method == "crown" and fast.alpha is crown.alpha
    pose, a, b = np.array([0, 1, 1]), np.array([0.0, 0.25, 0.5]), np.array([0.5, 0.5, 1.0])
    got, want = fast.bound(pose, a, b), SegmentBounder(net, fam, "fast").bound(pose, a, b)
    for k in ("lo", "hi", "lin_lo", "lin_hi"):
        np.testing.assert_array_equal(got[k], want[k])
    assert crown.sibling("crown") is crown
    with pytest.raises(ValueError, match="engine method"):
        crown.sibling("auto_lirpa_crown")
