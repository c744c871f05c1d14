"""Training students in the world: behaviour cloning on expert labels, then DAgger.

Behaviour cloning renders the route at perturbed poses (lateral and heading offsets
around the centreline) in every training condition and fits the student to the
pure-pursuit expert's command there. Each DAgger round lets the current student drive one
lap per training condition with beta-mixing (the executed command is
``beta * expert + (1 - beta) * student``, beta halving every round), labels every visited
pose with the teacher (:func:`.expert.teacher`: a function of the pose, so of the image), aggregates, and fine-tunes from the previous round's weights at a
reduced learning rate (the warm start the seed paper found necessary).

Resumable: the weights after behaviour cloning and after every round are saved in the
work folder together with the poses gathered so far; a rerun continues from the last
finished stage. Seeded and deterministic on a given machine and thread count.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..network.architecture import parse_arch
from ..core.params import TEXT_CAP, check_input_file, read_input_text
from ..core.storage import load_json_text, write_atomic, write_npz, write_text
from .conditions import get_condition
from .expert import teacher
from .render import CropSpec, render_crop
from .roads import Route
from .plant import LoopSpec, Plant
from .vehicle import VehicleParams


@dataclass(frozen=True)
class TrainSpec:
    arch: str
    conditions: tuple = ("clear",)
    seed: int = 0
    bc_poses: int = 1200  # perturbed poses for behaviour cloning (each rendered per condition)
    lateral_m: float = 0.8  # perturbation spread (uniform, +/-)
    heading_deg: float = 8.0
    epochs: int = 12
    lr: float = 2e-3
    batch: int = 64
    dagger_rounds: int = 2
    dagger_epochs: int = 5
    dagger_lr_factor: float = 0.3
    beta0: float = 0.5
    reset_cte_m: float = 1.5  # a DAgger rollout further off than this restarts on the centreline

    def validate(self, crop: CropSpec) -> None:
        arch = parse_arch(self.arch)
        W, H = crop.size
        if tuple(arch.input_shape) != (3, H, W):
            raise ValueError(f"student {self.arch!r} takes {arch.input_shape[2]}x{arch.input_shape[1]} "
                             f"crops but the camera crop is {W}x{H}")
        for c in self.conditions:
            get_condition(c)
        if not self.conditions:
            raise ValueError("a student needs at least one training condition")
        for name in ("bc_poses", "epochs", "batch"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1")


def perturbed_poses(route: Route, n: int, spec: TrainSpec, rng: np.random.Generator) -> np.ndarray:
    s = rng.uniform(0, route.length, n)
    x, y, psi, _ = route.centre(s)
    u = rng.uniform(-spec.lateral_m, spec.lateral_m, n)
    dpsi = np.deg2rad(rng.uniform(-spec.heading_deg, spec.heading_deg, n))
    return np.stack([x - u * np.sin(psi), y + u * np.cos(psi), psi + dpsi], axis=1)


class _Data:
    """Poses and their expert labels; images rendered per training condition on demand."""

    def __init__(self, spec, crop, params, loop=None):
        self.spec, self.crop, self.params, self.loop = spec, crop, params, loop
        self.poses = np.zeros((0, 3))
        self.images = torch.zeros((0,) + (3, crop.size[1], crop.size[0]))
        self.labels = torch.zeros(0)

    def add(self, route, poses: np.ndarray, conditions=None, labels=None):
        """Add poses on ``route`` rendered in ``conditions`` (default: every training
        condition), with the teacher's labels (default: computed here)."""
        labels = teacher(route, poses, self.params, self.loop) if labels is None else labels
        imgs, lab = [], []
        for c in conditions or self.spec.conditions:
            for i in range(0, len(poses), 256):
                imgs.append(torch.as_tensor(
                    render_crop(route, poses[i:i + 256], get_condition(c), self.crop),
                    dtype=torch.float32))
            lab.append(torch.as_tensor(labels, dtype=torch.float32))
        self.poses = np.concatenate([self.poses, poses])
        self.images = torch.cat([self.images] + imgs)
        self.labels = torch.cat([self.labels] + lab)


