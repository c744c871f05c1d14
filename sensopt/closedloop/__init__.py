"""The closed loop over the certifier: a certificate's witnesses driven in the world and
confirmed, the CTE criterion through the fitted error model, the strength sweep and T_cl
calibration; it imports the certifier (bounds, criterion, certification), the simulator and
the study builder, and is imported by sensitivity, export, report and above.

    cases.py       what the closed loop adds to a certificate's cases (closed_loop, driven, cte)
    confirm.py     the witnesses of a case driven round the study's laps
    drive.py       one strength profile driven (profiles.py: the profiles it drives)
    cte.py         the CTE criterion of a case; feedback.py, errormodel.py its models
    strengths.py   the strength sweep; calibrate.py: the bias that leaves the lane, its T_cl
    nonlinear.py   the CasADi vehicle's replay of a witness

The names below are imported on first use (the closed loop imports torch).
"""

from ..core.lazy import lazy_exports

_EXPORTS = {
    "join_closed_loop": "cases", "drive_witnesses": "cases", "certify_cte_cases": "cases",
    "world_study_of": "cases", "cte_cache": "cases",
    "Confirmation": "confirm", "DrivenWitness": "confirm", "confirm_case": "confirm", "confirm_cases": "confirm",
    "DriveError": "profiles", "Profile": "profiles", "parse_profile_spec": "profiles",
    "DriveResult": "drive", "LapDrive": "drive", "drive_profile": "drive", "format_drive": "drive",
    "CteOptions": "cte", "certify_cte": "cte", "cte_cases": "cte", "lap_models": "cte",
    "run_sweep": "strengths", "calibrate_study": "calibrate",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


