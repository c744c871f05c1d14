"""A whole case out, as a VNN-COMP benchmark: every piece of every pose, one instances CSV,
the network's weights written once, and a violated case's counterexample.

``sensopt export RESULT --case C --to DIR`` (no ``--pose``/``--piece``) writes::

    DIR/instances.csv                     onnx,vnnlib,timeout: one line a piece (VNN-COMP)
    DIR/onnx/weights.data                 the network's constants, once (ONNX external data)
    DIR/onnx/network.onnx                 the network alone: X [1,C,H,W] pixels -> Y [1,1]
    DIR/onnx/<stem>-poseP.onnx            pose P's graph: X [1,1] = s -> Y = f(x_P(s))
    DIR/vnnlib/<stem>-poseP-pieceJ.vnnlib        the query of piece J (unsat = the bound holds)
    DIR/vnnlib/<stem>-poseP-pieceJ-bound.vnnlib  the widened bound as a claim
    DIR/counterexample/...                a violated case's witness (see :func:`counterexample`)
    DIR/manifest.json                     every piece's bound, widening and property; hashes

**Why a graph per pose.** A piece is a segment of frames, not a box of pixels, so its input
is the strength s and the segment's two frames are constants of the graph: poses need their
own graphs. The pieces of one pose share it (the graph clamps s to [0, 1], the query's box
is the piece), and every graph reads the network's weights from the one ``weights.data``
(each initializer an offset into it), so the network is written once per case.

Each pose's bounds are computed in one batch (the engine certification uses) and its
pieces' float errors side by side (:func:`sensopt.export.floaterror.piece_errors`); the
manifest is rewritten after every pose, so ``--resume`` continues an interrupted export,
keeping the poses whose files still match their recorded sha256s.
"""
from __future__ import annotations

import numpy as np
import torch

from .. import __version__
from ..bounds.piecewise import PreparedNetwork, SegmentBounder, uniform_edges
from ..core.names import one_line, safe_text
from ..core.provenance import file_sha256, git_commit
from ..core.storage import check_folder, check_run_files, read_json, write_bytes, write_json, write_text
from ..core.verdict import vnncomp_status
from ..family import make_family
from . import vnnlib
from .floaterror import FLOAT, FloatRuleError, piece_errors
from .piece import (CONVENTION, OUTPUT, WIDENING_SHARE, ExportError, Piece, _Writer, _onnx, _reproduces, _segment,
                    _stem, finish_model, onnx_model, prepare)

#: per-pose constants of a pose graph (everything else is the network's, shared)
_POSE_CONSTANTS = frozenset({"s_lo", "s_hi", "delta", "clear", "frame_shape"})
_ALIGN = 64


def _network_model(network, dtype: str):
    """The network alone as ONNX: X [1, C, H, W] -> Y [1, 1] (for pixel counterexamples)."""
    onnx, helper, numpy_helper = _onnx()
    elem = onnx.TensorProto.FLOAT if dtype == "float32" else onnx.TensorProto.DOUBLE
    w = _Writer(helper, numpy_helper, FLOAT[dtype][0])
    model = finish_model(w, network, "X", 0, "sensopt_network", [1, *network.input_shape], elem)
    onnx.checker.check_model(model, full_check=True)
    return model


class _SharedWeights:
    """The network's constants, laid out once in ``weights.data``; graphs point into it."""

    def __init__(self, location: str = "weights.data"):
        self.location, self.table, self.parts, self.size = location, {}, [], 0

    def point(self, model, keep=frozenset()):
        """Move every float initializer of ``model`` not in ``keep`` into the shared file (the same
        name and bytes map to the same offset; a name with other bytes is an error)."""
        from onnx.external_data_helper import set_external_data

        for tensor in model.graph.initializer:
            if tensor.name in keep or tensor.data_type not in (tensor.FLOAT, tensor.DOUBLE):
                continue  # shapes stay in the graph: shape inference reads them there
            raw = tensor.raw_data
            if tensor.name in self.table:
                offset, data = self.table[tensor.name]
                if data != raw:
                    raise ExportError(f"graph constant {tensor.name!r} differs between graphs: not shared")
            else:
                offset = self.size
                self.table[tensor.name] = (offset, raw)
                pad = (-len(raw)) % _ALIGN
                self.parts.append(raw + b"\0" * pad)
                self.size += len(raw) + pad
            set_external_data(tensor, self.location, offset, len(raw))
            tensor.ClearField("raw_data")
            tensor.data_location = tensor.EXTERNAL
        return model

    def data(self) -> bytes:
        return b"".join(self.parts)


