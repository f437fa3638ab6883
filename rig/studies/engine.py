"""Where study chunks run: in this process, or on a Dask cluster (dask.distributed).

An executor has `map_unordered(fn, items) -> iterator of fn(item)` in completion order; callers put
results back in order by the index each result carries. `DaskEngine` starts a LocalCluster of worker
processes on this machine, bound to 127.0.0.1 only (scheduler, its HTTP routes on a random port, workers, nannies), or
connects to an existing scheduler (`tcp://HOST:8786`, or the DASK_SCHEDULER_ADDRESS variable). Dask
re-runs the tasks of a worker that dies; each task is a whole chunk, so nothing is lost or duplicated.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator

from rollover.errors import InputError

log = logging.getLogger(__name__)
SCHEDULER_VARIABLE = "DASK_SCHEDULER_ADDRESS"


class InProcess:
    """Runs each item here, one after another."""

    def __repr__(self) -> str:
        return "in-process executor"

    def map_unordered(self, fn: Callable, items: Iterable) -> Iterator:
        for item in items:
            yield fn(item)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _limit_worker_threads(threads: int) -> None:
    """Worker start-up: numba's parallel lanes use the worker's share of the cores."""
    import numba
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


class DaskEngine:
    """Chunks as Dask tasks on a local cluster of processes (default) or on the scheduler at `address`."""

    def __init__(self, address: str | None = None, workers: int | None = None, threads_per_worker: int = 1,
                 environ: dict | None = None, connect_timeout_s: float = 30.0) -> None:
        from dask.distributed import Client, LocalCluster
        env = os.environ if environ is None else environ
        source = "--scheduler" if address else SCHEDULER_VARIABLE
        address = address or env.get(SCHEDULER_VARIABLE) or None
        self.cluster = None
        if address:
            _check_address(address, source)
            try:
                self.client = Client(address, timeout=f"{connect_timeout_s}s")
            except OSError as exc:  # refused, timed out, unknown host
                raise InputError(f"{source} {address}: no Dask scheduler answered ({exc}); expected a running "
                                 "scheduler (dask scheduler --host HOST --port 8786)") from None
            self.where = f"Dask scheduler {address}"
        else:
            n = workers or max(1, (os.cpu_count() or 1) // threads_per_worker)
            self.cluster = LocalCluster(n_workers=n, threads_per_worker=threads_per_worker, processes=True,
                                        host="127.0.0.1", dashboard_address="127.0.0.1:0", protocol="tcp://",
                                        silence_logs=logging.CRITICAL)  # task errors reach the client
            self.client = Client(self.cluster)
            self.where = f"Dask LocalCluster of {n} worker processes on 127.0.0.1"
        self.client.register_worker_callbacks(lambda: _limit_worker_threads(threads_per_worker))

    def __repr__(self) -> str:
        return self.where

    def map_unordered(self, fn: Callable, items: Iterable) -> Iterator:
        from dask.distributed import as_completed
        items = list(items)
        futures = self.client.map(fn, items, pure=False, key=[f"{fn.__name__}-{id(items)}-{i}"
                                                              for i in range(len(items))])
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            for future in futures:
                future.release()

    @property
    def worker_processes(self) -> dict[str, int]:
        """Worker address -> process id (for tests that kill one)."""
        return self.client.run(os.getpid)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _check_address(address: str, source: str) -> None:
    """A scheduler address Dask can connect to (scheme://host:port), else an InputError naming it."""
    from distributed.comm import get_address_host_port
    try:
        get_address_host_port(address)
    except ValueError as exc:
        raise InputError(f"{source} {address!r}: {exc}; expected tcp://HOST:PORT (e.g. tcp://127.0.0.1:8786)") from None


def _call_indexed(task):
    index, fn, item = task
    return index, fn(item)


def map_ordered(executor, fn: Callable, items: Iterable, progress: Callable[[int], None] | None = None) -> list:
    """fn over items on the executor, results in the items' order; each exactly once, or an error."""
    items = list(items)
    out, done = [None] * len(items), [False] * len(items)
    for index, result in executor.map_unordered(_call_indexed, [(i, fn, item) for i, item in enumerate(items)]):
        if done[index]:
            raise RuntimeError(f"task {index} came back twice")
        out[index], done[index] = result, True
        if progress is not None:
            progress(1)
    if not all(done):
        raise RuntimeError(f"{done.count(False)} tasks never came back")
    return out


def make_executor(processes: int = 2, scheduler: str | None = None, environ: dict | None = None,
                  connect_timeout_s: float = 30.0):
    """The executor a study runs on: a Dask scheduler when one is named (argument or DASK_SCHEDULER_ADDRESS),
    else a LocalCluster of `processes` workers, or this process when processes is 1."""
    env = os.environ if environ is None else environ
    if scheduler or env.get(SCHEDULER_VARIABLE):
        return DaskEngine(address=scheduler, environ=env, connect_timeout_s=connect_timeout_s)
    if processes <= 1:
        return InProcess()
    return DaskEngine(workers=processes, environ={})
