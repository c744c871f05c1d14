"""Networks people drive with: output maps (tanh, sigmoid, atan), the clamp, identity-skip
residual blocks, ONNX from torch 2.13's default exporter (weights in ``model.onnx.data``).

Soundness is a property over random small networks and random segments (hypothesis): no
sampled input leaves any bound method's box or linear forms. The end-to-end test is the
issue's: a PilotNet-style network with one residual block and a tanh output, exported by
``torch.onnx.export`` with its defaults, certified and exported by the command line.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch import nn

from sensopt import cli
from sensopt.bounds import bound_family
from sensopt.bounds.exact import line_restriction
from sensopt.bounds.output_map import split_output
from sensopt.family import make_family
from sensopt.network import NetworkError, from_traced, network_from_layers
from sensopt.network.layers import Atan, Clamp, Concat, Conv2d, Flatten, Linear, ReLU, Residual, Sigmoid, Tanh

from helpers import SmallPilotNet

IN = (1, 4, 5)
METHODS = ("forward", "fast", "crown", "alpha")


def _t(rng, *shape, scale=1.0):
    return torch.tensor(rng.normal(size=shape) * scale)


def _random_network(seed: int, residual: str, clamp: bool, out: str, inner: str = "relu"):
    """conv -> [relu] -> [residual] -> [clamp] -> flatten -> linear -> inner -> linear -> [map]."""
    rng = np.random.default_rng(seed)
    conv = lambda c_in, c_out: Conv2d(_t(rng, c_out, c_in, 3, 3, scale=0.6), _t(rng, c_out, scale=0.3),  # noqa: E731
                                      (1, 1), (1, 1))
    layers = [conv(1, 2)]
    if residual == "after relu":
        layers += [ReLU(), Residual((conv(2, 2), ReLU(), conv(2, 2)))]
    elif residual == "signed":
        layers += [Residual((conv(2, 3), ReLU(), conv(3, 2)))]
    elif residual == "relu first":  # x + W relu(x): the body's first stage is empty
        layers += [Residual((ReLU(), conv(2, 2)))]
    elif residual == "projection":  # P(x) + F(x), P a 1x1 convolution
        proj = Conv2d(_t(rng, 2, 2, 1, 1, scale=0.7), _t(rng, 2, scale=0.3), (1, 1), (0, 0))
        layers += [ReLU(), Residual((conv(2, 3), ReLU(), conv(3, 2)), (proj,))]
    elif residual == "concat":  # a dense connection cat(x, F(x)), then back to 2 channels
        layers += [ReLU(), Concat((conv(2, 2), ReLU())), conv(4, 2)]
    if clamp:
        layers += [Clamp(-0.4, 0.5)]
    act = {"relu": ReLU(), "tanh": Tanh(), "sigmoid": Sigmoid(2.0, -1.0), "atan": Atan()}[inner]
    layers += [Flatten(), Linear(_t(rng, 6, 40, scale=0.4), _t(rng, 6)), act, Linear(_t(rng, 1, 6), _t(rng, 1))]
    maps = {"none": [], "tanh": [Tanh()], "sigmoid": [Sigmoid(1.5, -0.2)], "atan": [Atan(-2.0, 0.3)],
            "tanh scaled": [Tanh(0.5)]}[out]
    return network_from_layers(layers + maps, IN, "random")


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), residual=st.sampled_from(["none", "after relu", "signed", "relu first", "projection", "concat"]),
       clamp=st.booleans(), out=st.sampled_from(["none", "tanh", "sigmoid", "atan", "tanh scaled"]),
       inner=st.sampled_from(["relu", "tanh", "sigmoid", "atan"]), method=st.sampled_from(METHODS),
       pieces=st.integers(1, 3))
def test_bounds_hold_on_samples_of_random_networks(seed, residual, clamp, out, inner, method, pieces):
    net = _random_network(seed, residual, clamp, out, inner)
    rng = np.random.default_rng(seed + 1)
    clear, cond = rng.uniform(size=(2,) + IN), rng.uniform(size=(2,) + IN)
    fam = make_family(clear, cond, "c")
    pb = bound_family(net, fam, pieces, method)
    s = np.sort(np.concatenate([rng.uniform(size=40), np.linspace(0, 1, pieces + 1)]))
    with torch.no_grad():
        f = net.forward(fam.images(np.tile(s, (2, 1)))).numpy().reshape(2, -1)
    for p in range(2):
        for i in range(pieces):
            on = (s >= pb.a[p, i]) & (s <= pb.b[p, i])
            v, sv = f[p, on], s[on]
            assert np.all(pb.lo[p, i] <= v) and np.all(v <= pb.hi[p, i])
            assert np.all(pb.lin_lo[p, i, 0] * sv + pb.lin_lo[p, i, 1] <= v)
            assert np.all(v <= pb.lin_hi[p, i, 0] * sv + pb.lin_hi[p, i, 1])


def test_an_output_map_is_carried_exactly_at_the_ends_of_the_box():
    """g is increasing: the box through it is g of the box before it (to rounding), and the
    bound is never wider than the map's own range."""
    net = _random_network(3, "after relu", True, "tanh")
    pre, maps = split_output(net)
    rng = np.random.default_rng(0)
    fam = make_family(rng.uniform(size=(2,) + IN), rng.uniform(size=(2,) + IN), "c")
    z, y = bound_family(pre, fam, 4, "crown"), bound_family(net, fam, 4, "crown")
    assert np.allclose(y.lo, np.tanh(z.lo), atol=1e-12) and np.allclose(y.hi, np.tanh(z.hi), atol=1e-12)
    assert np.all(y.lo >= -1 - 1e-12) and np.all(y.hi <= 1 + 1e-12)
    assert np.allclose(y.f0, np.tanh(z.f0), atol=1e-14)


