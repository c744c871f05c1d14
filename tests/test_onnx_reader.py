"""ONNX files read into Networks: round trips with identical bounds, PilotNet, every refusal."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from sensopt import cli  # noqa: E402
from sensopt.network.architecture import parse_arch  # noqa: E402
from sensopt.bounds import bound_family  # noqa: E402
from sensopt.captures import captures_from_arrays, write_captures  # noqa: E402
from sensopt.family import make_family  # noqa: E402
from sensopt.network import (AvgPool2d, Conv2d, Linear, MaxPool2d, NetworkError, from_module,  # noqa: E402
                                   from_state_dict, load_model, load_network)
from sensopt.network.onnx_reader import read_onnx  # noqa: E402
from sensopt.core.provenance import file_sha256  # noqa: E402
from sensopt.network.tracing import from_traced  # noqa: E402
from helpers import (NORMALISATIONS, Normalised, PilotNet, SmallPilotNet, export_onnx,  # noqa: E402
                     cli_inputs, one_line_error, state_dict)  # noqa: E402

CHECKPOINTS = Path(__file__).resolve().parents[2] / "shared" / "peer-checkpoints"


def raises(match, fn, *args):
    return one_line_error(match, fn, *args, exc=NetworkError)


def _family(shape, poses=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    clear = torch.rand(poses, *shape, generator=g, dtype=torch.float64)
    cond = (0.5 * clear + 0.4).clamp(0, 1)
    return make_family(clear, cond, "fog")


def _same_bounds(a, b):
    ba, bb = (bound_family(n, _family(a.input_shape), pieces=3) for n in (a, b))
    for key in ("lo", "hi", "lin_lo", "lin_hi", "f0", "f1"):
        assert np.array_equal(getattr(ba, key), getattr(bb, key)), key
    assert ba.margin == bb.margin


# -- (a) the seed students round-trip with identical bounds ---------------------------------------

def _students():
    out = [(preset, None) for preset in ("s_clear_84x28", "s_mixed_84x28")]
    for fname, preset in (("S_clear_84x28.pth", "s_clear_84x28"), ("S_mixed_84x28_w3.pth", "s_mixed_84x28")):
        out.append((preset, CHECKPOINTS / fname))
    return out


@pytest.mark.parametrize("preset, checkpoint", _students(),
                         ids=["clear-random", "mixed-random", "clear-peer", "mixed-peer"])
def test_students_round_trip_with_identical_bounds(preset, checkpoint, tmp_path):
    if checkpoint is not None and not checkpoint.exists():
        pytest.skip(f"{checkpoint} not present")
    arch = parse_arch(preset)
    sd = state_dict(preset) if checkpoint is None else torch.load(checkpoint, map_location="cpu",
                                                                  weights_only=True)
    direct = from_state_dict(sd, arch, name="s")
    module = arch.torch_module()
    module.load_state_dict(sd)
    path = tmp_path / "student.onnx"
    export_onnx(module, arch.input_shape, path, dynamic_batch=checkpoint is not None)
    read = read_onnx(path)
    assert read.name == "student"
    assert [type(x) for x in read.layers] == [type(x) for x in direct.layers]
    assert read.fingerprint() == direct.fingerprint()  # float32 weights: float64 exactly
    x = torch.rand(5, *arch.input_shape, dtype=torch.float64)
    assert torch.equal(read(x), direct(x))
    _same_bounds(read, direct)


# -- (b) PilotNet: traced and exported, the same function -----------------------------------------

@pytest.mark.parametrize("dynamic_batch", [False, True])
def test_pilotnet_traced_and_exported_agree(dynamic_batch, tmp_path):
    torch.manual_seed(0)
    module = PilotNet().eval()
    path = tmp_path / "pilot.onnx"
    export_onnx(module, PilotNet.input_shape, path, dynamic_batch)
    from_onnx = read_onnx(path)
    traced = from_traced(module, PilotNet.input_shape)
    assert from_onnx.describe() == traced.describe() == (
        "Conv2d(3,24,5x5,s2) ReLU Conv2d(24,36,5x5,s2) ReLU Conv2d(36,48,5x5,s2) ReLU "
        "Conv2d(48,64,3x3,s1) ReLU Conv2d(64,64,3x3,s1) ReLU Flatten Linear(1152,100) ReLU "
        "Linear(100,50) ReLU Linear(50,10) ReLU Linear(10,1)")
    x = torch.rand(4, *PilotNet.input_shape, dtype=torch.float64) * 255
    with torch.no_grad():
        expected = module.double()(x).reshape(-1)
    module.float()
    for net in (from_onnx, traced):
        assert torch.allclose(net(x), expected, rtol=0, atol=1e-12)
    assert from_onnx.fingerprint() == traced.fingerprint()  # the same folds, in one place


@pytest.mark.parametrize("how", NORMALISATIONS)
def test_both_readers_fold_the_same_normalisations(how, tmp_path):
    """The module exported (BatchNorm after the Conv fused by the exporter, a BatchNorm on
    the input kept as a BatchNormalization node) and traced: the same function, up to the
    float32 rounding of the exporter's fused Conv weights."""
    torch.manual_seed(9)
    module = Normalised(how).eval()
    path = tmp_path / "n.onnx"
    export_onnx(module, (3, 7, 9), path)
    a, b = read_onnx(path), from_traced(module, (3, 7, 9))
    x = torch.rand(6, 3, 7, 9, dtype=torch.float64) * 255
    assert torch.allclose(a(x), b(x), rtol=1e-5, atol=1e-6)
    if how == "bn":
        assert any(n.op_type == "BatchNormalization" for n in onnx.load(str(path)).graph.node)


