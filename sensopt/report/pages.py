"""A report folder from a result JSON: ``report.md``, a self-contained ``report.html`` and the
figures of :mod:`sensopt.report.figures` under ``figures/``.

    from sensopt.report.pages import write_report
    write_report(read_result("result.json"), "report/", built=build_study(load_study("highway")))

Everything is drawn from the result's records (a :class:`~sensopt.results.records.StudyResult`,
or its JSON, whose cases are read and self-checked first; the T_cl window needs the whole
result to check, the tolerance inputs it was judged with included). Two figures need more than the result: the
family strip needs the captured frames (``captures``), and the route's per-pose deviation
needs the students (``networks``, or ``built``: a :class:`sensopt.study.studies.BuiltStudy`, whose
captures are used when ``captures`` is not given); without a network the route is coloured
by the witness strength instead. The route draws each driving direction in its own panel.
Figures whose inputs are missing are skipped, and the report says which and what to pass
(``how``: the words of the Python API, or ``sensopt report``'s flags). The summary and the
figures come before the tables.
"""
from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import numpy as np

from ..core.names import printable
from ..core.storage import check_folder, write_atomic
from ..results.records import CaseRecord, ClassOutcome, StudyResult
from ..sensitivity import SensitivityError, case_bounds, tcl_window
from . import figures as F
from .tables import as_records, columns, format_classes, format_cte, format_table, summary

TITLE = "sensopt report"

# Markdown that a value from a result could carry: raw HTML and entities (< > &), links and
# images ([ ]), code spans (`) and the escape character itself
_MD_ESCAPE = re.compile(r"([\\`\[\]])")


def _md(text) -> str:
    """Text from a result as Markdown prose: shown as it is, never rendered as markup
    (control characters escaped, HTML's ``< > &`` as entities, ``\\ ` [ ]`` with a
    backslash)."""
    return html.escape(_MD_ESCAPE.sub(r"\\\1", printable(text)), quote=False)




def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(text)).strip("_") or "x"


def _cases(result) -> list:
    """The cases (CaseRecords) of a StudyResult, of its JSON, or given as a list."""
    if isinstance(result, StudyResult):
        return list(result.cases)
    return as_records(result if isinstance(result, (list, tuple)) else result.get("cases", []))


def _worst_case(cases: list) -> CaseRecord:
    return max(cases, key=lambda c: max(abs(v) for v in c.classes["triangle"].relative("certified", c.tol)))


def _exhibited_witness(k: ClassOutcome, tol: float) -> tuple:
    """(side, profile) of a class's exhibited extreme of larger magnitude."""
    el, eh = k.relative("exhibited", tol)
    side = "hi" if abs(eh) >= abs(el) else "lo"
    return side, np.asarray(getattr(k, f"witness_{side}"), dtype=np.float64)


# ------------------------------------------------------------------ tables


def tables(result) -> dict:
    """The report's text tables (of a StudyResult, its JSON or its cases): ``table1`` (with the columns the cases support), ``summary``,
    ``classes`` and (when cases have CTE records) ``cte``, as :mod:`sensopt.report.tables` formats them."""
    cases = _cases(result)
    out = {"table1": format_table(cases, columns(cases)), "summary": summary(cases),
           "classes": format_classes(cases)}
    if any(c.cte is not None and c.cte.keys for c in cases):
        out["cte"] = format_cte(cases)
    return out


# ------------------------------------------------------------------ figure inputs


def window_record(result, profile_class: str = "triangle", model: str = "linear") -> dict:
    """The T_cl window (``WindowResult.as_dict()``) of a result, at the tolerance inputs it
    was certified with (as :func:`sensopt.window` computes it); ValueError with the reason
    when it cannot be computed."""
    try:
        if not isinstance(result, StudyResult):
            result = StudyResult.from_dict(result)
        inputs = result.tolerance_inputs()
        bounds = case_bounds(result, profile_class)
        out = tcl_window(bounds, nominal_tcl=inputs.t_cl, inputs=inputs, model=model).as_dict()
        # whose expected verdict is a closed-loop truth (the others' is their nominal verdict)
        out["truth"] = {c.name: c.truth for c in bounds}
        return out
    except (SensitivityError, ValueError) as e:
        raise ValueError(f"cannot compute the T_cl window: {e}") from None


