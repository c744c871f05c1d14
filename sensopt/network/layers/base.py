"""What a layer kind is: a frozen record of float64 tensors that carries, as methods, all
that sensopt does with it.

One kind, one module (``conv.py``, ``linear.py``, ...), one class deriving from
:class:`Layer`; the registry (``layers/__init__.py``) lists the kinds. Every stage asks
the record, never a chain of ``isinstance`` tests:

============================  ===============================================================
the record                    the fields and their checks (``__post_init__``),
                              :meth:`~Layer.forward`, :meth:`~Layer.out_shape`,
                              :attr:`~Layer.tensor_fields` (what ``to``, ``as_float64`` and
                              the fingerprint take), :meth:`~Layer.signature` (the
                              fingerprint's structure line), :meth:`~Layer.describe`
the readers                   :attr:`~Layer.torch_types` and :meth:`~Layer.from_torch` (the
                              module walker and torch.fx), :meth:`~Layer.trace_module`,
                              :attr:`~Layer.torch_calls` and :meth:`~Layer.from_call`
                              (functions in a torch.fx graph), :attr:`~Layer.onnx_ops` and
                              :meth:`~Layer.read_onnx` (ONNX nodes)
the chain's folds             :meth:`~Layer.fold_into` (a record merged into the one before
                              it), :meth:`~Layer.input_affine` (a record before the first
                              Conv/Linear taken as the input normalisation),
                              :meth:`~Layer.absorb_affine` and :meth:`~Layer.absorb_input`
                              (constants folded into a Conv/Linear: :attr:`~Layer.absorbs_input`),
                              :attr:`~Layer.reshape_only` and :meth:`~Layer.carry_input`
the bound engine              :meth:`~Layer.lower` (into ``network/ops.py``'s operators and
                              ReLUs), :meth:`~Layer.nonneg_after`,
                              :attr:`~Layer.commutes_with_relu`
torch                         :meth:`~Layer.torch_module` (auto_LiRPA, tests)
export                        :meth:`~Layer.onnx_nodes` (the ONNX writer) and
                              :meth:`~Layer.float_error` (its share of the float32 error bound)
simplification                :meth:`~Layer.magnitude`, :meth:`~Layer.abs_apply`, and for the
                              kinds whose output units can be dropped (:attr:`~Layer.prunable`)
                              ``dead_outputs``, ``dead_reach``, ``keep_outputs``,
                              ``absorb_inputs``; :meth:`~Layer.expand_units` for a reshape
============================  ===============================================================

A hook a kind does not have raises a one-line :class:`~sensopt.network.errors.NetworkError`
naming the kind and the hook, so a new kind is refused where it is not supported yet,
never silently mishandled.
"""
from __future__ import annotations

import math
from dataclasses import replace
from numbers import Integral, Real

import torch
from torch import nn

from ..errors import NetworkError
from ..tensors import checked_kind

#: the batch entry of a reshape target (the readers translate theirs to it)
BATCH = "batch"


def pair(v) -> tuple[int, int]:
    if isinstance(v, int):
        return (v, v)
    a, b = v
    return (int(a), int(b))


def shown(v) -> str:
    return str(tuple(v)) if isinstance(v, (tuple, list)) else repr(v)


def whole_pair(kind: str, name: str, v, low: int) -> tuple[int, int]:
    """``v`` (a whole number or a pair of them) as a pair of ints >= ``low``, else NetworkError."""
    pair_ = (v, v) if isinstance(v, (Integral, Real)) else v
    try:
        a, b = pair_
    except (TypeError, ValueError):
        raise NetworkError(f"{kind} {name} must be a whole number or a pair of them, got {v!r}") from None
    out = []
    for x in (a, b):
        if isinstance(x, torch.Tensor) and x.numel() == 1:
            x = x.item()
        ok = isinstance(x, Integral) and not isinstance(x, bool)
        if not ok and isinstance(x, Real) and not isinstance(x, bool):
            ok = math.isfinite(x) and float(x).is_integer()
        if not ok or x < low:
            raise NetworkError(f"{kind} {name} must be whole numbers >= {low}, got {shown(v)}")
        out.append(int(x))
    return (out[0], out[1])