def test_a_residual_after_a_relu_carries_its_input_exactly():
    """After a ReLU the carried copy is stable: the residual network's bounds are those of
    the same function written without the skip (the body's last layer + identity)."""
    rng = np.random.default_rng(5)
    c1 = Conv2d(_t(rng, 2, 1, 3, 3), _t(rng, 2), (1, 1), (1, 1))
    r1 = Conv2d(_t(rng, 2, 2, 3, 3, scale=0.5), _t(rng, 2), (1, 1), (1, 1))
    r2 = Conv2d(_t(rng, 2, 2, 3, 3, scale=0.5), _t(rng, 2), (1, 1), (1, 1))
    tail = [Flatten(), Linear(_t(rng, 1, 40), _t(rng, 1))]
    net = network_from_layers([c1, ReLU(), Residual((r1, ReLU(), r2))] + tail, IN)
    fam = make_family(rng.uniform(size=(3,) + IN), rng.uniform(size=(3,) + IN), "c")
    pb = bound_family(net, fam, 8, "crown")
    lr = line_restriction(net, fam)  # exact: the residual is piecewise linear too
    lo, hi = lr.extremes(pb.a, pb.b)
    assert np.all(pb.lo <= lo + 1e-12) and np.all(hi <= pb.hi + 1e-12)
    s = np.linspace(0, 1, 33)
    with torch.no_grad():
        f = net.forward(fam.images(np.tile(s, (3, 1)))).numpy().reshape(3, -1)
    assert np.allclose(lr.evaluate(np.tile(s, (3, 1))), f, atol=1e-10)


def test_refusals_name_the_layer():
    rng = np.random.default_rng(0)
    lin = Linear(_t(rng, 1, 20), _t(rng, 1))
    with pytest.raises(NetworkError, match="Tanh inside a residual body is not supported"):
        Residual((Linear(_t(rng, 20, 20), _t(rng, 20)), Tanh()))
    with pytest.raises(NetworkError, match="not to its input's \\(an identity skip\\)"):
        network_from_layers([Flatten(), Residual((Linear(_t(rng, 3, 20), _t(rng, 3)),)), lin], IN)
    with pytest.raises(NetworkError, match="Clamp needs lo < hi"):
        Clamp(1.0, -1.0)
    with pytest.raises(NetworkError, match="scale must be finite and nonzero"):
        Tanh(0.0)
    net = network_from_layers([Flatten(), lin, Sigmoid()], IN)
    fam = make_family(np.zeros((1,) + IN), np.ones((1,) + IN), "c")
    with pytest.raises(NetworkError, match="piecewise-linear networks; this one ends in Sigmoid"):
        line_restriction(net, fam)
    inside = network_from_layers([Flatten(), Linear(_t(rng, 3, 20), _t(rng, 3)), Tanh(), Linear(_t(rng, 1, 3), _t(rng, 1))], IN)
    with pytest.raises(NetworkError, match="this one has Tanh inside"):
        line_restriction(inside, fam)


# -- the torch readers: tanh, 2 atan, clamp, relu6, residuals -------------------------------------

