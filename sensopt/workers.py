"""Process pools of one-thread workers (``certify --workers``, the strength sweep).

A spawned worker starts numpy's BLAS and OpenMP thread pools at import, one thread per core
by default; with one worker per core those threads oversubscribe the machine, and BLAS
threads spin while they wait. Measured on 2 cores with 4 workers running: a batch of crops
renders in 183 ms a frame with the default pools and in 23 ms with one thread each. The
pool therefore sets ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` and ``MKL_NUM_THREADS``
to 1 for as long as it may spawn (children copy the environment when they start), and
each job sets torch's own thread count.

The children are also started with ``PYTHONSAFEPATH=1``: a spawned process begins as
``python -c ...``, which would put the working folder first on its ``sys.path`` and import a
``selectors.py`` or ``pickle.py`` lying there before it takes the parent's path (Python 3.11
and later honour the variable; 3.10 does not have it).
"""
from __future__ import annotations

import os
from contextlib import contextmanager

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: what a spawned child's environment holds while a pool starts (see the module note)
CHILD_ENVIRONMENT = {**{k: "1" for k in THREAD_VARIABLES}, "PYTHONSAFEPATH": "1"}


@contextmanager
def one_thread_env():
    """While it lasts, the environment asks for one-thread pools and a ``sys.path`` without
    the working folder (children spawned meanwhile copy it); yields those variables; the
    caller's environment is restored afterwards."""
    saved = {k: os.environ.get(k) for k in CHILD_ENVIRONMENT}
    env = dict(CHILD_ENVIRONMENT)
    os.environ.update(env)
    try:
        yield dict(env)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextmanager
def one_thread_pool(workers: int):
    """A ``ProcessPoolExecutor`` of ``workers`` spawned processes whose thread pools are one
    thread each; the caller's environment is restored afterwards."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with one_thread_env(), ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield pool


__all__ = ["CHILD_ENVIRONMENT", "THREAD_VARIABLES", "one_thread_env", "one_thread_pool"]
