"""The bound engine: soundness, tightness against a dense CROWN oracle, exact cases.

The oracle (``reference_crown.py``) is a plain dense implementation of textbook CROWN and
an exact linear-region walk; both are independent of ``sensopt.bounds``. Random networks
come from Hypothesis; their weights come from a numpy generator seeded by the drawn seed.
Whether the draws are random or the same every run (CI) is the profile's choice
(``conftest.py``); the example counts below are scaled by it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

try:  # tests/ as a package or as a plain directory on sys.path
    from . import reference_crown as ref
except ImportError:
    import reference_crown as ref
from sensopt.bounds import PreparedNetwork, bound_family
from sensopt.bounds.simplify import simplify
from sensopt.family import make_family
from sensopt.network import (AvgPool2d, Conv2d, Flatten, Linear, MaxPool2d, ReLU, load_network, network_from_layers)

SHARED = Path(__file__).resolve().parents[2] / "shared"
CHECKPOINTS = SHARED / "peer-checkpoints"
REFERENCE = SHARED / "reference"
LIRPA_JSON = REFERENCE / "auto_lirpa_crown_S_clear_fog_4poses.json"
LIRPA_CAPTURES = REFERENCE / "captures_S_clear_fog_4poses.npz"

METHODS = ("crown", "forward", "alpha", "fast")


def scaled(examples: int) -> settings:
    """Settings for a property test: ``examples`` at Hypothesis's default of 100 examples,
    scaled by the loaded profile's ``max_examples`` (``conftest.py``). Seeds and
    derandomization are left to the profile."""
    n = max(1, round(examples * settings.default.max_examples / 100))
    return settings(max_examples=n, deadline=None, suppress_health_check=[HealthCheck.too_slow])


PROPERTY = scaled(60)
SMALLER = scaled(40)
ORACLE_SLACK = 1e-12  # the oracle's own float64 rounding (it is not outward-rounded)
LOOSER_SLACK = 1e-9  # "never looser than" allows this much


# ----------------------------------------------------------------------------- networks


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def _segments(rng, P, shape, length):
    clear = rng.random((P,) + tuple(shape))
    target = rng.random((P,) + tuple(shape))
    cond = clear + length * (target - clear)  # stays in [0, 1]
    return clear, cond


@dataclass(frozen=True)
class Mix:
    """How a hidden layer's units are set up, as fractions of its units.

    cross: bias chosen so the unit changes sign on the segments (unstable);
    dead / active: bias puts the unit below / above zero on the whole of them;
    zero: incoming weights of size 1e-35 (the simplification removes the unit);
    the rest get a random bias.
    """

    cross: float = 0.5
    dead: float = 0.1
    active: float = 0.1
    zero: float = 0.0


def _weights(rng, shape, fan_in, scale, zero):
    w = rng.normal(0.0, scale / np.sqrt(fan_in), size=shape)
    tiny = rng.random(shape[0]) < zero
    if tiny.any() and not tiny.all():
        w[tiny] = 1e-35 * rng.choice([-1.0, 1.0], size=w[tiny].shape)
    return w, tiny


def _biases(rng, z, tiny, scale, mix: Mix):
    """Biases from the pre-activations z (N, units, ...) seen on probe points."""
    z = z.transpose(0, 1).reshape(z.shape[1], -1).numpy()
    lo, hi = z.min(axis=1), z.max(axis=1)
    gap = 0.05 * (hi - lo) + 0.05 * scale
    n = z.shape[0]
    b = rng.normal(0.0, 0.5 * scale, size=n)
    u = rng.random(n)
    c1, c2, c3 = mix.cross, mix.cross + mix.dead, mix.cross + mix.dead + mix.active
    b = np.where(u < c1, -(lo + (hi - lo) * rng.uniform(0.1, 0.9, size=n)), b)
    b = np.where((u >= c1) & (u < c2), -hi - gap, b)
    b = np.where((u >= c2) & (u < c3), -lo + gap, b)
    return np.where(tiny, rng.normal(0.0, scale, size=n), b)


def _probe(clear, cond, points=9):
    s = np.linspace(0.0, 1.0, points)[None, :, None, None, None]
    x = clear[:, None] + s * (cond - clear)[:, None]
    return _t(x.reshape((-1,) + clear.shape[1:]))


def build_mlp(seed, in_shape, widths, scale=1.0, mix=Mix(), P=2, length=1.0):
    """Flatten, (Linear, ReLU) per width, Linear(., 1); returns (network, clear, cond)."""
    rng = np.random.default_rng(seed)
    clear, cond = _segments(rng, P, in_shape, length)
    h = _probe(clear, cond).flatten(1)
    layers = [Flatten()] + _dense_head(rng, h, widths, scale, mix)
    return network_from_layers(layers, in_shape), clear, cond


def _dense_head(rng, h, widths, scale, mix):
    """(Linear, ReLU) per width on features h (N, n), then Linear(., 1)."""
    layers, n = [], h.shape[1]
    for width in widths:
        W, tiny = _weights(rng, (width, n), n, scale, mix.zero)
        z = h @ _t(W).T
        b = _biases(rng, z, tiny, scale, mix)
        layers += [Linear(_t(W), _t(b)), ReLU()]
        h, n = torch.relu(z + _t(b)), width
    W, _ = _weights(rng, (1, n), n, scale, 0.0)
    layers.append(Linear(_t(W), _t(rng.normal(size=1))))
    return layers


def _flat_size(layers, shape) -> int:
    for layer in layers:
        shape = layer.out_shape(shape)
    return int(np.prod(shape))


def _out_hw(h, w, k, s, p):
    return (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1


def build_conv(seed, in_shape, convs, pool=None, fc=(), scale=1.0, mix=Mix(), P=2, length=1.0):
    """convs: [(out, k, stride, pad)]; pool: None or (k, stride, pad, before_relu[, kind]),
    after the first conv, kind "avg" (the default) or "max"; then Flatten, (Linear, ReLU)
    per fc width, Linear(., 1)."""
    rng = np.random.default_rng(seed)
    clear, cond = _segments(rng, P, in_shape, length)
    h = _probe(clear, cond)
    c, hh, ww = in_shape
    layers = []
    for i, (o, k, s, p) in enumerate(convs):
        if min(hh, ww) + 2 * p < k:
            break
        W, tiny = _weights(rng, (o, c, k, k), c * k * k, scale, mix.zero)
        conv = Conv2d(_t(W), _t(np.zeros(o)), (s, s), (p, p))
        z = conv.forward(h)
        c, (hh, ww) = o, _out_hw(hh, ww, k, s, p)
        pool_layer = None
        if i == 0 and pool is not None and min(hh, ww) + 2 * pool[2] >= pool[0]:
            pk, ps, pp, before = pool[:4]
            kind = AvgPool2d if pool[4:] in ((), ("avg",)) else MaxPool2d
            pool_layer = kind((pk, pk), (ps, ps), (pp, pp))
            hh, ww = _out_hw(hh, ww, pk, ps, pp)
        b = _biases(rng, z, tiny, scale, mix)
        conv = Conv2d(conv.weight, _t(b), (s, s), (p, p))
        h = conv.forward(h)
        if pool_layer is None:
            layers += [conv, ReLU()]
            h = torch.relu(h)
        elif before:
            layers += [conv, pool_layer, ReLU()]
            h = torch.relu(pool_layer.forward(h))
        else:
            layers += [conv, ReLU(), pool_layer]
            h = pool_layer.forward(torch.relu(h))
    layers += [Flatten()] + _dense_head(rng, h.flatten(1), fc, scale, mix)
    return network_from_layers(layers, in_shape), clear, cond


@dataclass
class Case:
    network: object
    clear: np.ndarray  # (P, C, H, W)
    cond: np.ndarray
    pieces: int
    label: str

    @property
    def family(self):
        return make_family(self.clear, self.cond, "cond")


_scales = st.sampled_from([0.5, 1.0, 2.0, 4.0])
_mixes = st.builds(
    Mix,
    cross=st.sampled_from([0.0, 0.3, 0.6, 1.0]),
    dead=st.sampled_from([0.0, 0.0, 0.2]),
    active=st.sampled_from([0.0, 0.0, 0.2]),
    zero=st.sampled_from([0.0, 0.0, 0.3]),
)
_lengths = st.sampled_from([1.0, 1.0, 0.3, 0.02])


@st.composite
def mlp_cases(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    if draw(st.booleans()):
        in_shape = (1, 1, draw(st.integers(1, 6)))
    else:
        in_shape = (draw(st.integers(1, 2)), draw(st.integers(1, 3)), draw(st.integers(1, 3)))
    widths = draw(st.lists(st.integers(2, 12), min_size=1, max_size=3))
    net, clear, cond = build_mlp(seed, in_shape, widths, draw(_scales), draw(_mixes),
                                 draw(st.integers(1, 2)), draw(_lengths))
    return Case(net, clear, cond, draw(st.integers(1, 8)), f"mlp{widths} {in_shape}")


@st.composite
def conv_cases(draw, max_pool=True):
    seed = draw(st.integers(0, 2**32 - 1))
    in_shape = (draw(st.integers(1, 2)), draw(st.integers(5, 7)), draw(st.integers(5, 7)))
    conv = st.tuples(st.integers(1, 3), st.integers(2, 3), st.integers(1, 2), st.integers(0, 1))
    convs = draw(st.lists(conv, min_size=1, max_size=2))
    kinds = st.sampled_from(("avg", "max") if max_pool else ("avg",))
    pool = draw(st.none() | st.tuples(st.sampled_from((2, 2, 3)), st.integers(1, 2),
                                      st.integers(0, 1), st.booleans(), kinds))
    fc = draw(st.lists(st.integers(2, 8), max_size=1))
    net, clear, cond = build_conv(seed, in_shape, convs, pool, fc, draw(_scales), draw(_mixes),
                                  draw(st.integers(1, 2)), draw(_lengths))
    return Case(net, clear, cond, draw(st.integers(1, 8)), net.describe())


any_case = mlp_cases() | conv_cases()
# the dense oracle (reference_crown.py) writes every layer as a matrix: no max pools
oracle_case = mlp_cases() | conv_cases(max_pool=False)


# ----------------------------------------------------------------------------- helpers


def sample(network, family, pb, per_piece=301):
    """s (P, n, K) spread over every piece (ends included) and f(x_p(s)) there."""
    s = np.linspace(pb.a, pb.b, per_piece, axis=-1)
    P, n, K = s.shape
    with torch.no_grad():
        f = network.forward(family.images(s.reshape(P, n * K))).numpy()
    return s, f.reshape(P, n, K)


def assert_contains_samples(pb, s, f, what=""):
    lo, hi = pb.lo[..., None], pb.hi[..., None]
    bad = (f < lo) | (f > hi)
    assert not bad.any(), (
        f"{what} {pb.method}: {bad.sum()} samples outside [lo, hi]; worst "
        f"{max((lo - f).max(), (f - hi).max()):.3e}, margin {pb.margin:.3e}"
    )
    lin_lo = pb.lin_lo[..., 0:1] * s + pb.lin_lo[..., 1:2]
    lin_hi = pb.lin_hi[..., 0:1] * s + pb.lin_hi[..., 1:2]
    bad = (f < lin_lo) | (f > lin_hi)
    assert not bad.any(), (
        f"{what} {pb.method}: {bad.sum()} samples outside the linear bounds; worst "
        f"{max((lin_lo - f).max(), (f - lin_hi).max()):.3e}, margin {pb.margin:.3e}"
    )


def reference_table(case, pb):
    """The oracle's (lo, hi) for every pose and piece of pb."""
    blocks = ref.dense_blocks(case.network)
    lo, hi = np.empty_like(pb.lo), np.empty_like(pb.hi)
    for p in range(pb.P):
        d = case.cond[p] - case.clear[p]
        for i in range(pb.pieces):
            r = ref.crown_bounds(blocks, case.clear[p], d, pb.a[p, i], pb.b[p, i])
            lo[p, i], hi[p, i] = r.lo, r.hi
    return lo, hi


