"""Small assertions shared by several test modules."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn


#: the tiny student and capture set the command-line tests certify (3 poses, 2 conditions)
CLI_ARCH = "student:c=2,2;k=3,3;s=2,2;fc=4;in=3x9x11"


def state_dict(arch: str, seed: int = 0) -> dict:
    """Random weights of the layout of ``arch`` (a student spec), reproducible by ``seed``."""
    import torch

    from sensopt.network.architecture import parse_arch

    gen = torch.Generator().manual_seed(seed)
    return {k: torch.randn(shape, generator=gen) * 0.6
            for k, shape in parse_arch(arch).state_dict_layout().items()}


def cli_inputs(folder) -> dict:
    """A random tiny student (``CLI_ARCH``) and 3 poses of fog and night captures in
    ``folder``: ``{"model", "captures", "dir", "arch"}``."""
    from pathlib import Path

    import numpy as np
    import torch

    from sensopt.captures import captures_from_arrays, write_captures

    folder = Path(folder)
    rng = np.random.default_rng(3)
    clear = rng.uniform(size=(3, 3, 9, 11))
    conds = {"fog": np.clip(0.6 * clear + 0.4 * 0.8, 0, 1),
             "night": np.clip(0.2 * clear + rng.normal(0, 0.02, clear.shape), 0, 1)}
    caps = folder / "caps.npz"
    write_captures(caps, captures_from_arrays(clear, conds, station=np.arange(3) * 5.0))
    model = folder / "student.pt"
    torch.save(state_dict(CLI_ARCH), model)
    return {"model": model, "captures": caps, "dir": folder, "arch": CLI_ARCH}


def one_line_error(match: str, fn, *args, exc=ValueError, **kwargs) -> str:
    """``fn(*args, **kwargs)`` raises ``exc`` with a one-line message containing ``match``."""
    with pytest.raises(exc) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert match in msg, f"{match!r} not in {msg!r}"
    return msg


def run_cli(argv, capsys):
    """(exit code, stdout, stderr) of ``sensopt ARGV`` (arguments made text)."""
    from sensopt import cli

    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def cli_fails(argv, capsys, *needles) -> str:
    """``sensopt ARGV`` exits 2 with one ``sensopt: error:`` line holding every needle."""
    rc, out, err = run_cli(argv, capsys)
    assert rc == 2, (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sensopt: error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def certify_cli_inputs(folder, pieces: int) -> dict:
    """:func:`cli_inputs` in ``folder`` certified with ``pieces`` pieces, no refinement:
    its files and ``result`` (fog and night both violated)."""
    from sensopt import cli

    files = cli_inputs(folder)
    out = folder / "cert.json"
    assert cli.main(["certify", "--model", str(files["model"]), "--arch", CLI_ARCH, "--captures",
                     str(files["captures"]), "--pieces", str(pieces), "--no-refine", "--quiet",
                     "--fail-on", "never", "--out", str(out)]) == 0
    return {**files, "result": out}


def build_tiny_study(root, name: str, text: str, train=None):
    """Write ``text`` as ``root/NAME.toml`` and build that study in ``root/cache``; with
    ``train``, it stands in for ``train_student`` (students made by hand). (config, built)."""
    import pytest

    import sensopt.sim.build as wb
    from sensopt.study.studies import build_study, load_study

    toml = root / f"{name}.toml"
    toml.write_text(text)
    config = load_study(toml)
    with pytest.MonkeyPatch.context() as mp:
        if train is not None:
            mp.setattr(wb, "train_student", train)
        return config, build_study(config, cache=root / "cache", log=lambda m: None)


class PilotNet(nn.Module):
    """A PilotNet-shaped steering network (NVIDIA's end-to-end driving CNN) written the way
    such models usually are: an nn.Module subclass with its own forward that normalises
    its input itself (x / 127.5 - 1), then five convolutions (24, 36, 48 5x5 stride 2;
    64, 64 3x3 stride 1), a flatten and FC layers of 100, 50, 10 and 1, input 3x66x200.
    ``channels`` and ``fc`` make narrower stand-ins of the same shape (``SmallPilotNet``)."""

    input_shape = (3, 66, 200)
    channels = (24, 36, 48, 64, 64)
    fc = (100, 50, 10)

    def __init__(self):
        super().__init__()
        kernels, strides = (5, 5, 5, 3, 3), (2, 2, 2, 1, 1)
        c, h, w = self.input_shape
        convs = []
        for out, k, s in zip(self.channels, kernels, strides):
            convs.append(nn.Conv2d(c, out, k, stride=s))
            c, h, w = out, (h - k) // s + 1, (w - k) // s + 1
        self.convs = nn.ModuleList(convs)
        widths = (c * h * w,) + tuple(self.fc)
        self.fcs = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths, widths[1:]))
        self.out = nn.Linear(widths[-1], 1)

    def forward(self, x):
        x = x / 127.5 - 1.0
        for conv in self.convs:
            x = F.relu(conv(x))
        x = x.view(x.size(0), -1)
        for fc in self.fcs:
            x = torch.relu(fc(x))
        return self.out(x)


class SmallPilotNet(PilotNet):
    """PilotNet's layers and input, 4 channels and FC widths 8, 8, 4: quick to bound."""

    channels = (4, 4, 4, 4, 4)
    fc = (8, 8, 4)


def export_onnx(module, input_shape, path, dynamic_batch: bool = False) -> None:
    """``module`` to an ONNX file with torch's TorchScript exporter (``dynamo=False``; its
    deprecation warning silenced here), batch 1 or a symbolic batch."""
    import warnings

    module.eval()
    axes = {"x": {0: "batch"}, "y": {0: "batch"}} if dynamic_batch else None
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export",
                                category=DeprecationWarning)
        warnings.filterwarnings("ignore", message="The feature will be removed",
                                category=DeprecationWarning)
        torch.onnx.export(module, (torch.rand(1, *input_shape),), str(path), dynamo=False,
                          input_names=["x"], output_names=["y"], dynamic_axes=axes)


