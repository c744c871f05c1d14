"""auto_LiRPA as an optional bound back end (methods ``auto_lirpa_crown``, ``auto_lirpa_alpha``).

auto_LiRPA (Verified-Intelligence/auto_LiRPA) is never a requirement: it is imported only
when one of these methods is chosen, and :func:`require` says in one line how to install it
(docs/bounds.md, "auto_LiRPA back end").

What it bounds is what our engine bounds: the float64 network the engine's compiled one is
made from (``PreparedNetwork.simplified``, dead units dropped, their effect in the margin),
on the segment of one pose, ``x(s) = clear_p + s (cond_p - clear_p)``. The segment is the
first layer of a small wrapper module, a ``Linear(1, C*H*W)`` with weight ``cond_p - clear_p``
and bias ``clear_p``, whose input is the one number s; every piece [a, b] of that pose is a
batch row with the input set ``x_L = a, x_U = b`` (``PerturbationLpNorm(norm=inf)``).
That is the engine's segment ``centre + t * direction``, t in [-1, 1], reparametrised, and
the linear bounds come back in t for the caller (``SegmentBounder``). The wrapper's segment
weights are rewritten per pose on one ``BoundedModule``; auto_LiRPA runs in float64.

* ``auto_lirpa_crown``: ``method="CROWN"``.
* ``auto_lirpa_alpha``: ``method="CROWN-Optimized"`` (auto_LiRPA's default optimiser
  settings) with CROWN's intermediate bounds as its ``reference_bounds``, and its output
  bound intersected with CROWN's: never looser than ``auto_lirpa_crown`` before the margin
  (its margin is larger, see below).

The linear bounds are auto_LiRPA's own: its A matrix and bias of the output with respect
to s (``return_A``), the pair that goes with the returned bound.

Soundness to our standard: auto_LiRPA rounds to nearest, not outward, so the caller adds
our margin exactly as for our methods (``margin.safety_factor`` times the larger of the
piece's rounding bound and its pose's end-point passes', plus the simplification's error).
The piece's rounding bound is ``margin.RoundingModel`` on auto_LiRPA's own intermediate
bounds (the pre-activation bounds of every ReLU, CROWN's, which bound alpha-CROWN's too since
they are its reference bounds), plus two terms our engine does not have: the wrapper's last
backward step sums image-sized products of the A matrix with ``clear_p`` and with
``cond_p - clear_p`` (``gamma_n``, n the image size, times ``a . (|clear_p| + |cond_p -
clear_p|)`` with ``a`` the model's bound on ``|A|`` at the image), and the change from s to t
rounds the linear forms once more. The first term uses auto_LiRPA's own A at the image
(for ``auto_lirpa_crown``; for ``auto_lirpa_alpha`` the a-priori bound on it, since
auto_LiRPA returns the image A of its last iteration rather than of its best).
"""
from __future__ import annotations

import io
import logging
import time
import warnings
from contextlib import contextmanager, redirect_stdout
from importlib.metadata import PackageNotFoundError, version as dist_version

import numpy as np
import torch

from ..core.errors import SensoptError
from ..network.errors import NetworkError
from ..network.layers import ReLU
from .margin import rounding_model

#: our method name -> auto_LiRPA's ``compute_bounds`` method
METHODS = {"auto_lirpa_crown": "CROWN", "auto_lirpa_alpha": "CROWN-Optimized"}
#: the upstream release the back end was checked against (0.7.1, "May 2026 release")
COMMIT = "a050a3d61f4cb68b108fa7f07dcb3e4d7ef304df"
INSTALL = (f'pip install --no-deps "auto_LiRPA @ git+https://github.com/Verified-Intelligence/'
           f'auto_LiRPA@{COMMIT}" && pip install numpy packaging tqdm appdirs graphviz setuptools')


class AutoLirpaError(SensoptError, ValueError):
    """auto_LiRPA is needed and missing, or cannot take this network (one line)."""


def _import():
    # importing it warns about torch.jit.script (deprecated in current torch); not ours to show
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import auto_LiRPA
    return auto_LiRPA


def require(method: str):
    """The auto_LiRPA module, or a one-line error naming how to install it."""
    try:
        return _import()
    except ImportError as exc:
        raise AutoLirpaError(
            f"bound method {method} needs auto_LiRPA, which does not import ({exc}); install it "
            f"without its stale torch pin: {INSTALL} (docs/bounds.md)") from None


def version() -> str | None:
    try:
        return dist_version("auto_LiRPA")
    except PackageNotFoundError:
        return None


