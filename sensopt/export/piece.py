"""One certified piece out, in the formats other verifiers read: ONNX + VNN-LIB.

``sensopt export RESULT --case C --pose P --piece J --to DIR`` writes, for piece J of the
uniform pieces of pose P of case C:

* ``DIR/<stem>.onnx``: a network of the one input s (shape [1, 1]) whose first layers are
  the segment, ``x = clear_p + clip(s, s_lo, s_hi) (cond_p - clear_p)`` reshaped to
  (1, C, H, W), and then the network's own layers; output ``Y`` (shape [1, 1]) is the
  steering output **f(x_p(s))** itself, not the deviation D_p(s) = f(x_p(s)) - f(x_p(0)):
  the per-piece bounds sensopt computes (``PiecewiseBounds.lo/hi``) are bounds on f, and
  the deviation bounds are these minus the computed f(x_p(0)), which the manifest gives.
  The clamp ends [s_lo, s_hi] are the piece's ends rounded *inward* to the graph's float
  type, so every input, in the box or not, evaluates a point of the certified piece.
* ``DIR/<stem>.vnnlib``: the VNN-COMP query (the negation of the bound; ``unsat``
  re-proves it, ``sat`` with a counterexample refutes it), and ``DIR/<stem>-bound.vnnlib``:
  the bound itself as a claim (see :mod:`sensopt.export.vnnlib`).
* ``DIR/<stem>.json``: a manifest: what was exported, every hash, the conventions and the
  widening.

**Which bound.** A result file records its per-piece bounds' parameters (method, pieces,
stride), not the per-piece numbers, so the piece's bound is recomputed by this sensopt's
engine (:class:`~sensopt.bounds.piecewise.SegmentBounder`, the recorded method, the float64
margin included) from the recorded network and captures, whose sha256s are checked, and
whose reload is checked once more against the case's recorded circle value.

**The float32 widening.** The bound [lo, hi] holds for f in exact arithmetic on the float64
network and frames. The ONNX graph holds float32 copies of the weights and frames and is
evaluated in float32; :func:`evaluation_error` (:mod:`sensopt.export.floaterror`, the proof
in docs/export.md) is a rigorous bound E on how far its output can be from f, so the
property states ``lo - E <= Y <= hi + E`` (both ends rounded outward). When the network
starts with a convolution it is folded into the segment's Gemm (the graph computes
conv(x_p(s)) = C + s D). ``float64=True`` writes the same graph in double (E then uses
u = 2^-53), for tools that read it; onnxruntime's CPU provider has no double Conv. A whole
case is :mod:`sensopt.export.case`.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..bounds.piecewise import PreparedNetwork, SegmentBounder, uniform_edges
from ..captures import Preprocess, read_captures
from ..core.errors import SensoptError
from ..core.names import is_safe_name, one_line, safe_text
from ..core.params import ParameterError, whole
from ..core.params import pieces as pieces_rule
from ..core.provenance import file_sha256, git_commit, model_record
from ..core.storage import check_folder, check_run_files, write_bytes, write_json, write_text
from ..core.verdict import vnncomp_status
from ..family import make_family
from ..network.errors import NetworkError
from ..network.load import load_model, refuse_code_from_file, torch_class_of
from ..results.records import read_result
from . import floaterror, vnnlib
from .floaterror import FLOAT, SPLITS, FloatRuleError, fold_first

EXTRA = "sensopt[onnx]"
OPSET = 13  # Clip with input bounds (11+), Gemm, Conv, pools: what converters to torch read
IR_VERSION = 7  # the IR of opset 13, so older onnx and onnxruntime read the file
OUTPUT = "f(x_p(s))"
WIDENING_SHARE = 0.10  # a widening above this share of the bound's width is warned about
CONVENTION = {
    "input": "X (shape [1,1], VNN-LIB X_0): the strength s; the graph clamps it to [s_lo, s_hi] "
             "(the piece's ends rounded inward to the graph's float type)",
    "output": "Y (shape [1,1], VNN-LIB Y_0): f(x_p(s)), the network's steering output at the blend "
              "x_p(s) = clear_p + s (cond_p - clear_p); the deviation D_p(s) = Y - f0",
    "query": "<stem>.vnnlib: VNN-COMP convention, the unsafe set Y_0 <= lo' or Y_0 >= hi' (lo', hi' one "
             "float64 step outside the widened bound); unsat re-proves the bound, sat refutes it",
    "claim": "<stem>-bound.vnnlib: the widened bound lo <= Y_0 <= hi as a claim for every X_0 in the box "
             "(for tools that prove a post-condition; a VNN-COMP tool finds it trivially sat)",
    "widening": "bound [lo, hi] on f in exact arithmetic, widened by a rigorous bound on the graph's "
                "floating-point evaluation error (sensopt/export/floaterror.py, docs/export.md)",
}


class ExportError(SensoptError, ValueError):
    """A piece that cannot be exported (one line naming what and why)."""


def _onnx():
    try:
        import onnx
        from onnx import helper, numpy_helper
    except ImportError:
        raise ExportError(f"writing ONNX needs the onnx package: pip install '{EXTRA}'") from None
    return onnx, helper, numpy_helper


# ----- the float error of the exported graph (floaterror.py) ----------------------------------
_FLOAT = FLOAT


def clamp_ends(a: float, b: float, dtype: str = "float32") -> tuple:
    """[a, b] rounded inward to ``dtype``: the largest interval of such numbers inside it."""
    t = _FLOAT[dtype][0]
    lo, hi = t(a), t(b)
    if float(lo) < a:
        lo = np.nextafter(lo, t(np.inf))
    if float(hi) > b:
        hi = np.nextafter(hi, t(-np.inf))
    if not float(lo) <= float(hi):
        raise ExportError(f"the piece [{a!r}, {b!r}] holds no {dtype} number")
    return float(lo), float(hi)


def evaluation_error(network, clear, delta, s_lo: float, s_hi: float, dtype: str = "float32",
                     splits: int = SPLITS, detail: bool = False):
    """:func:`sensopt.export.floaterror.evaluation_error`, a layer without a rule an ExportError."""
    try:
        return floaterror.evaluation_error(network, clear, delta, s_lo, s_hi, dtype, splits, detail)
    except FloatRuleError as exc:
        raise ExportError(str(exc)) from None


class _Writer:
    """What a layer kind's ``onnx_nodes`` writes with: nodes, and constants in the graph's
    float type (or ``kind``)."""

    def __init__(self, helper, numpy_helper, t):
        self.helper, self.numpy_helper, self.t = helper, numpy_helper, t
        self.inits, self.nodes = [], []

    def const(self, name, value, kind=None):
        self.inits.append(self.numpy_helper.from_array(np.asarray(value, dtype=kind or self.t), name))
        return name

    def node(self, op, inputs, outputs, name, **attrs):
        self.nodes.append(self.helper.make_node(op, inputs, outputs, name=name, **attrs))


# ----- the ONNX graph --------------------------------------------------------------------------
def finish_model(w, network, cur: str, start: int, name: str, x_shape, elem, doc: str = ""):
    """The ModelProto of the nodes ``w`` holds so far, then the network's layers from
    ``start`` reading ``cur``, and the output reshaped to Y [1, 1]; input X of ``x_shape``."""
    helper = w.helper
    for i, layer in enumerate(network.layers):
        if i < start:
            continue
        try:
            cur = layer.onnx_nodes(w, cur, i)
        except NetworkError as exc:  # a kind without an ONNX form
            raise ExportError(f"layer {i} ({type(layer).__name__}): {exc} in sensopt export") from None
    w.node("Reshape", [cur, w.const("out_shape", [1, 1], np.int64)], ["Y"], name="output")
    graph = helper.make_graph(w.nodes, name, [helper.make_tensor_value_info("X", elem, list(x_shape))],
                              [helper.make_tensor_value_info("Y", elem, [1, 1])], w.inits, doc_string=doc)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="sensopt", producer_version=__version__, doc_string=doc)
    model.ir_version = IR_VERSION
    return model


def onnx_model(network, clear, delta, s_lo: float, s_hi: float, dtype: str = "float32",
               doc: str = "", metadata: dict | None = None, check: bool = True):
    """The ONNX ModelProto of s -> f(clear + clip(s, s_lo, s_hi) delta), input X [1, 1],
    output Y [1, 1]; checked with ``onnx.checker`` (full check) before it is returned."""
    onnx, helper, numpy_helper = _onnx()
    t = _FLOAT[dtype][0]
    elem = onnx.TensorProto.FLOAT if dtype == "float32" else onnx.TensorProto.DOUBLE
    w = _Writer(helper, numpy_helper, t)
    nodes, const = w.nodes, w.const

    fold = fold_first(network, clear, delta)
    if fold is None:  # x = clear + s delta, then every layer
        shape, start = tuple(network.input_shape), 0
        base, slope = np.asarray(clear, dtype=np.float64), np.asarray(delta, dtype=np.float64)
    else:  # the first convolution folded in: h = C + s D, then the layers after it
        shape, start = tuple(fold.C.shape), 1
        base, slope = fold.C.numpy(), fold.D.numpy()
    flat = int(np.prod(shape))
    nodes.append(helper.make_node("Clip", ["X", const("s_lo", s_lo), const("s_hi", s_hi)], ["s"],
                                  name="clamp_to_piece"))
    nodes.append(helper.make_node("Gemm", ["s", const("delta", np.reshape(slope, (1, flat))),
                                           const("clear", np.reshape(base, (1, flat)))], ["x_flat"],
                                  name="segment"))
    nodes.append(helper.make_node("Reshape", ["x_flat", const("frame_shape", [1, *shape], np.int64)],
                                  ["x"], name="frame"))
    model = finish_model(w, network, "x", start, "sensopt_piece", [1, 1], elem, doc)
    if metadata:
        helper.set_model_props(model, {str(k): str(v) for k, v in metadata.items()})
    if check:  # graphs that differ only in their constants are checked once
        onnx.checker.check_model(model, full_check=True)
    return model


# ----- one piece: bound, widening, graph ---------------------------------------------------------
@dataclass(frozen=True)
class Piece:
    """One exported piece: where it is, sensopt's bound on f there and the widened property."""

    a: float  # the certified piece [a, b] of s
    b: float
    s_lo: float  # the clamp ends: [a, b] rounded inward to the graph's float type
    s_hi: float
    lo: float  # sensopt's bound on f(x_p(s)) over [a, b], float64 margin included
    hi: float
    widening: float  # bound on |graph evaluated in dtype - f|
    f0: float  # f(x_p(0)), float64 forward pass (the deviation is Y - f0)
    margin: float  # the float64 margin inside [lo, hi]
    method: str
    dtype: str
    model: object = field(repr=False, default=None)  # the onnx ModelProto

    @property
    def ratio(self) -> float:
        """The widening over the bound's width (inf for a zero-width bound)."""
        width = self.hi - self.lo
        return self.widening / width if width > 0 else float("inf")

    @property
    def property_lo(self) -> float:
        """lo - widening, rounded down: the lower end the VNN-LIB properties state."""
        return float(np.nextafter(self.lo - self.widening, -np.inf))

    @property
    def property_hi(self) -> float:
        return float(np.nextafter(self.hi + self.widening, np.inf))

    @property
    def query_lo(self) -> float:
        """One float64 step below property_lo: a query counterexample is a strict violation."""
        return float(np.nextafter(self.property_lo, -np.inf))

    @property
    def query_hi(self) -> float:
        return float(np.nextafter(self.property_hi, np.inf))


