"""Vehicle records with presets. Every number says where it comes from.

A ``Vehicle`` holds the geometry the tolerance needs (wheelbase, width with mirrors,
road-wheel steering limit) and the single-track dynamics the ``dynamic`` tolerance model
needs (mass, yaw inertia, centre of mass, axle cornering stiffnesses). Presets:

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

import math
import numbers
from dataclasses import asdict, dataclass

from . import defaults as _d
from .inputs import ToleranceError, ToleranceInputs

DYNAMIC_FIELDS = ("mass", "yaw_inertia", "cg_to_front", "cornering_front", "cornering_rear")


@dataclass(frozen=True)
class Vehicle:
    name: str
    wheelbase: float  # m
    width: float  # m, mirrors included
    delta_max_deg: float  # road-wheel steering limit, degrees
    mass: float  # kg
    yaw_inertia: float  # kg m^2
    cg_to_front: float  # m, centre of mass to front axle (a); b = wheelbase - a
    cornering_front: float  # N/rad, front axle (both tyres)
    cornering_rear: float  # N/rad, rear axle
    source: str = ""

    def __post_init__(self):
        for k in ("wheelbase", "width", "delta_max_deg", "mass", "yaw_inertia", "cg_to_front",
                  "cornering_front", "cornering_rear"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v <= 0:
                raise ToleranceError(f"vehicle {self.name}: {k} must be a positive finite number, got {v!r}")
        if self.cg_to_front >= self.wheelbase:
            raise ToleranceError(f"vehicle {self.name}: cg_to_front {self.cg_to_front} m must be "
                                 f"below the wheelbase {self.wheelbase} m")
        if self.delta_max_deg >= 90:
            raise ToleranceError(f"vehicle {self.name}: delta_max_deg must be below 90, "
                                 f"got {self.delta_max_deg}")

    @property
    def cg_to_rear(self) -> float:
        return self.wheelbase - self.cg_to_front

    @property
    def understeer_gradient_deg_per_g(self) -> float:
        """K = (m / L) (b / Cf - a / Cr), in degrees of steer per g of lateral acceleration."""
        k = self.mass / self.wheelbase * (self.cg_to_rear / self.cornering_front
                                          - self.cg_to_front / self.cornering_rear)
        return math.degrees(k * 9.81)

    def inputs(self, lane_width: float = _d.LANE_WIDTH_M, speed: float = _d.SPEED_MS,
               t_cl: float = _d.T_CL_S) -> ToleranceInputs:
        """The tolerance inputs of this vehicle in a lane at a speed and horizon."""
        return ToleranceInputs(self.wheelbase, self.width, lane_width, speed, t_cl, self.delta_max_deg)

    def as_dict(self) -> dict:
        return asdict(self)


_ESTIMATE_IZ = "estimate: Iz = 0.95 m a b (mean dynamic index of four published sets)"
_ESTIMATE_C_CAR = ("estimate: 0.20/deg (front) and 0.25/deg (rear) of the static axle load "
                   "(Gillespie's cornering coefficients; understeer gradient 1.0 deg/g)")

PRESETS: dict = {
    "tesla_model_3": Vehicle(
        "tesla_model_3", wheelbase=_d.WHEELBASE_M, width=_d.VEHICLE_WIDTH_M, delta_max_deg=_d.DELTA_MAX_DEG,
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
        "compact_car", wheelbase=2.637, width=2.027, delta_max_deg=34.0,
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
        "suv", wheelbase=2.807, width=2.14, delta_max_deg=33.0,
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
        "delivery_van", wheelbase=3.300, width=2.474, delta_max_deg=40.0,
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


def get_vehicle(name) -> Vehicle:
    if isinstance(name, Vehicle):
        return name
    key = str(name).strip().lower().replace("-", "_").replace(" ", "_")
    if key not in PRESETS:
        raise ToleranceError(f"unknown vehicle {name!r}; presets: {', '.join(PRESETS)}")
    return PRESETS[key]