def test_onnxruntime_agrees_with_the_network_read(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(1)
    module = SmallPilotNet().eval()
    path = tmp_path / "small.onnx"
    export_onnx(module, SmallPilotNet.input_shape, path, dynamic_batch=True)
    x = np.random.default_rng(0).uniform(0, 255, (3, *SmallPilotNet.input_shape)).astype(np.float32)
    (y,) = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x})
    got = read_onnx(path)(torch.from_numpy(x).double()).numpy()
    assert np.allclose(got, y.reshape(-1), rtol=1e-4, atol=1e-5)


# -- hand-built graphs: what is read, checked against onnxruntime ---------------------------------

def _save(tmp_path, nodes, inits, in_shape=(1, 1, 4, 4), out_shape=(1, 1), opset=13,
          name="m.onnx", inputs=None, outputs=None):
    graph = helper.make_graph(
        nodes, "g",
        inputs or [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(in_shape))],
        outputs or [helper.make_tensor_value_info("y", TensorProto.FLOAT, list(out_shape))],
        initializer=[numpy_helper.from_array(np.asarray(v), k) for k, v in inits.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    path = tmp_path / name
    onnx.save(model, str(path))
    return path


def _f32(*shape, seed=0):
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


def _check_runtime(path, in_shape, atol=1e-5):
    ort = pytest.importorskip("onnxruntime")
    x = np.random.default_rng(7).uniform(size=(1, *in_shape[1:])).astype(np.float32)
    (y,) = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x})
    net = read_onnx(path)
    got = net(torch.from_numpy(x).double()).numpy()
    assert np.allclose(got, y.reshape(-1), rtol=1e-5, atol=atol), (got, y)
    return net


def _conv_head(extra_nodes=(), conv_in="x", conv_attrs=None, c=2, k=3):
    """Nodes: [extra] Conv(2 ch) Relu Flatten Gemm(.,1); inits for them."""
    conv_attrs = conv_attrs or {}
    nodes = list(extra_nodes) + [
        helper.make_node("Conv", [conv_in, "W", "B"], ["c"], name="conv", kernel_shape=[k, k], **conv_attrs),
        helper.make_node("Relu", ["c"], ["r"], name="relu"),
        helper.make_node("Flatten", ["r"], ["f"], name="flat"),
        helper.make_node("Gemm", ["f", "G", "H"], ["y"], name="fc", transB=1),
    ]
    return nodes


def test_per_channel_normalisation_batchnorm_and_pools(tmp_path):
    # (x - mean) / std per channel, Conv, BatchNormalization (folded), MaxPool, AveragePool
    # with count_include_pad=1 and pads, Flatten, MatMul + Add, Dropout, Identity
    mean = np.array([0.4, 0.5, 0.6], np.float32).reshape(1, 3, 1, 1)
    std = np.array([0.2, 0.25, 0.3], np.float32).reshape(3, 1, 1)
    nodes = [
        helper.make_node("Sub", ["x", "mean"], ["n1"], name="sub"),
        helper.make_node("Constant", [], ["std"], value=numpy_helper.from_array(std)),
        helper.make_node("Div", ["n1", "std"], ["n2"], name="div"),
        helper.make_node("Conv", ["n2", "W"], ["c"], name="conv", kernel_shape=[3, 3], strides=[1, 2]),
        helper.make_node("BatchNormalization", ["c", "g", "b", "m", "v"], ["bn"], name="bn", epsilon=1e-3),
        helper.make_node("Relu", ["bn"], ["r"]),
        helper.make_node("MaxPool", ["r"], ["p"], kernel_shape=[2, 2], strides=[1, 1], pads=[1, 1, 1, 1]),
        helper.make_node("AveragePool", ["p"], ["q"], kernel_shape=[3, 3], strides=[2, 2],
                         pads=[1, 1, 1, 1], count_include_pad=1),
        helper.make_node("Dropout", ["q"], ["d"]),
        helper.make_node("Identity", ["d"], ["i"]),
        helper.make_node("Flatten", ["i"], ["f"]),
        helper.make_node("MatMul", ["f", "M"], ["mm"]),
        helper.make_node("Add", ["mm", "A"], ["y"]),
    ]
    inits = {"mean": mean, "W": _f32(4, 3, 3, 3), "g": _f32(4, seed=1), "b": _f32(4, seed=2),
             "m": _f32(4, seed=3), "v": np.abs(_f32(4, seed=4)) + 0.1,
             "M": _f32(4 * 4 * 4, 1, seed=5), "A": _f32(1, seed=6)}
    path = _save(tmp_path, nodes, inits, in_shape=(1, 3, 9, 13))
    net = _check_runtime(path, (1, 3, 9, 13))
    assert [type(x).__name__ for x in net.layers] == [
        "Conv2d", "ReLU", "MaxPool2d", "AvgPool2d", "Flatten", "Linear"]
    assert isinstance(net.layers[2], MaxPool2d) and isinstance(net.layers[3], AvgPool2d)
    assert net.layers[3].padding == (1, 1)


