"""Reports: case records as plain dicts (JSON), and the Table-1-style text table.

Every number in a case record is in steering units (fraction of the steering limit)
unless its key ends in ``_rel`` (divided by the tolerance).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from typing import TYPE_CHECKING

from ..core.names import printable, safe_text
from ..core.verdict import vnncomp_status

if TYPE_CHECKING:  # the report reads records; it needs no network (nor torch) to print them
    from ..certification.run import CaseResult

FEET = 0.3048
BETWEEN_NOTE = ("\u2021 a failure between the test cases: a driven witness leaves the lane while "
                "the rendered condition (s = 1) keeps it")

NOTES = {
    "certified": "every strength profile of the class keeps the road-averaged bias within tol (sound bound)",
    "exhibited": "the road-averaged bias of a saved witness profile, replayed on the network in float64",
    "gap": "certified minus exhibited, worse side: how far the proof is from what is shown",
    "initial_certified": "the certified bound on the initial uniform pieces, before branch and bound",
    "status": "per side (lo, hi): converged (gap reached), budget (pieces or time spent), "
              "stalled (pieces at the minimum width), not refined (branch and bound off)",
    "windowed": "classes named CLASS@windowW bound the worst mean over any W consecutive poses",
    "verdicts": "certified: bound within tol; violated: a replayed witness leaves tol; "
                "inconclusive: tol lies inside the closed gap; timeout: budget spent first",
    "vacuous": "clear against clear: the deviation is zero by construction; the certificate is true and uninformative",
}


def _f(x) -> float:
    return float(x)


def case_to_dict(case: "CaseResult") -> dict:
    tol = case.tol
    pb = case.bounds
    classes = {}
    for cls, o in case.outcomes.items():
        d = {
            "certified": [_f(o.cert_lo), _f(o.cert_hi)],
            "exhibited": [_f(o.exh_lo), _f(o.exh_hi)],
            "certified_rel": [_f(o.cert_lo / tol), _f(o.cert_hi / tol)],
            "exhibited_rel": [_f(o.exh_lo / tol), _f(o.exh_hi / tol)],
            "gap": _f(o.gap),
            "gap_rel": _f(o.gap / tol),
            "verdict": o.verdict,
            "vnncomp_status": vnncomp_status(o.verdict),
            "exact": bool(o.exact),
            "description": o.description,
            "status": list(o.status),
            "initial_certified": [_f(o.initial[0]), _f(o.initial[1])],
            "initial_certified_rel": [_f(o.initial[0] / tol), _f(o.initial[1] / tol)],
            "window": [None if w is None else list(w) for w in o.window],
            "solver": o.solver,
            "solver_status": list(o.solver_status),
            "iterations": list(o.iterations),
            "pieces": int(o.pieces),
            "seconds": _f(o.seconds),
            "witness_lo": [round(float(v), 12) for v in o.witness_lo],
            "witness_hi": [round(float(v), 12) for v in o.witness_hi],
        }
        if o.checks:
            d["cross_checks"] = o.checks
        if cls == "square":
            d["s_star"] = o.s_star()
            d["s_star_lo"], d["s_star_hi"] = float(o.witness_lo[0]), float(o.witness_hi[0])
        classes[cls] = d
    width = pb.hi - pb.lo
    return {
        "model": case.model,
        "condition": case.condition,
        "poses": int(pb.P),
        "vacuous": bool(case.vacuous),
        "verdict": case.verdict,
        "vnncomp_status": vnncomp_status(case.verdict),
        "tol": _f(tol),
        "classes": classes,
        "bounds": {
            "method": pb.method,
            "pieces": int(pb.pieces),
            "margin": _f(pb.margin),
            "piece_width_median": _f(np.median(width)),
            "piece_width_max": _f(width.max()),
            "unstable_per_layer": pb.stats.get("unstable", []),
            "backward_rows_per_layer": pb.stats.get("backward_rows", []),
            "removed_units": pb.stats.get("removed_units", 0),
            "simplify_error": _f(pb.stats.get("simplify_error", 0.0)),
            "refined_pieces": int(case.pieces.N) if case.pieces is not None else int(pb.P * pb.pieces),
            "refined_pieces_per_pose_max": int(case.pieces.counts().max()) if case.pieces is not None else int(pb.pieces),
            "refined_width_min": _f((case.pieces.b - case.pieces.a).min()) if case.pieces is not None else _f((pb.b - pb.a).min()),
        },
        "exact_restriction": case.exact,
        "gap_target": _f(case.budget.gap) if case.budget is not None else None,
        "gap_target_rel": _f(case.budget.gap / tol) if case.budget is not None else None,
        "timings": {k: _f(v) for k, v in case.timings.items()},
        "network_evaluations": int(case.evaluations),
    }


def _rel(x: float) -> str:
    return f"{x:+.3f}"


def _worst(pair) -> float:
    lo, hi = pair
    return hi if abs(hi) >= abs(lo) else lo


def _grid(head: list, rows: list) -> list:
    """The heading, a rule and the rows, columns padded to their widest cell. Every cell
    is escaped here (:func:`sensopt.core.names.printable`), whatever file its text came from,
    so no value of a result reaches the terminal as a control character."""
    rows = [[printable(v) for v in r] for r in rows]
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
    line = "  ".join(h.ljust(w) for h, w in zip(head, widths))
    return [line, "-" * len(line)] + ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in rows]


def format_table(cases: list, extra_columns: dict | None = None) -> str:
    """The seed paper's Table 1, extended: each class certified and exhibited, in units of tol.

    For each class the signed extreme of larger magnitude is shown; ``extra_columns`` maps a
    heading to a function of the case dict (e.g. closed-loop results).
    """
    extra_columns = extra_columns or {}
    head = ["model", "condition", "circle", "square exh (s*)", "square cert",
            "triangle exh", "triangle cert", "verdict"] + list(extra_columns)
    rows = []
    for c in cases:
        k = c["classes"]
        sq = k["square"]
        s_star = sq.get("s_star")
        verdict = c["verdict"] + ("\u2020" if c["vacuous"] else "")
        rows.append([
            safe_text(c["model"]), safe_text(c["condition"]),
            _rel(_worst(k["circle"]["exhibited_rel"])),
            f"{_rel(_worst(sq['exhibited_rel']))} ({s_star:.3f})" if s_star is not None else "",
            _rel(_worst(sq["certified_rel"])),
            _rel(_worst(k["triangle"]["exhibited_rel"])),
            _rel(_worst(k["triangle"]["certified_rel"])),
            verdict,
        ] + [str(f(c)) for f in extra_columns.values()])
    out = _grid(head, rows)
    if any(c["vacuous"] for c in cases):
        out.append("\u2020 vacuous: " + NOTES["vacuous"])
    tol = cases[0]["tol"] if cases else float("nan")
    out.append(
        f"values: road-averaged bias / tol (tol = {tol:.6f}); the worse side of [min, max] is shown; "
        "cert = sound bound, exh = replayed witness; verdict = triangle (any strength per pose)."
    )
    return "\n".join(out)


def format_classes(cases: list) -> str:
    """Every profile class of every case: certified U, exhibited L and the gap, in units of tol."""
    head = ["model", "condition", "class", "certified [lo, hi]", "exhibited [lo, hi]", "gap",
            "initial cert", "pieces", "verdict", "vnn-comp"]
    rows = []
    for c in cases:
        for name, k in c["classes"].items():
            cl, ch = k["certified_rel"]
            el, eh = k["exhibited_rel"]
            il, ih = k.get("initial_certified_rel", [float("nan")] * 2)
            status = "" if set(k.get("status", [])) <= {"converged"} else " (" + "/".join(map(str, k["status"])) + ")"
            rows.append([safe_text(c["model"]), safe_text(c["condition"]), safe_text(name), f"[{cl:+.4f}, {ch:+.4f}]",
                         f"[{el:+.4f}, {eh:+.4f}]", f"{k['gap_rel']:.1e}",
                         _rel(_worst((il, ih))), str(k.get("pieces", "")), k["verdict"] + status,
                         vnncomp_status(k["verdict"])])
    out = _grid(head, rows)
    tol = cases[0]["tol"] if cases else float("nan")
    gap = cases[0].get("gap_target_rel") if cases else None
    out.append(f"values / tol (tol = {tol:.6f}); gap = certified minus exhibited, worse side"
               + (f" (target {gap:.1e})" if gap else "") + "; initial cert = the worse side "
               "on the uniform pieces, before branch and bound; pieces = all poses' pieces when the class was solved; "
               "vnn-comp = the verdict in VNN-COMP's words (unsat = no profile of the class leaves tol).")
    return "\n".join(out)


def format_cte(cases: list) -> str:
    """The CTE criterion of every case (after ``world.cte.cte_cases``): per profile class the
    certified and exhibited worst |CTE| in metres, and what driving the witness gave."""
    head = ["model", "condition", "class", "certified |CTE|", "exhibited", "gap", "direction",
            "driven witness"]
    rows, notes = [], []
    for c in cases:
        k = c.get("cte")
        if not k:
            continue
        for name, r in k["classes"].items():
            d = r.get("driven")
            drv = "" if not d else f"{'keeps' if d['passed'] else 'LEAVES'} the lane ({d['worst_cte_m']:.3f} m)"
            rows.append([safe_text(c["model"]), safe_text(c["condition"]), safe_text(name),
                         f"{r['certified_worst_cte_m']:.3f} m", f"{r['exhibited_worst_cte_m']:.3f} m",
                         f"{r['gap_m']:.3f} m", r["direction"], drv])
        from ..closedloop.errormodel import lap_worst_error

        val = [lap["validation"] for lap in k["laps"] if lap.get("validation")]
        tick = max((v["worst_error_m"] for v in val), default=float("nan"))
        lapw = max((lap_worst_error(v["laps"]) for v in val), default=float("nan"))
        nl = k.get("nonlinear") or {}
        notes.append(f"{safe_text(c['model'])}/{safe_text(c['condition'])}: {k['verdict']}, margin "
                     f"{k['margin_m']:+.3f} m of the {k['budget_m']:.3f} m budget; model vs driven bias laps: "
                     f"worst {tick:.3f} m tick by tick, {lapw:.3f} m on the lap's worst |CTE|; CasADi "
                     f"nonlinear replay of the worst case differs from the linear model by "
                     f"{nl.get('worst_difference_m', float('nan')):.3f} m")
    if not rows:
        return "no CTE records"
    out = _grid(head, rows)
    out += [printable(n) for n in notes]
    out.append("CTE criterion: worst |cross-track error| over the lap (the clear lap's own CTE "
               "included, tick by tick) through the closed-loop error model, no T_cl; certified = "
               "sound deviation bounds on every tick through the validated (fitted) model plus its "
               "measured model error; exhibited = a class member's real deviations through the model.")
    return "\n".join(out)


def write_json(path, payload: dict) -> Path:
    """Write a record atomically, sealed with its digest (:mod:`sensopt.core.storage`)."""
    from ..core.storage import write_json as _write

    return _write(path, payload)


__all__ = ["NOTES", "case_to_dict", "format_classes", "format_table", "safe_text", "write_json"]


# ----- the columns a case record supports beyond Table 1 ------------------------------------
def driven_column(c: dict) -> str:
    """The driven-witness cell of a case (after :func:`sensopt.closedloop.confirm.confirm_cases`)."""
    d = c.get("driven")
    if d is None:
        return ""
    return d["summary"] + (" \u2021" if d["between_test_cases"] else "")


def _closed_loop(c):
    # a record's verdict (a lap within the reproducibility margin is neither PASS nor FAIL);
    # a record from before verdicts were recorded: its pass/fail
    k = c.get("closed_loop")
    if k is None:
        return ""
    words = {"pass": "PASS", "fail": "FAIL", "unfinished": "unfinished",
             "within reproducibility margin": "within reproducibility margin"}
    return words.get(k.get("verdict")) or ("PASS" if k["passed"] else "FAIL")


def _closed_loop_worst(c):
    # after the first second: before it, the laps' 0.15 m start offsets dominate
    k = c.get("closed_loop")
    if k is None:
        return ""
    if not k["passed"]:
        return "exceeds"
    w = k.get("worst_cte_after_1s_m")
    return "" if w is None else f"{w / FEET:.2f}"


def _lap_mean_calibrated(c):
    k = c.get("lap_mean_calibrated")
    return "" if not k else f"{k['verdict']} ({k['t_cl_s']:.2f} s)"


def _cte_cert(c):
    k = c.get("cte")
    return "" if not k else f"{k['certified_worst_cte_m']:.3f} / {k['exhibited_worst_cte_m']:.3f}"


def _cte_verdict(c):
    k = c.get("cte")
    return "" if not k else k["verdict"]


def _cte_driven(c):
    k = c.get("cte")
    if not k or k.get("driven_worst_cte_m") is None:
        return ""
    return f"{'leaves' if k['driven_leaves_lane'] else 'keeps'} ({k['driven_worst_cte_m']:.3f})"


def columns(cases: list) -> dict:
    """Table 1's extra columns that these case records support: the closed-loop laps, the
    driven witnesses, the CTE criterion (heading -> function of a case dict)."""
    has = lambda key: any(c.get(key) for c in cases)  # noqa: E731
    out = {}
    if has("closed_loop"):
        out.update({"closed loop": _closed_loop, "worst CTE after 1 s (ft)": _closed_loop_worst})
    if has("driven"):
        out["driven witnesses"] = driven_column
    if has("cte"):
        out.update({"lap mean @ T_cl*": _lap_mean_calibrated, "CTE cert / exh (m)": _cte_cert,
                    "CTE verdict": _cte_verdict, "witness driven (m)": _cte_driven})
    return out


def summary(cases: list) -> str:
    """One paragraph: how many cases, how many of each verdict, the worst certified and
    exhibited values, and what the other criteria add."""
    live = [c for c in cases if not c.get("vacuous")]
    if not live:
        return "Every case is vacuous (clear against clear): nothing to certify."
    count = {v: sum(c["verdict"] == v for c in live) for v in ("certified", "violated", "inconclusive", "timeout")}
    words = ", ".join(f"{n} {v}" for v, n in count.items() if n)
    worst = max(live, key=lambda c: abs(_worst(c["classes"]["triangle"]["certified_rel"])))
    w = worst["classes"]["triangle"]
    text = (f"{len(live)} cases (free strength per pose, the seed paper's criterion): {words}. "
            f"The largest certified road-averaged deviation is {_worst(w['certified_rel']):+.2f} tol "
            f"({safe_text(worst['model'])}/{safe_text(worst['condition'])}), against "
            f"{_worst(w['exhibited_rel']):+.2f} tol exhibited by a witness the network evaluates.")
    gaps = [c["classes"]["triangle"]["gap_rel"] for c in live]
    text += f" The gap between proved and shown is at most {max(gaps):.2g} tol."
    if any(c.get("cte") for c in live):
        k = [c["cte"] for c in live if c.get("cte")]
        n = {v: sum(x["verdict"] == v for x in k) for v in ("certified", "violated", "inconclusive")}
        text += (" The CTE criterion (no T_cl): " + ", ".join(f"{m} {v}" for v, m in n.items() if m) + ".")
    if any(c.get("driven") for c in live):
        text += " Witnesses of the cases not certified were driven round the study's laps (see 'driven witnesses')."
    return printable(text)