def exact_table(case, pb):
    blocks = ref.dense_blocks(case.network)
    lo, hi = np.empty_like(pb.lo), np.empty_like(pb.hi)
    for p in range(pb.P):
        for i in range(pb.pieces):
            w = ref.walk_regions(case.network, case.clear[p], case.cond[p], pb.a[p, i],
                                 pb.b[p, i], blocks=blocks)
            lo[p, i], hi[p, i] = w.min, w.max
    return lo, hi


# ------------------------------------------------------------------- the oracle itself


@SMALLER
@given(oracle_case)
def test_oracle_exact_extremes_match_dense_sampling(case):
    net = case.network
    blocks = ref.dense_blocks(net)
    for p in range(case.clear.shape[0]):
        w = ref.walk_regions(net, case.clear[p], case.cond[p], 0.0, 1.0, blocks=blocks)
        s = np.concatenate([np.linspace(0.0, 1.0, 2001), [w.argmin, w.argmax]])
        fam = make_family(case.clear[p:p + 1], case.cond[p:p + 1])
        with torch.no_grad():
            f = net.forward(fam.images(s[None])).numpy()
        scale = 1e-10 * (1.0 + np.abs(f).max())
        assert f.min() >= w.min - scale and f.max() <= w.max + scale
        # the extremes are attained (where the walk says they are)
        assert abs(f[-2] - w.min) <= scale and abs(f[-1] - w.max) <= scale
        # and the dense forward matches the layer-by-layer one
        x = case.clear[p].ravel() + s[:, None] * (case.cond[p] - case.clear[p]).ravel()
        assert np.allclose(ref.dense_forward(blocks, x)[:, 0], f, rtol=0, atol=scale)


