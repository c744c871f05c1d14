"""Results: the typed records of a certificate and the one reader and writer.

A result file is the JSON of a :class:`StudyResult` (its cases, :class:`CaseRecord`; their
profile classes, :class:`ClassOutcome`; the closed loop's sections, :mod:`.sections`), read
by :func:`read_result` (digest, schema version, every declared field, the self-check of
:mod:`.checks`) and written sealed (:meth:`StudyResult.write`); ``python -m
sensopt.results.records`` prints its JSON Schema. This layer imports only the foundation
(``sensopt.core``, ``sensopt.vehicle``); no torch.
"""

from ..core.lazy import lazy_exports

_EXPORTS = {
    "StudyResult": "records", "CaseRecord": "records", "ClassOutcome": "records", "read_result": "records",
    "stamp": "records", "findings": "records", "json_schema": "records", "NOTES": "records",
    "SCHEMA_VERSION": "records", "KIND": "records", "HOW_FIELDS": "records",
    "ResultError": "checks", "InconsistentResult": "checks", "FrozenMap": "checks",
    "ClosedLoopRecord": "sections", "DrivenRecord": "sections", "DrivenWitnessRecord": "sections",
    "CteRecord": "sections", "CteClassRecord": "sections", "LapRecord": "sections",
    "LapMeanCalibrated": "sections", "BETWEEN_NOTE": "sections",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


