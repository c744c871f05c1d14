"""The disturbance family: x_p(s) = clear_p + s (cond_p - clear_p), s in [0, 1]."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from .core.errors import SensoptError


class FamilyError(SensoptError, ValueError):
    """A family that cannot be formed (one-line message)."""


@dataclass(frozen=True, eq=False)
class Family:
    """P segments from a clear frame towards one condition frame, in float64."""

    condition: str
    clear: torch.Tensor  # (P, C, H, W)
    cond: torch.Tensor  # (P, C, H, W)

    @property
    def P(self) -> int:
        return int(self.clear.shape[0])

    @property
    def delta(self) -> torch.Tensor:
        return self.cond - self.clear

    @property
    def vacuous(self) -> bool:
        """True when every segment is a single point (e.g. clear against clear)."""
        return bool(torch.equal(self.clear, self.cond))

    def images(self, s, poses=None) -> torch.Tensor:
        """Blends at strengths s: shape (P,) or (P, M) -> images (P*M, C, H, W).

        ``poses`` (index array) picks a subset of poses, matching the rows of s.
        """
        s = torch.as_tensor(np.asarray(s, dtype=np.float64), device=self.clear.device)
        clear, cond = self.clear, self.cond
        if poses is not None:
            idx = torch.as_tensor(np.asarray(poses), device=clear.device, dtype=torch.long)
            clear, cond = clear[idx], cond[idx]
        if s.dim() == 1:
            s = s[:, None]
        if s.shape[0] != clear.shape[0]:
            raise FamilyError(f"strength array has {s.shape[0]} rows for {clear.shape[0]} poses")
        if not torch.isfinite(s).all() or (s < 0).any() or (s > 1).any():
            raise FamilyError("strengths must be finite and in [0, 1]")
        w = s[:, :, None, None, None]
        # clear + s (cond - clear), written so that s = 0 and s = 1 give the frames exactly
        x = (1 - w) * clear[:, None] + w * cond[:, None]
        return x.reshape((-1,) + tuple(clear.shape[1:]))


def require_frames_match(frame_shape, network) -> None:
    """Frames must be exactly the network's input (C, H, W)."""
    if tuple(frame_shape) != tuple(network.input_shape):
        raise FamilyError(
            f"captures have frames of shape {tuple(frame_shape)} but the network takes "
            f"{tuple(network.input_shape)}"
        )


def ends(captures) -> dict:
    """The family's ends in a capture set: label -> frames, the clear frames (s = 0) and
    each condition's (s = 1)."""
    return {"the clear frames (s = 0)": captures.clear,
            **{f"the {n} frames (s = 1)": captures.conditions[n] for n in captures.condition_names}}


def require_finite_float32(network, frames, batch: int = 256) -> None:
    """Refuse a network whose float32 evaluation at the family's ends is not finite.

    ``frames``: label -> (P, C, H, W) arrays, the clear frames (s = 0) and each condition's
    (s = 1). The networks sensopt certifies run in float32 where they are deployed, and a
    float32 output that is NaN or inf at an end of the family (weights or activations
    beyond float32's range) would be certified in float64 as if it were finite. The check
    is one float32 forward pass per frame, ``batch`` frames at a time."""
    net32 = network.to(device=torch.device("cpu"), dtype=torch.float32)
    with torch.no_grad():
        for label, x in frames.items():
            x = np.asarray(x)
            for k in range(0, len(x), batch):
                y = net32.forward(torch.tensor(x[k:k + batch], dtype=torch.float32))
                if not torch.isfinite(y).all():
                    p = k + int(torch.nonzero(~torch.isfinite(y))[0, 0])
                    raise FamilyError(
                        f"the network's float32 output is not finite (NaN or inf) at pose {p} of "
                        f"{label}: weights or activations beyond float32's range; a float64 "
                        "certificate would not be about the network as it runs")


def make_family(clear, cond, condition: str = "cond", device=None) -> Family:
    """The family x_p(s) = clear_p + s (cond_p - clear_p) of ``condition`` over P poses
    (arrays (P, C, H, W) in [0, 1], checked), in float64 on ``device``."""
    clear_t = torch.tensor(np.asarray(clear, dtype=np.float64), device=device)
    cond_t = torch.tensor(np.asarray(cond, dtype=np.float64), device=device)
    if clear_t.dim() != 4 or clear_t.shape != cond_t.shape:
        raise FamilyError(
            f"clear {tuple(clear_t.shape)} and {condition} {tuple(cond_t.shape)} must both be (P,C,H,W)"
        )
    if clear_t.shape[0] == 0:
        raise FamilyError("the family has no poses (P = 0)")
    return Family(condition, clear_t, cond_t)
