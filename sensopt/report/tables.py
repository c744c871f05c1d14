"""The text tables of a certificate: Table 1 and its columns, every class, the CTE criterion,
and the summary paragraph, each a view of the result's typed records
(:mod:`sensopt.results.records`, :mod:`sensopt.results.sections`).

Every function takes the cases as :class:`~sensopt.results.records.CaseRecord` records (a
case's JSON is read, and self-checked, first). Numbers are in steering units (fraction of
the steering limit) unless shown over tol.
"""
from __future__ import annotations

import sys

from ..core.names import printable, safe_text
from ..core.storage import write_json  # noqa: F401 (storage's writer, kept here for callers)
from ..core.verdict import CERTIFIED, FAIL, INCONCLUSIVE, PASS, TIMEOUT, UNFINISHED, VIOLATED, WITHIN_MARGIN
from ..criterion.profile import parse_profile
from ..results.records import NOTES, CaseRecord
from ..results.sections import BETWEEN_NOTE

#: the seed paper's classes, always certified, Table 1's columns
PAPER_CLASSES = ("circle", "square", "triangle")

FEET = 0.3048
#: a lap verdict in Table 1's closed-loop column
LAP_WORDS = {PASS: "PASS", FAIL: "FAIL", UNFINISHED: "unfinished", WITHIN_MARGIN: WITHIN_MARGIN}


def as_records(cases) -> list:
    """The cases as records: a CaseRecord as it is, a case's JSON read (and self-checked)."""
    return [c if isinstance(c, CaseRecord) else CaseRecord.from_dict(c, f"case {i + 1}")
            for i, c in enumerate(cases)]


def _rel(x: float) -> str:
    return f"{x:+.3f}"


def _worst(pair) -> float:
    lo, hi = pair
    return hi if abs(hi) >= abs(lo) else lo


