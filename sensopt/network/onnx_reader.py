"""ONNX files read into a Network.

``read_onnx(path)`` parses the file's bytes with ``onnx`` (no custom ops; weights stored
beside the file, as torch 2.13's default exporter writes them to ``model.onnx.data``, are
read only from the model's own folder, checked in size and place: ``_Reader._inline``) and
reads its graph node by node into the layer records of
:mod:`sensopt.network.layers`, through the same :class:`~sensopt.network.chain.LayerChain` as the
torch.fx reader. Each op a layer kind reads is read by that kind (its ``onnx_ops`` and
``read_onnx``); the reshapes, constants and arithmetic are read here. Supported (default domain):

- Conv (2-D, group 1, dilation 1, symmetric pads or auto_pad NOTSET/VALID), Gemm
  (transA 0, transB 0 or 1, alpha and beta folded), MatMul by a constant (plus an Add of
  a constant, the bias);
- Relu, Flatten (axis 1), Reshape to (batch, -1) (its target a constant or computed by
  Shape, Gather, Unsqueeze, Squeeze, Concat and Cast from a tensor's shape); Squeeze or
  Reshape of the one output per sample to (batch,), as the last op;
- AveragePool (ceil_mode 0; with padding only count_include_pad=1, which is what
  sensopt's AvgPool2d computes), MaxPool (ceil_mode 0, dilation 1, only the first
  output used);
- BatchNormalization (inference), folded into the Conv/Gemm before it, or an input
  normalisation when no Conv/Gemm comes before it (``layers/batchnorm.py``);
- Add, Sub, Mul, Div of a constant (scalar, per channel or per element): the input
  normalisation before the first Conv/Gemm, or an offset or scale right after one, both
  folded exactly (a shift is never folded into a padded Conv: refused);
- Identity and Dropout (inference: dropped); constants from initializers and Constant
  nodes.

The graph must be a chain from its one input (N, C, H, W; static C, H, W, any batch) to
its one output, one number per sample. Every refusal is a one-line NetworkError naming
the node's op type, its name and its position (the 0-based index in the graph's nodes).

A graph in float32 (or narrower) is what the file computes, so once it is read and
accepted it is checked in its own precision (:func:`check_float32`): its folded weights
must be float32 numbers, and its output finite at the input box's ends (onnxruntime when
installed, else the network cast to float32) and, on certify, at the family's ends.
"""
from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import Union

import numpy as np
import torch

from ..core import params
from . import layers
from .chain import LayerChain, Skips
from .errors import NetworkError
from .layers import BATCH
from .model import Network
from .tensors import one_line

#: ops that compute a reshape target from a tensor's shape
_SHAPE_OPS = ("Shape", "Gather", "Unsqueeze", "Squeeze", "Concat", "Cast")

#: the ops read here (the layer kinds read theirs) and the attributes each may carry
_STRUCTURAL = {
    "Reshape": {"allowzero"}, "Squeeze": {"axes"}, "Identity": set(), "Dropout": {"ratio", "seed", "is_test"},
    "Add": set(), "Sub": set(), "Mul": set(), "Div": set(),
}
#: the attributes each supported op may carry (anything else is refused, not ignored)
_ATTRS = {**layers.onnx_attributes(), **_STRUCTURAL}

SUPPORTED = (", ".join(op for op in _ATTRS if op not in ("Add", "Sub", "Mul", "Div"))
             + ", Constant and Add/Sub/Mul/Div by constants")


def _onnx():
    try:
        import onnx
        import onnx.numpy_helper  # noqa: F401
    except ImportError:
        raise NetworkError(
            "reading ONNX files needs the onnx package: pip install 'sensopt[onnx]'"
        ) from None
    return onnx