@SMALLER
@given(oracle_case)
def test_oracle_crown_contains_exact_extremes(case):
    pb = bound_family(case.network, case.family, case.pieces, "forward")
    rlo, rhi = reference_table(case, pb)
    elo, ehi = exact_table(case, pb)
    assert np.all(rlo <= elo + ORACLE_SLACK) and np.all(rhi >= ehi - ORACLE_SLACK)


# ------------------------------------------------------------------------- soundness


@PROPERTY
@given(mlp_cases())
def test_mlp_bounds_contain_dense_samples(case):
    fam = case.family
    for method in METHODS:
        pb = bound_family(case.network, fam, case.pieces, method)
        assert pb.lo.shape == (fam.P, case.pieces) and np.all(pb.lo <= pb.hi)
        s, f = sample(case.network, fam, pb)
        assert_contains_samples(pb, s, f, case.label)


@PROPERTY
@given(conv_cases())
def test_conv_bounds_contain_dense_samples(case):
    fam = case.family
    for method in METHODS:
        pb = bound_family(case.network, fam, case.pieces, method)
        assert np.all(pb.lo <= pb.hi)
        s, f = sample(case.network, fam, pb)
        assert_contains_samples(pb, s, f, case.label)


@SMALLER
@given(any_case, st.integers(0, 2**16))
def test_uneven_piece_edges_are_sound(case, seed):
    rng = np.random.default_rng(seed)
    inner = np.sort(rng.random(case.pieces - 1)) if case.pieces > 1 else np.array([])
    tiny = inner[:1] + 1e-7  # and one very short piece
    edges = np.unique(np.concatenate([[0.0], inner, tiny, [1.0]]))
    edges = edges[edges <= 1.0]
    fam = case.family
    pb = bound_family(case.network, fam, edges, "crown")
    assert np.array_equal(pb.a[0], edges[:-1]) and np.array_equal(pb.b[0], edges[1:])
    s, f = sample(case.network, fam, pb, per_piece=64)
    assert_contains_samples(pb, s, f, case.label)


@SMALLER
@given(any_case)
def test_bounds_do_not_depend_on_batching(case):
    fam = case.family
    for method in METHODS:
        big = bound_family(case.network, fam, case.pieces, method)
        small = bound_family(case.network, fam, case.pieces, method, batch=3, max_elems=40)
        for name in ("lo", "hi", "lin_lo", "lin_hi", "f0", "f1"):
            x, y = getattr(big, name), getattr(small, name)
            assert np.allclose(x, y, rtol=1e-12, atol=1e-12), name