def bound_piece(network, clear, cond, a: float, b: float, method: str = "crown") -> dict:
    """sensopt's bound on f(x(s)) over s in [a, b] for one pose's frames (C, H, W):
    ``{"lo", "hi", "margin", "f0"}`` from the engine certification uses."""
    net = network.to(device="cpu", dtype=torch.float64)
    family = make_family(np.asarray(clear)[None], np.asarray(cond)[None], "export")
    bounder = SegmentBounder(net, family, method, None, PreparedNetwork.of(net))
    out = bounder.bound(np.array([0]), np.array([a], dtype=np.float64), np.array([b], dtype=np.float64))
    # bounder.margin: the largest margin of what it bounded (this piece and the end-point passes)
    return {"lo": float(out["lo"][0]), "hi": float(out["hi"][0]), "margin": bounder.margin,
            "f0": float(bounder.f0[0])}


def export_piece(network, clear, cond, a: float, b: float, method: str = "crown",
                 dtype: str = "float32", doc: str = "", metadata: dict | None = None) -> Piece:
    """Bound, widening and ONNX graph of the piece [a, b] of the segment clear -> cond."""
    if dtype not in _FLOAT:
        raise ExportError(f"dtype must be one of {', '.join(_FLOAT)}, got {dtype!r}")
    clear = np.asarray(clear, dtype=np.float64)
    delta = np.asarray(cond, dtype=np.float64) - clear
    s_lo, s_hi = clamp_ends(a, b, dtype)
    bound = bound_piece(network, clear, cond, a, b, method)
    widening = evaluation_error(network, clear, delta, s_lo, s_hi, dtype)
    meta = dict(metadata or {})
    meta.update({"sensopt.output": OUTPUT, "sensopt.dtype": dtype,
                 "sensopt.clamp": f"Clip(X, {s_lo!r}, {s_hi!r}): the piece [{a!r}, {b!r}] rounded inward",
                 "sensopt.bound": f"{bound['lo']!r} <= f <= {bound['hi']!r} (exact arithmetic)",
                 "sensopt.widening": repr(widening)})
    model = onnx_model(network, clear, delta, s_lo, s_hi, dtype, doc, meta)
    return Piece(float(a), float(b), s_lo, s_hi, bound["lo"], bound["hi"], widening, bound["f0"],
                 bound["margin"], method, dtype, model)


