"""What the closed loop adds to a certificate, case by case.

A certificate of a world study's student (:class:`~sensopt.results.records.StudyResult`)
gains, per case, the typed sections of :mod:`sensopt.results.sections`:

* :func:`join_closed_loop`: ``closed_loop``, the study's own laps of the rendered condition
  (s = 1) from its ``closedloop.json``, without their traces;
* :func:`drive_witnesses`: ``driven``, the witnesses of every case driven round the study's
  laps (:mod:`.confirm`), each drive kept in a parts folder;
* :func:`certify_cte_cases`: ``cte`` and ``lap_mean_calibrated``, the CTE criterion through
  the closed-loop error model (:mod:`.cte`), the models and records kept in a cache folder.

Each returns a new result and changes none (the command line's ``certify --drive/--cte``
and ``demo --drive/--cte``, and the API's :func:`sensopt.confirm` and
:func:`sensopt.certify_cte`, use them). :func:`world_study_of` finds the built world study
a network and its captures belong to.
"""
from __future__ import annotations

from pathlib import Path

from ..results.records import StudyResult
from ..study.studies import build_study, cache_root, load_study
from .confirm import confirm_cases
from .cte import CteOptions, cte_cases


def world_study_of(name, network, captures, stride: int = 1, flag: str = "--drive"):
    """(the built world study ``name``, the name of its student ``network`` is) when the
    captures are the study's; a one-line ValueError (naming ``flag``) otherwise."""
    if stride != 1:
        raise ValueError(f"{flag} needs every captured pose (--stride 1): a witness is placed "
                         "at the study's captured poses")
    config = load_study(name)
    if config.kind != "world":
        raise ValueError(f"{flag} {name}: not a world study ({config.kind}); no closed loop")
    built = build_study(config)
    if captures.sha256 != built.captures().sha256:
        raise ValueError(f"{flag} {name}: --captures are not the study's captures "
                         f"({built.captures_path})")
    mine = network.fingerprint()
    for student, _, _ in built.students:
        if built.network(student).fingerprint() == mine:
            return built, student
    raise ValueError(f"{flag} {name}: --model is none of the study's students "
                     f"({', '.join(s for s, _, _ in built.students)})")


def join_closed_loop(result: StudyResult, loop: dict | None) -> StudyResult:
    """Each case with the closed-loop record (keyed model/condition) of ``loop`` (a world
    study's ``closedloop.json``), without its traces; null where the record has no such case."""
    if not loop:
        return result
    cases = []
    for c in result.cases:
        k = loop["cases"].get(c.name)
        cases.append(c.with_sections(closed_loop=k and {f: v for f, v in k.items() if f != "traces"}))
    return result.with_cases(cases)


def drive_witnesses(result: StudyResult, built, parts=None, log=None, student: str | None = None) -> StudyResult:
    """Each case with its witnesses driven round ``built``'s laps (``driven``; null for a
    vacuous case), as student ``student`` (default each case's model); every drive kept
    in ``parts``, so an interrupted run drives only what it had not."""
    confs = confirm_cases(built, result.cases, parts, log, student)
    return result.with_cases(c.with_sections(driven=confs[c.name].record() if c.name in confs else None)
                             for c in result.cases)


def certify_cte_cases(result: StudyResult, built, options: CteOptions | None = None, cache=None, log=None,
                      student: str | None = None) -> StudyResult:
    """Each case with the CTE criterion through ``built``'s closed loop (``cte``, and
    ``lap_mean_calibrated`` but for a vacuous case); the identified models and every case's
    record kept in ``cache`` (default :func:`cte_cache`, kept between runs)."""
    sections = cte_cases(built, result.cases, options or CteOptions(), cte_cache() if cache is None else cache,
                         log, student)
    return result.with_cases(c.with_sections(**sections[c.name]) for c in result.cases)


def cte_cache() -> Path:
    """Where the CTE criterion's models and records are kept between runs ($SENSOPT_CACHE/cte)."""
    return cache_root() / "cte"


__all__ = ["certify_cte_cases", "cte_cache", "drive_witnesses", "join_closed_loop", "world_study_of"]
