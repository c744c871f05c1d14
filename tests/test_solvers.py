"""solvers/: one bank of LPs and MILPs with hand-derived optima, run on every installed back end.

Each case records its status and optimum; a MILP also records its LP relaxation, which
the LP-only back ends solve instead (``relax=True``). Then the errors on bad input, and the
dual-bound semantics a certificate relies on.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import pytest

import sensopt.solvers as solvers
from sensopt.solvers import Problem, SolverError, coo, solve

INF = math.inf


@dataclass(frozen=True)
class Case:
    name: str
    problem: Problem
    status: str
    objective: Optional[float] = None
    x: Optional[tuple] = None              # only where the optimum is unique
    lp_status: Optional[str] = None        # MILPs: the LP relaxation
    lp_objective: Optional[float] = None
    lp_x: Optional[tuple] = None


def P(c, A_ub=None, b_ub=None, A_eq=None, b_eq=None, **kw):
    return Problem(c=np.array(c, float),
                   A_ub=None if A_ub is None else coo(A_ub), b_ub=b_ub,
                   A_eq=None if A_eq is None else coo(A_eq), b_eq=b_eq, **kw)


NONNEG2, NONNEG3, NONNEG4 = np.zeros(2), np.zeros(3), np.zeros(4)

BANK = [
    # Wyndor Glass (Hillier & Lieberman): vertices (0,0) (4,0) (4,3) (2,6) (0,6); 3x+5y best at (2,6).
    Case("lp_wyndor_max", P([3, 5], [[1, 0], [0, 2], [3, 2]], [4, 12, 18], lb=NONNEG2),
         "optimal", 36.0, (2, 6)),
    # x+y>=4, x+3y>=6: vertices (6,0) 12, (3,1) 9, (0,4) 12; (2,3) lies strictly between the normals.
    Case("lp_diet_min", P([2, 3], [[-1, -1], [-1, -3]], [-4, -6], lb=NONNEG2, sense="min"),
         "optimal", 9.0, (3, 1)),
    # x2 = x1-2, x3 = 12-2x1, objective 32-3x1 with 2 <= x1 <= 5: x1 = 5.
    Case("lp_equality_min", P([1, 2, 3], A_eq=[[1, 1, 1], [1, -1, 0]], b_eq=[10, 2],
                              lb=NONNEG3, ub=[5, INF, INF], sense="min"),
         "optimal", 17.0, (5, 3, 2)),
    # free x, y: y <= x+1, y <= 5-x meet at (2,3).
    Case("lp_free_max", P([0, 1], [[-1, 1], [1, 1]], [1, 5]), "optimal", 3.0, (2, 3)),
    # mixed infinite bounds: x in [-3,2], y in (-inf,4], x+y >= -5; the optimum -5 is a face.
    Case("lp_negative_bounds_min", P([1, 1], [[-1, -1]], [5], lb=[-3, -INF], ub=[2, 4],
                                     sense="min"), "optimal", -5.0),
    # offset: 2x+y with x+y<=4, x<=3 -> (3,1) = 7, plus 10.
    Case("lp_offset_max", P([2, 1], [[1, 1], [1, 0]], [4, 3], lb=NONNEG2, offset=10.0),
         "optimal", 17.0, (3, 1)),
    # no constraint rows at all, just bounds.
    Case("lp_bounds_only_min", P([1, -2], lb=[-1, -INF], ub=[INF, 3], sense="min", offset=-1.0),
         "optimal", -8.0, (-1, 3)),
    # repeated COO entries are summed: 1+1 (and an explicit 0) make 2x <= 6.
    Case("lp_coo_duplicates_max",
         Problem(c=np.array([1.0]), A_ub=([0, 0, 0], [0, 0, 0], [1.0, 1.0, 0.0]), b_ub=[6],
                 lb=[0.0]), "optimal", 3.0, (3,)),
    Case("lp_infeasible", P([1, 1], [[1, 1], [-1, -1]], [1, -3], lb=NONNEG2), "infeasible"),
    Case("lp_infeasible_equality_min", P([1, 1], A_eq=[[1, 1]], b_eq=[5], lb=NONNEG2,
                                         ub=[2, 2], sense="min"), "infeasible"),
    Case("lp_unbounded_max", P([1, 1], [[1, -1]], [1], lb=NONNEG2), "unbounded"),
    Case("lp_unbounded_free_min", P([1.0], sense="min"), "unbounded"),
    # 0/1 knapsack, capacity 7: {a,b} = 23 is the best pair, no triple fits (lightest is 8).
    # Relaxation by value/weight (c 3.5, a 3.33, b 3.25): c, a, half of b = 23.5.
    Case("milp_knapsack_max", P([10, 13, 7, 8], [[3, 4, 2, 3]], [7], lb=NONNEG4,
                                ub=np.ones(4), integrality=np.ones(4, bool)),
         "optimal", 23.0, (1, 1, 0, 0), "optimal", 23.5, (1, 0.5, 1, 0)),
    # Reddy Mikks with integers: LP (3,1.5) = 21; integer points (4,0) 20, (3,1) 19, (2,2) 18.
    Case("milp_general_int_max", P([5, 4], [[6, 4], [1, 2]], [24, 6], lb=NONNEG2,
                                   integrality=[True, True]),
         "optimal", 20.0, (4, 0), "optimal", 21.0, (3, 1.5)),
    # 2x+2y >= 3: x+y >= 2 in integers (face), 1.5 relaxed (face).
    Case("milp_cover_min", P([1, 1], [[-2, -2]], [-3], lb=NONNEG2, integrality=[1, 1],
                             sense="min"), "optimal", 2.0, None, "optimal", 1.5),
    # free integer x >= -2.5 plus continuous y <= 0.5, offset 100: (-2, 0.5) / (-2.5, 0.5).
    Case("milp_free_int_offset_min", P([1, -1], [[-1, 0]], [2.5], ub=[INF, 0.5],
                                       integrality=[1, 0], sense="min", offset=100.0),
         "optimal", 97.5, (-2, 0.5), "optimal", 97.0, (-2.5, 0.5)),
    # mixed: x integer, y in [0,1]: x=3 leaves y=0.7 (6.7) beats x=2,y=1 (5); LP x=3.7 (7.4).
    Case("milp_mixed_max", P([2, 1], [[1, 1]], [3.7], lb=NONNEG2, ub=[INF, 1],
                             integrality=[1, 0], offset=-1.0),
         "optimal", 5.7, (3, 0.7), "optimal", 6.4, (3.7, 0)),
    # 2x+2y = 3 has no integer solution; its relaxation (max x) is x = 1.5.
    Case("milp_infeasible", P([1, 0], A_eq=[[2, 2]], b_eq=[3], lb=NONNEG2, ub=[5, 5],
                              integrality=[1, 1]), "infeasible", None, None, "optimal", 1.5),
    # integer and unbounded (HiGHS first says "unbounded or infeasible"; the back end settles it).
    Case("milp_unbounded_max", P([1, 1], [[1, -1]], [1], lb=NONNEG2, integrality=[1, 1]),
         "unbounded", None, None, "unbounded"),
    # 3 pigeons (rows: each in exactly one of 2 holes), 2 holes (at most one each), next to an
    # unbounded direction u - v <= 1. Infeasible, relaxed too (3 = sum <= 2); HiGHS 1.16's
    # presolve says "infeasible or unbounded" and the zero-objective check settles it.
    Case("milp_pigeonhole_infeasible",
         P([1, 1, 0, 0, 0, 0, 0, 0],
           [[1, -1, 0, 0, 0, 0, 0, 0], [0, 0, 1, 0, 1, 0, 1, 0], [0, 0, 0, 1, 0, 1, 0, 1]],
           [1, 1, 1],
           [[0, 0, 1, 1, 0, 0, 0, 0], [0, 0, 0, 0, 1, 1, 0, 0], [0, 0, 0, 0, 0, 0, 1, 1]],
           [1, 1, 1], lb=np.zeros(8), ub=[INF, INF, 1, 1, 1, 1, 1, 1],
           integrality=np.ones(8, bool)),
         "infeasible", None, None, "infeasible"),
]

BACKENDS = solvers.available()
ATOL = {"highs": 1e-7, "clarabel": 1e-6}


def feasible(problem: Problem, x, tol: float, integer: bool) -> bool:
    p = problem.validate()
    ok = bool(np.all(x >= p.lb - tol) and np.all(x <= p.ub + tol))
    for (r, c, v), b, eq in ((p.A_ub, p.b_ub, False), (p.A_eq, p.b_eq, True)):
        lhs = np.zeros(b.size)
        np.add.at(lhs, r, v * x[c])
        ok &= bool(np.all(np.abs(lhs - b) <= tol) if eq else np.all(lhs <= b + tol))
    if integer:
        xi = x[p.integrality]
        ok &= bool(np.all(np.abs(xi - np.round(xi)) <= tol))
    return ok


def check(sol, case_status, objective, x, problem, solver, *, integer):
    atol = ATOL[solver]
    assert sol.status == case_status, sol.info
    assert sol.solver == solver and sol.seconds >= 0
    assert sol.info["tolerance"] == 1e-9
    sign = 1.0 if problem.sense == "max" else -1.0
    if case_status == "optimal":
        assert sol.ok
        assert sol.objective == pytest.approx(objective, abs=atol)
        assert sol.objective == pytest.approx(float(problem.c @ sol.x) + problem.offset, abs=1e-12)
        assert sol.bound == pytest.approx(objective, abs=atol)
        assert sign * (sol.bound - sol.objective) >= -1e-9   # the bound is on the right side
        assert feasible(problem, sol.x, 10 * atol, integer)
        if x is not None:
            np.testing.assert_allclose(sol.x, x, atol=10 * atol)
    else:
        assert not sol.ok
        assert sol.x is None and sol.objective is None
        assert sol.bound == (-sign * INF if case_status == "infeasible" else sign * INF)


@pytest.mark.parametrize("solver", BACKENDS)
@pytest.mark.parametrize("case", BANK, ids=lambda c: c.name)
def test_bank(case, solver):
    if case.problem.is_mip and not solvers.supports_mip(solver):
        pytest.skip(f"{solver} is LP-only: the relaxation is checked in test_bank_relaxed")
    sol = solve(case.problem, solver)
    check(sol, case.status, case.objective, case.x, case.problem, solver,
          integer=case.problem.is_mip)
    assert sol.relaxed is False


@pytest.mark.parametrize("solver", BACKENDS)
@pytest.mark.parametrize("case", [c for c in BANK if c.problem.is_mip], ids=lambda c: c.name)
def test_bank_relaxed(case, solver):
    sol = solve(case.problem, solver, relax=True)
    check(sol, case.lp_status, case.lp_objective, case.lp_x, case.problem, solver, integer=False)
    assert sol.relaxed is True


@pytest.mark.parametrize("solver", BACKENDS)
def test_relax_on_an_lp_drops_nothing(solver):
    sol = solve(BANK[0].problem, solver, relax=True)
    assert sol.ok and sol.relaxed is False


def test_bank_is_well_formed():
    names = [c.name for c in BANK]
    assert len(set(names)) == len(names)
    for case in BANK:
        case.problem.validate()
        assert (case.lp_status is not None) == case.problem.is_mip, case.name
    assert {c.problem.sense for c in BANK} == {"max", "min"}
    assert {"optimal", "infeasible", "unbounded"} <= {c.status for c in BANK}


def test_clarabel_refuses_integers_unless_relaxed():
    pytest.importorskip("cvxpy")
    pytest.importorskip("clarabel")
    knapsack = next(c for c in BANK if c.name == "milp_knapsack_max").problem
    with pytest.raises(SolverError, match="relax=True"):
        solve(knapsack, "clarabel")
    assert solve(knapsack, "clarabel", relax=True).relaxed


# ---------------------------------------------------------------- errors on bad input

GOOD = dict(c=np.array([1.0, 2.0]), A_ub=([0, 0], [0, 1], [1.0, 1.0]), b_ub=np.array([4.0]))


@pytest.mark.parametrize("change, match", [
    (dict(c=np.array([1.0, np.nan])), "c: contains NaN"),
    (dict(c=np.array([1.0, np.inf])), "c: contains inf"),
    (dict(c=np.zeros(0)), "no variables"),
    (dict(c=np.ones((2, 1))), "c: expected a 1-D"),
    (dict(A_ub=([0, 0], [0, 1], [1.0, np.nan])), "A_ub vals: contains NaN"),
    (dict(A_ub=([0, 0], [0, 2], [1.0, 1.0])), "A_ub cols: index 2"),
    (dict(A_ub=([0, 1], [0, 1], [1.0, 1.0])), "A_ub rows: index 1"),
    (dict(A_ub=([0, 0], [0, 1], [1.0])), "different lengths"),
    (dict(A_ub=([0.0, 0.0], [0, 1], [1.0, 1.0])), "integer indices"),
    (dict(A_ub=([0], [0])), "COO triplet"),
    (dict(b_ub=np.array([np.nan])), "b_ub: contains NaN"),
    (dict(b_ub=np.array([np.inf])), "b_ub: contains inf"),
    (dict(b_ub=None), "A_ub is given but b_ub is not"),
    (dict(A_eq=([0], [0], [1.0])), "A_eq is given but b_eq is not"),
    (dict(lb=np.zeros(3)), "lb: expected length 2"),
    (dict(ub=np.array([1.0, np.nan])), "ub: contains NaN"),
    (dict(lb=np.array([0.0, 2.0]), ub=np.array([1.0, 1.0])), r"lb > ub at index 1"),
    (dict(lb=np.array([0.0, np.inf])), r"lb: \+inf"),
    (dict(integrality=np.array([True])), "integrality: expected shape"),
    (dict(integrality=np.array([0, 2])), "integrality"),
    (dict(sense="maximize"), "sense"),
    (dict(offset=np.nan), "offset"),
    (dict(names={"w": 3}), "expected a slice"),
])
def test_bad_problems_are_named(change, match):
    problem = Problem(**{**GOOD, **change})
    with pytest.raises(ValueError, match=match):
        problem.validate()
    for solver in BACKENDS:   # solve() validates before any back end sees the problem
        with pytest.raises(ValueError, match=match):
            solve(problem, solver)


def test_validate_normalises():
    p = Problem(**GOOD).validate()
    assert p.n == 2 and p.m_ub == 1 and p.m_eq == 0 and not p.is_mip
    assert np.all(np.isneginf(p.lb)) and np.all(np.isposinf(p.ub))   # free by default
    assert p.A_eq[0].size == 0 and p.b_eq.size == 0
    assert not p.c.flags.writeable
    assert p.validate().n == 2
    named = Problem(**GOOD, names={"a": slice(0, 1), "b": slice(1, 2)})
    assert named.blocks(np.array([5.0, 6.0])) == {"a": [5.0], "b": [6.0]}


@pytest.mark.parametrize("name", ["gurobi", "HiGHS", "dp", None])
def test_unknown_solver(name):
    with pytest.raises(SolverError, match="unknown solver.*highs, clarabel"):
        solve(Problem(**GOOD), name)


@pytest.mark.parametrize("option", [dict(time_limit=-1), dict(tolerance=0.0),
                                    dict(tolerance=np.nan), dict(mip_rel_gap=-0.1)])
def test_bad_options(option):
    with pytest.raises(ValueError):
        solve(Problem(**GOOD), **option)


@pytest.mark.parametrize("solver, module, hint", [
    ("highs", "highspy", "pip install highspy"),
    ("clarabel", "cvxpy", "pip install cvxpy clarabel"),
])
def test_missing_package_says_what_to_install(monkeypatch, solver, module, hint):
    import sys
    monkeypatch.setitem(sys.modules, module, None)   # import now fails, find_spec too
    assert solver not in solvers.available()
    with pytest.raises(SolverError, match=hint) as err:
        solve(Problem(**GOOD), solver)
    assert "\n" not in str(err.value)
    backend = __import__(f"sensopt.solvers.{solver}", fromlist=["solve"])
    with pytest.raises(SolverError, match=hint):   # the back end's own import check
        backend.solve(Problem(**GOOD).validate())


def test_statuses_vocabulary():
    assert solvers.STATUSES == ("optimal", "infeasible", "unbounded", "time_limit",
                                "iteration_limit", "error")
    with pytest.raises(ValueError):
        solvers.Solution("solved", 1.0, 1.0, None, "highs", 0.0)


# ---------------------------------------------------------------- dual-bound semantics

def knapsack(sense: str, n: int = 12, seed: int = 8):
    rng = np.random.default_rng(seed)
    w = rng.integers(10, 60, n).astype(float)
    v = w + rng.integers(0, 15, n)
    sign = 1.0 if sense == "max" else -1.0
    problem = Problem(c=sign * v, A_ub=(np.zeros(n, int), np.arange(n), w),
                      b_ub=[w.sum() / 2], lb=np.zeros(n), ub=np.ones(n),
                      integrality=np.ones(n, bool), sense=sense, offset=5.0)
    picks = np.array(list(itertools.product((0.0, 1.0), repeat=n)))
    fits = picks @ w <= w.sum() / 2
    optimum = sign * float((picks[fits] @ v).max()) + 5.0     # by enumeration
    return problem, optimum


@pytest.mark.parametrize("sense", ["max", "min"])
def test_milp_bound_brackets_the_optimum_with_a_loose_gap(sense):
    pytest.importorskip("highspy")
    problem, optimum = knapsack(sense)
    sol = solve(problem, "highs", mip_rel_gap=0.5)
    assert sol.ok and sol.info["bound_from"] == "mip_dual_bound"
    assert sol.info["mip_rel_gap"] == 0.5
    sign = 1.0 if sense == "max" else -1.0
    # the incumbent may fall short of the optimum; the dual bound never does. (With HiGHS
    # 1.16 this instance stops at 259 < 269 <= 271 for the max: the bracket is strict, so
    # a bound read off the incumbent would fail here. Not asserted: heuristics change.)
    assert sign * sol.objective <= sign * optimum + 1e-9
    assert sign * sol.bound >= sign * optimum - 1e-9
    exact = solve(problem, "highs", mip_rel_gap=0.0, mip_abs_gap=0.0)
    assert exact.objective == pytest.approx(optimum) and exact.bound == pytest.approx(optimum)


@pytest.mark.parametrize("sense", ["max", "min"])
def test_time_limit_keeps_the_dual_bound(sense):
    pytest.importorskip("highspy")
    problem, optimum = knapsack(sense)
    sol = solve(problem, "highs", time_limit=0.0)
    assert sol.status == "time_limit" and not sol.ok
    assert sol.x is None and sol.objective is None
    sign = 1.0 if sense == "max" else -1.0
    assert sol.bound is not None and sign * sol.bound >= sign * optimum   # +inf / -inf here


def test_time_limit_returns_incumbent_and_bound():
    """A multi-dimensional knapsack HiGHS does not close in 0.05 s: an incumbent and a bound."""
    pytest.importorskip("highspy")
    rng = np.random.default_rng(1)
    m, n = 10, 80
    W = rng.integers(1, 1000, (m, n)).astype(float)
    rows, cols = np.nonzero(W)
    problem = Problem(c=rng.integers(1, 1000, n) + W.mean(0), A_ub=(rows, cols, W[rows, cols]),
                      b_ub=W.sum(1) / 4, lb=np.zeros(n), ub=np.ones(n),
                      integrality=np.ones(n, bool), offset=-3.0)
    sol = solve(problem, "highs", time_limit=0.05)
    assert sol.status in ("time_limit", "optimal")
    assert sol.bound is not None and math.isfinite(sol.bound)
    if sol.x is not None:
        assert feasible(problem, sol.x, 1e-6, integer=True)
        assert sol.objective == pytest.approx(float(problem.c @ sol.x) - 3.0)
        assert sol.objective <= sol.bound + 1e-9


@pytest.mark.parametrize("solver", BACKENDS)
@pytest.mark.parametrize("sense", ["max", "min"])
def test_lp_bound_is_the_objective_offset_included(solver, sense):
    sign = 1.0 if sense == "max" else -1.0
    base = Problem(c=sign * np.array([2.0, 1.0]), A_ub=coo([[1, 1], [1, 0]]), b_ub=[4, 3],
                   lb=np.zeros(2), sense=sense)
    moved = dataclasses.replace(base, offset=7.25)
    a, b = solve(base, solver), solve(moved, solver)
    assert a.bound == a.objective == pytest.approx(sign * 7.0, abs=1e-6)
    assert b.bound == b.objective == pytest.approx(sign * 7.0 + 7.25, abs=1e-6)


def test_infeasible_and_unbounded_bounds_by_sense():
    pytest.importorskip("highspy")
    infeasible = dict(c=np.array([1.0]), A_ub=coo([[1], [-1]]), b_ub=[1, -2])
    assert solve(Problem(**infeasible, sense="max")).bound == -INF
    assert solve(Problem(**infeasible, sense="min")).bound == INF
    assert solve(Problem(c=np.array([1.0]), sense="max")).bound == INF
    assert solve(Problem(c=np.array([1.0]), sense="min")).bound == -INF
    # integer and unbounded below: HiGHS's first mip_dual_bound is +inf, which must not leak
    sol = solve(Problem(c=np.array([1.0, 1.0]), A_ub=coo([[1, -1]]), b_ub=[1], ub=[0, 0],
                        integrality=[1, 1], sense="min"))
    assert sol.status == "unbounded" and sol.bound == -INF


def test_highs_tolerance_is_set_and_checked():
    pytest.importorskip("highspy")
    sol = solve(BANK[0].problem, "highs", tolerance=1e-7)
    assert sol.info["tolerance"] == 1e-7
    with pytest.raises(SolverError, match="primal_feasibility_tolerance"):
        solve(BANK[0].problem, "highs", tolerance=1e-20)   # below HiGHS's range


def test_highs_rejects_values_it_would_read_as_infinite():
    pytest.importorskip("highspy")
    with pytest.raises(SolverError, match="infinite"):
        solve(Problem(c=np.array([1.0]), ub=[1e21]), "highs")


@pytest.mark.parametrize("solver", BACKENDS)
def test_every_backend_takes_every_option(solver):
    sol = solve(BANK[0].problem, solver, time_limit=30.0, mip_abs_gap=1e-6, mip_rel_gap=1e-6,
                tolerance=1e-8)
    assert sol.ok and sol.objective == pytest.approx(36.0, abs=1e-6)
    assert sol.info["tolerance"] == 1e-8
