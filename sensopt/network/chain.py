"""Graphs read as a chain of layers (``onnx_reader.py``, ``tracing.py``): every fold in one place."""
from __future__ import annotations

import torch

from ..core import params
from .errors import NetworkError
from .layers import BATCH, Concat, Flatten, Residual
from .model import Network
from .tensors import checked_float64, numel, shape_str


def _affine(layers, shape) -> bool:
    """``layers`` (from one sample of ``shape``) lower to affine operators only: no ReLU, no map."""
    for layer in layers:
        after = layer.out_shape(shape)
        if layer.gap_map() is not None or len(layer.lower(shape, after, False, torch.device("cpu"),
                                                          torch.float64)) != 1:
            return False
        shape = after
    return True


class LayerChain:
    """Layer records gathered from a graph read node by node, in order, with the shape of
    one sample of the live tensor; ``finish`` makes the Network. Both graph readers
    (ONNX files and torch.fx traces) build their networks here, so every fold is written
    once (the arithmetic by the records' own ``absorb_affine`` / ``absorb_input``, the
    records that fold, such as BatchNorm, by their ``fold_into`` / ``input_affine``):

    - arithmetic with a constant (add, sub, mul, div; a scalar, per channel or per
      element) before the first Conv2d/Linear is the input normalisation x -> a*x + b,
      kept pending and folded into that layer exactly: into a Linear always, into a
      Conv2d when a and b are per channel and, if the Conv2d pads, b is 0 (the zero
      padding of the normalised input is not a zero of the raw input, so a shift would
      change the border outputs: that is refused, never approximated);
    - the same arithmetic right after a Conv2d/Linear is folded into its weight and bias;
    - BatchNorm is folded into the Conv2d/Linear right before it, or is a normalisation
      when it comes before the first one (``layers/batchnorm.py``).

    An identity skip, ``x + F(x)``, is read in two calls: ``fork`` where ``x`` is computed
    and used twice (nothing after it may fold into the layers before it), and ``residual``
    at the addition, which makes the layers read since the fork the body of one
    :class:`~sensopt.network.layers.Residual` record.

    ``where`` names the node in every message (its op type and position).
    """

    def __init__(self, input_shape, side: tuple | None = None):
        """``side``: the :meth:`fork` token of the skip branch this chain reads (:meth:`side`)."""
        self.input_shape = tuple(int(d) for d in input_shape)
        self.is_side, self.token = side is not None, side
        if not self.is_side:
            if len(self.input_shape) != 3 or min(self.input_shape) < 1:
                raise NetworkError(f"input_shape must be (C,H,W) of positive sizes, got {input_shape}")
            # a normalisation keeps a few tensors of one sample: checked before any is made
            params.require_memory(f"the input, one sample of shape {self.input_shape} in float64 (with its "
                                  "normalisation),", 8 * 4 * numel(self.input_shape), NetworkError)
        self.shape = self.input_shape  # one sample of the live tensor
        self.layers: list = []
        self.pending = None  # (a, b), tensors of self.shape: the input normalisation so far
        self.squeezed = None  # where the output was squeezed to (batch,): nothing may follow
        self.fence = 0  # no fold reaches into layers before this index (a fork's)

    def _open(self, where: str) -> None:
        if self.squeezed is not None:
            raise NetworkError(f"{where} comes after the output was squeezed ({self.squeezed})")

    def _before_layers(self) -> bool:
        return not self.is_side and all(layer.reshape_only for layer in self.layers)

    def _can_fold(self) -> bool:
        return len(self.layers) > self.fence

    def fork(self, where: str) -> tuple:
        """The live tensor is used twice (a skip starts here): a token for :meth:`residual`."""
        self._open(where)
        early = self.pending is not None or self._before_layers()
        if not early:
            self.fence = len(self.layers)
        return (len(self.layers), self.shape, early)

    @staticmethod
    def _skip_start(token: tuple, where: str) -> tuple:
        """(start, shape) of a :meth:`fork` token a skip may start from."""
        start, shape, early = token
        if early:
            raise NetworkError(f"{where}: a skip connection from before the first Conv or Linear layer "
                               "is not supported")
        return start, shape

    def side(self, token: tuple, where: str) -> "LayerChain":
        """A chain for a skip's own layers (a projection shortcut), read from the tensor of
        ``token`` (a :meth:`fork`); :meth:`residual` takes its layers as the skip."""
        self._skip_start(token, where)
        return LayerChain(token[1], side=token)

    def residual(self, token: tuple, where: str, cat: str = "", skip=None) -> None:
        """The live tensor plus the tensor of ``token`` (a :meth:`fork`): the layers since
        then become one Residual record, ``x + F(x)``; with ``cat`` ("skip" or "body": which
        comes first) one Concat record, the two concatenated along the channels."""
        self._open(where)
        start, shape = self._skip_start(token, where)
        if not cat and not skip and tuple(shape) != tuple(self.shape):
            raise NetworkError(f"{where}: adds a tensor of shape {shape_str(shape)} to one of shape "
                               f"{shape_str(self.shape)}")
        body, skip = self.layers[start:], list(skip or [])
        if not body:
            raise NetworkError(f"{where}: combines a tensor with itself; sensopt reads x + F(x) and "
                               "cat(x, F(x)) with F of at least one layer")
        if skip and not _affine(skip, shape):  # the reader met the projection first: swap the branches
            if not _affine(body, shape):
                raise NetworkError(f"{where}: adds two branches that both have activations; sensopt reads "
                                   "x + F(x) and P(x) + F(x) with P affine (a projection shortcut)")
            body, skip = skip, body
        try:
            record = Concat(tuple(body), first=cat) if cat else Residual(tuple(body), tuple(skip))
            out = record.out_shape(shape)
        except NetworkError as exc:
            raise NetworkError(f"{where}: {exc}") from None
        self.layers[start:] = [record]
        self.shape = out
        self.fence = len(self.layers)

    def _constant(self, value, where: str) -> torch.Tensor:
        """``value`` (a number or a tensor) broadcast to one sample, float64."""
        if isinstance(value, bool) or not isinstance(value, (int, float, torch.Tensor)):
            raise NetworkError(f"{where}: a constant of type {type(value).__name__} is not supported")
        if isinstance(value, torch.Tensor):
            if value.dtype == torch.bool or value.is_complex():
                raise NetworkError(f"{where}: a constant of dtype {value.dtype} is not supported")
            if not value.is_floating_point():
                value = value.to(torch.float64)
            value = checked_float64(f"{where}: constant", value)
        else:
            value = torch.tensor(float(value), dtype=torch.float64)
            if not torch.isfinite(value):
                raise NetworkError(f"{where}: the constant {float(value)} is not finite")
        target = (1,) + self.shape
        try:
            ok = torch.broadcast_shapes(value.shape, target) == torch.Size(target)
        except RuntimeError:
            ok = False
        if not ok:
            raise NetworkError(
                f"{where}: a constant of shape {shape_str(value.shape)} does not broadcast "
                f"over one sample of shape {shape_str(self.shape)}"
            )
        return value.expand(target)[0].clone()

    def arithmetic(self, op: str, value, where: str, constant_first: bool = False) -> None:
        """The live tensor ``op`` (add, sub, mul, div) a constant (``constant_first``:
        the constant ``op`` the tensor). A scalar may follow the squeezed output (``2 * y``)."""
        if self.squeezed is None or numel(getattr(value, "shape", ())) != 1:
            self._open(where)
        c = self._constant(value, where)
        one, zero = torch.ones_like(c), torch.zeros_like(c)
        if op == "add":
            a, b = one, c
        elif op == "sub":
            a, b = (-one, c) if constant_first else (one, -c)
        elif op == "mul":
            a, b = c, zero
        elif op == "div":
            if constant_first:
                raise NetworkError(f"{where}: a constant divided by the tensor is not affine")
            if (c == 0).any():
                raise NetworkError(f"{where}: divides by zero")
            a, b = 1.0 / c, zero
        else:
            raise NetworkError(f"{where}: unsupported arithmetic {op!r}")
        self._affine(a, b, where)

    def _affine(self, a: torch.Tensor, b: torch.Tensor, where: str) -> None:
        """x -> a*x + b on the live tensor (a, b of its per-sample shape)."""
        if self._before_layers():
            if self.pending is not None:
                pa, pb = self.pending
                a, b = a * pa, a * pb + b
            if not (torch.isfinite(a).all() and torch.isfinite(b).all()):
                raise NetworkError(f"{where}: the input normalisation overflows")
            self.pending = (a, b)
            return
        if not self.layers:
            raise NetworkError(f"{where}: arithmetic with a constant at the start of a skip branch is not supported")
        last = self.layers[-1]
        record = last.absorb_affine(a, b, where) if self._can_fold() else None
        if record is None:
            raise NetworkError(
                f"{where}: arithmetic with a constant after {type(last).__name__} is not supported "
                "(only on the input, before the first Conv/Linear, or right after a Conv/Linear)"
            )
        if not all(torch.isfinite(t).all() for t in record.tensors()):
            raise NetworkError(f"{where}: folding the constant into the layer before overflows")
        self.layers[-1] = record

    def layer(self, record, where: str) -> None:
        """Append a layer record (float64 tensors), or fold it: into the input normalisation
        before the first Conv/Linear (``input_affine``), or into the record before it
        (``fold_into``)."""
        self._open(where)
        if self._before_layers():
            norm = record.input_affine(self.shape, where)
            if norm is not None:
                self._affine(*norm, where)
                return
        elif self._can_fold():
            merged = record.fold_into(self.layers[-1], where)
            if merged is not None:
                self.layers[-1] = merged
                return
        if self.pending is not None and not (record.reshape_only or record.absorbs_input):
            raise NetworkError(
                f"{where}: the input normalisation must be followed by the first Conv or "
                f"Linear layer, not by {type(record).__name__}"
            )
        try:
            shape = record.out_shape(self.shape)
        except NetworkError as exc:
            raise NetworkError(f"{where}: {exc}") from None
        if self.pending is not None:
            if record.reshape_only:
                self.pending = record.carry_input(*self.pending)
            else:
                record = record.absorb_input(*self.pending, where)
                self.pending = None
                if not all(torch.isfinite(t).all() for t in record.tensors()):
                    raise NetworkError(f"{where}: folding the input normalisation overflows")
        self.layers.append(record)
        self.shape = shape

    def reshape(self, dims, where: str) -> None:
        """A reshape to ``dims`` (ints, -1 and BATCH): a flatten to (batch, -1), or the one
        output per sample to (batch,)."""
        self._open(where)
        dims = list(dims)
        n = numel(self.shape)
        if n == 1 and len(dims) == 1 and dims[0] in (-1, BATCH):
            self.squeeze(where)
            return
        first_ok = len(dims) == 2 and (dims[0] == BATCH or (dims[0] == -1 and dims[1] == n))
        if not (first_ok and dims[1] in (-1, n)):
            shown = "(" + ", ".join(str(d) for d in dims) + ")"
            raise NetworkError(
                f"{where}: a reshape to {shown} is not supported; only a flatten of one sample "
                f"of shape {shape_str(self.shape)} to (batch, -1) or (batch, {n})"
            )
        self.layer(Flatten(), where)

    def squeeze(self, where: str) -> None:
        """The one output per sample squeezed to (batch,); nothing may follow it."""
        self._open(where)
        if numel(self.shape) != 1:
            raise NetworkError(
                f"{where}: squeezes one sample of shape {shape_str(self.shape)}; only the "
                "single output may be squeezed"
            )
        self.squeezed = where

    def finish(self, name: str = "") -> Network:
        if self.pending is not None:
            raise NetworkError("the input normalisation is not followed by a Conv or Linear layer")
        if self._before_layers():
            raise NetworkError("there is no Conv or Linear layer between the input and the output")
        return Network(tuple(self.layers), self.input_shape, name)


