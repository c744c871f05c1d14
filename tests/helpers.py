"""Small assertions shared by several test modules."""
from __future__ import annotations

import pytest


#: the tiny student and capture set the command-line tests certify (3 poses, 2 conditions)
CLI_ARCH = "student:c=2,2;k=3,3;s=2,2;fc=4;in=3x9x11"


def state_dict(arch: str, seed: int = 0) -> dict:
    """Random weights of the layout of ``arch`` (a student spec), reproducible by ``seed``."""
    import torch

    from sensopt.architecture import parse_arch

    gen = torch.Generator().manual_seed(seed)
    return {k: torch.randn(shape, generator=gen) * 0.6
            for k, shape in parse_arch(arch).state_dict_layout().items()}


def cli_inputs(folder) -> dict:
    """A random tiny student (``CLI_ARCH``) and 3 poses of fog and night captures in
    ``folder``: ``{"model", "captures", "dir", "arch"}``."""
    from pathlib import Path

    import numpy as np
    import torch

    from sensopt.captures import captures_from_arrays, write_captures

    folder = Path(folder)
    rng = np.random.default_rng(3)
    clear = rng.uniform(size=(3, 3, 9, 11))
    conds = {"fog": np.clip(0.6 * clear + 0.4 * 0.8, 0, 1),
             "night": np.clip(0.2 * clear + rng.normal(0, 0.02, clear.shape), 0, 1)}
    caps = folder / "caps.npz"
    write_captures(caps, captures_from_arrays(clear, conds, station=np.arange(3) * 5.0))
    model = folder / "student.pt"
    torch.save(state_dict(CLI_ARCH), model)
    return {"model": model, "captures": caps, "dir": folder, "arch": CLI_ARCH}


def one_line_error(match: str, fn, *args, exc=ValueError, **kwargs) -> str:
    """``fn(*args, **kwargs)`` raises ``exc`` with a one-line message containing ``match``."""
    with pytest.raises(exc) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert match in msg, f"{match!r} not in {msg!r}"
    return msg


def build_tiny_study(root, name: str, text: str, train=None):
    """Write ``text`` as ``root/NAME.toml`` and build that study in ``root/cache``; with
    ``train``, it stands in for ``train_student`` (students made by hand). (config, built)."""
    import pytest

    import sensopt.world.build as wb
    from sensopt.study import build_study, load_study

    toml = root / f"{name}.toml"
    toml.write_text(text)
    config = load_study(toml)
    with pytest.MonkeyPatch.context() as mp:
        if train is not None:
            mp.setattr(wb, "train_student", train)
        return config, build_study(config, cache=root / "cache", log=lambda m: None)
