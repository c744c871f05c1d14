"""The disturbance family: x_p(s) = clear_p + s (cond_p - clear_p), s in [0, 1]."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from .errors import SensoptError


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