def per_pose_deviation(network, captures, case: CaseRecord, profile_class: str = "triangle") -> np.ndarray:
    """(P,) D_p(s_p) = f(x_p(s_p)) - f(x_p(0)) / tol at the class's exhibited witness s_p
    (worse side), replayed on ``network`` in float64: the per-pose terms whose road average
    is the class's exhibited value."""
    # the network's side (torch) is imported here: the report's pages import no torch
    from ..certification.witness import evaluate
    from ..family import make_family

    _, s = _exhibited_witness(case.classes[profile_class], case.tol)
    fam = make_family(captures.clear, captures.conditions[case.condition], case.condition)
    f = evaluate(network.forward, fam, np.stack([np.zeros_like(s), s], axis=1))
    return (f[:, 1] - f[:, 0]) / case.tol


def _directions(built, captures) -> list:
    """[(name, pose indices, centre line (N, 2) or None)] of the route figure: a world study's
    tour split by its directions (their centre lines drawn), else the passes the poses'
    headings show (:func:`sensopt.report.figures.split_directions`), no centre line."""
    try:
        tour = built.config.spec.tour
    except AttributeError:
        return [(name, idx, None) for name, idx in F.split_directions(captures.pose)]
    P = len(captures.pose)
    k = np.zeros(P, dtype=int) if captures.station is None else tour.split(captures.station)[0]
    out = []
    for i, (r, name) in enumerate(zip(tour.routes, tour.directions)):
        x, y, _, _ = r.centre(np.linspace(0.0, r.length, 600))
        out.append((name, np.flatnonzero(k == i), np.stack([x, y], axis=1)))
    return [d for d in out if len(d[1])]


def _network_of(model: str, built, networks):
    if networks is not None and model in networks:
        return networks[model]
    if built is not None:
        return built.network(model)
    return None


def _captures_figures(captures, live, built, networks, how, draw, skipped) -> None:
    """The family strip and the route of the cases ``live``, drawn (or skipped, with why)."""
    P = captures.P
    match = all(c.poses == P for c in live)
    worst = _worst_case(live)
    dev, dev_note = {}, ""
    if match and (built is not None or networks):
        try:
            for c in live:
                net = _network_of(c.model, built, networks)
                if net is None:
                    raise KeyError(f"no network for model {c.model}")
                v = per_pose_deviation(net, captures, c)
                dev[f"{c.model} / {c.condition} (road mean {v.mean():+.3f})"] = v
        except (ValueError, KeyError) as e:  # a student or a condition the study does not have
            dev, dev_note = {}, f" (no per-pose deviation: {e})"
    cond = worst.condition if worst.condition in captures.conditions else next(iter(captures.conditions))
    if dev:
        pose = int(np.argmax(np.abs(dev[next(k for k in dev if k.startswith(f"{worst.model} / "
                                                                     f"{worst.condition} ("))])))
    else:  # no per-pose deviation to pick the pose by
        pose = P // 3
    station = None if captures.station is None else float(captures.station[pose])
    draw("family_strip.png", f"Top: the clear frame and every condition at pose {pose} as the network sees them; "
         f"bottom: the family x(s) = clear + s ({cond} - clear) at six strengths (the case with the largest "
         f"certified triangle bound, {worst.model} / {cond}).",
         lambda p: F.family_strip(captures.clear, dict(captures.conditions), p, pose, cond, 6, station))
    if not match:
        skipped.append(("route.png", f"the cases have {sorted({c.poses for c in live})} poses, the captures "
                                     f"{P} (a strided run): the poses cannot be placed"))
        return
    if captures.pose is None:
        skipped.append(("route.png", "the captures have no poses (x, y, heading)"))
        return
    dirs = _directions(built, captures)
    xy = np.asarray(captures.pose, dtype=np.float64)[:, :2]
    apart = (f"each of the {len(dirs)} directions ({', '.join(d[0] for d in dirs)}) in its own panel"
             if len(dirs) > 1 else "one pass")
    if dev:
        caption = ("The captured poses of the route in plan (x, y in m), " + apart + ", per case coloured by the "
                   "per-pose deviation D_p(s_p) / tol of the triangle's exhibited witness (worse side) replayed on "
                   "the student: the terms whose road average (in each panel's title) is the exhibited value; "
                   "each case its own scale; a black triangle marks where a pass starts.")
        draw("route.png", caption, lambda p: F.route_directions(
            xy, dev, dirs, p, label="D_p(s_p) / tol", diverging=True,
            title="Per-pose deviation of the triangle's exhibited witness, in units of tol"))
        return
    prof = {f"{c.model} / {c.condition}": _exhibited_witness(c.classes["triangle"], c.tol)[1] for c in live}
    same = {float(v[0]) for v in prof.values() if np.all(v == v[0])}
    flat = len(same) == 1 and all(np.all(v == v[0]) for v in prof.values())
    caption = ("The captured poses of the route in plan (x, y in m), " + apart + ", per case coloured by the "
               "strength s_p of the triangle's exhibited witness (worse side)"
               + (f"; the witness strength is {next(iter(same)):g} at every pose of every case (the whole "
                  "rendered condition), so the colour says nothing more" if flat else "")
               + f". Without the network the deviation cannot be drawn ({how['network']}){dev_note}.")
    draw("route.png", caption, lambda p: F.route_directions(
        xy, prof, dirs, p, label="witness strength s_p", diverging=False,
        title="Triangle witness strength per pose" + (" (the same at every pose)" if flat else "")))


