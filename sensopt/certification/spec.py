"""One case's settings, resolved once from the options record: the :class:`CaseSpec`.

:class:`~sensopt.certification.options.CertifyOptions` says how a study is certified, in the
words of its flags and TOML tables; a case (one network, one condition) is certified with
a :class:`CaseSpec`, every value resolved for the study's poses and network: the pieces
(checked against memory, here and only here), the profile classes as the case reports them
(the paper's circle, square and triangle always among them, the windowed ones added), the
window in poses (``auto`` worked out from the captures' stations), the batch sized to the
network, branch and bound's budget at the study's tol. Nothing has a default here: each
value comes from the options record, or is given (a case made by hand, a benchmark).

The spec is plain frozen data (numbers, names, the profile classes and the budget, which
are frozen records too): the in-process run, the worker processes and a dask cluster's
workers receive the very same spec and certify the very same case.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..bounds.piecewise import auto_batch
from ..core import params
from ..criterion.profile import ProfileClass, parse_profile, parse_profiles
from ..vehicle.inputs import ToleranceError, window_poses
from .branch import Budget
from .options import CertifyOptions

#: the seed paper's classes, reported for every case whatever else is asked
PAPER_CLASSES = ("circle", "square", "triangle")


@dataclass(frozen=True)
class CaseSpec:
    """Everything one case is certified with (see the module note).

    tol: the band (steering units). pieces: equal pieces of [0, 1] per pose for the initial
    bounds (a case made by hand may give the piece edges 0 = e_0 < ... < e_n = 1). method: the bound engine's. batch: (pose, piece) pairs bounded together (None:
    the engine sizes it to the network). classes: the profile classes, in the order the case
    reports them. budget: branch and bound's. solver: the criterion back end; check: back
    ends run on the final pieces as cross-checks. window: the localised criterion's poses
    (None: off). exact: also the exact line restriction and its optima as witnesses.
    search_grid: also seed the witnesses with a grid search (always done without refinement).
    """

    tol: float
    pieces: int
    method: str
    batch: int | None
    classes: tuple
    budget: Budget
    solver: str
    check: tuple
    window: int | None
    exact: bool
    search_grid: bool

    def __post_init__(self):
        params.positive("tol", self.tol)
        if not isinstance(self.budget, Budget):
            raise params.ParameterError(f"budget must be a Budget, got {type(self.budget).__name__}")
        if not self.classes or not all(isinstance(c, ProfileClass) for c in self.classes):
            raise params.ParameterError("classes must be profile classes (at least one)")

    @classmethod
    def of(cls, options: CertifyOptions, poses: int, *, tol: float | None = None, window="options",
           batch: int | None = None, budget: Budget | None = None, search_grid: bool = False) -> "CaseSpec":
        """The spec of a case of ``poses`` poses under ``options``: its tol (default the
        options' tolerance inputs'), pieces and their memory checked, the classes resolved,
        the budget (default the options' at this tol). ``window``: the poses of the windowed
        criterion when worked out already (None: off; default the options' own, which must
        then not be ``auto``: :func:`study_window` works that out from the captures).
        ``batch``: the batch sized to the network (default the options', None: the engine's)."""
        if not isinstance(options, CertifyOptions):
            raise params.ParameterError(f"options must be a CertifyOptions, got {type(options).__name__}")
        tol = options.tol if tol is None else tol
        pieces = params.pieces(options.pieces, poses)
        if options.max_pieces is not None:  # what branch and bound may grow a case to
            params.require_memory(f"max_pieces {options.max_pieces}", float(options.max_pieces) * params.BYTES_PER_PIECE)
        if isinstance(window, str):
            if options.window == "auto":
                raise params.ParameterError("window auto is worked out from the captures' stations "
                                            "(study_window); give the window's poses or set window off")
            window = None if options.window == "off" else int(options.window)
        return cls(tol=float(tol), pieces=pieces, method=options.method,
                   batch=options.batch if batch is None else batch,
                   classes=case_classes(parse_profiles(",".join(options.profiles)), window, poses),
                   budget=budget or options_budget(options, tol), solver=options.solver,
                   check=tuple(options.check_solvers), window=window, exact=options.exact,
                   search_grid=bool(search_grid))

    def replace(self, **changes) -> "CaseSpec":
        return replace(self, **changes)


def options_budget(options: CertifyOptions, tol: float) -> Budget:
    """Branch and bound's budget per case for tolerance ``tol`` (the gap is a fraction of it)."""
    return Budget(gap=options.gap * tol, max_pieces=options.max_pieces, time_limit=options.time_limit,
                  refine=options.refine)


def case_classes(profiles, window: int | None, poses: int) -> tuple:
    """The classes a case reports: ``profiles`` (objects or spec strings), the paper's three
    added where missing, each whole-route class windowed over ``window`` poses too (at most
    the case's poses; a window of every pose is the whole route), each class once."""
    classes = [parse_profile(c) if isinstance(c, str) else c for c in profiles]
    for need in PAPER_CLASSES:  # the paper's three are always reported
        if parse_profile(need) not in classes:
            classes.append(parse_profile(need))
    if window is not None:
        W = min(int(window), poses)
        classes += [c.windowed(W) for c in list(classes) if c.window is None]
    classes = [c if c.window is None or c.window < poses else c.base for c in classes]
    return tuple(dict.fromkeys(classes))


def study_window(options: CertifyOptions, captures) -> tuple:
    """(W, how it was chosen) of the localised criterion: off, the number given, or for
    ``auto`` speed x T_cl over the captures' median pose spacing (None where they have no
    stations, and the note says so)."""
    window, inputs = options.window, options.tolerance
    if window == "off":
        return None, "off"
    if window == "auto":
        if captures.station is None or captures.P < 2:
            return None, "auto: skipped, the captures have no stations (pass --window N)"
        spacing = float(np.median(np.diff(captures.station)))
        try:
            W = window_poses(inputs, spacing)
        except ToleranceError as exc:  # the stations' fault: say whose
            raise ToleranceError(f"{captures.source or 'captures'}: window auto: {exc} (pass --window N)") from None
        rule = (f"auto: ceil(speed {inputs.speed:g} m/s x T_cl {inputs.t_cl:g} s / "
                f"pose spacing {spacing:.3f} m) = {W}")
        if W >= captures.P:  # the window is the whole route: its classes are the route's own
            return None, (f"{rule}, not fewer than the run's {captures.P} poses: no windowed classes "
                          "(a window of every pose is the whole route; pass --window N for a shorter one)")
        return W, rule
    W = int(window)
    if W >= captures.P:  # asked for, and cannot apply: never dropped in silence
        raise params.ParameterError(
            f"window {W} (--window, or window in [certify]): the run has {captures.P} poses, and a window "
            f"of {W} covers the whole route, so every windowed class would be its whole-route class; "
            f"give fewer than {captures.P} poses, or off")
    return W, "set by the user"


#: the words of parse_profile that name a class by itself (a rate or segments spec may not)
_NAMED = ("circle", "square", "single", "triangle", "free", "monotone", "onset", "clearing")


def profile_notes(profiles, poses: int) -> list:
    """What a run reports for the classes ``profiles`` (spec strings) asks for that is not a
    row of that name: a spec that is another class (rate:1 is triangle, rate:0 and segments:1
    are square), one line each. A class windowed over ``poses`` or more is an error (its
    window is the whole route, so it would be its whole-route class)."""
    notes = []
    for spec in profiles:
        cls = parse_profile(spec)
        if cls.window is not None and cls.window >= poses:
            raise params.ParameterError(
                f"profiles: {spec.strip()}: the run has {poses} poses, and a window of {cls.window} "
                f"covers the whole route (the class {cls.base.name} itself); give fewer than {poses} poses")
        word = spec.strip().lower().split("@window", 1)[0]
        if word not in _NAMED and cls.kind in ("single", "free"):
            notes.append(f"profile class {spec.strip()} is the {cls.base.name} class ({cls.describe()}): "
                         f"reported in the {cls.name} row")
        elif cls.kind == "segments" and cls.param >= (cls.window or poses):
            notes.append(f"profile class {spec.strip()}: {cls.param} segments on {cls.window or poses} poses "
                         "allow any strength per pose: its row is the triangle class's bound")
    return notes


def study_spec(options: CertifyOptions, captures, prepared, tol: float, window: int | None) -> CaseSpec:
    """The spec of every case of a study on ``captures`` (the selected poses) for the
    ``prepared`` network: the batch checked against its widest layer and, when the options
    leave it to the engine, resolved now (a cluster's pose blocks follow it)."""
    widest = max(b.size for b in prepared.compiled.blocks)
    batch = params.batch(options.batch, widest)
    if batch is None:
        batch = auto_batch(prepared.compiled)
    return CaseSpec.of(options, captures.P, tol=tol, window=window, batch=batch)


__all__ = ["CaseSpec", "PAPER_CLASSES", "case_classes", "options_budget", "profile_notes", "study_spec",
           "study_window"]
