"""The studies that ship in studies/ are what the builder makes (checked in part): the
expert's laps, the captures and the start of every closed-loop lap, re-made here."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from sensopt.captures import read_captures
from sensopt.study import build_study, load_study, shipped_folder, spec_digest
from sensopt.world.build import _load_module, expert_lap
from sensopt.world.closedloop import LAP_OFFSETS, drive, start_states, student_policy
from sensopt.world.conditions import get_condition
from sensopt.world.render import render_crop
from sensopt.world.vehicle import cte_budget

STUDIES = ("highway", "arterial")
REDRIVE_TICKS = 25  # the first five seconds of a lap: the start offset and the first recovery


def shipped(name):
    config = load_study(name)
    folder = shipped_folder(config)
    if not (folder / "manifest.json").exists():
        pytest.skip(f"no shipped {name} study")
    return config, folder


@pytest.mark.parametrize("name", STUDIES)
def test_shipped_copy_matches_its_config_and_is_used(name):
    config, folder = shipped(name)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["digest"] == spec_digest(config.spec)
    built = build_study(config, log=lambda m: pytest.fail(f"rebuilt: {m}"))
    assert built.folder == folder
    assert set(built.closed_loop["cases"]) == {f"{s.name}/{c}" for s in config.spec.students
                                               for c in ("clear",) + config.spec.conditions}
    assert config.spec.tour.directions == ("forward", "reverse")


@pytest.mark.parametrize("name", STUDIES)
def test_expert_laps_are_reproduced_bit_for_bit(name):
    config, folder = shipped(name)
    spec = config.spec
    with np.load(folder / "expert.npz") as z:
        for d, route in zip(spec.tour.directions, spec.tour.routes):
            assert np.array_equal(expert_lap(spec, spec.params, route), z[d]), d


@pytest.mark.parametrize("name", STUDIES)
@pytest.mark.parametrize("condition", ["clear", "fog", "night", "low_sun"])
def test_captures_are_reproduced_bit_for_bit(name, condition):
    config, folder = shipped(name)
    spec = config.spec
    caps = read_captures(folder / "captures.npz")
    with np.load(folder / "captures.npz") as z:
        stored = z[condition]
    assert stored.dtype == np.uint8
    k, _ = spec.tour.split(caps.station)
    for loop, route in enumerate(spec.tour.routes):
        rows = np.flatnonzero(k == loop)
        idx = rows[[0, len(rows) // 2, -1]]
        again = render_crop(route, caps.pose[idx], get_condition(condition), spec.crop)
        assert np.array_equal(np.rint(again * 255.0).astype(np.uint8), stored[idx])


@pytest.mark.parametrize("name", STUDIES)
def test_closed_loop_laps_are_reproduced(name):
    """The first REDRIVE_TICKS of every lap of one case per student, driven again as the
    builder drove them (float32 module), match the stored traces (kept to 0.1 mm)."""
    config, folder = shipped(name)
    spec = config.spec
    record = json.loads((folder / "closedloop.json").read_text())
    torch.manual_seed(0)
    for st, cond in zip(spec.students, ("clear", spec.conditions[0])):
        case = record["cases"][f"{st.name}/{cond}"]
        model = _load_module(st, folder)
        traces = iter(case["traces"])
        for d, route in zip(spec.tour.directions, spec.tour.routes):
            policy = student_policy(route, model, spec.crop, cond, dtype=torch.float32)
            laps = drive(route, policy, start_states(route, LAP_OFFSETS[: spec.laps]), spec.params,
                         budget=cte_budget(params=spec.params), loop=spec.loop, max_steps=REDRIVE_TICKS)
            for lap in laps:
                want = next(traces)[: REDRIVE_TICKS + 1]
                assert np.round(lap.cte, 4).tolist()[: len(want)] == want, (st.name, cond, d)
