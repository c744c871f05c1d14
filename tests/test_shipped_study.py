"""The studies that ship in studies/ are what the builder makes (checked in part): the
expert's laps, the captures and the start of every closed-loop lap, re-made here, on any
CPU and numeric path (the closed loop is float64; docs/closedloop.md)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from sensopt.captures import read_captures
from sensopt.study.studies import build_study, load_study, shipped_folder, spec_digest
from sensopt.sim.build import PRECISION, TRACE_DECIMALS, drive_case, expert_lap, load_student
from sensopt.sim.laps import REPRODUCIBILITY_MARGIN_M, case_verdict, lap_verdict
from sensopt.sim.conditions import get_condition
from sensopt.sim.render import render_crop
from sensopt.sim.vehicle import cte_budget

STUDIES = ("highway", "arterial")
REDRIVE_TICKS = 25  # the first five seconds of a lap: the start offset and the first recovery
# a stored trace is rounded to TRACE_DECIMALS; a re-drive may differ by that rounding plus
# the reproducibility margin (measured drift of the float64 loop: about 1e-12 m)
TRACE_TOL = 0.5 * 10.0 ** -TRACE_DECIMALS + REPRODUCIBILITY_MARGIN_M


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


# The expert's lap is float64 throughout, but which kernels compute it (numpy's SIMD
# dispatch, the C library's) depends on the CPU: re-driven on an AVX2 machine, the shipped
# laps (built on another CPU) differ from the stored ones by up to 1.4e-13 (m and rad), from
# about tick 230 on; the captures are rendered from the stored poses, so they are unaffected.
EXPERT_TOL = 1e-9


@pytest.mark.parametrize("name", STUDIES)
def test_expert_laps_are_reproduced(name):
    """The expert's laps, driven again, are the stored ones to float64 rounding (EXPERT_TOL)."""
    config, folder = shipped(name)
    spec = config.spec
    with np.load(folder / "expert.npz") as z:
        for d, route in zip(spec.tour.directions, spec.tour.routes):
            again = expert_lap(spec, spec.params, route)
            assert again.shape == z[d].shape, d
            assert np.max(np.abs(again - z[d])) <= EXPERT_TOL, d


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


def redrive_cases(spec):
    """(student, condition) of the re-driven cases: each student in clear or in the first
    condition, and the clear-trained student in it, whose laps leave the lane early."""
    a, b = spec.students[0], spec.students[1]
    return ((a, "clear"), (b, spec.conditions[0]), (a, spec.conditions[0]))


@pytest.mark.parametrize("name", STUDIES)
def test_closed_loop_laps_are_reproduced(name):
    """The first REDRIVE_TICKS of every lap of three cases, driven again as the builder
    drives them (the float64 student), match the stored traces within their rounding plus
    the reproducibility margin; a lap that ended within those ticks ends the same way
    (verdict, fail step, steps, margin)."""
    config, folder = shipped(name)
    spec = config.spec
    record = json.loads((folder / "closedloop.json").read_text())
    assert record["precision"] == PRECISION == "float64"
    for st, cond in redrive_cases(spec):
        case = record["cases"][f"{st.name}/{cond}"]
        laps, where = drive_case(spec, load_student(st, folder), cond, max_steps=REDRIVE_TICKS)
        assert len(laps) == len(case["traces"]) == len(case["laps"])
        for lap, d, trace, stored in zip(laps, where, case["traces"], case["laps"]):
            assert d == stored["direction"]
            want = np.asarray(trace[: REDRIVE_TICKS + 1])
            assert len(lap.cte) == len(want), (st.name, cond, d)
            assert np.max(np.abs(lap.cte - want)) <= TRACE_TOL, (st.name, cond, d)
            if stored["steps"] <= REDRIVE_TICKS:  # the whole lap was driven again
                assert (lap.verdict, lap.fail_step, lap.steps) == \
                    (stored["verdict"], stored["fail_step"], stored["steps"]), (st.name, cond, d)
                assert abs(lap.margin - stored["margin_m"]) <= REPRODUCIBILITY_MARGIN_M


@pytest.mark.parametrize("name", STUDIES)
def test_every_stored_lap_verdict_carries_its_margin(name):
    """Every lap of the closed-loop record has its margin to the budget (budget less the
    worst |CTE| of its trace, to the trace's rounding) and the verdict that margin gives;
    every case the verdict of its laps."""
    config, folder = shipped(name)
    record = json.loads((folder / "closedloop.json").read_text())
    budget = cte_budget(params=config.spec.params)
    assert record["budget_m"] == budget
    assert record["reproducibility_margin_m"] == REPRODUCIBILITY_MARGIN_M
    for key, case in record["cases"].items():
        for lap, trace in zip(case["laps"], case["traces"]):
            assert abs(lap["margin_m"] - (budget - np.max(np.abs(trace)))) <= 0.5 * 10.0 ** -TRACE_DECIMALS, key
            assert lap["verdict"] == lap_verdict(lap["passed"], lap["fail_step"], lap["margin_m"]), key
        assert case["verdict"] == case_verdict(lap["verdict"] for lap in case["laps"]), key