NORMALISATIONS = ("255", "127.5", "meanstd", "methods", "rsub", "bn")


class Normalised(nn.Module):
    """A small CNN (input 3x7x9) whose forward normalises its input in one of the ways of
    ``NORMALISATIONS``, has a BatchNorm after its Conv and an output scale and offset."""

    def __init__(self, how: str, padding: int = 0):
        super().__init__()
        self.how = how
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1))
        self.scale = nn.Parameter(torch.tensor(0.5))
        self.bn_in = nn.BatchNorm2d(3)
        self.conv = nn.Conv2d(3, 4, 3, stride=2, padding=padding)
        self.bn = nn.BatchNorm2d(4)
        self.fc = nn.Linear(4 * 3 * 4 if padding == 0 else 4 * 4 * 5, 6)
        self.head = nn.Linear(6, 1)
        with torch.no_grad():
            for bn in (self.bn_in, self.bn):
                bn.running_mean.uniform_(-0.5, 0.5)
                bn.running_var.uniform_(0.5, 2.0)
                bn.weight.uniform_(0.5, 1.5)
                bn.bias.uniform_(-0.2, 0.2)

    def forward(self, x):
        if self.how == "255":
            x = x / 255
        elif self.how == "127.5":
            x = x / 127.5 - 1
        elif self.how == "meanstd":
            x = (x - self.mean) / self.std
        elif self.how == "methods":
            x = x.sub(self.mean).div(self.std.view(1, 3, 1, 1)) * self.scale
        elif self.how == "rsub":
            x = 1 - x
        elif self.how == "bn":
            x = self.bn_in(x)
        x = F.relu(self.bn(self.conv(x)), inplace=True)
        x = torch.flatten(x, 1)
        x = self.fc(x).relu()
        return self.head(x) * 0.5 + 0.25  # an output scale and offset, folded into the head


# ----- certificates that contradict themselves (tests/test_results.py, tests/test_verify.py) ---
# Each edits the JSON of the tiny student's certificate (cases clear, fog, night; classes
# square, triangle, rate:0.5, circle), which the test then reseals: (id, edit, the message).
def _triangle(d, case=1):
    return d["cases"][case]["classes"]["triangle"]


def _scaled_tol(d, factor):
    """tol times ``factor`` everywhere, the relative columns with it: only the tolerance
    inputs disagree."""
    d["tol"] *= factor
    d["provenance"]["parameters"]["tol"] *= factor
    for c in d["cases"]:
        c["tol"] *= factor
        c["gap_target_rel"] /= factor
        for k in c["classes"].values():
            for key in [key for key in k if key.endswith("_rel")]:
                k[key] = [v / factor for v in k[key]] if isinstance(k[key], list) else k[key] / factor


def _certified_at_17_tol(d):
    k, tol = _triangle(d), d["tol"]
    k.update(certified=[-17 * tol, 17 * tol], exhibited=[-0.5 * tol, 0.5 * tol], verdict="certified")
    d["cases"][1]["verdict"] = "certified"


def _cte(d, verdict="certified", cert=0.7, budget=0.5):
    d["cases"][1]["cte"] = {"verdict": verdict, "budget_m": budget, "certified_worst_cte_m": cert,
                            "margin_m": budget - cert, "driven_leaves_lane": False,
                            "classes": {"triangle": {"certified_worst_cte_m": cert, "exhibited_worst_cte_m": 0.3}}}


