"""Any torch module whose graph is a chain of supported ops, traced with torch.fx.

``from_traced(module, input_shape)`` traces ``module`` symbolically (in eval mode; its
training flags are put back) and reads the graph node by node into the layer records of
:mod:`sensopt.network.layers`, through the same :class:`~sensopt.network.chain.LayerChain` as the
ONNX reader (so the input normalisation, bias and BatchNorm folds are written once). Each
module and function a layer kind reads is read by that kind (its ``torch_types``,
``torch_calls``, ``trace_module`` and ``from_call``). Supported:

- ``call_module`` of Conv2d, Linear, ReLU, Flatten, AvgPool2d, MaxPool2d (under the
  conditions of :func:`sensopt.network.modules.from_module`), BatchNorm1d/2d (folded), Dropout
  and Identity (dropped), whenever their class does not override ``forward``;
- ``call_function`` / ``call_method`` of relu (torch.relu, F.relu, ``x.relu()``),
  flatten from dim 1, view / reshape to (batch, -1), F.max_pool2d, F.avg_pool2d and
  F.dropout with ``training=False``; a squeeze (or view(-1)) of the one output per sample
  to (batch,), as the last op;
- ``+ - * /`` by constants (numbers, buffers, parameters): an input normalisation before
  the first Conv/Linear (``x / 255``, ``x / 127.5 - 1``, ``(x - mean) / std``) or a
  per-output scale or offset right after a Conv/Linear, folded exactly;
- ``x.size(0)``, ``x.shape[0]`` and integer arithmetic on sizes, for reshape targets.

The graph must be a chain from the one input to the one tensor output: a node that reads
an earlier tensor (a branch or a skip connection) is refused, and so is every other node,
by a one-line NetworkError naming its op, its target and its position in the graph.
"""
from __future__ import annotations

import copy
import inspect
import operator

import torch
import torch.fx as fx
import torch.nn.functional as F
from torch import nn

from . import layers
from .chain import LayerChain, Skips
from .errors import NetworkError
from .layers import BATCH, Flatten
from .model import Network
from .tensors import checked_float64, one_line


def _supported() -> str:
    """What the reader reads, from the layer kinds (their torch modules and functions)."""
    modules = dict.fromkeys(t.__name__ for kind in layers.READ for t in kind.torch_types)
    calls = dict.fromkeys(fn.__name__.rstrip("_") for kind in layers.READ for fn in kind.torch_calls)
    return (f"{', '.join(modules)}, Dropout and Identity modules; {', '.join(calls)}, flatten(x, 1), "
            "view/reshape(batch, -1), dropout (training=False), squeeze of the output and + - * / by "
            "constants")


SUPPORTED = _supported()


# ---- signatures the call nodes are bound to ----------------------------------------------

def _sig_flatten(input, start_dim=0, end_dim=-1):
    pass


def _sig_dropout(input, p=0.5, training=True, inplace=False):
    pass


def _sig_alpha_dropout(input, p=0.5, training=False, inplace=False):
    pass


def _sig_binary(input, other, *, alpha=1, rounding_mode=None):
    pass


#: the structural functions and methods (a layer kind's own are its ``torch_calls``)
_FUNCTIONS = {
    torch.flatten: "flatten", torch.reshape: "reshape", torch.squeeze: "squeeze",
    F.dropout: "dropout", F.dropout1d: "dropout", F.dropout2d: "dropout",
    F.dropout3d: "dropout", F.alpha_dropout: "alpha_dropout",
    F.feature_alpha_dropout: "alpha_dropout",
    operator.add: "add", torch.add: "add", operator.sub: "sub", torch.sub: "sub",
    operator.mul: "mul", torch.mul: "mul", operator.truediv: "div", torch.div: "div",
    torch.true_divide: "div",
    operator.getitem: "getitem", getattr: "getattr", torch.cat: "cat", torch.concat: "cat",
}
_METHODS = {
    "flatten": "flatten", "view": "reshape",
    "reshape": "reshape", "size": "size", "squeeze": "squeeze",
    "add": "add", "add_": "add", "sub": "sub", "sub_": "sub", "mul": "mul", "mul_": "mul",
    "div": "div", "div_": "div", "true_divide": "div",
}
#: evaluated when every operand is a constant (a buffer reshaped, a std computed, ...)
_CONSTANT_FUNCTIONS = {operator.add, operator.sub, operator.mul, operator.truediv, operator.neg,
                       torch.add, torch.sub, torch.mul, torch.div, torch.sqrt, torch.reciprocal}
