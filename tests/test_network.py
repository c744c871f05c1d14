"""Architecture specs, checkpoint loading, torch-module conversion and fingerprints."""
from __future__ import annotations

import io
import os
import pickle
import random
import re
import warnings
import zipfile
from collections import OrderedDict
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from sensopt.network.architecture import PRESETS, StudentArch, parse_arch
import sensopt.captures.record
import sensopt.core.params
from sensopt.network import (AvgPool2d, Conv2d, Flatten, Linear, MaxPool2d, Network, NetworkError, ReLU, from_module, from_state_dict, load_network, load_state_dict_file, network_from_layers, weights_sha256)

CHECKPOINTS = Path(__file__).resolve().parents[2] / "shared" / "peer-checkpoints"
SMALL = "student:c=2,3;k=3,3;s=2,1;fc=4;in=3x9x11"
CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u202a-\u202e]")


def raises(match: str):
    """pytest.raises for a one-line NetworkError whose message contains ``match``."""

    class _Check:
        def __enter__(self):
            self.ctx = pytest.raises(NetworkError)
            self.info = self.ctx.__enter__()
            return self.info

        def __exit__(self, *exc):
            handled = self.ctx.__exit__(*exc)
            msg = str(self.info.value)
            assert match in msg, f"{match!r} not in {msg!r}"
            assert "\n" not in msg, msg
            assert not CONTROL.search(msg), f"raw control character in {msg!r}"
            return handled

    return _Check()


def torch_student(arch: StudentArch, dtype=torch.float64) -> nn.Module:
    """An independent torch reference whose state dict keys are conv.{2i} / fc.{2j}."""
    conv, c_in = [], arch.input_shape[0]
    for c, k, s in zip(arch.channels, arch.kernels, arch.strides):
        conv += [nn.Conv2d(c_in, c, k, stride=s), nn.ReLU()]
        c_in = c
    fc, n_in = [], arch.flat_features
    for n in arch.fc:
        fc += [nn.Linear(n_in, n), nn.ReLU()]
        n_in = n
    fc.append(nn.Linear(n_in, 1))
    model = nn.Sequential(
        OrderedDict(conv=nn.Sequential(*conv), flat=nn.Flatten(), fc=nn.Sequential(*fc))
    )
    return model.to(dtype).eval()


def random_state_dict(arch, seed=0):
    g = torch.Generator().manual_seed(seed)
    layout = arch.state_dict_layout()
    return {k: torch.randn(shape, generator=g) * 0.3 for k, shape in layout.items()}


# -- architecture specs -------------------------------------------------------------------


def test_presets_and_layout():
    clear = parse_arch("s_clear_84x28")
    assert clear == StudentArch(channels=(8, 16, 16), fc=(32,))
    assert clear.relu_count() == 5152
    assert parse_arch("s_mixed_84x28").relu_count() == 15456
    assert parse_arch("S_Clear_84x28") is PRESETS["s_clear_84x28"]
    assert parse_arch("s_clear_168x56").input_shape == (3, 56, 168)
    assert parse_arch("s_mixed_168x56").channels == (32, 64, 64)
    assert parse_arch("s_mixed_168x56").fc == (128,)
    layout = clear.state_dict_layout()
    assert list(layout) == [
        "conv.0.weight", "conv.0.bias", "conv.2.weight", "conv.2.bias", "conv.4.weight",
        "conv.4.bias", "fc.0.weight", "fc.0.bias", "fc.2.weight", "fc.2.bias",
    ]
    assert layout["conv.2.weight"] == (16, 8, 5, 5)
    assert layout["conv.4.weight"] == (16, 16, 3, 3)
    assert layout["fc.0.weight"] == (32, 128)
    assert layout["fc.2.weight"] == (1, 32)


def test_string_form():
    assert parse_arch("student:c=8,16,16;fc=32") == PRESETS["s_clear_84x28"]
    assert parse_arch(" student: c = 24,48,48 ; fc=96 ; ") == PRESETS["s_mixed_84x28"]
    full = parse_arch("student:c=16,32,32;fc=64;k=5,5,3;s=2,2,2;in=3x56x168")
    assert full == PRESETS["s_clear_168x56"]
    small = parse_arch(SMALL)
    assert small.kernels == (3, 3) and small.strides == (2, 1) and small.input_shape == (3, 9, 11)
    no_fc = parse_arch("student:c=4;k=3;s=1;fc=none;in=1x5x5")
    assert no_fc.fc == ()
    assert list(no_fc.state_dict_layout())[-2:] == ["fc.0.weight", "fc.0.bias"]
    assert no_fc.state_dict_layout()["fc.0.weight"] == (1, 4 * 3 * 3)
    two_fc = parse_arch("student:c=4;k=3;s=1;fc=6,5;in=1x5x5")
    assert two_fc.state_dict_layout()["fc.4.weight"] == (1, 5)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 3),
    data=st.data(),
)
def test_spec_round_trips(n, data):
    channels = tuple(data.draw(st.lists(st.integers(1, 64), min_size=n, max_size=n)))
    kernels = tuple(data.draw(st.lists(st.integers(1, 5), min_size=n, max_size=n)))
    strides = tuple(data.draw(st.lists(st.integers(1, 3), min_size=n, max_size=n)))
    fc = tuple(data.draw(st.lists(st.integers(1, 128), max_size=2)))
    arch = StudentArch(channels, kernels, strides, fc, (3, 200, 200))  # fits any drawn stack
    assert parse_arch(arch.spec()) == arch


