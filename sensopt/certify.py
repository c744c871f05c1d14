"""One case (network x condition) through the whole chain, and a study of cases.

family -> per-pose bounds -> criterion (certified) -> witness search and replay
(exhibited) -> verdict, for the circle, square and triangle profile classes.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .bounds import PiecewiseBounds, PreparedNetwork, bound_family
from .criterion import PROFILE_CLASSES, certified
from .family import Family, make_family
from .network import Network
from .provenance import provenance
from .tolerance import ToleranceInputs, linear_tolerance
from .verdict import decide
from .witness import SearchResult, replay, search


@dataclass(frozen=True)
class Outcome:
    """Certified and exhibited extremes of the road-averaged deviation over one class."""

    profile_class: str
    cert_lo: float
    cert_hi: float
    exh_lo: float
    exh_hi: float
    witness_lo: np.ndarray  # (P,) the profile that exhibits exh_lo
    witness_hi: np.ndarray
    verdict: str
    exact: bool = False

    @property
    def gap(self) -> float:
        """Largest distance between what is proved and what is shown, either side."""
        return max(self.cert_hi - self.exh_hi, self.exh_lo - self.cert_lo)

    def worst(self, which: str = "cert") -> float:
        """The signed extreme of larger magnitude (``cert`` or ``exh``)."""
        lo, hi = getattr(self, which + "_lo"), getattr(self, which + "_hi")
        return hi if abs(hi) >= abs(lo) else lo

    def s_star(self) -> float | None:
        """The common strength of the worst exhibited side (square only)."""
        if self.profile_class != "square":
            return None
        w = self.witness_hi if abs(self.exh_hi) >= abs(self.exh_lo) else self.witness_lo
        return float(w[0])


@dataclass(frozen=True)
class CaseResult:
    model: str
    condition: str
    tol: float
    vacuous: bool
    outcomes: dict  # profile class -> Outcome
    bounds: PiecewiseBounds
    timings: dict = field(default_factory=dict)
    evaluations: int = 0

    @property
    def verdict(self) -> str:
        """The case verdict is the seed paper's criterion: a free strength per pose."""
        return self.outcomes["triangle"].verdict


def certify_case(network: Network, family: Family, tol: float, pieces=16,
                 method: str = "crown", prepared: PreparedNetwork | None = None,
                 progress: bool = False, batch: int = 512) -> CaseResult:
    prep = prepared or PreparedNetwork.of(network)
    t0 = time.perf_counter()
    pb = bound_family(network, family, pieces, method, batch=batch, progress=progress,
                      prepared=prep)
    t1 = time.perf_counter()
    edges = np.concatenate([pb.a[0], pb.b[0, -1:]])
    calls = [0]

    def fast(x):
        # search on the simplified network in float32: it only proposes profiles, every
        # reported value is a float64 replay on the original network
        calls[0] += x.shape[0]
        return prep.search.forward(x.to(device=prep.compiled.device, dtype=torch.float32)).double()

    P = family.P
    if family.vacuous:  # every profile gives the clear frames: nothing to search
        zeros = np.zeros(P)
        found = SearchResult(zeros, zeros, 0.0, 0.0)
    else:
        found = search(fast, family, pb.f0, edges)
    ones = np.ones(P)
    # candidate witnesses per class and side; a smaller class's witness belongs to every
    # larger class, so the exhibited values are ordered circle <= square <= triangle
    candidates = {
        "circle": ([ones], [ones]),
        "square": ([np.full(P, found.common_lo), ones], [np.full(P, found.common_hi), ones]),
    }
    candidates["triangle"] = ([found.free_lo] + candidates["square"][0],
                              [found.free_hi] + candidates["square"][1])
    replays: dict = {}

    def replayed(w):
        key = w.tobytes()
        if key not in replays:
            replays[key] = replay(network, family, w, pb.f0)
        return replays[key]

    outcomes = {}
    for cls in PROFILE_CLASSES:
        cert = certified(cls, pb)
        lows = [replayed(w) for w in candidates[cls][0]]
        highs = [replayed(w) for w in candidates[cls][1]]
        r_lo = min(lows, key=lambda r: r.mean)
        r_hi = max(highs, key=lambda r: r.mean)
        outcomes[cls] = Outcome(cls, cert.lo, cert.hi, r_lo.mean, r_hi.mean, r_lo.profile,
                                r_hi.profile, decide(cert.lo, cert.hi, r_lo.mean, r_hi.mean, tol),
                                cert.exact)
    t2 = time.perf_counter()
    return CaseResult(
        model=network.name, condition=family.condition, tol=tol, vacuous=family.vacuous,
        outcomes=outcomes, bounds=pb,
        timings={"bounds_s": t1 - t0, "witness_s": t2 - t1},
        evaluations=calls[0],
    )



