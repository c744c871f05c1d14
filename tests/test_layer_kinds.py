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
from pathlib import Path

import numpy as np
import pytest
import torch

from sensopt.bounds import bound_family
from sensopt.bounds.compiled import compile_network
from sensopt.family import make_family
from sensopt.network import layers
from sensopt.network import (AvgPool2d, Conv2d, Flatten, Linear, MaxPool2d, NetworkError, ReLU,
                             network_from_layers)

ROOT = Path(__file__).resolve().parents[1]
IN = (2, 6, 7)


def _t(rng, *shape, scale=1.0):
    return torch.tensor(rng.normal(size=shape) * scale)


#: kind -> a function of a numpy Generator giving an instance for an input of shape IN
EXAMPLES = {
    Conv2d: lambda rng: Conv2d(_t(rng, 3, 2, 3, 3, scale=0.5), _t(rng, 3), (2, 1), (1, 0)),
    Linear: lambda rng: Linear(_t(rng, 5, 84, scale=0.2), _t(rng, 5)),
    ReLU: lambda rng: ReLU(),
    Flatten: lambda rng: Flatten(),
    AvgPool2d: lambda rng: AvgPool2d((2, 3), (1, 2), (1, 1)),
    MaxPool2d: lambda rng: MaxPool2d((2, 2), (2, 1), (0, 0)),
}


def _network(kind, seed=0):
    """A signed input (a Conv in front), the example, and a Linear to one output."""
    rng = np.random.default_rng(seed)
    layer = EXAMPLES[kind](rng)
    front = Conv2d(_t(rng, 2, 2, 1, 1), _t(rng, 2, scale=0.3), (1, 1), (0, 0))
    shape = layer.out_shape(IN) if not isinstance(layer, Linear) else layer.out_shape((84,))
    body = [front, Flatten(), layer] if isinstance(layer, Linear) else [front, layer]
    n = int(np.prod(shape))
    tail = ([] if len(shape) == 1 else [Flatten()]) + [Linear(_t(rng, 4, n, scale=0.3), _t(rng, 4)), ReLU(),
                                                       Linear(_t(rng, 1, 4), _t(rng, 1))]
    return network_from_layers(body + tail, IN, kind.kind()), layer


def _inputs(seed, n=5):
    return torch.tensor(np.random.default_rng(seed).uniform(size=(n,) + IN))


def test_every_kind_has_an_example():
    assert set(EXAMPLES) == set(layers.KINDS)


def test_the_registry_finds_every_kind_by_its_readers():
    for kind in layers.KINDS:
        assert layers.kind_named(kind.kind()) is kind
        for op in kind.onnx_ops:
            assert layers.onnx_kind(op) is kind
        for fn in kind.torch_calls:
            assert layers.call_kind(fn) is kind
    assert layers.module_kind(torch.nn.Conv2d(1, 1, 1)) is Conv2d
    assert layers.module_kind(torch.nn.Tanh()) is None
    assert layers.dropped(torch.nn.Dropout()) and not layers.dropped(torch.nn.ReLU())


@pytest.mark.parametrize("kind", list(EXAMPLES), ids=lambda k: k.kind())
def test_torch_module_lowering_and_forward_agree(kind):
    net, layer = _network(kind)
    x = _inputs(1)
    y = net.forward(x)
    body = torch.nn.Sequential(*[lay.torch_module(torch.device("cpu"), torch.float64) for lay in net.layers])
    with torch.no_grad():
        assert torch.allclose(body(x).reshape(-1), y, rtol=1e-12, atol=1e-12)
        assert torch.allclose(compile_network(net).forward(x), y, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", list(EXAMPLES), ids=lambda k: k.kind())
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


@pytest.mark.parametrize("kind", list(EXAMPLES), ids=lambda k: k.kind())
def test_simplification_rules_bound_the_layer(kind):
    layer = EXAMPLES[kind](np.random.default_rng(4))
    shape = (84,) if isinstance(layer, Linear) else IN
    x = torch.tensor(np.random.default_rng(5).uniform(-1, 1, size=(6,) + shape))
    h = x.abs().amax(dim=0, keepdim=True)
    assert torch.all(layer.forward(x).abs() <= layer.magnitude(h) + 1e-12)
    e = torch.tensor(np.random.default_rng(6).uniform(0, 1e-3, size=(1,) + shape))
    # |f(x + d) - f(x)| <= abs_apply(e) for every |d| <= e
    d = e * torch.tensor(np.random.default_rng(7).uniform(-1, 1, size=(6,) + shape))
    assert torch.all((layer.forward(x + d) - layer.forward(x)).abs() <= layer.abs_apply(e) + 1e-12)


@pytest.mark.parametrize("kind", list(EXAMPLES), ids=lambda k: k.kind())
def test_fingerprint_follows_the_tensors(kind):
    net, layer = _network(kind)
    again, _ = _network(kind)
    assert net.fingerprint() == again.fingerprint()
    assert net.to(dtype=torch.float32).to(dtype=torch.float64).layers[2].signature() == net.layers[2].signature()
    if layer.tensor_fields:
        i = list(net.layers).index(next(lay for lay in net.layers if type(lay) is kind and lay.tensors()))
        moved = net.layers[i].tensors()[0].clone()
        moved.view(-1)[0] += 1.0
        other = list(net.layers)
        other[i] = type(layer)(**{**{f: getattr(net.layers[i], f) for f in net.layers[i].__dataclass_fields__},
                                  layer.tensor_fields[0]: moved})
        assert network_from_layers(other, IN).fingerprint() != net.fingerprint()


@pytest.mark.parametrize("kind", list(EXAMPLES), ids=lambda k: k.kind())
def test_exported_graph_is_within_its_error_bound(kind):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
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
