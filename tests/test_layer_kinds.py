"""The layer kinds and their registry (sensopt/network/layers/): every registered kind
carries every hook, and the hooks agree with one another.

Each kind has an example here (``EXAMPLES``; a new kind without one fails
``test_every_kind_has_an_example``). On a tiny network around it the example must give:
its torch module computes its forward; the bound engine's lowering computes it too; bounds
are sound on dense samples; its simplification rules bound its output and error; the
fingerprint follows its tensors; and its exported ONNX graph, evaluated by onnxruntime in
float32, is within the export's rigorous error bound of the float64 network.
"""
from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest
import torch

try:
    import onnx  # noqa: F401 (imported once, with the tests: it takes a second)
    import onnxruntime as ort
except ImportError:
    ort = None

from sensopt.bounds import bound_family
from sensopt.bounds.compiled import compile_network
from sensopt.family import make_family
from sensopt.network import layers
from sensopt.bounds.output_map import apply_maps, split_output
from sensopt.network import (AvgPool2d, BatchNorm, Conv2d, Flatten, Linear, MaxPool2d, NetworkError, ReLU,
                             from_module, from_traced, network_from_layers, read_onnx)
from sensopt.network.layers import Atan, Clamp, Concat, Residual, Sigmoid, Tanh

ROOT = Path(__file__).resolve().parents[1]
IN = (2, 6, 7)


def _t(rng, *shape, scale=1.0):
    return torch.tensor(rng.normal(size=shape) * scale)


def _bn(rng, n, rank):
    return BatchNorm(_t(rng, n), torch.tensor(rng.uniform(0.2, 2.0, size=n)), _t(rng, n), _t(rng, n), 1e-3, rank)


def _residual_conv(rng):
    conv = lambda: Conv2d(_t(rng, 2, 2, 3, 3, scale=0.4), _t(rng, 2, scale=0.3), (1, 1), (1, 1))  # noqa: E731
    return Residual((conv(), ReLU(), conv()))


def _residual_linear(rng):
    return Residual((Linear(_t(rng, 6, 84, scale=0.2), _t(rng, 6)), ReLU(),
                     Linear(_t(rng, 84, 6, scale=0.3), _t(rng, 84, scale=0.2))))


#: name -> (a function of a numpy Generator giving an instance, whether it takes the flat
#: input (84,) rather than IN, or "out": an output map, the last layer)
EXAMPLES = {
    "Conv2d": (lambda rng: Conv2d(_t(rng, 3, 2, 3, 3, scale=0.5), _t(rng, 3), (2, 1), (1, 0)), False),
    "Linear": (lambda rng: Linear(_t(rng, 5, 84, scale=0.2), _t(rng, 5)), True),
    "ReLU": (lambda rng: ReLU(), False),
    "Flatten": (lambda rng: Flatten(), False),
    "AvgPool2d": (lambda rng: AvgPool2d((2, 3), (1, 2), (1, 1)), False),
    "MaxPool2d": (lambda rng: MaxPool2d((2, 2), (2, 1), (0, 0)), False),
    "BatchNorm2d": (lambda rng: _bn(rng, 2, 3), False),
    "BatchNorm1d": (lambda rng: _bn(rng, 84, 1), True),
    "Clamp": (lambda rng: Clamp(-0.3, 0.4), False),
    "Clamp(lo)": (lambda rng: Clamp(-0.2, math.inf), True),
    "Clamp(hi)": (lambda rng: Clamp(-math.inf, 0.1), False),
    "Residual": (_residual_conv, False),
    "Residual(linear)": (_residual_linear, True),
    "Residual(projection)": (lambda rng: Residual(
        (Conv2d(_t(rng, 3, 2, 3, 3, scale=0.4), _t(rng, 3), (2, 1), (1, 1)), ReLU(),
         Conv2d(_t(rng, 3, 3, 3, 3, scale=0.4), _t(rng, 3), (1, 1), (1, 1))),
        (Conv2d(_t(rng, 3, 2, 1, 1, scale=0.5), _t(rng, 3), (2, 1), (0, 0)), _bn(rng, 3, 3))), False),
    "Residual(affine)": (lambda rng: Residual((Linear(_t(rng, 84, 84, scale=0.1), _t(rng, 84)),)), True),
    "Tanh": (lambda rng: Tanh(), "out"),
    "Tanh(scaled)": (lambda rng: Tanh(-0.7, 0.2), "out"),
    "Sigmoid": (lambda rng: Sigmoid(), "out"),
    "Atan": (lambda rng: Atan(2.0, 0.1), "out"),
    "Concat": (lambda rng: Concat((Conv2d(_t(rng, 3, 2, 3, 3, scale=0.4), _t(rng, 3), (1, 1), (1, 1)), ReLU(),
                                   Conv2d(_t(rng, 1, 3, 1, 1), _t(rng, 1), (1, 1), (0, 0)))), False),
    "Concat(body first)": (lambda rng: Concat((Linear(_t(rng, 5, 84, scale=0.2), _t(rng, 5)), ReLU()), first="body"), True),
    "Tanh(inside)": (lambda rng: Tanh(0.8, 0.1), False),
    "Sigmoid(inside)": (lambda rng: Sigmoid(), True),
    "Atan(inside)": (lambda rng: Atan(), False),
}


