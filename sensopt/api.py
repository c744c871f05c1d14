"""The verbs of the Python API (re-exported by ``sensopt``): small, typed, one options record.

    import sensopt
    net = sensopt.load_network("student.pt", "s_clear_84x28")
    caps = sensopt.read_captures("captures.npz")
    result = sensopt.certify(net, caps, sensopt.CertifyOptions(pieces=8))
    print(result.case("student/fog").classes["triangle"].certified)
    print(sensopt.verify("result.json").line())   # a saved certificate, re-derived

and, for a world study's students, the closed loop::

    lap = sensopt.drive("highway", "mixed-trained", "fog", 0.6)        # a DriveResult
    result = sensopt.confirm(result, "highway")                        # witnesses driven
    result = sensopt.certify_cte(result, "highway")                    # the CTE criterion
"""
from __future__ import annotations

from pathlib import Path


def certify(network, captures, options=None, *, conditions=None, checkpoint=None, log=None,
            progress: bool = False, inputs: dict | None = None):
    """Certify every condition of ``captures`` for ``network``; a
    :class:`~sensopt.results.records.StudyResult`.

    ``options``: a :class:`~sensopt.certification.options.CertifyOptions` (default: its defaults).
    ``conditions``: condition names (default all, plus the vacuous clear row).
    ``checkpoint``: a folder where finished cases are kept, so an interrupted run resumes.
    ``log``: a function of one message line. ``inputs``: provenance of the inputs (their
    hashes are recorded; the network's fingerprint and the captures' digest always are).
    """
    from .certification.run import run_study

    return run_study(network, captures, options, conditions=conditions, inputs=inputs,
                     checkpoint=checkpoint, log=log, progress=progress)


def window(result, profile_class: str = "triangle", model: str = "linear", vehicle=None):
    """The T_cl robustness window of a certificate (a StudyResult or a result file): where
    every verdict equals the truth the closed loop recorded (a
    :class:`~sensopt.sensitivity.WindowResult`; ``.format()`` prints it)."""
    from .sensitivity import case_bounds, tcl_window

    result = _result(result)
    inputs = result.tolerance_inputs()
    cases = case_bounds(result, profile_class)
    return tcl_window(cases, nominal_tcl=inputs.t_cl, inputs=inputs, model=model, vehicle=vehicle)


def write_report(result, folder, *, captures=None, built=None) -> Path:
    """Write the report folder of a certificate (Markdown, a self-contained HTML page and the
    figures drawn from the run's own data); returns the folder."""
    from .report import pages

    return pages.write_report(_result(result), folder, captures=captures, built=built)


def verify(result, *, model=None, arch=None, captures=None, trust_edited: bool = False, log=None):
    """Re-derive the certificate in the file ``result`` from its hash-checked inputs (every
    bound, the criterion, every witness replayed): a :class:`~sensopt.export.rederive.Verification`
    (``.stands``, ``.first`` discrepancy, ``.line()``). ``model``, ``arch``, ``captures``:
    the files where they are now when they moved. Inputs missing or not the recorded ones
    raise a one-line :class:`~sensopt.core.errors.SensoptError`."""
    from .export.rederive import verify as _verify

    return _verify(result, model=model, arch=arch, captures=captures, trust_edited=trust_edited, log=log)


# ----- the closed loop of a world study ---------------------------------------------------
def drive(study, student: str, condition: str, profile, *, physical: bool = False,
          trust_edited: bool = False, log=None):
    """Drive ``student`` of the world ``study`` round the study's laps, seeing ``condition``
    at the strengths of ``profile`` (a number in [0, 1], ``RESULT.json:MODEL/CONDITION:CLASS
    [:lo|:hi]``, a CSV ``station,s``, or a :class:`~sensopt.closedloop.profiles.Profile`); a
    :class:`~sensopt.closedloop.drive.DriveResult` (``.verdict``, ``.laps``, ``.as_dict()``).

    ``study``: a study name, a study TOML or a built study (:func:`sensopt.build_study`).
    ``physical``: render the condition's physical parameter at strength s instead of blending
    pixels. ``trust_edited``: read a result profile that does not verify against its digest.
    """
    from .closedloop.drive import check_condition, check_student, drive_profile

    built = _built(study, log)
    check_student(built.config, student)
    check_condition(condition)
    return drive_profile(built, student, condition, profile, physical=physical, trust_edited=trust_edited,
                         log=log)


def confirm(result, study, *, student: str | None = None, parts=None, log=None):
    """A certificate (a StudyResult or a result file) of the world ``study``'s student with
    the witnesses of every case driven round the study's laps: the
    :class:`~sensopt.results.records.StudyResult` whose cases have their ``driven`` section
    (:class:`~sensopt.results.sections.DrivenRecord`) and the study's ``closed_loop``.

    ``student``: the student that drives (default each case's model). ``parts``: a folder
    where every drive is kept, so a rerun drives only what it had not."""
    from .closedloop.cases import drive_witnesses, join_closed_loop

    result, built = _of_study(result, study, log)
    result = join_closed_loop(result, built.closed_loop) if not _has(result, "closed_loop") else result
    return drive_witnesses(result, built, parts, log, student)


def certify_cte(result, study, options=None, *, student: str | None = None, cache=None, log=None):
    """A certificate (a StudyResult or a result file) of the world ``study``'s student with
    the CTE criterion of every case: worst |cross-track error| over the lap through the
    closed-loop error model, no T_cl (docs/cte.md). The
    :class:`~sensopt.results.records.StudyResult` whose cases have their ``cte`` section
    (:class:`~sensopt.results.sections.CteRecord`) and ``lap_mean_calibrated``.

    ``options``: a :class:`~sensopt.closedloop.cte.CteOptions` (default: its defaults).
    ``student``: as :func:`confirm`. ``cache``: where the identified models and the records
    are kept (default ``$SENSOPT_CACHE/cte``)."""
    from .closedloop.cases import certify_cte_cases, join_closed_loop

    result, built = _of_study(result, study, log)
    result = join_closed_loop(result, built.closed_loop) if not _has(result, "closed_loop") else result
    return certify_cte_cases(result, built, options, cache, log, student)


def _result(result):
    from .results.records import StudyResult, read_result

    return result if isinstance(result, StudyResult) else read_result(result)


def _built(study, log=None):
    """A built world study from a name, a TOML path or a built study."""
    from .closedloop.profiles import DriveError
    from .study.studies import build_study, load_study

    built = study if hasattr(study, "config") and hasattr(study, "captures") else \
        build_study(load_study(study), log=log or (lambda m: None))
    if built.config.kind != "world":
        raise DriveError(f"study {built.config.name!r} is not a world study (it has no route to drive)")
    return built


def _of_study(result, study, log):
    """(result, built study) when the certificate was certified on the study's captures."""
    from .closedloop.profiles import DriveError

    result, built = _result(result), _built(study, log)
    recorded = ((result.provenance.get("inputs") or {}).get("captures") or {}).get("sha256")
    if recorded != built.captures().sha256:
        raise DriveError(f"the certificate was not certified on study {built.config.name!r}'s captures "
                         f"(its captures' sha256 {str(recorded)[:12]}..., the study's {built.captures().sha256[:12]}...)")
    return (result if result.study is not None else result.with_study(built.config.name)), built


def _has(result, section: str) -> bool:
    return any(section in c.other for c in result.cases)


__all__ = ["certify", "certify_cte", "confirm", "drive", "verify", "window", "write_report"]