def test_scale_only_normalisation_folds_into_a_padded_conv(tmp_path):
    nodes = _conv_head([helper.make_node("Mul", ["x", "s"], ["n"], name="scale")], conv_in="n",
                       conv_attrs={"pads": [1, 1, 1, 1]})
    inits = {"s": np.float32(1 / 255), "W": _f32(2, 1, 3, 3), "B": _f32(2), "G": _f32(1, 32), "H": _f32(1)}
    path = _save(tmp_path, nodes, inits)
    net = _check_runtime(path, (1, 1, 4, 4))
    assert isinstance(net.layers[0], Conv2d) and net.layers[0].padding == (1, 1)


def test_shift_after_flatten_folds_into_the_first_gemm_per_element(tmp_path):
    nodes = [
        helper.make_node("Flatten", ["x"], ["f"]),
        helper.make_node("Sub", ["f", "mu"], ["n"]),        # per-element mean
        helper.make_node("Sub", ["one", "n"], ["n2"]),      # constant first: 1 - n
        helper.make_node("Gemm", ["n2", "G", "H"], ["g"], alpha=0.5, beta=2.0),  # transB 0
        helper.make_node("Relu", ["g"], ["r"]),
        helper.make_node("Gemm", ["r", "G2"], ["o"], transB=1),
        helper.make_node("Mul", ["o", "k"], ["y"]),         # an output scale: folded
    ]
    inits = {"mu": _f32(16), "one": np.float32(1.0), "G": _f32(16, 5), "H": _f32(5),
             "G2": _f32(1, 5), "k": np.float32(-3.0)}
    net = _check_runtime(_save(tmp_path, nodes, inits), (1, 1, 4, 4))
    assert [type(x) for x in net.layers][-1] is Linear


def test_squeezed_output_and_reshape_targets(tmp_path):
    nodes = _conv_head(c=2)[:-1] + [
        helper.make_node("Gemm", ["f", "G", "H"], ["g"], transB=1),
        helper.make_node("Constant", [], ["axes"], value_ints=[1]),
        helper.make_node("Squeeze", ["g", "axes"], ["y"]),
    ]
    nodes[2] = helper.make_node("Reshape", ["r", "shape"], ["f"])
    inits = {"W": _f32(2, 1, 3, 3), "B": _f32(2), "G": _f32(1, 8), "H": _f32(1),
             "shape": np.array([0, -1], np.int64)}
    path = _save(tmp_path, nodes, inits, out_shape=(1,))
    assert read_onnx(path).describe() == "Conv2d(1,2,3x3,s1) ReLU Flatten Linear(8,1)"
    _check_runtime(path, (1, 1, 4, 4))


# -- (c) refusals ---------------------------------------------------------------------------------

def _simple(tmp_path, middle, inits=None, **kw):
    """x -> Flatten -> [middle nodes reading 'f', writing 'm'] -> Gemm(16 -> 1) -> y"""
    nodes = [helper.make_node("Flatten", ["x"], ["f"], name="flat")] + list(middle) + [
        helper.make_node("Gemm", ["m", "G"], ["y"], name="fc", transB=1)]
    return _save(tmp_path, nodes, {"G": _f32(1, 16), **(inits or {})}, **kw)


def test_unsupported_op_is_named_with_type_name_and_position(tmp_path):
    path = _simple(tmp_path, [helper.make_node("Elu", ["f"], ["m"], name="squash")])
    msg = raises("unsupported Elu 'squash' (node 1)", read_onnx, path)
    assert msg.startswith("m.onnx: ")
    path = _simple(tmp_path, [helper.make_node("Relu", ["f"], ["m"], domain="com.example")])
    raises("unsupported Relu (node 1) from the op domain 'com.example'", read_onnx, path)


