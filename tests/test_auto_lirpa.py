"""Differential test against upstream auto_LiRPA, computed live (optional dependency).

Skipped unless ``auto_LiRPA`` imports and ``../shared`` holds the real students and the
reference captures. For both students, on the 4 reference poses (clear to fog) and 16
equal pieces, auto_LiRPA's ``method='CROWN'`` bounds the student's own torch module
(:meth:`StudentArch.torch_module` loaded with the checkpoint's tensors) behind a
``Linear(1, C*H*W)`` that maps t to ``clear + t (fog - clear)``: the segment as a
one-number input, with t in [a, b] for each piece, as in ``../shared/reference``.

* **float32**, how auto_LiRPA is normally run: ours (``crown`` and ``alpha``) is never
  looser beyond ``F32_TOL`` (below).
* **float64**, the same algorithm without float32 noise: ours is never looser beyond our
  own outward margin plus ``F64_TOL``; and auto_LiRPA's float32 bounds are within
  ``F32_TOL`` of its float64 ones, which is what makes ``F32_TOL`` float32 error.
* **soundness**: ours contains dense float64 samples of the students on every piece,
  including the pieces where auto_LiRPA's float32 bounds (not outward-rounded) step
  inside the sampled range.

Then the back end that runs auto_LiRPA inside sensopt (``sensopt/bounds/auto_lirpa.py``,
methods ``auto_lirpa_crown`` and ``auto_lirpa_alpha``, float64 with our margin):

* on the stored reference (``../shared/reference``: auto_LiRPA float32 CROWN and the exact
  extremes, 4 poses x 16 pieces of the clear student): ``auto_lirpa_crown`` contains every
  exact extreme and is the stored float32 run up to ``F32_TOL`` plus our margin; ours
  (``crown``) contains them too where the stored float32 bounds step inside (counted);
* on the real students (live float32 run above): ``auto_lirpa_crown`` reproduces it up to
  ``F32_TOL`` and our margin, and contains dense samples (values and linear bounds);
* on small random networks (dense, convolutional, pooled, with units the simplification
  removes): both back-end methods contain the exact extremes and dense samples, ``crown``
  is never looser than ``auto_lirpa_crown`` beyond ``F64_TOL`` (both float64, both with
  margins, auto_LiRPA's the larger), ``auto_lirpa_alpha`` never looser than
  ``auto_lirpa_crown`` beyond its own (larger) margin; branch and bound runs on the back end.

Without auto_LiRPA only the tests of the one-line error and the vocabulary run.
"""
from __future__ import annotations

import functools
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from sensopt.network.architecture import parse_arch
from sensopt.bounds import PreparedNetwork, bound_family
from sensopt.family import make_family
from sensopt.network import load_network, load_state_dict_file

SHARED = Path(__file__).resolve().parents[2] / "shared"
CHECKPOINTS = SHARED / "peer-checkpoints"
CAPTURES = SHARED / "reference" / "captures_S_clear_fog_4poses.npz"
REFERENCE = SHARED / "reference" / "auto_lirpa_crown_S_clear_fog_4poses.json"
STUDENTS = [("S_clear_84x28.pth", "s_clear_84x28"), ("S_mixed_84x28_w3.pth", "s_mixed_84x28")]
PIECES = 16
OURS = ("crown", "alpha")

# auto_LiRPA in float32 rounds to nearest, not outward: float32's unit roundoff is 6e-8,
# and each bound sums thousands of products per layer over five layers. Measured against
# its own float64 run on these students and captures, the error is at most 2.7e-6 (the
# outputs are below 1 in size); 1e-5 per unit of output scale, max(1, |bound|), leaves a
# factor of 3.7 and is still 20x below the 2.1e-4 gap that was once reported.
F32_TOL = 1e-5
# in float64 auto_LiRPA's bounds and ours (before our margin) agree to about 4e-13
F64_TOL = 1e-10

pytestmark = [pytest.mark.filterwarnings("ignore::DeprecationWarning"),
              pytest.mark.filterwarnings("ignore::UserWarning")]  # from auto_LiRPA and torch.onnx


def _lirpa():
    # importing it warns about torch.jit.script under torch's own "always" filter, which a
    # filterwarnings mark cannot silence; the warnings are recorded here and dropped
    with warnings.catch_warnings(record=True):
        return pytest.importorskip("auto_LiRPA", reason="auto_LiRPA (optional) is not installed")


