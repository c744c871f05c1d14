"""The skip kinds: Residual, ``y = P(x) + F(x)`` (P the identity or affine: a projection
shortcut), and Concat, ``y = cat(x, F(x))``, with ``F`` and ``P`` chains of layer records.

A Network is then a series-parallel graph: a chain whose links may be such blocks, nested
to any depth. The readers make one where a graph adds (or concatenates) a tensor and one
computed from it (``LayerChain.residual``); other branches are refused by name.

The bound engine needs no new rule: the kind lowers to the affine operators and ReLUs it
already bounds. Each operator of the body becomes a :class:`BoundCarry` that computes that
operator on its part of the input and carries the block's input beside it, so the ReLUs of
the body see the carried copy too. When the block's input is known to be >= 0 (it follows a
ReLU: the usual case) the copy passes those ReLUs unchanged, ``relu(x) = x``, and the engine
knows it (``nonneg_reach``: those units are stable). Otherwise, when the body has a ReLU,
the copy is carried as the pair ``(x, -x)`` and restored as ``relu(x) - relu(-x) = x``: the
same function, with the pair's relaxations. A body without a ReLU is affine and carries
``x`` as it is. The last operator adds the copy to the body's output.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torch import nn

from ..errors import NetworkError
from ..ops import BoundAffine
from ..tensors import numel
from .base import Layer


def concat_shape(a: tuple, b: tuple) -> tuple:
    """The shape of two samples concatenated along their first axis (channels or features)."""
    if len(a) != len(b) or tuple(a[1:]) != tuple(b[1:]):
        raise NetworkError(f"cannot concatenate samples of shapes {tuple(a)} and {tuple(b)} along their "
                           "channels: the other dimensions differ")
    return (a[0] + b[0],) + tuple(a[1:])


def _dtype(op):
    w = getattr(op, "weight", None)
    return torch.float64 if w is None else w.dtype


def _device(op):
    """Where an operator's weights are (a projection lowered for CUDA computes there)."""
    w = getattr(op, "weight", None)
    return torch.device("cpu") if w is None else w.device


class BoundIdentity(BoundAffine):
    """The identity on one shape: a body stage with no operator of its own (a ReLU first)."""

    reshape_only = True

    def __init__(self, shape):
        self.in_shape = self.out_shape = tuple(shape)

    def apply(self, x):
        return x

    apply_linear = apply_abs = apply

    def vjp(self, lam):
        return lam

    abs_vjp = vjp

    def nonneg_reach(self, bad):
        return bad