# ----- from a result file ----------------------------------------------------------------------
def _case(result, name: str, where: str):
    for c in result.cases:
        if name in (c.name, safe_text(c.name)):  # as the result spells it, or as show prints it
            return c
    same = [c for c in result.cases if c.condition == name]
    if len(same) == 1:
        return same[0]
    names = ", ".join(safe_text(c.name) for c in result.cases)
    more = " (several models: name it MODEL/CONDITION)" if len(same) > 1 else ""
    raise ExportError(f"{where}: no case {safe_text(name)!r}{more}; cases: {names}")


def _model_entry(inputs: dict, case) -> dict:
    models = inputs.get("models")
    if isinstance(models, list):
        hits = [m for m in models if isinstance(m, dict)
                and m.get("name", Path(str(m.get("path", ""))).stem) == case.model]
        return hits[0] if len(hits) == 1 else {}
    entry = dict(inputs.get("model") or {})
    net = inputs.get("network") or {}  # results certified from Python record the network only
    entry.setdefault("fingerprint", net.get("fingerprint"))
    return entry


def _check_hash(what: str, path, got: str, want: str) -> None:
    if got != want:
        raise ExportError(f"{what} {path}: sha256 {got[:16]}... is not the result's {want[:16]}... "
                          f"(another file; pass the one that was certified)")


