"""What if: every case's verdict under changed inputs beside the nominal one, and each
case's highest certified speed and longest certified T_cl at the new inputs.

:func:`whatif` compares one pair of inputs; :func:`compare` a baseline and any number of
alternatives side by side, each a :class:`Change` (a vehicle preset, parameter values with
their units, or both: ``delivery_van``, ``speed=25mph``, ``suv,t_cl=2.2``)."""
from __future__ import annotations

import dataclasses
import math
import numbers
import textwrap
from dataclasses import dataclass
from typing import Sequence

from ..core.names import safe_text
from ..vehicle.inputs import ToleranceError, ToleranceInputs
from ..vehicle.presets import PRESETS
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


# ------------------------------------------------------------------ side by side

#: what a change may name, with the unit a bare number is in and the other units it takes
#: (factor to that unit); any ToleranceInputs field, by its name or a short one
PARAMS = {
    "wheelbase": ("m", {"m": 1.0, "mm": 1e-3, "ft": 0.3048}),
    "vehicle_width": ("m", {"m": 1.0, "mm": 1e-3, "ft": 0.3048}),
    "lane_width": ("m", {"m": 1.0, "mm": 1e-3, "ft": 0.3048}),
    "speed": ("m/s", {"m/s": 1.0, "mph": 0.44704, "km/h": 1 / 3.6, "kph": 1 / 3.6}),
    "t_cl": ("s", {"s": 1.0, "ms": 1e-3}),
    "delta_max_deg": ("deg", {"deg": 1.0}),
}
ALIASES = {"tcl": "t_cl", "lane": "lane_width", "width": "vehicle_width", "delta_max": "delta_max_deg",
           "steering_limit": "delta_max_deg"}
UNIT_WORDS = {"wheelbase": "wheelbase", "vehicle_width": "width", "lane_width": "lane",
              "speed": "speed", "t_cl": "T_cl", "delta_max_deg": "steering limit"}


def _preset(name: str, where: str) -> str:
    """The preset ``name`` means (letter case, ``-``, spaces and a missing ``_`` forgiven)."""
    key = name.strip().lower().replace("-", "_").replace(" ", "_")
    for p in PRESETS:
        if key == p or key.replace("_", "") == p.replace("_", ""):
            return p
    raise SensitivityError(f"{where}: unknown vehicle {name!r}; presets: {', '.join(PRESETS)}")


def _quantity(param: str, text: str, where: str) -> float:
    unit, units = PARAMS[param]
    t = text.strip().lower().replace(" ", "")
    for u in sorted(units, key=len, reverse=True):  # "m/s" before "s", "mm" before "m"
        if t.endswith(u) and t != u:
            t, factor = t[: -len(u)], units[u]
            break
    else:
        factor = 1.0
    try:
        v = float(t)
    except ValueError:
        raise SensitivityError(f"{where}: {param}={text!r} is not a number (in {unit}, or with a unit: "
                               f"{', '.join(units)})") from None
    if not math.isfinite(v):
        raise SensitivityError(f"{where}: {param}={text!r} must be finite")
    return v * factor


@dataclass(frozen=True)
class Change:
    """What one column changes: a vehicle preset (its wheelbase, width with mirrors and
    steering limit replace the column's, and its dynamics serve the ``dynamic`` model) and
    parameter values (SI units, the ToleranceInputs' own), applied after the preset."""

    spec: str = ""
    vehicle: str | None = None
    values: tuple = ()  # ((parameter, value), ...)

    @classmethod
    def parse(cls, spec: str, where: str = "--vs") -> "Change":
        """``delivery_van``, ``vehicle=suv``, ``speed=25mph``, ``t_cl=2.5``, ``lane_width=3.2``,
        ``wheelbase=3.1m``, ``delivery_van,speed=40km/h`` (comma-separated, each named once)."""
        if not isinstance(spec, str) or not spec.strip():
            raise SensitivityError(f"{where}: empty; give a vehicle preset or PARAM=VALUE "
                                   f"(e.g. delivery_van or speed=25mph)")
        where = f"{where} {spec!r}"
        vehicle, values = None, {}
        for item in spec.split(","):
            item = item.strip()
            if not item:
                raise SensitivityError(f"{where}: an empty item between commas")
            key, eq, value = item.partition("=")
            key = key.strip().lower().replace("-", "_")
            if not eq:
                key, value = "vehicle", item
            if key == "vehicle":
                if vehicle is not None:
                    raise SensitivityError(f"{where}: names two vehicles; one column has one vehicle")
                vehicle = _preset(value, where)
                continue
            param = ALIASES.get(key, key)
            if param not in PARAMS:
                raise SensitivityError(f"{where}: unknown parameter {key!r}; a change is a vehicle preset "
                                       f"({', '.join(PRESETS)}) or one of {', '.join(PARAMS)}")
            if param in values:
                raise SensitivityError(f"{where}: {param} is given twice")
            values[param] = _quantity(param, value, where)
        return cls(spec.strip(), vehicle, tuple(values.items()))

    def apply(self, inputs: ToleranceInputs, where: str = "") -> ToleranceInputs:
        fields = {}
        if self.vehicle is not None:
            v = PRESETS[self.vehicle]
            fields = {k: getattr(v, k) for k in ("wheelbase", "vehicle_width", "delta_max_deg")}
        fields.update(dict(self.values))
        try:
            return dataclasses.replace(inputs, **fields)
        except ToleranceError as exc:
            raise SensitivityError(f"{where or self.spec}: {exc}") from None

    def as_dict(self) -> dict:
        return {"spec": self.spec, "vehicle": self.vehicle, "values": dict(self.values)}