class Skips(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1, self.c2 = nn.Conv2d(1, 2, 3, padding=1), nn.Conv2d(2, 2, 3, padding=1)
        self.c3, self.bn = nn.Conv2d(2, 2, 3, padding=1), nn.BatchNorm2d(2)
        self.fc = nn.Linear(40, 1)

    def forward(self, x):
        x = torch.relu(self.c1(x))
        x = x + self.c3(torch.relu(self.bn(self.c2(x))))  # the BatchNorm folds inside the body
        y = torch.clamp(x, max=0.8)
        y = y + nn.functional.relu6(y)  # a second skip, of a clamp
        return 2.0 * torch.atan(self.fc(y.flatten(1))).squeeze(1)


def test_traced_skips_clamps_and_an_atan_output_compute_the_module():
    torch.manual_seed(0)
    module = Skips().eval()
    with torch.no_grad():
        module.bn.running_mean.uniform_(-0.2, 0.2)
        module.bn.running_var.uniform_(0.5, 2.0)
    net = from_traced(module, IN)
    kinds = [layer.kind() for layer in net.layers]
    assert kinds.count("Residual") == 2 and kinds[-1] == "Atan" and net.layers[-1].scale == 2.0
    x = torch.rand(4, *IN)
    with torch.no_grad():
        assert torch.allclose(net.forward(x.double()), module(x).double(), atol=1e-6)


# -- end to end: torch 2.13's default exporter, certify, export ------------------------------------

class ResidualPilotNet(SmallPilotNet):
    """SmallPilotNet with one residual block after its fourth convolution and a tanh output."""

    def __init__(self):
        super().__init__()
        c = self.channels[3]
        self.r1, self.r2 = nn.Conv2d(c, c, 3, padding=1), nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x):
        x = x / 127.5 - 1.0
        for k, conv in enumerate(self.convs):
            x = torch.relu(conv(x))
            if k == 3:
                x = torch.relu(x + self.r2(torch.relu(self.r1(x))))
        x = x.view(x.size(0), -1)
        for fc in self.fcs:
            x = torch.relu(fc(x))
        return torch.tanh(self.out(x))


def _residual_pilot():
    torch.manual_seed(4)
    return ResidualPilotNet().eval()


