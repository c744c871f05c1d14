"""Process pools of one-thread workers (``certify --workers``, the strength sweep).

A spawned worker starts numpy's BLAS and OpenMP thread pools at import, one thread per core
by default; with one worker per core those threads oversubscribe the machine, and BLAS
threads spin while they wait. Measured on 2 cores with 4 workers running: a batch of crops
renders in 183 ms a frame with the default pools and in 23 ms with one thread each. The
pool therefore sets ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` and ``MKL_NUM_THREADS``
to 1 for as long as it may spawn (children copy the environment when they start), and
each job sets torch's own thread count. They also get ``OMP_WAIT_POLICY=PASSIVE`` unless
this process's environment names a policy (:func:`child_environment`).

The children are also started with ``PYTHONSAFEPATH=1``: a spawned process begins as
``python -c ...``, which would put the working folder first on its ``sys.path`` and import a
``selectors.py`` or ``pickle.py`` lying there before it takes the parent's path (Python 3.11
and later honour the variable; 3.10 does not have it).

A worker exits when its parent dies (killed with SIGKILL, say): each one watches, in a
daemon thread, whether its parent is still the process that started the pool
(:func:`exit_with_parent`), and ends itself within :data:`PARENT_POLL_S` seconds once it is
not. Left to itself a pool's worker would wait for its next job forever: it holds the write
end of its own job queue, so it never sees the queue close. (Linux's PR_SET_PDEATHSIG is
not used: it fires when the *thread* that spawned the worker ends, which in a pool need not
be the parent's end.)
"""
from __future__ import annotations

import os
import sys
import threading
import time
from contextlib import contextmanager

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: what a spawned child's environment holds while a pool starts (see the module note)
CHILD_ENVIRONMENT = {**{k: "1" for k in THREAD_VARIABLES}, "PYTHONSAFEPATH": "1"}

#: OpenMP's wait policy for the process (see :func:`passive_openmp`)
OPENMP_WAIT = ("OMP_WAIT_POLICY", "PASSIVE")


def child_environment() -> dict:
    """What a spawned child's environment holds while a pool starts: :data:`CHILD_ENVIRONMENT`
    and OpenMP's wait policy, this process's own when its environment names one, else
    ``PASSIVE`` (a worker's threads then sleep, not spin, whoever imported torch first)."""
    return {**CHILD_ENVIRONMENT, OPENMP_WAIT[0]: os.environ.get(OPENMP_WAIT[0], OPENMP_WAIT[1])}


def passive_openmp() -> bool:
    """Ask OpenMP threads to sleep, not spin, between parallel regions (``OMP_WAIT_POLICY=
    PASSIVE``, unless the environment already sets a policy); True when it can still take
    effect, i.e. torch (whose OpenMP runtime reads the variable when it loads) is not yet
    imported. The closed loop alternates a small torch forward with numpy's BLAS at every
    tick; torch's spinning threads then take the cores BLAS needs. Measured on 2 cores: a
    tiny world study builds in 49 s with the default policy and in 33 s with the passive
    one; the values computed are the same (the policy only says how idle threads wait)."""
    os.environ.setdefault(*OPENMP_WAIT)
    return "torch" not in sys.modules


#: seconds between a worker's looks at whether its parent is alive
PARENT_POLL_S = 0.5


def exit_with_parent(parent: int, poll: float = PARENT_POLL_S) -> None:
    """In a worker: end this process (``os._exit``) once ``parent`` is no longer its parent
    (the parent died, and the worker was handed to init or a subreaper). A pool's
    ``initializer``; returns at once, the watch runs in a daemon thread."""
    if os.getppid() != parent:  # the parent died before the watch began
        os._exit(1)

    def watch():
        while os.getppid() == parent:
            time.sleep(poll)
        os._exit(1)

    threading.Thread(target=watch, name="sensopt-parent-watch", daemon=True).start()


@contextmanager
def one_thread_env():
    """While it lasts, the environment asks for one-thread pools, a passive OpenMP wait
    (unless it names a policy) and a ``sys.path`` without the working folder (children
    spawned meanwhile copy it); yields those variables (:func:`child_environment`); the
    caller's environment is restored afterwards."""
    env = child_environment()
    saved = {k: os.environ.get(k) for k in env}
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
    thread each, and which exit when this process dies (:func:`exit_with_parent`); the
    caller's environment is restored afterwards."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with one_thread_env(), ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
        yield pool


__all__ = ["CHILD_ENVIRONMENT", "OPENMP_WAIT", "child_environment", "PARENT_POLL_S", "THREAD_VARIABLES", "exit_with_parent", "one_thread_env", "passive_openmp",
           "one_thread_pool"]
