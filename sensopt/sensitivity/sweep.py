"""Sweeps: tol and every case's verdict on a product grid of the tolerance inputs.

:func:`sweep` evaluates the grid (at most MAX_SWEEP_POINTS points, and within the memory
rule); :class:`SweepResult` writes and reads it as CSV (one row per point, floats exact)
and :func:`plot_sweep` draws tol and each verdict over the first two parameters
(matplotlib, imported when a figure is drawn).
"""
from __future__ import annotations

import csv
import dataclasses
import io
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..core.names import csv_text, csv_text_read, safe_text
from ..core.params import TEXT_CAP, read_input_text, require_memory
from ..core.storage import write_atomic, write_text
from ..core.verdict import CERTIFIED, INCONCLUSIVE, VIOLATED
from ..vehicle.inputs import ToleranceError, ToleranceInputs, check_range
from .cases import CaseBounds, SensitivityError, verdict_at
from .scan import check_param, model_name, tol_function, vehicle_name

INVALID = "invalid"  # the sweep's verdict at inputs the model rejects (tol undefined)


def _plain(v):
    if isinstance(v, np.generic):
        return v.item()
    return v


def _cell(v) -> str:
    """A CSV cell that reads back to the same number (repr of a float is exact); text is
    quoted where a spreadsheet would read it as a formula (csv_text)."""
    v = _plain(v)
    return repr(float(v)) if isinstance(v, numbers.Real) and not isinstance(v, bool) else csv_text(v)


@dataclass
class SweepResult:
    """tol and every case's verdict on the product grid of ``params`` (axis i = params[i]).

    ``tol``: an array of shape (len(values[0]), len(values[1]), ...), nan where the model
    rejects the inputs; ``verdicts``: case name -> array of verdict strings of that shape
    (``invalid`` where tol is undefined).
    """

    params: list
    values: list
    tol: np.ndarray
    verdicts: dict
    model: str = ""
    vehicle: str | None = None
    base_inputs: dict = field(default_factory=dict)
    thresholds: dict = field(default_factory=dict)  # case -> [m, e]: certified iff tol >= m, violated iff tol < e

    @property
    def shape(self) -> tuple:
        return tuple(len(v) for v in self.values)

    def as_dict(self) -> dict:
        return {"params": list(self.params), "values": [list(map(_plain, v)) for v in self.values],
                "tol": self.tol.tolist(), "verdicts": {k: v.tolist() for k, v in self.verdicts.items()},
                "model": self.model, "vehicle": self.vehicle, "base_inputs": dict(self.base_inputs),
                "thresholds": {k: list(v) for k, v in self.thresholds.items()}}

    def to_csv(self, path) -> Path:
        """One row per grid point: the parameters, tol and one verdict column per case."""
        f = io.StringIO(newline="")
        w = csv.writer(f)
        w.writerow([csv_text(h) for h in list(self.params) + ["tol"] + list(self.verdicts)])
        for idx in np.ndindex(*self.shape):
            w.writerow([_cell(self.values[i][j]) for i, j in enumerate(idx)]
                       + [_cell(self.tol[idx])] + [csv_text(v[idx]) for v in self.verdicts.values()])
        return write_text(path, f.getvalue())

    @classmethod
    def from_csv(cls, path, n_params: int | None = None) -> "SweepResult":
        """Read back what ``to_csv`` wrote. The parameters are the columns before ``tol``."""
        path = Path(path)
        text = read_input_text(path, "sweep table", TEXT_CAP, lambda problem: SensitivityError(f"{path}: {problem}"))
        rows = list(csv.reader(io.StringIO(text, newline="")))
        if not rows or "tol" not in rows[0]:
            raise SensitivityError(f"{path}: not a sweep table (no tol column)")
        head = [csv_text_read(h) for h in rows[0]]
        k = head.index("tol") if n_params is None else n_params
        params, names = head[:k], head[k + 1:]
        try:
            pts = [tuple(float(x) for x in r[:k]) for r in rows[1:]]
            tols = [float(r[k]) for r in rows[1:]]
        except (ValueError, IndexError) as e:
            raise SensitivityError(f"{path}: bad row ({e})") from None
        values = [list(dict.fromkeys(p[i] for p in pts)) for i in range(k)]
        shape = tuple(len(v) for v in values)
        if math.prod(shape) != len(pts):
            raise SensitivityError(f"{path}: {len(pts)} rows do not make the grid {shape}")
        tol = np.array(tols).reshape(shape)
        verdicts = {n: np.array([csv_text_read(r[k + 1 + j]) for r in rows[1:]]).reshape(shape)
                    for j, n in enumerate(names)}
        return cls(params, values, tol, verdicts)


