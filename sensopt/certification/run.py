"""A study of cases: every condition of a capture set certified for a network (or several),
in process, in a pool of one-thread processes or on a dask cluster, with resume.

The options record is resolved once per model into the :class:`~sensopt.certification.spec.CaseSpec`
every case is certified with (:mod:`.case`), wherever it runs; the result is a
:class:`~sensopt.results.records.StudyResult` (:func:`run_study`, :func:`run_models`; their
JSON form: :func:`certify_study`, :func:`certify_models`). With a checkpoint folder every
finished case is kept there as it arrives and a rerun takes it back under
:mod:`sensopt.core.cache`'s rule (the inputs' digest and the code version), after the
self-check of a result's case.
"""
from __future__ import annotations

import copy
import logging
from concurrent.futures import as_completed
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..bounds import PreparedNetwork
from ..bounds.margin import MARGIN_RULE
from ..core import cache, params
from ..core.names import safe_text
from ..core.provenance import provenance
from ..core.timing import format_stages
from ..core.workers import one_thread_pool
from ..criterion.profile import parse_profiles
from ..family import ends, make_family, require_finite_float32, require_frames_match
from ..network.model import Network
from ..results.checks import FrozenMap
from ..results.records import KIND, NOTES, SCHEMA_VERSION, WHAT, CaseRecord, ResultError, StudyResult
from .case import CaseResult, Outcome, certify_case
from . import cluster
from .options import CertifyOptions
from .spec import CaseSpec, profile_notes, study_spec, study_window

#: the entry of a resume part that records what its case was computed from
PART = cache.ENTRY
#: the top-level fields of a study's result, in the order a run writes them
STUDY_KEYS = ("schema_version", "kind", "what", "notes", "provenance", "tol", "cases")
MODELS_KEYS = ("schema_version", "kind", "what", "notes", "tol", "cases", "provenance")


def _case_identity(parameters: dict, inputs: dict, condition: str) -> dict:
    """What a case is computed from, by content: the inputs' hashes (model, captures,
    preprocess), every verdict-changing parameter and the condition, not where the files
    lie; as plain JSON (what a resume part records and is compared with)."""
    content = {k: {f: v for f, v in (d.items() if isinstance(d, dict) else [("value", d)])
                   if f not in ("path", "source", "config")}
               for k, d in inputs.items()}
    # how, not what: the workers, the scheduler, and the options record (its verdict-changing fields are
    # in the parameters already; device and batch change only the rounding, inside the margin)
    parameters = {k: v for k, v in parameters.items() if k not in ("workers", "scheduler", "options",
                                                                     "option_notes")}
    return cache.plain({"parameters": parameters, "inputs": content, "condition": condition})


def _case_key(parameters: dict, inputs: dict, condition: str) -> str:
    """Identifies a case by content (:func:`_case_identity`): its resume part's file name."""
    return cache.key_of(_case_identity(parameters, inputs, condition), 16)


@dataclass
class _Plan:
    """One model's run of a study: its parameters and inputs, the case spec, the cases
    resumed (name -> CaseRecord), the cases still to certify and where each one is kept."""

    names: list
    parameters: dict
    inputs: dict
    spec: CaseSpec
    net: Network
    prep: PreparedNetwork
    caps: object
    dev: torch.device
    cases: dict = field(default_factory=dict)
    pending: list = field(default_factory=list)
    entries: dict = field(default_factory=dict)  # name -> cache.Entry of its resume part

    @property
    def tol(self) -> float:
        return self.spec.tol


