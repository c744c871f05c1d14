"""Cases on a dask.distributed cluster (``certify --scheduler``): the client, and the plain
data a worker receives.

A work unit is one case, (model, condition): its network as plain data (layer kinds, their
settings and numpy arrays: :func:`plain_network`), the clear and condition frames of the
selected poses (numpy arrays, scattered once and shared by every task that needs them),
and the case's :class:`~sensopt.certification.spec.CaseSpec` (the one the in-process run
uses). No open file, path or torch module crosses to a worker; the worker rebuilds the
float64 network (bit for bit) and returns the same case record
(:class:`~sensopt.results.records.CaseRecord`) the in-process run makes. Why the records
are bit-identical: docs/scale.md.

dask is optional (the ``dask`` extra); without it ``--scheduler`` fails in one line.
"""
from __future__ import annotations

import asyncio
import logging
import threading
import uuid
from contextlib import contextmanager
from dataclasses import fields

import numpy as np
import torch

from ..bounds import PreparedNetwork, SegmentBounder
from ..bounds.piecewise import pair_blocks, uniform_pairs
from ..core.errors import SensoptError
from ..core.workers import one_thread_env
from ..family import make_family
from ..network import model as nw
from ..results.records import CaseRecord
from .case import certify_case
from .spec import CaseSpec

#: seconds to wait for a scheduler to answer (connect and handshake) before a one-line error
CONNECT_TIMEOUT_S = 10.0
#: seconds to wait for a connected scheduler to have a worker before a one-line error
WORKER_WAIT_S = 10.0
#: the nanny's default MALLOC_TRIM_THRESHOLD_=65536 fixes glibc's mmap threshold at 128 KiB:
#: every tensor of the bound engine is then mapped and faulted in afresh (measured: 5x the
#: page faults, a case 1.9x slower); the local cluster's workers keep glibc's default
NANNY_TRIM = "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"
#: batches of (pose, piece) pairs in one pose block of a case's initial bounds (a task)
BLOCK_BATCHES = 8
LOCAL = "local"


class ClusterError(SensoptError, RuntimeError):
    """No cluster to run on: dask missing, a scheduler that does not answer (one line)."""


def require_dask():
    """``distributed``, or a one-line :class:`ClusterError` naming the extra."""
    return _distributed()


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ClusterError("--scheduler needs dask.distributed, which is not installed: "
                           "pip install 'sensopt[dask]'") from None
    return distributed


@contextmanager
def dask_client(scheduler: str, workers: int = 1):
    """A ``distributed.Client``: for ``local``, on a LocalCluster of ``workers`` processes
    of one thread each (BLAS and OpenMP pools of one thread, as ``one_thread_pool``, and
    glibc's own allocator settings: :data:`NANNY_TRIM`), closed afterwards; otherwise
    connected to the scheduler at that address."""
    distributed = _distributed()
    cluster = None
    try:
        if scheduler == LOCAL:
            import dask

            with one_thread_env() as env, dask.config.set({NANNY_TRIM: None}):
                cluster = distributed.LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                    silence_logs=logging.ERROR, env=env)
            client = distributed.Client(cluster)
        else:
            import dask

            _answers(scheduler, CONNECT_TIMEOUT_S)
            with dask.config.set({"distributed.comm.timeouts.connect": f"{CONNECT_TIMEOUT_S}s"}):
                client = distributed.Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
            _has_workers(client, scheduler)
    except ClusterError:
        raise
    except Exception as exc:  # OSError, TimeoutError, ValueError from a bad address
        if cluster is not None:
            cluster.close()
        what = "a local cluster" if scheduler == LOCAL else f"scheduler {scheduler}"
        raise ClusterError(f"--scheduler: cannot reach {what} "
                           f"({type(exc).__name__}: {' '.join(str(exc).split()) or 'no answer'})") from None
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _answers(address: str, timeout: float) -> None:
    """Connect to the scheduler and exchange dask's handshake within ``timeout`` seconds, or
    raise: ``distributed.Client(timeout=...)`` bounds the TCP connect, but then waits for
    the handshake without a limit (a port that accepts and never answers hangs it). Run in
    a thread of its own, so that a caller inside an event loop (a notebook) can use it."""
    from distributed.comm import connect

    async def probe():
        comm = await asyncio.wait_for(connect(address, timeout=timeout), timeout)
        await comm.close()

    failed = []

    def run():
        try:
            asyncio.run(probe())
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            failed.append(exc)

    t = threading.Thread(target=run, name="sensopt-scheduler-probe", daemon=True)
    t.start()
    t.join(timeout + 5.0)
    if t.is_alive() or (failed and isinstance(failed[0], (TimeoutError, asyncio.TimeoutError))):
        raise TimeoutError(f"no answer within {timeout:g} s (not a dask scheduler, or one too busy to answer)")
    if failed:
        raise failed[0]


def _has_workers(client, address: str) -> None:
    """A one-line error, not dask's TimeoutError traceback at the first task, for a
    scheduler with no worker after :data:`WORKER_WAIT_S` seconds."""
    try:
        client.wait_for_workers(1, timeout=WORKER_WAIT_S)
    except (TimeoutError, asyncio.TimeoutError):
        client.close()
        raise ClusterError(f"--scheduler: the scheduler at {address} has no workers after {WORKER_WAIT_S:g} s: "
                           f"start some with `dask worker {address}`") from None