def load_inputs(result, case, model=None, arch=None, captures=None):
    """(network, captures, record) of ``case``: the recorded files, or the overrides for
    moved ones, each checked against the result's hashes."""
    inputs = result.provenance.get("inputs") or {}
    m = _model_entry(inputs, case)
    path = model or result.input_path(m.get("path"))  # relative to the result file (older: the working folder)
    if not arch:  # the result's own architecture: data only, never code to import
        arch = m.get("arch")
        named = torch_class_of(arch)
        if named is not None:
            refuse_code_from_file(arch, "the result", f"pass --arch {safe_text(named)} (export(..., arch=...) "
                                                      "from Python)")
    if not path or not (arch or str(path).endswith(".onnx")):
        raise ExportError(f"the result records no model file and architecture for case {safe_text(case.name)} "
                          f"(certified from Python?): pass --model PATH and --arch A")
    if not m.get("sha256") and not m.get("fingerprint"):
        raise ExportError(f"the result records no sha256 or fingerprint of case {safe_text(case.name)}'s "
                          "model: a reloaded network could not be checked")
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"model {path} (as the result records it) not found: pass --model for a moved file")
    model_sha = file_sha256(path)
    if m.get("sha256"):
        _check_hash("model", path, model_sha, m["sha256"])
    network, source = load_model(path, arch)
    if m.get("fingerprint") and network.fingerprint() != m["fingerprint"]:
        raise ExportError(f"model {path}: its weights' fingerprint is not the result's (another network)")
    cap = inputs.get("captures") or {}
    cpath = captures or result.input_path(cap.get("path") or cap.get("source"))
    if not cpath or not cap.get("sha256"):
        raise ExportError("the result records no captures file and sha256: pass --captures PATH "
                          "(and the result must record their sha256)")
    cpath = Path(cpath)
    if not cpath.exists():
        raise ExportError(f"captures {cpath} (as the result records them) not found: pass --captures for moved files")
    pre = None
    if cap.get("preprocess"):
        rec = inputs.get("preprocess") or {}
        ppath = result.input_path(rec.get("path"))
        if ppath is None or not ppath.is_file():
            raise ExportError("the captures were preprocessed by a spec whose file the result does not "
                              "record (or that moved): export cannot rebuild them")
        _check_hash("preprocess", ppath, file_sha256(ppath), rec.get("sha256", ""))
        pre = Preprocess.from_toml(ppath)
    caps = read_captures(cpath, preprocess=pre)
    _check_hash("captures", cpath, caps.sha256, cap["sha256"])
    record = {"model": model_record(path, network, source, sha256=model_sha),
              "captures": {"path": str(cpath), "sha256": caps.sha256}}
    return network, caps, record


