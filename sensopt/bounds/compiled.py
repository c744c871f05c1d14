"""A network prepared for bounding: affine blocks separated by ReLUs.

``compile_network`` turns a :class:`~sensopt.network.model.Network` into blocks
``z_1 = A_1 x``, ``z_k = A_k relu(z_{k-1})``, the output being ``z_K``. Each block is a
chain of bounded affine operators (``sensopt/network/ops.py``); every layer says which, by
its ``lower`` (stages of operators with a ReLU between consecutive ones: a ReLU itself is
two empty stages, a max pool affine operators and ReLUs computing the same function, see
``sensopt/network/layers/pool.py``). Consecutive affine layers belong to one block, so the
first block is exact on a segment: ``z_1(s) = A_1 clear + s A_1' (cond - clear)``.

Each block after the first also knows which of its outputs are nonnegative whatever its
input (``Block.nonneg``): its input is a ReLU's output, so a unit that combines it with
nonnegative weights and a nonnegative bias is nonnegative, and the engine may raise that
unit's lower bound to zero. The max pool's carried values are such units.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..network.layers import ReLU
from ..network.layers.residual import BoundIdentity
from ..network.model import Network
from ..network.ops import BoundAffine
from .relu import ReluRelaxation, smooth_relaxation


@dataclass
class Block:
    ops: list  # list[BoundAffine]
    in_shape: tuple
    out_shape: tuple
    nonneg: torch.Tensor | None = None  # (size,) bool: outputs >= 0 for every input >= 0

    @property
    def size(self) -> int:
        n = 1
        for d in self.out_shape:
            n *= d
        return n

    @property
    def spatial(self) -> bool:
        """Only window operators (Conv2d, AvgPool2d): backward passes can stay windowed."""
        return bool(self.ops) and all(op.windowed for op in self.ops)

    @property
    def chained(self) -> bool:
        """More than one operator that changes values (Flatten only reshapes)."""
        return sum(not op.reshape_only for op in self.ops) > 1

    def apply(self, x):
        for op in self.ops:
            x = op.apply(x)
        return x

    def apply_linear(self, x):
        for op in self.ops:
            x = op.apply_linear(x)
        return x

    def apply_abs(self, x):
        for op in self.ops:
            x = op.apply_abs(x)
        return x

    def backward(self, lam):
        """lam (R, *out_shape) -> (lam A, lam . bias) with lam A shaped (R, *in_shape)."""
        const = lam.new_zeros(lam.shape[0])
        for op in reversed(self.ops):
            const = const + op.bias_dot(lam)
            lam = op.vjp(lam)
        return lam, const

    def fan_in(self) -> int:
        n = 1
        for op in self.ops:
            n = max(n, op.fan_in())
        return n


@dataclass(frozen=True)
class Gap:
    """What sits between two blocks: a ReLU (``layer`` None), or a smooth map ``g`` of an
    activation kind (tanh, sigmoid, atan inside the network), relaxed by
    :func:`~sensopt.bounds.relu.smooth_relaxation`."""

    layer: object = None

    @property
    def relu(self) -> bool:
        return self.layer is None

    @property
    def nonneg(self) -> bool:
        """Its outputs are >= 0 whatever its input."""
        return self.layer is None or self.layer.g_range[0] >= 0

    def apply(self, z):
        return torch.relu(z) if self.layer is None else self.layer.g(z)

    def relax(self, l, u) -> ReluRelaxation:
        return ReluRelaxation.from_bounds(l, u) if self.layer is None else smooth_relaxation(self.layer, l, u)

    def magnitude(self, h):
        """A bound on |gap(z)| for |z| <= h (a float or a tensor)."""
        return h if self.layer is None else self.layer.g_bound(h)

    @property
    def rounding(self) -> float:
        """A bound on one float evaluation's error per unit, in units of u: 0 for a ReLU
        (exact), 4 sup|g| for a map (libm's and SLEEF's are within 1 ulp, taken twice)."""
        return 0.0 if self.layer is None else 4.0 * self.layer.g_sup


RELU = Gap()


@dataclass
class CompiledNetwork:
    blocks: list  # list[Block]; a gap (``gaps``: a ReLU, or a smooth map) follows every block but the last
    input_shape: tuple
    device: torch.device
    dtype: torch.dtype
    gaps: tuple = ()  # one per block but the last; () when every one is a ReLU

    def __post_init__(self):
        if not self.gaps:
            self.gaps = (RELU,) * max(len(self.blocks) - 1, 0)

    @property
    def depth(self) -> int:
        return len(self.blocks)

    def act(self, i: int, z):
        """The gap after block ``i`` applied to ``z``."""
        return self.gaps[i].apply(z)

    def forward(self, x):
        for i, block in enumerate(self.blocks):
            x = block.apply(x)
            if i < len(self.blocks) - 1:
                x = self.act(i, x)
        return x.reshape(x.shape[0])


def _nonneg_units(ops, in_shape, device, dtype) -> torch.Tensor | None:
    """Which outputs of ``ops`` are nonnegative for every nonnegative input, or None when
    none is (or an operator is of a kind this does not know)."""
    bad = torch.zeros((1,) + tuple(in_shape), device=device, dtype=dtype)  # inputs that can be < 0
    for op in ops:
        reach = op.nonneg_reach(bad)
        if reach is None:
            return None
        bad = (reach != 0).to(dtype)
    mask = bad.reshape(-1) == 0
    return mask if bool(mask.any()) else None


def relu_first(layers: list) -> list:
    """``layers`` with every layer that commutes with the ReLU (``commutes_with_relu``: a
    max pool) and that a ReLU follows, and no ReLU precedes, swapped with that ReLU (the
    same function); its lowering is then on a nonnegative input."""
    out = list(layers)
    for i in range(len(out) - 1):
        if out[i].commutes_with_relu and isinstance(out[i + 1], ReLU) and not (
                i > 0 and isinstance(out[i - 1], ReLU)):
            out[i], out[i + 1] = out[i + 1], out[i]
    return out


def compile_network(network: Network) -> CompiledNetwork:
    device, dtype = network.device, network.dtype
    layers = relu_first(network.layers)
    if layers != list(network.layers):
        network = Network(tuple(layers), network.input_shape, network.name)
    blocks: list[Block] = []
    gaps: list[Gap] = []
    ops: list[BoundAffine] = []
    block_in = network.shapes[0]
    nonneg = False  # the current layer's input is known to be >= 0

    def close(out_shape):
        # the units known >= 0 after a block whose input is >= 0: a ReLU's (or a sigmoid's) output
        known = bool(blocks) and gaps[-1].nonneg
        mask = _nonneg_units(ops, block_in, device, dtype) if known else None
        blocks.append(Block(ops, block_in, out_shape, mask))

    for layer, in_shape, out_shape in zip(network.layers, network.shapes[:-1], network.shapes[1:]):
        stages = layer.lower(in_shape, out_shape, nonneg, device, dtype)
        gap = Gap(layer.gap_map()) if layer.gap_map() is not None else RELU
        ops.extend(stages[0])
        for stage in stages[1:]:  # a gap (a ReLU, or the layer's map) between consecutive stages
            if not ops and blocks and gap.relu and gaps[-1].relu:
                continue  # relu(relu(z)) = relu(z)
            if not ops and blocks:  # a map right after another gap: an identity block between
                ops = [BoundIdentity(block_in)]
            shape = ops[-1].out_shape if ops else in_shape
            close(shape)
            gaps.append(gap)
            ops, block_in = list(stage), shape
        nonneg = layer.nonneg_after(nonneg)
    close(network.shapes[-1])
    return CompiledNetwork(blocks, network.shapes[0], device, dtype, tuple(gaps))
