"""The floating-point margin: every rounding bound must cover the rounding it claims to.

In float64 the error is too small to see, so these tests run the same computations in
float32, where it is 2^29 times larger, and compare them with float64, which is exact by
comparison. A bound that missed a term would show up here as a float32 result outside its
own margin.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

try:
    from .test_bounds import METHODS, PROPERTY, any_case
except ImportError:
    from test_bounds import METHODS, PROPERTY, any_case
from sensopt.bounds.compiled import compile_network
from sensopt.bounds.crown import propagate
from sensopt.bounds.margin import (
    RoundingModel,
    forward_error_bound,
    point_error,
    safety_factor,
)


def _points(case, per_segment=33):
    s = np.linspace(0.0, 1.0, per_segment)
    x = case.clear[:, None] + s[None, :, None, None, None] * (case.cond - case.clear)[:, None]
    return torch.as_tensor(x.reshape((-1,) + case.clear.shape[1:]))


@PROPERTY
@given(any_case)
def test_point_error_covers_float32_forward_passes(case):
    c64 = compile_network(case.network.to(dtype=torch.float64))
    c32 = compile_network(case.network.to(dtype=torch.float32))
    x = _points(case)
    with torch.no_grad():
        exact = c64.forward(x).numpy()
        x32 = x.to(torch.float32)
        got = c32.forward(x32).double().numpy()
        bound = point_error(c32, x32).double().numpy()
    # the inputs themselves were rounded to float32: that is the blend's share of the bound
    assert np.all(np.abs(got - exact) <= bound), np.max(np.abs(got - exact) - bound)
    # never above the a-priori bound, which assumes nothing about the inputs
    assert np.all(bound <= forward_error_bound(c32) * (1 + 1e-6))


@PROPERTY
@given(any_case, st.sampled_from(METHODS))
def test_float32_bounds_hold_within_their_own_margin(case, method):
    """The bound engine in float32, each piece widened by the safety factor times its own
    rounding bound, contains the network's float64 values on the piece."""
    net32 = case.network.to(dtype=torch.float32)
    c32 = compile_network(net32)
    pieces = np.linspace(0.0, 1.0, case.pieces + 1)
    P = case.clear.shape[0]
    clear = torch.as_tensor(case.clear, dtype=torch.float32)
    delta = torch.as_tensor(case.cond - case.clear, dtype=torch.float32)
    a = np.tile(pieces[:-1], P)
    b = np.tile(pieces[1:], P)
    pose = np.repeat(np.arange(P), case.pieces)
    mid = torch.as_tensor((a + b) / 2, dtype=torch.float32)[:, None, None, None]
    rad = torch.as_tensor((b - a) / 2, dtype=torch.float32)[:, None, None, None]
    with torch.no_grad():
        bb = propagate(c32, clear[pose] + mid * delta[pose], rad * delta[pose], method)
    m = safety_factor(c32) * bb.rounding.double().numpy()
    c64 = compile_network(case.network.to(dtype=torch.float64))
    s = np.linspace(a, b, 65, axis=-1)  # (N, 65)
    x = (torch.as_tensor(case.clear)[pose][:, None]
         + torch.as_tensor(s)[:, :, None, None, None] * torch.as_tensor(case.cond - case.clear)[pose][:, None])
    with torch.no_grad():
        f = c64.forward(x.reshape((-1,) + case.clear.shape[1:])).numpy().reshape(s.shape)
    lo = bb.lo.double().numpy()[:, None] - m[:, None]
    hi = bb.hi.double().numpy()[:, None] + m[:, None]
    assert np.all(f >= lo) and np.all(f <= hi), (method, np.max(lo - f), np.max(f - hi), m.max())
    t = (s - ((a + b) / 2)[:, None]) / np.where(b > a, (b - a) / 2, 1.0)[:, None]
    lin_lo = bb.lo_w.double().numpy()[:, None] * t + bb.lo_k.double().numpy()[:, None] - m[:, None]
    lin_hi = bb.hi_w.double().numpy()[:, None] * t + bb.hi_k.double().numpy()[:, None] + m[:, None]
    assert np.all(f >= lin_lo) and np.all(f <= lin_hi), (method, np.max(lin_lo - f), np.max(f - lin_hi))


def test_rounding_model_is_exact_arithmetic_on_one_linear_layer():
    """One Linear layer: the bound is gamma_n (|W| |x| + |b|) plus the blend's 4u |W| |x|."""
    from sensopt.network import Linear, network_from_layers, Flatten

    W = torch.tensor([[1.0, -2.0, 3.0]], dtype=torch.float64)
    net = network_from_layers([Flatten(), Linear(W, torch.tensor([0.5], dtype=torch.float64))],
                              (1, 1, 3))
    model = RoundingModel(compile_network(net))
    u = 2.0 ** -53
    n = 4  # three weights and the bias
    g = n * u / (1 - n * u)
    x = torch.tensor([[0.5, 1.0, 0.25]], dtype=torch.float64)
    want = g * (0.5 + 2.0 + 0.75 + 0.5) + 4 * u * (0.5 + 2.0 + 0.75)
    assert float(model.error([x])[0]) == pytest.approx(want, rel=1e-12)
