"""sensopt export: a certified piece as ONNX + VNN-LIB, checked by evaluating the ONNX file
with onnxruntime against sensopt's float64 network and the exported bound."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from helpers import CLI_ARCH, certify_cli_inputs, cli_fails as _one_line_failure, run_cli as _run, state_dict

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from sensopt import cli  # noqa: E402
from sensopt.export import vnnlib  # noqa: E402
from sensopt.export.piece import clamp_ends, evaluation_error, export_piece, onnx_model  # noqa: E402
from sensopt.network import (AvgPool2d, Conv2d, Flatten, Linear, MaxPool2d, ReLU, load_network,  # noqa: E402
                                   network_from_layers)

POSE, PIECE, PIECES = 1, 1, 3


@pytest.fixture(scope="module")
def certified(tmp_path_factory):
    """A tiny certified study (3 poses, fog and night, 3 pieces, no refinement)."""
    folder = tmp_path_factory.mktemp("export")
    return certify_cli_inputs(folder, PIECES)


@pytest.fixture(scope="module")
def exported(certified):
    to = certified["dir"] / "out"
    assert cli.main(["export", str(certified["result"]), "--case", "student/fog", "--pose", str(POSE),
                     "--piece", str(PIECE), "--to", str(to)]) == 0
    stem = to / f"student-fog-pose{POSE}-piece{PIECE}"
    manifest = json.loads(stem.with_suffix(".json").read_text())
    sess = ort.InferenceSession(str(stem.with_suffix(".onnx")), providers=["CPUExecutionProvider"])
    return {"stem": stem, "manifest": manifest, "session": sess}


def _ort(sess, s) -> np.ndarray:
    return np.array([sess.run(None, {"X": np.array([[v]], dtype=np.float32)})[0][0, 0]
                     for v in np.asarray(s, dtype=np.float32)], dtype=np.float64)


def _reference(certified, s):
    """sensopt's float64 network at clear + s (fog - clear) for pose POSE."""
    from sensopt.captures import read_captures

    net = load_network(certified["model"], CLI_ARCH)
    caps = read_captures(certified["captures"])
    clear, cond = caps.clear[POSE], caps.conditions["fog"][POSE]
    s = torch.tensor(np.asarray(s, dtype=np.float64))[:, None, None, None]
    x = torch.tensor(clear)[None] + s * torch.tensor(cond - clear)[None]
    return net.forward(x).numpy()


def test_onnx_matches_the_network_within_the_float32_bound(certified, exported):
    m = exported["manifest"]
    s_lo, s_hi = m["clamp"]
    a, b = m["piece"]["a"], m["piece"]["b"]
    assert (a, b) == (PIECE / PIECES, (PIECE + 1) / PIECES)
    assert a <= s_lo <= s_hi <= b and np.float32(s_lo) == s_lo and np.float32(s_hi) == s_hi
    s = np.concatenate([[s_lo, s_hi], np.random.default_rng(0).uniform(s_lo, s_hi, 300)]).astype(np.float32)
    got = _ort(exported["session"], s)
    ref = _reference(certified, s.astype(np.float64))
    assert 0 < m["widening"] < 1e-2
    assert np.max(np.abs(got - ref)) <= m["widening"]
    # the float64 reference meets sensopt's own (unwidened) bound: Y is f, not the deviation
    assert np.all((m["bound"]["lo"] <= ref) & (ref <= m["bound"]["hi"]))


def test_the_vnnlib_bound_holds_on_ten_thousand_samples(exported):
    m = exported["manifest"]
    q = vnnlib.read(exported["stem"].with_suffix(".vnnlib").read_text())
    c = vnnlib.read(exported["stem"].with_name(exported["stem"].name + "-bound.vnnlib").read_text())
    assert q["kind"] == "query" and c["kind"] == "claim"
    assert q["box"] == c["box"] == (m["piece"]["a"], m["piece"]["b"])
    assert (c["lo"], c["hi"]) == (m["property"]["lo"], m["property"]["hi"])
    assert q["lo"] < c["lo"] <= m["bound"]["lo"] - m["widening"] < m["bound"]["hi"] + m["widening"] <= c["hi"] < q["hi"]
    s = np.random.default_rng(1).uniform(*q["box"], 10_000)
    y = _ort(exported["session"], s)
    assert np.all((c["lo"] <= y) & (y <= c["hi"]))
    assert not np.any((y <= q["lo"]) | (y >= q["hi"]))  # no counterexample to the query


