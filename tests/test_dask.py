"""Cases on a dask.distributed cluster: the same records, bit for bit, as the in-process run.

One cluster of 2 worker processes of 1 thread each serves the module (its address is the
scheduler); one test starts its own through ``--scheduler local``. Every number of the
result JSON is compared exactly, apart from what says how long or how a run went.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from sensopt import cli
from sensopt.captures import read_captures
from sensopt.certification.run import certify_models, certify_study
from sensopt.network import load_network
from sensopt.certification.options import CertifyOptions
from sensopt.network.architecture import parse_arch
from sensopt.results.records import findings
from helpers import CLI_ARCH, cli_inputs, one_line_error, state_dict


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    import logging

    from sensopt.core.workers import one_thread_env

    with one_thread_env() as env:
        lc = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                      dashboard_address=None, silence_logs=logging.ERROR, env=env)
    try:
        yield lc.scheduler_address
    finally:
        lc.close()


@pytest.fixture
def one_thread():
    """The in-process reference runs on one thread, as every worker does."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


@pytest.fixture
def tiny(tmp_path):
    f = cli_inputs(tmp_path)
    f["network"] = load_network(f["model"], parse_arch(f["arch"]))
    f["caps"] = read_captures(f["captures"])
    return f


OPTS = CertifyOptions(pieces=3)
#: small batches: the 3 poses x 6 pieces of a condition are 2 pose blocks (16 + 2 pairs)
BLOCKED = CertifyOptions(pieces=6, batch=2)


def test_pose_blocks_assemble_the_very_bounds_of_one_call(tiny, one_thread):
    """Initial bounds block by block (as the workers make them) equal one call's, bit for bit."""
    from sensopt.bounds import bound_family
    from sensopt.certification.cluster import blocks_of, plain_network, run_block
    from sensopt.certification.spec import CaseSpec
    from sensopt.family import make_family

    clear, cond = tiny["caps"].segment("fog")
    kw = CaseSpec.of(BLOCKED, clear.shape[0], window=None)  # crown, 6 pieces, batches of 2
    ranges = blocks_of(clear, cond, kw)
    assert ranges == [(0, 16), (16, 18)]
    assert blocks_of(clear, clear, kw) == []  # the clear row is a point: nothing to split
    plain = plain_network(tiny["network"])
    blocks = [run_block(plain, "fog", clear, cond, kw, st, en) for st, en in ranges]
    fam = make_family(clear, cond, "fog")
    one = bound_family(tiny["network"], fam, 6, "crown", batch=2)
    two = bound_family(tiny["network"], fam, 6, "crown", batch=2, blocks=blocks)
    for k in ("a", "b", "lo", "hi", "lin_lo", "lin_hi", "f0", "f1"):
        assert np.array_equal(getattr(one, k), getattr(two, k)), k
    assert one.margin == two.margin
    assert {k: v for k, v in one.stats.items() if k != "seconds"} == \
        {k: v for k, v in two.stats.items() if k != "seconds"}
    with pytest.raises(ValueError, match="cover 16 pairs of 18"):
        bound_family(tiny["network"], fam, 6, "crown", batch=2, blocks=blocks[:1])


def test_a_study_on_a_local_cluster_is_bit_identical_to_the_in_process_run(tiny, one_thread):
    pytest.importorskip("distributed")
    one = certify_study(tiny["network"], tiny["caps"], BLOCKED)
    two = certify_study(tiny["network"], tiny["caps"], BLOCKED.replace(scheduler="local", workers=2))
    assert two["provenance"]["parameters"]["scheduler"] == "local"
    assert two["provenance"]["parameters"]["workers"] == 2
    assert one["provenance"]["parameters"]["scheduler"] is None
    assert [c["condition"] for c in two["cases"]] == ["clear", "fog", "night"]
    assert [c["timings"].get("bounds_blocks") for c in two["cases"]] == [None, 2, 2]  # blocks ran
    assert json.dumps(findings(two)) == json.dumps(findings(one))  # every number, bit for bit
    # and the comparison sees a difference when there is one
    other = certify_study(tiny["network"], tiny["caps"], BLOCKED.replace(pieces=5))
    assert findings(other)["cases"] != findings(one)["cases"]