def test_toml(tmp_path):
    p = tmp_path / "arch.toml"
    p.write_text(
        "[student]\nchannels = [8, 16, 16]\nkernels = [5, 5, 3]\nstrides = [2, 2, 2]\n"
        "fc = [32]\ninput = [3, 28, 84]\n"
    )
    assert parse_arch(str(p)) == PRESETS["s_clear_84x28"]
    assert parse_arch(p) == PRESETS["s_clear_84x28"]
    q = tmp_path / "short.toml"
    q.write_text("[student]\nchannels = [24, 48, 48]\nfc = 96\n")
    assert parse_arch(q) == PRESETS["s_mixed_84x28"]


@pytest.mark.parametrize(
    "text, match",
    [
        ("s_clear_42x14", "unknown architecture preset 's_clear_42x14'"),
        ("c=8,16,16;fc=32", "must start with 'student:'"),
        ("student:c=8,x,16;fc=32", "bad number 'x' in c=8,x,16"),
        ("student:c=8,16,16;fc=3.5", "bad number '3.5'"),
        ("student:c=8,,16", "bad number ''"),
        ("student:c=8,-16,16", "bad number '-16'"),
        ("student:c=8,0,16", "channels must hold positive integers, got 0"),
        ("student:c=8,16;fc=32", "kernels has 3 entries but channels has 2"),
        ("student:c=8,16;k=5,5;fc=32", "strides has 3 entries but channels has 2"),
        ("student:c=8,16,16;in=3x28", "in must be CxHxW"),
        ("student:c=8,16,16;in=3x8x84", "too small: conv layer 2 (kernel 5) gets a 2x40 map"),
        ("student:c=8,16,16;in=3x4x84", "too small: conv layer 1"),
        ("student:c=8,16,16;p=1", "unknown key 'p'"),
        ("student:c=8;c=8", "given twice"),
        ("student:fc=32", "needs c="),
        ("student:c", "expected key=value"),
        ("teacher:c=8", "must start with 'student:'"),
        ("/nowhere/arch.toml", "architecture file /nowhere/arch.toml not found"),
    ],
)
def test_bad_specs(text, match):
    with raises(match):
        parse_arch(text)


@pytest.mark.parametrize(
    "body, match",
    [
        ("[teacher]\nchannels = [8]\n", "needs a [student] table"),
        ("[student]\nkernels = [5, 5, 3]\n", "[student] needs channels"),
        ("[student]\nchannels = [8, 16, 16]\ndepth = 3\n", "unknown key(s) depth"),
        ("[student]\nchannels = [8, 16, 16]\nfc = [32.5]\n", "fc must hold positive integers"),
        ("[student]\nchannels = \"8,16,16\"\n", "channels must hold positive integers"),
        ("[student]\nchannels = [8, 16]\n", "kernels has 3 entries but channels has 2"),
        ("[student]\nchannels = [8, 16, 16]\ninput = [3, 6, 84]\n", "too small"),
        ("[student]\nchannels = [8, 16, 16]\ninput = [28, 84]\n", "input must be C,H,W"),
        ("[student\nchannels = [8]\n", "invalid TOML"),
    ],
)
def test_bad_toml(tmp_path, body, match):
    p = tmp_path / "bad.toml"
    p.write_text(body)
    with raises(match) as info:
        parse_arch(p)
    assert "bad.toml" in str(info.value)


def test_arch_rejects_bad_fields():
    with raises("kernels has 2 entries"):
        StudentArch(channels=(4, 4, 4), kernels=(3, 3))
    with raises("channels must not be empty"):
        StudentArch(channels=())
    with raises("must hold positive integers, got True"):
        StudentArch(channels=(True, 4, 4))
    with raises("an architecture is a preset"):
        parse_arch(42)


# -- state dicts ---------------------------------------------------------------------------


def test_from_state_dict_matches_torch():
    arch = parse_arch(SMALL)
    sd = random_state_dict(arch)
    net = arch.build(sd, name="small")
    assert net.name == "small" and net.dtype == torch.float64
    assert net.relu_count() == arch.relu_count() == 2 * 4 * 5 + 3 * 2 * 3 + 4
    ref = torch_student(arch)
    ref.load_state_dict({k: v.double() for k, v in sd.items()})
    x = torch.rand(7, *arch.input_shape, dtype=torch.float64)
    with torch.no_grad():
        expected = ref(x).reshape(-1)
    assert torch.allclose(net(x), expected, rtol=0, atol=1e-12)
    # the tensors are copies: changing the source afterwards does not change the network
    sd["fc.2.bias"] += 1.0
    assert torch.allclose(net(x), expected, rtol=0, atol=1e-12)


def test_wrong_shape_names_key_and_both_shapes():
    arch = parse_arch(SMALL)
    sd = random_state_dict(arch)
    sd["conv.2.weight"] = torch.zeros(3, 2, 5, 5)
    with raises("tensor conv.2.weight: expected shape (3, 2, 3, 3), found (3, 2, 5, 5)"):
        from_state_dict(sd, arch)


