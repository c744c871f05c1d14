"""Building a world study: route, expert lap, captures, students, closed-loop laps.

A study drives its loop in each of its ``directions`` (``forward``, and ``reverse``: the
loop the other way round, :meth:`.roads.Route.reversed`), one after the other: the
study's *tour* (:class:`.roads.Tour`). A captured pose's ``station`` is its distance along
the tour, so the forward poses have stations in [0, L) and the reverse ones in [L, 2L).

Every stage writes its result into the build folder atomically and is skipped when its
file is already there, so a killed build resumes from what was finished:

    expert.npz        the expert's clear lap per direction (poses at every control step)
    captures.npz      clear and every condition frame at every ``capture_every``-th pose (uint8)
    <student>/        training stages (behaviour cloning, DAgger rounds), resumable
    <student>.pt      the trained student (state dict; read back with weights_only=True)
    closedloop.json   per student and condition: the laps of every direction, each lap's
                      verdict and margin to the budget, worst |CTE|, traces (to 1e-6 m)
    manifest.json     the config digest and the hashes of every file (written last)

The closed-loop laps are driven in float64 (the student as the float64
:class:`sensopt.network.model.Network` that drives and certificates use), which kept them the
same to about 1e-12 m across every numeric path measured (docs/closedloop.md); the record
says so (``precision``), and a record of laps driven otherwise (the float32 laps of earlier
builds) is driven again, the students kept.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..captures.npz import write_captures
from ..captures.record import captures_from_arrays
from ..network.load import load_network
from ..core.provenance import file_sha256
from ..core.params import TEXT_CAP, check_input_file, read_input_text
from ..core.storage import load_json_text, write_atomic, write_npz, write_text
from .laps import (LAP_OFFSETS, REPRODUCIBILITY_MARGIN_M, case_verdict, drive, expert_policy, start_states, student_policy, worst_cte_after)
from .conditions import CONDITIONS, get_condition
from .expert import PREVIEW_LOOKAHEAD_S, PREVIEW_S
from .plant import LoopSpec
from .render import CropSpec, render_crop
from .roads import Tour, get_route
from .training import TrainSpec, train_student
from .vehicle import VehicleParams, cte_budget

FEET = 0.3048
PRECISION = "float64"  # the closed loop's arithmetic, as closedloop.json records it
TRACE_DECIMALS = 6  # closedloop.json keeps the CTE traces to 1e-6 m


@dataclass(frozen=True)
class StudentSpec:
    name: str
    train: TrainSpec


@dataclass(frozen=True)
class WorldSpec:
    route: str
    crop_rows: tuple = (240, 450)
    size: tuple = (84, 28)
    supersample: int = 1
    capture_every: int = 8
    conditions: tuple = ("fog", "night", "low_sun")
    laps: int = 3
    students: tuple = field(default_factory=tuple)
    # latency, actuator, vehicle model ([world.loop]): one tick of latency, a lagged and
    # rate-limited actuator, linear tyres (LoopSpec's defaults, sourced in docs/closedloop.md)
    loop: LoopSpec = LoopSpec()
    directions: tuple = ("forward",)  # the loop driven forward, and/or the other way round

    @property
    def tour(self) -> Tour:
        """The routes of the study's directions, driven one after the other."""
        return Tour.of(self.route, self.directions)

    @property
    def params(self) -> VehicleParams:
        """The world vehicle at this study's control rate."""
        return self.loop.params(VehicleParams())

    @property
    def crop(self) -> CropSpec:
        return CropSpec(tuple(self.crop_rows), tuple(self.size), self.supersample)

    def validate(self) -> None:
        get_route(self.route)
        self.tour  # checks the directions
        if not isinstance(self.capture_every, int) or self.capture_every < 1:
            raise ValueError(f"capture_every must be a positive number of control steps, got {self.capture_every!r}")
        unknown = [c for c in self.conditions if c not in CONDITIONS or c == "clear"]
        if unknown or not self.conditions:
            raise ValueError(f"conditions must be a non-empty list from "
                             f"{', '.join(c for c in CONDITIONS if c != 'clear')}; got {list(self.conditions)}")
        if not 1 <= self.laps <= len(LAP_OFFSETS):
            raise ValueError(f"laps must be between 1 and {len(LAP_OFFSETS)}")
        if not self.students:
            raise ValueError("a world study needs at least one [[students]] entry")
        names = [s.name for s in self.students]
        if len(set(names)) != len(names):
            raise ValueError(f"student names must be distinct, got {names}")
        for s in self.students:
            s.train.validate(self.crop)

    def as_dict(self) -> dict:
        """The spec as its digest reads it; the ideal loop is left out, so a study built
        before the loop was configurable keeps its digest."""
        d = asdict(self)
        d["loop"] = self.loop.as_dict()
        if self.directions == ("forward",):
            d.pop("directions")
        if self.loop == LoopSpec.ideal():
            d.pop("loop")
        else:  # the labels the students learn from change what they become
            d["teacher"] = {"kind": "preview_pursuit", "lookahead_s": PREVIEW_LOOKAHEAD_S,
                            "preview_s": PREVIEW_S}
        return d