_CONSTANT_METHODS = {"view", "reshape", "unsqueeze", "squeeze", "float", "double", "add", "sub",
                     "mul", "div", "neg", "sqrt", "reciprocal", "clone", "detach", "contiguous"}


class _Live:
    """Stands for the live tensor among a node's bound arguments."""

    def __repr__(self):
        return "<the tensor>"


_LIVE = _Live()


def _qualified(target) -> str:
    try:
        from torch.fx.node import _get_qualified_name

        return _get_qualified_name(target)
    except Exception:
        return getattr(target, "__name__", None) or type(target).__name__


def _bind(sig, args, kwargs, where: str):
    try:
        bound = inspect.signature(sig).bind(*args, **kwargs)
    except TypeError as exc:
        raise NetworkError(f"{where}: unexpected arguments ({exc})") from None
    bound.apply_defaults()
    return bound.arguments


def _leaf(m: nn.Module) -> bool:
    """Kept as one node of the trace: a module a layer kind reads, or one dropped."""
    return layers.module_kind(m) is not None or layers.dropped(m)


def _trace(module: nn.Module):
    """(root, graph): the module traced in eval mode. The root is a shallow copy, because
    torch.fx stores the graph's tensor constants as attributes of the root."""

    class Tracer(fx.Tracer):
        def is_leaf_module(self, m, qualname):
            return _leaf(m) or super().is_leaf_module(m, qualname)

    root = copy.copy(module)
    modes = [(m, m.training) for m in module.modules()]
    try:
        for m, _ in modes:
            m.training = False
        root.training = False
        graph = Tracer().trace(root)
    except NetworkError:
        raise
    except Exception as exc:  # whatever the module's forward raised on proxies
        raise NetworkError(f"torch.fx cannot trace it: {type(exc).__name__}: {one_line(exc)}") from None
    finally:
        for m, mode in modes:
            m.training = mode
    return root, graph


def from_traced(module: nn.Module, input_shape, name: str = "") -> Network:
    """Trace ``module`` with torch.fx and read its graph into a float64 Network (eval
    semantics; see the module docstring for what is supported). The module is not
    modified."""
    if not isinstance(module, nn.Module):
        raise NetworkError(f"from_traced needs a torch.nn.Module, got {type(module).__name__}")
    try:
        with torch.no_grad():
            return _Reader(module, input_shape).read(name)
    except NetworkError as exc:
        raise NetworkError(f"{type(module).__name__} traced with torch.fx: {exc}") from None


