"""A small deterministic synthetic study: procedural road crops and a student trained on them.

It predates the built-in lane-keeping world (``sensopt.sim``) and stays as a quick,
analytic check of the whole chain (``sensopt demo --study synthetic``). It is *not* a
renderer of record: the road is drawn analytically in the student's crop (a pinhole
camera 1.5 m above a flat road, 90 deg FOV, full-frame rows 240:450 area-sampled to the
crop size) and the conditions are simple image models (fog: distance attenuation towards
an airlight; night: dark ambient, a headlight pool and bright paint; low sun: shadow bands
and a warm tint). The student is trained for a few seconds on clear crops to imitate a
lane-keeping controller. Verdicts on it exercise the pipeline; they say nothing about any
real vehicle.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..captures.record import captures_from_arrays
from ..core.params import require_memory
from ..core.provenance import spec_digest
from ..network.architecture import from_state_dict, parse_arch

CONDITIONS = ("fog", "night", "low_sun")


@dataclass(frozen=True)
class SyntheticSpec:
    poses: int = 60
    seed: int = 0
    size: tuple = (84, 28)  # W x H
    conditions: tuple = CONDITIONS
    supersample: int = 3
    fog_density: float = 0.045  # 1/m
    night_ambient: float = 0.10
    sun_shadow: float = 0.45  # light left in shadow
    train_frames: int = 1536
    train_epochs: int = 12
    arch: str = "s_clear_84x28"

    def validate(self) -> None:
        """Raise ValueError naming the first setting that cannot be built."""
        ints = ("poses", "seed", "supersample", "train_frames", "train_epochs")
        for name in ints:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or (v < 1 and name != "seed"):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name in ("fog_density", "night_ambient", "sun_shadow"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not v >= 0:
                raise ValueError(f"{name} must be a nonnegative number, got {v!r}")
        unknown = [c for c in self.conditions if c not in CONDITIONS]
        if unknown or not self.conditions:
            raise ValueError(f"conditions must be a non-empty subset of {', '.join(CONDITIONS)}; "
                             f"got {list(self.conditions)}")
        if len(self.size) != 2 or not all(isinstance(v, int) and v > 0 for v in self.size):
            raise ValueError(f"size must be [W, H] in pixels, got {list(self.size)}")
        # render() peaks at about 4.1 (night; clear: 2.4) float64 RGB arrays of every
        # frame's supersampled pixels (measured); the frames kept are float64 RGB crops
        W, H = self.size
        pixels = W * self.supersample * H * self.supersample * 3
        for name, peak, kept in (("poses", 5, 1 + len(self.conditions)), ("train_frames", 3, 1)):
            n = getattr(self, name)
            require_memory(f"{name} {n} (rendered at {W}x{H}, supersample {self.supersample})",
                           8 * (peak * pixels + kept * 3 * W * H) * n, ValueError)
        arch = parse_arch(self.arch)
        W, H = self.size
        if tuple(arch.input_shape) != (3, H, W):
            raise ValueError(f"size {W}x{H} does not match the student {self.arch!r}, which takes "
                             f"{arch.input_shape[2]}x{arch.input_shape[1]} RGB crops")

    def digest(self) -> str:
        return spec_digest(self)


@dataclass(frozen=True)
class Scene:
    """Per frame: lateral offset e (m, left +), heading error psi (rad), curvature k (1/m), station (m)."""

    e: np.ndarray
    psi: np.ndarray
    kappa: np.ndarray
    station: np.ndarray = field(default=None)


def route_scenes(n: int, rng: np.random.Generator, spread: float = 1.0) -> Scene:
    station = np.sort(rng.uniform(0, 2000, n)) if spread > 1 else np.linspace(0, 8.9408 * 1.6 * n, n)
    kappa = 0.012 * np.sin(station / 180.0) * (np.abs(np.sin(station / 410.0)) > 0.35)
    e = spread * 0.25 * np.sin(station / 37.0) + rng.normal(0, 0.05 * spread, n)
    psi = spread * 0.02 * np.cos(station / 53.0) + rng.normal(0, 0.01 * spread, n)
    return Scene(e, psi, kappa, station)


def expert_steering(scene: Scene, wheelbase: float = 3.005, lookahead: float = 9.0) -> np.ndarray:
    """A pure-pursuit-like label in network units (fraction of 70 degrees)."""
    # lateral position of the lane centre at the look-ahead distance, vehicle frame
    y = -scene.e - scene.psi * lookahead + scene.kappa * lookahead ** 2 / 2
    delta = np.arctan(2 * wheelbase * y / lookahead ** 2)
    return delta / np.deg2rad(70.0)


def _ground(size, ss):
    """Ground coordinates (distance z, lateral x) of the supersample points of the crop."""
    W, H = size
    f, cx, h = 320.0, 320.0, 1.5
    rows = 240 + (np.arange(H * ss) + 0.5) * (210.0 / (H * ss))
    cols = (np.arange(W * ss) + 0.5) * (640.0 / (W * ss))
    z = f * h / (rows - 240.0)
    x = (cols[None, :] - cx) * z[:, None] / f
    return np.broadcast_to(z[:, None], x.shape), x


def render(scene: Scene, spec: SyntheticSpec, condition: str = "clear") -> np.ndarray:
    """Frames (n, 3, H, W) in [0, 1] for every frame of the scene."""
    W, H = spec.size
    ss = spec.supersample
    z, x = _ground(spec.size, ss)
    e, psi, k = (v[:, None, None] for v in (scene.e, scene.psi, scene.kappa))
    st = (scene.station if scene.station is not None else np.zeros(len(scene.e)))[:, None, None]
    # lateral coordinate relative to the lane centre at each ground point
    u = x[None] + e + psi * z[None] - k * z[None] ** 2 / 2
    grass = np.array([0.23, 0.42, 0.17])
    asphalt = np.array([0.36, 0.36, 0.38])
    white, yellow = np.array([0.92, 0.92, 0.90]), np.array([0.90, 0.75, 0.15])
    img = np.where((np.abs(u + 1.75) < 3.5 + 0.6)[..., None], asphalt, grass)
    paint = np.zeros(u.shape, bool)
    for c, colour, dashed in ((-1.75 - 3.5 - 0.3, white, False), (-1.75 - 0.08, yellow, False),
                              (-1.75 + 0.08, yellow, False), (1.75, white, True),
                              (1.75 + 0.35, white, False)):
        on = np.abs(u - c) < 0.06
        if dashed:
            on &= ((z[None] + st) % 12.0) < 3.0
        img = np.where(on[..., None], colour, img)
        paint |= on
    zz = z[None, ..., None]
    if condition == "fog":
        t = np.exp(-spec.fog_density * zz)
        img = img * t + 0.78 * (1 - t)
    elif condition == "night":
        pool = 1.6 * np.exp(-((u - e) / (0.45 * z[None] + 0.8)) ** 2)[..., None] * np.exp(-zz / 22.0)
        gain = spec.night_ambient + pool * np.where(paint[..., None], 1.8, 1.0)
        img = img * gain * np.array([1.0, 0.97, 0.85])
    elif condition == "low_sun":
        bands = np.sin((z[None] + st) / 4.0 + 0.7 * u) > 0.1
        shade = np.where(bands, spec.sun_shadow, 1.0)[..., None]
        img = img * shade * np.array([1.15, 0.98, 0.78])
    elif condition != "clear":
        raise ValueError(f"unknown synthetic condition {condition!r}; choose from clear, {', '.join(CONDITIONS)}")
    img = np.clip(img, 0.0, 1.0)
    n = img.shape[0]
    img = img.reshape(n, H, ss, W, ss, 3).mean(axis=(2, 4))
    return np.ascontiguousarray(img.transpose(0, 3, 1, 2))


def build_captures(spec: SyntheticSpec):
    rng = np.random.default_rng(spec.seed)
    scene = route_scenes(spec.poses, rng)
    clear = render(scene, spec, "clear")
    conds = {c: render(scene, spec, c) for c in spec.conditions}
    pose = np.stack([scene.station, scene.e, scene.psi], axis=1)
    return captures_from_arrays(clear, conds, pose=pose, station=scene.station,
                                source=f"synthetic:{spec.digest()}")


def train_student(spec: SyntheticSpec):
    """A student of the seed family trained on clear synthetic crops (seeded, CPU)."""
    arch = parse_arch(spec.arch)
    rng = np.random.default_rng(spec.seed + 1)
    scene = route_scenes(spec.train_frames, rng, spread=2.0)
    x = torch.as_tensor(render(scene, spec, "clear"), dtype=torch.float32)
    y = torch.as_tensor(expert_steering(scene), dtype=torch.float32)
    torch.manual_seed(spec.seed)
    model = arch.torch_module()
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(spec.seed)
    for epoch in range(spec.train_epochs):
        order = torch.randperm(len(x), generator=gen)
        for i in range(0, len(x), 64):
            idx = order[i:i + 64]
            loss = torch.mean((model(x[idx]) - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
    sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
    return from_state_dict(sd, arch, name=f"synthetic_{spec.arch}"), sd