def run_study(network: Network, captures, options: CertifyOptions | None = None, *,
              conditions=None, inputs: dict | None = None, checkpoint=None,
              include_clear: bool = True, log=None, progress: bool = False, stages: bool = False) -> StudyResult:
    """Certify every condition of a capture set under ``options`` (a
    :class:`~sensopt.certification.options.CertifyOptions`, default its defaults); the
    :class:`~sensopt.results.records.StudyResult`, self-checked.

    ``conditions``: the condition names (default all, plus the vacuous clear row when
    ``include_clear``). ``inputs``: provenance of the inputs (hashes), recorded with the
    parameters. With ``checkpoint`` (a folder), every finished case is saved there at once
    and a rerun with the same inputs and parameters takes it from there instead of
    recomputing it. ``log``: a function of one message line; ``progress``: bars on stderr;
    ``stages``: with ``log``, one more line per case with its stage times (``sensopt -v``).

    ``options.workers`` > 1 certifies the conditions in that many processes of one thread
    each (on CPU): the bound engine is bound by memory traffic, and one-thread processes
    side by side do more work than one process with many threads. ``options.scheduler``
    runs them on a dask.distributed cluster instead (docs/scale.md). A case certified in a
    worker is the same case, bit for bit, as in a one-thread process (unless its time limit
    stops it); the record says how it ran (``workers``, ``scheduler``).
    """
    return run_models([(network, inputs)], captures, options, conditions=conditions, checkpoint=checkpoint,
                      include_clear=include_clear, log=log, progress=progress, stages=stages)


def certify_study(network: Network, captures, options: CertifyOptions | None = None, **kw) -> dict:
    """:func:`run_study`'s result as the JSON a result file holds."""
    return run_study(network, captures, options, **kw).to_dict()


def run_models(models, captures, options: CertifyOptions | None = None, *, conditions=None,
               checkpoint=None, include_clear: bool = True, log=None, progress: bool = False,
               stages: bool = False) -> StudyResult:
    """Certify several networks on one capture set (a seed sweep): ``models`` is a list of
    ``(network, inputs)``, each as :func:`run_study` takes them. Every (model, condition)
    case is one task for the workers or the cluster, all of them side by side; the result
    is one study record of every model's cases, in the order given, with
    ``provenance.inputs.models`` listing each model's inputs (one model: as run_study)."""
    o = options if options is not None else CertifyOptions()
    if not isinstance(o, CertifyOptions):
        raise params.ParameterError(f"options must be a CertifyOptions, got {type(o).__name__}")
    models = list(models)
    if not models:
        raise params.ParameterError("models: the list is empty")
    if o.scheduler is not None:  # before any work: dask missing is a one-line error now
        cluster.require_dask()
    ckpt = Path(checkpoint) if checkpoint else None
    if ckpt:
        ckpt.mkdir(parents=True, exist_ok=True)
    plans = [_plan(network, captures, o, conditions, inputs, ckpt, include_clear, log)
             for network, inputs in models]
    names = [p.net.name for p in plans]
    if len(set(names)) < len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise params.ParameterError(f"models: two models are named {dup[0]!r}; every model needs its own name")
    _run(plans, o, log, progress, stages)
    runs = [_payload(p) for p in plans]
    if len(runs) == 1:
        return runs[0].checked("certify")
    prov = copy.deepcopy(dict(runs[0].provenance))  # the parameters are the same for every model but
    # one: the a-priori margin is the network's own, so each model's entry records its own
    prov["inputs"]["models"] = [
        {**r.provenance["inputs"].get("model", r.provenance["inputs"]["network"]),
         "margin_a_priori": r.provenance["parameters"]["margin_a_priori"]} for r in runs]
    prov["parameters"]["margin_a_priori"] = max(m["margin_a_priori"] for m in prov["inputs"]["models"])
    prov["inputs"].pop("model", None)
    prov["inputs"].pop("network", None)
    return StudyResult(cases=tuple(c for r in runs for c in r.cases), tol=runs[0].tol, provenance=FrozenMap(prov),
                       what=runs[0].what, notes=runs[0].notes, keys=MODELS_KEYS).checked("certify")


def certify_models(models, captures, options: CertifyOptions | None = None, **kw) -> dict:
    """:func:`run_models`' result as the JSON a result file holds."""
    return run_models(models, captures, options, **kw).to_dict()