#: the most points a sweep evaluates (each is one tolerance evaluation, about 0.25 ms for
#: the linear model: a million take minutes)
MAX_SWEEP_POINTS = 1_000_000


def require_sweep(sizes: dict, cases: int = 1) -> int:
    """The number of points of a product grid (parameter -> number of values), refused
    before anything is allocated above MAX_SWEEP_POINTS or by the memory rule (the tol
    array, a verdict per case and point, and the records written of them)."""
    n = math.prod(sizes.values()) if sizes else 0
    shape = "x".join(str(k) for k in sizes.values())
    if n > MAX_SWEEP_POINTS:
        raise SensitivityError(f"a sweep grid of {shape} = {n} points is more than the "
                               f"{MAX_SWEEP_POINTS} a sweep evaluates")
    require_memory(f"a sweep grid of {shape} points with {cases} case(s)", n * 64 * (2 + cases),
                   SensitivityError)
    return n


def sweep(cases: Sequence[CaseBounds], base_inputs: ToleranceInputs | None = None,
          grids: dict | None = None, model="linear", vehicle=None) -> SweepResult:
    """tol and each case's verdict at every point of the product of ``grids``
    (parameter name -> values), the other inputs at ``base_inputs``."""
    base = base_inputs or ToleranceInputs()
    if not grids:
        raise SensitivityError("sweep needs at least one parameter grid, e.g. {'t_cl': [1, 1.5, 2]}")
    names = [c.name for c in cases]
    sizes = {p: int(np.size(vals)) for p, vals in grids.items()}
    require_sweep(sizes, len(names))  # before a grid is copied or a point evaluated
    params, values = [], []
    for p, vals in grids.items():
        check_param(p, base)
        vals = [_plain(v) for v in np.asarray(vals, dtype=object).ravel()]
        if not vals:
            raise SensitivityError(f"the grid of {p} is empty")
        try:
            check_range(p, vals)
        except ToleranceError as exc:
            raise SensitivityError(f"the grid of {p}: {exc}") from None
        params.append(p)
        values.append(vals)
    if len(set(names)) != len(names):
        raise SensitivityError("case names must be distinct")
    clash = set(names) & (set(params) | {"tol"})
    if clash:
        raise SensitivityError(f"case name(s) {', '.join(sorted(clash))} clash with a column of the sweep")
    f = tol_function(model, vehicle)
    shape = tuple(len(v) for v in values)
    tol = np.full(shape, np.nan)
    verdicts = {n: np.full(shape, INVALID, dtype="<U12") for n in names}
    for idx in np.ndindex(*shape):
        try:
            t = f(dataclasses.replace(base, **{p: values[i][j] for i, (p, j) in enumerate(zip(params, idx))}))
        except ToleranceError:
            continue
        if math.isnan(t) or t < 0:
            continue
        tol[idx] = t
        for c in cases:
            verdicts[c.name][idx] = verdict_at(c, t)
    return SweepResult(params, values, tol, verdicts, model_name(model), vehicle_name(vehicle), base.as_dict(),
                       {c.name: [c.cert_threshold, c.viol_threshold] for c in cases})


VERDICT_CODES = {CERTIFIED: 0, INCONCLUSIVE: 1, VIOLATED: 2}
VERDICT_COLOURS = ("#2e9e4f", "#e8c547", "#d1453b")  # in VERDICT_CODES' order
#: the units of each tolerance input, for the figure's axes
UNITS = {"wheelbase": "m", "vehicle_width": "m", "lane_width": "m", "speed": "m/s", "t_cl": "s",
         "delta_max_deg": "deg"}


def _axis(param: str) -> str:
    unit = UNITS.get(param)
    return f"{param} ({unit})" if unit else param


def _matplotlib():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SensitivityError("plot_sweep needs matplotlib (pip install matplotlib); "
                               "SweepResult.to_csv writes the same numbers") from None
    return plt


def check_plot(grids: dict, path, flag: str = "--plot") -> None:
    """Refuse, before a sweep is run, a figure :func:`plot_sweep` could not draw: no grid
    parameter of at least two values, matplotlib missing, a file type it cannot write."""
    if not any(len(v) >= 2 for v in grids.values()):
        raise SensitivityError(f"{flag}: the figure needs a grid parameter with at least two values "
                               f"(the grids have {', '.join(f'{k} {len(v)}' for k, v in grids.items())})")
    plt = _matplotlib()
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    fig = plt.figure()
    try:
        kinds = fig.canvas.get_supported_filetypes()
    finally:
        plt.close(fig)
    if fmt not in kinds:
        raise SensitivityError(f"{flag} {path}: matplotlib cannot write .{fmt} files "
                               f"(use one of {', '.join('.' + k for k in sorted(kinds))})")