@dataclass
class Column:
    """One column of a comparison: its label (``baseline``, or the change as written), the
    inputs it stands for, the vehicle preset the ``dynamic`` model reads (None: the
    inputs' geometry on the seed paper's car's dynamics), its tol, and what it changed from
    the baseline (parameter -> [baseline's, its own])."""

    label: str
    change: Change
    inputs: ToleranceInputs
    vehicle: str | None
    tol: float
    changed: dict

    def describe(self) -> str:
        """The column's change from the baseline, every number with its unit."""
        parts = [f"vehicle {self.change.vehicle}"] if self.change.vehicle else []
        for k, (a, b) in self.changed.items():
            unit = PARAMS[k][0]
            extra = f" = {b / 0.44704:.4g} mph" if k == "speed" else ""
            parts.append(f"{UNIT_WORDS[k]} {a:.4g} -> {b:.4g} {unit}{extra}")
        return "; ".join(parts) or "no input changed"

    def as_dict(self) -> dict:
        return {"label": self.label, "change": self.change.as_dict(), "inputs": self.inputs.as_dict(),
                "vehicle": self.vehicle, "tol": self.tol, "changed": self.changed}


@dataclass
class CaseRow:
    """One case across the columns. ``bound``: max(|lo|, |hi|) of its certified bounds
    (certified iff tol >= bound); ``witness``: max(exh_hi, -exh_lo) of its replayed
    witnesses (violated iff tol < witness; None when it has none, or they stay at zero).
    Per column: the verdict, whether it differs from the baseline's, and the highest
    certified speed (m/s) and longest certified T_cl (s) at that column's other inputs (inf:
    over the whole range looked at; None: nowhere in it; both lists empty when not looked for)."""

    name: str
    truth: bool | None
    bound: float
    witness: float | None
    verdicts: list
    changed: list
    max_speed: list
    max_tcl: list

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


VERDICT_NOTE = ("certified: the certified bound (sound: no profile of the class goes beyond it) is within this "
                "tol; violated: a replayed witness exceeds it; inconclusive: neither. tol is the {model} "
                "tolerance model's at the column's inputs (T_cl a fitted horizon), so a verdict is as good as "
                "that model; the bounds are the result's own, of the network on the captured frames, and do "
                "not change with the vehicle or the speed")