def _shape(flat):
    return (1,) if flat == "out" else (84,) if flat else IN


def _network(name, seed=0):
    """A signed input (a Conv in front), the example, and a Linear to one output."""
    rng = np.random.default_rng(seed)
    make, flat = EXAMPLES[name]
    layer = make(rng)
    front = Conv2d(_t(rng, 2, 2, 1, 1), _t(rng, 2, scale=0.3), (1, 1), (0, 0))
    if flat == "out":
        return network_from_layers([front, Flatten(), Linear(_t(rng, 4, 84, scale=0.3), _t(rng, 4)), ReLU(),
                                    Linear(_t(rng, 1, 4, scale=2.0), _t(rng, 1)), layer], IN, name), layer
    shape = layer.out_shape((84,) if flat else IN)
    body = [front, Flatten(), layer] if flat else [front, layer]
    n = int(np.prod(shape))
    tail = ([] if len(shape) == 1 else [Flatten()]) + [Linear(_t(rng, 4, n, scale=0.3), _t(rng, 4)), ReLU(),
                                                       Linear(_t(rng, 1, 4), _t(rng, 1))]
    return network_from_layers(body + tail, IN, name), layer


def _inputs(seed, n=5):
    return torch.tensor(np.random.default_rng(seed).uniform(size=(n,) + IN))


def test_every_kind_has_an_example():
    rng = np.random.default_rng(0)
    assert {type(make(rng)) for make, _ in EXAMPLES.values()} == set(layers.KINDS)


def test_the_registry_finds_every_kind_by_its_readers():
    for kind in layers.KINDS:
        assert layers.kind_named(kind.kind()) is kind
        for op in kind.onnx_ops:
            assert layers.onnx_kind(op) is kind
        for fn in kind.torch_calls:
            assert layers.call_kind(fn) is kind
    assert layers.module_kind(torch.nn.Conv2d(1, 1, 1)) is Conv2d
    assert layers.module_kind(torch.nn.Tanh()) is Tanh and layers.module_kind(torch.nn.ReLU6()) is Clamp
    assert layers.module_kind(torch.nn.GELU()) is None
    assert layers.dropped(torch.nn.Dropout()) and not layers.dropped(torch.nn.ReLU())