def _case_key(parameters: dict, inputs: dict, condition: str) -> str:
    """Identifies a case by content: hashes and parameters, not where the files lie."""
    content = {k: {f: v for f, v in (d.items() if isinstance(d, dict) else [("value", d)])
                   if f not in ("path", "source", "config")}
               for k, d in inputs.items()}
    blob = json.dumps({"parameters": parameters, "inputs": content, "condition": condition},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def certify_study(network: Network, captures, tol_inputs: ToleranceInputs | None = None,
                  conditions=None, pieces: int = 16, stride: int = 1, method: str = "crown",
                  device: str = "cpu", batch: int = 512, progress: bool = False,
                  inputs: dict | None = None, checkpoint=None, include_clear: bool = True,
                  log=None) -> dict:
    """Certify every condition of a capture set; returns the JSON-ready study record.

    With ``checkpoint`` (a folder), every finished case is saved there at once and a rerun
    with the same inputs and parameters takes it from there instead of recomputing it.
    """
    from .report import case_to_dict, write_json

    tol_inputs = tol_inputs or ToleranceInputs()
    tol = linear_tolerance(tol_inputs)
    names = list(captures.condition_names) if conditions is None else list(conditions)
    if include_clear and conditions is None:
        names = ["clear"] + names
    wanted = [n for n in names if n != "clear"]
    caps = captures.select(stride=stride, conditions=wanted or None)
    dev = torch.device(device)
    net = network.to(device=dev)
    prep = PreparedNetwork.of(net)
    parameters = {
        "pieces": int(pieces), "stride": int(stride), "method": method, "dtype": "float64",
        "tolerance_inputs": tol_inputs.as_dict(), "tol": tol, "tolerance_model": "linear kinematic bicycle",
        "simplify_threshold": 1e-30, "margin": prep.margin,
        "witness_search": {"per_piece": 4, "rounds": 3, "points": 9},
        "conditions": names, "poses": caps.P,
    }
    inputs = dict(inputs or {})
    inputs.setdefault("network", {"fingerprint": network.fingerprint(), "name": network.name})
    inputs.setdefault("captures", {"sha256": captures.sha256, "source": captures.source})
    ckpt = Path(checkpoint) if checkpoint else None
    if ckpt:
        ckpt.mkdir(parents=True, exist_ok=True)
    cases = []
    for name in names:
        part = ckpt / f"{_case_key(parameters, inputs, name)}-{name}.json" if ckpt else None
        if part is not None and part.exists():
            try:
                cases.append(json.loads(part.read_text()))
                if log:
                    log(f"{name}: resumed from {part}")
                continue
            except (OSError, ValueError):
                if log:
                    log(f"{name}: saved part {part} is unreadable; recomputing it")
        clear, cond = (caps.clear, caps.clear) if name == "clear" else caps.segment(name)
        family = make_family(clear, cond, name, device=dev)
        case = certify_case(net, family, tol, pieces, method, prepared=prep, progress=progress,
                            batch=batch)
        d = case_to_dict(case)
        cases.append(d)
        if part is not None:
            write_json(part, d)
        if log:
            log(f"{name}: {d['verdict']} in {d['timings']['bounds_s'] + d['timings']['witness_s']:.1f} s")
    return {
        "what": "sensopt certificate: certified and exhibited road-averaged steering deviation",
        "notes": _notes(),
        "provenance": provenance(inputs, parameters),
        "tol": tol,
        "cases": cases,
    }


def _notes() -> dict:
    from .report import NOTES

    return dict(NOTES)
