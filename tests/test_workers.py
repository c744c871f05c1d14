"""One-thread worker pools: the children see one-thread BLAS/OpenMP pools, the parent's
environment comes back unchanged."""
import os
import sys

import pytest

from sensopt.core.workers import THREAD_VARIABLES, one_thread_pool


def _env(_):
    return {k: os.environ.get(k) for k in THREAD_VARIABLES}


def test_workers_get_one_thread_and_the_parent_keeps_its_environment(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with one_thread_pool(1) as pool:
        seen = pool.submit(_env, 0).result()
    assert seen == {k: "1" for k in THREAD_VARIABLES}
    assert os.environ["OMP_NUM_THREADS"] == "7" and "OPENBLAS_NUM_THREADS" not in os.environ


#: a selectors.py that a spawned child would import from its working folder (it marks that,
#: then hands over the standard library's module so the child still runs)
PLANTED = """\
import sys
open({marker!r}, "w").close()
del sys.modules["selectors"]
_saved = sys.path[:]
sys.path[:] = [p for p in sys.path if p not in ("", {here!r})]
import selectors as _real
sys.path[:] = _saved
sys.modules["selectors"] = _real
"""


def _nothing():
    return None


@pytest.mark.skipif(sys.version_info < (3, 11), reason="PYTHONSAFEPATH is Python 3.11's")
def test_workers_never_import_from_the_working_folder(tmp_path, monkeypatch):
    import multiprocessing

    marker = tmp_path / "imported"
    (tmp_path / "selectors.py").write_text(PLANTED.format(marker=str(marker), here=str(tmp_path)))
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("PYTHONSAFEPATH", raising=False)
    # the control: a plain spawned child does import it (else this Python shows nothing)
    child = multiprocessing.get_context("spawn").Process(target=_nothing)
    child.start()
    child.join(60)
    if not marker.exists():
        pytest.skip("a spawned child of this Python imports no selectors.py from its working folder")
    marker.unlink()
    with one_thread_pool(1) as pool:
        assert pool.submit(_env, 0).result() == {k: "1" for k in THREAD_VARIABLES}
    assert not marker.exists(), "a worker imported selectors.py from the working folder"
    assert "PYTHONSAFEPATH" not in os.environ  # the parent's environment is as it was


_POOL = """
import sys, time
from sensopt.core.workers import one_thread_pool
with one_thread_pool(2) as pool:
    for f in [pool.submit(time.sleep, 0.3) for _ in range(2)]:
        f.result()
    print(" ".join(map(str, pool._processes)), flush=True)
    time.sleep(120)
"""


def _running(pid: int) -> bool:
    """Alive and not a zombie (an exited child that init has not reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: ask the process itself
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True


def test_workers_exit_when_their_parent_is_killed():
    """kill -9 of the process that owns the pool (certify --workers 2, the strength sweep)
    leaves no worker waiting for a job forever."""
    import signal
    import subprocess
    import sys
    import time

    parent = subprocess.Popen([sys.executable, "-c", _POOL], stdout=subprocess.PIPE, text=True)
    workers = []
    try:
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert len(workers) == 2, workers
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 5
        while any(map(_running, workers)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(map(_running, workers)), f"workers {workers} outlived their parent"
    finally:
        parent.kill()
        for w in workers:
            if _running(w):
                os.kill(w, signal.SIGKILL)  # the old behaviour: do not leave them behind


# ------------------------------------------------------------------ OpenMP's wait policy
# (issue 25: with a spinning neighbour two torch threads bounded S_mixed 10x slower)

def _python(code: str, **env):
    import subprocess

    base = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**base, **env})
    assert p.returncode == 0, p.stderr
    return p.stdout.strip()


def test_importing_sensopt_asks_for_a_passive_wait_unless_the_environment_names_one():
    show = "import sensopt, os; print(os.environ.get('OMP_WAIT_POLICY'))"
    assert _python(show) == "PASSIVE"
    assert _python(show, OMP_WAIT_POLICY="ACTIVE") == "ACTIVE"
    # torch imported first: its runtime has read the variable already, sensopt leaves it be
    assert _python("import torch, sensopt, os; print(os.environ.get('OMP_WAIT_POLICY'))") == "None"


def test_workers_get_the_passive_wait_policy_unless_one_is_set(monkeypatch):
    from sensopt.core.workers import child_environment

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    assert child_environment()["OMP_WAIT_POLICY"] == "PASSIVE"  # what a pool and a local cluster start with
    with one_thread_pool(1) as pool:
        assert pool.submit(os.getenv, "OMP_WAIT_POLICY").result() == "PASSIVE"
    assert "OMP_WAIT_POLICY" not in os.environ  # the parent's environment is as it was
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    assert child_environment()["OMP_WAIT_POLICY"] == "ACTIVE"
    with one_thread_pool(1) as pool:
        assert pool.submit(os.getenv, "OMP_WAIT_POLICY").result() == "ACTIVE"