def torch_module(network) -> torch.nn.Sequential:
    """The Network's layers as plain torch modules, in the network's dtype and device.

    A ReLU right after a ReLU is dropped (``relu(relu(z)) = relu(z)``), as the engine's
    compiler drops it, so the ReLUs left match its blocks one to one.
    """
    dev, dt = network.device, network.dtype
    mods: list = []
    for i, layer in enumerate(network.layers):
        if isinstance(layer, ReLU) and mods and isinstance(mods[-1], torch.nn.ReLU):
            continue
        try:
            mods.append(layer.torch_module(dev, dt))
        except NetworkError as exc:
            raise AutoLirpaError(f"layer {i}: {exc}") from None
    return torch.nn.Sequential(*mods)


class _Segment(torch.nn.Module):
    """s (N, 1) -> network(clear + s (cond - clear)) (N, 1); the segment is ``self.segment``."""

    def __init__(self, body: torch.nn.Module, frame: tuple, device, dtype):
        super().__init__()
        n = int(np.prod(frame))
        self.segment = torch.nn.Linear(1, n, device=device, dtype=dtype)
        self.frame = tuple(frame)
        self.body = body

    def forward(self, s):
        return self.body(self.segment(s).reshape((-1,) + self.frame)).reshape(-1, 1)


@contextmanager
def _float64_default():
    # CROWN-Optimized keeps its best bounds in the default dtype; ours is float64
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