def _plan(network, captures, o: CertifyOptions, conditions, inputs, ckpt, include_clear, log) -> _Plan:
    tol_inputs = o.tolerance
    tol = o.tol
    names = list(captures.condition_names) if conditions is None else list(conditions)
    if not names:
        raise params.ParameterError("conditions: the list is empty (name at least one condition, "
                                    "or leave it out for all of them)")
    if include_clear and conditions is None:
        names = ["clear"] + names
    wanted = [n for n in names if n != "clear"]
    caps = captures.select(stride=o.stride, conditions=wanted or None)
    # the family's ends in float32, as the network runs: NaN or inf there is refused now
    require_frames_match(caps.frame_shape, network)
    require_finite_float32(network, ends(caps))
    dev = torch.device(params.device(o.device))
    if o.scheduler is not None and dev.type != "cpu":
        raise params.ParameterError(f"scheduler: the cluster's workers certify on their CPUs; "
                                    f"device {o.device} is for an in-process run")
    net = network.to(device=dev)
    prep = PreparedNetwork.of(net)
    W, window_note = study_window(o, caps)
    notes = profile_notes(o.profiles, caps.P)
    if W is None and o.window != "off":  # auto, and no window applies: said and recorded
        notes.append(f"windowed criterion {window_note}")
    for note in notes if log else ():  # an option that does not apply as given: said, and recorded
        log(f"note: {note}")
    spec = study_spec(o, caps, prep, tol, W)  # every case of this model is certified with it
    parameters = {
        "pieces": int(spec.pieces), "stride": int(o.stride), "method": spec.method, "dtype": "float64",
        "tolerance_inputs": tol_inputs.as_dict(), "tol": tol, "tolerance_model": "linear kinematic bicycle",
        "simplify_threshold": 1e-30, "margin": MARGIN_RULE,
        "margin_a_priori": prep.margin,
        "witness_search": {"per_piece": 4, "rounds": 3, "points": 9},
        "conditions": names, "poses": caps.P,
        "profiles": [c.name for c in parse_profiles(",".join(o.profiles))], "gap_rel": o.gap, "budget": spec.budget.as_dict(),
        "criterion_solver": spec.solver, "cross_check": list(spec.check), "window_poses": W,
        "window_rule": window_note, "exact_restriction": bool(spec.exact), "workers": int(o.workers),
        "scheduler": o.scheduler, "option_notes": notes,
        "options": o.as_dict(),
    }
    inputs = dict(inputs or {})
    inputs.setdefault("network", {"fingerprint": network.fingerprint(), "name": network.name})
    inputs.setdefault("captures", {"sha256": captures.sha256, "source": captures.source})
    plan = _Plan(names, parameters, inputs, spec, net, prep, caps, dev)
    for name in names:
        e = cache.entry(ckpt, _case_identity(parameters, inputs, name), digits=16)
        plan.entries[name] = e
        resumed = _resumed(e, plan, name, log)
        if resumed is not None:
            plan.cases[name] = resumed
        else:
            plan.pending.append(name)
    return plan


def _who(net, condition: str) -> str:
    """A case as a progress line names it: student/condition (the network's name, the file's
    stem), or the condition alone for a network without a name."""
    return f"{safe_text(net.name)}/{safe_text(condition)}" if net.name else safe_text(condition)


def _segment(caps, name, memo: dict):
    """(clear, cond) frames of one condition, the same arrays every time they are asked for
    (so a cluster receives each array once)."""
    if name not in memo:
        memo[name] = (caps.clear, caps.clear) if name == "clear" else caps.segment(name)
    return memo[name]