def describe(client) -> str:
    """'N workers, T threads' of a connected client, for the log."""
    info = client.scheduler_info()
    ws = info.get("workers", {})
    return f"{len(ws)} workers, {sum(w.get('nthreads', 1) for w in ws.values())} threads"


# ----- plain data ---------------------------------------------------------------------------
def plain_network(network) -> dict:
    """The network as plain data: ``{"name", "input_shape", "layers": [(kind, fields)]}``,
    tensors as float64 numpy arrays (exact copies)."""
    layers = []
    for layer in network.layers:
        d = {}
        for f in fields(layer):
            v = getattr(layer, f.name)
            d[f.name] = v.detach().cpu().numpy().copy() if hasattr(v, "detach") else v
        layers.append((type(layer).__name__, d))
    return {"name": network.name, "input_shape": tuple(network.input_shape), "layers": layers}


def network_from_plain(d: dict):
    """The float64 Network of :func:`plain_network`'s record (bit for bit the same)."""
    kinds = {t.__name__: t for t in nw.LAYER_TYPES}
    layers = []
    for kind, fields_ in d["layers"]:
        if kind not in kinds:
            raise nw.NetworkError(f"unsupported layer {kind!r} in a work unit")
        layers.append(kinds[kind](**{k: torch.from_numpy(np.asarray(v)) if isinstance(v, np.ndarray) else v
                                     for k, v in fields_.items()}))
    return nw.network_from_layers(layers, d["input_shape"], d["name"])


def run_case(network: dict, name: str, clear: np.ndarray, cond: np.ndarray, spec: CaseSpec,
             blocks=None) -> CaseRecord:
    """One case on a worker: its record, as the in-process run makes it; ``blocks``: its
    initial bounds, bounded by :func:`run_block` tasks."""
    torch.set_num_threads(1)
    net = network_from_plain(network)
    return certify_case(net, make_family(clear, cond, name), spec, blocks=blocks).record()


def run_block(network: dict, name: str, clear: np.ndarray, cond: np.ndarray, spec: CaseSpec,
              start: int, stop: int) -> dict:
    """Pairs [start, stop) of a case's initial bounds on a worker, on the bounder the case
    itself builds (``SegmentBounder.block``)."""
    torch.set_num_threads(1)
    net = network_from_plain(network)
    family = make_family(clear, cond, name)
    sb = SegmentBounder(net, family, spec.method, spec.batch, PreparedNetwork.of(net))
    pose, a, b, _, _ = uniform_pairs(family.P, spec.pieces)
    return sb.block(pose[start:stop], a[start:stop], b[start:stop])


def blocks_of(clear: np.ndarray, cond: np.ndarray, spec: CaseSpec) -> list:
    """The pose blocks of a case's initial bounds, from its spec alone (never from the
    workers): :data:`BLOCK_BATCHES` whole batches each; none for the vacuous clear row."""
    if clear is cond or np.array_equal(clear, cond):
        return []
    n = spec.pieces
    total = clear.shape[0] * (n if np.isscalar(n) else len(n) - 1)
    return pair_blocks(total, spec.batch, BLOCK_BATCHES)


def on_dask(client, jobs):
    """(tag, record) for every job ``(tag, key, network, name, clear, cond, spec)``,
    as the cluster finishes them. A case of more than one pose block is a task per block
    (its initial bounds) and a case task that takes them. Networks and frames are scattered
    once each (by identity) and shared by the tasks; ``key`` (the case's content key) and
    a tag of this run name the tasks."""
    distributed = _distributed()
    scattered = {}

    def shared(obj):
        k = id(obj)
        if k not in scattered:
            # in a list: scatter would take a dict for named data, one future per key
            scattered[k] = (obj, client.scatter([obj], hash=False)[0])
        return scattered[k][1]

    run = uuid.uuid4().hex[:8]  # this run's own tasks, even on a cluster other runs share
    futures, blocks = {}, []
    for tag, key, network, name, clear, cond, spec in jobs:
        key = f"{key}-{run}"
        args = shared(network), name, shared(clear), shared(cond)
        ranges = blocks_of(clear, cond, spec)
        parts = [client.submit(run_block, *args, spec, st, en, key=f"sensopt-block-{key}-{st}",
                               retries=1) for st, en in ranges] if len(ranges) > 1 else None
        blocks += parts or []
        fut = client.submit(run_case, *args, spec, parts, key=f"sensopt-case-{key}", retries=1)
        futures[fut] = tag
    try:
        for fut in distributed.as_completed(futures):
            yield futures[fut], fut.result()
    finally:
        for fut in list(futures) + blocks:
            fut.cancel()


__all__ = ["BLOCK_BATCHES", "CONNECT_TIMEOUT_S", "WORKER_WAIT_S", "ClusterError", "blocks_of", "dask_client",
           "network_from_plain", "on_dask", "plain_network", "require_dask", "run_block", "run_case"]
