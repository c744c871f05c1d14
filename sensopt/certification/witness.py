"""Witnesses: strength profiles found by search and replayed on the real network.

Searching evaluates the (soundly simplified) network on grids of strengths; every value
that is reported is a *replay*: the original float64 network evaluated at the saved profile.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..family import Family
from ..network.model import Network


def evaluate(forward, family: Family, s: np.ndarray, batch: int = 1024) -> np.ndarray:
    """f(x_p(s[p, m])) for an array s of shape (P, M); returns (P, M) float64."""
    s = np.asarray(s, dtype=np.float64)
    P, M = s.shape
    out = np.empty(P * M)
    rows_per = max(1, batch // max(M, 1))
    with torch.no_grad():
        for st in range(0, P, rows_per):
            sl = slice(st, min(st + rows_per, P))
            x = family.images(s[sl], poses=np.arange(sl.start, sl.stop))
            out[sl.start * M: sl.stop * M] = forward(x).cpu().numpy()
    return out.reshape(P, M)


@dataclass(frozen=True)
class Replay:
    profile: np.ndarray  # (P,) strengths
    deviations: np.ndarray  # (P,) D_p(s_p), float64 on the original network
    mean: float


def replay(network: Network, family: Family, profile, f0: np.ndarray) -> Replay:
    profile = np.clip(np.asarray(profile, dtype=np.float64).reshape(-1), 0.0, 1.0)
    f = evaluate(network.forward, family, profile[:, None])[:, 0]
    dev = f - f0
    return Replay(profile, dev, float(dev.mean()))


def _zoom(values_at, s_best: np.ndarray, h: float, rounds: int, points: int, sign: float):
    """Local refinement around per-row best strengths; values_at(s (R, M)) -> (R, M)."""
    best_s = s_best.copy()
    best_v = sign * values_at(best_s[:, None])[:, 0]
    for _ in range(rounds):
        offs = np.linspace(-h, h, points)
        cand = np.clip(best_s[:, None] + offs[None, :], 0.0, 1.0)
        v = sign * values_at(cand)
        j = v.argmax(axis=1)
        better = v[np.arange(len(j)), j] > best_v
        best_s = np.where(better, cand[np.arange(len(j)), j], best_s)
        best_v = np.maximum(best_v, v[np.arange(len(j)), j])
        h = 2 * h / (points - 1)
    return best_s


@dataclass(frozen=True)
class SearchResult:
    """Best profiles found, before replay: per pose (free) and common (one strength)."""

    free_hi: np.ndarray  # (P,)
    free_lo: np.ndarray  # (P,)
    common_hi: float
    common_lo: float


def search(forward, family: Family, f0: np.ndarray, edges: np.ndarray,
           per_piece: int = 4, rounds: int = 3, points: int = 9) -> SearchResult:
    """Grid (``per_piece`` points in every piece, edges included) then local zooms."""
    n = len(edges) - 1
    grid = np.unique(np.concatenate(
        [np.linspace(edges[i], edges[i + 1], per_piece + 1) for i in range(n)]))
    P = family.P
    D = evaluate(forward, family, np.tile(grid, (P, 1))) - f0[:, None]
    h = float(np.diff(grid).max())

    def per_pose(s):
        return evaluate(forward, family, s) - f0[:, None]

    def road(s):  # s (1, M): one strength for every pose -> (1, M) road average
        return (evaluate(forward, family, np.tile(s, (P, 1))) - f0[:, None]).mean(axis=0, keepdims=True)

    out = {}
    for name, sign in (("hi", 1.0), ("lo", -1.0)):
        free0 = grid[(sign * D).argmax(axis=1)]
        out["free_" + name] = _zoom(per_pose, free0, h, rounds, points, sign)
        common0 = np.array([grid[(sign * D.mean(axis=0)).argmax()]])
        out["common_" + name] = float(_zoom(road, common0, h, rounds, points, sign)[0])
    return SearchResult(out["free_hi"], out["free_lo"], out["common_hi"], out["common_lo"])