# ------------------------------------------------------------------------- tightness


# crown and fast end at forward's output bound at worst, alpha at crown's: alpha starts
# from crown's slopes and keeps crown's output wherever it is tighter, on the same
# intermediate bounds (the slack is for lo and hi, which can cross by an ulp)
@pytest.mark.parametrize("tight,loose", [("crown", "forward"), ("fast", "forward"), ("alpha", "crown")])
@PROPERTY
@given(case=any_case)
def test_no_looser_than_the_method_it_refines(tight, loose, case):
    fam = case.family
    t = bound_family(case.network, fam, case.pieces, tight)
    lo = bound_family(case.network, fam, case.pieces, loose)
    assert np.all(t.lo >= lo.lo - LOOSER_SLACK), (t.lo - lo.lo).min()
    assert np.all(t.hi <= lo.hi + LOOSER_SLACK), (lo.hi - t.hi).min()


def _issue_mlp(seed):
    """The random MLP, family and piece count the issue's script draws for ``seed``."""
    rng = np.random.default_rng(seed)
    widths = [int(w) for w in rng.integers(2, 13, size=rng.integers(1, 4))]
    in_shape = (1, 1, int(rng.integers(1, 7)))
    mix = Mix(cross=float(rng.choice([0, .3, .6, 1])), dead=float(rng.choice([0, 0, .2])),
              active=float(rng.choice([0, 0, .2])), zero=float(rng.choice([0, 0, .3])))
    net, clear, cond = build_mlp(seed, in_shape, widths, float(rng.choice([.5, 1, 2, 4])), mix,
                                 int(rng.integers(1, 3)), float(rng.choice([1, 1, .3, .02])))
    return net, make_family(clear, cond, "c"), int(rng.integers(1, 9))


@pytest.mark.parametrize("seed", [143, 242, 260, 2173, 2282, 2975])
def test_crown_no_looser_than_forward_where_the_issue_found_it_looser(seed):
    # before the pure forward chain ran alongside, crown was looser here by up to 2.4
    # (seed 2975): its tighter intermediate bounds flipped adaptive lower slopes
    net, fam, pieces = _issue_mlp(seed)
    crown = bound_family(net, fam, pieces, "crown")
    fwd = bound_family(net, fam, pieces, "forward")
    assert np.all(crown.lo >= fwd.lo - LOOSER_SLACK) and np.all(crown.hi <= fwd.hi + LOOSER_SLACK)


@PROPERTY
@given(oracle_case)
def test_crown_no_looser_than_dense_reference(case):
    crown = bound_family(case.network, case.family, case.pieces, "crown")
    rlo, rhi = reference_table(case, crown)
    slack = crown.margin + LOOSER_SLACK  # ours is widened by its margin, the oracle is not
    assert np.all(crown.lo >= rlo - slack), (crown.lo - rlo).min()
    assert np.all(crown.hi <= rhi + slack), (rhi - crown.hi).min()


def _two_linears_in_second_block():
    # f(s) = relu(relu(s - .5) - relu(s - .5) + .1) = 0.1 for every s
    layers = [Flatten(), Linear(_t([[1.0]]), _t([-0.5])), ReLU(),
              Linear(_t([[1.0], [1.0]]), _t([0.0, 0.0])), Linear(_t([[1.0, -1.0]]), _t([0.1])),
              ReLU(), Linear(_t([[1.0]]), _t([0.0]))]
    return network_from_layers(layers, (1, 1, 1)), np.zeros((1, 1, 1)), np.ones((1, 1, 1))


def _avgpool_then_linear_in_second_block():
    # only the middle pixel moves; both pooling windows hold it, the Linear cancels it: f = 0.1
    layers = [Conv2d(_t([[[[1.0]]]]), _t([-0.5])), ReLU(), AvgPool2d((1, 2), (1, 1)), Flatten(),
              Linear(_t([[1.0, -1.0]]), _t([0.1])), ReLU(), Linear(_t([[1.0]]), _t([0.0]))]
    return (network_from_layers(layers, (1, 1, 3)), np.zeros((1, 1, 3)),
            np.array([[[0.0, 1.0, 0.0]]]))


@pytest.mark.parametrize("make", [_two_linears_in_second_block,
                                  _avgpool_then_linear_in_second_block],
                         ids=["linear-linear", "avgpool-linear"])
def test_crown_no_looser_than_reference_with_a_chained_second_block(make):
    net, clear, cond = make()
    r = ref.reference_crown(net, clear, cond, 0.0, 1.0)
    assert ref.exact_extremes(net, clear, cond, 0.0, 1.0) == pytest.approx((0.1, 0.1))
    assert (r.lo, r.hi) == pytest.approx((0.1, 0.1))  # textbook CROWN is exact here
    pb = bound_family(net, make_family(clear[None], cond[None]), 1, "crown")
    assert pb.lo[0, 0] <= 0.1 <= pb.hi[0, 0]  # sound either way
    slack = pb.margin + LOOSER_SLACK
    assert pb.hi[0, 0] <= r.hi + slack, pb.hi[0, 0]  # before the fix: 0.3 and 0.175
    assert pb.lo[0, 0] >= r.lo - slack, pb.lo[0, 0]


# ------------------------------------------------------------------------- exactness


