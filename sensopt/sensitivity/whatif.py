"""What if: every case's verdict under changed inputs beside the nominal one, and each
case's highest certified speed and longest certified T_cl at the new inputs."""
from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Sequence

from ..core.names import safe_text
from ..vehicle.inputs import ToleranceInputs
from .cases import CaseBounds, SensitivityError, verdict_at
from .scan import T_MAX, T_MIN, Scan, check_domain, model_name, pair_of, tol_function, vehicle_name

SPEED_RANGE = (0.1, 100.0)  # m/s: where whatif looks for the highest certified speed


@dataclass
class WhatIfCase:
    """One case under the nominal and the new inputs. ``max_speed`` / ``max_tcl``: the
    highest speed (m/s) and longest T_cl (s) at which it is certified, everything else at the
    new inputs; inf when certified over the whole range looked at, None when nowhere in it."""

    name: str
    verdict_nominal: str
    verdict_new: str
    changed: bool
    truth: bool | None
    max_speed: float | None
    max_tcl: float | None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class WhatIfResult:
    model: str
    vehicle: str | None
    nominal_inputs: dict
    new_inputs: dict
    changed_inputs: dict  # parameter -> [nominal, new]
    tol_nominal: float
    tol_new: float
    cases: list
    changes: list  # names of the cases whose verdict changed
    speed_range: tuple = SPEED_RANGE
    tcl_range: tuple = (T_MIN, T_MAX)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["speed_range"], d["tcl_range"] = list(self.speed_range), list(self.tcl_range)
        return d

    def format(self) -> str:
        ch = ", ".join(f"{k} {a:g} -> {b:g}" if isinstance(a, numbers.Real) and isinstance(b, numbers.Real)
                       else f"{k} {a!r} -> {b!r}" for k, (a, b) in self.changed_inputs.items()) or "nothing"
        lines = [f"what if {ch}: tol {self.tol_nominal:.6g} -> {self.tol_new:.6g} ({self.model})"]
        w = max([len(safe_text(c.name)) for c in self.cases] + [4])  # names from a file, escaped

        def num(v, unit):
            return "never" if v is None else ("beyond range" if v == math.inf else f"{v:.4g} {unit}")
        lines.append(f"  {'case'.ljust(w)}  {'nominal':<12}  {'new':<12}  max speed    max T_cl")
        for c in self.cases:
            mark = "*" if c.changed else " "
            lines.append(f"{mark} {safe_text(c.name).ljust(w)}  {c.verdict_nominal:<12}  {c.verdict_new:<12}  "
                         f"{num(c.max_speed, 'm/s'):<11}  {num(c.max_tcl, 's')}")
        lines.append(f"  * verdict changed ({len(self.changes)} of {len(self.cases)}); max speed / T_cl: "
                     "the highest at which the case stays certified, the rest at the new inputs")
        return "\n".join(lines)


def whatif(cases: Sequence[CaseBounds], nominal_inputs: ToleranceInputs | None = None,
           new_inputs: ToleranceInputs | None = None, model="linear", vehicle=None, *,
           speed_range: tuple = SPEED_RANGE, tcl_range: tuple = (T_MIN, T_MAX)) -> WhatIfResult:
    """Each case's verdict under ``nominal_inputs`` and ``new_inputs``, every change marked,
    and its highest certified speed and longest certified T_cl at the new inputs."""
    nominal = nominal_inputs or ToleranceInputs()
    new = new_inputs or nominal
    speed_range = check_domain("speed", *pair_of(speed_range, "speed_range"))
    tcl_range = check_domain("t_cl", *pair_of(tcl_range, "tcl_range"))
    f = tol_function(model, vehicle)
    tol_n, tol_new = f(nominal), f(new)
    if not (0 <= tol_n < math.inf and 0 <= tol_new < math.inf):
        raise SensitivityError(f"the tolerance model gives {tol_n!r} and {tol_new!r}: not tolerances")
    vs = Scan(lambda v: f(dataclasses.replace(new, speed=v)), *speed_range)
    ts = Scan(lambda t: f(dataclasses.replace(new, t_cl=t)), *tcl_range)
    out = []
    for c in cases:
        a, b = verdict_at(c, tol_n), verdict_at(c, tol_new)
        out.append(WhatIfCase(c.name, a, b, a != b, c.truth, vs.sup_above(c.cert_threshold),
                              ts.sup_above(c.cert_threshold)))
    nd, wd = nominal.as_dict(), new.as_dict()
    changed = {k: [nd[k], wd[k]] for k in nd if nd[k] != wd.get(k)}
    return WhatIfResult(model_name(model), vehicle_name(vehicle), nd, wd, changed, tol_n, tol_new, out,
                        [c.name for c in out if c.changed], tuple(speed_range), tuple(tcl_range))