def _run(plans, o: CertifyOptions, log, progress: bool, stages: bool = False) -> None:
    """Certify every pending case of every plan: in process, in a process pool
    (``workers`` > 1) or on a dask cluster (``scheduler``); each finished case is saved to
    its part as it arrives, so an interrupted run resumes from there."""

    def finished(plan, name, record: CaseRecord):
        plan.cases[name] = record
        # with what it was computed from, which a resumed run must match
        cache.store(plan.entries[name], record.to_dict())
        if log:
            t = record.other.get("timings", {})
            log(f"{_who(plan.net, name)}: {record.verdict} in "
                f"{sum(t.get(k, 0.0) for k in ('bounds_s', 'witness_s', 'refine_s')):.1f} s")
            if stages:
                log(f"  stages: {format_stages(t.get('stages'))}")

    memo = {}
    # the conditions other than clear (the long ones) first
    todo = sorted(((plan, name) for plan in plans for name in plan.pending), key=lambda t: t[1] == "clear")
    if not todo:
        return
    cpu = all(p.dev.type == "cpu" for p in plans)
    if o.scheduler is not None or (o.workers > 1 and len(todo) > 1 and cpu):
        # the processes started here: a local cluster starts them all, a pool one per case at most
        if o.scheduler == "local" or o.scheduler is None:
            params.workers(o.workers if o.scheduler == "local" else min(o.workers, len(todo)))
        nets = {id(p): cluster.plain_network(p.net.to(device="cpu")) for p in plans}
        jobs = [((plan, name), plan.entries[name].key, nets[id(plan)], name,
                 *_segment(plan.caps, name, memo), plan.spec)
                for plan, name in todo]
        if o.scheduler is not None:
            with cluster.dask_client(o.scheduler, o.workers) as client:
                if log:
                    log(f"dask: {len(jobs)} cases on {o.scheduler} ({cluster.describe(client)})")
                for (plan, name), record in cluster.on_dask(client, jobs):
                    finished(plan, name, record)
        else:
            for (plan, name), record in _in_workers(jobs, o.workers):
                finished(plan, name, record)
        return
    for plan, name in todo:
        clear, cond = _segment(plan.caps, name, memo)
        family = make_family(clear, cond, name, device=plan.dev)
        case = certify_case(plan.net, family, plan.spec, prepared=plan.prep, progress=progress)
        finished(plan, name, case.record())


def _payload(plan: _Plan) -> StudyResult:
    return StudyResult(cases=tuple(plan.cases[name] for name in plan.names), tol=plan.tol,
                       provenance=FrozenMap(provenance(plan.inputs, plan.parameters)), what=WHAT,
                       notes=FrozenMap(NOTES), schema_version=SCHEMA_VERSION, kind=KIND, keys=STUDY_KEYS)


def _in_workers(jobs, workers):
    """(tag, record) for every job (as :func:`sensopt.certification.cluster.on_dask` takes them), as the
    pool's one-thread processes finish them."""
    with one_thread_pool(min(workers, len(jobs))) as pool:
        futures = {pool.submit(cluster.run_case, *job[2:]): job[0] for job in jobs}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()


def _resumed(e: cache.Entry, plan: _Plan, name: str, log) -> CaseRecord | None:
    """A saved case when its part verifies; None to recompute.

    A part is taken only under :mod:`sensopt.core.cache`'s rule (its digest matches, this
    sensopt, version and commit, wrote it, it records that it was computed from this run's
    inputs: model and captures hashes, every verdict-changing parameter, the condition,
    :func:`_case_identity`) and when its case passes the self-check of a result's case
    (:meth:`sensopt.results.records.CaseRecord.from_dict`, at this run's tol) for this
    run's model, condition and poses. A part is only a cache: one that was edited, renamed
    from another run, written by another sensopt, truncated or of the wrong shape is
    recomputed, and a warning says why.
    """
    d, why = cache.load(e, "resume part")
    if d is None and why is None:
        return None
    if d is not None:
        try:
            case = CaseRecord.from_dict(d, "its case", plan.tol)
        except ResultError as exc:
            why = f"does not agree with itself ({exc})"
        else:
            if (case.model, case.condition, case.poses) != (plan.net.name, name, plan.caps.P):
                why = (f"is the case {case.model}/{case.condition} of {case.poses} poses, not "
                       f"{plan.net.name}/{name} of {plan.caps.P}")
            else:
                if log:
                    log(f"{_who(plan.net, name)}: resumed from {e.path}")
                return case
    # a warning even when quiet: something changed a file sensopt wrote
    logging.getLogger("sensopt").warning(f"{_who(plan.net, name)}: saved part {e.path} {safe_text(why)}; recomputing it")
    return None


__all__ = ["PART", "CaseResult", "Outcome", "certify_case", "certify_models", "certify_study", "run_models", "run_study"]
