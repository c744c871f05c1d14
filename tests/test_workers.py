"""One-thread worker pools: the children see one-thread BLAS/OpenMP pools, the parent's
environment comes back unchanged."""
import os

from sensopt.workers import THREAD_VARIABLES, one_thread_pool


def _env(_):
    return {k: os.environ.get(k) for k in THREAD_VARIABLES}


def test_workers_get_one_thread_and_the_parent_keeps_its_environment(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with one_thread_pool(1) as pool:
        seen = pool.submit(_env, 0).result()
    assert seen == {k: "1" for k in THREAD_VARIABLES}
    assert os.environ["OMP_NUM_THREADS"] == "7" and "OPENBLAS_NUM_THREADS" not in os.environ
