"""The verbs of the Python API (re-exported by ``sensopt``): small, typed, one options record.

    import sensopt
    net = sensopt.load_network("student.pt", "s_clear_84x28")
    caps = sensopt.read_captures("captures.npz")
    result = sensopt.certify(net, caps, sensopt.CertifyOptions(pieces=8))
    print(result.case("student/fog").classes["triangle"].certified)
    print(sensopt.verify("result.json").line())   # a saved certificate, re-derived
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
    from .certification.run import certify_study
    from .results.records import StudyResult

    payload = certify_study(network, captures, options, conditions=conditions, inputs=inputs,
                            checkpoint=checkpoint, log=log, progress=progress)
    return StudyResult.from_dict(payload, "certify")


def window(result, profile_class: str = "triangle", model: str = "linear", vehicle=None):
    """The T_cl robustness window of a certificate (a StudyResult or a result file): where
    every verdict equals the truth the closed loop recorded (a
    :class:`~sensopt.sensitivity.WindowResult`; ``.format()`` prints it)."""
    from .results.records import StudyResult, read_result
    from .sensitivity import case_bounds, tcl_window

    if not isinstance(result, StudyResult):
        result = read_result(result)
    inputs = result.tolerance_inputs()
    cases = case_bounds(result, profile_class)
    return tcl_window(cases, nominal_tcl=inputs.t_cl, inputs=inputs, model=model, vehicle=vehicle)


def write_report(result, folder, *, captures=None, built=None) -> Path:
    """Write the report folder of a certificate (Markdown, a self-contained HTML page and the
    figures drawn from the run's own data); returns the folder."""
    from .report import pages
    from .results.records import StudyResult, read_result

    if not isinstance(result, StudyResult):
        result = read_result(result)
    return pages.write_report(result.to_dict(), folder, captures=captures, built=built)


def verify(result, *, model=None, arch=None, captures=None, trust_edited: bool = False, log=None):
    """Re-derive the certificate in the file ``result`` from its hash-checked inputs (every
    bound, the criterion, every witness replayed): a :class:`~sensopt.export.rederive.Verification`
    (``.stands``, ``.first`` discrepancy, ``.line()``). ``model``, ``arch``, ``captures``:
    the files where they are now when they moved. Inputs missing or not the recorded ones
    raise a one-line :class:`~sensopt.core.errors.SensoptError`."""
    from .export.rederive import verify as _verify

    return _verify(result, model=model, arch=arch, captures=captures, trust_edited=trust_edited, log=log)


__all__ = ["certify", "verify", "window", "write_report"]