def _require(name: str):
    if not (CHECKPOINTS / name).exists() or not CAPTURES.exists():
        pytest.skip(f"{name} or the reference captures are absent")


def _captures():
    z = np.load(CAPTURES)
    return z["clear"], z["fog"]  # float32, as recorded


class _Segment(torch.nn.Module):
    """t (N, 1) -> student(clear + t (cond - clear)), shaped (N, 1)."""

    def __init__(self, student, clear: torch.Tensor, cond: torch.Tensor):
        super().__init__()
        n = clear.numel()
        self.blend = torch.nn.Linear(1, n, dtype=clear.dtype)  # in the frames' own dtype
        with torch.no_grad():
            self.blend.weight.copy_((cond - clear).reshape(n, 1))
            self.blend.bias.copy_(clear.reshape(n))
        self.frame = tuple(clear.shape)
        self.student = student

    def forward(self, t):
        return self.student(self.blend(t).reshape((-1,) + self.frame)).unsqueeze(1)


def _student(name: str, arch: str, dtype) -> torch.nn.Module:
    """The student's torch module with the checkpoint's tensors, in ``dtype``.

    The dead filters hold float32 denormals (~5e-40), which make auto_LiRPA 10-20x slower
    (../shared/peer-checkpoints/README.md). In float32 they are set to zero here, which is
    what flush-to-zero would do to them, but without depending on which threads have the
    flag set (``torch.set_flush_denormal`` reaches only some of them); the float64 outputs
    on the captures do not move by one bit. In float64 they are normal numbers and stay.
    """
    state = load_state_dict_file(CHECKPOINTS / name)
    if dtype == torch.float32:
        tiny = torch.finfo(torch.float32).tiny
        state = {k: torch.where(v.abs() < tiny, torch.zeros_like(v), v) for k, v in state.items()}
    student = parse_arch(arch).torch_module()
    student.load_state_dict(state)
    return student.to(dtype).eval()


@functools.lru_cache(maxsize=None)
def auto_lirpa_crown(name: str, arch: str, dtype_name: str):
    """auto_LiRPA's CROWN (lo, hi), each (4, PIECES), for one student in one dtype."""
    lirpa = _lirpa()
    dtype = getattr(torch, dtype_name)
    student = _student(name, arch, dtype)
    clear, fog = _captures()
    edges = np.linspace(0.0, 1.0, PIECES + 1)
    t_lo = torch.tensor(edges[:-1, None], dtype=dtype)
    t_hi = torch.tensor(edges[1:, None], dtype=dtype)
    lo = np.empty((clear.shape[0], PIECES))
    hi = np.empty_like(lo)
    for p in range(clear.shape[0]):
        seg = _Segment(student, torch.tensor(clear[p], dtype=dtype),
                       torch.tensor(fog[p], dtype=dtype))
        model = lirpa.BoundedModule(seg, torch.zeros(PIECES, 1, dtype=dtype), verbose=0)
        x = lirpa.BoundedTensor((t_lo + t_hi) / 2, lirpa.PerturbationLpNorm(x_L=t_lo, x_U=t_hi))
        l, u = model.compute_bounds(x=(x,), method="CROWN")
        lo[p], hi[p] = l.detach().double().numpy()[:, 0], u.detach().double().numpy()[:, 0]
    return lo, hi


@functools.lru_cache(maxsize=None)
def ours(name: str, arch: str):
    """Our bounds for every method in OURS, the network and the float64 family."""
    clear, fog = _captures()
    net = load_network(CHECKPOINTS / name, arch)
    fam = make_family(clear.astype(np.float64), fog.astype(np.float64), "fog")
    prep = PreparedNetwork.of(net)
    with torch.backends.mkldnn.flags(enabled=False):  # ~10x faster on these students
        return {m: bound_family(net, fam, PIECES, m, prepared=prep) for m in OURS}, net, fam


def _scale(*arrays):
    return np.maximum(1.0, np.max([np.abs(a) for a in arrays], axis=0))


def _no_looser(method, pb, lo, hi, tol):
    assert np.all(pb.lo >= lo - tol), (method, (pb.lo - lo).min())
    assert np.all(pb.hi <= hi + tol), (method, (hi - pb.hi).min())


