"""Engines that run lists of tasks: this process, local worker processes, or Dask.

All call the same :func:`ami3.batch.tasks.execute` on the same tasks and return results
in task order, so products do not depend on the engine or the job count. An engine is a
context manager; its workers (and the pipelines they built) serve every phase of a run
and are started only when there is something to run.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

from ami3.batch.tasks import (
    TaskResult,
    WorkerContext,
    clear_product_cache,
    execute,
    set_threads,
    warm_up,
)
from ami3.errors import ConfigError

log = logging.getLogger(__name__)

Progress = Callable[[TaskResult], None]
BACKENDS = ("local", "dask")


@dataclass(frozen=True)
class EngineSpec:
    """backend "local" (``jobs`` worker processes; 1 runs in this process) or "dask"
    (the scheduler at ``scheduler``, else a LocalCluster of ``jobs`` worker processes)."""

    backend: str = "local"
    jobs: int = 1
    scheduler: str | None = None
    threads: int = 1

    @property
    def label(self) -> str:
        if self.backend == "dask":
            return f"dask ({self.scheduler or f'LocalCluster of {self.jobs}'})"
        return f"local ({self.jobs} job{'s' if self.jobs != 1 else ''})"


def _failed(task, message: str) -> TaskResult:
    return TaskResult(task.kind, task.name, error=f"{task.name}: {message}")


def _torch_threads() -> int | None:
    import sys

    torch = sys.modules.get("torch")
    return None if torch is None else torch.get_num_threads()


THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _init_worker(threads: int) -> None:
    for var in THREAD_VARS:
        os.environ[var] = str(threads)


def _preload(adapter: str) -> list[str]:
    """Modules the fork server imports once for all workers (the adapter's PRELOAD)."""
    from ami3.batch.tasks import load_adapter

    return ["ami3.batch.tasks", "threadpoolctl", adapter,
            *getattr(load_adapter(adapter), "PRELOAD", ())]


class Engine:
    """Runs tasks in this process, one after the other."""

    def __init__(self, spec: EngineSpec, ctx: WorkerContext) -> None:
        self.spec, self.ctx = spec, ctx
        self._threads_before: int | None = None

    def __enter__(self) -> "Engine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
        set_threads(self._threads_before)  # tasks run here may have pinned torch's threads

    def start(self) -> None:
        """Start the workers now, ahead of the first :meth:`run` (this engine has none)."""

    def close(self) -> None:
        clear_product_cache()

    def _remember_threads(self) -> None:
        """Tasks running in this process pin torch's threads; remember what to restore."""
        if self._threads_before is None:
            # torch's default when it is imported during the run (physical cores ~ cpus)
            self._threads_before = _torch_threads() or os.cpu_count() or 1

    def run_here(self, task, progress: Progress | None = None) -> TaskResult:
        """Run one task in this process."""
        self._remember_threads()
        result = execute(task, self.ctx)
        if progress:
            progress(result)
        return result

    def run(self, tasks: Sequence, progress: Progress | None = None) -> list[TaskResult]:
        return [self.run_here(task, progress) for task in tasks]


class ProcessEngine(Engine):
    """``jobs`` local worker processes (forkserver, or spawn; never fork).

    While the workers start (the fork server imports the pipeline's modules, seconds of
    CPU), this process, which has them imported already, runs tasks itself, so that no
    core idles; once every worker has built its pipeline, the workers run the rest.
    """

    def __init__(self, spec: EngineSpec, ctx: WorkerContext) -> None:
        super().__init__(spec, ctx)
        self.pool: ProcessPoolExecutor | None = None
        self._warmups: list = []
        self._starter: threading.Thread | None = None
        self._ready: threading.Event | None = None

    def _pool(self) -> ProcessPoolExecutor:
        if self.pool is None:
            methods = multiprocessing.get_all_start_methods()
            context = multiprocessing.get_context(
                "forkserver" if "forkserver" in methods else "spawn")
            if context.get_start_method() == "forkserver":
                # workers fork from a server that imported these once (much faster starts)
                context.set_forkserver_preload(_preload(self.ctx.adapter))
            # BLAS/OpenMP read these when loaded: the fork server (started by the first
            # submit) loads them with the workers' thread count
            self._saved_env = {v: os.environ.get(v) for v in THREAD_VARS}
            os.environ.update({v: str(self.ctx.threads) for v in THREAD_VARS})
            self.pool = ProcessPoolExecutor(max_workers=self.spec.jobs, mp_context=context,
                                            initializer=_init_worker,
                                            initargs=(self.ctx.threads,))
            self._warmups, self._starter = [], None
        return self.pool

    def start(self) -> None:
        """Start the fork server and the workers (each builds its pipeline) without waiting,
        so that they get ready while this process plans the run (and runs tasks).

        Starting blocks until the fork server has imported the pipeline's modules, so a
        thread does it; this process submits nothing before that thread is done."""
        if self._starter is not None:
            return
        pool = self._pool()
        ready = self._ready = threading.Event()

        def submit_warm_ups() -> None:
            try:
                self._warmups = [pool.submit(warm_up, self.ctx) for _ in range(self.spec.jobs)]
            except Exception as exc:  # noqa: BLE001 - tasks submitted later report it
                log.debug("starting the workers failed: %s", exc)
            finally:
                ready.set()

        self._starter = threading.Thread(target=submit_warm_ups, name="ami3-start-workers",
                                         daemon=True)
        self._starter.start()

    def _starting(self) -> bool:
        """True while some worker has not built its pipeline yet."""
        return not self._ready.is_set() or any(not f.done() for f in self._warmups)

    def close(self) -> None:
        if self._starter is not None:
            self._starter.join()
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None
        self._warmups, self._starter = [], None
        clear_product_cache()
        for var, value in getattr(self, "_saved_env", {}).items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value
        self._saved_env = {}

    def run(self, tasks: Sequence, progress: Progress | None = None) -> list[TaskResult]:
        if not tasks:
            return []
        self.start()
        pool = self.pool
        todo = list(range(len(tasks)))[::-1]  # popped from the end: task order
        futures: dict = {}
        results: dict[int, TaskResult] = {}

        def submit() -> None:
            i = todo.pop()
            try:
                futures[pool.submit(execute, tasks[i], self.ctx)] = i
            except BrokenProcessPool:
                results[i] = _failed(tasks[i], "a worker process died (killed or out of memory)")
                if progress:
                    progress(results[i])

        def collect(future) -> None:
            i = futures.pop(future)
            try:
                results[i] = future.result()
            except BrokenProcessPool:
                results[i] = _failed(tasks[i], "a worker process died (killed or out of memory)")
            except Exception as exc:  # noqa: BLE001 - a lost task is reported, not fatal
                results[i] = _failed(tasks[i], f"worker error {type(exc).__name__}: {exc}")
            if progress:
                progress(results[i])

        while todo and self._starting():
            while self._ready.is_set() and todo and len(futures) < self.spec.jobs:
                submit()  # queued for the workers, which take them once ready
            if todo:
                i = todo.pop()
                results[i] = self.run_here(tasks[i], progress)
            for future in [f for f in futures if f.done()]:
                collect(future)
        self._starter.join()
        while todo:
            submit()
        for future in as_completed(list(futures)):
            collect(future)
        if any(r.error and "worker process died" in r.error for r in results.values()):
            self.close()  # a broken pool cannot take more work; the next phase starts anew
        return [results[i] for i in range(len(tasks))]


class DaskEngine(Engine):
    """Tasks submitted to a dask.distributed cluster; a lost task fails only itself."""

    client = None
    cluster = None

    def _client(self):
        if self.client is not None:
            return self.client
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise ConfigError("the dask backend needs dask.distributed: pip install "
                              "'dask[distributed]' (or ami3[dask])") from None
        if self.spec.scheduler:
            try:
                self.client = Client(self.spec.scheduler, timeout="20s", set_as_default=False)
            except (OSError, TimeoutError, ValueError) as exc:
                raise ConfigError(f"scheduler {self.spec.scheduler}: cannot connect to the "
                                  f"Dask scheduler ({exc})") from None
        else:
            self.cluster = LocalCluster(n_workers=self.spec.jobs, threads_per_worker=1,
                                        processes=True, dashboard_address=None)
            self.client = Client(self.cluster, set_as_default=False)
        return self.client

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None

    def run(self, tasks: Sequence, progress: Progress | None = None) -> list[TaskResult]:
        if not tasks:
            return []
        from distributed import as_completed as dask_completed

        client = self._client()
        self._remember_threads()  # an in-process cluster runs tasks in this process
        futures = {client.submit(execute, task, self.ctx, pure=False,
                                 key=f"ami3-{task.kind}-{i}-{task.name}"): i
                   for i, task in enumerate(tasks)}
        results: dict[int, TaskResult] = {}
        for future in dask_completed(list(futures), loop=client.loop):
            i = futures[future]
            try:
                results[i] = future.result()
            except Exception as exc:  # noqa: BLE001
                results[i] = _failed(tasks[i], f"dask task error {type(exc).__name__}: {exc}")
            if progress:
                progress(results[i])
        return [results[i] for i in range(len(tasks))]


def open_engine(spec: EngineSpec, ctx: WorkerContext) -> Engine:
    """The engine ``spec`` names (use it as a context manager)."""
    if spec.backend not in BACKENDS:
        raise ConfigError(f"execution.backend: {spec.backend!r} is not one of {list(BACKENDS)}")
    if spec.backend == "dask":
        return DaskEngine(spec, ctx)
    return ProcessEngine(spec, ctx) if spec.jobs > 1 else Engine(spec, ctx)
