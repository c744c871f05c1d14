"""The policy's own feedback: how a student's command answers a lateral, heading or
longitudinal offset of the car, identified tick by tick along its clear lap.

The *nominal lap* (:func:`nominal_lap`) is the student's clear closed-loop lap from the
centre-line start (``LAP_OFFSETS[1]``) in one direction of the study's tour, through the
study's own loop (latency, actuator, vehicle): the world's :func:`.closedloop.drive`, with
the plant's hidden state (lateral velocity, yaw rate, wheel angle, queued commands) at every
tick recovered by replaying the recorded commands through :class:`.plant.Plant` (the same
arithmetic, so the poses are the drive's own, bit for bit).

At every tick k where the policy is called, the clear frame is rendered at the nominal pose
moved by a small offset along the pose's own left normal (``e``), turned about its yaw
(``psi``) and moved along its heading (``l``), on the stencil :data:`STENCIL`, and the
network is evaluated on every render. The response is fitted by least squares,

    f(x(e, psi, l)) ~ f0 + k_e e + k_psi psi + k_l l,

and its residual over the stencil is reported per tick. **What is fitted and what is not.**
The gains are a finite-difference fit on renders, not a bound: the renderer is not linear in
the offset, so a bound of the network on the pixel segment between two offset renders (what
the bound engine can give) says nothing about the renders at the offsets in between. The
feedback, and therefore the error model built on it (:mod:`.errormodel`), is a model; it is
validated against driven laps, not proved. Only the disturbance's effect on the command,
``D_t(s)``, is bounded soundly.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..sim.laps import LAP_OFFSETS, drive, start_states
from ..sim.plant import Plant, PlantState
from ..sim.conditions import get_condition
from ..sim.render import render_crop
from ..sim.vehicle import cte_budget
from ..core.errors import SensoptError

# the offset stencil: (lateral m, heading rad, longitudinal m), the centre first
DE, DPSI, DL = 0.15, math.radians(1.5), 0.5
STENCIL = ((0.0, 0.0, 0.0), (-DE, 0.0, 0.0), (DE, 0.0, 0.0), (0.0, -DPSI, 0.0), (0.0, DPSI, 0.0),
           (0.0, 0.0, -DL), (0.0, 0.0, DL))


class FeedbackError(SensoptError, ValueError):
    """A lap or stencil that cannot be identified (one line)."""


@dataclass(frozen=True)
class NominalLap:
    """A student's clear lap in one direction: tick k = 0 .. K (``K = steps``) holds the
    plant state after k steps; the command ``u[k]`` (k < K) was computed from the frame at
    ``pose[k]``. ``cte`` and ``station`` (on this direction's loop) are per tick."""

    direction: str
    route: object
    tour_offset: float
    pose: np.ndarray  # (K + 1, 3)
    vy: np.ndarray  # (K + 1,)
    r: np.ndarray
    delta: np.ndarray
    queue: np.ndarray  # (K + 1, latency)
    u: np.ndarray  # (K,)
    cte: np.ndarray  # (K + 1,)
    station: np.ndarray  # (K + 1,)
    passed: bool

    @property
    def K(self) -> int:
        return int(self.u.shape[0])

    def state(self, k):
        """The :class:`.plant.PlantState` of ticks ``k`` (an index array)."""
        k = np.asarray(k)
        return PlantState(self.pose[k].copy(), self.vy[k].copy(), self.r[k].copy(),
                          self.delta[k].copy(), self.queue[k].copy())


def network_response(spec, net, route, chunk: int = 256):
    """``respond(poses (N, 3)) -> commands (N,)``: the clear crops rendered at the poses on
    ``route`` and the float64 network evaluated on them (in chunks)."""
    import torch

    cond = get_condition("clear")

    def respond(poses):
        poses = np.asarray(poses, dtype=np.float64)
        out = np.empty(poses.shape[0])
        for i in range(0, poses.shape[0], chunk):
            x = torch.as_tensor(render_crop(route, poses[i:i + chunk], cond, spec.crop))
            with torch.no_grad():
                out[i:i + chunk] = np.asarray(net(x).detach().cpu().numpy(), dtype=np.float64).reshape(-1)
        return out

    return respond


def _response(spec, policy, route):
    """A network (rendered and evaluated) or a ``respond(poses) -> commands`` function."""
    # imported here: the network is torch's, and the report's tables import this package's
    # error model (lap_worst_error) without driving anything
    from ..network.model import Network

    return network_response(spec, policy, route) if isinstance(policy, Network) else policy


def nominal_lap(spec, policy, k: int) -> NominalLap:
    """The clear centre-start lap of ``policy`` (a float64 Network seeing clear renders, or a
    ``respond(poses) -> commands`` function of the pose) on direction ``k`` of the world
    study ``spec`` (a :class:`.build.WorldSpec`)."""
    tour = spec.tour
    route = tour.routes[k]
    params, loop = spec.params, spec.loop
    respond = _response(spec, policy, route)
    calls = []

    def record(states, active_index):
        u = respond(states)
        calls.append((states.copy(), u.copy()))
        return u

    s0 = start_states(route, [LAP_OFFSETS[1]])
    (lap,) = drive(route, record, s0, params, budget=cte_budget(params=params), loop=loop)
    u = np.array([c[1][0] for c in calls])
    plant = Plant(loop, params)
    st = plant.start(s0)
    rows = [st]
    for uk in u:
        st = plant.step(st, np.array([uk]))
        rows.append(st)
    pose = np.concatenate([r.pose for r in rows])
    seen = np.concatenate([c[0] for c in calls])
    if not np.array_equal(pose[:-1], seen):  # the replay must be the drive itself
        raise FeedbackError("replaying the recorded commands did not reproduce the drive's poses")
    return NominalLap(tour.directions[k], route, float(tour.offsets[k]), pose,
                      np.concatenate([r.vy for r in rows]), np.concatenate([r.r for r in rows]),
                      np.concatenate([r.delta for r in rows]), np.concatenate([r.queue for r in rows]),
                      u, np.asarray(lap.cte), np.asarray(lap.station), bool(lap.passed))


def offset_poses(pose: np.ndarray, stencil=STENCIL) -> np.ndarray:
    """Poses (K, S, 3): every pose moved by every stencil offset (lateral, heading,
    longitudinal) in its own frame; a (K, S, 3) stencil gives each pose its own offsets."""
    off = np.asarray(stencil, dtype=np.float64)
    off = off[None] if off.ndim == 2 else off
    yaw = pose[:, 2][:, None]
    c, s = np.cos(yaw), np.sin(yaw)
    e, psi, lon = off[..., 0], off[..., 1], off[..., 2]
    x = pose[:, 0][:, None] + lon * c - e * s
    y = pose[:, 1][:, None] + lon * s + e * c
    out = np.stack([x, y, np.broadcast_to(yaw + psi, x.shape)], axis=-1)
    out[..., 2] = np.mod(out[..., 2] + math.pi, 2 * math.pi) - math.pi
    return out


@dataclass(frozen=True)
class Feedback:
    """Per tick k < K: fitted gains (network units per m, per rad, per m), the centre value
    and the residual of the fit over the stencil (max |f - fit|, network units)."""

    k_e: np.ndarray
    k_psi: np.ndarray
    k_l: np.ndarray
    f0: np.ndarray
    residual: np.ndarray
    stencil: tuple
    seconds: float = 0.0

    def summary(self) -> dict:
        return {"k_e_per_m": _stats(self.k_e), "k_psi_per_rad": _stats(self.k_psi),
                "k_l_per_m": _stats(self.k_l), "residual": _stats(np.abs(self.residual)),
                "stencil": [list(o) for o in self.stencil], "seconds": self.seconds,
                "sound": False, "what": "least-squares fit on offset renders (a model, not a bound)"}


def _stats(v):
    v = np.asarray(v, dtype=np.float64)
    return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}


