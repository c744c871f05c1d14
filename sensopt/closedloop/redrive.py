"""A case driven again on another vehicle or at another speed: what ``whatif --drive`` drives.

A what-if column (:class:`sensopt.sensitivity.whatif.Column`) stands for tolerance inputs
(wheelbase, width with mirrors, steering limit, lane, speed, T_cl) and, where it names one,
a vehicle preset. :func:`world_setup` turns them into the simulator's vehicle and loop:

* the vehicle is the preset the column names (else the study's own, the seed paper's car)
  with the column's wheelbase, width and steering limit; it drives at the column's speed,
  under the study's control rate, latency and actuator;
* a study whose loop is the linear-tyre bicycle (``vehicle_model = "dynamic"``) takes the
  named preset's single-track dynamics; a wheelbase that is no preset's has none, and is
  refused (one line) rather than driven on another car's dynamics;
* the lane budget is the column's vehicle's, ``(lane - width) / 2``; the road keeps the
  width it is drawn with (:data:`sensopt.sim.roads.LANE_WIDTH`), so a column that changes
  the lane width cannot be driven (one line);
* T_cl is the tolerance's horizon, not a part of the loop: it changes nothing that is driven;
* the camera stays where the study's is (the renderer has one camera for every vehicle).

At the study's own vehicle and speed the setup is the study's (``spec.params``,
``spec.loop``), so a baseline at the recorded inputs drives the laps ``world drive`` drives,
bit for bit. A lap driven here is one profile observed in the simulator, not a proof.

:func:`redrive_kept` keeps each drive's summary in a folder under :mod:`sensopt.core.cache`'s
rule (``whatif --drive`` uses ``$SENSOPT_CACHE/whatif``), named by what it is driven from:
the study's build digest, the student's file digest, the condition, the profile, the loop,
the laps, the vehicle and the speed; a rerun with one more alternative drives only that one.
"""
from __future__ import annotations

import math
from dataclasses import replace

from ..core import cache
from ..sim.roads import LANE_WIDTH
from ..vehicle.presets import get_vehicle
from ..vehicle.record import GEOMETRY, VehicleError
from .confirm import _student_sha
from .drive import DriveError, DriveResult, drive_profile
from .profiles import _world_spec, parse_profile_spec


def world_setup(spec, inputs, preset: str | None = None):
    """(VehicleParams, LoopSpec) of a world study's ``spec`` with the vehicle and speed of
    ``inputs`` (a ToleranceInputs) and ``preset`` (a vehicle preset name, or None for the
    study's vehicle); DriveError (one line) for what the world cannot drive."""
    if not math.isclose(inputs.lane_width, LANE_WIDTH, rel_tol=0, abs_tol=1e-9):
        raise DriveError(f"lane width {inputs.lane_width:g} m: the world's roads are drawn with "
                         f"{LANE_WIDTH:g} m lanes, so a lane-width change is not driven")
    base, loop = spec.params, spec.loop
    vehicle = get_vehicle(preset) if preset else base.vehicle
    if preset and loop.vehicle_model == "dynamic":
        loop = replace(loop, vehicle=vehicle.name)
    geometry = {k: getattr(inputs, k) for k in GEOMETRY if getattr(inputs, k) != getattr(vehicle, k)}
    if geometry:
        if loop.vehicle_model == "dynamic" and "wheelbase" in geometry:
            raise DriveError(f"wheelbase {inputs.wheelbase:g} m: the study's loop is the linear-tyre "
                             f"bicycle, and no preset has dynamics for that wheelbase (change the "
                             f"vehicle with a preset instead)")
        try:
            vehicle = replace(vehicle, **geometry)
        except VehicleError as exc:
            raise DriveError(f"the vehicle cannot be driven: {exc}") from None
    try:
        params = replace(base, vehicle=vehicle, speed=float(inputs.speed))
    except VehicleError as exc:
        raise DriveError(f"the vehicle cannot be driven: {exc}") from None
    return params, loop


def redrive_kept(built, student: str, condition: str, params, loop, profile="1", *,
                 folder=None, trust_edited: bool = False, log=None) -> dict:
    """:func:`drive_summary` of the study's laps of ``student`` in ``condition`` through
    ``profile`` (a strength, or a spec of :func:`.drive.parse_profile_spec`) with the vehicle,
    speed and loop ``params``, ``loop`` (:func:`world_setup`'s), kept in ``folder`` (None:
    driven each time) and taken back from it when it was driven from the same study,
    student, condition, profile, loop, laps, vehicle and speed by this sensopt."""
    spec = _world_spec(built)
    prof = parse_profile_spec(profile, built, trust_edited=trust_edited)
    identity = {"what": "whatif drive", "study": built.config.name, "digest": (built.manifest or {}).get("digest"),
                "student": _student_sha(built, student), "condition": condition,
                "profile": {"kind": prof.kind, "value": prof.value, "stations": list(prof.stations),
                            "values": list(prof.values)},
                "loop": loop.as_dict(), "laps": spec.laps, "vehicle": params.vehicle.as_dict(),
                "speed": params.speed, "dt": params.dt}
    e = cache.entry(folder, identity, prefix="whatif-drive-")

    def compute() -> dict:
        result = drive_profile(built, student, condition, prof, params=params, loop=loop, log=log)
        return cache.json_value(drive_summary(result, params))

    return cache.cached(e, compute, "what-if drive", log)


def drive_summary(result: DriveResult, params) -> dict:
    """A drive's outcome without its traces: the verdict, the worst |CTE| against the budget,
    the vehicle and speed driven, and each lap's outcome (``margin_m``: the budget less the
    largest |CTE| of any traced tick, negative once a lap left the lane)."""
    return {"verdict": result.verdict, "passed": bool(result.passed), "worst_cte_m": float(result.worst_cte_m),
            "budget_m": float(result.budget_m), "margin_m": float(min(lap.margin_m for lap in result.laps)),
            "speed_m_s": float(params.speed), "vehicle": params.vehicle.as_dict(), "loop": dict(result.loop),
            "profile": result.profile.describe(),
            "laps": [{"direction": lap.direction, "verdict": lap.verdict, "worst_cte_m": float(lap.worst_cte_m),
                      "margin_m": float(lap.margin_m), "fail_step": lap.fail_step, "steps": int(lap.steps)}
                     for lap in result.laps],
            "seconds": float(result.seconds)}


__all__ = ["drive_summary", "redrive_kept", "world_setup"]
