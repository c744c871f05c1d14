"""Studies: the study files (TOML) of the built-in world, the synthetic stand-in and model
sweeps, read and built.

``studies.py`` reads a study (:func:`load_study`, every table and key checked), builds it
or finds its built copy (:func:`build_study`, :func:`built_copy`) and reads a models sweep
(:func:`load_models_study`); ``synthetic.py`` is the synthetic stand-in (rendered road
scenes and a student trained on them). The names below are imported on first use: the
studies module imports torch and the simulator.
"""

from ..core.lazy import lazy_exports

_EXPORTS = {
    "BuiltStudy": "studies", "ModelsStudy": "studies", "StudyConfig": "studies", "StudyError": "studies",
    "available_studies": "studies", "build_study": "studies", "built_copy": "studies", "cache_root": "studies",
    "load_models_study": "studies", "load_study": "studies", "results_root": "studies",
    "shipped_folder": "studies", "SyntheticSpec": "synthetic",
}


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


__all__ = sorted(_EXPORTS)