def _grid_axes(result: SweepResult) -> list:
    """The indices of the parameters the figure draws along: those with two values or more."""
    return [i for i, v in enumerate(result.values) if len(v) >= 2]


def _held(result: SweepResult, drawn: list) -> tuple:
    """(the index of every grid axis, the held parameters' words): an axis not drawn is held
    at its base value when it is on the grid, else at its first value."""
    sl, held = [], []
    for i, (p, vals) in enumerate(zip(result.params, result.values)):
        if i in drawn:
            sl.append(slice(None))
            continue
        b = result.base_inputs.get(p)
        j = vals.index(b) if b in vals else 0
        sl.append(j)
        held.append(f"{p} = {vals[j]:g} {UNITS.get(p, '')}".rstrip())
    return tuple(sl), held


def plot_sweep(result: SweepResult, path, cases: Sequence[str] | None = None) -> Path:
    """tol and each case's verdict over the grid parameters of two values or more.

    Over two such parameters (the first two): contours of tol and, per case, the verdict at
    every grid point (cells, no interpolation between verdicts) with the exact boundaries
    drawn as contours of tol: tol = m (solid, the edge of certified) and tol = e (dashed,
    the edge of violated). Over one: tol against it and, per case, the verdict along it with
    the same boundaries (where tol crosses m and e) marked.

    Further parameters are held at their base value when it is on the grid, else at their
    first value. Needs matplotlib (``pip install matplotlib``); without it SensitivityError.
    """
    plt = _matplotlib()
    fig = sweep_figure(result, cases)
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    try:
        write_atomic(path, lambda f: fig.savefig(f, dpi=120, format=fmt))
    except ValueError as e:  # matplotlib: a format it cannot write
        raise SensitivityError(f"{path}: cannot write a figure ({e})") from None
    finally:
        plt.close(fig)
    return path


def sweep_figure(result: SweepResult, cases: Sequence[str] | None = None):
    """The matplotlib Figure :func:`plot_sweep` writes (close it with ``plt.close``)."""
    plt = _matplotlib()
    drawn = _grid_axes(result)[:2]
    if not drawn:
        raise SensitivityError("plot_sweep needs a grid parameter with at least two values")
    names = list(cases) if cases is not None else list(result.verdicts)
    unknown = [n for n in names if n not in result.verdicts]
    if unknown:
        raise SensitivityError(f"no case {unknown[0]!r} in the sweep")
    sl, held = _held(result, drawn)
    fig = (_plot_2d if len(drawn) == 2 else _plot_1d)(plt, result, names, drawn, sl)
    if held:
        fig.suptitle("held: " + ", ".join(held), fontsize=9)
    fig.tight_layout(rect=(0, 0.08 if len(drawn) == 2 else 0.14, 1, 0.96 if held else 1))
    return fig


def _legend(fig, extra=()) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(color=VERDICT_COLOURS[i], label=v) for v, i in VERDICT_CODES.items()]
    handles += [Line2D([], [], color="k", lw=0.8, label="tol = the case's certified bound m (edge of certified)"),
                Line2D([], [], color="k", lw=0.8, ls="--", label="tol = its exhibited value e (edge of violated)")]
    fig.legend(handles=handles + list(extra), loc="lower center", ncol=3, frameon=False, fontsize=8)


def _codes(result, name, sl):
    return np.vectorize(lambda v: VERDICT_CODES.get(v, np.nan), otypes=[float])(result.verdicts[name][sl])


