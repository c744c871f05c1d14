"""torch modules with their own forward, traced with torch.fx: what is read, every refusal,
and loading a torch class named by --arch."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import helpers
from helpers import NORMALISATIONS, Normalised, PilotNet, SmallPilotNet, one_line_error, state_dict
from sensopt import cli
from sensopt.network.architecture import parse_arch
from sensopt.bounds import bound_family
from sensopt.captures import captures_from_arrays, write_captures
from sensopt.family import make_family
from sensopt.network import (MaxPool2d, NetworkError, from_module, from_state_dict, load_model, load_network)
from sensopt.core.provenance import file_sha256
from sensopt.network.tracing import from_traced

HELPERS = Path(helpers.__file__).resolve()


def raises(match, fn, *args, **kwargs):
    return one_line_error(match, fn, *args, exc=NetworkError, **kwargs)


def _agrees(module, shape, scale=1.0, atol=1e-12):
    """from_traced(module) evaluates as the module does, in float64 (eval mode)."""
    net = from_traced(module, shape)
    x = torch.rand(4, *shape, dtype=torch.float64) * scale
    ref = module.double()
    was = ref.training
    ref.eval()
    with torch.no_grad():
        expected = ref(x).reshape(-1)
    ref.train(was)
    module.float()
    assert torch.allclose(net(x), expected, rtol=0, atol=atol), (net(x), expected)
    return net


def test_pilotnet_is_traced():
    torch.manual_seed(0)
    module = PilotNet()
    before = set(vars(module)), [m.training for m in module.modules()]
    net = _agrees(module, PilotNet.input_shape, scale=255)
    assert net.relu_count() == 107032
    # the module is left as it was: no attribute added (torch.fx puts its constants on the
    # traced root), the training flags restored
    assert (set(vars(module)), [m.training for m in module.modules()]) == before
    assert module.training
    # from_module falls back to tracing for a module that is not a plain nn.Sequential
    assert from_module(module, PilotNet.input_shape).fingerprint() == net.fingerprint()


@pytest.mark.parametrize("preset", ["s_clear_84x28", "s_mixed_84x28"])
def test_the_student_module_traces_to_the_state_dict_network_and_its_bounds(preset):
    arch = parse_arch(preset)
    sd = state_dict(preset, seed=1)
    module = arch.torch_module()  # its forward flattens and squeezes the output
    module.load_state_dict(sd)
    traced = from_traced(module, arch.input_shape)
    direct = from_state_dict(sd, arch)
    assert traced.fingerprint() == direct.fingerprint()
    g = torch.Generator().manual_seed(0)
    clear = torch.rand(2, *arch.input_shape, generator=g, dtype=torch.float64)
    family = make_family(clear, (0.5 * clear + 0.4).clamp(0, 1), "fog")
    a, b = (bound_family(n, family, pieces=3) for n in (traced, direct))
    for key in ("lo", "hi", "lin_lo", "lin_hi", "f0", "f1"):
        assert np.array_equal(getattr(a, key), getattr(b, key)), key


@pytest.mark.parametrize("how", NORMALISATIONS)
def test_input_normalisations_fold_exactly(how):
    torch.manual_seed(3)
    net = _agrees(Normalised(how), (3, 7, 9), scale=255 if how in ("255", "127.5") else 1)
    assert net.describe() == "Conv2d(3,4,3x3,s2) ReLU Flatten Linear(48,6) ReLU Linear(6,1)"


def test_scale_only_normalisation_folds_into_a_padded_conv():
    torch.manual_seed(4)
    _agrees(Normalised("255", padding=1), (3, 7, 9), scale=255)


def test_a_shift_is_not_folded_into_a_padded_conv():
    msg = raises("call_module Conv2d 'conv' (node", from_traced, Normalised("127.5", padding=1), (3, 7, 9))
    assert "the input normalisation shifts the input and this Conv pads it with zeros" in msg
    assert msg.startswith("Normalised traced with torch.fx: ")
    raises("the input normalisation shifts the input", from_traced, Normalised("bn", padding=1), (3, 7, 9))


class Pools(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(1, 3, 3, padding=1)
        self.pool = nn.MaxPool2d(2)
        self.drop = nn.Dropout(0.3)
        self.fc = nn.Linear(3 * 3 * 3, 1)

    def forward(self, x):
        x = self.pool(torch.relu(self.conv(x)))
        x = F.max_pool2d(x, 2, stride=1, padding=1)
        x = F.avg_pool2d(x, 3, stride=2, padding=1)
        x = F.dropout(self.drop(x), 0.5, self.training)
        n = x.shape[0]
        return self.fc(x.reshape(n, -1)).squeeze(-1)


def test_pools_dropout_and_squeezed_output_read_and_forward():
    torch.manual_seed(5)
    module = Pools().train()  # read in eval semantics whatever the flag
    net = _agrees(module, (1, 8, 8))
    assert sum(isinstance(x, MaxPool2d) for x in net.layers) == 2
    assert module.training


# -- refusals ---------------------------------------------------------------------------------------

class Via(nn.Module):
    """x -> conv -> [body] -> flatten -> fc: the body given as a function of (self, x)."""

    def __init__(self, body, out=1):
        super().__init__()
        self.body = body
        self.conv = nn.Conv2d(1, 2, 3)
        self.fc = nn.Linear(2 * 2 * 2, out)

    def forward(self, x):
        return self.fc(torch.flatten(self.body(self, self.conv(x)), 1))


def _sneaky_skip(self, x):
    return x + x


@pytest.mark.parametrize("body, match", [
    (lambda self, x: F.gelu(x), "unsupported call_function torch._C._nn.gelu (node 2)"),
    (lambda self, x: x.exp(), "unsupported call_method exp (node 2)"),
    (_sneaky_skip, "call_function _operator.add (node 2) adds two computed tensors ('conv' and 'conv')"),
    (lambda self, x: torch.cat([x, x], 1), "call_function torch.cat (node 2) combines 2 computed tensors"),
    (lambda self, x: (torch.relu(x), x)[1], "forward returns 'fc', computed on a branch beside 'relu'"),
    (lambda self, x: x * x, "call_function _operator.mul (node 2) combines 2 computed tensors"),
    (lambda self, x: F.dropout(x, 0.5), "dropout with training=True drops units at random"),
    (lambda self, x: x[:, :1], "indexing a computed tensor"),
    (lambda self, x: torch.relu(x) / 0, "divides by zero"),
    (lambda self, x: torch.relu(x) + 1, "arithmetic with a constant after ReLU is not supported"),
    (lambda self, x: F.avg_pool2d(x, 1, count_include_pad=False, padding=0, ceil_mode=True), "ceil_mode=True"),
    (lambda self, x: x.view(1, -1).view(x.size(0), 2, 2, 2), "a reshape to (1, -1) is not supported"),
])
def test_unsupported_nodes_are_named_with_target_and_position(body, match):
    msg = raises(match, from_traced, Via(body), (1, 4, 4))
    assert msg.startswith("Via traced with torch.fx: ")


def test_other_graph_refusals():
    raises("the network must end in one output, it ends in shape (3,)", from_traced,
           Via(lambda self, x: x, out=3), (1, 4, 4))

    class Pair(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc = nn.Linear(16, 1)

        def forward(self, x):
            y = self.fc(x.flatten(1))
            return y, y

    raises("forward returns tuple; sensopt needs one tensor", from_traced, Pair(), (1, 4, 4))

    class Two(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc = nn.Linear(16, 1)

        def forward(self, x, bias):
            return self.fc(x.flatten(1)) + bias

    raises("forward reads a second input", from_traced, Two(), (1, 4, 4))

    class Branchy(nn.Module):
        def forward(self, x):
            return x if x.sum() > 0 else -x  # data-dependent control flow

    raises("torch.fx cannot trace it: TraceError", from_traced, Branchy(), (1, 4, 4))
    raises("from_traced needs a torch.nn.Module", from_traced, "net", (1, 4, 4))


def test_nan_weights_hooks_and_per_pixel_normalisation_are_refused():
    module = Via(lambda self, x: torch.relu(x))
    with torch.no_grad():
        module.fc.weight[0, 1] = float("nan")
    raises("Linear at 'fc' (node 4) weight holds 1 NaN/inf", from_traced, module, (1, 4, 4))
    module = Via(lambda self, x: torch.relu(x))
    module.conv.register_forward_pre_hook(lambda m, inp: None)
    raises("Conv2d at conv has forward hooks", from_traced, module, (1, 4, 4))

    class PerPixel(nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", torch.rand(1, 4, 4))
            self.conv = nn.Conv2d(1, 1, 4)

        def forward(self, x):
            return self.conv(x - self.mean).flatten(1)

    raises("the input normalisation's shift varies across pixels", from_traced, PerPixel(), (1, 4, 4))


# -- torch classes named by --arch -------------------------------------------------------------------

def test_load_network_with_a_class_from_a_file_or_a_module(tmp_path):
    torch.manual_seed(6)
    module = SmallPilotNet()
    ckpt = tmp_path / "pilot.pt"
    torch.save(module.state_dict(), ckpt)
    expected = from_module(module, SmallPilotNet.input_shape).fingerprint()
    for arch in (f"{HELPERS}:SmallPilotNet", "helpers:SmallPilotNet", f"{HELPERS}:SmallPilotNet@3x66x200"):
        net, source = load_model(ckpt, arch)
        assert source == {"format": "state_dict", "arch": arch}
        assert net.fingerprint() == expected and net.name == "pilot"
    # a student spec is still a student spec
    assert load_model(_student_ckpt(tmp_path), "student:c=2;k=3;s=1;fc=none;in=1x4x4")[1]["arch"].startswith("student:")


def _student_ckpt(tmp_path):
    arch = "student:c=2;k=3;s=1;fc=none;in=1x4x4"
    path = tmp_path / "student.pt"
    torch.save(state_dict(arch), path)
    return path


class NoShape(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc = nn.Linear(4, 1)

    def forward(self, x):
        return self.fc(x.flatten(1))


class NeedsArgs(nn.Module):
    def __init__(self, width):
        super().__init__()


NOT_A_MODULE = 3


def test_class_arch_refusals(tmp_path):
    torch.manual_seed(7)
    ckpt = tmp_path / "pilot.pt"
    sd = SmallPilotNet().state_dict()
    torch.save(sd, ckpt)
    here = Path(__file__).resolve()
    raises("give the input shape, as", load_network, ckpt, f"{here}:NoShape")
    raises("the input 3x10x10 differs from SmallPilotNet.input_shape (3, 66, 200)",
           load_network, ckpt, f"{HELPERS}:SmallPilotNet@3x10x10")
    raises("NeedsArgs() with no arguments failed: TypeError", load_network, ckpt, f"{here}:NeedsArgs@1x2x2")
    raises("NOT_A_MODULE is not a torch.nn.Module subclass", load_network, ckpt, f"{here}:NOT_A_MODULE@1x2x2")
    raises("has no Missing", load_network, ckpt, f"{HELPERS}:Missing")
    raises("is not a file", load_network, ckpt, f"{tmp_path / 'nope.py'}:Net@1x2x2")
    raises("importing no_such_module_xyz failed: ModuleNotFoundError", load_network, ckpt,
           "no_such_module_xyz:Net@1x2x2")
    broken = tmp_path / "broken.py"
    broken.write_text("raise RuntimeError('boom\\nsecond line')\n")
    raises("importing", load_network, ckpt, f"{broken}:Net@1x2x2")
    # strict keys and shapes
    torch.save({k: v for k, v in sd.items() if k != "out.bias"}, tmp_path / "missing.pt")
    raises("missing.pt: state dict does not match SmallPilotNet: missing out.bias", load_network,
           tmp_path / "missing.pt", f"{HELPERS}:SmallPilotNet")
    torch.save({**sd, "extra": torch.zeros(1)}, tmp_path / "extra.pt")
    raises("unexpected extra", load_network, tmp_path / "extra.pt", f"{HELPERS}:SmallPilotNet")
    torch.save({**sd, "out.bias": torch.zeros(2)}, tmp_path / "shape.pt")
    raises("tensor out.bias: expected shape (1), found (2) for SmallPilotNet", load_network,
           tmp_path / "shape.pt", f"{HELPERS}:SmallPilotNet")
    nan = {**sd, "out.bias": torch.tensor([float("nan")])}
    torch.save(nan, tmp_path / "nan.pt")
    raises("NaN/inf", load_network, tmp_path / "nan.pt", f"{HELPERS}:SmallPilotNet")
    raises("pilot.pt is read as a state dict, which does not say its architecture", load_network, ckpt)


# -- the command line: a state dict of a torch class --------------------------------------------------

def test_cli_certifies_a_state_dict_of_a_class_from_a_file(tmp_path, capsys):
    torch.manual_seed(8)
    module = PilotNet()
    ckpt = tmp_path / "pilot.pt"
    torch.save(module.state_dict(), ckpt)
    rng = np.random.default_rng(4)
    clear = rng.uniform(size=(3, *PilotNet.input_shape))
    caps = tmp_path / "caps.npz"
    write_captures(caps, captures_from_arrays(clear, {"night": 0.3 * clear},
                                              station=np.arange(3) * 5.0))
    out = tmp_path / "r.json"
    arch = f"{HELPERS}:PilotNet"
    rc = cli.main(["certify", "--model", str(ckpt), "--arch", arch, "--captures", str(caps),
                   "--pieces", "2", "--no-refine", "--quiet", "--fail-on", "never", "--out", str(out)])
    _, err = capsys.readouterr()
    assert rc == 0, err
    d = json.loads(out.read_text())
    rec = d["provenance"]["inputs"]["model"]
    assert rec == {"path": str(ckpt), "sha256": file_sha256(ckpt), "format": "state_dict",
                   "arch": arch, "fingerprint": from_module(module, PilotNet.input_shape).fingerprint()}
    case = next(c for c in d["cases"] if c["condition"] == "night")
    lo, hi = case["classes"]["triangle"]["certified"]
    assert lo <= case["classes"]["triangle"]["exhibited"][0] <= hi