class BoundCarry(BoundAffine):
    """One operator ``inner`` of a residual body with the block's input ``x`` carried beside it.

    The input is ``x`` itself (the body's first operator: ``split`` False) or the flat pair
    (the body's value, the carry); the output is the flat pair, or, for the body's last
    operator (``join``), ``inner``'s output plus the restored ``x``. The carry is ``x``
    (``pair`` False: x >= 0) or ``(x, -x)``, flattened.
    """

    def __init__(self, inner: BoundAffine, skip_shape, pair: bool, split: bool, join: bool, cat: str = "",
                 proj=()):
        self.inner, self.pair, self.split, self.join = inner, bool(pair), bool(split), bool(join)
        self.proj = list(proj) if join else []  # the skip's own affine operators (a projection shortcut)
        self.cat = cat if join else ""  # "" adds the copy back; "skip" / "body": concatenated, that one first
        self.skip_shape = tuple(skip_shape)
        self.n_x = numel(self.skip_shape)
        self.n_c = self.n_x * (2 if self.pair else 1)
        self.n_in, self.n_out = numel(inner.in_shape), numel(inner.out_shape)
        self.in_shape = (self.n_in + self.n_c,) if self.split else tuple(inner.in_shape)
        if not self.join:
            self.out_shape = (self.n_out + self.n_c,)
        elif self.cat:
            self.out_shape = concat_shape(self.skip_shape, tuple(inner.out_shape))
        else:
            self.out_shape = tuple(inner.out_shape)
        if not self.split and tuple(inner.in_shape) != self.skip_shape:
            raise NetworkError(f"a residual body starts on shape {inner.in_shape}, its input is {self.skip_shape}")
        skip_out = tuple(self.proj[-1].out_shape) if self.proj else self.skip_shape
        if self.join and not self.cat and tuple(inner.out_shape) != skip_out:
            raise NetworkError(f"a residual body ends in shape {inner.out_shape}, its skip in {skip_out}")
        if self.proj:  # |P| applied to 0 with the biases: what the projection adds in magnitude
            y = torch.zeros((1,) + self.skip_shape, dtype=torch.float64, device=_device(self.proj[0]))
            for op in self.proj:
                z = op.apply_abs(y.to(_dtype(op)))
                y = z + op.abs_bias(z)
            self.proj_bias = y.reshape(-1).double()

    # -- the parts ---------------------------------------------------------------------------

    def _take(self, x, fork_abs: bool = False):
        """(the inner operator's input, the carry) of an input batch."""
        if self.split:
            return x[:, :self.n_in].reshape((x.shape[0],) + tuple(self.inner.in_shape)), x[:, self.n_in:]
        flat = x.reshape(x.shape[0], -1)
        if not self.pair:
            return x, flat
        return x, torch.cat([flat, flat if fork_abs else -flat], dim=1)

    def _give(self, y, c, absolute: bool = False, mode: str = "apply"):
        """The output batch from the inner operator's output ``y`` and the carry ``c``."""
        if not self.join:
            return torch.cat([y.reshape(y.shape[0], -1), c], dim=1)
        x = c if not self.pair else (c[:, :self.n_x] + c[:, self.n_x:] if absolute else c[:, :self.n_x] - c[:, self.n_x:])
        if self.cat:
            x = x.reshape((x.shape[0],) + self.skip_shape)
            return torch.cat([x, y] if self.cat == "skip" else [y, x], dim=1)
        if self.proj:
            x = x.reshape((x.shape[0],) + self.skip_shape)
            for op in self.proj:
                x = getattr(op, mode)(x)
        return y + x.reshape(y.shape)

    def _parts(self, t):
        """An output batch of a concatenating join as (the skip's part, the body's part)."""
        k = self.skip_shape[0]
        if self.cat == "skip":
            return t[:, :k], t[:, k:]
        return t[:, t.shape[1] - k:], t[:, :t.shape[1] - k]

    def apply(self, x):
        h, c = self._take(x)
        return self._give(self.inner.apply(h), c)

    def apply_linear(self, x):
        h, c = self._take(x)
        return self._give(self.inner.apply_linear(h), c, mode="apply_linear")

    def apply_abs(self, x):
        h, c = self._take(x, fork_abs=True)
        return self._give(self.inner.apply_abs(h), c, absolute=True, mode="apply_abs")

    def _back(self, lam, inner_t, absolute: bool):
        R = lam.shape[0]
        if self.join:
            lam_x, lam_y = self._parts(lam) if self.cat else (lam, lam)
            lam_y = lam_y.reshape((R,) + tuple(self.inner.out_shape))
            for op in reversed(self.proj):  # through the projection's transpose
                lam_x = (op.abs_vjp if absolute else op.vjp)(lam_x.reshape((R,) + tuple(op.out_shape)))
            flat = lam_x.reshape(R, -1)
            lam_c = flat if not self.pair else torch.cat([flat, flat if absolute else -flat], dim=1)
        else:
            lam_y = lam[:, :self.n_out].reshape((R,) + tuple(self.inner.out_shape))
            lam_c = lam[:, self.n_out:]
        lam_h = inner_t(lam_y)
        if self.split:
            return torch.cat([lam_h.reshape(R, -1), lam_c], dim=1)
        back = lam_c if not self.pair else (
            lam_c[:, :self.n_x] + lam_c[:, self.n_x:] if absolute else lam_c[:, :self.n_x] - lam_c[:, self.n_x:])
        return lam_h + back.reshape(lam_h.shape)

    def vjp(self, lam):
        return self._back(lam, self.inner.vjp, False)

    def abs_vjp(self, a):
        return self._back(a, self.inner.abs_vjp, True)

    def _inner_lam(self, lam):
        R = lam.shape[0]
        part = (self._parts(lam)[1] if self.cat else lam) if self.join else lam[:, :self.n_out]
        return part.reshape((R,) + tuple(self.inner.out_shape))

    def bias_dot(self, lam):
        const = self.inner.bias_dot(self._inner_lam(lam))
        lam_p = lam
        for op in reversed(self.proj):
            lam_p = lam_p.reshape((lam.shape[0],) + tuple(op.out_shape))
            const = const + op.bias_dot(lam_p)
            lam_p = op.vjp(lam_p)
        return const

    def fan_in(self):
        if self.cat:  # concatenated: only the pair's restoring subtraction is a new rounding
            return self.inner.fan_in() + (1 if self.pair else 0)
        return self.inner.fan_in() + sum(op.fan_in() for op in self.proj) + ((2 if self.pair else 1) if self.join else 0)

    def abs_bias(self, like):
        if self.join and not self.cat:
            base = self.inner.abs_bias(like)
            if not self.proj:
                return base
            return base + self.proj_bias.reshape(self.out_shape).to(device=like.device, dtype=like.dtype)
        n = numel(self.out_shape)
        return self.bias_vector(n).reshape(self.out_shape).to(device=like.device, dtype=like.dtype)

    def bias_vector(self, size):
        if self.join and not self.cat:
            base = self.inner.bias_vector(size)
            return base + self.proj_bias.to(base.device) if self.proj else base
        body = self.inner.bias_vector(self.n_out)
        zeros = torch.zeros(self.n_x if self.cat else self.n_c, dtype=torch.float64, device=body.device)
        return torch.cat([zeros, body] if self.cat == "skip" else [body, zeros])

    def nonneg_reach(self, bad):
        if self.split:
            bad_h = bad[:, :self.n_in].reshape((1,) + tuple(self.inner.in_shape))
            bad_c = bad[:, self.n_in:]
        else:
            bad_h, flat = bad, bad.reshape(1, -1)
            bad_c = flat if not self.pair else torch.cat([flat, torch.ones_like(flat)], dim=1)
        reach = self.inner.nonneg_reach(bad_h)
        if reach is None:
            reach = torch.ones((1,) + tuple(self.inner.out_shape), dtype=bad.dtype, device=bad.device)
        if self.join:
            back = bad_c if not self.pair else torch.ones_like(bad_c[:, :self.n_x])
            if self.cat:
                back = back.reshape((1,) + self.skip_shape)
                return torch.cat([back, reach] if self.cat == "skip" else [reach, back], dim=1)
            back = back.reshape((1,) + self.skip_shape)
            for op in self.proj:
                nxt = op.nonneg_reach(back)
                back = torch.ones((1,) + tuple(op.out_shape), dtype=bad.dtype, device=bad.device) if nxt is None else nxt
            return reach + back.reshape(reach.shape)
        return torch.cat([reach.reshape(1, -1), bad_c], dim=1)