def test_missing_and_extra_keys():
    arch = parse_arch(SMALL)
    sd = random_state_dict(arch)
    del sd["fc.2.bias"]
    with raises("missing fc.2.bias"):
        from_state_dict(sd, arch)
    sd = random_state_dict(arch)
    sd["fc.4.weight"] = torch.zeros(1, 1)
    sd["bn.running_mean"] = torch.zeros(3)
    with raises("unexpected fc.4.weight, bn.running_mean"):
        from_state_dict(sd, SMALL)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_weight_named(bad):
    arch = parse_arch(SMALL)
    sd = random_state_dict(arch)
    sd["fc.0.weight"][1, 2] = bad
    with raises("tensor fc.0.weight holds 1 NaN/inf value(s)"):
        from_state_dict(sd, arch)


def test_non_float_and_non_tensor_values():
    arch = parse_arch(SMALL)
    sd = random_state_dict(arch)
    sd["conv.0.bias"] = torch.zeros(2, dtype=torch.int64)
    with raises("tensor conv.0.bias has dtype torch.int64"):
        from_state_dict(sd, arch)
    sd["conv.0.bias"] = [0.0, 0.0]
    with raises("tensor conv.0.bias is a list"):
        from_state_dict(sd, arch)


# -- checkpoint files ------------------------------------------------------------------------


class NotATensor:
    pass


def test_checkpoint_files(tmp_path):
    arch = parse_arch(SMALL)
    sd = random_state_dict(arch)
    reference = arch.build(sd)

    plain = tmp_path / "plain.pth"
    torch.save(sd, plain)
    net = load_network(plain, SMALL)
    assert net.name == "plain"
    assert net.fingerprint() == reference.fingerprint()

    wrapped = tmp_path / "wrapped.pt"
    torch.save({"epoch": 3, "state_dict": sd, "note": "best"}, wrapped)
    assert load_network(wrapped, arch).fingerprint() == reference.fingerprint()

    wrapped2 = tmp_path / "wrapped2.pt"
    torch.save({"model_state_dict": sd, "optimizer_state_dict": {}}, wrapped2)
    assert load_network(wrapped2, arch).fingerprint() == reference.fingerprint()

    parallel = tmp_path / "parallel.pt"
    torch.save(OrderedDict(("module." + k, v) for k, v in sd.items()), parallel)
    assert set(load_state_dict_file(parallel)) == set(sd)
    assert load_network(parallel, arch).fingerprint() == reference.fingerprint()


def test_checkpoint_errors(tmp_path):
    with raises("not found"):
        load_state_dict_file(tmp_path / "absent.pth")
    with raises("is not a file"):
        load_state_dict_file(tmp_path)

    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes(random.Random(0).randbytes(4096))
    with raises(f"cannot read checkpoint {corrupt}"):
        load_state_dict_file(corrupt)
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    with raises(f"cannot read checkpoint {empty}"):
        load_state_dict_file(empty)
    truncated = tmp_path / "truncated.pth"
    torch.save({"w": torch.zeros(100)}, truncated)
    truncated.write_bytes(truncated.read_bytes()[:300])
    with raises(f"cannot read checkpoint {truncated}"):
        load_state_dict_file(truncated)

    strings = tmp_path / "strings.pth"
    torch.save({"conv.0.weight": "eight", "conv.0.bias": "zero"}, strings)
    with raises("entry 'conv.0.weight' is a str, not a tensor"):
        load_state_dict_file(strings)

    obj = tmp_path / "object.pth"
    torch.save({"w": NotATensor()}, obj)
    with raises("holds a non-tensor object") as info:
        load_state_dict_file(obj)
    assert "NotATensor" in str(info.value)
    assert "weights_only=False" not in str(info.value)

    listed = tmp_path / "list.pth"
    torch.save([torch.zeros(2)], listed)
    with raises("holds a list, not a mapping of tensors"):
        load_state_dict_file(listed)

    nothing = tmp_path / "nothing.pth"
    torch.save({}, nothing)
    with raises("holds no tensors"):
        load_state_dict_file(nothing)

    clash = tmp_path / "clash.pth"
    torch.save({"module.w": torch.zeros(1), "w": torch.zeros(1)}, clash)
    with raises("with and without 'module.'"):
        load_state_dict_file(clash)

    wrong = tmp_path / "wrong_arch.pth"
    bad = random_state_dict(parse_arch("s_clear_84x28"))
    bad["conv.0.weight"] = torch.zeros(8, 3, 3, 3)
    torch.save(bad, wrong)
    expected = "wrong_arch.pth: tensor conv.0.weight: expected shape (8, 3, 5, 5), found (8, 3, 3, 3)"
    with raises(expected):
        load_network(wrong, "s_clear_84x28")


# -- torch modules ----------------------------------------------------------------------------


def _randomize_bn(bn: nn.Module, g: torch.Generator):
    n = bn.num_features
    with torch.no_grad():
        bn.running_mean.copy_(torch.randn(n, generator=g))
        bn.running_var.copy_(torch.rand(n, generator=g) * 2 + 0.1)
        if bn.affine:
            bn.weight.copy_(torch.randn(n, generator=g))
            bn.bias.copy_(torch.randn(n, generator=g))


def _compare(model: nn.Module, shape, atol: float, dtype=torch.float32, n=6):
    model = model.to(dtype)
    net = from_module(model, shape)
    model.eval()
    x = torch.rand(n, *shape, dtype=dtype)
    with torch.no_grad():
        expected = model(x).reshape(-1).double()
    got = net(x)
    assert got.dtype == torch.float64
    assert torch.allclose(got, expected, rtol=0, atol=atol), (got - expected).abs().max()
    return net


