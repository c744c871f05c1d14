"""sensopt export of a whole case (every piece, instances.csv, the weights once), a violated
case's counterexample in VNN-COMP form, and the float32 widening against the bound's width
(issue 24, item 2)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import CLI_ARCH, certify_cli_inputs, pilotnet

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from sensopt import cli  # noqa: E402
from sensopt.captures import read_captures  # noqa: E402
from sensopt.export import vnnlib  # noqa: E402
from sensopt.export.floaterror import evaluation_error  # noqa: E402
from sensopt.export.piece import bound_piece, clamp_ends  # noqa: E402
from sensopt.network import load_network  # noqa: E402

PIECES = 3
SHARED = Path(__file__).resolve().parents[2] / "shared"
CHECKPOINTS = SHARED / "peer-checkpoints"
HIGHWAY = Path(__file__).resolve().parents[1] / "studies" / "highway" / "captures.npz"


@pytest.fixture(scope="module")
def certified(tmp_path_factory):
    """The tiny command-line study (3 poses, fog and night, both violated, 3 pieces)."""
    folder = tmp_path_factory.mktemp("case")
    return certify_cli_inputs(folder, PIECES)


@pytest.fixture(scope="module")
def whole(certified):
    to = certified["dir"] / "bench"
    assert cli.main(["export", str(certified["result"]), "--case", "student/fog", "--to", str(to)]) == 0
    return {"to": to, "manifest": json.loads((to / "manifest.json").read_text())}


def _sess(path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_a_whole_case_is_every_piece_in_one_instances_csv(certified, whole):
    to, m = whole["to"], whole["manifest"]
    lines = (to / "instances.csv").read_text().splitlines()
    assert len(lines) == 3 * PIECES == len(m["pieces_exported"])
    for line, e in zip(lines, m["pieces_exported"]):
        onnx_rel, vnn_rel, timeout = line.split(",")
        assert (to / onnx_rel).is_file() and (to / vnn_rel).is_file() and float(timeout) == 120.0
        q = vnnlib.read((to / vnn_rel).read_text())
        assert q["kind"] == "query" and q["box"] == (e["a"], e["b"])
        # onnxruntime on the pose graph meets the widened bound on the piece
        s = np.random.default_rng(e["pose"] * 10 + e["piece"]).uniform(e["a"], e["b"], 50).astype(np.float32)
        s = s[(s >= e["a"]) & (s <= e["b"])]
        sess = _sess(to / onnx_rel)
        y = np.array([sess.run(None, {"X": np.array([[v]], dtype=np.float32)})[0][0, 0] for v in s])
        assert np.all((e["property"][0] <= y) & (y <= e["property"][1]))
        assert e["widening"] <= 0.1 * (e["hi"] - e["lo"])  # the tiny student: far inside 10%


def test_the_network_weights_are_written_once(certified, whole):
    to = whole["to"]
    net = load_network(certified["model"], CLI_ARCH)
    weights = to / "onnx" / "weights.data"
    n_params = sum(int(t.numel()) for layer in net.layers for t in
                   (getattr(layer, "weight", None), getattr(layer, "bias", None)) if t is not None)
    assert weights.stat().st_size >= 4 * n_params  # every constant of the network, float32
    for pose in range(3):
        model = onnx.load(str(to / "onnx" / f"student-fog-pose{pose}.onnx"), load_external_data=False)
        external = {t.name for t in model.graph.initializer if t.data_location == t.EXTERNAL}
        inline = {t.name for t in model.graph.initializer if t.data_location != t.EXTERNAL}
        assert external and all(
            {e.key: e.value for e in t.external_data}["location"] == "weights.data"
            for t in model.graph.initializer if t.name in external)
        assert {"clear", "delta", "s_lo", "s_hi"} <= inline  # the pose's segment, its own
    onnx.checker.check_model(str(to / "onnx" / "student-fog-pose1.onnx"), full_check=True)


def test_an_existing_folder_is_refused_and_resume_keeps_the_poses(certified, whole, capsys):
    to = whole["to"]
    rc = cli.main(["export", str(certified["result"]), "--case", "student/fog", "--to", str(to)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not empty" in err[0] and "--resume" in err[0]
    # the result's own folder is not empty: an input is never written over
    rc = cli.main(["export", str(certified["result"]), "--case", "student/fog", "--to",
                   str(certified["result"].parent)])
    assert rc == 2 and "not empty" in capsys.readouterr().err
    before = {p: p.stat().st_mtime_ns for p in (to / "vnnlib").iterdir()}
    assert cli.main(["export", str(certified["result"]), "--case", "student/fog", "--to", str(to),
                     "--resume"]) == 0
    assert "kept from the earlier export" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in (to / "vnnlib").iterdir()} == before
    rc = cli.main(["export", str(certified["result"]), "--case", "student/night", "--to", str(to), "--resume"])
    assert rc == 2 and "another result, case or dtype" in capsys.readouterr().err
    # an interrupted export: pose 2's graph lost; --resume redoes that pose only
    (to / "onnx" / "student-fog-pose2.onnx").unlink()
    assert cli.main(["export", str(certified["result"]), "--case", "student/fog", "--to", str(to),
                     "--resume"]) == 0
    err = capsys.readouterr().err
    assert "pose 0: kept" in err and "pose 1: kept" in err and "pose 2: 3 pieces" in err
    assert (to / "onnx" / "student-fog-pose2.onnx").is_file()
    assert len((to / "instances.csv").read_text().splitlines()) == 3 * PIECES


def test_pose_without_piece_is_one_line(certified, capsys, tmp_path):
    rc = cli.main(["export", str(certified["result"]), "--case", "student/fog", "--pose", "1",
                   "--to", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--pose and --piece go together" in err[0]


def test_a_violated_case_writes_its_counterexample_in_vnncomp_form(certified, whole):
    to, m = whole["to"], whole["manifest"]
    result = json.loads(certified["result"].read_text())
    case = next(c for c in result["cases"] if c["condition"] == "fog")
    assert case["verdict"] == "violated"
    cx = m["counterexample"]
    assert cx["confirmed"] and not m["warnings"]
    tri = case["classes"]["triangle"]
    lo, hi = tri["exhibited"]
    witness = tri["witness_hi"] if abs(hi) >= abs(lo) else tri["witness_lo"]
    assert cx["witness"] == witness
    pose, s = cx["pose"], witness[cx["pose"]]
    caps = read_captures(certified["captures"])
    pixels = (caps.clear[pose] + s * (caps.conditions["fog"][pose] - caps.clear[pose])).astype(np.float32)
    status, xs, ys = vnnlib.read_counterexample((to / cx["files"]["pixels"]).read_text())
    assert status == "sat" and len(ys) == 1
    assert np.array_equal(np.array(xs, dtype=np.float32), pixels.reshape(-1))  # the witness's input, exactly
    y = _sess(to / "onnx" / "network.onnx").run(None, {"X": pixels[None]})[0][0, 0]
    assert float(y) == ys[0]
    # the band query of that pose is what it violates, and the s-form counterexample too
    q = vnnlib.read((to / cx["files"]["query"]).read_text())
    assert abs(ys[0] - cx["f0"]) > cx["tol"] and not (q["lo"] < ys[0] < q["hi"])
    status, xs, ys = vnnlib.read_counterexample((to / cx["files"]["band"]).read_text())
    assert status == "sat" and q["box"][0] <= xs[0] <= q["box"][1]
    y = _sess(to / cx["onnx"]).run(None, {"X": np.array([[xs[0]]], dtype=np.float32)})[0][0, 0]
    assert float(y) == ys[0] and not (q["lo"] < ys[0] < q["hi"])
    # the network's float64 deviation there leaves tol, as the case's verdict says
    net = load_network(certified["model"], CLI_ARCH)
    with torch.no_grad():
        d = net.forward(torch.tensor(pixels[None].astype(np.float64))) - net.forward(
            torch.tensor(caps.clear[pose][None]))
    assert abs(float(d)) > case["tol"]


def test_counterexample_reader_refuses_what_it_does_not_know():
    assert vnnlib.read_counterexample(vnnlib.counterexample([0.5, -1e-3], [2.0])) == ("sat", [0.5, -0.001], [2.0])
    with pytest.raises(vnnlib.VnnlibError):
        vnnlib.read_counterexample("((X_0 1.0))")
    with pytest.raises(vnnlib.VnnlibError):
        vnnlib.read_counterexample("sat\n((X_1 1.0)\n (Y_0 2.0))")


# ----- the float32 widening against the bound's width ------------------------------------------
def _ratio(net, caps, pose, piece, dtype="float32", pieces=16):
    a, b = piece / pieces, (piece + 1) / pieces
    clear, cond = caps.clear[pose], caps.conditions["fog"][pose]
    bd = bound_piece(net, clear, cond, a, b, "crown")
    s_lo, s_hi = clamp_ends(a, b, dtype)
    E = evaluation_error(net, clear, cond - clear, s_lo, s_hi, dtype)
    return E / (bd["hi"] - bd["lo"])


@pytest.mark.skipif(not (CHECKPOINTS / "S_clear_84x28.pth").exists() or not HIGHWAY.exists(),
                    reason="../shared/peer-checkpoints or the highway captures absent")
@pytest.mark.parametrize("fname,arch", [("S_clear_84x28.pth", "s_clear_84x28"),
                                        ("S_mixed_84x28_w3.pth", "s_mixed_84x28")])
def test_the_float32_widening_is_within_a_tenth_of_the_width_on_the_peer_students(fname, arch):
    """Before: up to 0.39 (S_clear) and 2.95 (S_mixed) of the bound's width on these pieces."""
    from sensopt.export.piece import onnx_model

    net = load_network(CHECKPOINTS / fname, arch)
    caps = read_captures(HIGHWAY)
    for pose, piece in ((3, 0), (3, 15), (70, 0), (70, 15)):
        assert _ratio(net, caps, pose, piece) <= 0.10, (pose, piece)
    # and the tighter bound still holds: onnxruntime's float32 graph against the float64 network
    pose, a, b = 70, 0.0, 1 / 16
    clear, cond = caps.clear[pose], caps.conditions["fog"][pose]
    s_lo, s_hi = clamp_ends(a, b)
    E = evaluation_error(net, clear, cond - clear, s_lo, s_hi)
    sess = ort.InferenceSession(onnx_model(net, clear, cond - clear, s_lo, s_hi).SerializeToString(),
                                providers=["CPUExecutionProvider"])
    s = np.linspace(s_lo, s_hi, 40).astype(np.float32)
    got = np.array([sess.run(None, {"X": np.array([[v]], dtype=np.float32)})[0][0, 0] for v in s])
    with torch.no_grad():
        ref = net.forward(torch.tensor(clear)[None] + torch.tensor(s.astype(np.float64))[:, None, None, None]
                          * torch.tensor(cond - clear)[None]).reshape(-1).numpy()
    assert np.max(np.abs(got - ref)) <= E