def test_finished_cases_are_written_as_they_arrive_and_a_rerun_resumes(tiny, cluster, one_thread):
    parts = tiny["dir"] / "r.parts"
    o = BLOCKED.replace(scheduler=cluster)

    def stop_after_one(msg):
        if ": " in msg and msg.split(": ")[1].split()[0] in ("certified", "violated", "inconclusive", "timeout"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        certify_study(tiny["network"], tiny["caps"], o, checkpoint=parts, log=stop_after_one)
    assert len(list(parts.glob("*.json"))) == 1  # the first finished case, written at once
    lines = []
    again = certify_study(tiny["network"], tiny["caps"], o, checkpoint=parts, log=lines.append)
    assert sum("resumed" in line for line in lines) == 1
    assert len(list(parts.glob("*.json"))) == 3
    # the scheduler is how, not what: an in-process run takes every case from the parts
    lines = []
    here = certify_study(tiny["network"], tiny["caps"], BLOCKED, checkpoint=parts, log=lines.append)
    assert sum("resumed" in line for line in lines) == 3
    assert findings(here)["cases"] == findings(again)["cases"]
    assert findings(certify_study(tiny["network"], tiny["caps"], BLOCKED))["cases"] == findings(again)["cases"]


def _models_study(root: Path, n: int) -> Path:
    f = cli_inputs(root)
    rows = []
    for seed in range(n):
        torch.save(state_dict(CLI_ARCH, seed), root / f"seed{seed}.pt")
        rows.append(f'[[models]]\npath = "seed{seed}.pt"\narch = "{CLI_ARCH}"\n')
    toml = root / "sweep.toml"
    toml.write_text(f'[inputs]\ncaptures = "{f["captures"].name}"\nconditions = ["fog", "night"]\n\n'
                    + "\n".join(rows) + "\n[certify]\npieces = 6\nbatch = 2\nwindow = \"off\"\n")
    return toml


def run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def test_a_models_study_through_dask_equals_the_in_process_run(tmp_path, cluster, capsys, one_thread):
    from sensopt.results.records import read_result

    toml = _models_study(tmp_path, 3)
    a, b = tmp_path / "here.json", tmp_path / "dask.json"
    common = ["certify", "--study", str(toml), "--quiet", "--fail-on", "never"]
    rc, out, err = run(common + ["--out", str(a)], capsys)
    assert rc == 0, err
    rc, out, err = run(common + ["--out", str(b), "--scheduler", cluster], capsys)
    assert rc == 0, err
    here, there = json.loads(a.read_text()), json.loads(b.read_text())
    assert [c["model"] + "/" + c["condition"] for c in there["cases"]] == [
        f"seed{s}/{c}" for s in range(3) for c in ("fog", "night")]
    assert there["provenance"]["parameters"]["scheduler"] == cluster
    assert [m["name"] for m in there["provenance"]["inputs"]["models"]] == ["seed0", "seed1", "seed2"]
    drop = {"integrity"}  # the seal covers the how fields too
    assert json.dumps(findings({k: v for k, v in there.items() if k not in drop})) == \
        json.dumps(findings({k: v for k, v in here.items() if k not in drop}))
    res = read_result(b)  # the one reader reads a study of many models
    assert res.case("seed1/night").condition == "night"
    assert not (tmp_path / "dask.json.parts").exists()  # the parts go once the result is written


def test_a_models_study_is_one_model_per_certify_study(tmp_path, one_thread):
    """certify_models of several networks: each model's cases as certify_study makes them."""
    from sensopt.network import Network

    f = cli_inputs(tmp_path)
    caps = read_captures(f["captures"])
    nets = [Network(load_network(f["model"], parse_arch(CLI_ARCH)).layers, (3, 9, 11), "a"),
            Network(tuple(_seeded(1)), (3, 9, 11), "b")]
    both = certify_models([(n, None) for n in nets], caps, OPTS, conditions=["fog"])
    alone = [certify_study(n, caps, OPTS, conditions=["fog"]) for n in nets]
    assert findings(both["cases"]) == findings([c for r in alone for c in r["cases"]])
    assert [m["name"] for m in both["provenance"]["inputs"]["models"]] == ["a", "b"]
    margins = [r["provenance"]["parameters"]["margin_a_priori"] for r in alone]
    assert [m["margin_a_priori"] for m in both["provenance"]["inputs"]["models"]] == margins
    assert both["provenance"]["parameters"]["margin_a_priori"] == max(margins)
    one_line_error("two models are named", certify_models, [(nets[0], None), (nets[0], None)], caps, OPTS,
                   conditions=["fog"])


def _seeded(seed):
    from sensopt.network import from_state_dict

    return from_state_dict(state_dict(CLI_ARCH, seed), parse_arch(CLI_ARCH)).layers


def test_workers_receive_plain_data_that_rebuilds_the_network_bit_for_bit(tiny):
    from sensopt.certification.cluster import network_from_plain, plain_network

    d = plain_network(tiny["network"])
    for kind, fields in d["layers"]:
        assert all(isinstance(v, (np.ndarray, tuple, int)) for v in fields.values()), (kind, fields)
    back = network_from_plain(d)
    assert back.fingerprint() == tiny["network"].fingerprint() and back.name == tiny["network"].name


def test_a_bad_scheduler_address_is_a_quick_one_line_error(tiny, monkeypatch, capsys):
    pytest.importorskip("distributed")
    import sensopt.certification.cluster as cl

    monkeypatch.setattr(cl, "CONNECT_TIMEOUT_S", 1.0)
    t0 = time.perf_counter()
    msg = one_line_error("cannot reach scheduler tcp://127.0.0.1:9", certify_study, tiny["network"],
                         tiny["caps"], OPTS.replace(scheduler="tcp://127.0.0.1:9"), exc=cl.ClusterError)
    assert time.perf_counter() - t0 < 15, msg
    rc, out, err = run(["certify", "--model", str(tiny["model"]), "--arch", CLI_ARCH, "--captures",
                        str(tiny["captures"]), "--pieces", "3", "--quiet", "--scheduler", "tcp://127.0.0.1:9"],
                       capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "tcp://127.0.0.1:9" in err, err


def _certify_on(tiny, address, capsys, limit_s: float = 15.0):
    """certify --scheduler ADDRESS in a thread: (rc, stderr, seconds); fails if it hangs."""
    import threading

    argv = ["certify", "--model", str(tiny["model"]), "--arch", CLI_ARCH, "--captures", str(tiny["captures"]),
            "--pieces", "3", "--quiet", "--scheduler", address]
    done = {}
    t0 = time.perf_counter()

    def certify():
        try:
            done["rc"] = cli.main(argv)
        except Exception as exc:  # noqa: BLE001 - the command would print a traceback
            done["raised"] = f"{type(exc).__name__}: {exc}"

    t = threading.Thread(target=certify, daemon=True)
    t.start()
    t.join(limit_s)
    assert not t.is_alive(), f"certify --scheduler {address} still runs after {limit_s} s"
    assert "raised" not in done, f"certify --scheduler {address} raised {done['raised']}"
    return done.get("rc"), capsys.readouterr().err, time.perf_counter() - t0


def test_a_scheduler_that_accepts_and_never_answers_times_out(tiny, monkeypatch, capsys):
    """A port that accepts the connection and never speaks: one line within the timeout
    (distributed's Client waited for its handshake forever)."""
    pytest.importorskip("distributed")
    import socket
    import threading

    import sensopt.certification.cluster as cl

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    held = []

    def accept():
        while True:
            try:
                held.append(server.accept()[0])
            except OSError:  # closed: the test is over
                return

    threading.Thread(target=accept, daemon=True).start()
    monkeypatch.setattr(cl, "CONNECT_TIMEOUT_S", 1.0)
    address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
    try:
        rc, err, seconds = _certify_on(tiny, address, capsys)
    finally:
        server.close()
        for c in held:
            c.close()
    assert rc == 2 and len(err.strip().splitlines()) == 1 and address in err, err
    assert "1 s" in err and seconds < 8, (seconds, err)


def test_a_scheduler_with_no_workers_is_a_one_line_error(tiny, monkeypatch, capsys):
    distributed = pytest.importorskip("distributed")
    import sensopt.certification.cluster as cl

    monkeypatch.setattr(cl, "CONNECT_TIMEOUT_S", 1.0)
    monkeypatch.setattr(cl, "WORKER_WAIT_S", 1.0, raising=False)  # (raising: the old code had none)
    with distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=":0") as empty:
        rc, err, seconds = _certify_on(tiny, empty.scheduler_address, capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "no workers after 1 s" in err and f"dask worker {empty.scheduler_address}" in err, err


def test_missing_dask_is_a_one_line_error_naming_the_extra(tiny, monkeypatch):
    from sensopt.certification.cluster import ClusterError

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    one_line_error("sensopt[dask]", certify_study, tiny["network"], tiny["caps"],
                   OPTS.replace(scheduler="local"), exc=ClusterError)


@pytest.mark.parametrize("value", ["", "tcp://a b", 3])
def test_a_bad_scheduler_option_names_it(value):
    from sensopt.core.params import ParameterError

    one_line_error("scheduler", CertifyOptions, scheduler=value, exc=ParameterError)


@pytest.mark.parametrize("edit, needle", [
    (lambda t: t.replace('path = "seed1.pt"', 'path = "seed1.pt"\nname = "seed0"'), "seed0"),
    (lambda t: t.replace('[inputs]', '[inputs]\nmodels = 3'), "models"),
    (lambda t: t.replace(f'arch = "{CLI_ARCH}"\n', '', 1), "arch"),
    (lambda t: t + "\n[study]\nname = 'x'\n", "demo"),
    (lambda t: t.replace("pieces = 6", "pieces = 0"), "pieces"),
])
def test_a_bad_models_study_is_a_one_line_error(tmp_path, capsys, edit, needle):
    toml = _models_study(tmp_path, 2)
    toml.write_text(edit(toml.read_text()))
    rc, out, err = run(["certify", "--study", str(toml), "--quiet"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and needle in err, err


def test_certify_needs_its_inputs_or_a_study(tiny, capsys):
    rc, out, err = run(["certify", "--arch", CLI_ARCH, "--quiet"], capsys)
    assert rc == 2 and "--model" in err and "--study" in err
    rc, out, err = run(["certify", "--study", "x.toml", "--model", str(tiny["model"]), "--quiet"], capsys)
    assert rc == 2 and "--model" in err


@pytest.mark.parametrize("target", ["seed1.pt", "caps.npz", "sweep.toml"])
def test_a_models_study_never_writes_over_its_files(tmp_path, capsys, monkeypatch, target):
    """--out naming a model, the captures or the study file itself is refused before the
    models are loaded."""
    import sensopt.network.load

    toml = _models_study(tmp_path, 2)
    before = (tmp_path / target).read_bytes()

    def never(*a, **k):
        raise AssertionError("a model was loaded before the outputs were checked")

    monkeypatch.setattr(sensopt.network.load, "load_model", never)
    rc, out, err = run(["certify", "--study", str(toml), "--quiet", "--out", str(tmp_path / target)], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "same file" in err, err
    assert (tmp_path / target).read_bytes() == before