def _exact_affine_range(network, fam, pb):
    """min/max over each piece of an affine (in s) output: at the piece ends."""
    P, n = pb.lo.shape
    with torch.no_grad():
        fa = network.forward(fam.images(pb.a)).numpy().reshape(P, n)
        fb = network.forward(fam.images(pb.b)).numpy().reshape(P, n)
    return np.minimum(fa, fb), np.maximum(fa, fb)


def _assert_exact(pb, emin, emax):
    tol = pb.margin + 1e-12
    assert np.all(np.abs(pb.lo - emin) <= tol), np.abs(pb.lo - emin).max()
    assert np.all(np.abs(pb.hi - emax) <= tol), np.abs(pb.hi - emax).max()
    assert np.all(pb.lo <= emin) and np.all(pb.hi >= emax)


@SMALLER
@given(st.integers(0, 2**32 - 1), st.booleans(), st.integers(1, 8))
def test_affine_network_is_exact(seed, conv, pieces):
    rng = np.random.default_rng(seed)
    if conv:
        shape = (2, 6, 7)
        layers = [Conv2d(_t(rng.normal(size=(3, 2, 3, 3))), _t(rng.normal(size=3)), (2, 1), (1, 0)),
                  AvgPool2d((2, 2), (1, 1), (1, 1)), Flatten()]
        n = _flat_size(layers, shape)
    else:
        shape = (1, 1, 5)
        layers, n = [Flatten()], 5
    layers += [Linear(_t(rng.normal(size=(4, n))), _t(rng.normal(size=4))),
               Linear(_t(rng.normal(size=(1, 4))), _t(rng.normal(size=1)))]
    for pb in _exact_for_both_methods(layers, shape, rng, pieces):
        assert np.allclose(pb.lin_lo[..., 0], pb.lin_hi[..., 0], rtol=1e-12, atol=1e-12)


@SMALLER
@given(st.integers(0, 2**32 - 1), st.booleans(), st.integers(1, 8))
def test_all_active_relu_network_is_exact(seed, conv, pieces):
    rng = np.random.default_rng(seed)
    pos = lambda *shape: _t(rng.uniform(0.1, 1.0, size=shape))  # noqa: E731
    if conv:
        shape = (2, 6, 7)
        layers = [Conv2d(pos(3, 2, 3, 3), pos(3), (1, 2), (0, 1)), ReLU(),
                  AvgPool2d((2, 2), (2, 2)), Conv2d(pos(2, 3, 2, 2), pos(2)), ReLU(), Flatten()]
        n = _flat_size(layers, shape)
    else:
        shape = (1, 1, 4)
        layers, n = [Flatten()], 4
    layers += [Linear(pos(6, n), pos(6)), ReLU(), Linear(pos(5, 6), pos(5)), ReLU(),
               Linear(_t(rng.normal(size=(1, 5))), _t(rng.normal(size=1)))]
    for pb in _exact_for_both_methods(layers, shape, rng, pieces):
        assert sum(pb.stats["unstable"]) == 0


def _exact_for_both_methods(layers, shape, rng, pieces):
    """Bound a network that is affine on the family with both methods; each must be exact."""
    net = network_from_layers(layers, shape)
    clear, cond = _segments(rng, 2, shape, 1.0)
    fam = make_family(clear, cond)
    out = []
    for method in METHODS:
        pb = bound_family(net, fam, pieces, method)
        _assert_exact(pb, *_exact_affine_range(net, fam, pb))
        out.append(pb)
    return out


@SMALLER
@given(any_case)
def test_clear_against_clear_is_a_point(case):
    fam = make_family(case.clear, case.clear)
    assert fam.vacuous
    for method in METHODS:
        pb = bound_family(case.network, fam, case.pieces, method)
        f0 = pb.f0[:, None]
        assert np.all(pb.lo <= f0) and np.all(f0 <= pb.hi)
        # 2 margins, plus the rounding of lo = f0 - margin and hi = f0 + margin
        # (an ulp of f0: 1e-15 alone is not enough once |f0| > ~4)
        slack = 1e-15 + 2 * np.spacing(np.abs(f0))
        assert np.all(pb.hi - pb.lo <= 2 * pb.margin + slack), (pb.hi - pb.lo).max()
        assert np.array_equal(pb.f0, pb.f1)


# ----------------------------------------------------------------------- brute force


@SMALLER
@given(oracle_case)
def test_bounds_contain_exact_extremes(case):
    for method in METHODS:
        pb = bound_family(case.network, case.family, case.pieces, method)
        elo, ehi = exact_table(case, pb)
        assert np.all(pb.lo <= elo + ORACLE_SLACK), (elo - pb.lo).min()
        assert np.all(pb.hi >= ehi - ORACLE_SLACK), (pb.hi - ehi).min()


# (kind, seed, spec) chosen so that CROWN is loose at 4 pieces (unstable neurons on the
# segments); the builders are deterministic in the seed.
TINY_MIX = Mix(cross=0.5, dead=0.0, active=0.0)
TINY = [
    ("mlp", 2, dict(in_shape=(1, 1, 3), widths=[6, 5])),
    ("mlp", 3, dict(in_shape=(1, 1, 3), widths=[6, 5])),
    ("mlp", 0, dict(in_shape=(1, 1, 2), widths=[8, 8, 4])),
    ("mlp", 1, dict(in_shape=(1, 1, 2), widths=[8, 8, 4])),
    ("mlp", 2, dict(in_shape=(1, 2, 2), widths=[10])),
    ("conv", 0, dict(in_shape=(2, 6, 7), convs=[(3, 3, 2, 1), (2, 2, 1, 0)], pool=None, fc=[5])),
    ("conv", 1, dict(in_shape=(2, 6, 7), convs=[(3, 3, 2, 1), (2, 2, 1, 0)], pool=None, fc=[5])),
    ("conv", 0, dict(in_shape=(1, 5, 5), convs=[(2, 2, 1, 0)], pool=(2, 1, 0, False), fc=[4])),
    ("conv", 3, dict(in_shape=(1, 5, 5), convs=[(2, 2, 1, 0)], pool=(2, 1, 0, False), fc=[4])),
]


