"""Every setting of a certification run, in one frozen record with its defaults stated once.

:class:`CertifyOptions` is what the command line's flags, a study TOML's ``[certify]``
table, a ``--config run.toml`` and the Python API all build. Each field is checked when
the record is made, so a bad value fails before any work, in one line naming the field.

A TOML file sets options in a ``[certify]`` table, the tolerance inputs in
``[certify.tolerance]``::

    [certify]
    pieces = 16
    profiles = ["circle", "square", "triangle", "rate:0.1"]
    gap = 1e-3

    [certify.tolerance]
    t_cl = 1.85

Unknown keys are an error (a misspelt option would otherwise be silently ignored).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field, fields, replace
from numbers import Real
from pathlib import Path

from ..bounds.methods import METHODS
from ..core.compat import read_toml
from ..core.params import ParameterError, positive, whole
from ..criterion.profile import DEFAULT_PROFILES, SOLVERS, parse_profiles
from ..vehicle.inputs import ToleranceError, ToleranceInputs, linear_tolerance

WINDOW_WORDS = ("auto", "off")


def _tuple(name, value) -> tuple:
    if isinstance(value, str):
        value = [v for v in value.split(",")]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise ParameterError(f"{name} must be a list of names (or one comma-separated string), got {value!r}")
    return tuple(v.strip() for v in value if v.strip())


@dataclass(frozen=True)
class CertifyOptions:
    """How a study is certified. Every default is written here and only here.

    pieces: equal pieces of s in [0, 1] per pose for the initial bounds. stride: use every
    stride-th pose. method: the bound engine's method (crown, forward, alpha, fast), or
    auto_LiRPA's (auto_lirpa_crown, auto_lirpa_alpha; needs auto_LiRPA installed).
    profiles: the profile classes (circle, square and triangle are always added). gap:
    branch and bound stops when certified minus exhibited is below this fraction of tol.
    window: the localised criterion's poses ("auto": speed x T_cl over the pose spacing,
    "off", or a number). max_pieces: pieces per case (None: 64 per pose). time_limit:
    seconds of branch and bound per case (None: no limit). solver: the criterion back end.
    check_solvers: back ends also run on the final pieces as cross-checks. refine: branch and
    bound on (False: the seed paper's one-shot method). exact: also compute the exact line
    restriction and replay its optima. device: cpu, cuda, cuda:N or auto. batch: (pose,
    piece) pairs bounded together (None: sized to the network). workers: processes
    certifying conditions side by side. scheduler: run the cases on a dask.distributed
    cluster (None: not; "local": a LocalCluster of ``workers`` one-thread workers; else a
    scheduler address, e.g. tcp://host:8786; docs/scale.md). tolerance: the vehicle, lane,
    speed and T_cl. workers and scheduler say how a run goes, never what it finds.

    A case is certified with the :class:`~sensopt.certification.spec.CaseSpec` these options
    resolve to (``CaseSpec.of``): no setting has a default below this record.
    """

    pieces: int = 16
    stride: int = 1
    method: str = "crown"
    profiles: tuple = tuple(DEFAULT_PROFILES.split(","))
    gap: float = 1e-3
    window: object = "auto"
    max_pieces: int | None = None
    time_limit: float | None = 600.0
    solver: str = "dp"
    check_solvers: tuple = ()
    refine: bool = True
    exact: bool = False
    device: str = "cpu"
    batch: int | None = None
    workers: int = 1
    scheduler: str | None = None
    tolerance: ToleranceInputs = field(default_factory=ToleranceInputs)

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen: normalise once)
        set_("pieces", whole("pieces", self.pieces, 1))
        set_("stride", whole("stride", self.stride, 1))
        if self.method not in METHODS:
            raise ParameterError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        profiles = _tuple("profiles", self.profiles)
        if not profiles:  # never the defaults in silence
            raise ParameterError(f"profiles {self.profiles!r} names no profile class "
                                 "(leave the option out for the defaults)")
        try:
            parse_profiles(",".join(profiles))
        except ValueError as exc:
            raise ParameterError(f"profiles: {exc}") from None
        set_("profiles", profiles)
        for name in ("gap", "time_limit"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, (bool, str)) or not isinstance(v, Real)):
                raise ParameterError(f"{name} must be a number, got {v!r}")
        gap = positive("gap", self.gap, "tol")
        if not gap < 1:
            raise ParameterError(f"gap must be a fraction of tol in (0, 1), got {self.gap!r}")
        set_("gap", gap)
        set_("window", self._window(self.window))
        if self.max_pieces is not None:
            set_("max_pieces", whole("max_pieces", self.max_pieces, 1))
        if self.time_limit is not None:
            set_("time_limit", positive("time_limit", self.time_limit, "seconds", allow_inf=True))
        if self.solver not in SOLVERS:
            raise ParameterError(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        checks = _tuple("check_solvers", self.check_solvers)
        if isinstance(self.check_solvers, str) and not checks:  # a list of nothing, never dropped in silence
            raise ParameterError(f"check_solvers {self.check_solvers!r} names no back end "
                                 f"(choose from {', '.join(SOLVERS)}, or leave the option out for none)")
        for s in checks:
            if s not in SOLVERS:
                raise ParameterError(f"check_solvers: {s!r} is not a back end; choose from {', '.join(SOLVERS)}")
        set_("check_solvers", checks)
        for flag in ("refine", "exact"):
            if not isinstance(getattr(self, flag), bool):
                raise ParameterError(f"{flag} must be true or false, got {getattr(self, flag)!r}")
        if not isinstance(self.device, str) or not re.match(r"^(cpu|auto|cuda(:\d+)?)$", self.device):
            raise ParameterError(f"device must be cpu, cuda, cuda:N or auto, got {self.device!r}")
        if self.batch is not None:
            set_("batch", whole("batch", self.batch, 1))
        set_("workers", whole("workers", self.workers, 1))
        if self.scheduler is not None and (not isinstance(self.scheduler, str) or not self.scheduler.strip()
                                           or any(c.isspace() for c in self.scheduler)):
            raise ParameterError(f"scheduler must be 'local' or a scheduler address (tcp://host:port), "
                                 f"got {self.scheduler!r}")
        if self.scheduler not in (None, "local") and self.workers != 1:  # it would change nothing
            raise ParameterError(f"workers {self.workers}: the cluster at {self.scheduler} has its own workers "
                                 "(workers sizes the process pool or a 'local' cluster); leave workers out")
        tol = self.tolerance
        if isinstance(tol, dict):
            tol = _tolerance_from(tol, "tolerance")
        if not isinstance(tol, ToleranceInputs):
            raise ParameterError(f"tolerance must be ToleranceInputs or a table of them, got {tol!r}")
        set_("tolerance", tol)

    @staticmethod
    def _window(w):
        if isinstance(w, str):
            if w in ("none", "off"):
                return "off"
            if w == "auto":
                return w
            try:
                w = int(w)
            except ValueError:
                raise ParameterError(f"window must be auto, off or a number of poses, got {w!r}") from None
        if w is None:
            return "off"
        return whole("window", w, 1)

    # ----- building ---------------------------------------------------------------------------
    @classmethod
    def names(cls) -> tuple:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_mapping(cls, table: dict, where: str = "", base: "CertifyOptions | None" = None,
                     from_file: bool = False):
        """Options from a mapping (a TOML table) over ``base`` (default: the defaults);
        unknown keys are an error naming them. ``where`` prefixes every message.
        ``from_file``: the table was read from a file (a run file, a study), which may not
        name a scheduler address: a dask scheduler sends this process code to run, so its
        address comes only from the command line or the Python call ('local' may be set)."""
        at = f"{where} " if where else ""
        if not isinstance(table, dict):
            raise ParameterError(f"{at}expected a table of options, got {type(table).__name__}")
        known = set(cls.names())
        unknown = sorted(set(table) - known)
        if unknown:
            raise ParameterError(f"{at}unknown option{'s' if len(unknown) > 1 else ''} "
                                 f"{', '.join(unknown)}; known: {', '.join(cls.names())}")
        if from_file and table.get("scheduler") not in (None, "local"):
            raise ParameterError(
                f"{at}scheduler = {table['scheduler']!r}: a dask scheduler can send code for this "
                "process to run, and sensopt never connects to one a file names: pass --scheduler "
                "ADDRESS (CertifyOptions(scheduler=...) from Python) to use it")
        changes = dict(table)
        if "tolerance" in changes:
            changes["tolerance"] = _tolerance_from(changes["tolerance"], f"{at}tolerance",
                                                   (base or cls()).tolerance)
        try:
            return replace(base, **changes) if base is not None else cls(**changes)
        except ParameterError as exc:
            raise ParameterError(f"{at}{exc}") from None

    @classmethod
    def from_toml(cls, path, base: "CertifyOptions | None" = None) -> "CertifyOptions":
        """Options from a run file's ``[certify]`` table (nothing else may be in the file)."""
        path = Path(path)
        doc = read_toml(path, ParameterError, what="run file")
        extra = sorted(set(doc) - {"certify"})
        if extra:
            raise ParameterError(f"{path}: unknown table{'s' if len(extra) > 1 else ''} {', '.join(extra)}; "
                                 "a run file holds one [certify] table")
        return cls.from_mapping(doc.get("certify", {}), f"{path}: [certify]", base, from_file=True)

    def replace(self, **changes) -> "CertifyOptions":
        """A copy with ``changes``; unknown names are an error."""
        return self.from_mapping(changes, "", self)

    # ----- reading ----------------------------------------------------------------------------
    @property
    def tol(self) -> float:
        """The band the tolerance inputs give (the linear kinematic bicycle's)."""
        return linear_tolerance(self.tolerance)

    def as_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["profiles"], d["check_solvers"] = list(self.profiles), list(self.check_solvers)
        d["tolerance"] = self.tolerance.as_dict()
        return d


def _tolerance_from(table, where: str, base: ToleranceInputs | None = None) -> ToleranceInputs:
    if isinstance(table, ToleranceInputs):
        return table
    if not isinstance(table, dict):
        raise ParameterError(f"{where}: expected a table of tolerance inputs, got {table!r}")
    names = [f.name for f in fields(ToleranceInputs)]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise ParameterError(f"{where}: unknown input{'s' if len(unknown) > 1 else ''} "
                             f"{', '.join(unknown)}; known: {', '.join(names)}")
    try:
        return replace(base or ToleranceInputs(), **table)
    except ToleranceError as exc:
        raise ParameterError(f"{where}: {exc}") from None


DEFAULTS = CertifyOptions()

__all__ = ["CertifyOptions", "DEFAULTS", "METHODS"]
