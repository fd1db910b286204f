"""Run a batch of independent jobs here, in local processes, or on a Dask cluster: the one place
``fiducial_ins study`` and ``fiducial_ins tune`` send their runs.

:class:`JobRunner` maps a module-level function over argument tuples and returns the results in
order. Optionally every job also gets one ``shared`` object (``fn(shared, *args)``), sent once per
worker rather than once per job: the tuner's measured bag. Where the jobs run:

* ``scheduler`` None, ``workers`` <= 1: in this process, one after the other;
* ``scheduler`` None, ``workers`` > 1: a :class:`concurrent.futures.ProcessPoolExecutor` of that
  many processes, kept for the runner's life (each process gets ``shared`` once, at its start);
* ``scheduler`` an address (``tcp://host:8786``) or a ``distributed.Client``: the Dask cluster
  behind it (``shared`` scattered to every worker once, the jobs of a batch as one
  ``Client.map``). dask.distributed is imported only here, with a clear error when it is not
  installed (``pip install 'dask[distributed]'``, the ``eval`` extra).

The results do not depend on where the jobs ran (the jobs are deterministic functions of their
arguments; test/eval/test_jobs.py and test_tune.py check it against a ``LocalCluster``).
"""
from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable, Iterable, Sequence

from ..errors import ConfigError

__all__ = ["JobRunner", "dask_client"]

_SHARED: dict[str, Any] = {}          # a local worker process's shared object


def _init_worker(shared: Any) -> None:
    _SHARED["value"] = shared


def _call_shared(fn: Callable, args: tuple) -> Any:
    return fn(_SHARED["value"], *args)


def _call(fn: Callable, args: tuple) -> Any:
    return fn(*args)


def _call_with(fn: Callable, shared: Any, args: tuple) -> Any:
    return fn(shared, *args)


def dask_client(scheduler: Any, timeout_s: float = 30.0):
    """A ``distributed.Client`` for ``scheduler`` (an address, or a Client, returned as it is);
    ConfigError when dask.distributed is missing or the scheduler cannot be reached within
    ``timeout_s``."""
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError("--scheduler needs dask.distributed: pip install 'dask[distributed]' "
                          "(the package's `eval` extra)") from None
    if isinstance(scheduler, Client):
        return scheduler
    try:
        return Client(str(scheduler), timeout=timeout_s)
    except (OSError, TimeoutError) as e:
        raise ConfigError(f"cannot reach the Dask scheduler {scheduler}: {e}") from None


class JobRunner:
    """``map(args_list)`` -> ``[fn(*args) ...]`` (or ``fn(shared, *args)``) where the module
    docstring says; use as a context manager (it closes the pool or the client it opened)."""

    def __init__(self, fn: Callable, *, shared: Any = None, workers: int = 1,
                 scheduler: Any = None) -> None:
        self.fn = fn
        self.has_shared = shared is not None
        self.shared = shared
        self.workers = int(workers)
        self._pool: ProcessPoolExecutor | None = None
        self._client = None
        self._own_client = False
        self._shared_future = None
        if scheduler is not None:
            self._client = dask_client(scheduler)
            self._own_client = self._client is not scheduler
            if self.has_shared:
                self._shared_future = self._client.scatter(shared, broadcast=True)
        elif self.workers > 1:
            self._pool = (ProcessPoolExecutor(self.workers, initializer=_init_worker,
                                              initargs=(shared,)) if self.has_shared
                          else ProcessPoolExecutor(self.workers))

    @property
    def where(self) -> str:
        """Where the jobs run, for the log."""
        if self._client is not None:
            return f"dask scheduler {self._client.scheduler.address}"
        if self._pool is not None:
            return f"{self.workers} local processes"
        return "this process"

    def map(self, args_list: Iterable[Sequence[Any]]) -> list[Any]:
        """The results of one batch of jobs, in the order of ``args_list``."""
        jobs = [tuple(a) for a in args_list]
        if not jobs:
            return []
        if self._client is not None:
            n = len(jobs)
            if self.has_shared:
                futures = self._client.map(_call_with, [self.fn] * n, [self._shared_future] * n,
                                           jobs, pure=False)
            else:
                futures = self._client.map(_call, [self.fn] * n, jobs, pure=False)
            return self._client.gather(futures)
        if self._pool is not None:
            call = _call_shared if self.has_shared else _call
            return list(self._pool.map(call, [self.fn] * len(jobs), jobs))
        if self.has_shared:
            return [self.fn(self.shared, *a) for a in jobs]
        return [self.fn(*a) for a in jobs]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        if self._client is not None and self._own_client:
            self._client.close()
        self._client = None

    def __enter__(self) -> "JobRunner":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
