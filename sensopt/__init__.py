"""sensopt: certify, or refute with a witness, a steering network over a disturbance family.

Importing sensopt before torch sets ``OMP_WAIT_POLICY=PASSIVE`` unless the environment
names a policy (see :func:`sensopt.core.workers.passive_openmp`).

The public surface (imported on first use, so ``import sensopt`` stays light)::

    net = sensopt.load_network("student.pt", "s_clear_84x28")    # weights_only, checked
    caps = sensopt.read_captures("captures.npz")                   # clear + condition frames
    result = sensopt.certify(net, caps, sensopt.CertifyOptions(pieces=8))
    result.case("student/fog").classes["triangle"].certified      # (lo, hi), steering units
    sensopt.window(result).format()                                # the T_cl window
    sensopt.write_report(result, "report/")                         # Markdown, HTML, figures
    sensopt.verify("result.json").stands                           # re-derived from its inputs
    sensopt.drive("highway", "mixed-trained", "fog", 0.6).verdict   # a world study's closed loop
    sensopt.certify_cte(sensopt.confirm(result, "highway"), "highway")   # witnesses driven, CTE

``CertifyOptions`` holds every setting (defaults stated once); results are
``StudyResult`` records (``read_result`` reads a file, ``StudyResult.write`` writes one);
every error sensopt explains is a ``SensoptError``. Lower levels: ``sensopt.bounds``
(the bound engine), ``sensopt.criterion`` (profile classes), ``sensopt.solvers`` (LP/MILP/DP
back ends), ``sensopt.sim`` (the built-in lane-keeping world), ``sensopt.certification``
(the case spec, a case, a study), ``sensopt.results`` (the records), ``sensopt.closedloop``
(driving, the CTE criterion), ``sensopt.report`` (tables, figures, the report folder).
"""

import sys as _sys

from .core.lazy import lazy_exports
from .core.workers import passive_openmp as _passive_openmp

# torch's OpenMP threads spin between parallel regions by default and, on a shared machine,
# take the cores the next region needs (docs/commands.md, "Threads"): ask for a passive wait
# while torch's runtime has not read the variable yet; a policy the environment sets wins
if "torch" not in _sys.modules:
    _passive_openmp()

__version__ = "0.1.0"

_EXPORTS = {
    "load_network": "network.load", "Network": "network.model", "read_captures": "captures",
    "Captures": "captures.record", "make_family": "family", "CertifyOptions": "certification.options",
    "ToleranceInputs": "vehicle.inputs", "linear_tolerance": "vehicle.inputs",
    "StudyResult": "results.records", "read_result": "results.records", "ResultError": "results.records",
    "CaseRecord": "results.records", "SensoptError": "core.errors", "certify": "api", "window": "api",
    "write_report": "api", "verify": "api", "drive": "api", "confirm": "api", "certify_cte": "api",
    "CteOptions": "closedloop.cte",
    "Verification": "export.rederive", "load_study": "study.studies", "build_study": "study.studies",
    "stage_times": "core.timing",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


_SUBPACKAGES = ("bounds", "criterion", "solvers", "vehicle", "sim", "closedloop", "certification", "results",
                "report")


__getattr__ = lazy_exports(__name__, _EXPORTS, _SUBPACKAGES)[0]  # __dir__ below also lists __version__


def __dir__():
    return __all__