def _csv_path(path) -> str:
    text = str(path)
    if any(ch in text for ch in ',"\n\r'):
        raise ExportError(f"{text!r}: a path with a comma, quote or newline cannot go in instances.csv")
    return text


def export_case(result_path, case: str, to, *, model=None, arch=None, captures=None, dtype: str = "float32",
                timeout: float = 120.0, resume: bool = False, trust_edited: bool = False, log=None) -> dict:
    """Export every piece of every pose of ``case`` to the folder ``to`` (see the module
    docstring); returns the manifest. ``to`` must be new or empty, or hold an earlier export
    of the same case with ``resume``."""
    if dtype not in FLOAT:
        raise ExportError(f"dtype must be one of {', '.join(FLOAT)}, got {dtype!r}")
    if not (isinstance(timeout, (int, float)) and np.isfinite(timeout) and timeout > 0):
        raise ExportError(f"--timeout must be a positive number of seconds, got {timeout!r}")
    log = log or (lambda m: None)
    where = str(result_path)
    result, c, n, stride, method, network, caps, record = prepare(
        result_path, case, model=model, arch=arch, captures=captures, trust_edited=trust_edited)
    folder = check_folder(to)
    result_sha = file_sha256(result_path)
    previous = _previous(folder, resume, result_sha, c.name, dtype)
    onnx_dir, vnn_dir = folder / "onnx", folder / "vnnlib"
    inputs = [("the result", result_path), ("the model", record["model"]["path"]),
              ("the captures", record["captures"]["path"])]
    check_run_files([("the output folder", folder, True), ("the onnx folder", onnx_dir, True),
                     ("the vnnlib folder", vnn_dir, True), ("the manifest", folder / "manifest.json", False),
                     ("the instances", folder / "instances.csv", False)], inputs)
    clear, cond = _segment(caps, c, stride, where)
    P = clear.shape[0]
    _reproduces(network, clear, cond, c)
    edges = uniform_edges(n)
    a, b = edges[:-1].astype(np.float64), edges[1:].astype(np.float64)
    net64 = network.to(device="cpu", dtype=torch.float64)
    family = make_family(clear, cond, "export")
    bounder = SegmentBounder(net64, family, method, None, PreparedNetwork.of(net64))
    shared = _SharedWeights()
    base = _stem(c, 0, 0).rsplit("-pose", 1)[0]
    net_model = shared.point(_network_model(network, dtype))
    manifest = {
        "kind": "sensopt.export.case", "what": "every piece of every pose of one case as ONNX + VNN-LIB",
        "convention": dict(CONVENTION, input="X (shape [1,1], VNN-LIB X_0): the strength s; the pose graph "
                                             "clamps it to [0, 1]; the query's box is the piece"),
        "result": {"path": where, "sha256": result_sha, "verdict": c.verdict,
                   "vnncomp_status": vnncomp_status(c.verdict)},
        "case": c.name, "poses": P, "stride": stride, "pieces": n, "dtype": dtype, "output": OUTPUT,
        "method": method, "timeout": float(timeout), "inputs": record, "widening_share": WIDENING_SHARE,
        "sensopt": {"version": __version__, "git": git_commit()}, "network": "onnx/network.onnx",
        "weights": "onnx/weights.data", "done": {}, "pieces_exported": [],
    }
    rows, wide = [], []
    for pose in range(P):
        stem = f"{base}-pose{pose}"
        files = {"onnx": onnx_dir / f"{stem}.onnx"}
        files.update({f"q{j}": vnn_dir / f"{stem}-piece{j}.vnnlib" for j in range(n)})
        files.update({f"c{j}": vnn_dir / f"{stem}-piece{j}-bound.vnnlib" for j in range(n)})
        kept = previous.get("done", {}).get(str(pose))
        if kept and all((folder / rel).is_file() and file_sha256(folder / rel) == sha
                        for rel, sha in kept["files"].items()):
            entries = kept["pieces"]
            log(f"pose {pose}: kept from the earlier export")
        else:
            entries = _pose(network, bounder, shared, clear[pose], cond[pose], pose, P, a, b, dtype, stem, c,
                            where, result_sha, record, method, files, folder, log)
            kept = {"files": {str(f.relative_to(folder)): file_sha256(f) for f in files.values()},
                    "pieces": entries}
        manifest["done"][str(pose)] = kept
        for e in entries:
            rows.append(f"{_csv_path(e['onnx'])},{_csv_path(e['query'])},{float(timeout):g}")
            if e["ratio"] is None or e["ratio"] > WIDENING_SHARE:
                wide.append(e)
        write_json(folder / "manifest.json", manifest)  # after every pose: what --resume keeps
    write_bytes(onnx_dir / "weights.data", shared.data())
    write_bytes(onnx_dir / "network.onnx", net_model.SerializeToString())
    write_text(folder / "instances.csv", "\n".join(rows) + "\n")
    manifest["pieces_exported"] = [e for pose in range(P) for e in manifest["done"][str(pose)]["pieces"]]
    manifest["warnings"] = []
    if wide and c.vacuous:  # clear against clear: the width is the float64 margin, the ratio says nothing
        manifest["notes"] = ["a vacuous case: each bound's width is its float64 margin, so the widening's ratio "
                             "to it is not warned about"]
    elif wide:
        worst = max(wide, key=lambda e: float("inf") if e["ratio"] is None else e["ratio"])
        manifest["warnings"].append(
            f"on {len(wide)} of {len(rows)} pieces the {dtype} widening exceeds {WIDENING_SHARE:.0%} of the bound's "
            f"width (up to {worst['ratio'] or float('inf'):.3g}x at pose {worst['pose']} piece {worst['piece']}); --float64 writes "
            "graphs whose widening is about 1e-9 of float32's, for verifiers that read double")
    manifest["counterexample"] = None
    if c.verdict == "violated" and dtype == "float32":
        manifest["counterexample"] = counterexample(network, clear, cond, c, n, folder, dtype)
        if not manifest["counterexample"]["confirmed"]:
            manifest["warnings"].append("the counterexample's onnxruntime output is inside the band: the witness "
                                        "leaves it by less than the graph's float32 error")
    elif c.verdict == "violated":  # the counterexample's outputs are onnxruntime's
        manifest["warnings"].append("no counterexample written: onnxruntime's CPU provider cannot run a "
                                    "double graph; export without --float64 for it")
    manifest["files"] = {k: {"path": p, "sha256": file_sha256(folder / p)}
                         for k, p in (("instances", "instances.csv"), ("network", "onnx/network.onnx"),
                                      ("weights", "onnx/weights.data"))}
    write_json(folder / "manifest.json", manifest)
    return manifest


