"""The seed paper's figures, drawn from a run's own records (no network is evaluated here).

Every figure has a ``*_figure`` function that builds and returns a matplotlib Figure (for a
test or a notebook to inspect; close it with ``matplotlib.pyplot.close``) and a function of
the same name without the suffix that writes it as a PNG, closes it and returns the path:

* :func:`certificates`: per case, each profile class's certified interval [lo, hi] in
  units of tol as a bar against the corridor [-1, 1], with the replayed witnesses marked;
* :func:`family_strip`: the conditions at one pose as the network sees them, and the
  family x(s) = clear + s (cond - clear) of one condition;
* :func:`route`: the route in plan with the captured poses coloured by a per-pose value
  (a deviation in units of tol, or a witness strength);
* :func:`cte_trace`: the CTE criterion along the lap: the clear lap, the certified
  envelope, the exhibited worst and the driven witnesses against the budget;
* :func:`tcl_window`: each case's lap-mean verdict as a function of T_cl, with the window
  of T_cl where every verdict agrees with the closed loop.

matplotlib is imported inside the functions (Agg backend), so importing this module costs
nothing and needs neither matplotlib nor torch.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..core.errors import SensoptError
from ..core.names import printable
from ..core.storage import write_atomic
from ..core.verdict import CERTIFIED, INCONCLUSIVE, TIMEOUT, VIOLATED
from ..sim.roads import Tour

DPI = 120
VERDICT_COLOURS = {CERTIFIED: "#2e9e4f", INCONCLUSIVE: "#d9a400", VIOLATED: "#d1453b",
                   TIMEOUT: "#7f7f7f", "not certified": "#d1453b"}
BASE_MARKERS = {"circle": "o", "square": "s", "triangle": "^"}
OTHER_MARKERS = ("D", "P", "X", "*", "h", "v", "<", ">", "p", "8", "H", "d")
DRIVEN_COLOURS = {"square": "#8b2fb0", "triangle": "#0f8f8f"}  # the driven witnesses' CTE


class FigureError(SensoptError):
    """A figure that cannot be drawn here (matplotlib missing): one line saying what to install."""


def _plt():
    try:
        import matplotlib
    except ImportError:
        raise FigureError("figures need matplotlib: pip install 'sensopt[plot]' (or matplotlib)") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    """Write ``fig`` as a PNG at ``path`` (atomically), close it, return the path."""
    plt = _plt()
    path = Path(path)
    try:
        write_atomic(path, lambda f: fig.savefig(f, dpi=DPI, format="png"))
    finally:
        plt.close(fig)
    return path


def _escaped(obj):
    """A record read from a file with every string in it (keys too) escaped
    (:func:`sensopt.core.names.printable`): what a figure draws of it. A control character would
    be drawn as a missing glyph and echoed raw in matplotlib's warning."""
    if isinstance(obj, str):
        return printable(obj)
    if isinstance(obj, dict):
        return {_escaped(k): _escaped(v) for k, v in obj.items()}
    if isinstance(obj, list) or type(obj) is tuple:
        return type(obj)(_escaped(v) for v in obj)
    return obj


def _case_name(c: dict) -> str:
    return f"{c.get('model', c.get('student', '?'))} / {c.get('condition', '?')}"


def _worse(pair) -> float:
    lo, hi = pair
    return hi if abs(hi) >= abs(lo) else lo


def is_windowed(name: str) -> bool:
    return "@" in name


def class_markers(names) -> dict:
    """A marker per class name: circle o, square s, triangle ^ (also for their windowed
    variants), every other class its own; no two names of ``names`` share one."""
    out, used, k = {}, set(), 0
    for n in names:
        m = BASE_MARKERS.get(n.split("@")[0])
        if m is None or m in used:
            while OTHER_MARKERS[k % len(OTHER_MARKERS)] in used and k < 2 * len(OTHER_MARKERS):
                k += 1
            m = OTHER_MARKERS[k % len(OTHER_MARKERS)]
            k += 1
        out[n] = m
        used.add(m)
    return out


# ------------------------------------------------------------------ 1. certificates