# Re-drives the start of a highway case in a fresh interpreter and prints, per lap, the
# trace and verdict, with the numeric path the child actually ran on.
_CHILD = r"""
import json, sys
import numpy as np
import torch
mkldnn, threads, ticks = sys.argv[1] == "1", int(sys.argv[2]), int(sys.argv[3])
torch.backends.mkldnn.enabled = mkldnn
torch.set_num_threads(threads)
from numpy._core import _multiarray_umath as umath
from sensopt.study.studies import load_study, shipped_folder
from sensopt.sim.build import drive_case, load_student
config = load_study("highway")
spec, folder = config.spec, shipped_folder(config)
laps = drive_case(spec, load_student(spec.students[0], folder), spec.conditions[0], max_steps=ticks)[0]
print(json.dumps({
    "path": {"threads": torch.get_num_threads(), "aten": torch.backends.cpu.get_cpu_capability(),
             "mkldnn": torch.backends.mkldnn.enabled,
             "numpy_simd": sorted(k for k in umath.__cpu_dispatch__ if umath.__cpu_features__.get(k))},
    "laps": [{"cte": lap.cte.tolist(), "verdict": lap.verdict, "fail_step": lap.fail_step,
              "steps": lap.steps, "margin": lap.margin} for lap in laps]}))
"""
NUMERIC_TICKS = 7  # the clear-trained student in fog leaves the lane at tick 6, 7 and 8
NUMERIC_TOL = 1e-9  # m; measured across these paths: about 1e-14 m over these ticks


def _cpu_flags() -> set:
    try:
        with open("/proc/cpuinfo") as f:
            return next((set(line.split(":", 1)[1].split()) for line in f if line.startswith("flags")), set())
    except OSError:
        return set()


def _numeric_paths() -> dict:
    """Two numeric paths unlike each other: every switch low (two threads, torch's default
    kernels, oneDNN off and capped at SSE4.1, MKL's COMPATIBLE path, OpenBLAS's Prescott
    kernels, numpy's SIMD dispatch off), and every switch high (one thread, torch's AVX2 or
    AVX-512 kernels where the CPU has them, oneDNN on, OpenBLAS's Haswell kernels)."""
    from numpy._core import _multiarray_umath as umath

    base = {k: v for k, v in os.environ.items()
            if not k.startswith(("OMP_", "MKL_", "OPENBLAS_", "ATEN_", "ONEDNN_", "DNNL_", "NPY_"))}
    simd = [k for k in umath.__cpu_dispatch__ if umath.__cpu_features__.get(k)]
    low = {**base, "OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2", "ATEN_CPU_CAPABILITY": "default",
           "ONEDNN_MAX_CPU_ISA": "SSE41", "MKL_CBWR": "COMPATIBLE", "OPENBLAS_CORETYPE": "Prescott",
           "OPENBLAS_NUM_THREADS": "1"}
    if simd:
        low["NPY_DISABLE_CPU_FEATURES"] = " ".join(simd)
    flags = _cpu_flags()
    high = {**base, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    if "avx512f" in flags:
        high["ATEN_CPU_CAPABILITY"] = "avx512"
    elif "avx2" in flags:
        high["ATEN_CPU_CAPABILITY"] = "avx2"
    if {"avx2", "fma"} <= flags:
        high["OPENBLAS_CORETYPE"] = "Haswell"
    return {"low": (low, ["0", "2"]), "high": (high, ["1", "1"])}


def test_lap_starts_agree_under_other_numeric_paths(tmp_path):
    """The start of the highway's laps (the clear-trained student in fog: two of each
    direction's three laps leave the lane by tick 7, the third is still in it), re-driven as
    the builder drives them in two fresh interpreters
    on two unlike numeric paths: the traces agree to 1e-9 m and every verdict, fail step and
    step count is the same. (A float32 student fails this: oneDNN off or capped moves these
    traces by 1-2 mm.)"""
    config, _ = shipped("highway")
    runs = {}
    for name, (env, args) in _numeric_paths().items():
        runs[name] = subprocess.Popen(
            [sys.executable, "-c", _CHILD, args[0], args[1], str(NUMERIC_TICKS)], env=env, cwd=tmp_path,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = {}
    for name, proc in runs.items():
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr[-2000:]
        out[name] = json.loads(stdout)
    low, high = out["low"], out["high"]
    assert low["path"]["threads"] == 2 and not low["path"]["mkldnn"] and low["path"]["aten"] == "DEFAULT"
    assert high["path"]["threads"] == 1 and high["path"]["mkldnn"]
    assert not low["path"]["numpy_simd"] or low["path"]["numpy_simd"] != high["path"]["numpy_simd"]
    assert len(low["laps"]) == len(high["laps"]) == 6
    verdicts = set()
    for a, b in zip(low["laps"], high["laps"]):
        assert (a["verdict"], a["fail_step"], a["steps"]) == (b["verdict"], b["fail_step"], b["steps"])
        assert np.max(np.abs(np.subtract(a["cte"], b["cte"]))) <= NUMERIC_TOL
        assert abs(a["margin"] - b["margin"]) <= NUMERIC_TOL
        verdicts.add(a["verdict"])
    assert verdicts == {"fail", "unfinished"}  # both outcomes are compared