class _Branches(nn.Module):
    """A skip kind as a torch module: its body and its skip as modules, joined as it joins them."""

    def __init__(self, body: nn.Sequential, skip: nn.Sequential, join):
        super().__init__()
        self.body, self.skip, self.join = body, skip, join

    def forward(self, x):
        return self.join(self.skip(x), self.body(x))


@dataclass(frozen=True, eq=False)
class Residual(Layer):
    """``P(x) + F(x)``, ``F`` the layer records of ``body`` and ``P`` those of ``skip``: the
    identity when empty, else affine layers (a projection shortcut: a 1x1 convolution and its
    BatchNorm, a pool, a Linear); ``F(x)`` and ``P(x)`` of one shape."""

    body: tuple
    skip: tuple = ()

    #: how the skip joins the body's output: "" adds it; "skip" / "body" concatenate, that one first
    cat = ""
    lirpa_ok = False

    def __post_init__(self):
        body = tuple(self.body)
        if not body:
            raise NetworkError("a residual block needs at least one layer in its body")
        for layer in body:
            if not isinstance(layer, Layer):
                raise NetworkError(f"a residual body holds layer records, got {type(layer).__name__}")
            if layer.gap_map() is not None:
                raise NetworkError(f"{layer.kind()} inside a residual body is not supported (only ReLU "
                                   "and clamp activations there)")
        skip = tuple(self.skip)
        for layer in skip:
            if not isinstance(layer, Layer) or layer.gap_map() is not None:
                raise NetworkError(f"a residual skip holds affine layer records, got {type(layer).__name__}")
        if skip and self.cat:
            raise NetworkError("a concatenated skip is the identity: cat(x, F(x))")
        object.__setattr__(self, "body", body)
        object.__setattr__(self, "skip", skip)

    def _skip_shape(self, shape):
        for layer in self.skip:
            shape = layer.out_shape(shape)
        return tuple(shape)

    @staticmethod
    def _walk(layers, hook: str, x):
        """``layers``' ``hook`` (forward, magnitude, abs_apply) applied in turn."""
        for layer in layers:
            x = getattr(layer, hook)(x)
        return x

    def _both(self, hook: str, x):
        """The skip's and the body's ``hook`` of ``x``, joined."""
        return self._join(self._walk(self.skip, hook, x), self._walk(self.body, hook, x))

    def _shapes(self, shape):
        shapes = [tuple(shape)]
        for layer in self.body:
            shapes.append(layer.out_shape(shapes[-1]))
        return shapes

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._both("forward", x)

    def out_shape(self, shape):
        out, skip = self._shapes(shape)[-1], self._skip_shape(shape)
        if tuple(out) != skip:
            what = "its skip's" if self.skip else "its input's (an identity skip)"
            raise NetworkError(f"a residual body maps shape {tuple(shape)} to {tuple(out)}, not to "
                               f"{what} {skip}")
        return skip

    def tensors(self) -> tuple:
        return tuple(t for layer in self.body + self.skip for t in layer.tensors())

    def signature(self) -> str:
        skip = ("|skip:" + ";".join(layer.signature() for layer in self.skip)) if self.skip else ""
        return "Residual[" + ";".join(layer.signature() for layer in self.body) + skip + "]"

    def describe(self) -> str:
        skip = ("; skip " + " ".join(layer.describe() for layer in self.skip)) if self.skip else ""
        return "Residual(" + " ".join(layer.describe() for layer in self.body) + skip + ")"

    def _with(self, body, skip=None) -> "Residual":
        if skip is None or not self.skip:
            return replace(self, body=tuple(body))
        return replace(self, body=tuple(body), skip=tuple(skip))

    def to(self, device=None, dtype=None) -> "Residual":
        return self._with((layer.to(device, dtype) for layer in self.body),
                          [layer.to(device, dtype) for layer in self.skip])

    def as_float64(self, label: str) -> "Residual":
        return self._with((layer.as_float64(f"{label} body {j}") for j, layer in enumerate(self.body)),
                          [layer.as_float64(f"{label} skip {j}") for j, layer in enumerate(self.skip)])

    def relu_units(self, in_shape) -> int:
        return sum(layer.relu_units(s) for layer, s in zip(self.body, self._shapes(in_shape)))

    # -- the bound engine --------------------------------------------------------------------

    def lower(self, in_shape, out_shape, nonneg, device, dtype):
        stages, shape, known = [[]], tuple(in_shape), nonneg
        starts = [shape]  # the shape each stage starts on
        for layer in self.body:
            after = layer.out_shape(shape)
            parts = layer.lower(shape, after, known, device, dtype)
            stages[-1].extend(parts[0])
            for part in parts[1:]:
                cur = stages[-1][-1].out_shape if stages[-1] else starts[-1]
                stages.append(list(part))
                starts.append(tuple(cur))
            known = layer.nonneg_after(known)
            shape = after
        for stage, start in zip(stages, starts):
            if not stage:
                stage.append(BoundIdentity(start))
        flat = [(k, j) for k, stage in enumerate(stages) for j in range(len(stage))]
        first, last = flat[0], flat[-1]
        pair = not nonneg and len(stages) > 1  # a signed copy that crosses a ReLU
        proj, shape, known = [], tuple(in_shape), nonneg
        for layer in self.skip:  # the projection: affine, one stage
            after = layer.out_shape(shape)
            parts = layer.lower(shape, after, known, device, dtype)
            if len(parts) != 1:
                raise NetworkError(f"a residual skip must be affine; {layer.kind()} in it lowers to a ReLU")
            proj.extend(parts[0])
            known, shape = layer.nonneg_after(known), after
        out = []
        for k, stage in enumerate(stages):
            out.append([BoundCarry(op, in_shape, pair=pair, split=(k, j) != first, join=(k, j) == last,
                                   cat=self.cat, proj=proj)
                        for j, op in enumerate(stage)])
        return out

    def nonneg_after(self, nonneg):
        known = skip = nonneg
        for layer in self.body:
            known = layer.nonneg_after(known)
        for layer in self.skip:
            skip = layer.nonneg_after(skip)
        return skip and known

    # -- torch, export -----------------------------------------------------------------------

    def torch_module(self, device=None, dtype=None):
        module = lambda layers: nn.Sequential(*[layer.torch_module(device, dtype) for layer in layers])  # noqa: E731
        return _Branches(module(self.body), module(self.skip), self._join)

    def onnx_nodes(self, w, cur, i):
        y, x = cur, cur
        for j, layer in enumerate(self.body):
            y = layer.onnx_nodes(w, y, f"{i}_{j}")
        for j, layer in enumerate(self.skip):
            x = layer.onnx_nodes(w, x, f"{i}_s{j}")
        return self._onnx_join(w, x, y, i)

    def _onnx_join(self, w, x, y, i) -> str:
        w.node("Add", [x, y], [f"r{i}"], name=f"residual{i}")
        return f"r{i}"

    def float_error(self, st):
        """The body's rules on a copy of the state (``fork``), the skip's on the state, then
        the join (``_float_join``)."""
        body = st.fork()
        for layer in self.body:
            layer.float_error(body)
        for layer in self.skip:
            layer.float_error(st)
        self._float_join(st, body)

    @staticmethod
    def _float_join(st, body) -> None:
        """The sum (``join_add``: the errors add, and the graph's own addition rounds by at
        most u of its magnitude)."""
        st.join_add(body)

    # -- simplification ----------------------------------------------------------------------

    def _join(self, x, y):
        return x + y

    def magnitude(self, h):
        return self._both("magnitude", h)

    def abs_apply(self, err):
        return self._both("abs_apply", err)


