"""Vehicle presets. Every number says where it comes from.

Each preset is a :class:`~.record.Vehicle`: the geometry the tolerance needs (wheelbase,
width with mirrors, road-wheel steering limit) and the single-track dynamics the
``dynamic`` tolerance model and the simulator's plant need (mass, yaw inertia, centre of
mass, axle cornering stiffnesses). Presets:

* ``tesla_model_3``: the seed paper's car (CARLA's ``vehicle.tesla.model3``);
* ``compact_car``: a VW Golf Mk7 5-door;
* ``suv``: a Cadillac SRX (2nd generation), dynamics as published by Althoff & Dolan;
* ``delivery_van``: a Ford Transit Mk8 medium-wheelbase panel van, half laden.

Where no published figure was at hand the value is an engineering estimate, made with the
rules below and said so in ``source`` (docs/vehicles.md has the table and the reasoning):

* yaw inertia ``Iz = 0.95 m a b``: the dynamic index ``Iz / (m a b)`` of four published
  parameter sets (Rajamani's sedan 1.05, Althoff & Dolan's SRX 0.72, the CommonRoad Ford
  Escort 0.94 and VW Vanagon 1.10, both from US DOT vehicle-dynamics data) averages 0.95;
* axle cornering stiffness = a cornering coefficient (per degree of slip, as a fraction of
  the static axle load) times the axle load: Gillespie (Fundamentals of Vehicle Dynamics,
  SAE 1992, pp. 347-355) gives about 0.15/deg for radial tyres (0.11-0.19) and up to
  0.25-0.30/deg for low-aspect tyres. Cars: 0.20/deg front, 0.25/deg rear; the van:
  0.15 front, 0.18 rear. The front/rear difference gives an understeer gradient of
  1/c_f - 1/c_r = 1.0 deg/g (van 1.1), the value both published sets above have
  (Rajamani 0.99 deg/g, Althoff & Dolan 0.94 deg/g); equal coefficients would make every
  car exactly neutral-steer;
* bicycle-equivalent steering limit from a kerb-to-kerb turning circle D:
  ``tan(delta) = L / (sqrt(R_o^2 - L^2) - t/2)`` with ``R_o = D/2 - 0.1 m`` (outer front
  wheel centre) and track t.
"""
from __future__ import annotations

from . import defaults as _d
from .record import ToleranceError, Vehicle

__all__ = ["NOMINAL", "PRESETS", "get_vehicle"]

_ESTIMATE_IZ = "estimate: Iz = 0.95 m a b (mean dynamic index of four published sets)"
_ESTIMATE_C_CAR = ("estimate: 0.20/deg (front) and 0.25/deg (rear) of the static axle load "
                   "(Gillespie's cornering coefficients; understeer gradient 1.0 deg/g)")