def test_from_module_folds_batchnorm():
    torch.manual_seed(1)
    g = torch.Generator().manual_seed(2)
    model = nn.Sequential(
        nn.Conv2d(3, 6, 3, stride=2, padding=1),
        nn.BatchNorm2d(6),
        nn.ReLU(),
        nn.Conv2d(6, 4, 3, bias=False),
        nn.Dropout(0.5),
        nn.BatchNorm2d(4, affine=False),
        nn.ReLU(),
        nn.Flatten(),
        nn.Linear(4 * 3 * 5, 10),
        nn.BatchNorm1d(10, eps=1e-3),
        nn.ReLU(),
        nn.Linear(10, 1),
    )
    for m in model:
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            _randomize_bn(m, g)
    model.train()
    net = _compare(model, (3, 10, 14), atol=1e-5)
    assert [type(layer) for layer in net.layers] == [
        Conv2d, ReLU, Conv2d, ReLU, Flatten, Linear, ReLU, Linear,
    ]
    # float64 module: the fold is exact up to rounding
    _compare(model, (3, 10, 14), atol=1e-12, dtype=torch.float64)


def test_from_module_does_not_change_training_mode():
    model = nn.Sequential(nn.Flatten(), nn.Linear(12, 1)).train()
    from_module(model, (3, 2, 2))
    assert model.training


def test_from_module_nested_and_dropped_layers():
    torch.manual_seed(3)
    model = nn.Sequential(
        OrderedDict(
            features=nn.Sequential(
                nn.Identity(),
                nn.Sequential(nn.Conv2d(2, 3, (3, 2), stride=(1, 2), padding=(1, 0)), nn.ReLU()),
                nn.AvgPool2d(2, padding=1),
                nn.Dropout2d(0.3),
            ),
            head=nn.Sequential(
                nn.Flatten(), nn.Dropout(), nn.Linear(3 * 5 * 3, 5), nn.ReLU(inplace=True),
                nn.Linear(5, 1),
            ),
        )
    )
    net = _compare(model, (2, 8, 9), atol=1e-5)
    assert [type(layer) for layer in net.layers] == [
        Conv2d, ReLU, AvgPool2d, Flatten, Linear, ReLU, Linear,
    ]
    assert net.layers[0].stride == (1, 2) and net.layers[0].padding == (1, 0)
    same = nn.Sequential(nn.Conv2d(1, 2, 3, padding="same"), nn.Flatten(), nn.Linear(2 * 4 * 4, 1))
    assert _compare(same, (1, 4, 4), atol=1e-5).layers[0].padding == (1, 1)


class Custom(nn.Module):
    def forward(self, x):
        return x


class SneakyConv(nn.Conv2d):
    def forward(self, x):
        return super().forward(x) * 2


@pytest.mark.parametrize(
    "model, match",
    [
        (nn.Sequential(nn.Flatten(), nn.GELU()), "unsupported layer GELU at 1"),
        (
            nn.Sequential(nn.Sequential(nn.Conv2d(1, 1, 1), nn.ELU())),
            "unsupported layer ELU at 0.1",
        ),
        (
            nn.Sequential(OrderedDict(body=nn.Sequential(Custom()))),
            "unsupported layer Custom at body.0",
        ),
        (nn.Sequential(SneakyConv(1, 1, 1)), "unsupported layer SneakyConv at 0"),
        # not a plain nn.Sequential: traced with torch.fx (tests/test_tracing.py)
        (Custom(), "Custom traced with torch.fx: there is no Conv or Linear layer"),
        (nn.ModuleList([nn.ReLU()]), "ModuleList traced with torch.fx: torch.fx cannot trace it"),
        (nn.Sequential(nn.Conv2d(1, 1, 3, dilation=2)), "Conv2d at 0: dilation=(2, 2) is not"),
        (nn.Sequential(nn.Conv2d(2, 2, 3, groups=2)), "Conv2d at 0: groups=2 is not supported"),
        (
            nn.Sequential(nn.Conv2d(1, 1, 3, padding=1, padding_mode="reflect")),
            "Conv2d at 0: padding_mode='reflect' is not supported",
        ),
        (nn.Sequential(nn.Conv2d(1, 1, 2, padding="same")), "padding='same' with an even kernel"),
        (nn.Sequential(nn.AvgPool2d(2, ceil_mode=True)), "AvgPool2d at 0: ceil_mode=True"),
        (nn.Sequential(nn.AvgPool2d(2, count_include_pad=False)), "count_include_pad=False"),
        (nn.Sequential(nn.AvgPool2d(2, divisor_override=3)), "divisor_override=3"),
        (nn.Sequential(nn.Flatten(0)), "Flatten at 0: start_dim=0"),
        # a BatchNorm with nothing to fold into is a layer of its own (tests/test_layer_kinds.py)
        (nn.Sequential(nn.BatchNorm2d(1)), "the network must end in one output, it ends in shape (1, 4, 4)"),
        (
            nn.Sequential(nn.Conv2d(1, 2, 1), nn.BatchNorm1d(2)),
            "BatchNorm1d at 1 gets a per-sample shape (2, 4, 4)",
        ),
        (nn.Sequential(nn.Conv2d(1, 2, 1), nn.BatchNorm2d(3)), "BatchNorm2d at 1 has 3 features"),
        (
            nn.Sequential(nn.Conv2d(1, 2, 1), nn.BatchNorm2d(2, track_running_stats=False)),
            "no running statistics",
        ),
        (nn.Sequential(nn.Identity(), nn.Dropout()), "no layers left"),
        (
            nn.Sequential(nn.Flatten(), nn.Linear(5, 1)),
            "module does not fit input (1, 4, 4): Linear expects 5 inputs",
        ),
        ("not a module", "needs a torch.nn.Module"),
    ],
)
def test_from_module_refusals(model, match):
    with raises(match):
        from_module(model, (1, 4, 4))