def test_inputs_outside_the_piece_are_clamped(exported):
    s_lo, s_hi = exported["manifest"]["clamp"]
    sess = exported["session"]
    lo_end, hi_end = _ort(sess, [s_lo, s_hi])
    assert np.all(_ort(sess, [-3.0, 0.0, s_lo - 0.1, np.nextafter(np.float32(s_lo), np.float32(-1))]) == lo_end)
    assert np.all(_ort(sess, [s_hi + 0.1, 1.0 if s_hi < 1 else 5.0, 40.0]) == hi_end)


def test_the_onnx_file_passes_the_checker_and_says_what_it_computes(exported):
    model = onnx.load(str(exported["stem"].with_suffix(".onnx")))
    onnx.checker.check_model(model, full_check=True)
    props = {p.key: p.value for p in model.metadata_props}
    assert props["sensopt.output"] == "f(x_p(s))" and props["sensopt.dtype"] == "float32"
    assert float(props["sensopt.widening"]) == exported["manifest"]["widening"]
    assert "not the deviation" in model.doc_string
    assert [i.name for i in model.graph.input] == ["X"] and [o.name for o in model.graph.output] == ["Y"]
    assert model.graph.node[0].op_type == "Clip"


def test_the_manifest_and_comments_record_the_hashes(certified, exported):
    from sensopt.core.provenance import file_sha256

    m = exported["manifest"]
    assert m["result"]["sha256"] == file_sha256(certified["result"])
    assert m["inputs"]["model"]["sha256"] == file_sha256(certified["model"])
    assert m["inputs"]["captures"]["sha256"] == file_sha256(certified["captures"])
    for f in m["files"].values():
        assert file_sha256(f["path"]) == f["sha256"]
    text = exported["stem"].with_suffix(".vnnlib").read_text()
    for h in (m["result"]["sha256"], m["inputs"]["model"]["sha256"], m["inputs"]["captures"]["sha256"]):
        assert h in text
    assert repr(m["widening"]) in text and m["case"] == "student/fog"


def test_a_moved_model_is_found_with_model_and_a_different_one_refused(certified, capsys, tmp_path):
    moved = tmp_path / "moved.pt"
    shutil.copy(certified["model"], moved)
    base = ["export", certified["result"], "--case", "fog", "--pose", 0, "--piece", 0, "--to", tmp_path / "o"]
    rc, out, err = _run(base + ["--model", moved], capsys)
    assert rc == 0, err
    other = tmp_path / "other.pt"
    torch.save(state_dict(CLI_ARCH, seed=5), other)
    _one_line_failure(base + ["--model", other], capsys, "sha256", "other.pt")
    caps = tmp_path / "caps.npz"
    np.savez(caps, clear=np.zeros((3, 3, 9, 11)), fog=np.ones((3, 3, 9, 11)))
    _one_line_failure(base + ["--captures", caps], capsys, "sha256", "captures")


def test_bad_case_pose_and_piece_are_one_line_errors(certified, capsys, tmp_path):
    base = ["export", certified["result"], "--to", tmp_path]
    _one_line_failure(base + ["--case", "student/snow", "--pose", 0, "--piece", 0], capsys,
                      "no case", "student/fog", "student/night")
    _one_line_failure(base + ["--case", "student/fog", "--pose", 0, "--piece", PIECES], capsys,
                      "--piece 3 is out of range", f"0 to {PIECES - 1}")
    _one_line_failure(base + ["--case", "student/fog", "--pose", 3, "--piece", 0], capsys,
                      "--pose 3 is out of range", "3 poses")
    assert not list(tmp_path.iterdir())  # nothing written on a refusal


def test_an_exported_file_never_replaces_the_result_it_reads(certified, capsys, tmp_path):
    """The result saved where the manifest of the piece would go: refused before the bound,
    the result unchanged."""
    to = tmp_path / "to"
    to.mkdir()
    result = to / f"student-fog-pose{POSE}-piece{PIECE}.json"
    shutil.copyfile(certified["result"], result)
    before = result.read_bytes()
    _one_line_failure(["export", result, "--case", "student/fog", "--pose", POSE, "--piece", PIECE,
                       "--to", to], capsys, "same file", "the result")
    assert result.read_bytes() == before and sorted(p.name for p in to.iterdir()) == [result.name]


