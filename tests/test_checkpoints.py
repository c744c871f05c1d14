"""The seed paper's two real students certify end to end (skipped without ../shared)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from sensopt.bounds import bound_family
from sensopt.cli import exit_code, main
from sensopt.family import make_family
from sensopt.network import load_network
from sensopt.core.verdict import VERDICTS

SHARED = Path(__file__).resolve().parents[2] / "shared"
CKPT = SHARED / "peer-checkpoints"
CAPTURES = SHARED / "reference" / "captures_S_clear_fog_4poses.npz"
NETS = [("S_clear_84x28.pth", "s_clear_84x28"), ("S_mixed_84x28_w3.pth", "s_mixed_84x28")]

needs_shared = pytest.mark.skipif(not (CKPT.exists() and CAPTURES.exists()),
                                  reason="../shared/peer-checkpoints or reference captures absent")


@needs_shared
@pytest.mark.parametrize("fname,arch", NETS)
def test_real_checkpoint_certifies_from_the_cli(tmp_path, capsys, fname, arch):
    out = tmp_path / "result.json"
    rc = main(["certify", "--model", str(CKPT / fname), "--arch", arch, "--captures", str(CAPTURES),
               "--out", str(out), "--quiet"])
    table = capsys.readouterr().out
    assert "fog" in table and "clear" in table and "\u2020" in table
    d = json.loads(out.read_text())
    assert [c["condition"] for c in d["cases"]] == ["clear", "fog"]
    fog = d["cases"][1]
    assert fog["poses"] == 4 and fog["bounds"]["pieces"] == 16
    for cls in ("circle", "square", "triangle"):
        k = fog["classes"][cls]
        lo, hi = k["certified"]
        elo, ehi = k["exhibited"]
        assert lo <= elo <= ehi <= hi
        assert k["verdict"] in VERDICTS
    assert fog["verdict"] == fog["classes"]["triangle"]["verdict"]
    assert d["provenance"]["inputs"]["model"]["sha256"]
    assert d["cases"][0]["vacuous"] and d["cases"][0]["verdict"] == "certified"
    assert rc == exit_code(d["cases"])  # the verdicts decide the exit code


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("pooled", [False, True])
def test_cuda_bounds_equal_cpu_bounds(pooled):
    rng = np.random.default_rng(0)
    from sensopt.network import Conv2d, Flatten, Linear, MaxPool2d, ReLU, network_from_layers

    t = lambda *s: torch.as_tensor(rng.normal(size=s))  # noqa: E731
    pool, width = ([MaxPool2d((2, 2), (1, 1))], 4 * 3 * 4) if pooled else ([], 4 * 4 * 5)
    net = network_from_layers([Conv2d(t(4, 3, 3, 3), t(4), (2, 2)), ReLU(), *pool, Flatten(),
                               Linear(t(8, width), t(8)), ReLU(), Linear(t(1, 8), t(1))],
                              (3, 9, 11))
    clear, cond = rng.uniform(size=(3, 3, 9, 11)), rng.uniform(size=(3, 3, 9, 11))
    cpu = bound_family(net, make_family(clear, cond), 8)
    gpu = bound_family(net.to(device="cuda"), make_family(clear, cond, device="cuda"), 8)
    assert np.allclose(cpu.lo, gpu.lo, atol=1e-10) and np.allclose(cpu.hi, gpu.hi, atol=1e-10)


@needs_shared
def test_mixed_student_dead_filters_are_removed_soundly():
    net = load_network(CKPT / NETS[1][0], NETS[1][1])
    cap = np.load(CAPTURES)
    pb = bound_family(net, make_family(cap["clear"][:2], cap["fog"][:2], "fog"), 4)
    assert pb.stats["removed_units"] == 78  # 18 + 37 dead filters, 6 conv3, 17 fc
    assert pb.stats["simplify_error"] < 1e-20