def _read_bytes(path: Path) -> bytes:
    """The file's bytes: a regular file (not a FIFO or a device) within the memory limit and
    protobuf's 2 GiB, checked before reading (:func:`sensopt.core.params.read_input_bytes`)."""
    limit = min(params.memory_limit(), 2**31 - 1)
    data = params.read_input_bytes(path, "ONNX file", limit, lambda problem: NetworkError(f"{path}: {problem}"))
    if not data:
        raise NetworkError(f"ONNX file {path} is empty")
    return data


def read_onnx(path: Union[str, os.PathLike], name: str | None = None) -> Network:
    """Read an ONNX file into a float64 Network (named ``name``, default the file's stem).

    Only ``onnx.load_model_from_string`` parses the file's bytes, and external data is read
    only from the file's own folder; nothing in it is executed. A float32 (or narrower) graph is evaluated
    in its own precision at the ends of the input box, all zeros and all ones, and refused
    when that is not finite (:func:`check_float32`), as is a weight that float32 cannot
    hold.
    """
    onnx = _onnx()
    path = Path(path)
    if not path.exists():
        raise NetworkError(f"ONNX file {path} not found")
    if not path.is_file():
        raise NetworkError(f"ONNX file {path} is not a file")
    data = _read_bytes(path)
    try:
        model = onnx.load_model_from_string(data)
    except MemoryError:
        raise NetworkError(f"cannot read ONNX file {path}: not enough memory") from None
    except Exception as exc:  # protobuf and onnx raise several types for a bad file
        raise NetworkError(
            f"cannot read ONNX file {path}: not an ONNX model ({type(exc).__name__}: {one_line(exc)})"
        ) from None
    try:
        reader = _Reader(onnx, model, path.parent)
        network = reader.read(path.stem if name is None else name)
        data = reader.inlined(data)
        if reader.elem_type != onnx.TensorProto.DOUBLE:  # the box's ends, all zeros and all ones
            ones = np.ones((1,) + tuple(network.input_shape))
            _check_finite(data, reader, network, {"the input box's end x = 0": 0 * ones,
                                                  "the input box's end x = 1": ones})
        return network
    except NetworkError as exc:
        raise NetworkError(f"{path.name}: {exc}") from None


_F32 = np.finfo(np.float32)


def _check_float32_weights(network: Network) -> None:
    """Refuse weights (after every fold) that float32 cannot hold: beyond its range (they
    become inf) or so small that they become 0. The file's graph computes in float32 (or
    narrower), so sensopt's float64 network would not be what the file computes."""
    for i, layer in enumerate(network.layers):
        for part, t in zip(layer.tensor_fields, layer.tensors()):
            big = float(t.abs().max()) if t.numel() else 0.0
            if big > float(_F32.max):
                raise NetworkError(
                    f"layer {i} ({type(layer).__name__}) has a {part} of magnitude {big:.3g} (after "
                    f"folding the graph's constants), beyond float32's {float(_F32.max):.3g}: the "
                    "file's float32 graph computes inf there")
            lost = int(((t != 0) & (t.to(torch.float32) == 0)).sum())
            if lost:
                raise NetworkError(
                    f"layer {i} ({type(layer).__name__}) has {lost} nonzero {part} value(s) below "
                    f"float32's smallest ({float(_F32.smallest_subnormal):.3g}) after folding: the "
                    "file's float32 graph has 0 there")


def _ort_outputs(data: bytes, x: np.ndarray, reader) -> np.ndarray | None:
    """The file's own graph evaluated by onnxruntime in its input precision on ``x``
    (N, C, H, W); None when onnxruntime is not installed or cannot run the graph."""
    P = reader.onnx.TensorProto
    dtype = {P.FLOAT: np.float32, P.FLOAT16: np.float16}.get(reader.elem_type)
    if dtype is None:
        return None
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    try:
        so = ort.SessionOptions()
        so.log_severity_level = 3
        so.intra_op_num_threads = 1
        sess = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
        name = sess.get_inputs()[0].name
        xs = x.astype(dtype)
        step = reader.batch or len(xs)
        if 16 * step * xs[0].size > params.memory_limit():  # a static batch too large to evaluate
            return None
        outs = []
        for k in range(0, len(xs), step):
            chunk = xs[k:k + step]
            if len(chunk) < step:  # a static batch: pad with copies of the last sample
                chunk = np.concatenate([chunk, np.repeat(chunk[-1:], step - len(chunk), axis=0)])
            with np.errstate(all="ignore"):
                outs.append(np.asarray(sess.run(None, {name: chunk})[0], dtype=np.float64).reshape(-1))
        return np.concatenate(outs)
    except Exception:  # noqa: BLE001 - a graph onnxruntime cannot run: the torch check below
        return None