@pytest.mark.skipif(not HIGHWAY.exists(), reason="the highway captures absent")
def test_the_float64_graph_of_a_pilotnet_is_within_a_tenth_and_evaluates_within_it():
    """A PilotNet's float32 widening is not within 10% (the table in docs/export.md says by
    how much); its float64 graph's is, and the onnx reference evaluator (double Conv, which
    onnxruntime's CPU provider lacks) stays within it of sensopt's network."""
    from onnx.reference import ReferenceEvaluator

    from sensopt.export.piece import onnx_model

    net = pilotnet()
    caps = read_captures(HIGHWAY)
    pose, a, b = 3, 15 / 16, 1.0
    clear, cond = caps.clear[pose], caps.conditions["fog"][pose]
    E = evaluation_error(net, clear, cond - clear, a, b, "float64")
    # the range of f on samples of the piece is inside any sound bound's [lo, hi]: a lower
    # bound on the width (CROWN's own bound would cost 2 s here)
    s = np.linspace(a, b, 9)
    with torch.no_grad():
        f = net.forward(torch.tensor(clear)[None] + torch.tensor(s)[:, None, None, None]
                        * torch.tensor(cond - clear)[None]).reshape(-1).numpy()
    assert E <= 0.10 * (f.max() - f.min())
    model = onnx_model(net, clear, cond - clear, a, b, "float64", check=False)
    got = ReferenceEvaluator(model).run(None, {"X": np.array([[s[4]]])})[0][0, 0]
    assert abs(got - f[4]) <= E