@pytest.mark.parametrize("precision", ["float32", pytest.param("float64", marks=pytest.mark.slow)])
@pytest.mark.parametrize("name,arch", STUDENTS, ids=[a for _, a in STUDENTS])
def test_ours_no_looser_than_auto_lirpa(name, arch, precision):
    _require(name)
    lo, hi = auto_lirpa_crown(name, arch, precision)
    bounds, _, _ = ours(name, arch)
    for method, pb in bounds.items():
        slack = F32_TOL * _scale(lo, hi) if precision == "float32" else pb.margin + F64_TOL * _scale(lo, hi)
        _no_looser(method, pb, lo, hi, slack)
    if precision == "float64":  # auto_LiRPA's float32 run is its float64 one up to float32 error
        lo32, hi32 = auto_lirpa_crown(name, arch, "float32")
        tol = F32_TOL * _scale(lo, hi)
        assert np.all(np.abs(lo32 - lo) <= tol) and np.all(np.abs(hi32 - hi) <= tol)


@pytest.mark.parametrize("name,arch", STUDENTS, ids=[a for _, a in STUDENTS])
def test_ours_sound_where_auto_lirpa_float32_steps_inside(name, arch):
    _require(name)
    lo32, hi32 = auto_lirpa_crown(name, arch, "float32")
    bounds, net, fam = ours(name, arch)
    per_piece = 129
    s = np.concatenate([np.linspace(i / PIECES, (i + 1) / PIECES, per_piece)
                        for i in range(PIECES)])
    with torch.no_grad(), torch.backends.mkldnn.flags(enabled=False):
        f = net.forward(fam.images(np.tile(s, (fam.P, 1)))).numpy()
    f = f.reshape(fam.P, PIECES, per_piece)
    fmin, fmax = f.min(axis=2), f.max(axis=2)
    inside = (lo32 > fmin) | (hi32 < fmax)  # auto_LiRPA's float32 bound misses a sample
    if arch == "s_clear_84x28":  # as ../shared/reference/README.md says it does (13 of 64
        assert inside.any()      # pieces at 513 samples a piece, by up to 1.8e-6)
    for method, pb in bounds.items():
        assert np.all(pb.lo <= fmin) and np.all(pb.hi >= fmax), method
        assert np.all(pb.lo[inside] <= fmin[inside]) and np.all(pb.hi[inside] >= fmax[inside])


# ------------------------------------------------------ the back end (sensopt/bounds/auto_lirpa.py)

try:
    from . import reference_crown as ref
    from .test_bounds import Mix, assert_contains_samples, build_conv, build_mlp, sample
except ImportError:  # run from tests/ directly
    import reference_crown as ref
    from test_bounds import Mix, assert_contains_samples, build_conv, build_mlp, sample

BACK_END = ("auto_lirpa_crown", "auto_lirpa_alpha")


@functools.lru_cache(maxsize=None)
def back_end(name: str, arch: str, method: str = "auto_lirpa_crown"):
    """Our back end's bounds on the 4 reference poses, PIECES pieces, with the network and
    family (the same as ``ours`` bounds)."""
    _lirpa()
    _, net, fam = ours(name, arch)
    with torch.backends.mkldnn.flags(enabled=False):
        return bound_family(net, fam, PIECES, method, prepared=PreparedNetwork.of(net))


def test_back_end_contains_the_reference_exact_extremes():
    _lirpa()
    name, arch = STUDENTS[0]
    if not REFERENCE.exists():
        pytest.skip("../shared/reference is absent")
    _require(name)
    data = json.loads(REFERENCE.read_text())
    assert [p["pose"] for p in data["poses"]] == [0, 1, 2, 3] and data["pieces"] == PIECES
    table = lambda key: np.array([[q[key] for q in p["pieces"]] for p in data["poses"]])  # noqa: E731
    emin, emax, lo32, hi32 = table("exact_min"), table("exact_max"), table("lo"), table("hi")
    pb = back_end(name, arch)
    assert pb.method == "auto_lirpa_crown" and pb.stats["backend"].startswith("auto_LiRPA")
    assert np.all(pb.lo <= emin) and np.all(pb.hi >= emax)
    # the same algorithm as the stored float32 run: within float32 error and our margin
    tol = F32_TOL * _scale(lo32, hi32) + pb.margin
    assert np.all(np.abs(pb.lo - lo32) <= tol) and np.all(np.abs(pb.hi - hi32) <= tol)
    # where the stored float32 bounds step inside the exact range, ours stays outside it
    inside = (lo32 > emin) | (hi32 < emax)
    assert 0 < inside.sum() < inside.size, inside.sum()  # 12 of 64 pieces, by up to 5.2e-7
    crown = ours(name, arch)[0]["crown"]
    assert np.all(crown.lo <= emin) and np.all(crown.hi >= emax)
    assert np.all(crown.lo[inside] <= emin[inside]) and np.all(crown.hi[inside] >= emax[inside])