def test_a_result_certified_from_python_needs_model_and_arch(certified, capsys, tmp_path):
    from sensopt.captures import read_captures
    from sensopt.certification.run import certify_study
    from sensopt.certification.options import CertifyOptions
    from sensopt.core.storage import write_json

    net = load_network(certified["model"], CLI_ARCH)
    payload = certify_study(net, read_captures(certified["captures"]),
                            CertifyOptions(pieces=2, refine=False), conditions=["fog"])
    res = tmp_path / "api.json"
    write_json(res, payload)
    base = ["export", res, "--case", "fog", "--pose", 0, "--piece", 1, "--to", tmp_path / "o"]
    _one_line_failure(base, capsys, "--model", "--arch")
    rc, out, err = _run(base + ["--model", certified["model"], "--arch", CLI_ARCH], capsys)
    assert rc == 0, err  # the recorded fingerprint checks the network; the captures' source path is used


def test_vnncomp_words_beside_the_verdicts(certified):
    from sensopt.results.records import ResultError, StudyResult, read_result
    from sensopt.core.storage import write_json
    from sensopt.core.verdict import VNNCOMP

    assert VNNCOMP == {"certified": "unsat", "violated": "sat", "inconclusive": "unknown", "timeout": "timeout"}
    doc = json.loads(certified["result"].read_text())
    for c in doc["cases"]:
        assert c["vnncomp_status"] == VNNCOMP[c["verdict"]]
        for k in c["classes"].values():
            assert k["vnncomp_status"] == VNNCOMP[k["verdict"]]
    # a file written before the field existed reads the same, the field derived
    old = json.loads(certified["result"].read_text())
    old.pop("integrity")
    for c in old["cases"]:
        c.pop("vnncomp_status")
        for k in c["classes"].values():
            k.pop("vnncomp_status")
    path = certified["dir"] / "old.json"
    write_json(path, old)
    r = read_result(path)
    assert r.case("student/clear").vnncomp_status == "unsat"
    assert r.case("student/fog").classes["triangle"].vnncomp_status == VNNCOMP[r.case("student/fog").verdict]
    assert r.to_dict()["cases"][0]["classes"]["circle"]["vnncomp_status"]
    old["cases"][0]["classes"]["circle"]["vnncomp_status"] = "sat"  # derived: the verdict wins
    assert StudyResult.from_dict(old).cases[0].classes["circle"].to_dict()["vnncomp_status"] == "unsat"
    old["cases"][0]["classes"]["circle"]["vnncomp_status"] = "proved"
    with pytest.raises(ResultError, match="vnncomp_status 'proved' is none of"):
        StudyResult.from_dict(old)


# ----- random small networks: the exported property holds by sampling -----------------------
def _network(rng, kind: str):
    """A random small network: conv (+avg pool) or max pool or dense, one output."""
    t = lambda *shape: torch.tensor(rng.normal(0, 0.5, shape))  # noqa: E731
    if kind == "conv":
        layers = [Conv2d(t(3, 2, 3, 3), t(3), (1, 1), (1, 1)), ReLU(), AvgPool2d((2, 2), (2, 2)),
                  Conv2d(t(2, 3, 2, 2), t(2), (1, 1)), ReLU(), Flatten(), Linear(t(1, 8), t(1))]
        shape = (2, 6, 6)
    elif kind == "maxpool":
        layers = [Conv2d(t(2, 2, 3, 3), t(2), (1, 1), (1, 1)), ReLU(), MaxPool2d((2, 2), (2, 2), (1, 1)),
                  Flatten(), Linear(t(4, 32), t(4)), ReLU(), Linear(t(1, 4), t(1))]
        shape = (2, 6, 6)
    else:
        layers = [Flatten(), Linear(t(6, 8), t(6)), ReLU(), Linear(t(5, 6), t(5)), ReLU(), Linear(t(1, 5), t(1))]
        shape = (2, 2, 2)
    net = network_from_layers(layers, shape, "random")
    clear = rng.uniform(size=shape)
    cond = np.clip(clear + rng.normal(0, 0.4, shape), 0, 1)
    return net, clear, cond