def _chosen_classes(cases, classes, windowed: bool) -> list:
    if classes is not None:
        return list(classes)
    names = []
    for c in cases:
        for n in c["classes"]:
            if is_windowed(n) == windowed and n not in names:
                names.append(n)
    return names


def certificates_figure(cases: list, classes=None, *, windowed: bool = False, title: str | None = None):
    """The Figure of :func:`certificates`. One panel per non-vacuous case, one bar per class.

    A bar spans the class's certified interval ``certified_rel`` exactly (bar ``x`` = lo,
    ``width`` = hi - lo; end caps make a zero-width interval visible); the markers sit at both
    ends of the exhibited interval ``exhibited_rel`` (the replayed witnesses of each side).
    ``classes``: which classes (default: every class that is not windowed, or with
    ``windowed`` every windowed one). Each bar carries ``gid = "model/condition:class"``.
    """
    cases, classes = _escaped(cases), _escaped(classes)  # records from a file: every text escaped
    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    cases = [c for c in cases if not c.get("vacuous")]
    if not cases:
        raise ValueError("no case that is not vacuous: nothing to draw")
    names = _chosen_classes(cases, classes, windowed)
    markers = class_markers(names)
    rows = [[n for n in names if n in c["classes"]] for c in cases]
    heights = [max(len(r), 1) * 0.34 + 0.75 for r in rows]
    n_handles = len(names) + 4
    legend_in = 0.2 * math.ceil(n_handles / 4) + 0.25  # inches under the panels for the legend
    fig_h = sum(heights) + 0.6 + legend_in
    fig, axes = plt.subplots(len(cases), 1, figsize=(9.0, fig_h), squeeze=False,
                             gridspec_kw={"height_ratios": heights})
    for ax, c, row in zip(axes[:, 0], cases, rows):
        k = c["classes"]
        ys = np.arange(len(row))[::-1]
        lo_all, hi_all = [-1.0], [1.0]
        ax.axvspan(-1.0, 1.0, color="#2e9e4f", alpha=0.10, zorder=0)
        for x in (-1.0, 1.0):
            ax.axvline(x, color="#2e9e4f", lw=1.0, ls="--", zorder=1)
        ax.axvline(0.0, color="0.6", lw=0.6, zorder=1)
        for y, n in zip(ys, row):
            r = k[n]
            lo, hi = (float(v) for v in r["certified_rel"])
            el, eh = (float(v) for v in r["exhibited_rel"])
            col = VERDICT_COLOURS.get(r.get("verdict"), "0.5")
            ax.barh(y, hi - lo, left=lo, height=0.5, color=col, alpha=0.45, edgecolor=col,
                    zorder=2, gid=f"{c['model']}/{c['condition']}:{n}")
            ax.plot([lo, hi], [y, y], ls="none", marker="|", ms=13, mew=1.6, color=col, zorder=3)
            ax.plot([el, eh], [y, y], ls="none", marker=markers[n], ms=7, mfc="k", mec="k", zorder=4)
            lo_all += [lo, el]
            hi_all += [hi, eh]
            ax.text(1.01, y, r.get("verdict", ""), transform=ax.get_yaxis_transform(), va="center",
                    fontsize=8, color=col)
        span = max(hi_all) - min(lo_all)
        ax.set_xlim(min(lo_all) - 0.08 * span, max(hi_all) + 0.08 * span)
        ax.set_ylim(-0.7, len(row) - 0.3)
        ax.set_yticks(ys, [f"{n} (s* = {k[n]['s_star']:.3f})" if k[n].get("s_star") is not None else n
                           for n in row], fontsize=8.5)
        verdict = c.get("verdict", "")
        ax.set_title(f"{_case_name(c)}: {verdict}", fontsize=10, loc="left",
                     color=VERDICT_COLOURS.get(verdict, "k"))
        ax.tick_params(axis="x", labelsize=8)
    what = "worst mean steering bias over W consecutive poses" if windowed else "road-averaged steering bias"
    axes[-1, 0].set_xlabel(f"{what} / tol   (corridor [-1, 1] shaded)")
    handles = [Line2D([], [], ls="none", marker=markers[n], color="k", label=f"{n} witness") for n in names]
    handles += [Patch(color=VERDICT_COLOURS[v], alpha=0.45, label=f"certified [lo, hi]: {v}")
                for v in (CERTIFIED, INCONCLUSIVE, VIOLATED)]
    handles.append(Patch(facecolor="#2e9e4f", alpha=0.25, edgecolor="#2e9e4f", ls="--",
                         label="the corridor [-1, 1] (within tol)"))
    tol = cases[0].get("tol")
    fig.suptitle(title or ("Certified interval (bars) and replayed witnesses (markers) per profile class"
                           + (f", in units of tol = {tol:.6f}" if tol else "")), fontsize=11)
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, legend_in / fig_h, 0.93, 1 - 0.45 / fig_h))
    return fig


