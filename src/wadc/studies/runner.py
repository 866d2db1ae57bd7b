"""Running many independent simulations: serially in this process, or on Dask distributed.

Studies hand :meth:`Runner.map` a module-level function and a list of picklable task descriptions and
get the results back in task order; they never import Dask themselves.

* ``Runner()``: a local cluster of worker processes (one per core, one thread each, so numba kernels
  and BLAS never compete inside a worker); ``Runner(n_workers=N)`` for N of them;
* ``Runner(scheduler="tcp://host:8786")``: an existing cluster (its workers need wadc installed);
* ``Runner(serial=True)``: everything in this process, for tests and debugging.

Reproducibility: a task must carry everything its result depends on (seeds included), so the results
are the same whichever worker runs it and in whatever order; nothing may be drawn from worker state.
Every task runs with one BLAS thread, in this process too, so that summation orders are the same.
Expensive things a worker can reuse across tasks (built systems, designed controllers) go through
:func:`worker_cache`, keyed by what they are built from.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Hashable, Sequence

from wadc.errors import WadcError

_CACHE: dict[Hashable, Any] = {}


def worker_cache(key: Hashable, build: Callable[[], Any]) -> Any:
    """The object ``build()`` makes, built once per process (a Dask worker, or this process when serial)."""
    if key not in _CACHE:
        _CACHE[key] = build()
    return _CACHE[key]


class RunnerError(WadcError):
    """A task failed on a worker, or the cluster could not be reached."""


class Runner:
    def __init__(self, n_workers: int | None = None, scheduler: str | None = None, serial: bool = False):
        if n_workers is not None and n_workers < 1:
            raise RunnerError(f"n_workers must be >= 1, got {n_workers}")
        if serial and scheduler:
            raise RunnerError("a serial runner does not use a scheduler: give one or the other")
        self.serial = serial
        self.scheduler = scheduler
        self.n_workers = n_workers
        self._client = None
        self._cluster = None

    # ---- life cycle ---------------------------------------------------------------------------------
    def __enter__(self) -> "Runner":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def _connect(self):
        if self._client is not None:
            return self._client
        from distributed import Client, LocalCluster
        if self.scheduler:
            try:
                self._client = Client(self.scheduler, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise RunnerError(f"cannot reach the Dask scheduler at {self.scheduler}: {exc}") from None
        else:
            n = self.n_workers or os.cpu_count() or 1
            # dashboard off: a fixed port would clash between concurrent runs on one machine
            try:
                self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                             dashboard_address=None, silence_logs=40)
            except (RuntimeError, OSError) as exc:
                raise RunnerError(f"could not start a local Dask cluster of {n} worker processes: {exc} "
                                  "(run from a script or the wadc command, not from stdin; or use serial mode)") from None
            self._client = Client(self._cluster)
        return self._client

    @property
    def workers(self) -> int:
        """How many processes execute tasks (1 when serial)."""
        if self.serial:
            return 1
        return len(self._connect().scheduler_info()["workers"])

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    # ---- work ---------------------------------------------------------------------------------------
    def map(self, fn: Callable, tasks: Sequence, progress: Callable[[int, int, Any], None] | None = None,
            context: Any = None) -> list:
        """``[fn(task, context) for task in tasks]``, in task order; ``progress(done, total, result)`` is
        called as each task finishes (in completion order). ``context`` is shipped to every worker once."""
        tasks = list(tasks)
        total = len(tasks)
        if self.serial:
            out = []
            for k, task in enumerate(tasks):
                out.append(_call(fn, task, context))
                if progress is not None:
                    progress(k + 1, total, out[-1])
            return out
        from distributed import as_completed
        client = self._connect()
        # hash=False: a fresh key per call, or a context scattered again races with the release of the last
        ctx = client.scatter(context, broadcast=True, hash=False) if context is not None else None
        futures = client.map(_call, [fn] * total, tasks, [ctx] * total, pure=False)
        index = {f.key: k for k, f in enumerate(futures)}
        out: list = [None] * total
        try:
            for done, fut in enumerate(as_completed(futures), start=1):
                k = index[fut.key]
                try:
                    out[k] = fut.result()
                except WadcError:
                    raise
                except Exception as exc:
                    raise RunnerError(f"task {k} ({tasks[k]!r}) failed on a worker: "
                                      f"{type(exc).__name__}: {exc}") from exc
                if progress is not None:
                    progress(done, total, out[k])
        finally:
            for f in futures:
                f.cancel()
        return out


def _call(fn: Callable, task, context):
    # one BLAS thread wherever the task runs: a multi-threaded OpenBLAS sums in another order (the matrix
    # pencil's damping ratios differed by 1e-14 between the serial runner and Dask's single-threaded workers),
    # and a task's result must not depend on which process ran it
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1):
        return fn(task, context)