class _Reader:
    def __init__(self, module: nn.Module, input_shape):
        for qual, m in module.named_modules():
            if m._forward_hooks or m._forward_pre_hooks:
                raise NetworkError(
                    f"{type(m).__name__} at {qual or '<root>'} has forward hooks, "
                    "which a converted network would not run"
                )
        self.chain = LayerChain(input_shape)
        self.root, self.graph = _trace(module)
        self.kind: dict = {}  # node -> "data" | "const" | "size"
        self.value: dict = {}  # const and size nodes -> their value
        self.shape: dict = {}  # data nodes -> the per-sample shape they had
        self.skips = Skips(self.chain)  # data nodes read twice, and the projection shortcuts' chains
        self.live = None

    # -- values ------------------------------------------------------------------------------

    def _resolve(self, arg):
        def one(n):
            kind = self.kind.get(n)
            if kind == "data":
                if n is not self.live:
                    raise _NotChain(n)
                return _LIVE
            if kind is None:
                raise NetworkError(f"node {n.name!r} is used before it is computed")
            return self.value[n]

        return fx.node.map_arg(arg, one)

    def _where(self, node, i: int) -> str:
        if node.op == "call_module":
            sub = self.root.get_submodule(node.target)
            return f"call_module {type(sub).__name__} {node.target!r} (node {i})"
        if node.op == "call_function":
            return f"call_function {_qualified(node.target)} (node {i})"
        return f"{node.op} {node.target} (node {i})"

    # -- the walk ----------------------------------------------------------------------------

    def read(self, name: str) -> Network:
        for i, node in enumerate(self.graph.nodes):
            where = self._where(node, i)
            if node.op == "placeholder":
                if self.live is None:
                    self._set_data(node)
                elif node.users:
                    raise NetworkError(f"{where}: forward reads a second input; sensopt reads one image")
                continue
            if node.op == "get_attr":
                self._constant(node, self._fetch(node.target, where))
                continue
            if node.op == "output":
                out = node.args[0]
                if not isinstance(out, fx.Node) or self.kind.get(out) != "data":
                    raise NetworkError(
                        f"{where}: forward returns {type(out).__name__ if not isinstance(out, fx.Node) else 'a constant'}; "
                        "sensopt needs one tensor (the steering output)"
                    )
                if out is not self.live:
                    branch = f", computed on a branch beside {self.live.name!r}" if out in self.skips.sides else ""
                    raise NetworkError(f"{where}: forward returns {out.name!r}{branch}, not the last tensor "
                                       "computed; the graph is not a chain")
                return self.chain.finish(name)
            try:
                self._call(node, i, where)
            except _NotChain as exc:
                raise NetworkError(
                    f"{where} reads {exc.node.name!r}, not the output of the op before it "
                    f"({self.live.name!r}): the graph branches, and a sensopt Network is a chain of layers"
                ) from None
        raise NetworkError("the graph has no output")

    def _set_data(self, node, where: str = "") -> None:
        self.kind[node] = "data"
        self.shape[node] = self.chain.shape
        self.live = node
        # read twice for its values (not only its size): a skip starts here
        if node.op != "placeholder" and sum(1 for user in node.users if not _size_only(user)) > 1:
            self.skips.fork(node, where)

    def _combine(self, node, op, data, where: str) -> None:
        """A node reading two computed tensors: an identity skip ``x + F(x)``, else refused."""
        args = [a for a in node.args if isinstance(a, fx.Node)]
        other = [n for n in data if n is not self.live]
        plain_add = op == "add" and not node.kwargs and len(node.args) == 2 and len(args) == 2
        two = len(data) == 2 and self.live in data and len(other) == 1
        if plain_add and two and self.skips.join(other[0], where):
            self._set_data(node, where)
            return
        if op == "cat" and two and other[0] in self.skips.tokens:
            a = _bind(lambda tensors, dim=0: None, node.args, node.kwargs, where)
            parts = list(a["tensors"]) if isinstance(a["tensors"], (list, tuple)) else []
            rank = len(self.chain.shape) + 1
            dim = a["dim"]
            if len(parts) != 2 or not isinstance(dim, int) or not -rank <= dim < rank or dim % rank != 1:
                raise NetworkError(f"unsupported {where}: a concatenation along dim {dim!r}; sensopt reads "
                                   "torch.cat([x, f(x)], 1) along the channels")
            self.skips.join(other[0], where, cat="skip" if parts[0] is other[0] else "body")
            self._set_data(node, where)
            return
        if op == "add":
            raise NetworkError(
                f"{where} adds two computed tensors ({data[0].name!r} and {data[1].name!r}) that are "
                "not a tensor and one computed from it by a chain of layers: sensopt reads identity "
                "skips x + F(x), not a skip with layers of its own (a projection shortcut)")
        raise NetworkError(f"{where} combines {len(data)} computed tensors; sensopt reads chains of "
                           "layers with identity skips x + F(x)")

    def _constant(self, node, value) -> None:
        self.kind[node] = "const"
        self.value[node] = value

    def _fetch(self, target: str, where: str):
        obj = self.root
        for part in target.split("."):
            obj = getattr(obj, part, None)
        if not isinstance(obj, torch.Tensor):
            raise NetworkError(f"{where}: {target!r} is a {type(obj).__name__}, not a tensor")
        return obj.detach()

    def _data_inputs(self, node) -> list:
        found = []
        fx.node.map_arg((node.args, node.kwargs), lambda n: found.append(n) or n)
        return [n for n in found if self.kind.get(n) == "data"]  # x * x reads x twice

    def _call(self, node, i: int, where: str) -> None:
        if node.op == "call_module":
            sub = self.root.get_submodule(node.target)
            op = ("module", sub)
        elif node.op == "call_function":
            kind = layers.call_kind(node.target)
            if kind is not None:
                op = ("call", kind)
            else:
                try:
                    op = _FUNCTIONS.get(node.target)
                except TypeError:
                    op = None
        else:
            kind = layers.method_kind(node.target)
            op = ("call", kind) if kind is not None else _METHODS.get(node.target)
        data = self._data_inputs(node)
        if op in ("size", "getattr", "getitem"):
            self._size(node, op, where)
            return
        if not data:
            self._fold_constant(node, where)
            return
        if op is None or (isinstance(op, tuple) and op[0] == "module" and not _leaf(op[1])):
            raise NetworkError(f"unsupported {where}; supported: {SUPPORTED}")
        if len(data) > 1:
            self._combine(node, op, data, where)
            return
        if data[0] is not self.live:  # a skip branch's own layer (a projection shortcut), or a branch
            src = data[0]
            side = self.skips.branch(src, where)
            if side is None:
                raise _NotChain(src)
            main, live = self.chain, self.live
            self.chain, self.live = side, src
            try:
                self._dispatch(op, node, i, where)
            finally:
                self.chain, self.live = main, live
            self.kind[node], self.shape[node] = "data", side.shape
            self.skips.advance(side, src, node)
            return
        self._dispatch(op, node, i, where)
        self._set_data(node, where)

    def _dispatch(self, op, node, i: int, where: str) -> None:
        """One op on the live tensor of ``self.chain``."""
        args, kwargs = self._resolve(node.args), self._resolve(node.kwargs)
        if isinstance(op, tuple) and op[0] == "module":
            self._module(op[1], node, args, kwargs, i, where)
        elif isinstance(op, tuple):  # a function or method of a layer kind
            op[1].from_call(self, node.target, args, kwargs, where)
        else:
            self._function(op, node, args, kwargs, where)

    # -- sizes and constants -----------------------------------------------------------------

    def _size(self, node, op: str, where: str) -> None:
        args = node.args
        if op == "size" or op == "getattr":
            src = args[0]
            if self.kind.get(src) != "data":
                if op == "getattr":
                    self._fold_constant(node, where)
                    return
                raise NetworkError(f"unsupported {where}")
            if op == "getattr" and args[1] != "shape":
                raise NetworkError(f"unsupported {where}: attribute {args[1]!r} of a tensor")
            dims = [BATCH] + list(self.shape[src])
            value = dims
            dim = args[1] if op == "size" and len(args) > 1 else node.kwargs.get("dim")
            if op == "size" and dim is not None:
                if not isinstance(dim, int) or not -len(dims) <= dim < len(dims):
                    raise NetworkError(f"{where}: dimension {dim!r} of a {len(dims)}-D tensor")
                value = dims[dim]
            self.kind[node] = "size"
            self.value[node] = value
            return
        # getitem: of a size (x.shape[0]) or of a constant
        container = args[0]
        if self.kind.get(container) == "data":
            raise NetworkError(f"unsupported {where}: indexing a computed tensor")
        if self.kind.get(container) == "const":
            self._fold_constant(node, where)
            return
        seq, index = self.value[container], self._resolve(args[1])
        try:
            value = seq[index]
        except (TypeError, IndexError) as exc:
            raise NetworkError(f"{where}: {exc}") from None
        self.kind[node] = "size"
        self.value[node] = value

    def _fold_constant(self, node, where: str) -> None:
        """A node of constants (and sizes) only: evaluated when it is a pure tensor op."""
        args, kwargs = self._resolve(node.args), self._resolve(node.kwargs)
        operands = list(args) + list(kwargs.values())
        sizes = any(self.kind.get(n) == "size" for n in node.all_input_nodes)
        if sizes and all(isinstance(v, int) and not isinstance(v, bool) for v in operands) and \
                node.target in (operator.add, operator.sub, operator.mul, operator.floordiv):
            self.kind[node] = "size"
            self.value[node] = node.target(*args)
            return
        if any(v == BATCH for v in operands if isinstance(v, str)):
            raise NetworkError(f"{where}: arithmetic on the batch size is not supported")
        pure = (node.op == "call_function" and node.target in _CONSTANT_FUNCTIONS) or (
            node.op == "call_method" and node.target in _CONSTANT_METHODS
            and isinstance(args[0], torch.Tensor))
        if not pure:
            raise NetworkError(f"unsupported {where} (on constants); supported: {SUPPORTED}")
        try:
            if node.op == "call_function":
                value = node.target(*args, **kwargs)
            else:
                value = getattr(args[0], node.target)(*args[1:], **kwargs)
        except Exception as exc:
            raise NetworkError(f"{where}: {type(exc).__name__}: {one_line(exc)}") from None
        if not isinstance(value, (torch.Tensor, int, float)) or isinstance(value, bool):
            raise NetworkError(f"{where}: gives a {type(value).__name__}, not a tensor or number")
        self._constant(node, value)

    # -- ops on the live tensor --------------------------------------------------------------

    #: what a layer kind's ``from_call`` and ``trace_module`` are given
    LIVE = _LIVE

    @staticmethod
    def bind(sig, args, kwargs, where: str):
        return _bind(sig, args, kwargs, where)

    def _module(self, sub, node, args, kwargs, i: int, where: str) -> None:
        if tuple(args) != (_LIVE,) or kwargs:
            raise NetworkError(f"{where}: called with more than the tensor")
        kind = layers.module_kind(sub)
        if kind is not None:
            kind.trace_module(self, sub, f"{node.target!r} (node {i})", where)
        # Identity and Dropout: dropped

    def flatten(self, start_dim, end_dim, where: str) -> None:
        rank = len(self.chain.shape) + 1
        ok = isinstance(start_dim, int) and isinstance(end_dim, int) and \
            -rank <= start_dim < rank and -rank <= end_dim < rank
        if ok and start_dim % rank == 0 and end_dim % rank == rank - 1:
            self.chain.reshape([-1], where)  # all of it: only the one output per sample
            return
        if not ok or start_dim % rank != 1 or end_dim % rank != rank - 1:
            raise NetworkError(
                f"{where}: start_dim={start_dim}, end_dim={end_dim} is not supported (only a "
                "flatten from dim 1 to the last)"
            )
        self.chain.layer(Flatten(), where)

    def _function(self, op: str, node, args, kwargs, where: str) -> None:
        chain = self.chain
        if op == "flatten":
            a = _bind(_sig_flatten, args, kwargs, where)
            self.flatten(a["start_dim"], a["end_dim"], where)
        elif op == "reshape":
            if node.op == "call_function":
                a = _bind(lambda input, shape: None, args, kwargs, where)
                dims = a["shape"]
            else:
                if kwargs or len(args) < 2:
                    raise NetworkError(f"{where}: unexpected arguments")
                dims = args[1] if len(args) == 2 and isinstance(args[1], (tuple, list)) else args[1:]
            dims = list(dims) if isinstance(dims, (tuple, list)) else [dims]
            if not all(d == BATCH or (isinstance(d, int) and not isinstance(d, bool)) for d in dims):
                raise NetworkError(f"{where}: the target shape must be made of ints and the batch size")
            chain.reshape(dims, where)
        elif op == "squeeze":
            a = _bind(lambda input, dim=None: None, args, kwargs, where)
            rank = len(chain.shape) + 1
            dims = a["dim"] if isinstance(a["dim"], (tuple, list)) else [a["dim"]]
            if a["dim"] is not None and any(not isinstance(d, int) or not -rank <= d < rank
                                            or d % rank == 0 for d in dims):
                raise NetworkError(f"{where}: dim={a['dim']!r} squeezes the batch dimension")
            chain.squeeze(where)
        elif op in ("dropout", "alpha_dropout"):
            sig = _sig_dropout if op == "dropout" else _sig_alpha_dropout
            if _bind(sig, args, kwargs, where)["training"] is not False:
                raise NetworkError(
                    f"{where}: dropout with training=True drops units at random even in eval "
                    "mode (pass training=self.training)"
                )
        elif op in ("add", "sub", "mul", "div"):
            self._arithmetic(op, node, args, kwargs, where)
        else:
            raise NetworkError(f"unsupported {where}; supported: {SUPPORTED}")

    def _arithmetic(self, op: str, node, args, kwargs, where: str) -> None:
        a = _bind(_sig_binary, args, kwargs, where)
        if a["alpha"] != 1:
            raise NetworkError(f"{where}: alpha={a['alpha']!r} is not supported")
        if a["rounding_mode"] is not None:
            raise NetworkError(f"{where}: rounding_mode={a['rounding_mode']!r} is not supported")
        first = a["input"] is _LIVE
        other = a["other"] if first else a["input"]
        if not first and node.op == "call_method" and node.target.endswith("_"):
            raise NetworkError(f"{where}: an in-place op on a constant is not supported")
        if isinstance(other, str):  # the batch size
            raise NetworkError(f"{where}: arithmetic with the batch size is not supported")
        if isinstance(other, torch.Tensor):
            other = checked_float64(f"{where}: constant", other) if other.is_floating_point() else other
        self.chain.arithmetic(op, other, where, constant_first=not first)


def _size_only(user) -> bool:
    """``user`` reads only a tensor's size (``x.size(0)``, ``x.shape``)."""
    return (user.op == "call_method" and user.target == "size") or (
        user.op == "call_function" and user.target is getattr)


class _NotChain(Exception):
    def __init__(self, node):
        super().__init__(node.name)
        self.node = node


__all__ = ["SUPPORTED", "from_traced"]
