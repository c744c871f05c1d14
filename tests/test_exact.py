"""The exact line restriction: against forward passes, CROWN, the region-walk oracle and
the auto_LiRPA reference's exact extremes on the real S_clear student."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

try:  # tests/ as a package or as a plain directory on sys.path
    from . import reference_crown as ref
except ImportError:
    import reference_crown as ref
from sensopt.bounds import PreparedNetwork, bound_family
from sensopt.bounds.compiled import compile_network
from sensopt.bounds.exact import LineRestriction, line_restriction
from sensopt.family import make_family
from sensopt.network import AvgPool2d, Conv2d, Flatten, Linear, ReLU, load_network, network_from_layers

SHARED = Path(__file__).resolve().parents[2] / "shared"
CHECKPOINT = SHARED / "peer-checkpoints" / "S_clear_84x28.pth"
LIRPA_JSON = SHARED / "reference" / "auto_lirpa_crown_S_clear_fog_4poses.json"
CAPTURES = SHARED / "reference" / "captures_S_clear_fog_4poses.npz"
SEEDS = range(6)


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def _mlp(rng, shape=(1, 3, 4), widths=(12, 10)):
    n = int(np.prod(shape))
    layers = [Flatten()]
    for w in widths:
        layers += [Linear(_t(rng.normal(size=(w, n)) / np.sqrt(n)), _t(rng.normal(size=w) * 0.3)), ReLU()]
        n = w
    layers.append(Linear(_t(rng.normal(size=(1, n)) / np.sqrt(n)), _t(rng.normal(size=1))))
    return network_from_layers(layers, shape, "mlp")


def _conv(rng, shape=(2, 8, 8)):
    n = 3 * (shape[1] // 2 - 2) * (shape[2] // 2 - 2)
    layers = [
        Conv2d(_t(rng.normal(size=(4, 2, 3, 3)) / 4), _t(rng.normal(size=4) * 0.3), (1, 1), (1, 1)), ReLU(),
        AvgPool2d((2, 2), (2, 2)),
        Conv2d(_t(rng.normal(size=(3, 4, 3, 3)) / 5), _t(rng.normal(size=3) * 0.2), (1, 1), (0, 0)), ReLU(),
        Flatten(),
        Linear(_t(rng.normal(size=(6, n)) / np.sqrt(n)), _t(rng.normal(size=6) * 0.2)), ReLU(),
        Linear(_t(rng.normal(size=(1, 6)) / 2), _t(rng.normal(size=1))),
    ]
    return network_from_layers(layers, shape, "conv")


def _family(rng, P, shape, length=1.0):
    clear = rng.random((P,) + tuple(shape))
    target = rng.random((P,) + tuple(shape))
    return make_family(clear, clear + length * (target - clear), "cond")


def _dense(net, fam, M=2000, extra=()):
    s = np.unique(np.concatenate([np.linspace(0.0, 1.0, M), np.asarray(extra, dtype=np.float64)]))
    M = s.size
    with torch.no_grad():
        f = net.forward(fam.images(np.tile(s, (fam.P, 1)))).numpy().reshape(fam.P, M)
    return s, f


def _cases():
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        net = _mlp(rng) if seed % 2 == 0 else _conv(rng)
        yield seed, net, _family(rng, 3, net.input_shape)


CASES = list(_cases())


@pytest.mark.parametrize("seed,net,fam", CASES, ids=[f"seed{c[0]}-{c[1].name}" for c in CASES])
def test_evaluate_matches_forward_and_extremes_are_sound_and_attained(seed, net, fam):
    lr = line_restriction(net, fam, batch=64)  # small batch: exercises the chunk overlap
    assert isinstance(lr, LineRestriction) and lr.P == fam.P
    for p in range(fam.P):
        bp = lr.breakpoints[p]
        assert bp[0] == 0.0 and bp[-1] == 1.0 and np.all(np.diff(bp) > 0)
        assert lr.regions(p) == len(bp) - 1 == len(lr.values[p]) - 1
    assert lr.region_counts().sum() > fam.P  # the random networks do bend on these segments
    edges = np.linspace(0.0, 1.0, 9)
    s, f = _dense(net, fam, extra=edges)  # 2000 points and the piece ends
    assert np.max(np.abs(lr.evaluate(np.tile(s, (fam.P, 1))) - f)) <= 1e-9
    # the same with batch large enough for one chunk
    same = line_restriction(net, fam)
    for p in range(fam.P):
        assert np.allclose(same.breakpoints[p], lr.breakpoints[p], rtol=0, atol=1e-12)

    lo, hi = lr.extremes(edges[:-1], edges[1:])
    pb = bound_family(net, fam, edges, method="crown")
    assert np.all(pb.lo <= lo + 1e-12) and np.all(hi <= pb.hi + 1e-12)
    for p in range(fam.P):
        for i in range(len(edges) - 1):
            a, b = edges[i], edges[i + 1]
            bp, v = lr.breakpoints[p], lr.values[p]
            inside = (bp > a) & (bp < b)
            dense = (s >= a) & (s <= b)
            samples = np.concatenate([f[p, dense], v[inside]])
            assert abs(samples.min() - lo[p, i]) <= 1e-9 and abs(samples.max() - hi[p, i]) <= 1e-9
    dlo, dhi = lr.deviation_extremes(edges[:-1], edges[1:])
    assert np.allclose(dlo, lo - f[:, :1], rtol=0, atol=1e-12)
    assert np.allclose(dhi, hi - f[:, :1], rtol=0, atol=1e-12)
    assert np.allclose(lr.f0(), f[:, 0], rtol=0, atol=1e-12)


def test_uneven_pieces_per_pose():
    rng = np.random.default_rng(11)
    net = _mlp(rng)
    fam = _family(rng, 2, net.input_shape)
    lr = line_restriction(net, fam)
    a = np.array([[0.0, 0.3, 0.3], [0.1, 0.5, 0.9]])
    b = np.array([[0.3, 1.0, 0.3], [0.4, 0.5, 1.0]])
    lo, hi = lr.extremes(a, b)
    s = np.linspace(0, 1, 4001)
    f = lr.evaluate(np.tile(s, (2, 1)))
    for p in range(2):
        for i in range(3):
            m = (s >= a[p, i]) & (s <= b[p, i])
            assert lo[p, i] <= f[p, m].min() + 1e-12 and hi[p, i] >= f[p, m].max() - 1e-12
    assert lo[0, 2] == hi[0, 2]  # a degenerate piece is a point
    with pytest.raises(ValueError):
        lr.extremes(b, a)


def test_affine_network_has_one_region():
    rng = np.random.default_rng(3)
    shape = (1, 2, 3)
    net = network_from_layers([Flatten(), Linear(_t(rng.normal(size=(5, 6))), _t(rng.normal(size=5))),
                               Linear(_t(rng.normal(size=(1, 5))), _t(rng.normal(size=1)))], shape)
    fam = _family(rng, 4, shape)
    lr = line_restriction(net, fam)
    assert [lr.regions(p) for p in range(4)] == [1, 1, 1, 1]
    s, f = _dense(net, fam, 50)
    assert np.max(np.abs(lr.evaluate(np.tile(s, (4, 1))) - f)) <= 1e-12


def test_all_active_relus_and_vacuous_family():
    rng = np.random.default_rng(4)
    shape = (1, 2, 2)
    net = network_from_layers([Flatten(), Linear(_t(np.abs(rng.normal(size=(3, 4)))), _t(np.ones(3))),
                               ReLU(), Linear(_t(rng.normal(size=(1, 3))), _t(np.zeros(1)))], shape)
    fam = _family(rng, 2, shape)  # inputs in [0, 1], positive weights and bias: all active
    assert line_restriction(net, fam).region_counts().tolist() == [1, 1]
    clear = rng.random((2,) + shape)
    lr = line_restriction(_mlp(rng, shape), make_family(clear, clear, "clear"))
    assert lr.region_counts().tolist() == [1, 1]
    assert np.all(lr.values[0] == lr.values[0][0])


def test_accepts_compiled_and_prepared():
    rng = np.random.default_rng(5)
    net = _conv(rng)
    fam = _family(rng, 2, net.input_shape)
    base = line_restriction(net, fam)
    for other in (line_restriction(compile_network(net), fam),
                  line_restriction(PreparedNetwork.of(net), fam)):
        assert other.region_counts().tolist() == base.region_counts().tolist()
    with pytest.raises(ValueError):
        line_restriction(compile_network(net.to(dtype=torch.float32)), fam)
    with pytest.raises(TypeError):
        line_restriction("net", fam)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_agrees_with_region_walk_oracle(seed):
    rng = np.random.default_rng(100 + seed)
    net = _mlp(rng, (1, 2, 2), (6, 5)) if seed != 1 else _conv(rng, (2, 6, 6))
    fam = _family(rng, 2, net.input_shape)
    lr = line_restriction(net, fam)
    edges = np.array([0.0, 0.25, 0.6, 1.0])
    lo, hi = lr.extremes(edges[:-1], edges[1:])
    clear, cond = fam.clear.numpy(), fam.cond.numpy()
    for p in range(fam.P):
        walk = ref.walk_regions(net, clear[p], cond[p], 0.0, 1.0)
        assert abs(walk.regions - lr.regions(p)) <= 1  # the oracle may split at a tangency
        for i in range(len(edges) - 1):
            emin, emax = ref.exact_extremes(net, clear[p], cond[p], edges[i], edges[i + 1])
            assert abs(emin - lo[p, i]) <= 1e-9 and abs(emax - hi[p, i]) <= 1e-9


@pytest.fixture
def no_onednn():
    with torch.backends.mkldnn.flags(enabled=False):
        yield


def test_real_checkpoint_matches_reference_exact_extremes(no_onednn):
    if not (CHECKPOINT.exists() and LIRPA_JSON.exists() and CAPTURES.exists()):
        pytest.skip("S_clear checkpoint or shared reference absent")
    data = json.loads(LIRPA_JSON.read_text())
    z = np.load(CAPTURES)
    poses = data["poses"]
    idx = [p["pose"] for p in poses]
    fam = make_family(z["clear"][idx].astype(np.float64), z["fog"][idx].astype(np.float64), "fog")
    net = load_network(CHECKPOINT, "s_clear_84x28")
    lr = line_restriction(net, fam)
    a = np.array([[q["s_lo"] for q in p["pieces"]] for p in poses])
    b = np.array([[q["s_hi"] for q in p["pieces"]] for p in poses])
    lo, hi = lr.extremes(a, b)
    emin = np.array([[q["exact_min"] for q in p["pieces"]] for p in poses])
    emax = np.array([[q["exact_max"] for q in p["pieces"]] for p in poses])
    assert np.max(np.abs(lo - emin)) <= 1e-9 and np.max(np.abs(hi - emax)) <= 1e-9
    assert np.allclose(lr.f0(), [p["steer0"] for p in poses], rtol=0, atol=1e-6)
    counts = lr.region_counts()
    print(f"S_clear fog regions per pose: {counts.tolist()} ({lr.stats['seconds']:.2f} s)")
    assert np.all(counts > 1)