#: the modules the tests export: name -> (this module's factory, input shape, dynamo)
EXPORTS = {"pilot": ("_residual_pilot", ResidualPilotNet.input_shape, True),
           "normed-dynamo": ("_normed", IN, True), "normed-legacy": ("_normed", IN, False),
           "dense": ("_dense", IN, False), "shortcut": ("_shortcut", IN, False),
           "shortcut-first": ("_shortcut_first", IN, True)}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Every module of EXPORTS written by torch.onnx.export in one process of its own (name ->
    path; None without onnxscript): an export of these modules changes torch.onnx's global
    state in the process, and auto_LiRPA's own ONNX tracing (tests/test_export.py) then trips
    on it (an onnx::Mod it does not take)."""
    import importlib.util
    import subprocess
    import sys
    from pathlib import Path

    if importlib.util.find_spec("onnx") is None:
        return None
    here, root = Path(__file__).resolve().parent, tmp_path_factory.mktemp("exported")
    dynamo = importlib.util.find_spec("onnxscript") is not None  # found, not imported (as above)
    todo = {name: spec for name, spec in EXPORTS.items() if dynamo or not spec[2]}
    paths = {name: root / f"{name}.onnx" for name in todo}
    lines = [f"import sys, warnings, torch; sys.path.insert(0, {str(here)!r}); warnings.simplefilter('ignore')",
             "import test_activations as T"]
    for name, (factory, shape, dyn) in todo.items():
        lines.append(f"torch.onnx.export(T.{factory}(), (torch.rand(1, *{tuple(shape)!r}),), "
                     f"{str(paths[name])!r}, dynamo={dyn})")
    done = subprocess.run([sys.executable, "-c", "\n".join(lines)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return {name: paths.get(name) for name in EXPORTS}


def _export_of(exported, name):
    if exported is None:
        pytest.skip("onnx is not installed")
    if exported[name] is None:
        pytest.skip("torch.onnx.export's default exporter needs onnxscript")
    return exported[name]


def test_a_residual_pilotnet_with_a_tanh_output_from_the_default_exporter_certifies_and_exports(exported, tmp_path,
                                                                                                  capsys):
    model = _export_of(exported, "pilot")
    pytest.importorskip("onnxruntime")
    from sensopt.captures import captures_from_arrays, write_captures

    module = _residual_pilot()
    rng = np.random.default_rng(3)
    clear = rng.uniform(size=(3, *module.input_shape))
    caps = tmp_path / "caps.npz"
    write_captures(caps, captures_from_arrays(clear, {"fog": np.clip(0.6 * clear + 0.3, 0, 1)},
                                              station=np.arange(3) * 5.0))
    out = tmp_path / "r.json"
    rc = cli.main(["certify", "--model", str(model), "--captures", str(caps), "--pieces", "2",
                   "--no-refine", "--quiet", "--fail-on", "never", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    d = json.loads(out.read_text())
    assert d["provenance"]["inputs"]["model"]["fingerprint"] == from_traced(module, module.input_shape).fingerprint()
    fog = next(c for c in d["cases"] if c["condition"] == "fog")
    assert fog["verdict"] in ("certified", "violated", "inconclusive")
    to = tmp_path / "exported"
    rc = cli.main(["export", str(out), "--case", fog["name"] if "name" in fog else "fog", "--pose", "1",
                   "--piece", "1", "--to", str(to)])
    err = capsys.readouterr().err
    assert rc == 0, err
    graphs = sorted(to.glob("*.onnx"))
    assert graphs, list(to.iterdir())
    import onnxruntime as ort

    manifest = json.loads(sorted(to.glob("*.json"))[0].read_text())
    sess = ort.InferenceSession(str(graphs[0]), providers=["CPUExecutionProvider"])
    lo, hi = manifest["clamp"]
    for s in np.linspace(lo, hi, 5, dtype=np.float32):
        y = float(sess.run(None, {"X": np.array([[s]], dtype=np.float32)})[0][0, 0])
        assert -1.0 <= y <= 1.0 and math.isfinite(y)
    whole = tmp_path / "case"  # and the whole case, as a VNN-COMP benchmark
    rc = cli.main(["export", str(out), "--case", fog["name"] if "name" in fog else "fog", "--to", str(whole)])
    err = capsys.readouterr().err
    assert rc == 0, err
    rows = (whole / "instances.csv").read_text().strip().splitlines()
    assert len(rows) == 3 * 2  # every piece of every pose


class Normed(nn.Module):
    """BatchNorm after a bias-free Conv2d and after a bias-free Linear, a 2 atan output."""

    def __init__(self):
        super().__init__()
        self.c, self.bn = nn.Conv2d(1, 2, 3, bias=False), nn.BatchNorm2d(2)
        self.f, self.bn1 = nn.Linear(12, 4, bias=False), nn.BatchNorm1d(4)
        self.o = nn.Linear(4, 1)

    def forward(self, x):
        x = torch.relu(self.bn(self.c(x)))
        x = x.reshape(x.shape[0], -1)
        return 2 * torch.atan(self.o(torch.relu(self.bn1(self.f(x)))))


def _normed():
    torch.manual_seed(1)
    module = Normed().eval()
    with torch.no_grad():
        for bn in (module.bn, module.bn1):
            bn.running_mean.uniform_(-0.2, 0.2)
            bn.running_var.uniform_(0.5, 2.0)
    return module


@pytest.mark.parametrize("dynamo", [True, False])
def test_both_torch_exporters_batchnorm_and_gemm_variants_read_as_the_module(exported, dynamo):
    """torch 2.13's default exporter folds the BatchNorms and writes Gemm; the TorchScript one
    writes MatMul and BatchNormalization: both read as the module's function."""
    path = _export_of(exported, "normed-dynamo" if dynamo else "normed-legacy")
    from sensopt.network import read_onnx

    module = _normed()
    net = read_onnx(path)
    assert net.layers[-1].kind() == "Atan" and net.layers[-1].scale == 2.0
    x = torch.rand(5, *IN)
    with torch.no_grad():
        assert torch.allclose(net.forward(x.double()), module(x).double().reshape(-1), atol=1e-6)


class Shortcut(nn.Module):
    """A ResNet downsampling block: a strided body and a 1x1 strided projection with its
    BatchNorm, written shortcut first or body first."""

    def __init__(self, shortcut_first: bool):
        super().__init__()
        self.first = shortcut_first
        self.c0 = nn.Conv2d(1, 4, 3, padding=1)
        self.c1, self.b1 = nn.Conv2d(4, 6, 3, stride=2, padding=1), nn.BatchNorm2d(6)
        self.c2 = nn.Conv2d(6, 6, 3, padding=1)
        self.down, self.bd = nn.Conv2d(4, 6, 1, stride=2), nn.BatchNorm2d(6)
        self.fc = nn.Linear(6 * 2 * 3, 1)

    def forward(self, x):
        x = torch.relu(self.c0(x))
        if self.first:
            skip = self.bd(self.down(x))
            out = self.c2(torch.relu(self.b1(self.c1(x))))
        else:
            out = self.c2(torch.relu(self.b1(self.c1(x))))
            skip = self.bd(self.down(x))
        return torch.tanh(self.fc(torch.relu(out + skip).flatten(1)))