def _check_finite(data: bytes, reader, network: Network, frames: dict) -> None:
    """Refuse a graph whose float32 evaluation on any of ``frames`` (label -> (N, C, H, W)
    in [0, 1]) is not finite: by onnxruntime on the file itself when it is installed, and
    always by the folded network cast to float32."""
    net32 = network.to(dtype=torch.float32)
    for label, x in frames.items():
        x = np.asarray(x, dtype=np.float64)
        got = _ort_outputs(data, x, reader)
        how = "onnxruntime's float32 evaluation of the file"
        if got is None or np.isfinite(got).all():
            with torch.no_grad():
                got = net32.forward(torch.tensor(x, dtype=torch.float32)).double().numpy()
            how = "the network's float32 evaluation"
        bad = int((~np.isfinite(got)).sum())
        if bad:
            raise NetworkError(
                f"{how} is not finite (NaN or inf) on {bad} of {got.size} sample(s) at {label}: the "
                "file computes in float32, so a float64 certificate would not be about what it "
                "computes (an overflowing normalisation such as x / 1e-45?)")


def check_float32(path, frames: dict) -> None:
    """Refuse the ONNX file at ``path`` when its float32 (or narrower) graph is not finite
    on ``frames`` (label -> (N, C, H, W) arrays in [0, 1]: the family's ends, the clear and
    condition frames); a float64 graph is what sensopt certifies and is not checked."""
    onnx = _onnx()
    path = Path(path)
    data = _read_bytes(path)
    try:
        reader = _Reader(onnx, onnx.load_model_from_string(data), path.parent)
        network = reader.read(path.stem)
        data = reader.inlined(data)
        if reader.elem_type != onnx.TensorProto.DOUBLE:
            _check_finite(data, reader, network, frames)
    except NetworkError as exc:
        raise NetworkError(f"{path.name}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - read_onnx read it once already
        raise NetworkError(f"cannot read ONNX file {path}: {type(exc).__name__}: {one_line(exc)}") from None


def _where(node, i: int) -> str:
    op = ascii(node.op_type)[1:-1][:60]
    return f"{op} {ascii(node.name)[:80]} (node {i})" if node.name else f"{op} (node {i})"


class _Reader:
    def __init__(self, onnx, model, base: Path | None = None):
        self.onnx = onnx
        self.model, self.base = model, base  # base: the model's folder (its external data's)
        self._external: dict = {}  # external data files read, path -> bytes
        self.external = False  # some tensor was read from an external data file
        graph = model.graph
        self.graph = graph
        if len(graph.sparse_initializer):
            raise NetworkError("sparse initializers are not supported")
        self.consts: dict = {}  # name -> np.ndarray
        for t in graph.initializer:
            self.consts[t.name] = self._array(t, f"initializer {ascii(t.name)}")
        inputs = [v for v in graph.input if v.name not in self.consts]
        if len(inputs) != 1:
            names = ", ".join(ascii(v.name) for v in inputs[:4])
            raise NetworkError(f"the graph has {len(inputs)} inputs ({names}); sensopt reads one image input")
        if len(graph.output) != 1:
            raise NetworkError(f"the graph has {len(graph.output)} outputs; sensopt needs one (the steering output)")
        self.input = inputs[0].name
        self.input_shape, self.batch = self._input_shape(inputs[0])
        self.shapes: dict = {}  # shape values: name -> (list of ints and BATCH, rank 0 or 1)
        self.used = {name for node in graph.node for name in node.input if name}
        self.used.update(v.name for v in graph.output)
        # how many ops read each tensor's values (a Shape reads only its shape)
        self.uses = Counter(name for node in graph.node if node.op_type != "Shape"
                            for name in node.input if name)

    def inlined(self, data: bytes) -> bytes:
        """The file's bytes, or, when tensors were read from external data, the model with
        them inside (what onnxruntime is handed: it never opens files beside it)."""
        if not self.external:
            return data
        try:
            return self.model.SerializeToString()
        except ValueError:  # over protobuf's 2 GiB: the torch check alone
            return b""

    # -- constants ---------------------------------------------------------------------------

    def _array(self, tensor, what: str) -> np.ndarray:
        if tensor.data_location == self.onnx.TensorProto.EXTERNAL:
            self._inline(tensor, what)
        try:
            arr = self.onnx.numpy_helper.to_array(tensor)
        except Exception as exc:
            raise NetworkError(f"{what} cannot be read: {type(exc).__name__}: {one_line(exc)}") from None
        if arr.dtype.kind == "f":
            bad = int((~np.isfinite(arr)).sum())
            if bad:
                raise NetworkError(f"{what} holds {bad} NaN/inf value(s) of {arr.size}")
        return arr

    def _inline(self, tensor, what: str) -> None:
        """Read a tensor stored beside the file (``torch.onnx.export``'s ``model.onnx.data``)
        into the tensor itself. The file must be in the model's own folder (a plain name or a
        path below it, no link out of it), a regular file, and the slice within it and
        within the memory limit; nothing else the entry names is followed."""
        if self.base is None:
            raise NetworkError(f"{what} is stored in an external file, and this graph was not read from "
                               "a file (re-export with external_data=False)")
        info = {e.key: e.value for e in tensor.external_data}
        where = info.get("location", "")
        rel = Path(where)
        if not where or rel.is_absolute() or ".." in rel.parts or where.startswith(("~", "\\")):
            raise NetworkError(f"{what} is stored in {where!r}: sensopt reads external data only from a "
                               "file in the model's own folder")
        path = self.base / rel
        try:
            inside = path.resolve().is_relative_to(self.base.resolve())
        except OSError:
            inside = False
        if not inside:
            raise NetworkError(f"{what} is stored in {where!r}, which leads out of the model's folder")
        try:
            offset, length = int(info.get("offset", 0)), int(info["length"]) if "length" in info else None
        except ValueError:
            raise NetworkError(f"{what}: its external data offset/length are not whole numbers") from None
        dtype = self.onnx.helper.tensor_dtype_to_np_dtype(tensor.data_type)
        count = 1
        for d in tensor.dims:
            count *= int(d)
        want = count * np.dtype(dtype).itemsize
        if length is None:
            length = want
        if offset < 0 or length != want:
            raise NetworkError(f"{what}: its external data holds {length} bytes at offset {offset}, its "
                               f"shape {list(tensor.dims)} of {np.dtype(dtype).name} needs {want}")
        blob = self._external.get(path)
        if blob is None:
            limit = min(params.memory_limit(), 2**31 - 1)
            blob = params.read_input_bytes(path, "ONNX external data file", limit,
                                           lambda problem: NetworkError(f"{path}: {problem}"))
            self._external[path] = blob
        if offset + length > len(blob):
            raise NetworkError(f"{what}: its external data runs past the end of {where!r} "
                               f"({offset} + {length} > {len(blob)} bytes)")
        tensor.raw_data = blob[offset:offset + length]
        del tensor.external_data[:]
        tensor.data_location = self.onnx.TensorProto.DEFAULT
        self.external = True

    def _input_shape(self, value_info):
        what = f"the input {ascii(value_info.name)}"
        t = value_info.type
        if not t.HasField("tensor_type"):
            raise NetworkError(f"{what} is not a tensor")
        tt = t.tensor_type
        P = self.onnx.TensorProto
        if tt.elem_type not in (P.FLOAT, P.DOUBLE, P.FLOAT16, P.BFLOAT16):
            raise NetworkError(
                f"{what} has element type {P.DataType.Name(tt.elem_type)}; sensopt reads "
                "floating-point images"
            )
        if not tt.HasField("shape"):
            raise NetworkError(f"{what} declares no shape; export it with a static (N, C, H, W)")
        dims = list(tt.shape.dim)
        shown = "(" + ", ".join(str(d.dim_value) if d.HasField("dim_value") else
                                (ascii(d.dim_param) if d.dim_param else "?") for d in dims) + ")"
        if len(dims) != 4:
            raise NetworkError(f"{what} has shape {shown}; sensopt reads (N, C, H, W) images")
        chw = []
        for d in dims[1:]:
            if not d.HasField("dim_value") or d.dim_value < 1:
                raise NetworkError(f"{what} has shape {shown}: C, H and W must be static")
            chw.append(int(d.dim_value))
        batch = int(dims[0].dim_value) if dims[0].HasField("dim_value") else None
        self.elem_type = tt.elem_type
        # before any per-sample tensor is made: a declared (N, 3, 1e5, 1e5) is refused here
        numel = chw[0] * chw[1] * chw[2]
        params.require_memory(f"{what} of shape {shown} (one sample, float64, with its normalisation)",
                              8 * 4 * numel, NetworkError)
        return tuple(chw), batch

    def _const(self, name: str, what: str, where: str) -> np.ndarray:
        if name not in self.consts:
            raise NetworkError(f"{where}: its {what} {ascii(name)} must be a constant "
                               "(an initializer or a Constant node)")
        return self.consts[name]

    def float_const(self, name: str, what: str, where: str) -> torch.Tensor:
        arr = self._const(name, what, where)
        if arr.dtype.kind != "f":
            raise NetworkError(f"{where}: its {what} has dtype {arr.dtype}, not floating point")
        return torch.from_numpy(np.array(arr, dtype=np.float64))

    def _constant_node(self, node, where: str) -> None:
        attrs = {a.name: a for a in node.attribute}
        if "value" in attrs:
            arr = self._array(attrs["value"].t, f"{where}: its value")
        elif "value_float" in attrs:
            arr = np.array(attrs["value_float"].f, dtype=np.float32)
        elif "value_floats" in attrs:
            arr = np.array(list(attrs["value_floats"].floats), dtype=np.float32)
        elif "value_int" in attrs:
            arr = np.array(attrs["value_int"].i, dtype=np.int64)
        elif "value_ints" in attrs:
            arr = np.array(list(attrs["value_ints"].ints), dtype=np.int64)
        else:
            kinds = ", ".join(sorted(attrs)) or "no value"
            raise NetworkError(f"{where}: a constant of kind {kinds} is not supported")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise NetworkError(f"{where}: holds NaN/inf values")
        self.consts[node.output[0]] = arr

    # -- the walk ----------------------------------------------------------------------------

    def read(self, name: str) -> Network:
        chain = LayerChain(self.input_shape)
        self.chain = chain
        live = self.input
        data = {live: chain.shape}  # every computed tensor -> its per-sample shape
        skips = Skips(chain)
        for i, node in enumerate(self.graph.node):
            where = _where(node, i)
            if node.domain not in ("", "ai.onnx"):
                raise NetworkError(f"unsupported {where} from the op domain {ascii(node.domain)}")
            op = node.op_type
            if op == "Constant":
                self._constant_node(node, where)
                continue
            ins = list(node.input)
            computed = [n for n in ins if n in data]
            if op == "Shape" and len(computed) == 1:
                self._shape_op(node, where, data)
                continue
            if not computed:
                if op in _SHAPE_OPS and any(n in self.shapes for n in ins):
                    self._shape_op(node, where, data)
                    continue
                unknown = [n for n in ins if n and n not in self.consts and n not in self.shapes]
                if unknown:
                    raise NetworkError(f"{where} reads {ascii(unknown[0])}, which no earlier node "
                                       "computes (the graph is not sorted or not a chain)")
                raise NetworkError(f"unsupported {where}: it computes from constants only; "
                                   "sensopt reads constants from initializers and Constant nodes")
            if len(computed) > 1:
                self._combine(node, op, computed, live, skips, where)
                live = node.output[0]
                data[live] = chain.shape
                if self.uses[live] > 1:
                    skips.fork(live, where)
                continue
            if computed[0] != live:  # a skip branch's own layer (a projection shortcut), or a branch
                src = computed[0]
                side = skips.branch(src, where)
                if side is None:
                    raise NetworkError(
                        f"{where} reads {ascii(src)}, not the output of the node before it "
                        f"({ascii(live)}): the graph branches; sensopt reads chains of layers with skips "
                        "x + F(x) and P(x) + F(x) (P affine), not other branches")
                self.chain = side
                try:
                    self._read_node(node, op, ins, where)
                finally:
                    self.chain = chain
                skips.advance(side, src, node.output[0])
                data[node.output[0]] = side.shape
                continue
            self._read_node(node, op, ins, where)
            live = node.output[0]
            data[live] = chain.shape
            if self.uses[live] > 1:
                skips.fork(live, where)
        out = self.graph.output[0].name
        if out != live:
            raise NetworkError(f"the graph output {ascii(out)} is not the last tensor computed "
                               f"({ascii(live)}); the graph is not a chain from input to output")
        network = chain.finish(name)
        if self.elem_type != self.onnx.TensorProto.DOUBLE:
            _check_float32_weights(network)
        return network

    def _read_node(self, node, op, ins, where: str) -> None:
        """One op on the live tensor of ``self.chain``, read by its kind or here."""
        if op not in _ATTRS:
            raise NetworkError(f"unsupported {where}; sensopt reads a chain of {SUPPORTED}")
        attrs = self._attributes(node, where)
        kind = layers.onnx_kind(op)
        if kind is not None:
            kind.read_onnx(self, node, ins, attrs, where)
        else:
            getattr(self, "_op_" + op)(node, ins, attrs, where)
        for k, out in enumerate(node.output[1:], start=1):
            if out and out in self.used:
                raise NetworkError(f"{where}: its output {k} ({ascii(out)}) is used; only the "
                                   "first output is supported")
        if not node.output or not node.output[0]:
            raise NetworkError(f"{where} has no output")

    def _combine(self, node, op, computed, live, skips, where: str) -> None:
        """A node reading two computed tensors: a skip (an Add or a Sum of the live tensor and
        one it was computed from, or a projection shortcut's; a Concat of the live tensor and
        one it was computed from), else refused by name."""
        other = [n for n in computed if n != live]
        two = len(computed) == 2 and live in computed and len(other) == 1
        if op in ("Add", "Sum") and two and not node.attribute and skips.join(other[0], where):
            return
        if op == "Concat" and two and other[0] in skips.tokens:
            axis = next((int(self.onnx.helper.get_attribute_value(a)) for a in node.attribute if a.name == "axis"), None)
            rank = len(self.chain.shape) + 1
            if axis is None or not -rank <= axis < rank or axis % rank != 1:
                raise NetworkError(f"unsupported {where}: a concatenation along axis {axis}; sensopt reads "
                                   "cat(x, F(x)) along the channels (axis 1)")
            skips.join(other[0], where, cat="skip" if computed[0] == other[0] else "body")
            return
        if op in ("Add", "Sum"):
            raise NetworkError(
                f"{where} adds two computed tensors ({ascii(computed[0])} and {ascii(computed[1])}) "
                "that are not a tensor and one computed from it by a chain of layers: sensopt reads "
                "identity skips x + F(x), not a skip with layers of its own (a projection shortcut)")
        if op == "Concat":
            raise NetworkError(f"unsupported {where}: a concatenation of computed tensors that are not a tensor "
                               "and one computed from it (sensopt reads x + F(x) and cat(x, F(x)))")
        raise NetworkError(f"{where} combines {len(computed)} computed tensors; sensopt reads chains "
                           "of layers with identity skips x + F(x)")

    def _attributes(self, node, where: str) -> dict:
        out = {}
        for a in node.attribute:
            if a.name not in _ATTRS[node.op_type]:
                raise NetworkError(f"{where}: attribute {ascii(a.name)} is not supported")
            value = self.onnx.helper.get_attribute_value(a)
            out[a.name] = value.decode("ascii", "replace") if isinstance(value, bytes) else value
        return out

    # -- shape arithmetic (reshape targets) --------------------------------------------------

    def _shape_value(self, name: str, where: str):
        if name in self.shapes:
            return self.shapes[name]
        arr = self._const(name, "operand", where)
        if arr.dtype.kind not in "iu" or arr.ndim > 1:
            raise NetworkError(f"{where}: operand {ascii(name)} is not an integer scalar or vector")
        return ([int(v) for v in arr.reshape(-1)], arr.ndim)

    def _shape_op(self, node, where: str, data: dict) -> None:
        op = node.op_type
        attrs = {a.name: self.onnx.helper.get_attribute_value(a) for a in node.attribute}
        ins = [n for n in node.input]
        if op == "Shape":
            dims = [BATCH] + list(data[ins[0]])
            start, end = attrs.get("start", 0), attrs.get("end", len(dims))
            value = (dims[start:end], 1)
        elif op == "Gather":
            dims, rank = self._shape_value(ins[0], where)
            idx, idx_rank = self._shape_value(ins[1], where)
            if rank != 1 or attrs.get("axis", 0) != 0:
                raise NetworkError(f"unsupported {where}: a gather from a shape must use axis 0")
            try:
                picked = [dims[k] for k in idx]
            except IndexError:
                raise NetworkError(f"{where}: index {idx} out of range of {len(dims)} dims") from None
            value = (picked, idx_rank)
        elif op == "Unsqueeze":
            dims, rank = self._shape_value(ins[0], where)
            axes = attrs.get("axes") or (self._shape_value(ins[1], where)[0] if len(ins) > 1 else [])
            if rank != 0 or list(axes) not in ([0], [-1]):
                raise NetworkError(f"unsupported {where}: only a scalar unsqueezed to a vector")
            value = (dims, 1)
        elif op == "Squeeze":
            dims, rank = self._shape_value(ins[0], where)
            if rank != 1 or len(dims) != 1:
                raise NetworkError(f"unsupported {where}: only a 1-vector squeezed to a scalar")
            value = (dims, 0)
        elif op == "Concat":
            if attrs.get("axis", 0) not in (0, -1):
                raise NetworkError(f"unsupported {where}: a concat of shapes must use axis 0")
            dims = []
            for name in ins:
                part, rank = self._shape_value(name, where)
                if rank != 1:
                    raise NetworkError(f"unsupported {where}: concatenates a scalar")
                dims += part
            value = (dims, 1)
        else:  # Cast: of integers to integers, a no-op on shape values
            P = self.onnx.TensorProto
            if attrs.get("to") not in (P.INT64, P.INT32):
                raise NetworkError(f"unsupported {where}: a cast of a shape to a non-integer type")
            value = self._shape_value(ins[0], where)
        self.shapes[node.output[0]] = value

    # -- ops on the live tensor --------------------------------------------------------------

    def pads(self, attrs, where: str, rank: int = 2):
        auto = attrs.get("auto_pad", "NOTSET")
        if auto not in ("NOTSET", "VALID"):
            raise NetworkError(f"{where}: auto_pad={auto} is not supported (only NOTSET or VALID)")
        pads = list(attrs.get("pads", [0] * 2 * rank))
        if auto == "VALID" and any(pads):
            raise NetworkError(f"{where}: auto_pad=VALID with pads {pads}")
        if len(pads) != 2 * rank:
            raise NetworkError(f"{where}: pads {pads} are not for a 2-D op")
        if pads[:rank] != pads[rank:]:
            raise NetworkError(f"{where}: asymmetric pads {pads} are not supported (begin must equal end)")
        return tuple(int(p) for p in pads[:rank])

    @staticmethod
    def record(kind, where: str, *args):
        """A layer record; its constructor's checks (a stride or kernel >= 1, a padding >= 0)
        name the node."""
        try:
            return kind(*args)
        except NetworkError as exc:
            raise NetworkError(f"{where}: {exc}") from None

    @staticmethod
    def ints(attrs, key: str, default, where: str):
        value = tuple(int(v) for v in attrs.get(key, default))
        if len(value) != 2:
            raise NetworkError(f"{where}: {key} {list(value)} is not for a 2-D op")
        return value

    def needs_vector(self, where: str) -> None:
        if len(self.chain.shape) != 1:
            raise NetworkError(f"{where}: needs a flattened input (batch, features), gets one sample "
                               f"of shape {self.chain.shape}; flatten first")

    def _elementwise(self, op: str, ins, where):
        first = ins[0] not in self.consts
        other = ins[1] if first else ins[0]
        self.chain.arithmetic(op, self.float_const(other, "constant operand", where), where,
                              constant_first=not first)

    def _op_Add(self, node, ins, attrs, where):
        self._elementwise("add", ins, where)

    def _op_Sub(self, node, ins, attrs, where):
        self._elementwise("sub", ins, where)

    def _op_Mul(self, node, ins, attrs, where):
        self._elementwise("mul", ins, where)

    def _op_Div(self, node, ins, attrs, where):
        self._elementwise("div", ins, where)

    def _op_Identity(self, node, ins, attrs, where):
        pass

    def _op_Dropout(self, node, ins, attrs, where):
        if attrs.get("is_test", 1) == 0:
            raise NetworkError(f"{where}: is_test=0 (training) is not supported")
        if len(ins) > 2 and ins[2]:
            mode = self._const(ins[2], "training_mode", where)
            if bool(np.any(mode)):
                raise NetworkError(f"{where}: training_mode is true; sensopt reads inference graphs")

    def _op_Squeeze(self, node, ins, attrs, where):
        axes = attrs.get("axes")
        if axes is None and len(ins) > 1 and ins[1]:
            axes = self._shape_value(ins[1], where)[0]
        rank = len(self.chain.shape) + 1
        if axes is not None and any(not -rank <= a < rank or a % rank == 0 for a in axes):
            raise NetworkError(f"{where}: axes {list(axes)} squeeze the batch dimension")
        self.chain.squeeze(where)

    def _op_Reshape(self, node, ins, attrs, where):
        if len(ins) < 2:
            raise NetworkError(f"{where}: no target shape")
        target, rank = self._shape_value(ins[1], where)
        if rank != 1:
            raise NetworkError(f"{where}: the target shape is not a vector")
        dims_in = [BATCH] + list(self.chain.shape)
        dims = []
        for k, d in enumerate(target):
            if d == 0 and not attrs.get("allowzero", 0):
                d = dims_in[k] if k < len(dims_in) else d
            if k == 0 and self.batch is not None and d == self.batch:
                d = BATCH
            dims.append(d)
        self.chain.reshape(dims, where)



__all__ = ["SUPPORTED", "check_float32", "read_onnx"]