def _segment(caps, case, stride: int, where: str):
    """(clear, cond) arrays (P, C, H, W) of the case's poses, as certification selected them."""
    if case.condition != "clear" and case.condition not in caps.condition_names:
        raise ExportError(f"{where}: the captures have no condition {safe_text(case.condition)!r}")
    sel = caps.select(stride=stride, conditions=None if case.condition == "clear" else [case.condition])
    cond = sel.clear if case.condition == "clear" else sel.conditions[case.condition]
    if case.poses is not None and case.poses != sel.P:
        raise ExportError(f"{where}: the case has {case.poses} poses, the captures at stride {stride} {sel.P}")
    return sel.clear, cond


def _reproduces(network, clear, cond, case) -> None:
    """The reload gives the case's recorded circle value (s = 1 at every pose): a check, on
    top of the hashes, that these are the network and frames the result certified."""
    k = case.classes.get("circle")
    if k is None:
        return
    with torch.no_grad():
        dev = network.forward(torch.tensor(np.array(cond))) - network.forward(torch.tensor(np.array(clear)))
    got = float(dev.mean())
    want = k.exhibited[1]
    if not abs(got - want) <= 1e-9 * (abs(want) + case.tol):
        raise ExportError(f"the reloaded network and captures give the circle value {got!r}, the result "
                          f"records {want!r}: not the inputs this case was certified on")


def _stem(case, pose: int, piece: int) -> str:
    tail = f"pose{pose}-piece{piece}"
    if is_safe_name(case.model) and is_safe_name(case.condition):
        return f"{case.model}-{case.condition}-{tail}"
    return f"case{hashlib.sha256(case.name.encode()).hexdigest()[:12]}-{tail}"  # names never make paths


