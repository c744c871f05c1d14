"""``sensopt verify RESULT`` (``sensopt.verify``): re-derive a certificate from its hash-checked inputs.

A result's digest proves nothing (anyone can recompute it) and its self-check
(:mod:`sensopt.results.records`) only says that it agrees with itself. :func:`verify` re-derives it:

1. the result is read (digest, schema, self-check; a self-contradicting one does not stand);
2. every model and the captures its provenance names are loaded and checked against the
   recorded sha256s and fingerprints (:func:`sensopt.export.piece.load_inputs`, the loader
   ``export`` uses; ``model``, ``arch`` and ``captures`` point at moved files);
3. the run's options are rebuilt from ``provenance.parameters.options``
   (:class:`~sensopt.certification.options.CertifyOptions`) and every case is certified again by the
   certification entry point (:func:`sensopt.certification.run.run_study`): every piece
   bound with the recorded method, branch and bound with the recorded budget, the criterion
   with the recorded solver. The run is deterministic: cases recorded from worker processes
   or a cluster are recomputed in one-thread processes, as they were computed;
4. the parameters the re-run records must be the recorded ones; each class's re-derived
   certified interval must lie within the recorded one, and each class and case verdict
   must be the recorded one;
5. every recorded witness must be a member of its class and replay on the network (float64,
   independently of the re-run) to its recorded exhibited value (the road average, or the
   worst window of a windowed class);
6. closed-loop sections are compared with the study's own record when its built copy is at
   hand (its captures' digest the result's); driven witnesses and CTE sections (minutes of
   world simulation a case) are not re-derived, and the line says so, with how many.

Numbers are compared with a slack of :data:`ABS_SLACK` plus :data:`REL_SLACK` times their
magnitude (recorded witnesses are rounded to 12 decimals; the float64 replay's batches
differ from the run's). A case that stopped on its time limit may be re-derived to another
point of its branch and bound; the discrepancy then says so.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..certification.branch import window_mean
from ..certification.run import run_study
from ..criterion.profile import parse_profile
from ..core.errors import SensoptError
from .piece import _segment, load_inputs
from ..family import make_family
from ..core.names import safe_text
from ..network.model import Network
from ..certification.options import CertifyOptions
from ..results.records import CaseRecord, InconsistentResult, read_result
from ..study.studies import available_studies, built_copy, load_study
from ..core.verdict import SoundnessError

#: absolute and relative slack of every comparison of a recorded and a re-derived number
ABS_SLACK = 1e-12
REL_SLACK = 1e-9
#: parameters that say how a run went, or that differ per model of a several-model run
_HOW = frozenset({"workers", "scheduler", "options", "margin_a_priori", "option_notes"})
_BATCH = 256  # images per forward pass of the witness replay


class VerifyError(SensoptError, ValueError):
    """A result that cannot be re-derived (its inputs missing, moved or not the recorded
    ones, its options not recorded): one line naming what; exit 2."""


@dataclass(frozen=True)
class Verification:
    """What :func:`verify` found: whether the certificate stands, and the first of its
    discrepancies when it does not."""

    path: str
    stands: bool
    discrepancies: tuple = ()  # every discrepancy found, in the result's order
    cases: int = 0  # cases re-derived
    classes: int = 0  # classes whose certified interval and verdict were re-derived
    witnesses: int = 0  # witness profiles replayed on the network
    checked: tuple = ()  # other sections compared (a phrase each)
    not_checked: tuple = ()  # sections not re-derived (a phrase each)
    how: str = ""  # how the cases were re-derived (method, pieces, stride)
    seconds: float = 0.0

    @property
    def first(self) -> str | None:
        """The first discrepancy (None when the certificate stands)."""
        return self.discrepancies[0] if self.discrepancies else None

    def line(self) -> str:
        """The one line ``sensopt verify`` prints."""
        where = safe_text(self.path)
        if not self.stands:
            more = len(self.discrepancies) - 1
            text = (f"{where}: the certificate does not stand: {safe_text(self.first)}"
                    + (f" (and {more} more discrepanc{'y' if more == 1 else 'ies'})" if more > 0 else ""))
        else:
            text = (f"{where}: the certificate stands: {self.cases} cases and {self.classes} classes "
                    f"re-derived ({self.how}), {self.witnesses} witnesses replayed"
                    + "".join(f"; {c}" for c in self.checked))
        if self.not_checked:
            text += "; not re-checked: " + ", ".join(self.not_checked)
        return text + f" ({self.seconds:.1f} s)"

    def as_dict(self) -> dict:
        return {"path": self.path, "stands": self.stands, "discrepancies": list(self.discrepancies),
                "cases": self.cases, "classes": self.classes, "witnesses": self.witnesses,
                "checked": list(self.checked), "not_checked": list(self.not_checked), "how": self.how,
                "seconds": self.seconds}


def _slack(x: float) -> float:
    return ABS_SLACK + REL_SLACK * abs(x)


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= _slack(b)


def _plain(x):
    return json.loads(json.dumps(x, sort_keys=True, default=str))


def _options(result, where: str) -> CertifyOptions:
    """The run's options from its record, as it ran them: the cluster's cases on one-thread
    worker processes (the same bits, docs/scale.md)."""
    rec = result.parameters.get("options")
    if not isinstance(rec, dict):
        raise VerifyError(f"{where}: no provenance.parameters.options: the options it was certified with "
                          "are unknown, so it cannot be re-derived")
    o = CertifyOptions.from_mapping(dict(rec), f"{where}: provenance.parameters.options")
    if _whole_route_window(result.parameters):  # an older run's: its windowed classes were the route's own
        o = o.replace(window="off")
    if o.scheduler is not None:
        o = o.replace(scheduler=None, workers=max(o.workers, 2))
    return o


def verify(path, *, model=None, arch=None, captures=None, trust_edited: bool = False,
           log=None) -> Verification:
    """Re-derive the certificate in ``path`` (see the module's docstring); a
    :class:`Verification`. ``model``, ``arch``, ``captures``: the files (and architecture)
    where they are now, when they moved (checked against the recorded hashes as well).
    Bad input (no such result, inputs missing or not the recorded ones) raises a one-line
    :class:`~sensopt.core.errors.SensoptError`; a certificate that does not stand is a
    Verification with ``stands`` false, never an exception."""
    t0 = time.perf_counter()
    where = str(path)
    try:
        result = read_result(path, trust_edited=trust_edited)
    except InconsistentResult as exc:
        msg = str(exc)
        msg = msg[len(where) + 2:] if msg.startswith(f"{where}: ") else msg
        return Verification(where, False, (msg,), seconds=time.perf_counter() - t0)
    options = _options(result, where)
    groups: dict = {}
    for i, c in enumerate(result.cases):
        groups.setdefault(c.model, []).append((i, c))
    if (model is not None or arch is not None) and len(groups) > 1:
        raise VerifyError(f"{where}: the result certifies {len(groups)} models; --model and --arch point at "
                          "one model's file (verify a one-model result, or move the files back)")
    found, n_classes, n_witnesses = [], 0, 0
    one_thread = options.workers > 1
    threads = torch.get_num_threads()
    for name, cases in groups.items():
        network, caps, record = load_inputs(result, cases[0][1], model, arch, captures)
        network = Network(network.layers, network.input_shape, name)
        if log:
            log(f"{safe_text(name)}: re-deriving {len(cases)} cases")
        try:
            if one_thread:
                torch.set_num_threads(1)
            again = run_study(network, caps, options, conditions=[c.condition for _, c in cases],
                              inputs={k: v for k, v in record.items()}, include_clear=False)
        except SoundnessError as exc:
            found.append(f"model {name}: re-deriving its cases found an unsound bound ({exc})")
            continue
        finally:
            torch.set_num_threads(threads)
        if len(groups) == 1:
            found += _parameters(result.parameters, again.parameters)
        stride = options.stride
        for (i, case), redone in zip(cases, again.cases):
            at = f"case {i + 1} ({case.name})"
            fresh = CaseRecord.from_dict(redone.to_dict(), f"the re-derived {at}", result.tol)
            found += _compare(at, case, fresh)
            n_classes += len(case.classes)
            clear, cond = _segment(caps, case, stride, where)
            bad, n = _replay(at, network, clear, cond, case)
            found += bad
            n_witnesses += n
    checked, not_checked, bad = _sections(result)
    found += bad
    how = f"{options.method}, {options.pieces} pieces, stride {options.stride}" + (
        "" if options.refine else ", no branch and bound")
    return Verification(where, not found, tuple(found), len(result.cases), n_classes, n_witnesses,
                        tuple(checked), tuple(not_checked), how, time.perf_counter() - t0)


def _whole_route_window(parameters) -> bool:
    """A result an older sensopt wrote with a window of its poses or more: it certified the
    whole-route classes only (a window that long is refused now), as window off does."""
    W, P = parameters.get("window_poses"), parameters.get("poses")
    return isinstance(W, int) and isinstance(P, int) and W >= P


def _parameters(recorded, redone) -> list:
    """The recorded parameters that the recorded options do not give."""
    out = []
    rec, new = _plain(dict(recorded)), _plain(dict(redone))
    skip = {"window_poses", "window_rule"} if _whole_route_window(rec) else set()
    for k in sorted(set(rec) | set(new)):
        if k in _HOW or k in skip or k == "conditions":
            continue
        if rec.get(k) != new.get(k):
            out.append(f"provenance.parameters.{k}: recorded {rec.get(k)!r}, the recorded options give "
                       f"{new.get(k)!r}")
    return out


def _compare(at: str, case: CaseRecord, fresh: CaseRecord) -> list:
    """A recorded case against its re-derivation."""
    out = []
    for field in ("poses", "vacuous"):
        if getattr(case, field) != getattr(fresh, field):
            out.append(f"{at}: {field} {getattr(case, field)!r}, re-derived {getattr(fresh, field)!r}")
    missing = [n for n in fresh.classes if n not in case.classes]
    extra = [n for n in case.classes if n not in fresh.classes]
    if missing:
        out.append(f"{at}: no class {missing[0]!r}, which the recorded options certify")
    if extra:
        out.append(f"{at}: class {extra[0]!r} is none the recorded options certify")
    for name, k in case.classes.items():
        f = fresh.classes.get(name)
        if f is None:
            continue
        (lo, hi), (flo, fhi) = k.certified, f.certified
        if flo < lo - _slack(lo) or fhi > hi + _slack(hi):
            timed = "budget" in k.status or "budget" in f.status
            out.append(f"{at}: class {name!r}: certified [{lo!r}, {hi!r}], re-derived [{flo!r}, {fhi!r}], "
                       "which it does not hold" + (" (its branch and bound stopped on its budget)" if timed else ""))
        if k.verdict != f.verdict:
            out.append(f"{at}: class {name!r}: verdict {k.verdict!r}, re-derived {f.verdict!r}")
    if case.verdict != fresh.verdict:
        out.append(f"{at}: verdict {case.verdict!r}, re-derived {fresh.verdict!r}")
    ex = case.other.get("exact_restriction")
    if isinstance(ex, dict):
        new = fresh.other.get("exact_restriction") or {}
        for k in ("regions_total", "regions_median", "regions_max"):
            if ex.get(k) != new.get(k):
                out.append(f"{at}: exact_restriction.{k} {ex.get(k)!r}, re-derived {new.get(k)!r}")
    return out


def _member(cls, w: np.ndarray) -> bool:
    """``w`` (rounded to 12 decimals when recorded) is a member of ``cls``'s whole-route class."""
    base = cls.base
    if base.contains(w):
        return True
    if base.kind == "rate":  # the rounding may exceed the limit by a few 1e-13
        return bool(np.all(np.abs(np.diff(w)) <= float(base.param) + 1e-11))
    return False


def _replay(at: str, network, clear, cond, case: CaseRecord) -> tuple:
    """(discrepancies, witnesses replayed): every recorded witness replayed on the network
    in float64, as the class's exhibited value (road average or worst window)."""
    family = make_family(clear, cond, case.condition)
    P = family.P
    todo = {}
    for name, k in case.classes.items():
        for side in ("witness_lo", "witness_hi"):
            w = np.asarray(getattr(k, side), dtype=np.float64)
            if w.size:
                todo.setdefault(w.tobytes(), w)
    if not todo:
        return [], 0
    pairs = sorted({(p, float(w[p])) for w in todo.values() if w.size == P for p in range(P)})
    dev = {}
    with torch.no_grad():
        f0 = network.forward(family.images(np.zeros(P))).cpu().numpy().reshape(-1)
        for start in range(0, len(pairs), _BATCH):
            chunk = pairs[start:start + _BATCH]
            poses = np.array([p for p, _ in chunk])
            s = np.array([v for _, v in chunk])
            f = network.forward(family.images(s[:, None], poses=poses)).cpu().numpy().reshape(-1)
            for (p, v), y in zip(chunk, f - f0[poses]):
                dev[(p, v)] = float(y)
    out, n = [], 0
    for name, k in case.classes.items():
        try:
            cls = parse_profile(name)
        except ValueError:
            out.append(f"{at}: class {name!r} is no profile class this sensopt knows")
            continue
        for side, sign, value in (("witness_lo", -1.0, k.exhibited[0]), ("witness_hi", 1.0, k.exhibited[1])):
            w = np.asarray(getattr(k, side), dtype=np.float64)
            if not w.size:
                continue
            n += 1
            if w.size != P:
                out.append(f"{at}: class {name!r}: {side} has {w.size} strengths for {P} poses")
                continue
            if not _member(cls, w):
                out.append(f"{at}: class {name!r}: {side} is not a member of the class ({cls.describe()})")
                continue
            d = np.array([dev[(p, float(w[p]))] for p in range(P)])
            got = sign * window_mean(sign * d, cls.window)[0]
            if not _close(got, value):
                which = "lo" if sign < 0 else "hi"
                out.append(f"{at}: class {name!r}: {side} replays to {got!r} on the network, the result "
                           f"records exhibited {which} {value!r}")
    return out, n


def _sections(result) -> tuple:
    """(checked, not checked, discrepancies) of the sections beside the lap-mean
    certificate: closed-loop laps, driven witnesses, CTE criterion."""
    checked, not_checked, out = [], [], []
    loops = [(i, c) for i, c in enumerate(result.cases) if c.closed_loop is not None and c.closed_loop.keys]
    driven = sum(1 for c in result.cases if c.driven is not None and c.driven.keys)
    cte = sum(1 for c in result.cases if c.cte is not None and not c.cte.vacuous)
    if loops:
        built = _study_record(result)
        if built is None:
            not_checked.append(f"closed-loop laps of {len(loops)} cases (no built study to compare them with)")
        else:
            record = built.closed_loop.get("cases", {})
            for i, c in loops:
                want = record.get(c.name)
                want = None if want is None else {f: v for f, v in want.items() if f != "traces"}
                if _plain(c.closed_loop.to_dict()) != _plain(want):
                    out.append(f"case {i + 1} ({c.name}): closed_loop is not study {built.config.name}'s record "
                               "of its laps")
            checked.append(f"closed-loop laps of {len(loops)} cases are study {built.config.name}'s")
    if driven:
        not_checked.append(f"driven witnesses of {driven} cases (drive them again: certify --drive)")
    if cte:
        not_checked.append(f"CTE sections of {cte} cases (certify --cte again)")
    return checked, not_checked, out


def _study_record(result):
    """The built world study the result names, when a copy is at hand (nothing is built)
    and its captures are the result's; None otherwise."""
    if not result.study or result.study not in available_studies():
        return None
    try:
        built = built_copy(load_study(result.study))
    except (OSError, ValueError):
        return None
    recorded = ((result.provenance.get("inputs") or {}).get("captures") or {}).get("sha256")
    if built is None or not built.closed_loop or not recorded or built.captures().sha256 != recorded:
        return None
    return built


__all__ = ["ABS_SLACK", "REL_SLACK", "Verification", "VerifyError", "verify"]