def _session(model):
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


@settings(max_examples=12)
@given(seed=st.integers(0, 2**31), kind=st.sampled_from(["conv", "maxpool", "dense"]),
       piece=st.integers(0, 4))
def test_the_exported_property_holds_on_random_networks(seed, kind, piece):
    rng = np.random.default_rng(seed)
    net, clear, cond = _network(rng, kind)
    a, b = piece / 5, (piece + 1) / 5
    p = export_piece(net, clear, cond, a, b)
    sess = _session(p.model)
    s = np.concatenate([[a, b, p.s_lo, p.s_hi], rng.uniform(a, b, 200)])
    y = _ort(sess, s)
    assert np.all((p.property_lo <= y) & (y <= p.property_hi)), (y.min(), y.max(), p)
    sc = torch.tensor(np.clip(s.astype(np.float32).astype(np.float64), p.s_lo, p.s_hi))[:, None, None, None]
    ref = net.forward(torch.tensor(clear)[None] + sc * torch.tensor(cond - clear)[None]).numpy()
    assert np.all((p.lo <= ref) & (ref <= p.hi))
    assert np.max(np.abs(y - ref)) <= p.widening


@settings(max_examples=6)
@given(seed=st.integers(0, 2**31))
def test_max_pooling_graphs_agree_with_the_network_within_the_widening(seed):
    # the graph and its error bound alone (the exported property is checked above)
    rng = np.random.default_rng(seed)
    net, clear, cond = _network(rng, "maxpool")
    s_lo, s_hi = clamp_ends(0.25, 0.5)
    e = evaluation_error(net, clear, cond - clear, s_lo, s_hi)
    sess = _session(onnx_model(net, clear, cond - clear, s_lo, s_hi))
    s = rng.uniform(s_lo, s_hi, 100).astype(np.float32).astype(np.float64)
    ref = net.forward(torch.tensor(clear)[None] + torch.tensor(s)[:, None, None, None]
                      * torch.tensor(cond - clear)[None]).numpy()
    assert np.max(np.abs(_ort(sess, s) - ref)) <= e


def test_the_float64_variant_is_double_throughout_and_widens_less():
    net, clear, cond = _network(np.random.default_rng(4), "dense")
    p32 = export_piece(net, clear, cond, 0.0, 0.5)
    p64 = export_piece(net, clear, cond, 0.0, 0.5, dtype="float64")
    assert p64.widening < 1e-6 * p32.widening
    assert {init.data_type for init in p64.model.graph.initializer} >= {onnx.TensorProto.DOUBLE}
    sess = _session(p64.model)  # dense layers only: onnxruntime's CPU provider has double Gemm
    y = sess.run(None, {"X": np.array([[0.3]])})[0][0, 0]
    ref = float(net.forward(torch.tensor(clear + 0.3 * (cond - clear))[None])[0])
    assert abs(y - ref) <= p64.widening and p64.property_lo <= y <= p64.property_hi


def test_vnnlib_numbers_read_back_exactly():
    for x in (0.1, 1 / 3, -2.5e-7, 1e-300, 123456.789, 0.0, -0.0, 2.0 ** -60):
        text = vnnlib.number(x)
        assert "e" not in text.lower() and float(text) == x
    with pytest.raises(ValueError):
        vnnlib.number(float("nan"))
    with pytest.raises(vnnlib.VnnlibError):
        vnnlib.read("(assert (>= X_0 0.0))\n(assert (<= X_0 1.0))\n")