def test_from_module_refuses_hooks():
    model = nn.Sequential(nn.Flatten(), nn.Linear(16, 1))
    model[1].register_forward_hook(lambda mod, inp, out: out * 2)
    with raises("Linear at 1 has forward hooks"):
        from_module(model, (1, 4, 4))


def test_from_module_nan_weight_named():
    model = nn.Sequential(nn.Flatten(), nn.Linear(16, 1))
    with torch.no_grad():
        model[1].weight[0, 3] = float("nan")
    with raises("Linear at 1 weight holds 1 NaN/inf"):
        from_module(model, (1, 4, 4))


def test_network_forward_agrees_with_sequential():
    torch.manual_seed(4)
    model = nn.Sequential(
        nn.Conv2d(3, 5, 3, stride=(2, 1), padding=(0, 2)), nn.ReLU(),
        nn.AvgPool2d((2, 3), stride=(1, 2), padding=(1, 1)), nn.ReLU(),
        nn.Conv2d(5, 4, 2, stride=2), nn.ReLU(),
        nn.Flatten(), nn.Linear(4 * 3 * 5, 6), nn.ReLU(), nn.Linear(6, 1),
    ).double()
    layers = []
    for m in model:
        if isinstance(m, nn.Conv2d):
            layers.append(Conv2d(m.weight, m.bias, m.stride, m.padding))
        elif isinstance(m, nn.Linear):
            layers.append(Linear(m.weight, m.bias))
        elif isinstance(m, nn.AvgPool2d):
            layers.append(AvgPool2d(m.kernel_size, m.stride, m.padding))
        else:
            layers.append(ReLU() if isinstance(m, nn.ReLU) else Flatten())
    net = network_from_layers(layers, (3, 13, 17))
    x = torch.rand(5, 3, 13, 17, dtype=torch.float64)
    with torch.no_grad():
        expected = model(x).reshape(-1)
    assert torch.allclose(net(x), expected, rtol=0, atol=1e-12)
    assert from_module(model, (3, 13, 17)).fingerprint() == net.fingerprint()


# -- fingerprints --------------------------------------------------------------------------------


def test_fingerprint():
    arch = parse_arch(SMALL)
    sd = random_state_dict(arch)
    a, b = arch.build(sd, name="a"), arch.build(dict(sd), name="b")
    assert a.fingerprint() == b.fingerprint() == weights_sha256(a)
    assert len(a.fingerprint()) == 64
    sd2 = dict(sd)
    sd2["fc.0.bias"] = sd["fc.0.bias"].clone()
    sd2["fc.0.bias"][0] = torch.nextafter(sd2["fc.0.bias"][0], torch.tensor(1.0))
    assert arch.build(sd2).fingerprint() != a.fingerprint()
    # same weights, different stride: the structure is part of the digest
    other = StudentArch((2,), (3,), (1,), (4,), (3, 3, 3))
    same_shapes = StudentArch((2,), (3,), (2,), (4,), (3, 3, 3))
    assert other.state_dict_layout() == same_shapes.state_dict_layout()
    sd3 = random_state_dict(other)
    assert other.build(sd3).fingerprint() != same_shapes.build(sd3).fingerprint()


# -- the two real checkpoints -------------------------------------------------------------------

REAL = [
    ("S_clear_84x28.pth", "s_clear_84x28", "student:c=8,16,16;fc=32", 5152),
    ("S_mixed_84x28_w3.pth", "s_mixed_84x28", "student:c=24,48,48;fc=96", 15456),
]


@pytest.mark.parametrize("filename, preset, spec, relus", REAL)
def test_real_checkpoints(filename, preset, spec, relus):
    path = CHECKPOINTS / filename
    if not path.exists():
        pytest.skip(f"{path} not present")
    net = load_network(path, preset)
    by_string = load_network(path, spec)
    assert net.name == path.stem
    assert net.relu_count() == by_string.relu_count() == relus
    assert net.fingerprint() == by_string.fingerprint()

    arch = parse_arch(preset)
    state_dict = torch.load(path, map_location="cpu", weights_only=True)
    ref = torch_student(arch)
    ref.load_state_dict({k: v.double() for k, v in state_dict.items()})
    g = torch.Generator().manual_seed(5)
    x = torch.rand(8, *arch.input_shape, generator=g, dtype=torch.float64)
    with torch.no_grad():
        expected = ref(x).reshape(-1)
    assert torch.allclose(net(x), expected, rtol=0, atol=1e-12)
    assert torch.allclose(by_string(x), expected, rtol=0, atol=1e-12)
    assert from_module(ref, arch.input_shape).fingerprint() == net.fingerprint()


