"""Closed-loop laps: a policy drives the vehicle once round a route, many laps at a time.

A lap starts at a state near station 0 and runs one full traversal of the loop: until the
station travelled from its start (summed tick by tick, each increment wrapped into
[-length/2, length/2) so the wrap at the start line does not count) reaches
``route.length``. Tick ``k`` (k = 0 .. steps) holds the state after ``k`` steps; the policy
is called at every tick but the last, and the command it returns is held over the interval
that starts at that tick.

A lap *fails* at the first tick whose |CTE| exceeds ``budget`` (the vehicle edge leaves the
lane); it is then traced on until |CTE| exceeds ``stop_at`` (3 ft, the seed paper's
off-road mark) or the traversal ends, whichever is first.

Every lap carries its *margin* to the budget, ``budget - max |CTE|`` over all its traced
ticks (positive: the lap stayed inside by that much; negative: it went out by that much),
and its *verdict* (:func:`lap_verdict`): ``pass``, ``fail``, ``unfinished`` (stopped at
``max_steps`` inside the lane) or, when ``|margin| <= REPRODUCIBILITY_MARGIN_M``, ``within
reproducibility margin``: neither pass nor fail, because another CPU's rounding could put
the lap on the other side of the budget. The loop is float64 throughout (the renderer, the
plant and the student as a float64 :class:`sensopt.network.model.Network`), which kept every lap
the same to about 1e-12 m across the numeric paths measured (docs/closedloop.md, "Laps that
do not depend on the CPU"); a float32 student drifts by millimetres, because the renderer's texture
cells and paint edges turn a tiny pose difference into a pixel step that the loop amplifies.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from ..core.verdict import (FAIL, PASS, REPRODUCIBILITY_MARGIN_M, UNFINISHED, WITHIN_MARGIN,  # noqa: F401
                            case_verdict, lap_verdict)
from .conditions import get_condition
from .expert import pure_pursuit
from .plant import LoopSpec, Plant, PlantState
from .render import Camera, render_crop
from .vehicle import VehicleError, VehicleParams, cte_budget

# Default start offsets, (lateral m left-positive, heading rad) from the centreline at station
# 0 (a straight on both routes): on the centre line, and 0.15 m either side with the heading
# turned 1 deg further away from the centre, so the policy has to recover from both sides.
LAP_OFFSETS = (
    (-0.15, -math.radians(1.0)),
    (0.0, 0.0),
    (0.15, math.radians(1.0)),
)

STOP_AT = 0.9144  # m, 3 ft

@dataclass(frozen=True)
class LapResult:
    """One lap. ``cte[k]`` (signed, m, left positive) and ``station[k]`` (route station, m, in
    [0, length)) are at tick k = 0 .. steps, so both have ``steps + 1`` entries; ``fail_step``
    is the first tick with |cte| > budget (index into ``cte``), None if there is none.
    ``worst_cte`` is max |cte| over ticks 0 .. fail_step (the whole lap when it passed).
    ``passed``: no failure and the traversal completed. ``margin``: the budget less max |cte|
    over every traced tick (m; negative when the lap left the lane); ``verdict`` reads it
    against :data:`REPRODUCIBILITY_MARGIN_M` (:func:`lap_verdict`)."""

    passed: bool
    worst_cte: float
    fail_step: int | None
    steps: int
    cte: np.ndarray
    station: np.ndarray
    margin: float = math.nan

    @property
    def verdict(self) -> str:
        return lap_verdict(self.passed, self.fail_step, self.margin)


def start_states(route, offsets=LAP_OFFSETS) -> np.ndarray:
    """States (N, 3) at station 0 displaced by ``offsets`` (N, 2): lateral m (left positive)
    along the centreline normal, and heading rad added to the centreline heading."""
    off = np.asarray(offsets, dtype=np.float64)
    if off.ndim != 2 or off.shape[1] != 2 or off.shape[0] == 0:
        raise VehicleError(f"offsets must have shape (N, 2) with N >= 1, got {off.shape}")
    if not np.all(np.isfinite(off)):
        raise VehicleError("offsets must be finite")
    x, y, psi, _ = route.centre(np.zeros(off.shape[0]))
    lat, dpsi = off[:, 0], off[:, 1]
    yaw = np.mod(psi + dpsi + math.pi, 2 * math.pi) - math.pi
    return np.stack([x - lat * np.sin(psi), y + lat * np.cos(psi), yaw], axis=1)


def _positive(name, v):
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v <= 0:
        raise VehicleError(f"{name} must be a positive finite number, got {v!r}")


def _where(route, states):
    """Route station in [0, length) (project may return length itself at the seam) and CTE."""
    st, cte, _, _ = route.project(states[:, 0], states[:, 1])
    st = np.mod(st, route.length)
    return np.where(st >= route.length, 0.0, st), cte


def default_max_steps(route, params: VehicleParams = VehicleParams()) -> int:
    """A cap well above one traversal: twice the nominal ticks per lap, plus ten."""
    return 2 * math.ceil(route.length / params.step_length) + 10


def drive(route, policy, states0, params: VehicleParams = VehicleParams(), bias=0.0,
          budget: float = cte_budget(), stop_at: float = STOP_AT, max_steps=None,
          loop: LoopSpec | None = None) -> list[LapResult]:
    """Drive one lap per row of ``states0`` (N, 3) simultaneously; a LapResult per lap.

    ``loop``: the latency, actuator and vehicle model between command and road
    (:class:`.plant.LoopSpec`; a world study passes its ``[world.loop]``); None is the ideal
    loop at ``params.dt`` (no latency, ideal actuator, kinematic bicycle).

    ``policy(states (M, 3), active_index (M,)) -> steer (M,)`` network units, called once per
    tick with the laps still running (``active_index`` are their rows in ``states0``); an
    (M, 1) answer is taken as (M,). A policy with a ``reset()`` method (one that keeps a
    memory of its laps, like the predictive expert) has it called first.
    ``bias`` (scalar or (N,) per lap) is added to every command. A lap still running after
    ``max_steps`` steps (default :func:`default_max_steps`) stops there unfinished and does
    not pass.
    """
    s = np.array(states0, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3 or s.shape[0] == 0:
        raise VehicleError(f"states0 must have shape (N, 3) with N >= 1, got {s.shape}")
    if not np.all(np.isfinite(s)):
        raise VehicleError("states0 must be finite")
    n = s.shape[0]
    b = np.asarray(bias, dtype=np.float64)
    if b.shape not in ((), (n,)):
        raise VehicleError(f"bias must be a scalar or have shape ({n},), got {b.shape}")
    b = np.broadcast_to(b, (n,))
    _positive("budget", budget)
    _positive("stop_at", stop_at)
    if stop_at < budget:
        raise VehicleError(f"stop_at {stop_at} m must not be below budget {budget} m")
    if max_steps is None:
        max_steps = default_max_steps(route, params)
    if isinstance(max_steps, bool) or not isinstance(max_steps, numbers.Integral) or max_steps < 0:
        raise VehicleError(f"max_steps must be a non-negative integer, got {max_steps!r}")

    loop = LoopSpec.ideal(1.0 / params.dt) if loop is None else loop
    plant = Plant(loop, params)
    if hasattr(policy, "reset"):  # a policy with memory starts every drive afresh
        policy.reset()
    ps = plant.start(s)
    length = route.length
    st, cte = _where(route, s)
    ctes = [[float(c)] for c in cte]
    stations = [[float(x)] for x in st]
    last = st.copy()
    travelled = np.zeros(n)
    fail = [None] * n
    done = np.zeros(n, dtype=bool)
    finished = np.zeros(n, dtype=bool)
    steps = np.zeros(n, dtype=int)
    for i in range(n):
        if abs(cte[i]) > budget:
            fail[i] = 0
        if abs(cte[i]) > stop_at:
            done[i] = True

    for k in range(1, max_steps + 1):
        active = np.flatnonzero(~done)
        if active.size == 0:
            break
        u = np.asarray(policy(ps.pose[active].copy(), active.copy()), dtype=np.float64)
        if u.shape == (active.size, 1):
            u = u[:, 0]
        if u.shape != (active.size,):
            raise VehicleError(f"policy returned shape {u.shape}, expected ({active.size},)")
        ps.put(active, plant.step(ps.take(active), u, b[active]))
        st, cte = _where(route, ps.pose[active])
        travelled[active] += np.mod(st - last[active] + length / 2, length) - length / 2
        last[active] = st
        for j, i in enumerate(active):
            c = float(cte[j])
            ctes[i].append(c)
            stations[i].append(float(st[j]))
            steps[i] = k
            if fail[i] is None and abs(c) > budget:
                fail[i] = k
            if abs(c) > stop_at:
                done[i] = True
            if travelled[i] >= length:
                done[i] = finished[i] = True

    results = []
    for i in range(n):
        c = np.asarray(ctes[i])
        upto = c if fail[i] is None else c[: fail[i] + 1]
        results.append(LapResult(
            passed=bool(fail[i] is None and finished[i]),
            worst_cte=float(np.max(np.abs(upto))),
            fail_step=fail[i],
            steps=int(steps[i]),
            cte=c,
            station=np.asarray(stations[i]),
            margin=float(budget - np.max(np.abs(c))),
        ))
    return results


def ticks_within(dt: float, seconds: float = 1.0) -> int:
    """The ticks k with k * dt < seconds (5 at 5 Hz for the first second)."""
    return int(math.ceil(seconds / dt - 1e-9))


def worst_cte_after(cte, fail_step, dt: float, seconds: float = 1.0) -> float | None:
    """max |cte[k]| over the ticks from ``seconds`` on (k >= :func:`ticks_within`) up to
    ``fail_step`` (the whole trace when None), as ``LapResult.worst_cte`` is taken up to the
    failure; None when no such tick is left (a lap that failed within the first second)."""
    c = np.abs(np.asarray(cte, dtype=np.float64))
    end = len(c) - 1 if fail_step is None else int(fail_step)
    part = c[ticks_within(dt, seconds): end + 1]
    return float(part.max()) if part.size else None


def expert_policy(route, params: VehicleParams = VehicleParams(), lookahead=None,
                  loop: LoopSpec | None = None):
    """The pure-pursuit expert as a ``drive`` policy.

    With a ``loop`` that has latency, the expert is a Smith predictor: it knows its plant
    and the commands it has issued, so it keeps a model of the plant's hidden state (lateral
    velocity, yaw rate, wheel angle, queued commands; a bias added by ``drive`` is unknown
    to it) and pursues from the pose the car will have when its new command takes effect,
    predicted from the pose it sees now. Without latency it pursues from the pose it sees.
    """
    if loop is None or loop.latency_ticks == 0:
        def policy(states, active_index):
            return pure_pursuit(route, states, params, lookahead)

        return policy
    plant = Plant(loop, params)
    model = {}  # lap index -> its modelled hidden state

    def policy(states, active_index):
        if policy.fresh:  # a new drive: no lap has a history yet
            model.clear()
            policy.fresh = False
        idx = [int(i) for i in active_index]
        fresh = plant.start(states)
        hidden = [model.get(i) for i in idx]
        now = PlantState(np.array(states, dtype=np.float64),
                         np.array([h.vy[0] if h else 0.0 for h in hidden]),
                         np.array([h.r[0] if h else 0.0 for h in hidden]),
                         np.array([h.delta[0] if h else 0.0 for h in hidden]),
                         np.stack([h.queue[0] if h else fresh.queue[j] for j, h in enumerate(hidden)]))
        u = pure_pursuit(route, plant.ahead(now).pose, params, lookahead)
        nxt = plant.step(now, u)
        for j, i in enumerate(idx):
            model[i] = nxt.take([j])
        return u

    policy.fresh = True
    policy.reset = lambda: setattr(policy, "fresh", True)
    return policy


def student_policy(route, network, crop, condition="clear", camera=None, dtype=None):
    """A :func:`drive` policy that steers a student from its crop: render -> network -> steer.

    ``network`` is any callable from a (N, 3, H, W) tensor to (N,) or (N, 1) steering; the
    closed loop's is the float64 :class:`sensopt.network.model.Network` (the builder's, the
    drives' and the certificate's), fed the float64 crops as they are (``dtype`` None). A
    float32 module (``dtype=torch.float32``) makes the laps depend on the CPU by
    millimetres (see the module's docstring). ``condition``: a name or a condition object.
    """
    import torch

    cond = get_condition(condition) if isinstance(condition, str) else condition
    cam = camera or Camera()

    def policy(states, active_index):
        with torch.no_grad():
            x = torch.as_tensor(render_crop(route, states, cond, crop, cam))
            if dtype is not None:
                x = x.to(dtype)
            return np.asarray(network(x).detach().cpu().numpy(), dtype=np.float64).reshape(-1)

    return policy