def test_skips_that_are_not_identity_skips_after_a_layer_are_refused(tmp_path):
    """An identity skip x + F(x) is a Residual record (tests/test_activations.py); a skip from
    before the first Conv/Linear, and a skip with a layer of its own, are refused by name."""
    nodes = [helper.make_node("Relu", ["f"], ["r"], name="relu"),
             helper.make_node("Add", ["f", "r"], ["m"], name="skip")]
    raises("a skip connection from before the first Conv or Linear layer", read_onnx, _simple(tmp_path, nodes))
    # a projection shortcut P(x) + F(x) reads (tests/test_activations.py); two branches with activations do not
    nodes = [helper.make_node("Flatten", ["x"], ["f"]), helper.make_node("Gemm", ["f", "A"], ["a"], transB=1),
             helper.make_node("Relu", ["a"], ["r"]), helper.make_node("Gemm", ["a", "B"], ["p"], transB=1),
             helper.make_node("Relu", ["p"], ["q"]), helper.make_node("Add", ["r", "q"], ["m"], name="both"),
             helper.make_node("Gemm", ["m", "G"], ["y"], transB=1)]
    raises("Add 'both' (node 5): adds two branches that both have activations", read_onnx,
           _save(tmp_path, nodes, {"A": _f32(4, 16), "B": _f32(4, 4), "G": _f32(1, 4)}))
    # a third tensor read from a branch's middle is refused
    nodes = [helper.make_node("Flatten", ["x"], ["f"]), helper.make_node("Gemm", ["f", "A"], ["a"], transB=1),
             helper.make_node("Relu", ["a"], ["r"]), helper.make_node("Gemm", ["a", "B"], ["p"], transB=1),
             helper.make_node("Relu", ["p"], ["q"]), helper.make_node("Gemm", ["p", "B"], ["t"], transB=1),
             helper.make_node("Add", ["r", "t"], ["m"]), helper.make_node("Gemm", ["m", "G"], ["y"], transB=1)]
    msg = raises("Gemm (node 5) reads 'p', not the output of the node before it ('r')", read_onnx,
                 _save(tmp_path, nodes, {"A": _f32(4, 16), "B": _f32(4, 4), "G": _f32(1, 4)}))
    assert "P(x) + F(x)" in msg


def test_non_chain_graph_is_refused(tmp_path):
    # the Gemm reads the Flatten's output although a Relu consumed it: a branch
    nodes = [helper.make_node("Flatten", ["x"], ["f"]), helper.make_node("Relu", ["f"], ["r"]),
             helper.make_node("Gemm", ["f", "G"], ["y"], name="fc", transB=1)]
    path = _save(tmp_path, nodes, {"G": _f32(1, 16)})
    raises("Gemm 'fc' (node 2) reads 'f', not the output of the node before it ('r')", read_onnx, path)
    # a dead end: the graph output is not the last tensor
    nodes = [helper.make_node("Flatten", ["x"], ["f"]), helper.make_node("Gemm", ["f", "G"], ["y"], transB=1),
             helper.make_node("Relu", ["y"], ["z"])]
    raises("the graph output 'y' is not the last tensor computed ('z')", read_onnx,
           _save(tmp_path, nodes, {"G": _f32(1, 16)}))
    # two inputs, two outputs
    two = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 1, 4, 4]) for n in ("x", "x2")]
    raises("the graph has 2 inputs ('x', 'x2')", read_onnx, _simple(tmp_path, [
        helper.make_node("Identity", ["f"], ["m"])], inputs=two))
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 1]) for n in ("y", "m")]
    raises("the graph has 2 outputs", read_onnx, _simple(tmp_path, [
        helper.make_node("Identity", ["f"], ["m"])], outputs=outs))


def test_padded_conv_with_a_shift_is_refused(tmp_path):
    nodes = _conv_head([helper.make_node("Sub", ["x", "mu"], ["n"], name="center")], conv_in="n",
                       conv_attrs={"pads": [1, 1, 1, 1]})
    inits = {"mu": np.float32(0.5), "W": _f32(2, 1, 3, 3), "B": _f32(2), "G": _f32(1, 32), "H": _f32(1)}
    msg = raises("Conv 'conv' (node 1): the input normalisation shifts the input", read_onnx,
                 _save(tmp_path, nodes, inits))
    assert "border" in msg
    # the same shift before an unpadded Conv folds exactly
    nodes = _conv_head([helper.make_node("Sub", ["x", "mu"], ["n"])], conv_in="n")
    inits["G"] = _f32(1, 8)
    _check_runtime(_save(tmp_path, nodes, inits), (1, 1, 4, 4))


