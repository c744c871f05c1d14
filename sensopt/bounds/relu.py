"""The bounded ReLU: CROWN's linear relaxation from pre-activation bounds [l, u].

For a neuron with l < 0 < u (unstable) the relaxation is

    upper:  relu(z) <= u/(u-l) * (z - l)          (the chord)
    lower:  relu(z) >= alpha * z,  alpha = 1 if u > -l else 0   (CROWN's adaptive slope)

Stable neurons are exact: slope 1 (l >= 0) or 0 (u <= 0), intercept 0. The relaxation
holds for every z in [l, u]; the engine guarantees that the pre-activation stays there.

Any lower slope in [0, 1] is sound for an unstable neuron (``alpha * z <= relu(z)`` for
every z when 0 <= alpha <= 1), so the adaptive slope is a choice, not a requirement: the
``crown`` method also tries the slopes exact at one end of the segment, and the ``alpha``
method optimises them (``alpha.py``), both through :meth:`ReluRelaxation.lower_rows`.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ReluRelaxation:
    """Per-neuron relaxation, each tensor shaped (B, n) like the pre-activation bounds."""

    upper_slope: torch.Tensor
    upper_icpt: torch.Tensor
    lower_slope: torch.Tensor
    unstable: torch.Tensor  # bool: where a lower slope in [0, 1] may be chosen (``lower_rows``)
    lower_icpt: torch.Tensor | None = None  # None: 0 (a ReLU's lower bounds pass through 0)

    @staticmethod
    def from_bounds(l: torch.Tensor, u: torch.Tensor) -> "ReluRelaxation":
        active = l >= 0
        unstable = (l < 0) & (u > 0)
        width = torch.where(unstable, u - l, torch.ones_like(u))
        chord = torch.where(unstable, u / width, active.to(u.dtype))
        upper_icpt = torch.where(unstable, -chord * l, torch.zeros_like(u))
        lower = torch.where(unstable, (u > -l).to(u.dtype), active.to(u.dtype))
        return ReluRelaxation(chord, upper_icpt, lower, unstable)

    def forward_forms(self, lo_w, lo_k, up_w, up_k):
        """Relax forward linear forms: z in [lo_w t + lo_k, up_w t + up_k] for t in [-1, 1].

        Returns the forms bounding relu(z). Slopes are nonnegative, so the upper form
        comes from the upper input form and the lower from the lower one.
        """
        lo_k = self.lower_slope * lo_k
        return (
            self.lower_slope * lo_w,
            lo_k if self.lower_icpt is None else lo_k + self.lower_icpt,
            self.upper_slope * up_w,
            self.upper_slope * up_k + self.upper_icpt,
        )

    def backward(self, lam: torch.Tensor, rows: torch.Tensor, lower: torch.Tensor | None = None):
        """Coefficients lam (R, n) on relu(z) -> coefficients on z and a constant (R,).

        ``rows`` gives the batch element of each row; ``lower`` (R, n), if given, replaces
        the lower slopes of those rows (see :meth:`lower_rows`).
        """
        lower = self.lower_slope[rows] if lower is None else lower
        return relax_step(lam, self.upper_slope[rows], lower, self.upper_icpt[rows],
                          None if self.lower_icpt is None else self.lower_icpt[rows])

    def lower_rows(self, alpha: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Lower slopes (R, n) for batch rows ``rows``: ``alpha`` clamped to [0, 1] on the
        unstable neurons, the exact 0 or 1 on the stable ones.

        Differentiable in ``alpha`` (where it is inside [0, 1]); the stable slopes are
        never moved, since there the relaxation is the ReLU itself.
        """
        return torch.where(self.unstable[rows], alpha.clamp(0.0, 1.0), self.lower_slope[rows])


def relax_step(lam, upper_slope, lower_slope, upper_icpt, lower_icpt=None):
    """An upper bound of lam . relu(z) (or of lam . g(z) for a relaxed map g) as
    (coefficients on z, constant per row).

    The upper relaxation is taken where a coefficient is positive, the lower where it is
    negative. All tensors share lam's shape, (R, ...).
    """
    pos = lam.clamp(min=0)
    neg = lam - pos
    const = (pos * upper_icpt).reshape(lam.shape[0], -1).sum(dim=1)
    if lower_icpt is not None:
        const = const + (neg * lower_icpt).reshape(lam.shape[0], -1).sum(dim=1)
    return pos * upper_slope + neg * lower_slope, const


_SLACK = 16 * 2.0 ** -53


def smooth_relaxation(layer, l: torch.Tensor, u: torch.Tensor) -> ReluRelaxation:
    """A map ``g`` between blocks (tanh, sigmoid, atan: ``network/layers/activation.py``),
    relaxed on [l, u] by two parallel lines of the least slope ``m`` of g there
    (``OutputMap.min_slope``):

        g(l) + m (z - l)  <=  g(z)  <=  g(u) + m (z - u)      for z in [l, u],

    both by the mean value theorem; exact where l = u. The intercepts are widened outward
    against their own rounding; no slope is left to choose (``unstable`` is all False)."""
    m = layer.min_slope(l, u)
    gl, gu = layer.g(l), layer.g(u)
    lo_i = gl - m * l
    up_i = gu - m * u
    lo_i = lo_i - _SLACK * (gl.abs() + (m * l).abs() + 1e-300)
    up_i = up_i + _SLACK * (gu.abs() + (m * u).abs() + 1e-300)
    return ReluRelaxation(m, up_i, m, torch.zeros_like(l, dtype=torch.bool), lo_i)
