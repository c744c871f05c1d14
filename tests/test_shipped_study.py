"""The highway study that ships in studies/highway is what the builder makes (checked in part)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from sensopt.captures import read_captures
from sensopt.study import build_study, load_study, shipped_folder, spec_digest
from sensopt.world.build import expert_lap
from sensopt.world.conditions import get_condition
from sensopt.world.render import render_crop
from sensopt.world.roads import get_route
from sensopt.world.vehicle import VehicleParams

CONFIG = load_study("highway")
FOLDER = shipped_folder(CONFIG)
pytestmark = pytest.mark.skipif(not (FOLDER / "manifest.json").exists(),
                                reason="no shipped highway study")


def test_shipped_copy_matches_its_config_and_is_used():
    manifest = json.loads((FOLDER / "manifest.json").read_text())
    assert manifest["digest"] == spec_digest(CONFIG.spec)
    built = build_study(CONFIG, log=lambda m: pytest.fail(f"rebuilt: {m}"))
    assert built.folder == FOLDER
    assert set(built.closed_loop["cases"]) == {f"{s.name}/{c}" for s in CONFIG.spec.students
                                               for c in ("clear",) + CONFIG.spec.conditions}


def test_expert_lap_is_reproduced_bit_for_bit():
    with np.load(FOLDER / "expert.npz") as z:
        shipped = z["poses"]
    assert np.array_equal(expert_lap(CONFIG.spec, VehicleParams()), shipped)


@pytest.mark.parametrize("condition", ["clear", "fog", "night", "low_sun"])
def test_captures_are_reproduced_bit_for_bit(condition):
    caps = read_captures(FOLDER / "captures.npz")
    idx = np.array([0, len(caps.pose) // 2, len(caps.pose) - 1])
    again = render_crop(get_route(CONFIG.spec.route), caps.pose[idx], get_condition(condition),
                        CONFIG.spec.crop)
    stored = caps.clear if condition == "clear" else caps.conditions[condition]
    assert np.array_equal(again.astype(np.float32).astype(np.float64), stored[idx])