PRESETS: dict = {
    "tesla_model_3": Vehicle(
        "tesla_model_3", wheelbase=_d.WHEELBASE_M, vehicle_width=_d.VEHICLE_WIDTH_M, delta_max_deg=_d.DELTA_MAX_DEG,
        mass=1830.0, yaw_inertia=3920.0, cg_to_front=1.563, cornering_front=9.87e4,
        cornering_rear=1.337e5,
        source="wheelbase, width with mirrors, steering limit: the seed paper (CARLA's "
               "vehicle.tesla.model3; the real car's wheelbase is 2.875 m and its road-wheel "
               "lock far below 70 deg); mass: Model 3 Long Range AWD curb mass, 4,034 lb "
               "(secondary source, teslatrendmodel.blogspot.com; variants span 1,625-1,927 kg "
               "per parkingday.org), occupants not included; cg_to_front: estimate, a 48/52 "
               "front/rear axle-load split (under-floor battery, rear drive unit; no weighed "
               "figure found), a = 0.52 L; yaw_inertia: " + _ESTIMATE_IZ + "; cornering "
               "stiffness: " + _ESTIMATE_C_CAR),
    "compact_car": Vehicle(
        "compact_car", wheelbase=2.637, vehicle_width=2.027, delta_max_deg=34.0,
        mass=1300.0, yaw_inertia=2040.0, cg_to_front=1.028, cornering_front=8.91e4,
        cornering_rear=7.12e4,
        source="VW Golf Mk7 5-door (2013-2019). wheelbase 2,637 mm: VW launch data "
               "(2040-parts.com, stuff.co.nz, Sept 2012); width with mirrors 2,027 mm: VW's "
               "quoted figure as recalled, not found in the sources searched (the body width, "
               "1,799 mm, is in the launch data); steering limit: estimate, 34 deg from a "
               "10.9 m kerb-to-kerb turning circle (recalled, not verified) with track 1.55 m; "
               "mass: estimate, 1,300 kg for a typical 1.4 TSI/1.6 TDI in running order (the "
               "launch reports quote only the lightest version, 1,050-1,150 kg); cg_to_front: "
               "estimate, a 61/39 front/rear split typical of a transverse-engine front-drive "
               "hatchback, a = 0.39 L; yaw_inertia: " + _ESTIMATE_IZ + "; cornering "
               "stiffness: " + _ESTIMATE_C_CAR),
    "suv": Vehicle(
        "suv", wheelbase=2.807, vehicle_width=2.14, delta_max_deg=33.0,
        mass=2278.0, yaw_inertia=3210.0, cg_to_front=1.292, cornering_front=1.08e5,
        cornering_rear=1.08e5,
        source="Cadillac SRX, 2nd generation (2010-2016), CMU's automated test vehicle. mass, "
               "a = 1.292 m, b = 1.515 m, Iz, Cf = Cr = 108,000 N/rad (axle): Althoff & Dolan, "
               "'Online verification of automated road vehicles using reachability analysis', "
               "IEEE T-RO 30(4), 2014, as used by Drake's automotive BicycleCar defaults; "
               "wheelbase a + b = 2.807 m matches the published 110.5 in (carlist.com); width "
               "with mirrors: estimate, the 75.2 in (1.910 m) body width (kereta.info) plus "
               "0.23 m for the mirrors (the Golf's mirror allowance); steering limit: "
               "estimate, 33 deg from an assumed 12.0 m kerb-to-kerb turning circle typical "
               "of mid-size crossovers (no SRX figure found), track 1.62 m"),
    "delivery_van": Vehicle(
        "delivery_van", wheelbase=3.300, vehicle_width=2.474, delta_max_deg=40.0,
        mass=2800.0, yaw_inertia=7240.0, cg_to_front=1.650, cornering_front=1.18e5,
        cornering_rear=1.416e5,
        source="Ford Transit Mk8 (2014-) 350 L2 medium-wheelbase panel van. wheelbase "
               "3,300 mm (the 130 in of the US range) and width with mirrors 2,474 mm (body "
               "2,059 mm): Ford's quoted figures as recalled, not found in the sources "
               "searched; steering limit: estimate, 40 deg from an 11.9 m kerb-to-kerb "
               "turning circle (recalled, not verified), track 1.74 m; mass: estimate, half "
               "laden, 2,800 kg (about 2.1 t kerb + driver + 0.6 t load; 3.5 t gross); "
               "cg_to_front: estimate, a 50/50 split when half laden, a = 0.5 L; yaw_inertia: "
               + _ESTIMATE_IZ + "; cornering stiffness: estimate, 0.15/deg (front) and "
               "0.18/deg (rear) of the static axle load (Gillespie's typical radial value "
               "for 65-series van tyres; understeer gradient 1.1 deg/g)"),
}


#: the seed paper's car: the simulator's vehicle and the tolerance models' default
NOMINAL = PRESETS["tesla_model_3"]


def get_vehicle(name) -> Vehicle:
    """A preset by name (any letter case, ``-`` or space for ``_``), or ``name`` itself when
    it is a Vehicle; ToleranceError for an unknown name."""
    if isinstance(name, Vehicle):
        return name
    key = str(name).strip().lower().replace("-", "_").replace(" ", "_")
    if key not in PRESETS:
        raise ToleranceError(f"unknown vehicle {name!r}; presets: {', '.join(PRESETS)}")
    return PRESETS[key]