# ------------------------------------------------------------------ the report


def _md_figure(rel: str, caption: str) -> str:
    return f"![{Path(rel).stem}]({rel})\n\n*{caption}*\n"


def _data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


#: how a caller supplies what a skipped figure needs, in the words of the Python API
#: (``sensopt report`` passes its own flags: :data:`sensopt.cli.results.REPORT_HOW`)
PYTHON_HOW = {"captures": "pass captures= (the captures the result was certified on) or built=",
              "network": "pass networks= {model: Network} or built="}


def write_report(result, folder, *, captures=None, built=None, networks=None, how=None) -> Path:
    """Write ``folder/report.md``, ``folder/report.html`` (self-contained: figures embedded as
    base64 PNG data URIs, tables as ``<pre>``, no external CSS or JS) and the PNGs under
    ``folder/figures/``; returns ``folder``. ``result``: a StudyResult (or its JSON).
    ``networks``: the students by model name (else ``built``'s), for the per-pose deviation;
    ``how``: what a skipped figure's reason tells the reader to pass (default
    :data:`PYTHON_HOW`). See the module note for what each figure needs."""
    how = {**PYTHON_HOW, **(how or {})}
    folder = check_folder(folder)  # a link, or a figures/ that is one, would write outside it
    figdir = check_folder(folder / "figures")
    figdir.mkdir(parents=True, exist_ok=True)
    cases = _cases(result)
    plain = [c.to_dict() for c in cases]  # what the figures draw
    live = [c for c in cases if not c.vacuous]
    if captures is None and built is not None:
        captures = built.captures()
    drawn, skipped = [], []  # (file, caption), (figure, reason)

    def draw(name, caption, make):
        try:
            make(figdir / name)
            drawn.append((name, caption))
        except ValueError as e:
            skipped.append((name, str(e)))

    # 1. certificates
    if live:
        tol = live[0].tol
        draw("certificates.png", f"Per case and profile class: the certified interval of the road-averaged bias "
             f"(bar, in units of tol = {tol:.6f}) against the corridor [-1, 1], the replayed witnesses "
             f"(markers at the exhibited values of both sides; s* of the square in its label) and the verdicts.",
             lambda p: F.certificates(plain, p))
        if any(F.is_windowed(n) for c in live for n in c.classes):
            draw("certificates_windowed.png", "The same for the windowed classes (CLASS@windowW): the worst mean "
                 "over W consecutive poses instead of the lap mean, in units of tol.",
                 lambda p: F.certificates(plain, p, windowed=True, title="Windowed classes: certified worst mean "
                                          "over W consecutive poses (bars) and replayed witnesses, in units of tol"))
    else:
        skipped.append(("certificates.png", "every case is vacuous (clear against clear)"))

    # 2. the T_cl window
    win = {}
    try:
        win = window_record(result)
    except ValueError as e:
        skipped.append(("tcl_window.png", str(e)))
    if win:
        known, n = F.truth_count(win), len(win["horizons"])
        expected = ("the closed-loop truth (certified for a case whose laps keep the lane, violated for one "
                    "whose laps leave it)" if known == n else
                    "the nominal verdict (the result has no closed-loop laps to compare with)" if known == 0 else
                    f"the closed-loop truth for the {known} cases that have laps, the nominal verdict (*) for the others")
        draw("tcl_window.png", "Each case's lap-mean (triangle) verdict as a function of T_cl (s, log scale) under "
             "the linear tolerance model: certified up to the T_cl where tol meets the certified bound, violated "
             "beyond the one where it meets the exhibited value; hatched: the window of T_cl where every verdict "
             f"equals its expected one, at the right: {expected}; dashed: the nominal T_cl.",
             lambda p: F.tcl_window(win, p))

    # 3. the family strip and 4. the route need the captures
    if captures is None:
        reason = f"no captures given ({how['captures']})"
        skipped += [("family_strip.png", reason), ("route.png", reason)]
    elif not live:
        skipped += [("family_strip.png", "every case is vacuous"), ("route.png", "every case is vacuous")]
    else:
        _captures_figures(captures, live, built, networks, how, draw, skipped)

    # 5. the CTE traces
    def has_cte(c: CaseRecord) -> bool:
        return c.cte is not None and bool(c.cte.keys) and not c.cte.vacuous

    with_cte = [c for c in cases if has_cte(c)]
    if not with_cte:
        skipped.append(("cte_*.png", "no case has a CTE record (certify --cte STUDY, or sensopt report STUDY --cte, "
                                  "certifies the CTE of a world study's student)"))
    elif len(with_cte) < len(live):
        skipped.append(("cte_*.png", "no CTE record for " + ", ".join(c.name for c in live if not has_cte(c))))
    for c in with_cte:
        name = f"cte_{_slug(c.model)}_{_slug(c.condition)}.png"
        cte = c.cte.to_dict()
        if not F.has_traces(cte):
            skipped.append((name, f"{c.name}: the CTE record has no per-tick traces "
                                  f"(laps[].trace; written by certify_cte since the figures were added)"))
            continue
        draw(name, f"{c.model} / {c.condition}: the CTE along the lap per direction (m) against the budget "
             f"+-{c.cte.budget_m:.3f} m: the clear lap, the certified envelope (triangle, model-error "
             f"allowance included), the exhibited worst through the model and the driven witnesses.",
             lambda p, cte=cte: F.cte_trace(cte, p))

    tabs = tables(cases) if cases else {}
    doc = result.to_dict() if isinstance(result, StudyResult) else result
    md, body = _markdown(doc, tabs, drawn, skipped, win), _html(doc, tabs, drawn, skipped, win, figdir)
    write_atomic(folder / "report.md", lambda f: f.write(md.encode("utf-8")))
    write_atomic(folder / "report.html", lambda f: f.write(body.encode("utf-8")))
    return folder