@pytest.mark.parametrize("kind,seed,spec", TINY, ids=[f"{k}{i}" for i, (k, _, _) in enumerate(TINY)])
def test_many_pieces_approach_the_exact_range(kind, seed, spec):
    """Per-piece bounds contain the exact extremes, and their excess over the exact range
    of f on each piece, integrated over s, shrinks as the pieces go 4 -> 16 -> 64.

    (The hull over all pieces need not shrink monotonically: CROWN is not monotone in its
    input set, a sub-piece can get a looser bound than its parent. The dense reference
    does the same, so only 64 against 4 is asserted for the hull.)
    """
    build = build_mlp if kind == "mlp" else build_conv
    net, clear, cond = build(seed, **spec, scale=2.0, mix=TINY_MIX)
    fam = make_family(clear, cond)
    area, hull = [], []
    for pieces in (4, 16, 64):
        pb = bound_family(net, fam, pieces, "crown")
        elo, ehi = exact_table(Case(net, clear, cond, pieces, ""), pb)
        assert np.all(pb.lo <= elo + ORACLE_SLACK) and np.all(pb.hi >= ehi - ORACLE_SLACK)
        area.append((((pb.hi - pb.lo) - (ehi - elo)) * (pb.b - pb.a)).sum())
        hull.append(((pb.hi.max(1) - pb.lo.min(1)) - (ehi.max(1) - elo.min(1))).sum())
    assert area[0] > 1e-4, f"exact already at 4 pieces ({area}); pick a harder case"
    assert area[2] < area[1] < area[0], area
    assert area[2] < 0.05 * area[0], area
    assert hull[2] <= hull[0] + 1e-12, hull


@pytest.mark.parametrize("kind,seed,spec", TINY, ids=[f"{k}{i}" for i, (k, _, _) in enumerate(TINY)])
def test_alpha_tightens_crown_on_one_piece(kind, seed, spec):
    """On the whole segment (one piece, many unstable neurons) the optimised slopes beat
    crown's on every one of these cases, and stay outside the exact range: a guard against
    an optimiser that silently stops moving (alpha would then equal crown and pass the
    no-looser tests)."""
    build = build_mlp if kind == "mlp" else build_conv
    net, clear, cond = build(seed, **spec, scale=2.0, mix=TINY_MIX)
    fam = make_family(clear, cond)
    crown = bound_family(net, fam, 1, "crown")
    alpha = bound_family(net, fam, 1, "alpha")
    elo, ehi = exact_table(Case(net, clear, cond, 1, ""), alpha)
    assert np.all(alpha.lo <= elo + ORACLE_SLACK) and np.all(alpha.hi >= ehi - ORACLE_SLACK)
    width_c, width_a = (crown.hi - crown.lo).sum(), (alpha.hi - alpha.lo).sum()
    assert width_a < 0.99 * width_c, (width_a, width_c)


@pytest.mark.parametrize("make", [
    lambda rng: (Conv2d(_t(rng.normal(size=(3, 2, 3, 3))), _t(rng.normal(size=3)), (2, 1), (1, 0)),
                 (2, 6, 7)),
    lambda rng: (AvgPool2d((2, 2), (2, 1), (1, 0)), (2, 5, 6)),
    lambda rng: (Linear(_t(rng.normal(size=(4, 5))), _t(rng.normal(size=4))), (5,)),
], ids=["conv", "avgpool", "linear"])
def test_alpha_transposed_operator_differentiates_as_the_operator(make):
    # alpha differentiates through op.vjp by op.apply_linear (the adjoint); gradcheck
    # compares that with finite differences of vjp itself
    from sensopt.bounds.alpha import _vjp

    layer, in_shape = make(np.random.default_rng(0))
    out_shape = layer.out_shape(in_shape)
    [[op]] = layer.lower(in_shape, out_shape, False, torch.device("cpu"), torch.float64)
    lam = torch.randn((3,) + tuple(out_shape), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: _vjp(op, x), (lam,))


def test_alpha_options_are_checked_and_zero_steps_is_crown():
    from sensopt.bounds.alpha import AlphaOptions
    from sensopt.bounds.compiled import compile_network
    from sensopt.bounds.crown import propagate

    for bad in (dict(steps=-1), dict(steps=1.5), dict(lr=0.0)):
        with pytest.raises(ValueError):
            AlphaOptions(**bad)
    kind, seed, spec = TINY[0]
    net, clear, cond = build_mlp(seed, **spec, scale=2.0, mix=TINY_MIX)
    compiled = compile_network(net)
    centre, direction = _t((clear + cond) / 2), _t((cond - clear) / 2)
    crown = propagate(compiled, centre, direction, "crown")
    still = propagate(compiled, centre, direction, "alpha", alpha_options=AlphaOptions(steps=0))
    # crown ends its output passes at the sparse first ReLU, alpha crosses it densely: the
    # same bound summed in another order
    for name in ("lo", "hi", "lo_w", "lo_k", "hi_w", "hi_k"):
        assert torch.allclose(getattr(crown, name), getattr(still, name), rtol=0, atol=1e-13), name