def certificates(cases: list, path, classes=None, *, windowed: bool = False, title: str | None = None) -> Path:
    """Per non-vacuous case (a panel each, titled with its verdict), every profile class's
    certified interval [lo, hi] / tol as a horizontal bar coloured by the class's verdict,
    against the corridor [-1, 1] (shaded); markers at the exhibited values of both sides
    (circle o at s = 1, square s, its s* in the row's label, triangle ^, each constrained
    class its own marker); the class's verdict at the right."""
    return _save(certificates_figure(cases, classes, windowed=windowed, title=title), path)


# ------------------------------------------------------------------ 2. the family strip


def _frame(a, pose_index):
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 4:
        a = a[pose_index]
    if a.ndim != 3:
        raise ValueError(f"a frame must be (C, H, W) or a stack (P, C, H, W), got shape {a.shape}")
    return a


def _show(ax, frame):
    img = np.clip(np.transpose(frame, (1, 2, 0)), 0.0, 1.0)
    if img.shape[2] == 1:
        ax.imshow(img[:, :, 0], cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    else:
        ax.imshow(img, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])


def family_strip_figure(clear, conds: dict, pose_index: int, condition: str, steps: int = 6,
                        station: float | None = None):
    """The Figure of :func:`family_strip`."""
    conds, condition = {printable(k): v for k, v in conds.items()}, printable(condition)
    plt = _plt()
    if condition not in conds:
        raise ValueError(f"no condition {condition!r} (have: {', '.join(conds)})")
    if steps < 2:
        raise ValueError("steps must be at least 2")
    c0 = _frame(clear, pose_index)
    frames = {"clear": c0} | {n: _frame(v, pose_index) for n, v in conds.items() if n != "clear"}
    cols = max(len(frames), steps)
    h, w = c0.shape[1:]
    cell = 2.3
    fig, axes = plt.subplots(2, cols, figsize=(cell * cols, 2 * cell * h / w + 1.3), squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    for ax, (n, f) in zip(axes[0], frames.items()):
        ax.set_axis_on()
        _show(ax, f)
        ax.set_title(n, fontsize=9)
    cond = frames[condition]
    for ax, s in zip(axes[1], np.linspace(0.0, 1.0, steps)):
        ax.set_axis_on()
        _show(ax, c0 + s * (cond - c0))
        ax.set_title(f"s = {s:.2f}", fontsize=9)
    where = f"pose {pose_index}" + (f" (station {station:.1f} m)" if station is not None else "")
    fig.suptitle(f"Top: the conditions at {where} as the network sees them ({w}x{h} px).  "
                 f"Bottom: the family x(s) = clear + s ({condition} - clear)", fontsize=9.5)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return fig


def family_strip(clear, conds: dict, path, pose_index: int, condition: str, steps: int = 6,
                 station: float | None = None) -> Path:
    """Top row: the clear frame and every condition at pose ``pose_index`` as the network
    sees them (frames (C, H, W) in [0, 1], or stacks (P, C, H, W) indexed by the pose);
    bottom row: x(s) = clear + s (cond - clear) of ``condition`` for ``steps`` strengths
    s in linspace(0, 1, steps)."""
    return _save(family_strip_figure(clear, conds, pose_index, condition, steps, station), path)


# ------------------------------------------------------------------ 3. the route


def route_xy(stations, route_name: str, directions=("forward",)) -> np.ndarray:
    """(P, 2) plan positions of tour stations on the centre line of ``route_name`` driven in
    ``directions`` (``sensopt.sim.roads.Tour``: forward in [0, L), reverse in [L, 2L))."""
    tour = Tour.of(route_name, directions)
    k, s = tour.split(stations)
    out = np.empty((len(s), 2))
    for i, r in enumerate(tour.routes):
        m = k == i
        x, y, _, _ = r.centre(s[m])
        out[m, 0], out[m, 1] = x, y
    return out


def route_figure(xy, values, tol: float | None = None, *, label: str | None = None,
                 title: str | None = None, line_xy=None, panels: dict | None = None,
                 diverging: bool | None = None, line_labels=None):
    """The Figure of :func:`route`. ``values`` (P,) or, with ``panels``, ignored: ``panels``
    maps a panel title to its (P,) values (one panel each, each its own colour scale)."""
    panels = None if panels is None else {printable(k): v for k, v in panels.items()}  # case names
    plt = _plt()
    xy = np.asarray(xy, dtype=np.float64)
    panels = panels if panels is not None else {"": values}
    n = len(panels)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    span = np.ptp(xy, axis=0)
    aspect = span[1] / max(span[0], 1e-9)
    pw = 4.6
    fig, axes = plt.subplots(rows, cols, figsize=(pw * cols, rows * ((pw - 1.6) * min(max(aspect, 0.4), 2.0) + 0.9)
                                                  + 0.5), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    unit = label or ("deviation / tol" if tol else "value")
    for ax, (name, v) in zip(axes.flat, panels.items()):
        v = np.asarray(v, dtype=np.float64)
        if v.shape != (xy.shape[0],):
            raise ValueError(f"{name or 'values'}: {v.shape} values for {xy.shape[0]} poses")
        c = v / tol if tol else v
        if line_xy is not None:
            for i, seg in enumerate(line_xy):
                seg = np.asarray(seg)
                ax.plot(seg[:, 0], seg[:, 1], color="0.75", lw=3.0, zorder=1)
                if line_labels is not None and i < len(line_labels):
                    ax.text(*seg.mean(axis=0), line_labels[i], ha="center", va="center", fontsize=8, color="0.35")
        finite = c[np.isfinite(c)]
        signed = diverging if diverging is not None else bool(tol or (finite.size and finite.min() < 0))
        if signed:  # a diverging scale centred at 0, symmetric in the largest |value|
            m = float(np.max(np.abs(finite))) if finite.size else 1.0
            m = m if m > 0 else 1.0
            kw = {"cmap": "RdBu_r", "vmin": -m, "vmax": m}
        else:
            kw = {"cmap": "viridis", "vmin": float(finite.min()) if finite.size else 0.0,
                  "vmax": float(finite.max()) if finite.size else 1.0}
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=c, s=22, edgecolors="k", linewidths=0.3, zorder=2, **kw)
        cb = fig.colorbar(sc, ax=ax, shrink=0.85)
        cb.set_label(unit, fontsize=8)
        cb.ax.tick_params(labelsize=7)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        if name:
            ax.set_title(name, fontsize=9)
    fig.suptitle(title or f"Captured poses coloured by {unit}", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return fig


def route(xy, worst_dev, path, tol: float | None = None, *, label: str | None = None,
          title: str | None = None, line_xy=None, panels: dict | None = None,
          diverging: bool | None = None, line_labels=None) -> Path:
    """The route in plan (x, y in m) with the captured poses ``xy`` (P, 2) coloured by
    ``worst_dev`` (P,), divided by ``tol`` when it is given (a diverging scale centred at 0,
    symmetric in the largest |value|). What the colour is comes from the caller: ``label``
    names it on the colourbar (default "deviation / tol"); ``sensopt.report.pages`` passes the
    per-pose deviation D_p(s_p) of the triangle's exhibited witness (whose road average is
    the exhibited value), or the witness strength s_p when no network is at hand.
    ``line_xy``: polylines (N, 2) of the centre line drawn under the poses, ``line_labels``
    their names (written at their middle); ``panels``: a dict title -> (P,) values, one
    panel each; ``diverging``: force the diverging (signed) or the sequential scale."""
    return _save(route_figure(xy, worst_dev, tol, label=label, title=title, line_xy=line_xy, panels=panels,
                              diverging=diverging, line_labels=line_labels), path)


def split_directions(pose) -> list:
    """The captured poses (P, 3: x, y, heading) cut into the passes they were driven in,
    without a study to say so: a new pass starts where the heading turns by more than a
    right angle from one pose to the next (the road driven back the other way), or where
    the poses come back to the pass's first one (a loop closed: the next loop, another
    direction of it, starts there). [(name, indices)], one ``("", all)`` for one pass."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.ndim != 2 or pose.shape[1] < 3 or len(pose) < 2:
        return [("", np.arange(len(pose)))]
    steps = np.hypot(*np.diff(pose[:, :2], axis=0).T)
    step = float(np.median(steps)) if steps.size else 0.0
    turn = np.abs((np.diff(pose[:, 2]) + np.pi) % (2 * np.pi) - np.pi)
    cuts, first, travelled = [], 0, 0.0

    def gap(i):  # from pose i to the pass's first pose
        return float(np.hypot(*(pose[i, :2] - pose[first, :2])))

    for i in range(1, len(pose)):
        travelled += steps[i - 1]
        # back where the pass began: the nearest pose to its start, with poses after it
        back = (step > 0 and travelled > 3 * step and i + 1 < len(pose) and gap(i) < 0.5 * step
                and gap(i) <= gap(i + 1))
        if turn[i - 1] > np.pi / 2 or back:
            cuts.append(i)
            first, travelled = i, 0.0
    parts = np.split(np.arange(len(pose)), cuts)
    return [("", parts[0])] if len(parts) == 1 else [(f"pass {i + 1}", p) for i, p in enumerate(parts)]


def _constant(v) -> float | None:
    finite = v[np.isfinite(v)]
    return float(finite[0]) if finite.size and np.all(finite == finite[0]) else None


def route_directions_figure(xy, panels: dict, directions: list, *, label: str, title: str,
                            diverging: bool):
    """The Figure of :func:`route_directions`. ``panels``: case title -> (P,) values;
    ``directions``: [(name, pose indices, centre-line polyline (N, 2) or None)], one panel
    per case and direction, each direction drawn on its own; a case's panels share its
    colour scale (one colourbar), a scale centred at 0 when ``diverging``."""
    panels = {printable(k): np.asarray(v, dtype=np.float64) for k, v in panels.items()}
    plt = _plt()
    from matplotlib.lines import Line2D

    xy = np.asarray(xy, dtype=np.float64)
    nd = max(len(directions), 1)
    per_row = max(1, 4 // nd)  # cases side by side, each its directions' panels
    n = len(panels)
    rows = math.ceil(n / per_row)
    cols = nd * min(n, per_row)
    span = np.ptp(xy, axis=0)
    aspect = min(max(span[1] / max(span[0], 1e-9), 0.4), 2.0)
    pw = 3.6
    fig, axes = plt.subplots(rows, cols, figsize=(pw * cols + 1.0, rows * (0.72 * pw * aspect + 1.0) + 0.8), squeeze=False,
                             layout="constrained")
    for ax in axes.flat:
        ax.set_visible(False)
    for i, (name, v) in enumerate(panels.items()):
        if v.shape != (xy.shape[0],):
            raise ValueError(f"{name}: {v.shape} values for {xy.shape[0]} poses")
        r, c0 = divmod(i, per_row)
        mine = [axes[r, c0 * nd + j] for j in range(nd)]
        finite = v[np.isfinite(v)]
        if diverging:
            m = float(np.max(np.abs(finite))) if finite.size else 1.0
            kw = {"cmap": "RdBu_r", "vmin": -(m or 1.0), "vmax": m or 1.0}
        else:
            lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
            kw = {"cmap": "viridis", "vmin": lo - 0.5 if lo == hi else lo, "vmax": hi + 0.5 if lo == hi else hi}
        sc = None
        for ax, (dname, idx, line) in zip(mine, directions):
            ax.set_visible(True)
            if line is not None:
                ax.plot(line[:, 0], line[:, 1], color="0.75", lw=3.0, zorder=1)
            sc = ax.scatter(xy[idx, 0], xy[idx, 1], c=v[idx], s=22, edgecolors="k", linewidths=0.3, zorder=2, **kw)
            if len(idx) > 0:  # where the pass starts
                ax.plot(*xy[idx[0]], marker=">", ms=9, color="k", zorder=3)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("x (m)", fontsize=8)
            ax.set_ylabel("y (m)", fontsize=8)
            ax.tick_params(labelsize=7)
            const = _constant(v[idx])
            ax.set_title(f"{name}" + (f"\n{dname}" if dname else "")
                         + (f"\n{label} = {const:g} at every pose" if const is not None else ""), fontsize=8)
        cb = fig.colorbar(sc, ax=mine, shrink=0.85)
        cb.set_label(label, fontsize=8)
        cb.ax.tick_params(labelsize=7)
    handles = [Line2D([], [], ls="none", marker="o", mfc="0.6", mec="k", label=f"captured pose, coloured by {label}"),
               Line2D([], [], ls="none", marker=">", color="k", label="the pass's first pose")]
    if any(line is not None for _, _, line in directions):
        handles.append(Line2D([], [], color="0.75", lw=3.0, label="the route's centre line"))
    try:  # under the panels, room made by the layout (matplotlib 3.7 and later)
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False)
    except ValueError:
        fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    return fig


def route_directions(xy, panels: dict, directions: list, path, *, label: str, title: str,
                     diverging: bool) -> Path:
    """The route in plan (x, y in m), one panel per case and driving direction (the
    directions of a loop lie on one road: drawn apart, never on one another), the captured
    poses coloured by a per-pose value of the case (``label`` names it); a panel whose value
    is the same at every pose says so in its title."""
    return _save(route_directions_figure(xy, panels, directions, label=label, title=title,
                                         diverging=diverging), path)


# ------------------------------------------------------------------ 4. the CTE trace


def _unwrapped(station) -> np.ndarray:
    """Stations along a lap, made increasing where the lap's end wraps past 0."""
    st = np.asarray(station, dtype=np.float64).copy()
    d = np.diff(st)
    if d.size and (d < 0).any():
        period = st.max() + np.median(d[d > 0]) if (d > 0).any() else st.max()
        jumps = np.concatenate([[0.0], np.cumsum(np.where(d < -0.5 * period, period, 0.0))])
        st = st + jumps
    return st


def has_traces(cte: dict | None) -> bool:
    return bool(cte) and not cte.get("vacuous") and all("trace" in lap for lap in cte.get("laps", [])) \
        and bool(cte.get("laps"))


def cte_trace_figure(cte: dict, title: str | None = None):
    """The Figure of :func:`cte_trace`."""
    cte = _escaped(cte)
    plt = _plt()
    if not has_traces(cte):
        raise ValueError("the CTE record has no per-tick traces (laps[].trace)")
    laps = cte["laps"]
    budget = float(cte["budget_m"])
    fig, axes = plt.subplots(len(laps), 1, figsize=(10.0, 3.1 * len(laps) + 0.9), squeeze=False)
    for ax, lap in zip(axes[:, 0], laps):
        t = lap["trace"]
        st = _unwrapped(t["station_m"])
        hi, lo = np.asarray(t["certified_hi_m"]), np.asarray(t["certified_lo_m"])
        ax.axhspan(-budget, budget, color="#2e9e4f", alpha=0.07, zorder=0, label="within the budget (shaded)")
        for b in (-budget, budget):
            ax.axhline(b, color="#d1453b", lw=1.0, ls="--", zorder=1,
                       label=f"budget \u00b1{budget:.3f} m" if b > 0 else None)
        ax.fill_between(st, lo, hi, color="#6a8fc8", alpha=0.35, lw=0, zorder=2,
                        label="certified CTE envelope (triangle: it bounds every class)")
        ax.plot(st, t["clear_cte_m"], color="k", lw=1.0, zorder=4, label="clear lap")
        ax.plot(st, t["exhibited_m"], color="#e07b00", lw=1.0, zorder=4,
                label=f"exhibited ({t.get('exhibited_class', 'triangle')} witness, modelled)")
        for name, trace in t.get("driven_cte_m", {}).items():
            col = DRIVEN_COLOURS.get(name, "#555555")
            n = min(len(trace), len(st))
            ax.plot(st[:n], trace[:n], color=col, lw=1.0, ls="-.", zorder=5, label=f"driven {name} witness")
        ax.set_xlim(st[0], st[-1])
        ext = max(budget, float(np.nanmax(np.abs(np.concatenate([hi, lo]))))) * 1.12
        ax.set_ylim(-ext, ext)
        ax.set_ylabel("CTE (m, left +)", fontsize=8.5)
        ax.tick_params(labelsize=8)
        worst_c = max(float(hi.max()), float(-lo.min()))
        ax.set_title(f"{lap['direction']}: certified worst |CTE| {worst_c:.3f} m, "
                     f"budget {budget:.3f} m (dashed)", fontsize=9, loc="left")
    axes[-1, 0].set_xlabel("station along the lap (m); driven laps drawn at the nominal lap's station of the same tick",
                           fontsize=8.5)
    seen = {}
    for ax in axes[:, 0]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    fig.legend(list(seen.values()), list(seen), loc="lower center", ncol=3, fontsize=8, frameon=False)
    who = f"{cte.get('student', cte.get('model', '?'))} / {cte.get('condition', '?')}"
    fig.suptitle(title or f"CTE criterion along the lap, {who}: {cte.get('verdict', '')} "
                 f"(certified {cte['certified_worst_cte_m']:.3f} m, exhibited {cte['exhibited_worst_cte_m']:.3f} m)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.07 if len(laps) > 1 else 0.11, 1, 0.95))
    return fig


def cte_trace(cte: dict, path, title: str | None = None) -> Path:
    """The cross-track error along the lap (station in m on x, CTE in m on y), one panel per
    direction of a CTE record (``sensopt.closedloop.cte.certify_cte``, ``laps[].trace``): the
    budget +-budget_m (dashed), the clear lap's CTE, the certified envelope per tick (the
    triangle's lower and upper bound, the model-error allowance included, which bounds every
    class), the exhibited worst (the triangle's witness through the model) and every driven
    witness's CTE per tick."""
    return _save(cte_trace_figure(cte, title), path)


# ------------------------------------------------------------------ 5. the T_cl window


def _verdict_segments(h: dict, t_min: float, t_max: float) -> list:
    """[(t0, t1, verdict)] of one case's horizons (FlipHorizons.as_dict) over [t_min, t_max]."""
    tc, tv = h.get("t_cert"), h.get("t_viol")
    c_end = t_min if tc is None else min(max(tc, t_min), t_max)  # certified on [t_min, c_end]
    v_start = t_max if tv is None else min(max(tv, t_min), t_max)  # violated on [v_start, t_max]
    v_start = max(v_start, c_end)
    out = []
    if c_end > t_min:
        out.append((t_min, c_end, CERTIFIED))
    if v_start > c_end:
        out.append((c_end, v_start, INCONCLUSIVE))
    if t_max > v_start:
        out.append((v_start, t_max, VIOLATED))
    return out


def _view(window: dict) -> tuple:
    lo_d, hi_d = window.get("domain", (1e-3, 60.0))
    pts = [window["nominal_tcl"]]
    for h in window["horizons"]:
        pts += [t for t in (h.get("t_cert"), h.get("t_viol")) if t is not None and 0 < t < math.inf]
    pts += [t for t in (window.get("lo"), window.get("hi")) if t is not None and 0 < t < math.inf]
    a, b = max(min(pts) / 2.0, lo_d), min(max(pts) * 2.0, hi_d)
    return a, b


def truth_count(window: dict) -> int:
    """How many of a window's cases have a closed-loop truth (``window["truth"]``, which
    :func:`sensopt.report.pages.window_record` adds; a window without it: none known)."""
    return sum(v is not None for v in (window.get("truth") or {}).values())


def tcl_window_figure(window: dict, title: str | None = None):
    """The Figure of :func:`tcl_window`."""
    window = _escaped(window)
    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    hs = window["horizons"]
    a, b = _view(window)
    fig, ax = plt.subplots(figsize=(9.0, 0.42 * len(hs) + 2.9))
    ys = np.arange(len(hs))[::-1]
    for y, h in zip(ys, hs):
        for t0, t1, v in _verdict_segments(h, a, b):
            ax.barh(y, t1 - t0, left=t0, height=0.6, color=VERDICT_COLOURS[v], alpha=0.85, gid=f"{h['name']}:{v}")
        exp = window.get("expected", {}).get(h["name"], "")
        known = (window.get("truth") or {}).get(h["name"]) is not None
        ax.text(1.01, y, f"{exp}{'' if known else ' *'}", transform=ax.get_yaxis_transform(), va="center",
                fontsize=8)
    known = truth_count(window)
    ax.text(1.01, len(hs) - 0.35, "expected", transform=ax.get_yaxis_transform(), va="bottom", fontsize=8,
            fontweight="bold")
    if window.get("found"):
        lo = window["lo"] if window["lo"] and window["lo"] > 0 else a
        hi = min(window["hi"], b)
        ax.axvspan(lo, hi, facecolor="none", edgecolor="k", hatch="//", lw=0.0, alpha=0.35, zorder=3)
        ax.axvline(lo, color="k", lw=1.2, zorder=4)
        ax.axvline(hi, color="k", lw=1.2, zorder=4)
        wtxt = f"window [{window['lo']:.3g}, {window['hi']:.3g}] s"
    else:
        wtxt = "no window: no T_cl makes every verdict agree"
    t0 = window["nominal_tcl"]
    ax.axvline(t0, color="#1f3fbf", lw=1.6, ls="--", zorder=5)
    ax.text(t0, len(hs) - 0.35, f" T_cl = {t0:g} s", color="#1f3fbf", fontsize=8, va="bottom")
    ax.set_xscale("log")
    ax.set_xlim(a, b)
    ax.set_ylim(-0.6, len(hs) + 0.2)
    ax.set_yticks(ys, [h["name"] for h in hs], fontsize=8.5)
    ax.set_xlabel("T_cl (s, log scale); tol falls as T_cl grows", fontsize=9)
    ax.tick_params(axis="x", labelsize=8)
    handles = [Patch(color=VERDICT_COLOURS[v], label=f"{v} at that T_cl") for v in (CERTIFIED, INCONCLUSIVE, VIOLATED)]
    handles.append(Patch(facecolor="none", edgecolor="k", hatch="//",
                         label="window: every verdict equals its expected one (solid lines: its ends)"))
    handles.append(Line2D([], [], color="#1f3fbf", lw=1.6, ls="--", label=f"nominal T_cl = {t0:g} s"))
    n = len(hs)
    expected = ("expected (right) = the closed-loop truth: certified for a case whose laps keep the lane, "
                "violated for one whose laps leave it" if known == n else
                "expected * (right) = the nominal verdict: the result has no closed-loop laps to compare with"
                if known == 0 else "expected (right) = the closed-loop truth; * = no laps recorded: the nominal verdict")
    ax.legend(handles=handles[:3] + handles[4:] + handles[3:4], loc="upper left",
              bbox_to_anchor=(0.0, -0.16 if n > 3 else -0.3), ncol=2, fontsize=8, frameon=False)
    fig.text(0.02, 0.015, expected, fontsize=8, ha="left", va="bottom")
    model = window.get("model") or ""
    ax.set_title(title or ("Lap-mean (triangle) verdict of each case against T_cl"
                           + (f" ({model} tolerance)" if model else "") + f"; {wtxt}"), fontsize=9.5)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return fig


def tcl_window(window: dict, path, title: str | None = None) -> Path:
    """Each case's verdict as a function of T_cl (``sensopt.sensitivity.tcl_window(...)
    .as_dict()``): certified for T_cl up to its ``t_cert``, violated beyond its ``t_viol``,
    inconclusive between, on a log T_cl axis; the window where every verdict agrees with
    the expected one (hatched, its ends drawn) and the nominal T_cl (dashed)."""
    return _save(tcl_window_figure(window, title), path)


__all__ = ["certificates", "certificates_figure", "class_markers", "cte_trace", "cte_trace_figure",
           "family_strip", "family_strip_figure", "has_traces", "route", "route_directions",
           "route_directions_figure", "route_figure", "route_xy", "split_directions", "truth_count",
           "tcl_window", "tcl_window_figure"]