def check_affine(kind: str, weight, bias, rank: int) -> None:
    """A weight of ``rank`` dimensions, none empty, and a bias of one entry per output (the
    types are checked where tensors are taken in: ``network_from_layers``)."""
    w, b = getattr(weight, "shape", None), getattr(bias, "shape", None)
    if w is None or b is None:
        return
    if len(w) != rank or min(w) < 1:
        raise NetworkError(f"{kind} weight must have {rank} dimensions of sizes >= 1, got shape {tuple(w)}")
    if tuple(b) != (w[0],):
        raise NetworkError(f"{kind} bias has shape {tuple(b)}, for {w[0]} outputs")


def plain(module: nn.Module, base: type, methods=("forward",)) -> bool:
    """``module`` is a ``base`` whose evaluation (``methods``) no subclass overrides."""
    if not isinstance(module, base):
        return False
    cls = type(module)
    return all(getattr(cls, m) is getattr(base, m) for m in methods)


class Layer:
    """A layer kind (see the module docstring). Subclasses are frozen dataclasses."""

    #: the fields holding tensors, in the order the fingerprint hashes them
    tensor_fields: tuple = ()
    #: torch module classes read as this kind (plain ones: ``torch_methods`` not overridden)
    torch_types: tuple = ()
    torch_methods: tuple = ("forward",)
    #: torch functions and tensor methods a torch.fx graph calls for this kind (``from_call``)
    torch_calls: tuple = ()
    torch_tensor_methods: tuple = ()
    #: ONNX op type -> the attributes it may carry (any other is refused, not ignored)
    onnx_ops: dict = {}
    #: moves values, changes none (a reshape): transparent to the input normalisation
    reshape_only = False
    #: the input normalisation folds into it (``absorb_input``): the first Conv2d/Linear
    absorbs_input = False
    #: relu(f(x)) = f(relu(x)): the bound engine may run the ReLU after it first
    commutes_with_relu = False
    #: its output units can be dropped by the simplification (``dead_outputs`` etc.)
    prunable = False
    #: the optional auto_LiRPA back end bounds it as sensopt lowers it (its ReLU-chain walk)
    lirpa_ok = True

    @classmethod
    def kind(cls) -> str:
        return cls.__name__

    def _missing(self, what: str):
        return NetworkError(f"layer kind {self.kind()} has no {what}")

    # -- the record --------------------------------------------------------------------------

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        raise self._missing("forward")

    def out_shape(self, shape) -> tuple:
        raise self._missing("out_shape")

    def tensors(self) -> tuple:
        return tuple(getattr(self, name) for name in self.tensor_fields)

    def signature(self) -> str:
        """The structure line of :func:`~sensopt.network.model.weights_sha256`."""
        return self.kind()

    def describe(self) -> str:
        return self.kind()

    def to(self, device=None, dtype=None) -> "Layer":
        if not self.tensor_fields:
            return self
        return replace(self, **{name: t.to(device=device or t.device, dtype=dtype or t.dtype)
                                for name, t in zip(self.tensor_fields, self.tensors())})

    def as_float64(self, label: str) -> "Layer":
        """A copy whose tensors are float64 on the CPU (checked to be dense real tensors)."""
        if not self.tensor_fields:
            return self
        out = {}
        for name in self.tensor_fields:
            t = checked_kind(f"{label} {name}", getattr(self, name))
            out[name] = t.detach().to(device="cpu", dtype=torch.float64).clone()
        return replace(self, **out)

    # -- the readers -------------------------------------------------------------------------

    @classmethod
    def from_torch(cls, module: nn.Module, where: str) -> "Layer":
        """The record of a plain module of :attr:`torch_types` (``where`` names it)."""
        raise NetworkError(f"layer kind {cls.kind()} reads no torch module")

    @classmethod
    def trace_module(cls, reader, module: nn.Module, at: str, where: str) -> None:
        """A ``call_module`` node of a torch.fx graph (``reader``: the tracing reader)."""
        reader.chain.layer(cls.from_torch(module, at), where)

    @classmethod
    def from_call(cls, reader, name, args, kwargs, where: str) -> None:
        """A ``call_function`` / ``call_method`` node of :attr:`torch_calls` /
        :attr:`torch_tensor_methods` (``args`` bound, the live tensor as ``reader.LIVE``)."""
        raise NetworkError(f"layer kind {cls.kind()} reads no torch function")

    @classmethod
    def read_onnx(cls, reader, node, ins, attrs, where: str) -> None:
        """An ONNX node of :attr:`onnx_ops`: its records appended to ``reader.chain``."""
        raise NetworkError(f"layer kind {cls.kind()} reads no ONNX node")

    # -- the chain's folds (LayerChain) -------------------------------------------------------

    def fold_into(self, prev: "Layer", where: str) -> "Layer | None":
        """This record merged into ``prev``, the record before it, or None to keep both."""
        return None

    def input_affine(self, shape, where: str):
        """(a, b) of one sample's ``shape`` when this record, before the first Conv/Linear,
        is the input normalisation x -> a*x + b; None to keep it as a layer."""
        return None

    def absorb_affine(self, a, b, where: str) -> "Layer | None":
        """This record followed by x -> a*x + b (per output); None when it cannot take it."""
        return None

    def absorb_input(self, a, b, where: str) -> "Layer | None":
        """This record after the input normalisation x -> a*x + b; None when it cannot."""
        return None

    def carry_input(self, a, b):
        """A :attr:`reshape_only` record: the input normalisation (a, b) as it is after it."""
        raise self._missing("carry_input")

    # -- the bound engine --------------------------------------------------------------------

    def lower(self, in_shape, out_shape, nonneg: bool, device, dtype) -> list:
        """Stages of bounded operators (``network/ops.py``), a ReLU between consecutive
        ones, computing this layer; ``nonneg``: its input is known to be >= 0."""
        raise self._missing("bound lowering (lower)")

    def nonneg_after(self, nonneg: bool) -> bool:
        """Whether the output is known to be >= 0, given whether the input is."""
        return False

    def segment_fold(self, clear, delta, slack_of):
        """For export: this layer, first in a network, folded into the segment x(s) = clear +
        s delta as C + s D, C = layer(clear) and D = its linear part of delta (float64), with
        ``slack_of(n)`` times the magnitudes of those n-term sums bounding their rounding:
        {"C", "D", "slack_c", "slack_d"}; None when it does not fold."""
        return None

    def gap_map(self):
        """The smooth map its lowering puts between its two stages (itself, for tanh, sigmoid
        and atan inside a network), or None when every gap it makes is a ReLU."""
        return None

    def relu_units(self, in_shape) -> int:
        """How many ReLU units it applies to one sample of ``in_shape``."""
        return 0

    # -- torch, export -----------------------------------------------------------------------

    def torch_module(self, device=None, dtype=None) -> nn.Module:
        raise self._missing("torch module (torch_module)")

    def onnx_nodes(self, writer, cur: str, i: int) -> str:
        """Append this layer's ONNX nodes (``writer.node``, ``writer.const``) reading ``cur``;
        returns the name of the tensor they compute."""
        raise self._missing("ONNX form (onnx_nodes)")

    def float_error(self, state) -> None:
        """Carry the exported graph's error bound through this layer (``state``: intervals
        and the error so far, with the rules of ``sensopt/export/piece.py``)."""
        raise self._missing("float error rule (float_error)")

    # -- simplification ----------------------------------------------------------------------

    def magnitude(self, h):
        """A bound on |output| for inputs bounded by ``h`` >= 0 in magnitude."""
        raise self._missing("magnitude rule (magnitude)")

    def abs_apply(self, err):
        """How an error ``err`` >= 0 on the input reaches the output (|W| err for an affine
        map, err for a 1-Lipschitz one)."""
        raise self._missing("error rule (abs_apply)")

    def expand_units(self, values, in_shape):
        """Values per unit of the layer before (channels) as values per unit after it, for
        a reshape the simplification may see through; None when it may not."""
        return None


__all__ = ["BATCH", "Layer", "check_affine", "pair", "plain", "shown", "whole_pair"]