# -- hostile state dicts and checkpoints -----------------------------------------------------------


BAD_VALUES = [  # (label, a maker of the value for conv.0.bias of SMALL, expected message)
    ("sparse_coo", lambda: torch.zeros(2).to_sparse(),
     "tensor conv.0.bias is a sparse tensor (layout torch.sparse_coo)"),
    ("sparse_csr", lambda: torch.zeros(2, 2).to_sparse_csr(),
     "tensor conv.0.bias is a sparse tensor (layout torch.sparse_csr)"),
    ("meta", lambda: torch.empty(2, device="meta"), "tensor conv.0.bias is a meta tensor (a shape without data)"),
    ("quantized", lambda: torch.quantize_per_tensor(torch.zeros(2), 0.1, 0, torch.qint8),
     "tensor conv.0.bias is a quantized tensor (dtype torch.qint8)"),
    ("nested", lambda: torch.nested.nested_tensor([torch.zeros(1), torch.zeros(1)]),
     "tensor conv.0.bias is a nested tensor"),
    ("int32", lambda: torch.zeros(2, dtype=torch.int32),
     "tensor conv.0.bias has dtype torch.int32, expected a floating-point"),
    ("bool", lambda: torch.zeros(2, dtype=torch.bool),
     "tensor conv.0.bias has dtype torch.bool, expected a floating-point"),
    ("complex", lambda: torch.zeros(2, dtype=torch.complex64), "tensor conv.0.bias has dtype torch.complex64"),
    ("nan", lambda: torch.tensor([0.0, float("nan")]), "tensor conv.0.bias holds 1 NaN/inf value(s) of 2"),
    ("inf", lambda: torch.tensor([float("inf"), 0.0]), "tensor conv.0.bias holds 1 NaN/inf value(s) of 2"),
    ("requires_grad", lambda: torch.zeros(2, requires_grad=True), "tensor conv.0.bias requires grad"),
    ("parameter", lambda: nn.Parameter(torch.zeros(2)), "tensor conv.0.bias requires grad"),
    ("none", lambda: None, "tensor conv.0.bias is a NoneType, not a tensor"),
    ("dict", lambda: {"a": torch.zeros(2)}, "tensor conv.0.bias is a dict, not a tensor"),
]
IN_FILES = [b for b in BAD_VALUES if b[0] not in ("none", "dict")]  # the file loader names those


def _with_bad_bias(make):
    sd = random_state_dict(parse_arch(SMALL))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # sparse CSR, nested, quantized: beta/deprecated
        sd["conv.0.bias"] = make()
    return sd


@pytest.mark.parametrize("label, make, match", BAD_VALUES, ids=[b[0] for b in BAD_VALUES])
def test_bad_tensor_kinds_in_a_state_dict_are_one_line(label, make, match):
    with raises(match):
        from_state_dict(_with_bad_bias(make), SMALL)


