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
    closedloop.json   per student and condition: the laps of every direction, pass/fail, worst |CTE|
    manifest.json     the config digest and the hashes of every file (written last)
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..captures import captures_from_arrays, write_captures
from ..provenance import file_sha256
from ..params import TEXT_CAP, check_input_file, read_input_text
from ..storage import load_json_text, write_atomic, write_npz, write_text
from .closedloop import LAP_OFFSETS, drive, expert_policy, start_states, student_policy, worst_cte_after
from .conditions import CONDITIONS, get_condition
from .plant import LoopSpec
from .render import CropSpec, render_crop
from .roads import Tour, get_route
from .training import TrainSpec, train_student
from .vehicle import VehicleParams, cte_budget

FEET = 0.3048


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
            from .expert import PREVIEW_LOOKAHEAD_S, PREVIEW_S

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
    record = _read_json(loop_file) if loop_file.exists() else {"cases": {}}
    budget = cte_budget(params=params)
    for st in spec.students:
        model = _load_module(st, folder)
        for cond in ("clear",) + tuple(spec.conditions):
            key = f"{st.name}/{cond}"
            if key in record["cases"]:
                continue
            t0 = time.perf_counter()
            laps, where = [], []
            for d, route in zip(tour.directions, tour.routes):
                policy = student_policy(route, model, spec.crop, cond, dtype=torch.float32)
                laps += drive(route, policy, start_states(route, LAP_OFFSETS[: spec.laps]), params,
                              budget=budget, loop=spec.loop)
                where += [d] * spec.laps
            timings[f"closedloop_{key}_s"] = time.perf_counter() - t0
            record["cases"][key] = {
                "student": st.name, "condition": cond,
                "passed": bool(all(r.passed for r in laps)),
                "laps": [{"direction": d, "passed": bool(r.passed), "worst_cte_m": float(r.worst_cte),
                          "worst_cte_after_1s_m": worst_cte_after(r.cte, r.fail_step, params.dt),
                          "fail_step": r.fail_step, "steps": int(r.steps)} for d, r in zip(where, laps)],
                "worst_cte_m": float(max(r.worst_cte for r in laps)),
                "worst_cte_after_1s_m": _max_or_none(worst_cte_after(r.cte, r.fail_step, params.dt)
                                                     for r in laps),
                "traces": [np.round(r.cte, 4).tolist() for r in laps],
                "seconds": time.perf_counter() - t0,
            }
            _atomic_json(loop_file, record)  # after every case: a killed build keeps it
            c = record["cases"][key]
            log(f"closed loop {key}: {'pass' if c['passed'] else 'FAIL'}, worst |CTE| "
                f"{c['worst_cte_m'] / FEET:.2f} ft ({c['worst_cte_after_1s_m'] / FEET:.2f} ft after 1 s)"
                if c["worst_cte_after_1s_m"] is not None else
                f"closed loop {key}: {'pass' if c['passed'] else 'FAIL'}, worst |CTE| "
                f"{c['worst_cte_m'] / FEET:.2f} ft")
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


def _load_module(st: StudentSpec, folder: Path):
    from ..architecture import parse_arch

    model = parse_arch(st.train.arch).torch_module()
    check_input_file(folder / f"{st.name}.pt", "world study file")
    model.load_state_dict(torch.load(folder / f"{st.name}.pt", map_location="cpu", weights_only=True))
    model.eval()
    return model


def manifest(spec: WorldSpec, folder: Path, digest: str) -> dict:
    files = ["expert.npz", "captures.npz", "closedloop.json"] + [f"{s.name}.pt" for s in spec.students]
    tfile = folder / "timings.json"
    return {"digest": digest, "spec": spec.as_dict(),
            "files": {f: file_sha256(folder / f) for f in files},
            "build_seconds": _read_json(tfile) if tfile.exists() else {},
            "torch": torch.__version__, "threads": torch.get_num_threads()}