def test_non_scalar_output_is_refused(tmp_path):
    nodes = [helper.make_node("Flatten", ["x"], ["f"]), helper.make_node("Gemm", ["f", "G"], ["y"], transB=1)]
    path = _save(tmp_path, nodes, {"G": _f32(3, 16)}, out_shape=(1, 3))
    raises("the network must end in one output, it ends in shape (3,)", read_onnx, path)


def test_nan_initializer_is_refused(tmp_path):
    g = _f32(1, 16)
    g[0, 3] = np.nan
    nodes = [helper.make_node("Flatten", ["x"], ["f"]), helper.make_node("Gemm", ["f", "G"], ["y"], transB=1)]
    raises("initializer 'G' holds 1 NaN/inf value(s) of 16", read_onnx, _save(tmp_path, nodes, {"G": g}))


def test_missing_onnx_package_names_the_extra(tmp_path, monkeypatch):
    path = _simple(tmp_path, [helper.make_node("Identity", ["f"], ["m"])])
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx raises ImportError
    monkeypatch.setitem(sys.modules, "onnx.numpy_helper", None)
    raises("reading ONNX files needs the onnx package: pip install 'sensopt[onnx]'", read_onnx, path)
    raises("pip install 'sensopt[onnx]'", load_network, path)


@pytest.mark.parametrize("node, inits, match", [
    (helper.make_node("Conv", ["x", "W"], ["c"], kernel_shape=[3, 3], group=2, name="cv"),
     {"W": _f32(2, 1, 3, 3)}, "Conv 'cv' (node 0): group=2 is not supported"),
    (helper.make_node("Conv", ["x", "W"], ["c"], kernel_shape=[3, 3], dilations=[2, 2]),
     {"W": _f32(2, 1, 3, 3)}, "dilations=[2, 2] is not supported"),
    (helper.make_node("Conv", ["x", "W"], ["c"], kernel_shape=[3, 3], pads=[1, 1, 0, 0]),
     {"W": _f32(2, 1, 3, 3)}, "asymmetric pads [1, 1, 0, 0]"),
    (helper.make_node("Conv", ["x", "W"], ["c"], kernel_shape=[3, 3], auto_pad="SAME_UPPER"),
     {"W": _f32(2, 1, 3, 3)}, "auto_pad=SAME_UPPER is not supported"),
    (helper.make_node("Conv", ["x", "W"], ["c"], kernel_shape=[3, 3], foo=1),
     {"W": _f32(2, 1, 3, 3)}, "attribute 'foo' is not supported"),
    (helper.make_node("AveragePool", ["x"], ["c"], kernel_shape=[3, 3], pads=[1, 1, 1, 1]),
     {}, "count_include_pad=0 with pads [1, 1]"),
    (helper.make_node("AveragePool", ["x"], ["c"], kernel_shape=[2, 2], ceil_mode=1),
     {}, "ceil_mode=1 is not supported"),
    (helper.make_node("MaxPool", ["x"], ["c"], kernel_shape=[2, 2], dilations=[2, 2]),
     {}, "dilations=[2, 2] is not supported"),
    (helper.make_node("BatchNormalization", ["x", "g", "g", "g", "g"], ["c"], name="bn0", training_mode=1),
     {"g": np.ones(1, np.float32)}, "BatchNormalization 'bn0' (node 0): training_mode=1"),
    (helper.make_node("Relu", ["k"], ["c"]), {"k": _f32(1, 1, 4, 4)},
     "unsupported Relu (node 0): it computes from constants only"),
    (helper.make_node("Relu", ["nowhere"], ["c"]), {}, "Relu (node 0) reads 'nowhere', which no earlier node"),
])
def test_layer_settings_are_refused_naming_the_node(node, inits, match, tmp_path):
    nodes = [node, helper.make_node("Flatten", ["c"], ["f"]), helper.make_node("ReduceSum", ["f"], ["y"])]
    raises(match, read_onnx, _save(tmp_path, nodes, inits))


def test_gemm_transa_and_reshape_and_input_shape_refusals(tmp_path):
    path = _simple(tmp_path, [helper.make_node("Gemm", ["f", "K"], ["m"], transA=1, name="t")],
                   {"K": _f32(16, 16)})
    raises("Gemm 't' (node 1): transA=1 is not supported", read_onnx, path)
    nodes = [helper.make_node("Reshape", ["x", "s"], ["m"], name="rs"),
             helper.make_node("Gemm", ["m", "G"], ["y"], transB=1)]
    path = _save(tmp_path, nodes, {"s": np.array([4, 4], np.int64), "G": _f32(1, 4)})
    raises("Reshape 'rs' (node 0): a reshape to (4, 4) is not supported", read_onnx, path)
    sym = [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", "c", 4, 4])]
    raises("C, H and W must be static", read_onnx, _simple(tmp_path, [
        helper.make_node("Identity", ["f"], ["m"])], inputs=sym))
    ints = [helper.make_tensor_value_info("x", TensorProto.UINT8, [1, 1, 4, 4])]
    raises("element type UINT8", read_onnx, _simple(tmp_path, [
        helper.make_node("Identity", ["f"], ["m"])], inputs=ints))
    flat = [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 16])]
    raises("sensopt reads (N, C, H, W) images", read_onnx, _simple(tmp_path, [
        helper.make_node("Identity", ["f"], ["m"])], inputs=flat))