def _plot_2d(plt, result, names, drawn, sl):
    from matplotlib.colors import BoundaryNorm, ListedColormap, LogNorm
    from matplotlib.lines import Line2D

    (ix, iy) = drawn
    x, y = np.asarray(result.values[ix], float), np.asarray(result.values[iy], float)
    px, py = result.params[ix], result.params[iy]
    n = 1 + len(names)
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.8 * rows + 0.6), squeeze=False)
    ax = axes.flat[0]
    tol = result.tol[sl].T
    pos = tol[np.isfinite(tol) & (tol > 0)]
    if pos.size and pos.max() > 10 * pos.min():  # tol ~ 1/(v T)^2 spans decades: log levels
        levels = np.geomspace(pos.min(), pos.max(), 21)
        cs = ax.contourf(x, y, tol, levels=levels, norm=LogNorm(pos.min(), pos.max()), cmap="viridis")
    else:
        cs = ax.contourf(x, y, tol, levels=20, cmap="viridis")
    ax.contour(x, y, tol, levels=cs.levels[::4], colors="k", linewidths=0.4)
    fig.colorbar(cs, ax=ax, label="tol (steering units; thin lines: levels)", format="%.3g")
    ax.set_title(f"tol ({result.model})" if result.model else "tol", fontsize=9)
    cmap = ListedColormap(list(VERDICT_COLOURS))
    norm = BoundaryNorm([-0.5, 0.5, 1.5, 2.5], cmap.N)
    for ax, name in zip(list(axes.flat)[1:], names):
        ax.pcolormesh(x, y, np.ma.masked_invalid(_codes(result, name, sl).T), shading="nearest", cmap=cmap, norm=norm)
        m, e = result.thresholds.get(name, [None, None])
        for t, ls in ((m, "-"), (e, "--")):  # the exact boundaries: tol = m and tol = e
            if t is not None and t > 0 and np.isfinite(tol).any():
                ax.contour(x, y, tol, levels=[t], colors="k", linewidths=0.8, linestyles=ls)
        ax.set_title(safe_text(name), fontsize=9)  # a case name from a file: never drawn raw
    base = False
    for ax in list(axes.flat)[:n]:
        ax.set_xlabel(_axis(px))
        ax.set_ylabel(_axis(py))
        b = (result.base_inputs.get(px), result.base_inputs.get(py))
        if all(isinstance(v, numbers.Real) for v in b):
            ax.plot(*b, marker="+", color="w", markersize=10, mew=2)
            base = True
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    mark = [Line2D([], [], ls="none", marker="+", color="0.3", markersize=10, mew=2,
                   label="the result's own inputs")] if base else []
    _legend(fig, mark)
    return fig


def _plot_1d(plt, result, names, drawn, sl):
    (ix,) = drawn
    x = np.asarray(result.values[ix], float)
    px = result.params[ix]
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(8.0, 2.6 + 0.38 * len(names) + 1.6), sharex=True,
                                 gridspec_kw={"height_ratios": [2.6, max(0.38 * len(names), 0.8)]})
    tol = result.tol[sl]
    ax.plot(x, tol, color="#1f3fbf", marker=".", lw=1.2, label="tol")
    pos = tol[np.isfinite(tol) & (tol > 0)]
    if pos.size and pos.max() > 10 * pos.min():
        ax.set_yscale("log")
    ax.set_ylabel("tol (steering units)")
    ax.set_title(f"tol ({result.model}) and each case's verdict" if result.model else "tol and each verdict",
                 fontsize=9)
    ys = np.arange(len(names))[::-1]
    edges = np.concatenate([[x[0] - (x[1] - x[0]) / 2], (x[1:] + x[:-1]) / 2, [x[-1] + (x[-1] - x[-2]) / 2]])
    for y, name in zip(ys, names):
        codes = _codes(result, name, sl)
        for j, c in enumerate(codes):
            if np.isfinite(c):
                bx.barh(y, edges[j + 1] - edges[j], left=edges[j], height=0.6, color=VERDICT_COLOURS[int(c)],
                        gid=f"{name}:{result.verdicts[name][sl][j]}")
        m, e = result.thresholds.get(name, [None, None])
        for t, ls in ((m, "-"), (e, "--")):  # where tol crosses the case's m and e on the grid
            if t is None or t <= 0:
                continue
            for j in range(len(x) - 1):
                a, b = tol[j], tol[j + 1]
                if np.isfinite(a) and np.isfinite(b) and (a - t) * (b - t) < 0:
                    xc = x[j] + (t - a) / (b - a) * (x[j + 1] - x[j])
                    bx.plot([xc, xc], [y - 0.35, y + 0.35], color="k", lw=1.0, ls=ls)
    bx.set_yticks(ys, [safe_text(n) for n in names], fontsize=8)
    bx.set_ylim(-0.6, len(names) - 0.4)
    bx.set_xlabel(_axis(px))
    from matplotlib.lines import Line2D

    extra = [Line2D([], [], color="#1f3fbf", marker=".", lw=1.2, label="tol at each grid point")]
    b = result.base_inputs.get(px)
    if isinstance(b, numbers.Real):
        for a in (ax, bx):
            a.axvline(b, color="0.3", lw=1.0, ls=":")
        extra.append(Line2D([], [], color="0.3", lw=1.0, ls=":", label="the result's own inputs"))
    _legend(fig, extra)
    return fig
