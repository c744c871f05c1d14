"""Max pooling: the layer record, its lowering for the bound engine, and the refusals.

The lowering (MaxPool2d.lower in sensopt/network/layers/pool.py) must compute the same function as the layer, so the
compiled network agrees with ``Network.forward`` (which calls torch's max_pool2d) at random
points; the exact line restriction then matches dense samples; and the bounds contain them
(the property tests in test_bounds.py also draw max pools).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch import nn

from sensopt.bounds import bound_family
from sensopt.bounds.compiled import compile_network
from sensopt.bounds.exact import line_restriction
from sensopt.family import make_family
from sensopt.network import MaxPool2d, NetworkError, from_module, network_from_layers

try:
    from .test_bounds import SMALLER, assert_contains_samples, sample
except ImportError:
    from test_bounds import SMALLER, assert_contains_samples, sample


def _net(seed, order, kernel, stride, padding, channels=2, size=7):
    torch.manual_seed(seed)
    conv = nn.Conv2d(channels, 3, 2)
    pool = nn.MaxPool2d(kernel, stride, padding)
    body = {"relu-pool": [conv, nn.ReLU(), pool], "pool-relu": [conv, pool, nn.ReLU()],
            "pool": [conv, pool]}[order]
    probe = nn.Sequential(*body, nn.Flatten())
    width = probe(torch.zeros(1, channels, size, size)).shape[1]
    m = nn.Sequential(*body, nn.Flatten(), nn.Linear(width, 5), nn.ReLU(), nn.Linear(5, 1))
    return from_module(m, (channels, size, size))


pools = st.tuples(st.integers(0, 2**16), st.sampled_from(["relu-pool", "pool-relu", "pool"]),
                  st.integers(1, 3), st.integers(1, 3), st.integers(0, 1))


def _valid(order, kernel, padding):
    return 2 * padding <= kernel and not (order == "pool" and padding)


@SMALLER
@given(pools)
def test_lowered_pool_computes_the_layer(spec):
    seed, order, kernel, stride, padding = spec
    if not _valid(order, kernel, padding):
        return
    net = _net(seed, order, kernel, stride, padding)
    compiled = compile_network(net)
    x = torch.rand(64, *net.input_shape, dtype=torch.float64) * 4 - 2
    assert torch.allclose(compiled.forward(x), net(x), rtol=0, atol=1e-13)


@SMALLER
@given(pools, st.integers(1, 6))
def test_pooled_bounds_and_line_restriction_hold(spec, pieces):
    seed, order, kernel, stride, padding = spec
    if not _valid(order, kernel, padding):
        return
    net = _net(seed, order, kernel, stride, padding)
    rng = np.random.default_rng(seed)
    clear, cond = rng.random((2, *net.input_shape)), rng.random((2, *net.input_shape))
    fam = make_family(clear, cond, "cond")
    for method in ("forward", "crown", "alpha", "fast"):
        pb = bound_family(net, fam, pieces, method)
        s, f = sample(net, fam, pb, per_piece=65)
        assert_contains_samples(pb, s, f, f"{order} k{kernel} s{stride} p{padding}")
    lr = line_restriction(net, fam)
    s = np.linspace(0.0, 1.0, 257)
    with torch.no_grad():
        f = net(fam.images(np.tile(s, (2, 1)))).numpy().reshape(2, -1)
    assert np.abs(lr.evaluate(s) - f).max() < 1e-12


def test_carried_values_are_known_nonnegative():
    # after a ReLU the tree carries b = relu(b): the engine knows those units are >= 0
    net = _net(0, "relu-pool", 2, 2, 0)
    blocks = compile_network(net).blocks
    assert blocks[2].nonneg is not None and int(blocks[2].nonneg.sum()) > 0


def test_padded_pool_on_a_signed_input_is_refused():
    net = _net(0, "pool", 2, 2, 1)
    with pytest.raises(NetworkError, match="MaxPool2d with padding"):
        compile_network(net)


@pytest.mark.parametrize("kwargs,match", [
    (dict(kernel_size=2, ceil_mode=True), "ceil_mode"),
    (dict(kernel_size=2, dilation=2), "dilation"),
    (dict(kernel_size=2, padding=1, return_indices=True), "return_indices"),
])
def test_unsupported_pool_options_are_named(kwargs, match):
    m = nn.Sequential(nn.Conv2d(1, 2, 2), nn.ReLU(), nn.MaxPool2d(**kwargs), nn.Flatten(),
                      nn.Linear(2 * 2 * 2, 1))
    with pytest.raises(NetworkError, match=f"MaxPool2d at 2: {match}"):
        from_module(m, (1, 5, 5))


def test_padding_over_half_the_kernel_is_refused():
    with pytest.raises(NetworkError, match="more than half"):
        MaxPool2d((2, 2), (1, 1), (2, 2))


def test_a_pool_record_round_trips_through_network_from_layers():
    net = _net(3, "relu-pool", 2, 2, 0)
    again = network_from_layers(net.layers, net.input_shape)
    assert again.fingerprint() == net.fingerprint()
    assert "MaxPool2d" in net.describe()


def test_a_pooled_network_from_onnx_and_from_a_traced_module_bounds_soundly(tmp_path):
    pytest.importorskip("onnx")
    try:
        from .helpers import export_onnx
    except ImportError:
        from helpers import export_onnx
    from sensopt.network.onnx_reader import read_onnx

    class Pooled(nn.Module):  # its own forward, so from_module traces it
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, 4, 3)
            self.head = nn.Linear(4 * 4 * 4, 1)

        def forward(self, x):
            x = torch.nn.functional.max_pool2d(torch.relu(self.conv(x / 255.0 * 255.0)), 2)
            return self.head(torch.flatten(x, 1))

    torch.manual_seed(5)
    module = Pooled().eval()
    traced = from_module(module, (3, 10, 10))
    export_onnx(module, (3, 10, 10), tmp_path / "pooled.onnx")
    read = read_onnx(tmp_path / "pooled.onnx")
    assert "MaxPool2d" in read.describe() and "MaxPool2d" in traced.describe()
    rng = np.random.default_rng(0)
    clear, cond = rng.random((2, 3, 10, 10)), rng.random((2, 3, 10, 10))
    fam = make_family(clear, cond, "cond")
    x = fam.images(np.tile(np.linspace(0, 1, 9), (2, 1)))
    with torch.no_grad():
        want = module.double()(x).reshape(-1)
    for net in (traced, read):
        assert torch.allclose(net(x), want, atol=1e-6)  # the exporter rounds to float32
        pb = bound_family(net, fam, 4, "crown")
        s, f = sample(net, fam, pb, per_piece=33)
        assert_contains_samples(pb, s, f, net.describe())