def test_unreadable_files_and_external_data(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\xff\xfe not protobuf at all \x00" * 10)
    raises("cannot read ONNX file", read_onnx, bad)
    raises("not found", read_onnx, tmp_path / "missing.onnx")
    (tmp_path / "empty.onnx").write_bytes(b"")
    raises("is empty", read_onnx, tmp_path / "empty.onnx")
    path = _simple(tmp_path, [helper.make_node("Identity", ["f"], ["m"])])
    model = onnx.load(str(path))
    onnx.external_data_helper.convert_model_to_external_data(model, size_threshold=0, location="w.bin")
    ext = tmp_path / "ext.onnx"
    onnx.save(model, str(ext))
    assert read_onnx(ext).fingerprint() == read_onnx(path).fingerprint()  # read from beside it
    (tmp_path / "w.bin").write_bytes((tmp_path / "w.bin").read_bytes()[:8])
    raises("runs past the end of 'w.bin'", read_onnx, ext)
    (tmp_path / "w.bin").unlink()
    raises("w.bin: cannot read", read_onnx, ext)
    for where, match in (("../w.bin", "only from a file in the model's own folder"),
                         ("/etc/passwd", "only from a file in the model's own folder")):
        model = onnx.load(str(path))
        onnx.external_data_helper.convert_model_to_external_data(model, size_threshold=0, location="w.bin")
        for t in model.graph.initializer:
            for e in t.external_data:
                if e.key == "location":
                    e.value = where
        bad = tmp_path / "out.onnx"
        bad.write_bytes(model.SerializeToString())
        raises(match, read_onnx, bad)
    # a link out of the folder is not followed
    inner = tmp_path / "sub"
    inner.mkdir()
    model = onnx.load(str(path))
    onnx.external_data_helper.convert_model_to_external_data(model, size_threshold=0, location="w.bin")
    onnx.save(model, str(tmp_path / "keep.onnx"))
    (inner / "w.bin").symlink_to(tmp_path / "w.bin")
    (inner / "m.onnx").write_bytes((tmp_path / "keep.onnx").read_bytes())
    raises("leads out of the model's folder", read_onnx, inner / "m.onnx")


def test_load_model_routes_onnx_without_arch(tmp_path):
    path = _simple(tmp_path, [helper.make_node("Identity", ["f"], ["m"])])
    net, source = load_model(path)
    assert source == {"format": "onnx", "arch": None}
    assert net.fingerprint() == read_onnx(path).fingerprint()
    raises("m.onnx is an ONNX file, which holds its own architecture", load_network, path, "s_clear_84x28")


# -- (d) the command line: certify an ONNX file with no --arch ------------------------------------

def _pilot_captures(folder, poses=3):
    rng = np.random.default_rng(3)
    clear = rng.uniform(size=(poses, *PilotNet.input_shape))
    caps = folder / "caps.npz"
    write_captures(caps, captures_from_arrays(clear, {"fog": np.clip(0.6 * clear + 0.3, 0, 1)},
                                              station=np.arange(poses) * 5.0))
    return caps


def test_cli_certifies_an_onnx_pilotnet_without_arch(tmp_path, capsys):
    torch.manual_seed(2)
    module = PilotNet().eval()
    model = tmp_path / "pilot.onnx"
    export_onnx(module, PilotNet.input_shape, model)
    caps = _pilot_captures(tmp_path)
    out = tmp_path / "r.json"
    rc = cli.main(["certify", "--model", str(model), "--captures", str(caps), "--pieces", "2",
                   "--no-refine", "--quiet", "--fail-on", "never", "--out", str(out)])
    _, err = capsys.readouterr()
    assert rc == 0, err
    d = json.loads(out.read_text())
    rec = d["provenance"]["inputs"]["model"]
    assert rec["format"] == "onnx" and rec["arch"] is None
    assert rec["sha256"] == file_sha256(model)
    assert rec["fingerprint"] == from_module(module, PilotNet.input_shape).fingerprint()
    assert {c["condition"] for c in d["cases"]} == {"clear", "fog"}
    # a state dict still needs --arch, and an ONNX file takes none
    sd = tmp_path / "pilot.pt"
    torch.save(module.state_dict(), sd)
    for argv, needle in ((["--model", str(sd)], "pilot.pt is read as a state dict"),
                         (["--model", str(model), "--arch", "s_clear_84x28"], "holds its own architecture")):
        rc = cli.main(["certify", *argv, "--captures", str(caps), "--quiet"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and needle in err, err


def test_a_models_study_lists_an_onnx_file_without_arch(tmp_path, capsys):
    # a seed sweep may mix formats: the state dict with its arch, the same student as ONNX
    inputs = cli_inputs(tmp_path)
    module = parse_arch(inputs["arch"]).torch_module()
    module.load_state_dict(torch.load(inputs["model"], weights_only=True))
    export_onnx(module.float(), parse_arch(inputs["arch"]).input_shape, tmp_path / "same.onnx")
    (tmp_path / "sweep.toml").write_text(
        '[inputs]\ncaptures = "caps.npz"\nconditions = ["fog"]\n'
        f'[[models]]\npath = "student.pt"\narch = "{inputs["arch"]}"\n'
        '[[models]]\npath = "same.onnx"\nname = "onnxed"\n'
        '[certify]\npieces = 2\nrefine = false\n')
    out = tmp_path / "r.json"
    rc = cli.main(["certify", "--study", str(tmp_path / "sweep.toml"), "--quiet", "--fail-on", "never",
                   "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    d = json.loads(out.read_text())
    models = d["provenance"]["inputs"]["models"]
    assert [m["format"] for m in models] == ["state_dict", "onnx"] and models[1]["arch"] is None
    assert models[1]["name"] == "onnxed" and models[1]["sha256"] == file_sha256(tmp_path / "same.onnx")
    assert [c["model"] for c in d["cases"]] == ["student", "onnxed"]


# -- sizes, strides, kernels and pads checked where they enter; float32 where the file computes ----

@pytest.mark.parametrize("node, inits, match", [
    (helper.make_node("Conv", ["x", "W"], ["c"], kernel_shape=[3, 3], strides=[0, 0], name="cv"),
     {"W": _f32(2, 1, 3, 3)}, "Conv 'cv' (node 0): Conv2d stride must be whole numbers >= 1"),
    (helper.make_node("Conv", ["x", "W"], ["c"], kernel_shape=[3, 3], pads=[-1, -1, -1, -1], name="cv"),
     {"W": _f32(2, 1, 3, 3)}, "Conv 'cv' (node 0): Conv2d padding must be whole numbers >= 0"),
    (helper.make_node("AveragePool", ["x"], ["c"], kernel_shape=[0, 0], name="ap"),
     {}, "AveragePool 'ap' (node 0): AvgPool2d kernel must be whole numbers >= 1"),
    (helper.make_node("AveragePool", ["x"], ["c"], kernel_shape=[2, 2], strides=[0, 1], name="ap"),
     {}, "AvgPool2d stride"),
    (helper.make_node("MaxPool", ["x"], ["c"], kernel_shape=[2, 2], strides=[0, 0], name="mp"),
     {}, "MaxPool 'mp' (node 0): MaxPool2d stride must be whole numbers >= 1"),
    (helper.make_node("MaxPool", ["x"], ["c"], kernel_shape=[2, 2], pads=[-1, -1, -1, -1], name="mp"),
     {}, "MaxPool2d padding must be whole numbers >= 0"),
], ids=["conv-stride-0", "conv-pads-negative", "avgpool-kernel-0", "avgpool-stride-0", "maxpool-stride-0",
        "maxpool-pads-negative"])
def test_strides_kernels_and_pads_out_of_range_are_refused_naming_the_node(node, inits, match, tmp_path):
    """Strides 0 divided by zero in the shape arithmetic; kernel 0 and negative pads were read."""
    nodes = [node, helper.make_node("Flatten", ["c"], ["f"]), helper.make_node("ReduceSum", ["f"], ["y"])]
    raises(match, read_onnx, _save(tmp_path, nodes, inits))


def test_a_declared_input_beyond_the_memory_rule_is_refused_before_any_sample_is_made(tmp_path):
    """An input declared (N, 3, 1e5, 1e5): 240 GB of float64 for one sample."""
    nodes = [helper.make_node("AveragePool", ["x"], ["p"], kernel_shape=[100_000, 100_000]),
             helper.make_node("Flatten", ["p"], ["f"]), helper.make_node("Gemm", ["f", "G"], ["y"], transB=1)]
    path = _save(tmp_path, nodes, {"G": _f32(1, 3)}, in_shape=("n", 3, 100_000, 100_000))
    msg = raises("the input 'x' of shape ('n', 3, 100000, 100000)", read_onnx, path)
    assert "GiB" in msg and "half of the memory" in msg


def _scaled_conv(tmp_path, scales, w_scale=1.0, name="m.onnx"):
    """x -> Mul by each of ``scales`` -> Conv (weight times ``w_scale``) -> Relu -> Gemm."""
    nodes = [helper.make_node("Mul", ["x" if i == 0 else f"s{i - 1}", f"k{i}"], [f"s{i}"])
             for i in range(len(scales))]
    nodes += _conv_head(conv_in=f"s{len(scales) - 1}")
    inits = {f"k{i}": np.array(k, np.float32) for i, k in enumerate(scales)}
    inits.update(W=_f32(2, 1, 3, 3) * np.float32(w_scale), B=_f32(2, seed=1), G=_f32(1, 8, seed=2), H=_f32(1, seed=3))
    return _save(tmp_path, nodes, inits, name=name)


def test_weights_beyond_float32_after_folding_are_refused(tmp_path):
    """x / 1e-45 folded as a normalisation: finite in float64, inf in the file's float32 graph."""
    div = [helper.make_node("Div", ["x", "d"], ["n"])] + _conv_head(conv_in="n")
    inits = {"d": np.array(1e-45, np.float32), "W": _f32(2, 1, 3, 3), "B": _f32(2, seed=1),
             "G": _f32(1, 8, seed=2), "H": _f32(1, seed=3)}
    raises("beyond float32", read_onnx, _save(tmp_path, div, inits))
    raises("below float32's smallest", read_onnx, _scaled_conv(tmp_path, [1e-30], w_scale=1e-20, name="tiny.onnx"))
    assert read_onnx(_scaled_conv(tmp_path, [0.5], name="fine.onnx")).layers  # an ordinary scale folds


def test_a_graph_whose_own_float32_evaluation_overflows_at_the_box_ends_is_refused(tmp_path, monkeypatch):
    """x * 1e30 * 1e30 is inf in float32 at x = 1 although the folded weights (1e60 * 1e-32)
    are finite: onnxruntime evaluates the file itself."""
    pytest.importorskip("onnxruntime")
    path = _scaled_conv(tmp_path, [1e30, 1e30], w_scale=1e-32)
    raises("onnxruntime's float32 evaluation of the file is not finite", read_onnx, path)
    import sensopt.network.onnx_reader as reader

    monkeypatch.setattr(reader, "_ort_outputs", lambda *a: None)  # no onnxruntime: the network in float32
    assert read_onnx(path).layers


def _difference_onnx(tmp_path):
    """(1, 1, 1, 2) -> Conv 1e38 * (x0 - x1) -> Relu -> Conv x 10 -> Gemm: 0 on the box's
    constant ends, inf in float32 wherever x0 - x1 > 0.43."""
    nodes = [helper.make_node("Conv", ["x", "W1"], ["a"], kernel_shape=[1, 2]),
             helper.make_node("Relu", ["a"], ["r"]),
             helper.make_node("Conv", ["r", "W2"], ["b"], kernel_shape=[1, 1]),
             helper.make_node("Flatten", ["b"], ["f"]),
             helper.make_node("Gemm", ["f", "G"], ["y"], transB=1)]
    inits = {"W1": np.array([[[[1e38, -1e38]]]], np.float32), "W2": np.array([[[[10.0]]]], np.float32),
             "G": np.ones((1, 1), np.float32)}
    return _save(tmp_path, nodes, inits, in_shape=(1, 1, 1, 2), name="diff.onnx")


def _difference_captures(tmp_path):
    clear = np.array([[[[0.9, 0.1]]], [[[0.2, 0.3]]]])
    caps = tmp_path / "diff.npz"
    write_captures(caps, captures_from_arrays(clear, {"fog": np.full_like(clear, 0.5)}, station=np.arange(2) * 5.0))
    return caps


def test_cli_refuses_an_onnx_graph_not_finite_at_the_familys_ends(tmp_path, capsys):
    model, caps = _difference_onnx(tmp_path), _difference_captures(tmp_path)
    assert read_onnx(model).layers  # finite at the box's ends, all zeros and all ones
    rc = cli.main(["certify", "--model", str(model), "--captures", str(caps), "--pieces", "2", "--quiet",
                   "--fail-on", "never", "--out", str(tmp_path / "r.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "diff.onnx" in err and "float32" in err and "the clear frames (s = 0)" in err, err
    assert not (tmp_path / "r.json").exists()


def test_api_refuses_a_network_not_finite_in_float32_at_the_familys_ends(tmp_path):
    """The Python API has no file to run: the network itself is evaluated in float32."""
    import sensopt
    from sensopt.family import FamilyError

    net = read_onnx(_difference_onnx(tmp_path))
    caps = sensopt.read_captures(_difference_captures(tmp_path))
    with pytest.raises(FamilyError, match=r"float32 output is not finite .* at pose 0 of the clear frames"):
        sensopt.certify(net, caps, sensopt.CertifyOptions(pieces=2))