def test_the_error_state_rules_for_other_kinds_are_sound_on_samples():
    """elementwise (a tanh with an error allowance) and a residual join_add: the bound holds
    for float32 evaluations of the same computation at sampled inputs (a torch float32 run
    is one IEEE evaluation order)."""
    from sensopt.export.floaterror import FLOAT, ErrorState, gamma

    rng = np.random.default_rng(0)
    W = torch.tensor(rng.normal(size=(6, 5)))
    b = torch.tensor(rng.normal(size=6))
    _, u, tiny = FLOAT["float32"]
    c, g = torch.tensor(rng.uniform(-1, 0, (1, 5))), torch.tensor(rng.normal(size=(1, 5))) * 0.01
    lo, hi = c - g.abs(), c + g.abs()  # the segment x = c + t g, t in [-1, 1] (one strength)
    st = ErrorState(c, g, torch.zeros_like(c), u * (lo.abs() + hi.abs()), u, tiny)
    skip = st.fork()
    st.affine(lambda y, w: torch.nn.functional.linear(y, w), W, b[None], b.abs()[None], 5)
    st.elementwise(torch.tanh, 1.0, 4 * u)  # float32 tanh: within a few ulps of 1
    skip.affine(lambda y, w: torch.nn.functional.linear(y, w), W, b[None], b.abs()[None], 5)
    st.join_add(skip)
    assert st.tape[0][0] == "start" and float(st.err.max()) < 1e-4
    for _ in range(200):
        x = c + float(rng.uniform(-1, 1)) * g
        exact = torch.tanh(x @ W.T + b) + (x @ W.T + b)
        x32, W32, b32 = x.float(), W.float(), b.float()
        got = torch.tanh(x32 @ W32.T + b32) + (x32 @ W32.T + b32)
        assert torch.all((got.double() - exact).abs() <= st.err)
        assert torch.all((st.lo <= exact) & (exact <= st.hi))
    assert gamma(1, u) > 0