@pytest.mark.parametrize("name,arch", STUDENTS, ids=[a for _, a in STUDENTS])
def test_back_end_reproduces_auto_lirpa_and_contains_samples(name, arch):
    _require(name)
    lo32, hi32 = auto_lirpa_crown(name, arch, "float32")
    pb = back_end(name, arch)
    tol = F32_TOL * _scale(lo32, hi32) + pb.margin
    assert np.all(np.abs(pb.lo - lo32) <= tol) and np.all(np.abs(pb.hi - hi32) <= tol)
    bounds, net, fam = ours(name, arch)
    # ours is never looser than the back end: both float64, its margin the larger
    assert np.all(bounds["crown"].lo >= pb.lo - F64_TOL * _scale(pb.lo, pb.hi))
    assert np.all(bounds["crown"].hi <= pb.hi + F64_TOL * _scale(pb.lo, pb.hi))
    with torch.backends.mkldnn.flags(enabled=False):
        s, f = sample(net, fam, pb, per_piece=33)
    assert_contains_samples(pb, s, f, arch)


def _random_cases():
    yield "mlp", build_mlp(1, (3, 4, 5), (12, 8), P=2)
    yield "conv", build_conv(2, (3, 8, 12), [(4, 3, 1, 0), (5, 3, 2, 1)], fc=(6,), P=2)
    yield "pool", build_conv(3, (2, 9, 11), [(4, 3, 1, 1), (4, 3, 1, 0)], pool=(2, 2, 0, True),
                             fc=(5,), P=2)
    yield "dead units", build_conv(4, (3, 8, 10), [(6, 3, 1, 0), (4, 3, 1, 0)], fc=(8,),
                                   mix=Mix(zero=0.4), P=2, length=0.3)


RANDOM = list(_random_cases())


@pytest.mark.parametrize("label,case", RANDOM, ids=[c[0] for c in RANDOM])
def test_back_end_on_random_networks(label, case):
    _lirpa()
    net, clear, cond = case
    fam = make_family(clear, cond, "cond")
    prep = PreparedNetwork.of(net)
    pieces = 4
    pb = {m: bound_family(net, fam, pieces, m, prepared=prep) for m in ("crown",) + BACK_END}
    crown, lc, la = pb["crown"], pb["auto_lirpa_crown"], pb["auto_lirpa_alpha"]
    if label == "dead units":
        assert prep.removed_units > 0  # the back end bounds the simplified network too
    for method in BACK_END:
        s, f = sample(net, fam, pb[method], per_piece=201)
        assert_contains_samples(pb[method], s, f, label)
        assert pb[method].stats["backend"].startswith("auto_LiRPA")
    for p in range(fam.P):
        for i in range(pieces):
            emin, emax = ref.exact_extremes(net, clear[p], cond[p], crown.a[p, i], crown.b[p, i])
            for method in BACK_END:
                assert pb[method].lo[p, i] <= emin and pb[method].hi[p, i] >= emax, (method, p, i)
    tol = F64_TOL * _scale(lc.lo, lc.hi)
    assert np.all(crown.lo >= lc.lo - tol) and np.all(crown.hi <= lc.hi + tol)
    # alpha is intersected with crown before the margin; its margin is the larger one (it
    # charges the image sum a priori), so it may be looser by that margin and no more
    assert np.all(la.lo >= lc.lo - la.margin - tol) and np.all(la.hi <= lc.hi + la.margin + tol)
    assert lc.margin >= crown.margin  # the same rule, and auto_LiRPA's sums over the image


def test_branch_and_bound_runs_on_the_back_end():
    _lirpa()
    from sensopt.certification.options import CertifyOptions
    from sensopt.certification.run import certify_case
    from sensopt.certification.spec import CaseSpec

    net, clear, cond = RANDOM[0][1]
    fam = make_family(clear, cond, "cond")
    spec = CaseSpec.of(CertifyOptions(pieces=2, profiles="circle,square,triangle"), fam.P, tol=0.05, window=None)
    res = certify_case(net, fam, spec.replace(method="auto_lirpa_crown"))
    ours_ = certify_case(net, fam, spec)
    assert res.outcomes.keys() == ours_.outcomes.keys()
    for name, a in res.outcomes.items():
        b = ours_.outcomes[name]
        # both sound: each certified interval holds the other's exhibited values
        for cert, exh in ((a, b), (b, a)):
            assert cert.cert_lo <= exh.exh_lo + 1e-12 and cert.cert_hi >= exh.exh_hi - 1e-12, name
        assert res.verdict == ours_.verdict