def _atomic_json(path: Path, payload) -> None:
    write_text(path, json.dumps(payload, indent=1))


def expert_lap(spec: WorldSpec, params: VehicleParams | None = None, route=None) -> np.ndarray:
    """The expert's clear lap from the centreline start of ``route`` (default the study's
    forward route): poses (steps, 3) at every tick."""
    route = route or get_route(spec.route)
    params = params or spec.params
    poses = []
    state = start_states(route, [LAP_OFFSETS[1]])

    expert = expert_policy(route, params, loop=spec.loop)

    def policy(states, active):
        poses.append(states[0].copy())
        return expert(states, active)

    drive(route, policy, state, params, loop=spec.loop)
    return np.array(poses)


def build_world(spec: WorldSpec, folder: Path, log=None) -> dict:
    """Build (or finish building) a world study in ``folder``; returns the closed-loop record."""
    log = log or (lambda m: None)
    spec.validate()
    params = spec.params
    folder.mkdir(parents=True, exist_ok=True)
    tour = spec.tour
    timings = {}
    # 1. the expert's lap in every direction and the capture poses
    lap_file = folder / "expert.npz"
    if not lap_file.exists():
        t0 = time.perf_counter()
        laps = {d: expert_lap(spec, params, r) for d, r in zip(tour.directions, tour.routes)}
        write_npz(lap_file, compressed=False, **laps)
        timings["expert_s"] = time.perf_counter() - t0
    check_input_file(lap_file, "world study file")
    with np.load(lap_file, allow_pickle=False) as z:
        poses = [z[d][:: spec.capture_every] for d in tour.directions]
    # 2. captures: every condition rendered at exactly the same poses
    cap_file = folder / "captures.npz"
    if not cap_file.exists():
        t0 = time.perf_counter()
        log(f"rendering captures: {sum(map(len, poses))} poses x {len(spec.conditions) + 1} conditions")
        frames = {c: np.concatenate([render_crop(r, p, get_condition(c), spec.crop)
                                     for r, p in zip(tour.routes, poses)])
                  for c in ("clear",) + tuple(spec.conditions)}
        station = np.concatenate([tour.offsets[k] + r.project(p[:, 0], p[:, 1])[0]
                                  for k, (r, p) in enumerate(zip(tour.routes, poses))])
        clear = frames.pop("clear")
        caps = captures_from_arrays(clear, frames, pose=np.concatenate(poses), station=station,
                                    source=f"world:{spec.route}:{','.join(tour.directions)}")
        # a camera's eight bits: round(255 x), within 0.5 / 255 of the render
        # (tests/test_world_build.py); the certificate is about these stored frames
        write_captures(cap_file, caps, dtype=np.uint8)
        timings["captures_s"] = time.perf_counter() - t0
    # 3. students
    for st in spec.students:
        out = folder / f"{st.name}.pt"
        if out.exists():
            continue
        t0 = time.perf_counter()
        log(f"training {st.name} ({st.train.arch}) on {', '.join(st.train.conditions)}")
        sd, history = train_student(tour.routes, st.train, spec.crop, folder / st.name, params, log,
                                    loop=spec.loop)
        write_atomic(out, lambda f: torch.save(sd, f))
        _atomic_json(folder / f"{st.name}.history.json", history)
        timings[f"train_{st.name}_s"] = time.perf_counter() - t0
    # 4. closed loop: every student in clear and every condition, three laps each
    loop_file = folder / "closedloop.json"
    record = _read_json(loop_file) if loop_file.exists() else {}
    if not laps_current(record):  # laps of another arithmetic: driven again
        if record.get("cases"):
            log(f"closed-loop laps of {folder.name} were not driven in {PRECISION}: driving them again")
        record = {"cases": {}}
    record["precision"] = PRECISION
    record["reproducibility_margin_m"] = REPRODUCIBILITY_MARGIN_M
    budget = cte_budget(params=params)
    for st in spec.students:
        network = load_student(st, folder)
        for cond in ("clear",) + tuple(spec.conditions):
            key = f"{st.name}/{cond}"
            if key in record["cases"]:
                continue
            t0 = time.perf_counter()
            laps, where = drive_case(spec, network, cond)
            record["cases"][key] = case_record(st.name, cond, laps, where, params.dt,
                                               time.perf_counter() - t0)
            timings[f"closedloop_{key}_s"] = record["cases"][key]["seconds"]
            _atomic_json(loop_file, record)  # after every case: a killed build keeps it
            c = record["cases"][key]
            log(f"closed loop {key}: {c['verdict']}, worst |CTE| "
                f"{c['worst_cte_m'] / FEET:.2f} ft ({c['worst_cte_after_1s_m'] / FEET:.2f} ft after 1 s)"
                if c["worst_cte_after_1s_m"] is not None else
                f"closed loop {key}: {c['verdict']}, worst |CTE| {c['worst_cte_m'] / FEET:.2f} ft")
    record["budget_m"] = budget
    _atomic_json(loop_file, record)
    tfile = folder / "timings.json"
    done = _read_json(tfile) if tfile.exists() else {}
    done.update(timings)
    _atomic_json(tfile, done)
    return record