@pytest.mark.parametrize("label, make, match", IN_FILES, ids=[b[0] for b in IN_FILES])
def test_bad_tensor_kinds_in_a_checkpoint_file_are_one_line(tmp_path, label, make, match):
    path = tmp_path / f"{label}.pt"
    torch.save(_with_bad_bias(make), path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        with raises(f"{label}.pt: {match}"):
            load_network(path, SMALL)


def test_wrong_shape_in_a_checkpoint_of_another_dtype(tmp_path):
    sd = random_state_dict(parse_arch(SMALL))
    sd["fc.0.weight"] = torch.zeros(4, 7, dtype=torch.float16)
    path = tmp_path / "half.pt"
    torch.save(sd, path)
    with raises("half.pt: tensor fc.0.weight: expected shape (4, 18), found (4, 7)"):
        load_network(path, SMALL)


def test_hostile_keys_are_escaped_and_listed_briefly(tmp_path):
    sd = random_state_dict(parse_arch(SMALL))
    sd["\x1b[31mevil\nkey"] = torch.zeros(1)
    with raises("unexpected '\\x1b[31mevil\\nkey'"):
        from_state_dict(sd, SMALL)
    path = tmp_path / "evil.pt"
    torch.save({"\x1b]0;title\x07": [1]}, path)
    with raises("entry '\\x1b]0;title\\x07' is a list, not a tensor"):
        load_state_dict_file(path)
    many = random_state_dict(parse_arch(SMALL))
    many.update({f"extra.{i}": torch.zeros(1) for i in range(5000)})
    with raises("unexpected extra.0, extra.1") as info:
        from_state_dict(many, SMALL)
    assert "(and 4994 more)" in str(info.value) and len(str(info.value)) < 400


def test_network_error_is_always_one_printable_line():
    e = NetworkError("bad\nkey \x1b[31m \u202e end")
    assert str(e) == "bad key \\x1b[31m \\u202e end"
    assert pickle.loads(pickle.dumps(e)).args == e.args


@pytest.mark.parametrize("obj, match", [
    (torch.zeros(3), "holds a Tensor, not a mapping of tensors"),
    (None, "holds a NoneType, not a mapping of tensors"),
    (7, "holds a int, not a mapping of tensors"),
    ((torch.zeros(1),), "holds a tuple, not a mapping of tensors"),
    ({"conv": {"0": {"weight": torch.zeros(1)}}}, "entry 'conv' is a dict, not a tensor"),
    ({"state_dict": [torch.zeros(1)]}, "entry 'state_dict' is a list, not a tensor"),
    ({"state_dict": {"state_dict": {"w": torch.zeros(1)}}}, "entry 'state_dict' is a dict, not a tensor"),
    ({1: torch.zeros(1)}, "has a non-string key 1 (int)"),
])
def test_checkpoint_top_level_shapes(tmp_path, obj, match):
    path = tmp_path / "odd.pt"
    torch.save(obj, path)
    with raises(match):
        load_state_dict_file(path)


class _Exploit:
    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def test_malicious_pickles_are_refused_without_running(tmp_path):
    marker = tmp_path / "marker"
    good = random_state_dict(parse_arch(SMALL))
    zipped = tmp_path / "malicious.pt"
    torch.save({**good, "fc.2.bias": _Exploit(f"touch {marker}")}, zipped)
    raw = tmp_path / "malicious_raw.pt"
    raw.write_bytes(pickle.dumps({**good, "fc.2.bias": _Exploit(f"touch {marker}")}, protocol=2))
    top = tmp_path / "malicious_top.pt"
    torch.save(_Exploit(f"touch {marker}"), top)
    for path in (zipped, raw, top):
        with raises(f"{path}"):
            load_network(path, SMALL)
    with raises("holds a non-tensor object") as info:
        load_state_dict_file(zipped)
    assert "system" in str(info.value)
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_checkpoints_of_every_pickle_protocol_load(tmp_path, protocol):
    """torch.save(sd, f, pickle_protocol=4) is a valid checkpoint (issue 21): its pickle is
    rewritten to protocol 2 for the weights-only loader, with the same tensors, dtypes,
    strides and shared storages, memo entries past 255 included."""
    arch = parse_arch(SMALL)
    sd = OrderedDict(random_state_dict(arch))
    sd["extra.half"] = torch.arange(6, dtype=torch.float16).reshape(2, 3).t()  # not contiguous
    sd["extra.alias"] = sd["fc.0.bias"]
    sd.update((f"many.{i}", torch.full((2,), float(i))) for i in range(150))  # > 256 memo entries
    path = tmp_path / f"p{protocol}.pt"
    torch.save(sd, path, pickle_protocol=protocol)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch warns of protocols it was not written for
        got = load_state_dict_file(path)
    assert list(got) == list(sd)
    for key, want in sd.items():
        assert torch.equal(got[key], want) and got[key].dtype == want.dtype, key
        assert got[key].stride() == want.stride(), key
    assert got["extra.alias"].data_ptr() == got["fc.0.bias"].data_ptr()
    plain = tmp_path / f"net{protocol}.pt"
    torch.save(random_state_dict(arch), plain, pickle_protocol=protocol)
    assert load_network(plain, SMALL).fingerprint() == arch.build(random_state_dict(arch)).fingerprint()


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_a_rewritten_pickle_refuses_what_weights_only_refuses(tmp_path, protocol):
    """The rewrite to protocol 2 keeps every global as it is: code is refused by name and
    never runs; a construct with no protocol 2 form the loader reads is one clear line."""
    marker = tmp_path / "marker"
    good = random_state_dict(parse_arch(SMALL))
    evil = tmp_path / "evil.pt"
    torch.save({**good, "fc.2.bias": _Exploit(f"touch {marker}")}, evil, pickle_protocol=protocol)
    with raises("holds a non-tensor object") as info:
        load_state_dict_file(evil)
    assert "system" in str(info.value)
    top = tmp_path / "top.pt"
    torch.save(_Exploit(f"touch {marker}"), top, pickle_protocol=protocol)
    with raises(f"checkpoint {top}"):
        load_state_dict_file(top)
    assert not marker.exists()
    legacy = tmp_path / "legacy.pt"
    torch.save(good, legacy, pickle_protocol=protocol, _use_new_zipfile_serialization=False)
    if protocol <= 3:  # what torch's weights-only loader reads in its legacy format
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's note on protocol 3
            assert set(load_state_dict_file(legacy)) == set(good)
    else:
        with raises(f"torch's legacy (not zip) format with pickle protocol {protocol}"):
            load_state_dict_file(legacy)
    if protocol >= 4:
        with_set = tmp_path / "set.pt"
        torch.save({"w": torch.zeros(1), "tags": {1, 2}}, with_set, pickle_protocol=protocol)
        with raises(f"cannot read checkpoint {with_set} (pickle protocol {protocol}): opcode ADDITEMS"):
            load_state_dict_file(with_set)


def test_a_global_named_by_a_computed_value_is_refused(tmp_path):
    """STACK_GLOBAL of anything but two strings cannot be spelt as a checked GLOBAL."""
    import pickletools

    buf = io.BytesIO()
    torch.save({"w": torch.zeros(1)}, buf, pickle_protocol=4)
    zf = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    name = next(n for n in zf.namelist() if n.endswith("/data.pkl"))
    # STACK_GLOBAL of the string 'os' and a tuple ('system',) made on the stack
    hostile = b"\x80\x04\x8c\x02os(\x8c\x06systemt\x93."
    assert [op.name for op, _, _ in pickletools.genops(hostile)][-2:] == ["STACK_GLOBAL", "STOP"]
    bad = tmp_path / "computed.pt"
    with zipfile.ZipFile(bad, "w") as out:
        for info in zf.infolist():
            out.writestr(info.filename, hostile if info.filename == name else zf.read(info))
    with raises(f"cannot read checkpoint {bad} (pickle protocol 4): a global named by a computed value"):
        load_state_dict_file(bad)


def test_files_that_are_not_checkpoints(tmp_path):
    import numpy as np

    npz = tmp_path / "frames.npz"
    np.savez(npz, clear=np.zeros(3))
    text = tmp_path / "notes.pt"
    text.write_text("conv.0.weight = 1\n")
    empty_zip = tmp_path / "empty.pt"
    with zipfile.ZipFile(empty_zip, "w"):
        pass
    plain_pickle = tmp_path / "plain.pkl"
    plain_pickle.write_bytes(pickle.dumps({"w": 1.0}, protocol=2))
    for path in (npz, text, empty_zip, plain_pickle):
        with raises(f"checkpoint {path}"):
            load_state_dict_file(path)


def test_checkpoint_that_inflates_past_the_memory_limit(tmp_path, monkeypatch):
    buf = io.BytesIO()
    torch.save({"w": torch.zeros(2**20)}, buf)  # 4 MiB of zeros
    src = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    bomb = tmp_path / "bomb.pt"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:  # torch reads deflated members
        for info in src.infolist():
            z.writestr(info.filename, src.read(info.filename))
    assert bomb.stat().st_size < 64 * 1024
    assert load_state_dict_file(bomb)["w"].numel() == 2**20
    monkeypatch.setattr(sensopt.core.params, "memory_limit", lambda: 2**20)
    with raises(f"checkpoint {bomb} unpacks to 0.00391 GiB, over the memory limit of 0.000977 GiB"):
        load_state_dict_file(bomb)


def test_unsupported_layers_and_bad_records_in_memory():
    with raises("unsupported layer Conv2d at 1 (torch.nn.modules.conv.Conv2d)"):
        Network((Flatten(), nn.Conv2d(1, 1, 1)), (1, 1, 1))
    with raises("unsupported layer str at 0"):
        network_from_layers(["relu"], (1, 1, 1))
    import numpy as np

    with raises("Linear at 1 weight is a ndarray, not a tensor"):
        network_from_layers([Flatten(), Linear(np.zeros((1, 4)), torch.zeros(1))], (1, 2, 2))
    with raises("Linear at 1 bias is a sparse tensor"):
        network_from_layers([Flatten(), Linear(torch.zeros(1, 4), torch.zeros(1).to_sparse())], (1, 2, 2))
    with raises("Linear at 1 weight is a meta tensor"):
        from_module(nn.Sequential(nn.Flatten(), nn.Linear(4, 1, device="meta")), (1, 2, 2))


# ------------------------------------------------------------------ layer records check themselves


W4 = torch.zeros(2, 3, 3, 3, dtype=torch.float64)
B2 = torch.zeros(2, dtype=torch.float64)


@pytest.mark.parametrize("make, match", [
    (lambda: Conv2d(W4, B2, (0, 1)), "Conv2d stride must be whole numbers >= 1"),
    (lambda: Conv2d(W4, B2, 1, (-1, 0)), "Conv2d padding must be whole numbers >= 0"),
    (lambda: Conv2d(W4, B2, 1.5), "Conv2d stride"),
    (lambda: Conv2d(W4, B2, "2"), "Conv2d stride"),
    (lambda: Conv2d(torch.zeros(2, 3, 0, 3, dtype=torch.float64), B2), "sizes >= 1"),
    (lambda: Conv2d(W4, torch.zeros(3, dtype=torch.float64)), "Conv2d bias has shape (3,), for 2 outputs"),
    (lambda: Linear(torch.zeros(2, 3, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)), "Linear bias"),
    (lambda: Linear(torch.zeros(2, 3, 1, dtype=torch.float64), B2), "Linear weight must have 2 dimensions"),
    (lambda: AvgPool2d((0, 0), (1, 1)), "AvgPool2d kernel must be whole numbers >= 1"),
    (lambda: AvgPool2d((2, 2), (0, 1)), "AvgPool2d stride"),
    (lambda: AvgPool2d((2, 2), (1, 1), (-1, 0)), "AvgPool2d padding"),
    (lambda: AvgPool2d((2, 2), (1, 1), (2, 0)), "more than half its kernel"),
    (lambda: MaxPool2d((2, 2), 0), "MaxPool2d stride"),
    (lambda: MaxPool2d((0, 2), (1, 1)), "MaxPool2d kernel"),
])
def test_layer_records_refuse_strides_kernels_and_pads_out_of_range(make, match):
    """A stride of 0 divided by zero in out_shape and a negative pad reached F.conv2d: every
    reader (state dicts, modules, ONNX, traces) builds these records, so they check themselves."""
    with raises(match):
        make()


def test_a_network_whose_sample_does_not_fit_the_memory_rule(monkeypatch):
    monkeypatch.setattr(sensopt.core.params, "memory_limit", lambda: 2**20)
    conv = Conv2d(torch.zeros(1, 1, 1, 1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64), 1, 200)
    with raises("the output of layer 0 (Conv2d), one sample of shape (1, 401, 401)"):
        Network((conv,), (1, 1, 1))
    with raises("the input, one sample of shape (1, 400, 400)"):
        Network((Flatten(), Linear(torch.zeros(1, 160000, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))),
                (1, 400, 400))
