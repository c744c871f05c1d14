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

    from sensopt.architecture import parse_arch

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


def build_tiny_study(root, name: str, text: str, train=None):
    """Write ``text`` as ``root/NAME.toml`` and build that study in ``root/cache``; with
    ``train``, it stands in for ``train_student`` (students made by hand). (config, built)."""
    import pytest

    import sensopt.world.build as wb
    from sensopt.study import build_study, load_study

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