@dataclass(frozen=True, eq=False)
class Concat(Residual):
    """``cat(x, F(x))`` along the channels (or features), or ``cat(F(x), x)`` (``first`` is
    "body"): a dense connection. The same lowering as the residual's, the copy concatenated
    instead of added."""

    first: str = field(default="skip")

    def __post_init__(self):
        if self.first not in ("skip", "body"):
            raise NetworkError(f"Concat first must be 'skip' or 'body', got {self.first!r}")
        object.__setattr__(self, "cat", self.first)
        super().__post_init__()

    def _parts(self, x, y):
        return [x, y] if self.first == "skip" else [y, x]

    def _join(self, x, y):
        return torch.cat(self._parts(x, y), dim=1)

    def out_shape(self, shape):
        out = self._shapes(shape)[-1]
        try:
            return concat_shape(*self._parts(tuple(shape), tuple(out)))
        except NetworkError as exc:
            raise NetworkError(f"a concatenated body: {exc}") from None

    def signature(self) -> str:
        return f"Concat[{self.first};" + ";".join(layer.signature() for layer in self.body) + "]"

    def describe(self) -> str:
        return f"Concat({self.first} first: " + " ".join(layer.describe() for layer in self.body) + ")"

    def _onnx_join(self, w, x, y, i) -> str:
        w.node("Concat", self._parts(x, y), [f"r{i}"], name=f"concat{i}", axis=1)
        return f"r{i}"

    def _float_join(self, st, body) -> None:
        """Concatenation moves values: the skip's and the body's states side by side, exact."""
        if self.first == "skip":
            st.join_concat([body], 1)
            return
        body.join_concat([st], 1)
        st.c, st.g, st.r, st.err, st.tape = body.c, body.g, body.r, body.err, body.tape


__all__ = ["BoundCarry", "BoundIdentity", "Concat", "Residual", "concat_shape"]