class Skips:
    """The skips a graph reader meets on ``chain``, keyed by the reader's own tensor handles
    (ONNX names, torch.fx nodes): tensors read twice (``fork`` tokens) and the side chains of
    projection shortcuts that read from them. Both readers keep their skips here."""

    def __init__(self, chain: LayerChain):
        self.chain = chain
        self.tokens: dict = {}  # tensor read twice -> its LayerChain.fork token
        self.sides: dict = {}  # tensor a skip branch computed last -> that branch's chain

    def fork(self, tensor, where: str) -> None:
        """``tensor``, the live one, is read twice: a skip may start there."""
        self.tokens[tensor] = self.chain.fork(where)

    def branch(self, src, where: str) -> "LayerChain | None":
        """The side chain whose live tensor is ``src`` (started when ``src`` is a fork's and
        comes after the first layer), or None: ``src`` is an earlier tensor of no skip."""
        side = self.sides.get(src)
        token = self.tokens.get(src)
        if side is None and token is not None and not token[2]:
            side = self.chain.side(token, where)
            self.sides[src] = side
        return side if side is not None and self.sides.get(src) is side else None

    def advance(self, side: LayerChain, src, out) -> None:
        """``side`` read one node from ``src`` to ``out``: ``out`` is its live tensor now."""
        del self.sides[src]
        self.sides[out] = side

    def join(self, other, where: str, cat: str = "") -> bool:
        """The live tensor joined with ``other``: a fork's tensor (``x + F(x)``, or with ``cat``
        a concatenation) or, for a sum, a side chain's (``P(x) + F(x)``). False when ``other``
        is neither (the reader refuses the node)."""
        if other in self.tokens:
            self.chain.residual(self.tokens[other], where, cat=cat)
            return True
        if not cat and other in self.sides:
            side = self.sides[other]
            self.chain.residual(side.token, where, skip=side.layers)
            return True
        return False


__all__ = ["BATCH", "LayerChain", "Skips"]