def _read_json(path: Path):
    """A JSON file of the build folder: a regular file within the text cap, nested at most
    MAX_NESTING deep (checked before it is parsed); a ValueError otherwise."""
    return load_json_text(read_input_text(path, "world study file", TEXT_CAP), str(path))


def _max_or_none(values):
    vals = [v for v in values if v is not None]
    return max(vals) if vals else None


def laps_current(record: dict) -> bool:
    """Whether a closed-loop record's laps were driven as this builder drives them."""
    return isinstance(record, dict) and record.get("precision") == PRECISION


def load_student(st: StudentSpec, folder: Path):
    """The trained student ``st`` of the study in ``folder`` as the closed loop drives it:
    the float64 :class:`sensopt.network.model.Network` (weights_only state dict)."""
    return load_network(folder / f"{st.name}.pt", st.train.arch)


def drive_case(spec: WorldSpec, network, condition: str, max_steps: int | None = None):
    """The laps of one closed-loop case as the builder drives them: ``network`` (the float64
    student, :func:`load_student`) seeing ``condition``, the study's ``laps`` start offsets in
    every direction of its tour, its loop and its budget. ``max_steps`` cuts every lap short
    (for checks that re-drive the start of a lap). Returns (laps, direction of each lap)."""
    params = spec.params
    budget = cte_budget(params=params)
    laps, where = [], []
    for d, route in zip(spec.tour.directions, spec.tour.routes):
        policy = student_policy(route, network, spec.crop, condition)
        laps += drive(route, policy, start_states(route, LAP_OFFSETS[: spec.laps]), params,
                      budget=budget, loop=spec.loop, max_steps=max_steps)
        where += [d] * spec.laps
    return laps, where


def case_record(student: str, condition: str, laps, where, dt: float, seconds: float) -> dict:
    """The closedloop.json entry of one case: per lap its verdict, its margin to the budget
    (m, signed), worst |CTE| (with and without the first second), fail step and steps; the
    case's verdict (:func:`.closedloop.case_verdict`) and the traces to 1e-6 m. ``passed``:
    every lap passed in this drive, the margins aside."""
    return {
        "student": student, "condition": condition,
        "passed": bool(all(r.passed for r in laps)),
        "verdict": case_verdict(r.verdict for r in laps),
        "laps": [{"direction": d, "passed": bool(r.passed), "verdict": r.verdict,
                  "margin_m": float(r.margin), "worst_cte_m": float(r.worst_cte),
                  "worst_cte_after_1s_m": worst_cte_after(r.cte, r.fail_step, dt),
                  "fail_step": r.fail_step, "steps": int(r.steps)} for d, r in zip(where, laps)],
        "worst_cte_m": float(max(r.worst_cte for r in laps)),
        "worst_cte_after_1s_m": _max_or_none(worst_cte_after(r.cte, r.fail_step, dt) for r in laps),
        "traces": [np.round(r.cte, TRACE_DECIMALS).tolist() for r in laps],
        "seconds": seconds,
    }


def manifest(spec: WorldSpec, folder: Path, digest: str) -> dict:
    files = ["expert.npz", "captures.npz", "closedloop.json"] + [f"{s.name}.pt" for s in spec.students]
    tfile = folder / "timings.json"
    return {"digest": digest, "spec": spec.as_dict(),
            "files": {f: file_sha256(folder / f) for f in files},
            "build_seconds": _read_json(tfile) if tfile.exists() else {},
            "torch": torch.__version__, "threads": torch.get_num_threads()}