def _fit(model, data: _Data, epochs: int, lr: float, batch: int, seed: int) -> float:
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)
    loss = torch.tensor(0.0)
    for _ in range(epochs):
        order = torch.randperm(len(data.labels), generator=gen)
        for i in range(0, len(order), batch):
            idx = order[i:i + batch]
            loss = torch.mean((model(data.images[idx]) - data.labels[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
    return float(loss.detach())


def _rollout(route, model, condition, beta, params, spec, crop, steps, loop=None):
    """One beta-mixed lap through the study's loop (latency, actuator, vehicle); returns the
    visited poses and the teacher's labels there (and the teacher is what is mixed in)."""
    plant = Plant(loop or LoopSpec.ideal(1.0 / params.dt), params)
    ps = plant.start([[float(np.asarray(v).reshape(-1)[0]) for v in route.centre(0.0)[:3]]])
    visited, labels = [], []
    cond = get_condition(condition)
    for _ in range(steps):
        state = ps.pose
        visited.append(state[0].copy())
        with torch.no_grad():
            img = torch.as_tensor(render_crop(route, state, cond, crop), dtype=torch.float32)
            student = model(img).numpy().astype(np.float64).reshape(-1)
        expert = teacher(route, state, params, loop)
        labels.append(float(expert[0]))
        ps = plant.step(ps, beta * expert + (1 - beta) * student)
        _, cte, _, _ = route.project(ps.pose[:, 0], ps.pose[:, 1])
        if abs(float(cte[0])) > spec.reset_cte_m:  # off the road: restart on the centreline here
            st, _, _, _ = route.project(ps.pose[:, 0], ps.pose[:, 1])
            x, y, psi, _ = route.centre(st)
            ps = plant.start(np.stack([x, y, psi], axis=1))
    return np.array(visited), np.array(labels)


LABELS = "labels:"  # gathered-poses key prefix of the expert's labels at those poses
ALL = "all"  # the behaviour-cloning poses' key: rendered in every training condition


def _key(route_index: int, what: str) -> str:
    """Gathered-poses key: the first route's keys are bare (``all``, a condition), the
    others' carry the route's index (``1:all``, ``1:fog``)."""
    return what if route_index == 0 else f"{route_index}:{what}"


def _unkey(key: str):
    head, sep, tail = key.partition(":")
    return (int(head), tail) if sep and head.isdigit() else (0, key)


def train_student(routes, spec: TrainSpec, crop: CropSpec, workdir, params=VehicleParams(),
                  log=None, loop=None) -> tuple[dict, list]:
    """Train (or resume) a student on ``routes`` (a Route, or the routes of a study's tour:
    the behaviour-cloning poses are shared out between them, and every DAgger round drives
    each of them in every training condition); returns its state dict and a per-stage
    history."""
    log = log or (lambda m: None)
    spec.validate(crop)
    routes = (routes,) if isinstance(routes, Route) else tuple(routes)
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    arch = parse_arch(spec.arch)
    torch.manual_seed(spec.seed)
    model = arch.torch_module()
    rng = np.random.default_rng(spec.seed)
    data = _Data(spec, crop, params, loop)
    history: list = []
    stages = ["bc"] + [f"dagger{r + 1}" for r in range(spec.dagger_rounds)]
    share = [spec.bc_poses // len(routes) + (i < spec.bc_poses % len(routes)) for i in range(len(routes))]
    for k, stage in enumerate(stages):
        ckpt, gathered, summary = work / f"{stage}.pt", work / f"{stage}-poses.npz", work / f"{stage}.json"
        bc = [perturbed_poses(r, n, spec, rng) for r, n in zip(routes, share)] if k == 0 else None
        if ckpt.exists() and gathered.exists() and summary.exists():  # finished earlier
            for f in (gathered, ckpt):
                check_input_file(f, "training checkpoint")
            with np.load(gathered, allow_pickle=False) as z:
                seen = 1 + max(_unkey(key)[0] for key in z.files)
                if seen > len(routes):
                    raise ValueError(f"{gathered}: poses gathered on {seen} routes, but training on "
                                     f"{len(routes)}; use a fresh work folder")
                for key in z.files:
                    if not key.startswith(LABELS):
                        i, c = _unkey(key)
                        labels = z[LABELS + key] if LABELS + key in z.files else None
                        data.add(routes[i], z[key], None if c == ALL else [c], labels)
            model.load_state_dict(torch.load(ckpt, map_location="cpu", weights_only=True))
            history.append(load_json_text(read_input_text(summary, "training record", TEXT_CAP), str(summary)))
            log(f"  {stage}: resumed")
            continue
        new = {}
        if k == 0:
            for i, (route, poses) in enumerate(zip(routes, bc)):
                key = _key(i, ALL)
                new[key], new[LABELS + key] = poses, teacher(route, poses, params, loop)
                data.add(route, poses, None, new[LABELS + key])
        else:
            beta = spec.beta0 * 0.5 ** (k - 1)
            for i, route in enumerate(routes):
                steps = int(round(route.length / (params.speed * params.dt)))
                for c in spec.conditions:  # each rollout sees its own condition
                    key = _key(i, c)
                    new[key], new[LABELS + key] = _rollout(route, model, c, beta, params, spec, crop,
                                                           steps, loop)
                    data.add(route, new[key], [c], new[LABELS + key])
        epochs = spec.epochs if k == 0 else spec.dagger_epochs
        lr = spec.lr if k == 0 else spec.lr * spec.dagger_lr_factor
        loss = _fit(model, data, epochs, lr, spec.batch, spec.seed + k)
        entry = {"stage": stage, "poses": int(len(data.poses)), "frames": int(len(data.labels)),
                 "final_batch_mse": loss}
        history.append(entry)
        write_npz(gathered, compressed=False, **new)
        write_text(summary, json.dumps(entry))
        state = model.state_dict()
        write_atomic(ckpt, lambda f: torch.save(state, f))  # written last: marks the stage finished
        log(f"  {stage}: {entry['frames']} frames, batch mse {loss:.2e}")
    sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
    return sd, history


__all__ = ["TrainSpec", "perturbed_poses", "train_student"]