def identify(spec, policy, lap: NominalLap, stencil=STENCIL) -> Feedback:
    """Fit the feedback gains at every command tick of ``lap`` on the stencil: ``policy`` a
    float64 Network (clear renders) or a ``respond(poses) -> commands`` function (see the
    module note: fitted, with its residual, not bounded)."""
    t0 = time.perf_counter()
    off = np.asarray(stencil, dtype=np.float64)
    if off.ndim != 2 or off.shape[1] != 3 or off.shape[0] < 4 or np.any(off[0] != 0):
        raise FeedbackError("the stencil needs the centre first and at least 3 more offsets (e, psi, l)")
    poses = offset_poses(lap.pose[: lap.K], off)
    K, S = poses.shape[:2]
    vals = np.asarray(_response(spec, policy, lap.route)(poses.reshape(-1, 3)), dtype=np.float64).reshape(K, S)
    X = np.concatenate([np.ones((S, 1)), off], axis=1)  # [1, e, psi, l]
    coef, *_ = np.linalg.lstsq(X, vals.T, rcond=None)  # (4, K)
    fit = (X @ coef).T
    res = np.max(np.abs(vals - fit), axis=1)
    return Feedback(coef[1], coef[2], coef[3], vals[:, 0], res, tuple(tuple(o) for o in off.tolist()),
                    time.perf_counter() - t0)


__all__ = ["DE", "DL", "DPSI", "Feedback", "FeedbackError", "NominalLap", "STENCIL", "identify",
           "network_response", "nominal_lap", "offset_poses"]