def _shortcut(first: bool = False):
    torch.manual_seed(6)
    module = Shortcut(first).eval()
    with torch.no_grad():
        for bn in (module.b1, module.bd):
            bn.running_mean.uniform_(-0.2, 0.2)
            bn.running_var.uniform_(0.5, 2.0)
    return module


def _shortcut_first():
    return _shortcut(True)


@pytest.mark.parametrize("first", [False, True])
@pytest.mark.parametrize("how", ["traced", "onnx"])
def test_a_projection_shortcut_reads_in_either_order_and_bounds_soundly(exported, how, first):
    module = _shortcut(first)
    if how == "traced":
        net = from_traced(module, IN)
    else:
        from sensopt.network import read_onnx

        net = read_onnx(_export_of(exported, "shortcut-first" if first else "shortcut"))
    block = next(layer for layer in net.layers if layer.kind() == "Residual")
    assert [layer.kind() for layer in block.skip] == ["Conv2d"]  # the BatchNorm folded into it
    x = torch.rand(4, *IN)
    with torch.no_grad():
        assert torch.allclose(net.forward(x.double()), module(x).double().reshape(-1), atol=1e-6)
    rng = np.random.default_rng(2)
    fam = make_family(rng.uniform(size=(2,) + IN), rng.uniform(size=(2,) + IN), "c")
    s = np.linspace(0, 1, 41)
    with torch.no_grad():
        f = net.forward(fam.images(np.tile(s, (2, 1)))).numpy().reshape(2, -1)
    for method in METHODS:
        pb = bound_family(net, fam, 2, method)
        piece = np.minimum((s * 2).astype(int), 1)
        assert np.all(pb.lo[:, piece] <= f) and np.all(f <= pb.hi[:, piece]), method


class Dense(nn.Module):
    """A dense connection cat(x, f(x)) and a cat(f(x), x), then a tanh output."""

    def __init__(self):
        super().__init__()
        self.c1, self.c2, self.c3 = nn.Conv2d(1, 2, 3, padding=1), nn.Conv2d(2, 2, 3, padding=1), nn.Conv2d(4, 1, 1)
        self.fc = nn.Linear(2 * 20, 1)

    def forward(self, x):
        x = torch.relu(self.c1(x))
        x = torch.cat([x, torch.relu(self.c2(x))], 1)
        x = torch.relu(self.c3(x))
        x = torch.cat([torch.relu(x), x], 1)
        return torch.tanh(self.fc(x.flatten(1)))


def _dense():
    torch.manual_seed(3)
    return Dense().eval()


@pytest.mark.parametrize("how", ["traced", "onnx"])
def test_dense_connections_read_as_concat_records(exported, how):
    module = _dense()
    if how == "traced":
        net = from_traced(module, IN)
    else:
        from sensopt.network import read_onnx

        net = read_onnx(_export_of(exported, "dense"))
    cats = [layer for layer in net.layers if layer.kind() == "Concat"]
    assert [c.first for c in cats] == ["skip", "body"]
    x = torch.rand(4, *IN)
    with torch.no_grad():
        assert torch.allclose(net.forward(x.double()), module(x).double().reshape(-1), atol=1e-6)


@pytest.mark.parametrize("kind", ["residual", "clamp", "tanh inside"])
def test_the_auto_lirpa_back_end_refuses_what_its_chain_walk_does_not_take_in_one_line(kind):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pytest.importorskip("auto_LiRPA", reason="auto_LiRPA (optional) is not installed")
    from sensopt.bounds.auto_lirpa import AutoLirpaError

    net = _random_network(1, "after relu" if kind == "residual" else "none", kind == "clamp", "tanh",
                          "tanh" if kind == "tanh inside" else "relu")
    rng = np.random.default_rng(0)
    fam = make_family(rng.uniform(size=(1,) + IN), rng.uniform(size=(1,) + IN), "c")
    name = {"residual": "Residual", "clamp": "Clamp", "tanh inside": "Tanh"}[kind]
    with pytest.raises(AutoLirpaError, match=f"this network has {name}: use --method crown"):
        bound_family(net, fam, 2, "auto_lirpa_crown")