def _head(result: dict) -> list:
    prov = result.get("provenance") or {}
    study = result.get("study")
    lines = []
    if result.get("what"):
        lines.append(printable(result["what"]))
    facts = []
    if study:
        facts.append(f"study {printable(study)}")
    if prov.get("created"):
        facts.append(f"created {printable(prov['created'])}")
    if result.get("tol") is not None:
        facts.append(f"tol = {result['tol']:.6f}")
    cases = result.get("cases", [])
    facts.append(f"{len(cases)} cases ({sum(1 for c in cases if c.get('vacuous'))} vacuous)")
    lines.append("; ".join(facts))
    return lines


def _window_line(win: dict) -> str:
    """The T_cl window in one sentence, true of what the result holds: agreement with the
    closed loop only where cases have one, else the verdicts staying as they are at nominal."""
    if not win:
        return ""
    known = F.truth_count(win)
    n = len(win.get("horizons", []))
    if known == n:
        what = "agrees with the closed loop"
    elif known == 0:
        what = ("stays what it is at the nominal T_cl; the result has no closed-loop laps to compare with "
                "(certify --closed-loop closedloop.json joins a world study's)")
    else:
        what = (f"agrees with the closed loop ({known} of {n} cases have one) or, without one, stays "
                "what it is at the nominal T_cl")
    if not win.get("found"):
        return (f"T_cl window: no T_cl makes every lap-mean verdict agree with its expected one "
                f"(nominal {win['nominal_tcl']:g} s).")
    where = "containing" if win.get("at_nominal") else "not containing"
    return (f"T_cl window: for T_cl in [{win['lo']:.3g}, {win['hi']:.3g}] s ({where} the nominal "
            f"{win['nominal_tcl']:g} s), every lap-mean verdict {what}.")