# ----- another verifier's engine on the exported file -----------------------------------------
def _torch_of_onnx(model):
    """The exported graph as a torch module, read node by node from the ONNX file (only the
    operators export writes; the Clip is left out: the box given below is its own range)."""
    from onnx import helper, numpy_helper

    init = {i.name: torch.tensor(numpy_helper.to_array(i).copy()) for i in model.graph.initializer}
    mods = []
    for n in model.graph.node:
        a = {x.name: helper.get_attribute_value(x) for x in n.attribute}
        if n.op_type == "Clip":
            continue
        if n.op_type == "Gemm":
            W, b = init[n.input[1]], init[n.input[2]]
            W = W if a.get("transB") else W.T
            lin = torch.nn.Linear(W.shape[1], W.shape[0])
            lin.weight.data, lin.bias.data = W.clone(), b.reshape(-1).clone()
            mods.append(lin)
        elif n.op_type == "Reshape":
            shape = tuple(int(v) for v in init[n.input[1]])
            mods.append(torch.nn.Unflatten(1, shape[1:]) if len(shape) == 4 else torch.nn.Flatten())
        elif n.op_type == "Conv":
            W, b = init[n.input[1]], init[n.input[2]]
            conv = torch.nn.Conv2d(W.shape[1], W.shape[0], tuple(a["kernel_shape"]), tuple(a["strides"]),
                                   tuple(a["pads"][:2]))
            conv.weight.data, conv.bias.data = W.clone(), b.clone()
            mods.append(conv)
        elif n.op_type == "Relu":
            mods.append(torch.nn.ReLU())
        elif n.op_type == "Flatten":
            mods.append(torch.nn.Flatten())
        else:
            raise AssertionError(f"no torch form for {n.op_type} in this test")
    return torch.nn.Sequential(*mods).float()


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::UserWarning")
def test_auto_lirpa_re_proves_the_exported_query(exported):
    """auto_LiRPA's CROWN (the engine under alpha-beta-CROWN) bounds the exported graph on the
    clamp's box cut in 16 (as a verifier splits a one-input box): its bound is sound on
    onnxruntime's samples, and inside the query's thresholds, i.e. it answers the VNN-COMP
    query unsat, as sensopt claims. (On the whole box its textbook CROWN is looser than
    sensopt's bound plus the widening: unknown, which would refute nothing.)"""
    import warnings

    with warnings.catch_warnings(record=True):
        lirpa = pytest.importorskip("auto_LiRPA", reason="auto_LiRPA (optional) is not installed")
    from auto_LiRPA.perturbations import PerturbationLpNorm

    m = exported["manifest"]
    s_lo, s_hi = m["clamp"]
    model = onnx.load(str(exported["stem"].with_suffix(".onnx")))
    net = _torch_of_onnx(model)
    edges = torch.linspace(s_lo, s_hi, 17, dtype=torch.float32)
    edges[0], edges[-1] = s_lo, s_hi  # float32 numbers both: the boxes tile the clamp's range
    lo_s, hi_s = edges[:-1, None], edges[1:, None]
    x0 = (lo_s + hi_s) / 2
    bounded = lirpa.BoundedModule(net, x0, verbose=0)
    ptb = PerturbationLpNorm(x_L=lo_s, x_U=hi_s)
    with torch.no_grad():
        lb, ub = bounded.compute_bounds(x=(lirpa.BoundedTensor(x0, ptb),), method="CROWN")
    L, U = float(lb.min()), float(ub.max())
    y = _ort(exported["session"], np.linspace(s_lo, s_hi, 101))
    assert L - 1e-5 <= y.min() and y.max() <= U + 1e-5  # the torch reading is the ONNX file's function
    assert m["query"]["lo"] < L and U < m["query"]["hi"], (L, U, m["query"])


def test_a_study_result_names_each_case_s_model_by_its_file(tmp_path):
    from types import SimpleNamespace

    from sensopt.export.piece import _model_entry

    inputs = {"models": [{"path": "/s/clear-trained.pt", "sha256": "a"}, {"path": "/s/mixed-trained.pt", "sha256": "b"}],
              "captures": {}}
    assert _model_entry(inputs, SimpleNamespace(model="mixed-trained"))["sha256"] == "b"
    assert _model_entry(inputs, SimpleNamespace(model="other")) == {}
    one = {"network": {"fingerprint": "f"}, "model": {"path": "/m.pt", "sha256": "c"}}
    assert _model_entry(one, SimpleNamespace(model="m")) == {"path": "/m.pt", "sha256": "c", "fingerprint": "f"}


def test_without_onnx_the_error_names_the_extra(certified, capsys, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError
    _one_line_failure(["export", certified["result"], "--case", "fog", "--pose", 0, "--piece", 0,
                       "--to", tmp_path], capsys, "sensopt[onnx]")
