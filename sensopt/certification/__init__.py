"""Certification: the options record and the case spec it resolves to, one case through the
chain (bounds, criterion, witness replay, branch and bound, verdict), a study of cases in
process, in a pool or on a dask cluster, and resume.

    options.py   CertifyOptions: every setting of a run, defaults stated once
    spec.py      CaseSpec: one case's settings, resolved once from the options
    case.py      certify_case(network, family, spec) -> CaseResult (.record(): its result record)
    run.py       run_study / run_models -> StudyResult (certify_study / certify_models: its JSON)
    cluster.py   the plain data a dask worker receives, and the client
    branch.py    branch and bound over s; witness.py: witness search and replay

The names below are imported on first use (the engine imports torch).
"""

from ..core.lazy import lazy_exports

_EXPORTS = {
    "CertifyOptions": "options", "DEFAULTS": "options", "METHODS": "options",
    "CaseSpec": "spec", "study_spec": "spec", "study_window": "spec",
    "certify_case": "case", "CaseResult": "case", "Outcome": "case",
    "run_study": "run", "run_models": "run", "certify_study": "run", "certify_models": "run",
    "Budget": "branch", "ClusterError": "cluster",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