def _previous(folder, resume: bool, result_sha: str, case: str, dtype: str) -> dict:
    """The earlier export to continue (``resume``), or {} for a new or empty folder."""
    if not folder.exists() or not any(folder.iterdir()):
        return {}
    if not resume:
        raise ExportError(f"--to {folder} exists and is not empty: export never writes over files; give a new "
                          "folder, or --resume to continue an earlier export of this case into it")
    path = folder / "manifest.json"
    if not path.is_file():
        raise ExportError(f"--resume: {folder} holds no manifest.json of an earlier export; give a new folder")
    old = read_json(path, what="export manifest")
    if (old.get("kind") != "sensopt.export.case" or (old.get("result") or {}).get("sha256") != result_sha
            or old.get("case") != case or old.get("dtype") != dtype):
        raise ExportError(f"--resume: {path} is an export of another result, case or dtype; give a new folder")
    return old


def _pose(network, bounder, shared, clear, cond, pose, P, a, b, dtype, stem, c, where, result_sha, record,
          method, files, folder, log) -> list:
    """Bound, widen and write the pieces of one pose; returns their manifest entries."""
    n = a.size
    out = bounder.bound(np.full(n, pose), a, b)
    lo, hi = np.asarray(out["lo"], dtype=np.float64), np.asarray(out["hi"], dtype=np.float64)
    clear64 = np.asarray(clear, dtype=np.float64)
    delta = np.asarray(cond, dtype=np.float64) - clear64
    try:
        E = piece_errors(network, clear64, delta, a, b, dtype)
    except FloatRuleError as exc:
        raise ExportError(str(exc)) from None
    f0 = float(bounder.f0[pose])
    doc = (f"sensopt export of {one_line(safe_text(c.name))}, pose {pose} of {P}, from result sha256 {result_sha}. "
           f"Input X [1,1] is the strength s, clamped to [0, 1]; output Y [1,1] is {OUTPUT}. {dtype}.")
    meta = {"sensopt.result_sha256": result_sha, "sensopt.case": safe_text(c.name), "sensopt.pose": pose,
            "sensopt.output": OUTPUT, "sensopt.dtype": dtype}
    model = onnx_model(network, clear64, delta, 0.0, 1.0, dtype, doc, meta, check=pose == 0)
    shared.point(model, _POSE_CONSTANTS)
    write_bytes(files["onnx"], model.SerializeToString())
    entries = []
    for j in range(n):
        p = Piece(float(a[j]), float(b[j]), 0.0, 1.0, float(lo[j]), float(hi[j]), float(E[j]), f0,
                  bounder.margin, method, dtype)
        comments = [f"sensopt export {__version__}: result {one_line(where)} sha256 {result_sha}",
                    f"case {one_line(safe_text(c.name))}: verdict {c.verdict} on the road average; "
                    f"pose {pose} of {P}, piece {j} of {n}: s in [{p.a!r}, {p.b!r}]",
                    f"model sha256 {record['model']['sha256']}, captures sha256 {record['captures']['sha256']}",
                    f"network {files['onnx'].name}: X_0 = s, Y_0 = {OUTPUT}, {dtype}",
                    f"sensopt bound ({method}, float64): {p.lo!r} <= f <= {p.hi!r}",
                    f"widened by {p.widening!r} for {dtype}: {p.property_lo!r} <= Y_0 <= {p.property_hi!r}"]
        write_text(files[f"q{j}"], vnnlib.query(p.a, p.b, p.query_lo, p.query_hi,
                                                ["VNN-COMP query: unsat re-proves the bound"] + comments))
        write_text(files[f"c{j}"], vnnlib.claim(p.a, p.b, p.property_lo, p.property_hi,
                                                ["the bound itself, as a claim (not a VNN-COMP query)"] + comments))
        entries.append({"pose": pose, "piece": j, "a": p.a, "b": p.b, "lo": p.lo, "hi": p.hi,
                        "widening": p.widening, "ratio": p.ratio if np.isfinite(p.ratio) else None,
                        "property": [p.property_lo, p.property_hi], "unsafe": [p.query_lo, p.query_hi],
                        "f0": f0, "onnx": str(files["onnx"].relative_to(folder)),
                        "query": str(files[f"q{j}"].relative_to(folder)),
                        "claim": str(files[f"c{j}"].relative_to(folder))})
    log(f"pose {pose}: {n} pieces, widening up to {float(E.max()):.3g}")
    return entries


