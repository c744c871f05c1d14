"""Small assertions shared by several test modules."""
from __future__ import annotations

import pytest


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