class AutoLirpaBounder:
    """auto_LiRPA's bounds on pieces of one family's segments, for ``SegmentBounder``.

    ``prep`` is the ``PreparedNetwork`` (its ``simplified`` network is bounded, its
    ``compiled`` one gives the rounding model); ``clear`` and ``delta`` are the family's
    frames and ``cond - clear``, (P, C, H, W) float64.
    """

    def __init__(self, method: str, prep, clear: torch.Tensor, delta: torch.Tensor):
        self.lirpa = require(method)
        self.method = method
        self.lirpa_method = METHODS[method]
        net = prep.simplified
        if net is None:
            raise AutoLirpaError("the prepared network does not keep its simplified network")
        other = [layer.kind() for layer in net.layers if not layer.lirpa_ok]
        if other:
            raise AutoLirpaError(f"the auto_LiRPA back end walks a chain of Conv, Linear, ReLU, pools and "
                                 f"BatchNorm; this network has {other[0]}: use --method crown (sensopt's engine)")
        self.net, self.compiled = net, prep.compiled
        self.clear, self.delta = clear, delta
        dev, dt = net.device, net.dtype
        self.wrapper = _Segment(torch_module(net), net.input_shape, dev, dt)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.model = self.lirpa.BoundedModule(
                self.wrapper, torch.zeros(1, 1, device=dev, dtype=dt), device=str(dev), verbose=0)
        params = {getattr(n, "ori_name", None): n for n in self.model.nodes()
                  if type(n).__name__ == "BoundParams"}
        self._weight, self._bias = params["segment.weight"].param, params["segment.bias"].param
        self.relu_inputs, self.image_node = self._walk()
        if len(self.relu_inputs) != self.compiled.depth - 1:
            raise AutoLirpaError(f"auto_LiRPA's graph has {len(self.relu_inputs)} ReLUs where the "
                                 f"network has {self.compiled.depth - 1}")
        self._pose = None
        self.seconds = 0.0

    def _walk(self):
        """The input node of every ReLU of the graph, in the order the network applies them,
        and the node that takes the segment's output (the image) as its input."""
        nodes = {n.name: n for n in self.model.nodes()}
        order, chain, node = [], [], nodes[self.model.input_name[0]]
        while True:
            nxt = [nodes[name] for name in node.output_name]
            if not nxt:
                break
            node = nxt[0]  # a chain: one successor each
            chain.append(node)
            if type(node).__name__ == "BoundRelu":
                order.append(node.inputs[0].name)
        image = len(chain) > 1 and type(chain[0]).__name__ == "BoundLinear"  # the segment
        return order, chain[1].name if image else None

    def _set_pose(self, p: int):
        if self._pose != p:
            with torch.no_grad():
                self._weight.copy_(self.delta[p].reshape(-1, 1))
                self._bias.copy_(self.clear[p].reshape(-1))
            self._pose = p
            self._frame_abs = (self.clear[p].abs() + self.delta[p].abs()).reshape(-1)

    def _blend_error(self, image_A):
        """(N,) bound on the rounding of the wrapper's last backward step, the image-sized
        sums A . clear_p and A . (cond_p - clear_p) for the lower and the upper bound:
        gamma_n sum |A| (|clear_p| + |cond_p - clear_p|), with auto_LiRPA's A at the image
        where it returns one as a matrix, else the model's bound on it (a_in of the first
        operator, margin.RoundingModel), which is far larger on wide networks."""
        model = self._model()
        n = int(self._frame_abs.numel())
        gamma = n * model.u / (1 - n * model.u)
        m = self._frame_abs
        mats = [image_A.get(k) for k in ("lA", "uA")] if image_A else [None]
        if all(isinstance(A, torch.Tensor) and A.numel() == A.shape[0] * n for A in mats):
            return gamma * torch.maximum(*[A.reshape(A.shape[0], n).abs() @ m for A in mats])
        return gamma * float(model.ops[0][0][1] @ m.to(model.ops[0][0][1]))

    def _model(self):
        return rounding_model(self.compiled)

    def _run(self, lo_s, hi_s, method, reference=None):
        x = self.lirpa.BoundedTensor((lo_s + hi_s) / 2,
                                     self.lirpa.PerturbationLpNorm(norm=np.inf, x_L=lo_s, x_U=hi_s))
        out, inp, img = self.model.output_name[0], self.model.input_name[0], self.image_node
        said = io.StringIO()  # it prints its optimiser's progress; stdout may be a result
        with _float64_default(), torch.enable_grad(), warnings.catch_warnings(), redirect_stdout(said):
            warnings.simplefilter("ignore")
            lb, ub, A = self.model.compute_bounds(
                x=(x,), method=method, return_A=True, needed_A_dict={out: [inp] + ([img] if img else [])},
                reference_bounds=reference)
        for line in said.getvalue().split("\n"):
            if line.strip():
                logging.getLogger("sensopt").debug("auto_LiRPA: %s", line.strip())
        a = A[out][inp]
        return (lb.detach()[:, 0], ub.detach()[:, 0], a["lA"].detach().reshape(-1),
                a["lbias"].detach().reshape(-1), a["uA"].detach().reshape(-1),
                a["ubias"].detach().reshape(-1), self._blend_error(A[out].get(img)))

    def _intermediate(self):
        nodes = {n.name: n for n in self.model.nodes()}
        return {name: (nodes[name].lower.detach(), nodes[name].upper.detach())
                for name in self.relu_inputs}

    def bound_pose(self, p: int, a: np.ndarray, b: np.ndarray) -> dict:
        """Bounds of pieces [a[i], b[i]] of pose p: lo, hi, and (w, k) in t of the linear
        bounds, t in [-1, 1] over the piece, and ``rounding`` (N,), all torch float64."""
        t0 = time.perf_counter()
        self._set_pose(int(p))
        dev, dt = self.net.device, self.net.dtype
        lo_s = torch.as_tensor(a, device=dev, dtype=dt).reshape(-1, 1)
        hi_s = torch.as_tensor(b, device=dev, dtype=dt).reshape(-1, 1)
        lb, ub, lA, lc, uA, uc, blend = self._run(lo_s, hi_s, "CROWN")
        inter = self._intermediate()
        if self.lirpa_method != "CROWN":  # CROWN's intermediate bounds are its references
            lb2, ub2, lA, lc, uA, uc, _ = self._run(lo_s, hi_s, self.lirpa_method, inter)
            lb, ub = torch.maximum(lb, lb2), torch.minimum(ub, ub2)
            # its A at the image is the last iteration's, not the best one's that gave the
            # bound (auto_LiRPA keeps only the output-input A of the best): charged a priori
            blend = torch.maximum(torch.as_tensor(blend), torch.as_tensor(self._blend_error(None)))
        mid, rad = (lo_s[:, 0] + hi_s[:, 0]) / 2, (hi_s[:, 0] - lo_s[:, 0]) / 2
        # w s + c with s = mid + t rad is (w rad) t + (c + w mid)
        out = {"lo": lb, "hi": torch.maximum(ub, lb), "lo_w": lA * rad, "lo_k": lc + lA * mid,
               "hi_w": uA * rad, "hi_k": uc + uA * mid}
        out["rounding"] = self._rounding(inter, lo_s[:, 0], hi_s[:, 0], lA, lc, uA, uc) + blend
        self.seconds += time.perf_counter() - t0
        return out

    def _rounding(self, inter, lo_s, hi_s, lA, lc, uA, uc):
        model = self._model()
        mags = [1.0]  # the frames are in [0, 1]
        for name in self.relu_inputs:
            lo, hi = inter[name]
            mags.append(torch.maximum(lo.abs(), hi.abs()).reshape(lo.shape[0], -1))
        err = model.error(mags)
        u = model.u
        s_mag = torch.maximum(lo_s.abs(), hi_s.abs())
        for w, c in ((lA, lc), (uA, uc)):  # the change to t: two products and a sum each
            err = err + 4 * u * (w.abs() * s_mag + c.abs())
        return err