@dataclass
class Comparison:
    """Every case's verdict under a baseline and each alternative, side by side."""

    model: str
    columns: list  # Column; the first is the baseline
    rows: list  # CaseRow
    source: str = ""
    speed_range: tuple = SPEED_RANGE
    tcl_range: tuple = (T_MIN, T_MAX)
    notes: list = dataclasses.field(default_factory=list)

    @property
    def baseline(self) -> Column:
        return self.columns[0]

    @property
    def alternatives(self) -> list:
        return self.columns[1:]

    def keys(self) -> list:
        """The columns' short names in the tables: baseline, A, B, ..."""
        return ["baseline"] + [chr(ord("A") + i) if i < 26 else f"#{i + 1}" for i in range(len(self.alternatives))]

    def changes(self, i: int) -> list:
        """The names of the cases whose verdict under column ``i`` differs from the baseline's."""
        return [r.name for r in self.rows if r.changed[i]]

    def as_dict(self) -> dict:
        return {"model": self.model, "source": self.source,
                "columns": [c.as_dict() for c in self.columns],
                "cases": [r.as_dict() for r in self.rows],
                "changes": {c.label: self.changes(i) for i, c in enumerate(self.columns) if i},
                "speed_range": list(self.speed_range), "tcl_range": list(self.tcl_range),
                "notes": list(self.notes),
                "units": {"tol": "steering units (the network's output, a fraction of the column's "
                                 "steering limit)", "bound": "steering units", "witness": "steering units",
                          "max_speed": "m/s", "max_tcl": "s"}}

    def format(self) -> str:
        base = self.baseline
        keys = self.keys()
        out = [f"what if, tolerance model {self.model}" + (f", from {safe_text(self.source)}" if self.source else "")]
        b = base.inputs
        out.append(f"  baseline  {safe_text(base.label)}: wheelbase {b.wheelbase:.4g} m, width {b.vehicle_width:.4g} m "
                   f"(mirrors), lane {b.lane_width:.4g} m, speed {b.speed:.4g} m/s, T_cl {b.t_cl:.4g} s, steering "
                   f"limit {b.delta_max_deg:.4g} deg; tol {base.tol:.6g}")
        for k, c in zip(keys[1:], self.alternatives):
            ratio = c.tol / base.tol if base.tol > 0 else math.inf
            out.append(f"  {k:<8}  {safe_text(c.label)} ({c.describe()}); tol {c.tol:.6g} "
                       f"({c.tol - base.tol:+.6g}, x{ratio:.4g} the baseline's)")
        out += _wrap("tol: the largest road-averaged steering bias the lane budget absorbs, in steering units "
                     "(the network's output, a fraction of the column's steering limit).")
        w = max([len(safe_text(r.name)) for r in self.rows] + [4])
        cw = max(14, *(len(k) + 2 for k in keys))

        def cell(v, changed):
            return (v + ("*" if changed else "")).ljust(cw)

        bounds = [f"{r.bound:.6g}" for r in self.rows]
        wits = ["-" if r.witness is None else f"{r.witness:.6g}" for r in self.rows]
        bw, ww = max(map(len, bounds + ["bound"])), max(map(len, wits + ["witness"]))
        out.append("")
        out.append(f"  {'case'.ljust(w)}  {'bound'.rjust(bw)}  {'witness'.rjust(ww)}  " + "".join(k.ljust(cw) for k in keys))
        for r, bd_, wt in zip(self.rows, bounds, wits):
            out.append(f"  {safe_text(r.name).ljust(w)}  {bd_.rjust(bw)}  {wt.rjust(ww)}  "
                       + "".join(cell(v, ch) for v, ch in zip(r.verdicts, r.changed)))
        counts = ", ".join(f"{k} {len(self.changes(i + 1))}" for i, k in enumerate(keys[1:]))
        out += _wrap("bound: the certified bound max(|lo|, |hi|) on the road-averaged bias, steering units; "
                     "certified while tol >= bound. witness: the replayed witnesses' value max(exh_hi, -exh_lo); "
                     "violated while tol < witness ('-': none, never violated). * verdict differs from the "
                     "baseline's" + (f" ({counts} of {len(self.rows)} cases)." if counts else "."))
        out += _wrap(VERDICT_NOTE.format(model=self.model) + ".")

        def lim(v, unit):
            return "never" if v is None else ("beyond range" if v == math.inf else f"{v:.4g} {unit}")
        lw = cw + 10
        if not any(r.max_speed for r in self.rows):
            out += [""] + _wrap("highest certified speed / longest certified T_cl: not looked for (--no-limits).")
            for n in self.notes:
                out += _wrap(f"note: {n}")
            return "\n".join(line.rstrip() for line in out)
        cells = [[f"{lim(v, 'm/s')} / {lim(t, 's')}" for v, t in zip(r.max_speed, r.max_tcl)] for r in self.rows]
        lw = max([len(c) + 2 for row in cells for c in row] + [lw])
        out.append("")
        out.append("  highest certified speed / longest certified T_cl, the rest at the column's inputs:")
        out.append(f"  {'case'.ljust(w)}  " + "".join(k.ljust(lw) for k in keys))
        for r, row in zip(self.rows, cells):
            out.append(f"  {safe_text(r.name).ljust(w)}  " + "".join(c.ljust(lw) for c in row))
        out += _wrap(f"looked for over {self.speed_range[0]:g}-{self.speed_range[1]:g} m/s and "
                     f"{self.tcl_range[0]:g}-{self.tcl_range[1]:g} s ('beyond range': certified over all of "
                     "it; 'never': nowhere in it).")
        for n in self.notes:
            out += _wrap(f"note: {n}")
        return "\n".join(line.rstrip() for line in out)