def prepare(result_path, case: str, *, model=None, arch=None, captures=None, trust_edited: bool = False):
    """What every export of ``case`` needs, checked: ``(result, case record, pieces, stride,
    method, network, captures, inputs record)``."""
    _onnx()  # the missing extra is said before any work
    where = str(result_path)
    result = read_result(result_path, trust_edited=trust_edited)
    c = _case(result, case, where)
    params = result.parameters
    for need in ("pieces", "method"):
        if need not in params:
            raise ExportError(f"{where}: no provenance.parameters.{need}: the piece's bound cannot be recomputed")
    # the recorded sizes are checked as certify checked them, before anything is allocated:
    # a result recording 1e10 pieces is refused by the same memory rule
    try:
        n = pieces_rule(params["pieces"], c.poses if isinstance(c.poses, int) and c.poses > 0 else 1)
        stride = whole("stride", params.get("stride", 1), 1)
    except ParameterError as exc:
        raise ExportError(f"{where}: provenance.parameters.{exc}") from None
    method = str(params["method"])
    network, caps, record = load_inputs(result, c, model, arch, captures)
    return result, c, n, stride, method, network, caps, record


def export(result_path, case: str, pose: int, piece: int, to, *, model=None, arch=None, captures=None,
           dtype: str = "float32", trust_edited: bool = False) -> dict:
    """Export piece ``piece`` of pose ``pose`` of ``case`` of the result in
    ``result_path`` to the folder ``to``; returns the manifest (its ``files`` say where)."""
    where = str(result_path)
    result, c, n, stride, method, network, caps, record = prepare(
        result_path, case, model=model, arch=arch, captures=captures, trust_edited=trust_edited)
    if not (isinstance(piece, int) and 0 <= piece < n):
        raise ExportError(f"--piece {piece} is out of range: the result has {n} pieces per pose (0 to {n - 1})")
    stem = _stem(c, pose, piece)
    folder = check_folder(to)
    files = {"onnx": folder / f"{stem}.onnx", "query": folder / f"{stem}.vnnlib",
             "claim": folder / f"{stem}-bound.vnnlib", "manifest": folder / f"{stem}.json"}
    check_run_files([(f"the {k} file", f, False) for k, f in files.items()],  # before the bound
                    [("the result", result_path), ("the model", record["model"]["path"]),
                     ("the captures", record["captures"]["path"])])
    clear, cond = _segment(caps, c, stride, where)
    P = clear.shape[0]
    if not (isinstance(pose, int) and 0 <= pose < P):
        raise ExportError(f"--pose {pose} is out of range: case {safe_text(c.name)} has {P} poses (0 to {P - 1})")
    _reproduces(network, clear, cond, c)
    edges = uniform_edges(n)
    a, b = float(edges[piece]), float(edges[piece + 1])
    git = git_commit()
    result_sha = file_sha256(result_path)
    doc = (f"sensopt export of {one_line(safe_text(c.name))}, pose {pose}, piece {piece} of {n} "
           f"(s in [{a!r}, {b!r}]) from result sha256 {result_sha}. Input X [1,1] is the strength s, "
           f"clamped in the graph to the piece; output Y [1,1] is {OUTPUT}, the steering output at "
           f"x = clear + s (cond - clear), not the deviation. Constants and evaluation in {dtype}.")
    p = export_piece(network, clear[pose], cond[pose], a, b, method, dtype, doc,
                     {"sensopt.result_sha256": result_sha, "sensopt.case": safe_text(c.name),
                      "sensopt.pose": pose, "sensopt.piece": f"{piece} of {n}"})
    verdict = c.verdict
    comments = [
        f"sensopt export {__version__}, git {git.get('commit')}{' (dirty)' if git.get('dirty') else ''}",
        f"result {one_line(where)} sha256 {result_sha}",
        f"case {one_line(safe_text(c.name))}: verdict {verdict} (VNN-COMP {vnncomp_status(verdict)}) "
        "on the road average; this file is one piece of one pose",
        f"pose {pose} of {P} (stride {stride}), piece {piece} of {n}: s in [{a!r}, {b!r}]",
        f"model {one_line(record['model']['path'])} sha256 {record['model']['sha256']} arch {record['model']['arch'] or record['model']['format']}",
        f"captures {one_line(record['captures']['path'])} sha256 {record['captures']['sha256']}",
        f"network {files['onnx'].name}: X_0 = s (clamped in the graph to [{p.s_lo!r}, {p.s_hi!r}]), "
        f"Y_0 = {OUTPUT}, {dtype}",
        f"sensopt bound ({method}, float64, margin {p.margin!r}): {p.lo!r} <= f <= {p.hi!r}",
        f"widened by {p.widening!r} (rigorous bound on the graph's {dtype} evaluation error): "
        f"{p.property_lo!r} <= Y_0 <= {p.property_hi!r}",
    ]
    query_text = vnnlib_query(p, comments)
    claim_text = vnnlib_claim(p, comments)
    manifest = {
        "kind": "sensopt.export.piece", "what": "one certified piece as ONNX + VNN-LIB",
        "convention": dict(CONVENTION),
        "result": {"path": where, "sha256": result_sha, "verdict": verdict,
                   "vnncomp_status": vnncomp_status(verdict),
                   "written_by": {"sensopt": (result.provenance.get("versions") or {}).get("sensopt"),
                                  "git": result.provenance.get("git")}},
        "case": c.name, "pose": pose, "poses": P, "stride": stride,
        "piece": {"index": piece, "of": n, "a": a, "b": b}, "clamp": [p.s_lo, p.s_hi],
        "dtype": dtype, "output": OUTPUT, "method": method,
        "bound": {"lo": p.lo, "hi": p.hi, "margin": p.margin, "arithmetic": "exact, on the float64 network"},
        "widening": p.widening, "widening_ratio": p.ratio if np.isfinite(p.ratio) else None,
        "warning": (f"the {dtype} widening {p.widening:.3g} is {p.ratio:.3g}x the bound's width (over "
                    f"{WIDENING_SHARE:.0%}): a verifier re-proves a much weaker claim; --float64 writes a graph "
                    "whose widening is about 1e-9 of float32's")
        if p.ratio > WIDENING_SHARE and not c.vacuous else None,  # a vacuous case's width is its margin
        "property": {"lo": p.property_lo, "hi": p.property_hi},
        "query": {"lo": p.query_lo, "hi": p.query_hi},
        "deviation": {"f0": p.f0, "lo": p.property_lo - p.f0, "hi": p.property_hi - p.f0,
                      "note": "D_p(s) = Y - f0, f0 the float64 forward pass at s = 0 (its rounding "
                              "is inside sensopt's margin); approximate by that rounding"},
        "inputs": record,
        "sensopt": {"version": __version__, "git": git},
    }
    write_bytes(files["onnx"], p.model.SerializeToString())
    write_text(files["query"], query_text)
    write_text(files["claim"], claim_text)
    manifest["files"] = {k: {"path": str(v), "sha256": file_sha256(v)} for k, v in files.items() if k != "manifest"}
    write_json(files["manifest"], manifest)
    manifest["files"]["manifest"] = {"path": str(files["manifest"])}
    return manifest


def vnnlib_query(p: Piece, comments=()) -> str:
    """The VNN-COMP query of piece ``p`` (unsat = its bound holds)."""
    return vnnlib.query(p.a, p.b, p.query_lo, p.query_hi,
                        ["VNN-COMP query: unsat re-proves the bound below, sat refutes it"] + list(comments))


def vnnlib_claim(p: Piece, comments=()) -> str:
    """Piece ``p``'s widened bound as a claim over the box."""
    return vnnlib.claim(p.a, p.b, p.property_lo, p.property_hi,
                        ["the bound itself, to prove for every X_0 in the box (not a VNN-COMP query)"]
                        + list(comments))


__all__ = ["CONVENTION", "ExportError", "Piece", "bound_piece", "clamp_ends", "evaluation_error",
           "export", "export_piece", "load_inputs", "onnx_model", "vnnlib_claim", "vnnlib_query"]