def counterexample(network, clear, cond, c, n: int, folder, dtype: str = "float32") -> dict:
    """A violated case's witness as VNN-COMP counterexamples.

    The case's triangle class (its verdict's class) records a witness profile s_p, one
    strength a pose, whose road average leaves the band [-tol, tol]; the pose where it
    leaves it furthest (|D_p(s_p)| > tol there, since a mean beyond tol has a member beyond
    it) is the one written: ``<stem>-poseP-band.vnnlib`` (its pose graph, the piece holding
    s_p as the box, the unsafe set Y_0 outside f0 +- tol), ``...-band.counterexample``
    (X_0 = s_p as a float32, Y_0 the graph's float32 output there) and
    ``...-pixels.counterexample`` (the pixel input x_p(s_p) = clear + s_p (cond - clear) in
    float32, every X_i, and Y_0 for ``onnx/network.onnx``)."""
    k = c.classes.get("triangle")
    if k is None or not k.witness:
        raise ExportError(f"case {safe_text(c.name)} is violated but records no witness profile")
    s = np.asarray(k.witness, dtype=np.float64)
    if s.size != clear.shape[0]:
        raise ExportError(f"case {safe_text(c.name)}: its witness has {s.size} strengths for {clear.shape[0]} poses")
    t = FLOAT[dtype][0]
    clear64 = torch.tensor(np.asarray(clear, dtype=np.float64))
    delta64 = torch.tensor(np.asarray(cond, dtype=np.float64)) - clear64
    with torch.no_grad():
        f0 = network.forward(clear64).reshape(-1).numpy()
        dev = network.forward(clear64 + torch.tensor(s)[:, None, None, None] * delta64).reshape(-1).numpy() - f0
    side = 1.0 if k.exhibited[1] >= -k.exhibited[0] else -1.0
    pose = int(np.argmax(side * dev))
    sp = float(np.clip(s[pose], 0.0, 1.0))
    j = min(int(sp * n), n - 1)
    a, b = j / n, (j + 1) / n
    xs = float(t(sp))  # the float32 input: written exactly, evaluated exactly by onnxruntime
    if xs < a or xs > b:
        xs = float(np.nextafter(t(xs), t(sp)))
    stem = f"{_stem(c, pose, j).rsplit('-pose', 1)[0]}-pose{pose}"
    cdir = folder / "counterexample"
    check_folder(cdir)
    tol = float(c.tol)
    pixels = np.asarray((clear64[pose] + xs * delta64[pose]).numpy(), dtype=t)
    y_s = _run(folder / "onnx" / f"{stem}.onnx", np.array([[xs]], dtype=t))
    y_x = _run(folder / "onnx" / "network.onnx", pixels[None])
    files = {"query": cdir / f"{stem}-band.vnnlib", "band": cdir / f"{stem}-band.counterexample",
             "pixels": cdir / f"{stem}-pixels.counterexample"}
    comments = [f"case {one_line(safe_text(c.name))} is violated: its witness profile's road average leaves "
                f"[-{tol!r}, {tol!r}]; pose {pose} leaves it furthest (D = {float(dev[pose])!r} at s = {sp!r})",
                f"the unsafe set: Y_0 outside f0 -+ tol, f0 = {float(f0[pose])!r} (the float64 f(x_p(0)))"]
    write_text(files["query"], vnnlib.query(a, b, float(f0[pose]) - tol, float(f0[pose]) + tol,
                                            ["VNN-COMP query: sat (this pose's deviation leaves the band)"]
                                            + comments, unsafe="the deviation Y_0 - f0 outside [-tol, tol] "
                                                                "(sat: the counterexample files beside it)"))
    write_text(files["band"], vnnlib.counterexample([xs], [y_s]))
    write_text(files["pixels"], vnnlib.counterexample(pixels.reshape(-1).astype(np.float64), [y_x]))
    band = (float(f0[pose]) - tol, float(f0[pose]) + tol)
    return {"pose": pose, "piece": j, "s": sp, "x0": xs, "y": y_s, "y_pixels": y_x, "deviation": float(dev[pose]),
            # onnxruntime's outputs in the query's unsafe set (they are, unless the deviation
            # leaves the band by less than the graph's float32 error)
            "confirmed": not (band[0] < y_s < band[1]) and not (band[0] < y_x < band[1]),
            "f0": float(f0[pose]), "tol": tol, "witness": [float(v) for v in s],
            "onnx": f"onnx/{stem}.onnx", "pixels_onnx": "onnx/network.onnx",
            "files": {name: str(f.relative_to(folder)) for name, f in files.items()}}


def _run(path, x) -> float:
    """The graph's output at ``x`` with onnxruntime, when it can run it (else None)."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise ExportError("writing a counterexample runs the graph: pip install 'sensopt[onnx]'") from None
    try:
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - onnxruntime's CPU provider has no double Conv
        raise ExportError(f"onnxruntime cannot run {path.name} ({one_line(str(exc))[:120]}): "
                          "counterexamples are written for float32 exports") from None
    return float(sess.run(None, {"X": x})[0].reshape(-1)[0])


__all__ = ["WIDENING_SHARE", "counterexample", "export_case"]