def test_missing_auto_lirpa_is_a_one_line_error_naming_the_install(monkeypatch):
    from sensopt.bounds import SegmentBounder
    from sensopt.bounds.auto_lirpa import AutoLirpaError
    from sensopt.core.errors import SensoptError

    monkeypatch.setitem(sys.modules, "auto_LiRPA", None)  # import auto_LiRPA now fails
    net, clear, cond = RANDOM[0][1]
    fam = make_family(clear, cond, "cond")
    for method in BACK_END:
        with pytest.raises(AutoLirpaError) as err:
            SegmentBounder(net, fam, method)
        text = str(err.value)
        assert isinstance(err.value, SensoptError) and "\n" not in text
        assert method in text and 'pip install --no-deps "auto_LiRPA @ git+https://' in text


def test_methods_are_one_vocabulary():
    from sensopt.bounds import propagate
    from sensopt.bounds.compiled import compile_network
    from sensopt.cli import build_parser
    from sensopt.certification.options import METHODS, CertifyOptions

    assert set(BACK_END) <= set(METHODS)
    for method in BACK_END:
        assert CertifyOptions(method=method).method == method
    parser = build_parser()
    args = parser.parse_args(["bounds", "--model", "m.pt", "--arch", "a", "--captures", "c.npz",
                              "--method", "auto_lirpa_alpha", "--out", "b.npz"])
    assert args.method == "auto_lirpa_alpha"
    net, clear, _ = RANDOM[0][1]
    with pytest.raises(ValueError, match="SegmentBounder"):  # the engine alone refuses them
        propagate(compile_network(net), torch.as_tensor(clear), torch.as_tensor(clear),
                  method="auto_lirpa_crown")


def test_torch_module_is_the_network():
    from sensopt.bounds.auto_lirpa import torch_module
    from sensopt.network import AvgPool2d, Conv2d, Flatten, Linear, MaxPool2d, ReLU, network_from_layers

    g = torch.Generator().manual_seed(5)
    r = lambda *shape: torch.randn(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    net = network_from_layers([
        Conv2d(r(4, 2, 3, 3), r(4), (1, 1), (1, 1)), ReLU(), ReLU(),
        MaxPool2d((2, 2), (2, 2), (1, 1)), Conv2d(r(3, 4, 3, 3), r(3), (2, 2), (0, 0)),
        AvgPool2d((2, 2), (1, 1), (1, 1)), ReLU(), Flatten(), Linear(r(1, 27), r(1))], (2, 9, 10))
    module = torch_module(net)
    assert sum(isinstance(m, torch.nn.ReLU) for m in module) == 2  # relu(relu(z)) is one
    x = torch.rand(5, 2, 9, 10, generator=g, dtype=torch.float64)
    with torch.no_grad():
        assert torch.equal(module(x).reshape(-1), net.forward(x))


def test_blend_rounding_with_auto_lirpas_A_is_within_the_a_priori_one():
    _lirpa()
    from sensopt.bounds import SegmentBounder

    net, clear, cond = RANDOM[1][1]
    sb = SegmentBounder(net, make_family(clear, cond, "cond"), "auto_lirpa_crown")
    lirpa = sb.backend
    assert lirpa.image_node is not None
    lirpa.bound_pose(0, np.array([0.0, 0.5]), np.array([0.5, 1.0]))
    out, img = lirpa.model.output_name[0], lirpa.image_node
    x = lirpa.lirpa.BoundedTensor(torch.zeros(2, 1, dtype=torch.float64), lirpa.lirpa.PerturbationLpNorm(
        norm=np.inf, x_L=torch.tensor([[0.0], [0.5]], dtype=torch.float64),
        x_U=torch.tensor([[0.5], [1.0]], dtype=torch.float64)))
    _, _, A = lirpa.model.compute_bounds(x=(x,), method="CROWN", return_A=True,
                                         needed_A_dict={out: [img]})
    with_A, bound = lirpa._blend_error(A[out][img]), lirpa._blend_error(None)
    assert with_A.shape == (2,) and torch.all(with_A > 0) and torch.all(with_A <= bound)