# ---------------------------------------------------------------------- simplification


def _dead_mlp(rng):
    W1 = rng.normal(size=(8, 4))
    W1[[1, 4, 6]] = 1e-35 * rng.choice([-1.0, 1.0], size=(3, 4))
    b1 = rng.normal(size=8)
    b1[1], b1[4] = 0.7, -0.3  # a dead unit that still outputs relu(b) = 0.7
    W2 = rng.normal(size=(6, 8))
    W2[2] = 1e-35
    b2 = rng.normal(size=6)
    b2[2] = 1.5
    layers = [Flatten(), Linear(_t(W1), _t(b1)), ReLU(), Linear(_t(W2), _t(b2)), ReLU(),
              Linear(_t(rng.normal(size=(1, 6))), _t(rng.normal(size=1)))]
    return network_from_layers(layers, (1, 1, 4)), 4


def _dead_conv(rng):
    W1 = rng.normal(size=(4, 2, 3, 3))
    W1[[0, 2]] = 5e-40
    b1 = rng.normal(size=4)
    b1[0] = 0.4
    W2 = rng.normal(size=(3, 4, 2, 2)) / 2
    W2[1] = -1e-35
    b2 = rng.normal(size=3)
    b2[1] = 0.9
    layers = [Conv2d(_t(W1), _t(b1), (1, 1), (1, 1)), ReLU(),
              Conv2d(_t(W2), _t(b2), (2, 2), (0, 0)), ReLU(), Flatten()]
    n = _flat_size(layers, (2, 6, 7))
    layers += [Linear(_t(rng.normal(size=(5, n)) / 2), _t(rng.normal(size=5))), ReLU(),
               Linear(_t(rng.normal(size=(1, 5))), _t(rng.normal(size=1)))]
    return network_from_layers(layers, (2, 6, 7)), 3