def test_a_widening_over_the_share_is_warned_and_recorded(certified, capsys, monkeypatch, tmp_path):
    """The tiny student's widening is far inside 10% of its widths; with the share set to 0
    every piece is over it: the command warns on stderr and the manifests record it."""
    import sensopt.export.case as case_mod
    import sensopt.export.piece as piece_mod

    monkeypatch.setattr(case_mod, "WIDENING_SHARE", 0.0)
    monkeypatch.setattr(piece_mod, "WIDENING_SHARE", 0.0)
    assert cli.main(["export", str(certified["result"]), "--case", "student/night", "--to",
                     str(tmp_path / "all")]) == 0
    err = capsys.readouterr().err
    m = json.loads((tmp_path / "all" / "manifest.json").read_text())
    assert "warning: on 9 of 9 pieces the float32 widening exceeds 0% of the bound's width" in err
    assert m["warnings"] and m["warnings"][0] in err
    assert cli.main(["export", str(certified["result"]), "--case", "student/night", "--pose", "0", "--piece", "1",
                     "--to", str(tmp_path / "one")]) == 0
    one = json.loads((tmp_path / "one" / "student-night-pose0-piece1.json").read_text())
    assert one["warning"] and f"warning: {one['warning']}" in capsys.readouterr().err
    assert one["widening_ratio"] == one["widening"] / (one["bound"]["hi"] - one["bound"]["lo"])