def _has(section) -> bool:
    return section is not None and bool(section.keys)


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
    heading to a function of the case record (e.g. closed-loop results: :func:`columns`).
    """
    cases = as_records(cases)
    extra_columns = extra_columns or {}
    head = ["model", "condition", "circle", "square exh (s*)", "square cert",
            "triangle exh", "triangle cert", "verdict"] + list(extra_columns)
    rows = []
    for c in cases:
        k, t = c.classes, c.tol
        sq = k["square"]
        verdict = c.verdict + ("\u2020" if c.vacuous else "")
        rows.append([
            safe_text(c.model), safe_text(c.condition),
            _rel(_worst(k["circle"].relative("exhibited", t))),
            f"{_rel(_worst(sq.relative('exhibited', t)))} ({sq.s_star:.3f})" if sq.s_star is not None else "",
            _rel(_worst(sq.relative("certified", t))),
            _rel(_worst(k["triangle"].relative("exhibited", t))),
            _rel(_worst(k["triangle"].relative("certified", t))),
            verdict,
        ] + [str(f(c)) for f in extra_columns.values()])
    out = _grid(head, rows)
    if any(c.vacuous for c in cases):
        out.append("\u2020 vacuous: " + NOTES["vacuous"])
    tol = cases[0].tol if cases else float("nan")
    out += [f"values: the road-averaged steering bias (the mean over the poses of f(x_p(s_p)) - f(x_p(0))) "
            f"in units of tol (tol = {tol:.6f} steering units, the fraction of the steering limit), the worse "
            "side of [min, max]; cert = the sound (certified) bound: no profile of the class goes beyond it; "
            "exh = the exhibited value: a witness profile of the class replayed on the network.",
            "classes -- " + "; ".join(f"{n}: {_class_words(n)}" for n in PAPER_CLASSES)
            + "; s* = the strength of the square's witness.",
            f"verdict (the triangle's): {CERTIFIED} = the certified bound within [-1, 1] tol; {VIOLATED} = a "
            f"witness beyond it; {INCONCLUSIVE} = neither, the gap closed; {TIMEOUT} = neither, the budget spent."]
    out += [f"{h}: {COLUMN_WORDS[h]}" for h in extra_columns if h in COLUMN_WORDS]
    return "\n".join(out)


def _class_words(name: str) -> str:
    """What a profile class holds, in words (``criterion.profile``'s own description)."""
    try:
        return parse_profile(name).describe()
    except ValueError:  # a class this sensopt does not know (a result from elsewhere)
        return "a profile class"


def format_classes(cases: list) -> str:
    """Every profile class of every case: certified U, exhibited L and the gap, in units of tol."""
    cases = as_records(cases)
    head = ["model", "condition", "class", "certified [lo, hi]", "exhibited [lo, hi]", "gap",
            "initial cert", "pieces", "verdict", "vnn-comp"]
    rows = []
    for c in cases:
        for name, k in c.classes.items():
            cl, ch = k.relative("certified", c.tol)
            el, eh = k.relative("exhibited", c.tol)
            il, ih = k.other.get("initial_certified_rel", [float("nan")] * 2)
            status = "" if set(k.status) <= {"converged"} else " (" + "/".join(map(str, k.status)) + ")"
            rows.append([safe_text(c.model), safe_text(c.condition), safe_text(name), f"[{cl:+.4f}, {ch:+.4f}]",
                         f"[{el:+.4f}, {eh:+.4f}]", f"{k.relative('gap', c.tol):.1e}",
                         _rel(_worst((il, ih))), str(k.other.get("pieces", "")), k.verdict + status,
                         k.vnncomp_status])
    out = _grid(head, rows)
    tol = cases[0].tol if cases else float("nan")
    gap = cases[0].other.get("gap_target_rel") if cases else None
    out.append(f"values: the road-averaged steering bias in units of tol (tol = {tol:.6f} steering units); "
               "certified [lo, hi] = the sound bound (no profile of the class goes beyond it); exhibited [lo, hi] = "
               "the witness profiles of each side replayed on the network; gap = certified minus exhibited, worse side"
               + (f" (target {gap:.1e})" if gap else "") + "; initial cert = the worse side "
               "on the uniform pieces, before branch and bound; pieces = all poses' pieces when the class was solved; "
               "vnn-comp = the verdict in VNN-COMP's words (unsat = no profile of the class leaves tol).")
    names = list(dict.fromkeys(n.split("@")[0] for c in cases for n in c.classes))
    windowed = any("@" in n for c in cases for n in c.classes)
    out.append("classes -- " + "; ".join(f"{safe_text(n)}: {_class_words(n)}" for n in names)
               + ("; CLASS@windowW: the class judged by its worst mean over W consecutive poses instead of "
                  "the road's mean" if windowed else "") + ".")
    return "\n".join(out)


def format_cte(cases: list) -> str:
    """The CTE criterion of every case (its ``cte`` section): per profile class the certified
    and exhibited worst |CTE| in metres, and what driving the witness gave."""
    cases = as_records(cases)
    head = ["model", "condition", "class", "certified |CTE|", "exhibited", "gap", "direction",
            "driven witness"]
    rows, notes = [], []
    for c in cases:
        k = c.cte
        if not _has(k) or not k.decided:
            continue
        for name, r in k.classes.items():
            d = r.driven
            drv = "" if not _has(d) else f"{'keeps' if d.passed else 'LEAVES'} the lane ({d.worst_cte_m:.3f} m)"
            rows.append([safe_text(c.model), safe_text(c.condition), safe_text(name),
                         f"{r.certified_worst_cte_m:.3f} m", f"{r.exhibited_worst_cte_m:.3f} m",
                         f"{r.gap_m:.3f} m", r.direction, drv])
        tick, lapw = k.validation_errors()
        nl = k.nonlinear or {}
        notes.append(f"{safe_text(c.model)}/{safe_text(c.condition)}: {k.verdict}, margin "
                     f"{k.margin_m:+.3f} m of the {k.budget_m:.3f} m budget; model vs driven bias laps: "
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
               "measured model error; exhibited = a class member's real deviations through the model; gap = "
               "certified minus exhibited; direction = the lap whose worst |CTE| it is; driven witness = that "
               "member driven round the world's lap: whether it keeps the lane, its worst |CTE|; all in metres.")
    return "\n".join(out)


# ----- the columns a case record supports beyond Table 1 ------------------------------------
def driven_column(c) -> str:
    """The driven-witness cell of a case (its ``driven`` section, :func:`sensopt.closedloop.cases.drive_witnesses`)."""
    (c,) = as_records([c])
    d = c.driven
    return "" if d is None else d.cell()


def _closed_loop(c: CaseRecord) -> str:
    # a record's verdict (a lap within the reproducibility margin is neither PASS nor FAIL);
    # a record from before verdicts were recorded: its pass/fail
    k = c.closed_loop
    if k is None:
        return ""
    return LAP_WORDS.get(k.verdict) or ("PASS" if k.passed else "FAIL")


def _closed_loop_worst(c: CaseRecord) -> str:
    # after the first second: before it, the laps' 0.15 m start offsets dominate
    k = c.closed_loop
    if k is None:
        return ""
    w = k.worst_cte_after_1s_m
    if w is None:
        return ""
    cell = f"{w:.3f} ({w / FEET:.2f} ft)"
    return cell if k.passed else f"{cell}, left the lane"


def _lap_mean_calibrated(c: CaseRecord) -> str:
    k = c.lap_mean_calibrated
    return "" if not _has(k) else f"{k.verdict} ({k.t_cl_s:.2f} s)"


def _cte_cert(c: CaseRecord) -> str:
    k = c.cte
    return "" if not _has(k) else f"{k.certified_worst_cte_m:.3f} / {k.exhibited_worst_cte_m:.3f}"


def _cte_verdict(c: CaseRecord) -> str:
    k = c.cte
    return "" if not _has(k) else k.verdict


def _cte_driven(c: CaseRecord) -> str:
    k = c.cte
    if not _has(k) or k.driven_worst_cte_m is None:
        return ""
    return f"{'leaves' if k.driven_leaves_lane else 'keeps'} ({k.driven_worst_cte_m:.3f})"


WORST_CTE = "worst |CTE| after 1 s, m"

#: what each extra column of Table 1 holds, printed under the table when it is shown
COLUMN_WORDS = {
    "closed loop": "the study's own laps of the rendered condition (s = 1) driven by the student: PASS "
                   "kept the lane (the vehicle's edge within it), FAIL left it",
    WORST_CTE: "the largest |cross-track error| of those laps after their first second (before it the laps' "
               "start offsets dominate), in metres (the seed paper's feet beside); a lap that left the lane is "
               "followed on until |CTE| passes 3 ft (0.914 m, the seed paper's stop) or the lap ends",
    "driven witnesses": "the case's witness profiles driven round the study's laps: whether they keep the lane",
    "lap mean @ T_cl*": "the triangle's verdict at the T_cl the closed-loop error model calibrates (s)",
    "CTE cert / exh (m)": "the CTE criterion: certified worst |CTE| over the lap (sound, through the closed-loop "
                          "error model, no T_cl) / the exhibited worst, in metres",
    "CTE verdict": "the CTE criterion's verdict against the lane budget",
    "witness driven (m)": "the CTE criterion's worst witness driven in the world: keeps or leaves the lane, "
                          "its worst |CTE| in metres",
}


def columns(cases: list) -> dict:
    """Table 1's extra columns that these case records support: the closed-loop laps, the
    driven witnesses, the CTE criterion (heading -> function of a case record)."""
    cases = as_records(cases)
    has = lambda key: any(_has(c.section(key)) for c in cases)  # noqa: E731
    out = {}
    if has("closed_loop"):
        out.update({"closed loop": _closed_loop, WORST_CTE: _closed_loop_worst})
    if has("driven"):
        out["driven witnesses"] = driven_column
    if has("cte"):
        out.update({"lap mean @ T_cl*": _lap_mean_calibrated, "CTE cert / exh (m)": _cte_cert,
                    "CTE verdict": _cte_verdict, "witness driven (m)": _cte_driven})
    return out


def summary(cases: list) -> str:
    """One paragraph: how many cases, how many of each verdict, the largest certified bound
    of the certified cases, the worst witness of the violated ones, and what the other
    criteria add."""
    live = [c for c in as_records(cases) if not c.vacuous]
    if not live:
        return "Every case is vacuous (clear against clear): nothing to certify."
    count = {v: sum(c.verdict == v for c in live) for v in (CERTIFIED, VIOLATED, INCONCLUSIVE, TIMEOUT)}
    words = ", ".join(f"{n} {v}" for v, n in count.items() if n)
    text = f"{len(live)} case{'s' if len(live) != 1 else ''} (the triangle class: any strength per pose, the seed paper's criterion): {words}."

    def rel(c, what):
        return _worst(c.classes["triangle"].relative(what, c.tol))

    def name(c):
        return f"{safe_text(c.model)}/{safe_text(c.condition)}"

    ok = [c for c in live if c.verdict == CERTIFIED]
    if ok:
        w = max(ok, key=lambda c: abs(rel(c, "certified")))
        text += (f" Of the certified cases, the largest certified bound is {rel(w, 'certified'):+.2f} tol "
                 f"({name(w)}): no profile of the class goes beyond it, within [-1, 1]"
                 f" (a witness the network evaluates reaches {rel(w, 'exhibited'):+.2f} tol).")
    bad = [c for c in live if c.verdict == VIOLATED]
    if bad:
        w = max(bad, key=lambda c: abs(rel(c, "exhibited")))
        text += (f" Of the violated cases, the worst is {name(w)}: a witness the network evaluates reaches "
                 f"{rel(w, 'exhibited'):+.2f} tol, outside [-1, 1], and the certified bound "
                 f"({rel(w, 'certified'):+.2f} tol) says no profile of the class goes further.")
    open_ = [c for c in live if c.verdict in (INCONCLUSIVE, TIMEOUT)]
    if open_:
        w = max(open_, key=lambda c: abs(rel(c, "certified")))
        text += (f" Undecided: {name(w)} is bounded by {rel(w, 'certified'):+.2f} tol and shown to reach "
                 f"{rel(w, 'exhibited'):+.2f} tol, neither settling [-1, 1].")
    gaps = [c.classes["triangle"].relative("gap", c.tol) for c in live]
    text += f" The gap between proved and shown is at most {max(gaps):.2g} tol."
    if any(_has(c.cte) for c in live):
        k = [c.cte for c in live if _has(c.cte)]
        n = {v: sum(x.verdict == v for x in k) for v in (CERTIFIED, VIOLATED, INCONCLUSIVE)}
        text += (" The CTE criterion (no T_cl): " + ", ".join(f"{m} {v}" for v, m in n.items() if m) + ".")
    if any(_has(c.driven) for c in live):
        text += " Witnesses of the cases not certified were driven round the study's laps (see 'driven witnesses')."
    return printable(text)


def print_tables(cases: list, classes: bool, out=None) -> None:
    """Table 1 with the columns the cases support (and the note of a failure between the
    test cases), then the class table (``classes``) or the summary, then the CTE table."""
    out = out or sys.stdout
    cases = as_records(cases)
    print(format_table(cases, columns(cases)), file=out)
    if any(_has(c.driven) and c.driven.between_test_cases for c in cases):
        print(BETWEEN_NOTE, file=out)
    print(file=out)
    print(format_classes(cases) if classes else summary(cases), file=out)
    if any(_has(c.cte) for c in cases):
        print(file=out)
        print(format_cte(cases), file=out)


__all__ = ["BETWEEN_NOTE", "FEET", "NOTES", "as_records", "columns", "driven_column", "format_classes", "format_cte",
           "format_table", "print_tables", "safe_text", "summary", "write_json"]