SELF_CONTRADICTIONS = [
    ("bounds at 17 tol called certified", _certified_at_17_tol,
     "case 2 (student/fog): class 'triangle': verdict 'certified', but its certified"),
    ("certified lo > hi", lambda d: _triangle(d).update(certified=[0.03, 0.01]),
     "case 2 (student/fog): class 'triangle': certified lo 0.03 exceeds hi 0.01"),
    ("exhibited lo > hi", lambda d: _triangle(d).update(exhibited=[0.0, -0.01]),
     "class 'triangle': exhibited lo 0.0 exceeds hi -0.01"),
    ("exhibited outside certified", lambda d: _triangle(d).update(exhibited=[_triangle(d)["certified"][0] - 1.0, 0.0]),
     "class 'triangle': exhibited ["),
    ("negative tol", lambda d: _scaled_tol(d, -1.0), "tol -0.012011003952118 is not positive"),
    ("tol 17 times its tolerance inputs'", lambda d: _scaled_tol(d, 17.0),
     "tol 0.204187067186006 is not the tol of its tolerance inputs (0.012011003952118"),
    ("tol not the tolerance inputs'", lambda d: d["provenance"]["parameters"]["tolerance_inputs"].update(t_cl=3.0),
     "is not the tol of its tolerance inputs"),
    ("parameters.tol not the tol", lambda d: d["provenance"]["parameters"].update(tol=0.02),
     "provenance.parameters.tol 0.02 is not the result's tol"),
    ("a case's tol not the result's", lambda d: d["cases"][2].update(tol=2 * d["tol"]),
     "case 3 (student/night): tol 0.024022007904236 is not the result's tol"),
    ("relative columns", lambda d: _triangle(d).update(certified_rel=[2 * v / d["tol"] for v in _triangle(d)["certified"]]),
     "class 'triangle': certified_rel"),
    ("gap_rel", lambda d: _triangle(d).update(gap_rel=0.5), "class 'triangle': gap_rel 0.5 is not gap / tol"),
    ("gap", lambda d: _triangle(d).update(gap=0.5), "class 'triangle': gap 0.5 is not certified minus exhibited"),
    ("case verdict not its triangle's", lambda d: d["cases"][1].update(verdict="certified"),
     "case 2 (student/fog): verdict 'certified' is not its triangle class's ('violated')"),
    ("a vacuous case without a triangle called violated",
     lambda d: (d["cases"][0]["classes"].clear(), d["cases"][0].update(verdict="violated")),
     "case 1 (student/clear): verdict 'violated' is not its vacuous family's ('certified')"),
    ("timeout where its bounds decide", lambda d: _triangle(d).update(verdict="timeout"),
     "class 'triangle': verdict 'timeout', but"),
    ("timeout with no budget spent", lambda d: _triangle(d, 0).update(verdict="timeout"),
     "case 1 (student/clear): class 'triangle': verdict 'timeout'"),
    ("no cases", lambda d: d.update(cases=[]), "no cases"),
    ("s_star outside [0, 1]", lambda d: d["cases"][1]["classes"]["square"].update(s_star=1.5),
     "class 'square': s_star 1.5 is not a strength"),
    ("poses 0", lambda d: d["cases"][1].update(poses=0), "case 2 (student/fog): poses 0"),
    ("a witness of the wrong length", lambda d: _triangle(d).update(witness_hi=[0.5]),
     "class 'triangle': witness_hi has 1 strengths for 3 poses"),
    ("CTE verdict its worst |CTE| does not give", _cte, "case 2 (student/fog): cte: verdict 'certified'"),
    ("CTE worst not its classes'", lambda d: (_cte(d, "inconclusive"), d["cases"][1]["cte"].update(certified_worst_cte_m=0.4)),
     "cte: certified_worst_cte_m 0.4 is not its classes' worst"),
]


def pilotnet(seed: int = 0, he: bool = True):
    """A PilotNet-style network sized to the students' 3x28x84 input: convolutions of 24, 36
    (5x5), 48, 64, 64 (3x3) channels, the first of stride 2 (PilotNet's three stride-2 5x5
    layers do not fit 28 rows), FC 100, 50, 10, 1, ReLU; random weights (He-normal for
    ``he``, else torch's default uniform), biases 0.1 of the default, fixed seed."""
    g = torch.Generator().manual_seed(seed)

    def weight(*shape, fan):
        if he:
            return torch.randn(*shape, generator=g, dtype=torch.float64) * (2.0 / fan) ** 0.5
        return (torch.rand(*shape, generator=g, dtype=torch.float64) * 2 - 1) / fan ** 0.5

    def bias(m, fan):
        return (torch.rand(m, generator=g, dtype=torch.float64) * 2 - 1) / fan ** 0.5 * 0.1

    from sensopt.network import Conv2d, Flatten, Linear, ReLU, network_from_layers

    layers, (c, h, w) = [], (3, 28, 84)
    for out, k, s in zip((24, 36, 48, 64, 64), (5, 5, 3, 3, 3), (2, 1, 1, 1, 1)):
        layers += [Conv2d(weight(out, c, k, k, fan=c * k * k), bias(out, c * k * k), (s, s)), ReLU()]
        c, h, w = out, (h - k) // s + 1, (w - k) // s + 1
    layers.append(Flatten())
    n = c * h * w
    for m in (100, 50, 10, 1):
        layers.append(Linear(weight(m, n, fan=n), bias(m, n)))
        if m != 1:
            layers.append(ReLU())
        n = m
    return network_from_layers(layers, (3, 28, 84))
