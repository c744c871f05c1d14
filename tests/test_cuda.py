"""``--device cuda`` end to end (issue 25, item 5): the bounds, the refinement and the witness
replays on a CUDA device agree with the CPU's within the margins, case by case.

Every test but the last runs only where ``torch.cuda.is_available()``; the last runs where
no CUDA device is: asking for one is a one-line error.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from sensopt.bounds import PreparedNetwork, bound_family
from sensopt.certification.branch import Budget
from sensopt.certification.case import certify_case
from sensopt.certification.options import CertifyOptions
from sensopt.core.params import ParameterError
from sensopt.family import make_family
from sensopt.network import load_network
from helpers import cli_fails, cli_inputs, one_line_error
from test_activations import IN, _random_network
from test_criterion import case_spec, random_network

CHECKPOINTS = Path(__file__).resolve().parents[2] / "shared" / "peer-checkpoints"
PEERS = [("S_clear_84x28.pth", "s_clear_84x28"), ("S_mixed_84x28_w3.pth", "s_mixed_84x28")]
HAS_CUDA = torch.cuda.is_available()
cuda = pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device here")


def _same_within_margins(cpu, gpu):
    """Two sound bounds of the same pieces differ by rounding only: within both margins."""
    tol = cpu.margin + gpu.margin
    for k in ("lo", "hi", "f0", "f1"):
        assert np.abs(getattr(cpu, k) - getattr(gpu, k)).max() <= tol, k
    for k in ("lin_lo", "lin_hi"):  # the intercepts at the piece's ends, s in [a, b]
        for s in (cpu.a, cpu.b):
            v = lambda pb: pb.__dict__[k][..., 0] * s + pb.__dict__[k][..., 1]  # noqa: E731
            assert np.abs(v(cpu) - v(gpu)).max() <= tol + 1e-12, k


def _samples_inside(net, fam, pb, n=24):
    """Fresh float64 evaluations (on the network's device) lie inside the bounds."""
    s = np.linspace(0.0, 1.0, n)
    with torch.no_grad():
        f = net.forward(fam.images(np.tile(s, (fam.P, 1)))).cpu().numpy().reshape(fam.P, n)
    for i in range(pb.pieces):
        on = (s >= pb.a[0, i]) & (s <= pb.b[0, i])
        assert np.all(pb.lo[:, i, None] <= f[:, on]) and np.all(f[:, on] <= pb.hi[:, i, None])


@cuda
@pytest.mark.parametrize("method", ["fast", "crown"])
@pytest.mark.parametrize("residual", ["none", "projection", "concat"])
def test_bounds_on_cuda_equal_the_cpus_within_the_margin(method, residual):
    net = _random_network(3, residual, False, "none")
    rng = np.random.default_rng(4)
    clear, cond = rng.uniform(size=(3,) + IN), rng.uniform(size=(3,) + IN)
    cpu = bound_family(net, make_family(clear, cond, "c"), 4, method)
    g_net, g_fam = net.to(device="cuda"), make_family(clear, cond, "c", device="cuda")
    gpu = bound_family(g_net, g_fam, 4, method)
    _same_within_margins(cpu, gpu)
    _samples_inside(g_net, g_fam, gpu)


@cuda
@pytest.mark.skipif(not CHECKPOINTS.exists(), reason="../shared/peer-checkpoints absent")
@pytest.mark.parametrize("fname,arch", PEERS)
def test_a_peer_students_bounds_on_cuda_equal_the_cpus_within_the_margin(fname, arch):
    net = load_network(CHECKPOINTS / fname, arch)
    rng = np.random.default_rng(5)
    clear = rng.uniform(size=(2,) + tuple(net.input_shape))
    cond = np.clip(0.6 * clear + 0.3, 0, 1)
    cpu = bound_family(net, make_family(clear, cond, "fog"), 4, "crown")
    g_net = net.to(device="cuda")
    gpu = bound_family(g_net, make_family(clear, cond, "fog", device="cuda"), 4, "crown",
                       prepared=PreparedNetwork.of(g_net))
    _same_within_margins(cpu, gpu)


@cuda
@pytest.mark.parametrize("kind", [0, 1])
@pytest.mark.parametrize("exact", [False, True])
def test_certify_case_on_cuda_gives_the_cpus_verdicts_and_bounds(kind, exact):
    rng = np.random.default_rng(kind)
    net = random_network(rng, kind)
    clear, cond = rng.uniform(size=(3,) + net.input_shape), rng.uniform(size=(3,) + net.input_shape)
    budget = Budget(gap=1e-6, max_pieces=24)
    runs = {}
    for dev in ("cpu", "cuda"):
        fam = make_family(clear, cond, "c", device=dev)
        spec = case_spec(fam, 1e-2, pieces=2, budget=budget, exact=exact)
        runs[dev] = certify_case(net.to(device=dev), fam, spec)
    cpu, gpu = runs["cpu"], runs["cuda"]
    tol = cpu.bounds.margin + gpu.bounds.margin + 1e-9
    assert gpu.verdict == cpu.verdict
    for name, o in cpu.outcomes.items():
        g = gpu.outcomes[name]
        assert g.verdict == o.verdict, name
        # the refinement may cut other pieces on another device's rounding: both are sound,
        # and each side's certified bound contains its exhibited value
        assert g.cert_lo <= g.exh_lo + 1e-12 and g.exh_hi <= g.cert_hi + 1e-12
        assert abs(g.exh_lo - o.exh_lo) <= max(tol, o.gap, g.gap) and abs(g.exh_hi - o.exh_hi) <= max(tol, o.gap, g.gap)
        assert abs(g.cert_lo - o.cert_lo) <= max(tol, o.gap, g.gap) and abs(g.cert_hi - o.cert_hi) <= max(tol, o.gap, g.gap)
    assert gpu.record().to_dict()["timings"]["stages"]["calls"]["bounds"] == 1


@pytest.mark.skipif(HAS_CUDA, reason="a CUDA device is here")
def test_asking_for_cuda_without_one_is_a_one_line_error(tmp_path, capsys):
    import sensopt

    files = cli_inputs(tmp_path)
    common = ["--model", files["model"], "--arch", files["arch"], "--captures", files["captures"], "--quiet"]
    cli_fails(["certify", *common, "--device", "cuda", "--out", tmp_path / "r.json"], capsys,
              "device cuda", "no CUDA device")
    cli_fails(["bounds", *common, "--device", "cuda:1", "--out", tmp_path / "b.npz"], capsys,
              "device cuda:1", "no CUDA device")
    assert not (tmp_path / "r.json").exists() and not (tmp_path / "b.npz").exists()
    net = sensopt.load_network(files["model"], files["arch"])
    caps = sensopt.read_captures(files["captures"])
    one_line_error("no CUDA device", sensopt.certify, net, caps, CertifyOptions(device="cuda", pieces=2),
                   exc=ParameterError)
