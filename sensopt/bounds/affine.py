"""Bounded affine operators: Conv2d, Linear, AvgPool2d, Flatten.

Each operator knows four things about itself, all batched over a leading dimension:

* ``apply(x)``: the operator with its bias (used on centres and on the exact first block);
* ``apply_linear(x)``: without the bias (used on slopes);
* ``apply_abs(x)``: the elementwise absolute operator ``|W| x`` (used on radii and on
  magnitude bounds for the floating-point margin);
* ``vjp(lam)`` and ``bias_dot(lam)``: the transposed operator and ``lam . bias`` for the
  backward (CROWN) pass.

Shapes are per-sample (without the batch dimension).
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import torch
import torch.nn.functional as F

from ..network import AvgPool2d, Conv2d, Flatten, Linear


def _output_padding(in_shape, out_shape, kernel, stride, padding) -> tuple[int, int]:
    """What conv_transpose2d needs to recover the exact input size of a strided window op."""
    (h, w), (ho, wo) = in_shape[1:], out_shape[1:]
    return (h - ((ho - 1) * stride[0] - 2 * padding[0] + kernel[0]),
            w - ((wo - 1) * stride[1] - 2 * padding[1] + kernel[1]))


def _window_transpose(lam, window, weight, stride, padding, in_shape, groups):
    """The transposed window op restricted to an output window.

    ``lam`` (R, C_out, oh, ow) holds coefficients on output rows [y0, y1) and columns
    [x0, x1) (``window``); returns the coefficients on the input rectangle they reach,
    clipped to the input map, and that rectangle.
    """
    y0, _, x0, _ = window
    kh, kw = weight.shape[2:]
    full = F.conv_transpose2d(lam, weight, None, stride, 0, 0, groups)
    iy0, ix0 = y0 * stride[0] - padding[0], x0 * stride[1] - padding[1]
    H, W = in_shape[1:]
    a, b = max(iy0, 0), min(iy0 + full.shape[2], H)
    c, d = max(ix0, 0), min(ix0 + full.shape[3], W)
    return full[:, :, a - iy0:b - iy0, c - ix0:d - ix0], (a, b, c, d)


class BoundAffine(ABC):
    in_shape: tuple
    out_shape: tuple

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


class BoundConv2d(BoundAffine):
    def __init__(self, layer: Conv2d, in_shape, out_shape):
        self.weight = layer.weight
        self.bias = layer.bias
        self.abs_weight = layer.weight.abs()
        self.stride = layer.stride
        self.padding = layer.padding
        self.in_shape = tuple(in_shape)
        self.out_shape = tuple(out_shape)
        self.output_padding = _output_padding(self.in_shape, self.out_shape,
                                              tuple(self.weight.shape[2:]), self.stride, self.padding)

    def apply(self, x):
        return F.conv2d(x, self.weight, self.bias, self.stride, self.padding)

    def apply_linear(self, x):
        return F.conv2d(x, self.weight, None, self.stride, self.padding)

    def apply_abs(self, x):
        return F.conv2d(x, self.abs_weight, None, self.stride, self.padding)

    def vjp(self, lam):
        return F.conv_transpose2d(
            lam, self.weight, None, self.stride, self.padding, self.output_padding
        )

    def bias_dot(self, lam):
        return lam.sum(dim=(2, 3)) @ self.bias

    def vjp_window(self, lam, window):
        return _window_transpose(lam, window, self.weight, self.stride, self.padding,
                                 self.in_shape, groups=1)

    def fan_in(self):
        return int(self.weight[0].numel()) + 1


class BoundLinear(BoundAffine):
    def __init__(self, layer: Linear, in_shape, out_shape):
        self.weight = layer.weight
        self.bias = layer.bias
        self.abs_weight = layer.weight.abs()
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


class BoundAvgPool2d(BoundAffine):
    def __init__(self, layer: AvgPool2d, in_shape, out_shape, device, dtype):
        self.kernel = layer.kernel
        self.stride = layer.stride
        self.padding = layer.padding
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

    def vjp_window(self, lam, window):
        return _window_transpose(lam, window, self.weight, self.stride, self.padding,
                                 self.in_shape, groups=self.in_shape[0])

    def fan_in(self):
        return self.kernel[0] * self.kernel[1]


class BoundFlatten(BoundAffine):
    def __init__(self, in_shape, out_shape):
        self.in_shape = tuple(in_shape)
        self.out_shape = tuple(out_shape)

    def apply(self, x):
        return x.flatten(1)

    apply_linear = apply
    apply_abs = apply

    def vjp(self, lam):
        return lam.reshape((lam.shape[0],) + self.in_shape)


def bound_affine(layer, in_shape, out_shape, device, dtype) -> BoundAffine:
    if isinstance(layer, Conv2d):
        return BoundConv2d(layer, in_shape, out_shape)
    if isinstance(layer, Linear):
        return BoundLinear(layer, in_shape, out_shape)
    if isinstance(layer, AvgPool2d):
        return BoundAvgPool2d(layer, in_shape, out_shape, device, dtype)
    if isinstance(layer, Flatten):
        return BoundFlatten(in_shape, out_shape)
    raise TypeError(f"no bounded operator for {type(layer).__name__}")