@pytest.mark.parametrize("make", [_dead_mlp, _dead_conv], ids=["mlp", "conv"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_simplified_bounds_hold_for_the_original_network(make, seed):
    rng = np.random.default_rng(seed)
    net, expected_removed = make(rng)
    prep = PreparedNetwork.of(net)
    assert prep.removed_units == expected_removed
    assert prep.removed_units > 0 and prep.simplify_error >= 0.0
    clear, cond = _segments(rng, 3, net.input_shape, 1.0)
    fam = make_family(clear, cond)
    simplified = simplify(net).network
    for method in METHODS:
        pb = bound_family(net, fam, 8, method, prepared=prep)
        s, f = sample(net, fam, pb, per_piece=300)  # the ORIGINAL network
        assert_contains_samples(pb, s, f, make.__name__)
        with torch.no_grad():
            g = simplified.forward(fam.images(s.reshape(fam.P, -1))).numpy()
        assert np.abs(g - f.ravel()).max() <= prep.simplify_error + 1e-12
        # and nothing is lost against the unsimplified engine beyond the margins
        plain = bound_family(net, fam, 8, method,
                             prepared=PreparedNetwork.of(net, simplify_units=False))
        slack = pb.margin + plain.margin + 1e-12
        assert np.all(pb.lo >= plain.lo - slack) and np.all(pb.hi <= plain.hi + slack)
        rlo, rhi = reference_table(Case(net, clear, cond, 8, ""), pb)
        if method != "forward":
            slack = pb.margin + LOOSER_SLACK
            assert np.all(pb.lo >= rlo - slack) and np.all(pb.hi <= rhi + slack)


# ------------------------------------------------------------------- real checkpoints


def _captures():
    if not LIRPA_CAPTURES.exists():
        pytest.skip("shared reference captures absent")
    z = np.load(LIRPA_CAPTURES)
    return z["clear"].astype(np.float64), z["fog"].astype(np.float64)


@pytest.fixture
def no_onednn():
    # oneDNN is ~10x slower on these students; results do not depend on it
    with torch.backends.mkldnn.flags(enabled=False):
        yield


@pytest.mark.parametrize("method", ["crown", "alpha"])
def test_crown_conforms_to_auto_lirpa(method, no_onednn):
    if not (LIRPA_JSON.exists() and (CHECKPOINTS / "S_clear_84x28.pth").exists()):
        pytest.skip("auto_LiRPA reference or S_clear checkpoint absent")
    clear, fog = _captures()
    data = json.loads(LIRPA_JSON.read_text())
    net = load_network(CHECKPOINTS / "S_clear_84x28.pth", "s_clear_84x28")
    poses = data["poses"]
    idx = [p["pose"] for p in poses]
    fam = make_family(clear[idx], fog[idx], data.get("condition", "fog"))
    pb = bound_family(net, fam, int(data["pieces"]), method)
    checked = 0
    for row, pose in enumerate(poses):
        assert abs(pb.f0[row] - pose["steer0"]) <= 1e-6
        assert len(pose["pieces"]) == pb.pieces
        for i, piece in enumerate(pose["pieces"]):
            assert pb.a[row, i] == pytest.approx(piece["s_lo"], abs=1e-15)
            assert pb.b[row, i] == pytest.approx(piece["s_hi"], abs=1e-15)
            lo, hi = pb.lo[row, i], pb.hi[row, i]
            assert lo <= piece["exact_min"] and hi >= piece["exact_max"], (row, i)
            assert lo >= piece["lo"] - 2e-6 and hi <= piece["hi"] + 2e-6, (row, i)
            checked += 1
    assert checked == 4 * 16


@pytest.mark.parametrize("name,arch", [("S_clear_84x28.pth", "s_clear_84x28"),
                                       ("S_mixed_84x28_w3.pth", "s_mixed_84x28")])
def test_real_checkpoint_bounds_contain_dense_samples(name, arch, no_onednn):
    path = CHECKPOINTS / name
    if not path.exists():
        pytest.skip(f"{name} absent")
    clear, fog = _captures()
    net = load_network(path, arch)
    fam = make_family(clear, fog, "fog")
    prep = PreparedNetwork.of(net)
    assert prep.removed_units > 0  # these students carry dead filters
    s = np.linspace(0.0, 1.0, 1000)
    with torch.no_grad():
        f = net.forward(fam.images(np.tile(s, (fam.P, 1)))).numpy().reshape(fam.P, -1)
    for method in METHODS:
        for pieces in (16, 7):
            pb = bound_family(net, fam, pieces, method, prepared=prep)
            piece = np.clip(np.searchsorted(pb.b[0], s, side="left"), 0, pieces - 1)
            for p in range(fam.P):
                lo, hi = pb.lo[p, piece], pb.hi[p, piece]
                slope_lo, icpt_lo = pb.lin_lo[p, piece, 0], pb.lin_lo[p, piece, 1]
                slope_hi, icpt_hi = pb.lin_hi[p, piece, 0], pb.lin_hi[p, piece, 1]
                assert np.all(f[p] >= lo) and np.all(f[p] <= hi), (name, method, pieces, p)
                assert np.all(f[p] >= slope_lo * s + icpt_lo), (name, method, pieces, p)
                assert np.all(f[p] <= slope_hi * s + icpt_hi), (name, method, pieces, p)
            assert np.allclose(pb.f0, f[:, 0], rtol=0, atol=1e-12)
            assert np.allclose(pb.f1, f[:, -1], rtol=0, atol=1e-12)


# --------------------------------------------------------- the sparse first ReLU


@PROPERTY
@given(any_case, st.sampled_from(("forward", "fast")))
def test_sparse_first_relu_equals_the_dense_pass(case, method):
    """``first_relu.py`` computes the same bounds as the dense pass, to rounding."""
    import sensopt.bounds.crown as crown

    fam = case.family
    sparse = bound_family(case.network, fam, case.pieces, method)
    keep = crown.sparse_operator
    crown.sparse_operator = lambda block: None
    try:
        dense = bound_family(case.network, fam, case.pieces, method)
    finally:
        crown.sparse_operator = keep
    scale = 1.0 + np.abs(dense.hi).max() + np.abs(dense.lo).max()
    for k in ("lo", "hi", "lin_lo", "lin_hi"):
        a, b = getattr(sparse, k), getattr(dense, k)
        assert np.allclose(a, b, rtol=0, atol=1e-11 * scale), (k, np.abs(a - b).max())


@pytest.mark.parametrize("stride,pad", [(1, 0), (2, 0), (2, 1), (3, 2)])
def test_conv_scatter_and_gather_are_the_operator_and_its_transpose(stride, pad):
    from sensopt.bounds.compiled import compile_network

    rng = np.random.default_rng(stride * 10 + pad)
    net = network_from_layers([Conv2d(_t(rng.normal(size=(2, 3, 3, 3))), _t(rng.normal(size=2)), (1, 1), (0, 0)), ReLU(),
                               Conv2d(_t(rng.normal(size=(4, 2, 3, 3))), _t(rng.normal(size=4)), (stride, stride), (pad, pad)),
                               ReLU(), Flatten(), Linear(_t(rng.normal(size=(1, 4 * ((7 + 2 * pad - 3) // stride + 1) ** 2))), _t([0.0]))],
                              (3, 9, 9))
    op = compile_network(net).blocks[1].ops[0]
    B, n_in = 3, int(np.prod(op.in_shape))
    x = torch.zeros(B, n_in, dtype=torch.float64)
    rows = torch.as_tensor(rng.integers(0, B, 40))
    index = torch.as_tensor(rng.integers(0, n_in, 40))
    vals = torch.as_tensor(rng.normal(size=(40, 2)))
    (got, got2), (got_abs,) = op.scatter(B, rows, index, vals, vals[:, :1].abs(), max_elems=64)
    for ch, out in ((0, got), (1, got2)):
        x = torch.zeros(B, n_in, dtype=torch.float64).index_put_((rows, index), vals[:, ch], accumulate=True)
        want = op.apply_linear(x.reshape((B,) + op.in_shape)).reshape(B, -1)
        assert torch.allclose(out, want, atol=1e-12)
    x = torch.zeros(B, n_in, dtype=torch.float64).index_put_((rows, index), vals[:, 0].abs(), accumulate=True)
    assert torch.allclose(got_abs, op.apply_abs(x.reshape((B,) + op.in_shape)).reshape(B, -1), atol=1e-12)
    lam = torch.as_tensor(rng.normal(size=(B,) + op.out_shape))
    want = op.vjp(lam).reshape(B, -1)[rows, index]
    assert torch.allclose(op.gather(lam.reshape(B, -1), rows, index, max_elems=64), want, atol=1e-12)