def _wrap(text: str, width: int = 100) -> list:
    return textwrap.wrap(text, width, initial_indent="  ", subsequent_indent="  ")


def compare(cases: Sequence[CaseBounds], nominal: ToleranceInputs | None = None,
            alternatives: Sequence = (), baseline=None, model="linear", *, source: str = "",
            speed_range: tuple = SPEED_RANGE, tcl_range: tuple = (T_MIN, T_MAX), limits: bool = True) -> Comparison:
    """Each case's verdict under a baseline and every alternative, side by side.

    ``nominal``: the inputs the certificate recorded (default the seed paper's car);
    ``baseline``: a :class:`Change` (or its text, :meth:`Change.parse`) applied to them, None
    for the nominal itself; ``alternatives``: Changes (or texts) each applied to the baseline
    (a preset replaces the baseline's vehicle; values replace its parameters). A column's
    preset (its own, else the baseline's) is the vehicle whose dynamics the ``dynamic`` model
    reads. ``limits``: find each case's highest certified speed and longest certified T_cl
    per column (a scan of each; several seconds a column under the ``dynamic`` model); without,
    ``max_speed`` and ``max_tcl`` are empty."""
    recorded = nominal is not None
    nominal = nominal or ToleranceInputs()
    speed_range = check_domain("speed", *pair_of(speed_range, "speed_range"))
    tcl_range = check_domain("t_cl", *pair_of(tcl_range, "tcl_range"))
    base_change = (baseline if isinstance(baseline, Change) else
                   Change.parse(baseline, "--baseline") if baseline is not None else Change())
    alts = [a if isinstance(a, Change) else Change.parse(a) for a in alternatives]
    seen = {base_change.spec}
    for a in alts:
        if a.spec in seen:
            raise SensitivityError(f"--vs {a.spec!r} is given twice (or is the baseline); give each column once")
        seen.add(a.spec)
    base_inputs = base_change.apply(nominal, f"--baseline {base_change.spec!r}")
    base_label = base_change.spec or ("the result's inputs" if recorded else "the seed paper's inputs (the source "
                                                                                "records none)")
    specs = [(base_label, base_change, base_inputs, base_change.vehicle)]
    for a in alts:
        specs.append((a.spec, a, a.apply(base_inputs, f"--vs {a.spec!r}"), a.vehicle or base_change.vehicle))
    columns, scans, memo = [], [], {}
    bd = base_inputs.as_dict()

    def scan(f, inputs, vehicle, param, domain):
        """tol over ``param`` at the rest of ``inputs``: one Scan for columns that differ in it only."""
        key = (param, vehicle, tuple((k, v) for k, v in inputs.as_dict().items() if k != param))
        if key not in memo:
            memo[key] = Scan(lambda x: f(dataclasses.replace(inputs, **{param: x})), *domain)
        return memo[key]

    for label, change, inputs, vehicle in specs:
        f = tol_function(model, vehicle)
        try:
            tol = f(inputs)
        except ToleranceError as exc:
            raise SensitivityError(f"{label}: the {model_name(model)} model has no tolerance here: {exc}") from None
        if not 0 <= tol < math.inf:
            raise SensitivityError(f"{label}: the tolerance model gives {tol!r}: not a tolerance")
        d = inputs.as_dict()
        changed = {k: [bd[k], d[k]] for k in bd if d[k] != bd[k]} if columns else {}
        columns.append(Column(label, change, inputs, vehicle_name(vehicle), tol, changed))
        if limits:
            scans.append((scan(f, inputs, vehicle, "speed", speed_range), scan(f, inputs, vehicle, "t_cl", tcl_range)))
    rows = []
    for c in cases:
        vs = [verdict_at(c, col.tol) for col in columns]
        rows.append(CaseRow(c.name, c.truth, c.cert_threshold, c.viol_threshold, vs, [v != vs[0] for v in vs],
                            [s.sup_above(c.cert_threshold) for s, _ in scans],
                            [t.sup_above(c.cert_threshold) for _, t in scans]))
    return Comparison(model_name(model), columns, rows, source, tuple(speed_range), tuple(tcl_range))