#: the tables, after the figures (the summary comes first, as prose)
SECTIONS = (("Table 1: the certificate per case", "table1"), ("Every profile class", "classes"),
            ("The CTE criterion (no T_cl)", "cte"))


def _markdown(result, tabs, drawn, skipped, win) -> str:
    """report.md: every text that can hold a value from the result goes through :func:`_md`
    (prose) or, for the tables, sits HTML-escaped in a ``<pre>`` block (shown as it is).
    The summary, then the figures, then the tables."""
    out = [f"# {TITLE}", ""] + [f"{_md(x)}  " for x in _head(result)] + [""]
    if "summary" in tabs:
        out += ["## Summary", "", _md(tabs["summary"]), ""]
    if win:
        out += [_md(_window_line(win)), ""]
    out += ["## Figures", ""]
    for name, caption in drawn:
        out += [_md_figure(f"figures/{name}", _md(caption))]
    if skipped:
        out += ["## Skipped figures", ""]
        out += [f"- `{name}`: {_md(why)}" for name, why in skipped]  # names: sensopt's own (slugs)
        out.append("")
    for title, key in SECTIONS:
        if key in tabs:
            out += [f"## {title}", "", "<pre>", html.escape(tabs[key], quote=False), "</pre>", ""]
    return "\n".join(out)


CSS = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
       "pre{background:#f6f6f6;padding:.8em;overflow-x:auto;font-size:12px}"
       "figure{margin:1.5em 0}img{max-width:100%}figcaption{font-size:13px;color:#444}"
       ".skip{color:#8a4b00}")


def _html(result, tabs, drawn, skipped, win, figdir: Path) -> str:
    e = html.escape
    out = ["<!DOCTYPE html>", "<html><head><meta charset=\"utf-8\">", f"<title>{e(TITLE)}</title>",
           f"<style>{CSS}</style></head><body>", f"<h1>{e(TITLE)}</h1>"]
    out += [f"<p>{e(x)}</p>" for x in _head(result)]
    if "summary" in tabs:
        out += ["<h2>Summary</h2>", f"<p>{e(tabs['summary'])}</p>"]
    if win:
        out.append(f"<p>{e(_window_line(win))}</p>")
    out.append("<h2>Figures</h2>")
    for name, caption in drawn:
        out.append(f"<figure><img alt=\"{e(name)}\" src=\"{_data_uri(figdir / name)}\">"
                   f"<figcaption>{e(caption)}</figcaption></figure>")
    if skipped:
        out.append("<h2>Skipped figures</h2><ul>")
        out += [f"<li class=\"skip\"><code>{e(name)}</code>: {e(why)}</li>" for name, why in skipped]
        out.append("</ul>")
    for title, key in SECTIONS:
        if key in tabs:
            out += [f"<h2>{e(title)}</h2>", f"<pre>{e(tabs[key])}</pre>"]
    out.append("</body></html>")
    return "\n".join(out)


__all__ = ["PYTHON_HOW", "per_pose_deviation", "tables", "window_record", "write_report"]
