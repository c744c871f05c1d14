"""The affine operators layer kinds lower to, for the bound engine (``sensopt.bounds``).

A layer kind (``sensopt.network.layers``) says how it is bounded by lowering itself into
these operators, with ReLUs between them (``Layer.lower``): Conv2d, Linear, AvgPool2d and
Flatten each to one, MaxPool2d to grouped convolutions and ReLUs computing the same
function, a kind of its own to one it defines itself (a subclass of :class:`BoundAffine`).
They live below the bound engine so that a kind's module holds its lowering.

Each operator knows these things about itself, all batched over a leading dimension:

* ``apply(x)``: the operator with its bias (used on centres and on the exact first block);
* ``apply_linear(x)``: without the bias (used on slopes);
* ``apply_abs(x)``: the elementwise absolute operator ``|W| x`` (used on radii and on
  magnitude bounds for the floating-point margin);
* ``vjp(lam)`` and ``bias_dot(lam)``: the transposed operator and ``lam . bias`` for the
  backward (CROWN) pass;
* ``abs_vjp(a)``, ``abs_bias(like)`` and ``bias_vector(size)``: ``|W|^T a`` and ``|b|``, which
  the rounding model (``bounds/margin.py``) carries;
* ``nonneg_reach(bad)``: which outputs can be negative when the inputs ``bad`` can be
  (``bounds/compiled.py`` raises the lower bounds of the others to zero); None when the
  operator cannot say;
* ``windowed`` (``vjp_unclipped`` and ``window_origin`` exist: a backward pass stays inside a
  receptive field, ``bounds/windows.py``) and
  ``reshape_only`` (values are moved, never changed);
* Conv2d and Linear also ``scatter`` (the operator on inputs nonzero at a few entries) and
  ``gather`` (chosen entries of the transposed operator), which ``bounds/first_relu.py`` uses.

Shapes are per-sample (without the batch dimension).
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import torch
import torch.nn.functional as F



def _output_padding(in_shape, out_shape, kernel, stride, padding) -> tuple[int, int]:
    """What conv_transpose2d needs to recover the exact input size of a strided window op."""
    (h, w), (ho, wo) = in_shape[1:], out_shape[1:]
    return (h - ((ho - 1) * stride[0] - 2 * padding[0] + kernel[0]),
            w - ((wo - 1) * stride[1] - 2 * padding[1] + kernel[1]))


class BoundAffine(ABC):
    in_shape: tuple
    out_shape: tuple
    #: ``vjp_unclipped`` and ``window_origin`` exist: backward passes through it can stay
    #: inside a receptive field (``bounds/windows.py``)
    windowed = False
    #: it only moves values (a reshape): it does not count as an operator that changes them
    reshape_only = False

    @abstractmethod
    def apply(self, x):
        """x (N, *in_shape) -> (N, *out_shape), bias included."""

    @abstractmethod
    def apply_linear(self, x):
        """The operator without its bias."""

    @abstractmethod
    def apply_abs(self, x):
        """|W| x, without bias."""

    @abstractmethod
    def vjp(self, lam):
        """lam (R, *out_shape) -> lam W, shape (R, *in_shape)."""

    def bias_dot(self, lam):
        """lam (R, *out_shape) -> (R,) contribution of the bias; zero when there is none."""
        return lam.new_zeros(lam.shape[0])

    def fan_in(self) -> int:
        """Largest number of terms summed into one output (for the rounding-error bound)."""
        return 1

    @abstractmethod
    def abs_vjp(self, a):
        """|W|^T a: a (1, *out_shape) -> (1, *in_shape)."""

    def abs_bias(self, like):
        """|b| shaped to broadcast over ``like`` (a batch of outputs), or 0.0 without a bias."""
        b = getattr(self, "bias", None)
        if b is None:
            return 0.0
        b = b.abs()
        if like.dim() == 4:
            return b.reshape(1, -1, 1, 1)
        return b

    def bias_vector(self, size):
        """|b| per output entry, flattened (``size`` entries), float64; zeros without a bias."""
        b = getattr(self, "bias", None)
        if b is None:
            return torch.zeros(size, dtype=torch.float64)
        b = b.abs()
        if b.numel() != size:  # a convolution's bias, one per channel
            b = b.repeat_interleave(size // b.numel())
        return b.to(torch.float64)

    def nonneg_reach(self, bad):
        """(1, *out_shape), nonzero exactly where an output can be negative when the inputs
        nonzero in ``bad`` (1, *in_shape) can be and the others are >= 0; None when this
        operator cannot say (every output is then taken as possibly negative)."""
        return None


class BoundConv2d(BoundAffine):
    """A convolution; ``groups`` > 1 only for the max pool's lowering (``maxpool.py``),
    whose operators never reach ``taps``, ``scatter`` or ``gather``."""

    windowed = True

    def __init__(self, weight, bias, stride, padding, in_shape, out_shape, groups: int = 1):
        self.groups = int(groups)
        self.weight = weight
        self.bias = bias
        self.abs_weight = weight.abs()
        self.stride = tuple(stride)
        self.padding = tuple(padding)
        self.in_shape = tuple(in_shape)
        self.out_shape = tuple(out_shape)
        self.output_padding = _output_padding(self.in_shape, self.out_shape,
                                              tuple(self.weight.shape[2:]), self.stride, self.padding)

    def apply(self, x):
        return F.conv2d(x, self.weight, self.bias, self.stride, self.padding, 1, self.groups)

    def apply_linear(self, x):
        return F.conv2d(x, self.weight, None, self.stride, self.padding, 1, self.groups)

    def apply_abs(self, x):
        return F.conv2d(x, self.abs_weight, None, self.stride, self.padding, 1, self.groups)

    def vjp(self, lam):
        return F.conv_transpose2d(
            lam, self.weight, None, self.stride, self.padding, self.output_padding, self.groups
        )

    def bias_dot(self, lam):
        return lam.sum(dim=(2, 3)) @ self.bias

    def vjp_unclipped(self, lam):
        """The transposed operator on an output window, to the whole input rectangle it
        reaches (not clipped to the map; :meth:`window_origin` says where it starts)."""
        return F.conv_transpose2d(lam, self.weight, None, self.stride, 0, 0, self.groups)

    def window_origin(self, y, x):
        """Where the input rectangle of an output window starting at (y, x) starts."""
        return y * self.stride[0] - self.padding[0], x * self.stride[1] - self.padding[1]

    def fan_in(self):
        return int(self.weight[0].numel()) + 1

    def abs_vjp(self, a):
        return F.conv_transpose2d(a, self.abs_weight, None, self.stride, self.padding,
                                  self.output_padding, self.groups)

    def nonneg_reach(self, bad):
        # an output can be negative if it reaches a possibly negative input, has a negative
        # weight, or a negative bias; each term is nonnegative, so the sum is zero exactly
        # when every term is
        neg = (-self.weight).clamp(min=0)
        reach = self.apply_abs(bad) + F.conv2d(torch.ones_like(bad), neg, None, self.stride, self.padding,
                                               groups=self.groups)
        return reach + (-self.bias).clamp(min=0).reshape(1, -1, 1, 1)

    def taps(self, index):
        """Every (entry, kernel tap) that reaches an output, for flat input indices
        ``index``: the entry, the output position (oy * OW + ox) and the tap's column
        W[:, c, ky, kx] (pairs, C_out), sorted by entry."""
        C, H, W = self.in_shape
        _, OH, OW = self.out_shape
        kh, kw = self.weight.shape[2:]
        (sy, sx), (py, px) = self.stride, self.padding
        c, y, x = index // (H * W), (index // W) % H, index % W
        dev = index.device
        ny = y[:, None] + py - torch.arange(kh, device=dev)[None]  # (E, kh): sy * oy
        nx = x[:, None] + px - torch.arange(kw, device=dev)[None]
        vy = (ny >= 0) & (ny < OH * sy) & (ny % sy == 0)
        vx = (nx >= 0) & (nx < OW * sx) & (nx % sx == 0)
        e, ky, kx = torch.nonzero(vy[:, :, None] & vx[:, None, :], as_tuple=True)
        out = (ny[e, ky] // sy) * OW + nx[e, kx] // sx
        taps = self.weight.permute(1, 2, 3, 0)  # (C, kh, kw, C_out)
        return e, out, taps[c[e], ky, kx]

    @property
    def grid(self):
        """(output channels, output positions): how ``taps`` lays out the output."""
        return self.out_shape[0], self.out_shape[1] * self.out_shape[2]

    def scatter(self, B, rows, index, values, abs_values=None, max_elems=1 << 22, taps=None):
        return _scatter(self, B, rows, index, values, abs_values, max_elems, taps)

    def gather(self, lam, rows, index, max_elems=1 << 22, taps=None):
        return _gather(self, lam, rows, index, max_elems, taps)

    def taps_in_chunks(self, index, max_elems=1 << 22):
        """:meth:`taps` of ``index`` in chunks of about ``max_elems`` tap values: (slice of
        the entries, their taps) each."""
        return _chunks(self, index, 1, max_elems, None)


class BoundLinear(BoundAffine):
    def __init__(self, weight, bias, in_shape, out_shape):
        self.weight = weight
        self.bias = bias
        self.abs_weight = weight.abs()
        self.in_shape = tuple(in_shape)
        self.out_shape = tuple(out_shape)

    def apply(self, x):
        return F.linear(x, self.weight, self.bias)

    def apply_linear(self, x):
        return F.linear(x, self.weight)

    def apply_abs(self, x):
        return F.linear(x, self.abs_weight)

    def vjp(self, lam):
        return lam @ self.weight

    def bias_dot(self, lam):
        return lam @ self.bias

    def fan_in(self):
        return int(self.weight.shape[1]) + 1

    def abs_vjp(self, a):
        return a @ self.abs_weight

    def nonneg_reach(self, bad):
        neg = (-self.weight).clamp(min=0)  # as BoundConv2d.nonneg_reach
        return self.apply_abs(bad) + F.linear(torch.ones_like(bad), neg) + (-self.bias).clamp(min=0)

    def taps(self, index):
        """As :meth:`BoundConv2d.taps`: one tap per entry, its column of W."""
        e = torch.arange(index.shape[0], device=index.device)
        return e, torch.zeros_like(e), self.weight.t()[index]

    @property
    def grid(self):
        return self.weight.shape[0], 1

    def scatter(self, B, rows, index, values, abs_values=None, max_elems=1 << 22, taps=None):
        return _scatter(self, B, rows, index, values, abs_values, max_elems, taps)

    def gather(self, lam, rows, index, max_elems=1 << 22, taps=None):
        return _gather(self, lam, rows, index, max_elems, taps)



def _chunks(op, index, width, max_elems, taps):
    """(slice of entries, their taps) in chunks of about ``max_elems`` tap values; precomputed
    ``taps`` (for all entries) come back whole."""
    if taps is not None:
        yield slice(0, index.shape[0]), taps
        return
    step = max(1, max_elems // max(op.grid[0] * width * 8, 1))
    for st in range(0, index.shape[0], step):
        sl = slice(st, st + step)
        yield sl, op.taps(index[sl])


def _scatter(op, B, rows, index, values, abs_values, max_elems, taps):
    """W v summed over sparse inputs: entry e puts ``values[e]`` (E, nv) at input
    ``index[e]`` of batch row ``rows[e]``. Returns (nv, B, out_size), and with
    ``abs_values`` (E, na) also |W| applied to those, (na, B, out_size), else None.

    One value set at a time, in 2-D: on CPU a (taps, C_out, n) outer product and a 3-D
    index_add cost 3x as much as n of each in 2-D."""
    C_out, npos = op.grid
    nv = values.shape[1]
    na = 0 if abs_values is None else abs_values.shape[1]
    out = values.new_zeros(nv + na, B * npos, C_out)
    for sl, (e, pos, cols) in _chunks(op, index, 1, max_elems, taps):
        at = rows[sl][e] * npos + pos
        v = values[sl][e]
        for j in range(nv):
            out[j].index_add_(0, at, cols * v[:, j:j + 1])
        if na:
            cols_abs, va = cols.abs(), abs_values[sl][e]
            for j in range(na):
                out[nv + j].index_add_(0, at, cols_abs * va[:, j:j + 1])
    # (n, B * npos, C_out) -> (n, B, C_out * npos), the operator's flat order
    out = out.reshape(nv + na, B, npos, C_out).transpose(2, 3).reshape(nv + na, B, -1)
    return out[:nv], (out[nv:] if na else None)


def _gather(op, lam, rows, index, max_elems, taps):
    """(W^T lam)[rows[e], index[e]] for every entry. ``lam`` (R, out_size) gives (E,);
    ``lam`` (R, out_size, n), n coefficient sets at once, gives (E, n)."""
    C_out, npos = op.grid
    flat = lam.dim() == 2
    lam3 = lam[..., None] if flat else lam
    n = lam3.shape[-1]
    # (n, R * npos, C_out): one coefficient set at a time, in 2-D (as _scatter)
    lam_t = lam3.reshape(lam3.shape[0], C_out, npos, n).permute(3, 0, 2, 1).reshape(n, -1, C_out)
    out = lam.new_zeros(n, index.shape[0])
    for sl, (e, pos, cols) in _chunks(op, index, 1, max_elems, taps):
        at = rows[sl][e] * npos + pos
        for j in range(n):
            out[j, sl].index_add_(0, e, (cols * lam_t[j][at]).sum(dim=1))
    return out[0] if flat else out.t()


class BoundAvgPool2d(BoundAffine):
    windowed = True

    def __init__(self, kernel, stride, padding, in_shape, out_shape, device, dtype):
        self.kernel = tuple(kernel)
        self.stride = tuple(stride)
        self.padding = tuple(padding)
        self.in_shape = tuple(in_shape)
        self.out_shape = tuple(out_shape)
        c = self.in_shape[0]
        kh, kw = self.kernel
        # The transpose of average pooling is a grouped transposed convolution.
        self.weight = torch.full((c, 1, kh, kw), 1.0 / (kh * kw), device=device, dtype=dtype)
        self.output_padding = _output_padding(self.in_shape, self.out_shape, self.kernel,
                                              self.stride, self.padding)

    def apply(self, x):
        return F.avg_pool2d(x, self.kernel, self.stride, self.padding, count_include_pad=True)

    apply_linear = apply
    apply_abs = apply  # all weights are positive

    def vjp(self, lam):
        return F.conv_transpose2d(
            lam, self.weight, None, self.stride, self.padding, self.output_padding,
            groups=self.in_shape[0],
        )

    def vjp_unclipped(self, lam):  # as BoundConv2d's
        return F.conv_transpose2d(lam, self.weight, None, self.stride, 0, 0, self.in_shape[0])

    def window_origin(self, y, x):
        return y * self.stride[0] - self.padding[0], x * self.stride[1] - self.padding[1]

    def fan_in(self):
        return self.kernel[0] * self.kernel[1]

    abs_vjp = vjp  # positive weights

    def nonneg_reach(self, bad):
        return self.apply(bad)


class BoundFlatten(BoundAffine):
    reshape_only = True

    def __init__(self, in_shape, out_shape):
        self.in_shape = tuple(in_shape)
        self.out_shape = tuple(out_shape)

    def apply(self, x):
        return x.flatten(1)

    apply_linear = apply
    apply_abs = apply

    def vjp(self, lam):
        return lam.reshape((lam.shape[0],) + self.in_shape)
    abs_vjp = vjp

    def nonneg_reach(self, bad):
        return self.apply(bad)


__all__ = ["BoundAffine", "BoundAvgPool2d", "BoundConv2d", "BoundFlatten", "BoundLinear"]