@pytest.mark.parametrize("kind", list(EXAMPLES))
def test_torch_module_lowering_and_forward_agree(kind):
    net, layer = _network(kind)
    x = _inputs(1)
    y = net.forward(x)
    body = torch.nn.Sequential(*[lay.torch_module(torch.device("cpu"), torch.float64) for lay in net.layers])
    with torch.no_grad():
        assert torch.allclose(body(x).reshape(-1), y, rtol=1e-12, atol=1e-12)
        pre, maps = split_output(net)
        assert torch.allclose(apply_maps(maps, compile_network(pre).forward(x)), y, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", list(EXAMPLES))
def test_bounds_hold_on_dense_samples(kind):
    net, _ = _network(kind)
    clear, cond = _inputs(2, 3).numpy(), _inputs(3, 3).numpy()
    fam = make_family(clear, cond, "c")
    s = np.linspace(0.0, 1.0, 41)
    with torch.no_grad():
        f = net.forward(fam.images(np.tile(s, (3, 1)))).numpy().reshape(3, -1)
    for method in ("forward", "crown"):
        pb = bound_family(net, fam, 2, method)
        piece = np.minimum((s * 2).astype(int), 1)
        assert np.all(pb.lo[:, piece] <= f) and np.all(f <= pb.hi[:, piece]), (kind, method)


@pytest.mark.parametrize("kind", list(EXAMPLES))
def test_simplification_rules_bound_the_layer(kind):
    make, flat = EXAMPLES[kind]
    layer = make(np.random.default_rng(4))
    shape = _shape(flat)
    x = torch.tensor(np.random.default_rng(5).uniform(-1, 1, size=(6,) + shape))
    h = x.abs().amax(dim=0, keepdim=True)
    assert torch.all(layer.forward(x).abs() <= layer.magnitude(h) + 1e-12)
    e = torch.tensor(np.random.default_rng(6).uniform(0, 1e-3, size=(1,) + shape))
    # |f(x + d) - f(x)| <= abs_apply(e) for every |d| <= e
    d = e * torch.tensor(np.random.default_rng(7).uniform(-1, 1, size=(6,) + shape))
    assert torch.all((layer.forward(x + d) - layer.forward(x)).abs() <= layer.abs_apply(e) + 1e-12)


@pytest.mark.parametrize("kind", list(EXAMPLES))
def test_fingerprint_follows_the_tensors(kind):
    net, layer = _network(kind)
    again, _ = _network(kind)
    assert net.fingerprint() == again.fingerprint()
    assert net.to(dtype=torch.float32).to(dtype=torch.float64).layers[2].signature() == net.layers[2].signature()
    if layer.tensor_fields:
        i = list(net.layers).index(next(lay for lay in net.layers if type(lay) is type(layer) and lay.tensors()))
        moved = net.layers[i].tensors()[0].clone()
        moved.view(-1)[0] += 1.0
        other = list(net.layers)
        other[i] = type(layer)(**{**{f: getattr(net.layers[i], f) for f in net.layers[i].__dataclass_fields__},
                                  layer.tensor_fields[0]: moved})
        assert network_from_layers(other, IN).fingerprint() != net.fingerprint()


@pytest.mark.parametrize("kind", list(EXAMPLES))
def test_exported_graph_is_within_its_error_bound(kind):
    pytest.importorskip("onnx")
    if ort is None:
        pytest.skip("onnxruntime is not installed")
    from sensopt.export.piece import evaluation_error, onnx_model

    net, _ = _network(kind)
    clear, cond = _inputs(8, 1).numpy()[0], _inputs(9, 1).numpy()[0]
    model = onnx_model(net, clear, cond - clear, 0.25, 0.75)
    widening = evaluation_error(net, clear, cond - clear, 0.25, 0.75)
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    s = np.linspace(0.25, 0.75, 9).astype(np.float32)
    got = np.array([sess.run(None, {"X": np.array([[v]], dtype=np.float32)})[0][0, 0] for v in s])
    x = torch.tensor(clear)[None] + torch.tensor(s.astype(np.float64))[:, None, None, None] * torch.tensor(cond - clear)
    with torch.no_grad():
        want = net.forward(x).numpy()
    assert np.all(np.abs(got - want) <= widening), (kind, np.abs(got - want).max(), widening)


def test_a_missing_hook_is_refused_by_name():
    class Odd(layers.Layer):
        pass

    with pytest.raises(NetworkError, match="layer kind Odd has no bound lowering"):
        Odd().lower((1, 1, 1), (1, 1, 1), False, torch.device("cpu"), torch.float64)


def test_no_module_outside_the_layers_package_tests_for_a_kind():
    """Every stage asks the record; only ReLU, the one activation the engine relaxes, is
    named outside its module (compile, simplify and the auto_LiRPA back end split blocks
    at it)."""
    kinds = {k.kind() for k in layers.READ} - {"ReLU"}
    found = []
    for path in sorted((ROOT / "sensopt").rglob("*.py")):
        if (ROOT / "sensopt" / "network" / "layers") in path.parents:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "isinstance":
                names = {n.id for n in ast.walk(node.args[1]) if isinstance(n, ast.Name)}
                names |= {n.attr for n in ast.walk(node.args[1]) if isinstance(n, ast.Attribute)}
                if names & kinds:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not found, found


# ------------------------------------------------------------------ BatchNorm, unfolded


def _stats(*bns):
    gen = torch.Generator().manual_seed(3)
    for bn in bns:
        n = bn.num_features
        bn.running_mean.copy_(torch.randn(n, generator=gen))
        bn.running_var.copy_(torch.rand(n, generator=gen) * 2 + 0.1)
        bn.weight.data.copy_(torch.randn(n, generator=gen))
        bn.bias.data.copy_(torch.randn(n, generator=gen))


def _pool_net():
    """A BatchNorm first (nothing to fold into), one after a pool, one after a ReLU, one
    after a Conv (folded) and a BatchNorm1d after a ReLU."""
    torch.manual_seed(0)
    m = torch.nn.Sequential(torch.nn.BatchNorm2d(2), torch.nn.Conv2d(2, 3, 3, padding=1),
                            torch.nn.BatchNorm2d(3), torch.nn.ReLU(), torch.nn.MaxPool2d(2),
                            torch.nn.BatchNorm2d(3), torch.nn.Conv2d(3, 4, 2), torch.nn.ReLU(),
                            torch.nn.BatchNorm2d(4), torch.nn.Flatten(), torch.nn.Linear(4 * 2 * 2, 5),
                            torch.nn.ReLU(), torch.nn.BatchNorm1d(5), torch.nn.Linear(5, 1))
    _stats(*[b for b in m if isinstance(b, torch.nn.modules.batchnorm._BatchNorm)])
    return m.eval().double()


def test_the_module_walker_keeps_a_batchnorm_it_cannot_fold():
    m = _pool_net()
    net = from_module(m, IN)
    kinds = [type(layer).__name__ for layer in net.layers]
    assert kinds == ["BatchNorm", "Conv2d", "ReLU", "MaxPool2d", "BatchNorm", "Conv2d", "ReLU", "BatchNorm",
                     "Flatten", "Linear", "ReLU", "BatchNorm", "Linear"]  # the one after the first Conv folded
    assert [layer.label for layer in net.layers if isinstance(layer, BatchNorm)] == [
        "BatchNorm2d at 0", "BatchNorm2d at 5", "BatchNorm2d at 8", "BatchNorm1d at 12"]
    x = _inputs(10, 7)
    with torch.no_grad():
        assert torch.allclose(net.forward(x), m(x).reshape(-1), rtol=1e-12, atol=1e-12)
    assert "BatchNorm2d BatchNorm2d" not in net.describe() and net.describe().startswith("BatchNorm2d Conv2d")
    # a cluster's work unit carries it as plain data, bit for bit
    from sensopt.certification.cluster import network_from_plain, plain_network

    assert network_from_plain(plain_network(net)).fingerprint() == net.fingerprint()


def test_a_traced_and_an_onnx_batchnorm_after_a_pool_stays_a_layer(tmp_path):
    pytest.importorskip("onnx")

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(2, 3, 3)
            self.bn = torch.nn.BatchNorm2d(3)
            self.fc = torch.nn.Linear(3 * 2 * 2, 1)

        def forward(self, x):
            x = torch.nn.functional.max_pool2d(torch.relu(self.conv(x)), 2)
            return self.fc(self.bn(x).flatten(1)).squeeze(1)

    torch.manual_seed(1)
    m = Net()
    _stats(m.bn)
    m.eval()
    traced = from_traced(m, IN)
    assert [type(layer).__name__ for layer in traced.layers] == ["Conv2d", "ReLU", "MaxPool2d", "BatchNorm",
                                                                 "Flatten", "Linear"]
    path = tmp_path / "bn.onnx"
    torch.onnx.export(m, torch.zeros(1, *IN), str(path), dynamo=False)
    read = read_onnx(path)
    assert [type(layer).__name__ for layer in read.layers] == [type(layer).__name__ for layer in traced.layers]
    x = _inputs(11, 7)
    with torch.no_grad():
        want = m.double()(x)
    assert torch.allclose(traced.forward(x), want, rtol=1e-10, atol=1e-10)
    assert torch.allclose(read.forward(x), want, rtol=1e-5, atol=1e-5)  # the file holds float32 constants


def test_a_network_with_unfolded_batchnorms_is_bounded_soundly():
    net = from_module(_pool_net(), IN)
    clear, cond = _inputs(12, 3).numpy(), _inputs(13, 3).numpy()
    fam = make_family(clear, cond, "c")
    s = np.linspace(0.0, 1.0, 61)
    with torch.no_grad():
        f = net.forward(fam.images(np.tile(s, (3, 1)))).numpy().reshape(3, -1)
    piece = np.minimum((s * 4).astype(int), 3)
    for method in ("forward", "fast", "crown", "alpha"):
        pb = bound_family(net, fam, 4, method)
        assert np.all(pb.lo[:, piece] <= f) and np.all(f <= pb.hi[:, piece]), method


def test_batchnorm_refusals_name_it():
    # a BatchNorm1d on a (C, H, W) map: nothing to fold into, and not its shape
    with pytest.raises(NetworkError, match=r"module does not fit input \(1, 4, 4\): BatchNorm1d at 1 gets a "
                                           r"per-sample shape \(2, 4, 4\)"):
        from_module(torch.nn.Sequential(torch.nn.Conv2d(1, 2, 1), torch.nn.BatchNorm1d(2)), (1, 4, 4))
    with pytest.raises(NetworkError, match="BatchNorm2d at 2 has 3 features, its input has 2"):
        from_module(torch.nn.Sequential(torch.nn.Conv2d(1, 2, 1), torch.nn.ReLU(), torch.nn.BatchNorm2d(3)),
                    (1, 4, 4))
    bad = torch.nn.BatchNorm2d(2).eval()
    bad.running_var.fill_(-1.0)
    with pytest.raises(NetworkError, match="BatchNorm2d at 0: running_var \\+ eps is not positive"):
        from_module(torch.nn.Sequential(bad, torch.nn.Conv2d(2, 1, 1)), (2, 4, 4))


def test_auto_lirpa_bounds_a_network_with_unfolded_batchnorms():
    """The back end takes the kind's torch module (a grouped 1x1 Conv, a diagonal Linear)."""
    from sensopt.bounds.auto_lirpa import version

    if version() is None:
        pytest.skip("auto_LiRPA (optional) is not installed")
    torch.manual_seed(2)
    m = torch.nn.Sequential(torch.nn.BatchNorm2d(2), torch.nn.Conv2d(2, 3, 3), torch.nn.ReLU(),
                            torch.nn.BatchNorm2d(3), torch.nn.Flatten(), torch.nn.Linear(3 * 4 * 5, 4),
                            torch.nn.ReLU(), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 1))
    _stats(m[0], m[3], m[7])
    net = from_module(m.eval(), IN)
    assert sum(isinstance(layer, BatchNorm) for layer in net.layers) == 3
    fam = make_family(_inputs(14, 2).numpy(), _inputs(15, 2).numpy(), "c")
    s = np.linspace(0.0, 1.0, 21)
    with torch.no_grad():
        f = net.forward(fam.images(np.tile(s, (2, 1)))).numpy().reshape(2, -1)
    theirs = bound_family(net, fam, 1, "auto_lirpa_crown")
    ours = bound_family(net, fam, 1, "crown")
    for pb in (theirs, ours):
        assert np.all(pb.lo <= f.min(axis=1, keepdims=True)) and np.all(f.max(axis=1, keepdims=True) <= pb.hi)


def test_a_batchnorm_whose_shift_overflows_is_refused():
    bn = torch.nn.BatchNorm2d(1).eval().double()
    bn.running_mean.fill_(1e300)
    bn.weight.data.fill_(1e10)
    with pytest.raises(NetworkError, match=r"BatchNorm2d at 0: its shift \(bias - running_mean \* scale\) overflows"):
        from_module(torch.nn.Sequential(bn, torch.nn.Conv2d(1, 1, 1)), (1, 4, 4))
