"""Engines that run lists of tasks: this process, local worker processes, or Dask.

All call the same :func:`ami3.batch.tasks.execute` on the same tasks and return results
in task order, so products do not depend on the engine or the job count. An engine is a
context manager; its workers (and the pipelines they built) serve every phase of a run
and are started only when there is something to run.

Workers never outlive the run: leaving the engine on an exception (a signal's
KeyboardInterrupt included) kills them instead of waiting for their tasks, and each
local worker dies with its parent however that dies (:func:`_init_worker`).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import queue
import signal
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass

from ami3 import orphans
from ami3.batch.tasks import (
    THREAD_VARS,
    TaskProgress,
    TaskResult,
    WorkerContext,
    clear_product_cache,
    execute,
    progress_sink,
    set_env,
    set_progress_sink,
    warm_up,
)
from ami3.errors import ConfigError
from ami3.runconfig import BACKENDS
from ami3.threads import set_torch_threads

log = logging.getLogger(__name__)

Progress = Callable[[TaskResult], None]
#: Receives the progress of the tasks within them (from this process or the workers).
OnProgress = Callable[[TaskProgress], None]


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
        """The engine in words, for logs and the report, e.g. ``local (4 jobs)``."""
        if self.backend == "dask":
            return f"dask ({self.scheduler or f'LocalCluster of {self.jobs}'})"
        return f"local ({self.jobs} job{'s' if self.jobs != 1 else ''})"


def _failed(task, message: str) -> TaskResult:
    return TaskResult(task.kind, task.name, error=f"{task.name}: {message}")


def _torch_threads() -> int | None:
    import sys

    torch = sys.modules.get("torch")
    return None if torch is None else torch.get_num_threads()


def _set_thread_env(threads: int) -> dict[str, str | None]:
    """Set THREAD_VARS to ``threads``; returns what they were (for ``set_env``)."""
    saved = {v: os.environ.get(v) for v in THREAD_VARS}
    os.environ.update({v: str(threads) for v in THREAD_VARS})
    return saved


#: Seconds stopped workers get to exit after SIGTERM before SIGKILL.
STOP_GRACE = 2.0


def _init_worker(threads: int, run: int | None = None, channel=None) -> None:
    """Set up a local worker: ``threads`` BLAS/OpenMP threads; Ctrl-C left to the run's
    process (it stops the workers); death with the run's process ``run`` (the parent,
    or the fork server that the run's death ends); progress events go to ``channel``."""
    for var in THREAD_VARS:
        os.environ[var] = str(threads)
    if channel is not None:
        set_progress_sink(_QueueSink(channel))
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if run is None:
        return
    parent = os.getppid()
    orphans.die_with_parent()
    if parent == 1 or not orphans.pid_alive(run):  # died before prctl took effect
        os._exit(orphans.KILLED)
    threading.Thread(target=orphans.watch_parents, args=(parent, run),
                     name="ami3-watch-parent", daemon=True).start()


class _QueueSink:
    """A worker's progress sink: events go to its parent over a multiprocessing queue;
    a full or broken queue drops them (progress must never fail a task)."""

    def __init__(self, channel) -> None:
        self.channel = channel

    def __call__(self, event: TaskProgress) -> None:
        try:
            self.channel.put_nowait(event)
        except Exception as exc:  # noqa: BLE001
            log.debug("progress not sent: %s", exc)


class _DaskSink:
    """A Dask worker's progress sink: a ``distributed.Queue`` of the run (plain dicts)."""

    def __init__(self, name: str) -> None:
        from distributed import Queue

        self.queue = Queue(name)

    def __call__(self, event: TaskProgress) -> None:
        try:
            self.queue.put(asdict(event), timeout=5)
        except Exception as exc:  # noqa: BLE001
            log.debug("progress not sent: %s", exc)


def dask_execute(task, ctx: WorkerContext, channel: str | None = None) -> TaskResult:
    """:func:`execute` on a Dask worker, its progress sent to the queue ``channel``."""
    try:
        sink = _DaskSink(channel) if channel else None
    except Exception as exc:  # noqa: BLE001 - no channel: run without progress
        log.debug("no progress channel: %s", exc)
        sink = None
    with progress_sink(sink):
        return execute(task, ctx)


class _Listener:
    """A thread handing the events ``get(timeout)`` returns to ``deliver`` until stopped
    and the channel is drained."""

    def __init__(self, get: Callable[[float], object], deliver: Callable[[object], None]
                 ) -> None:
        self.get, self.deliver = get, deliver
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._loop, name="ami3-progress", daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        last = False
        while True:
            try:
                event = self.get(0.2)
            except (queue.Empty, TimeoutError):
                if last:  # nothing came in a read begun after the stop: drained
                    return
                last = self.stopping.is_set()
                continue
            except Exception as exc:  # noqa: BLE001 - a closed channel ends the listener
                log.debug("progress channel closed: %s", exc)
                return
            for one in event if isinstance(event, list) else (event,):
                self.deliver(one)

    def stop(self) -> None:
        """Stop once the events already sent are delivered (at most a few seconds)."""
        self.stopping.set()
        self.thread.join(timeout=5)


def _preload(adapter: str) -> list[str]:
    """Modules the fork server imports once for all workers (the adapter's PRELOAD)."""
    from ami3.batch.tasks import load_adapter

    return ["ami3.orphans", "ami3.batch.tasks", "threadpoolctl", adapter,
            *getattr(load_adapter(adapter), "PRELOAD", ())]


def worker_context(adapter: str, threads: int):
    """The multiprocessing context of local workers: forkserver where there is one (else
    spawn; never fork), its server started now if it is not running, without waiting.

    The server imports the pipeline's modules once (``_preload``: seconds of CPU) and
    every worker forks from it; started early (:func:`prestart`), it imports them while
    this process does the same. Its BLAS/OpenMP libraries load with ``threads`` threads;
    it dies with this process (:mod:`ami3.orphans`, imported first).
    """
    methods = multiprocessing.get_all_start_methods()
    if "forkserver" not in methods:
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    from multiprocessing import forkserver

    saved = _set_thread_env(threads)
    saved[orphans.RUN_PID_VAR] = os.environ.get(orphans.RUN_PID_VAR)
    os.environ[orphans.RUN_PID_VAR] = str(os.getpid())
    try:
        context.set_forkserver_preload(_preload(adapter))
        forkserver.ensure_running()  # a no-op when it runs already
    finally:
        set_env(saved)
    return context


def prestart(spec: EngineSpec, adapter: str) -> None:
    """Start what ``spec``'s workers fork from now, ahead of the run's own imports (local
    engine with several jobs; nothing otherwise)."""
    if spec.backend == "local" and spec.jobs > 1:
        worker_context(adapter, spec.threads)


class Engine:
    """Runs tasks in this process, one after the other."""

    def __init__(self, spec: EngineSpec, ctx: WorkerContext,
                 on_progress: OnProgress | None = None) -> None:
        self.spec, self.ctx = spec, ctx
        self._threads_before: int | None = None
        self.on_progress = on_progress
        self._progress_lock = threading.Lock()

    def _deliver(self, event) -> None:
        """Hand one progress event to ``on_progress`` (from any thread, one at a time)."""
        if self.on_progress is None:
            return
        if isinstance(event, dict):
            event = TaskProgress(**event)
        with self._progress_lock:
            try:
                self.on_progress(event)
            except Exception as exc:  # noqa: BLE001 - progress must never fail a run
                log.debug("progress display failed: %s", exc)

    def __enter__(self) -> "Engine":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(abort=exc_type is not None)
        set_torch_threads(self._threads_before)  # tasks run here may have pinned torch's threads

    def start(self) -> None:
        """Start the workers now, ahead of the first :meth:`run` (this engine has none)."""

    def close(self, abort: bool = False) -> None:
        """Release the workers: once their tasks are done, or with ``abort`` at once
        (their running tasks are lost)."""
        clear_product_cache()

    def _remember_threads(self) -> None:
        """Tasks running in this process pin torch's threads; remember what to restore."""
        if self._threads_before is None:
            # torch's default when it is imported during the run (physical cores ~ cpus)
            self._threads_before = _torch_threads() or os.cpu_count() or 1

    def run_here(self, task, progress: Progress | None = None) -> TaskResult:
        """Run one task in this process."""
        self._remember_threads()
        with progress_sink(self._deliver if self.on_progress else None):
            result = execute(task, self.ctx)
        if progress:
            progress(result)
        return result

    def run(self, tasks: Sequence, progress: Progress | None = None) -> list[TaskResult]:
        """Run ``tasks`` one after the other in this process; results in task order."""
        return [self.run_here(task, progress) for task in tasks]


class ProcessEngine(Engine):
    """``jobs`` tasks at a time: this process and ``jobs - 1`` local worker processes
    (forkserver, or spawn; never fork).

    This process has the pipeline's modules imported and its plans built as it goes, so
    it works too: it runs tasks itself from the start (while the fork server imports the
    pipeline's modules, seconds of CPU, and the workers build their pipelines) to the
    end, keeping each worker supplied with the next task between its own. One process
    fewer to start means one fewer set of extraction plans and parsed calibrators.
    """

    #: tasks queued per worker beyond the one it runs, so it never waits for this process
    AHEAD = 2

    def __init__(self, spec: EngineSpec, ctx: WorkerContext,
                 on_progress: OnProgress | None = None) -> None:
        super().__init__(spec, ctx, on_progress)
        self.pool: ProcessPoolExecutor | None = None
        self._channel = None
        self._listener: _Listener | None = None
        self._saved_env: dict[str, str | None] = {}
        self._starter: threading.Thread | None = None
        self._ready: threading.Event | None = None

    @property
    def workers(self) -> int:
        """Worker processes besides this one."""
        return max(self.spec.jobs - 1, 1)

    def _pool(self) -> ProcessPoolExecutor:
        if self.pool is None:
            # BLAS/OpenMP read these when loaded: spawned workers (no fork server) load
            # them with the workers' thread count
            self._saved_env = _set_thread_env(self.ctx.threads)
            context = worker_context(self.ctx.adapter, self.ctx.threads)
            if self.on_progress is not None:  # the workers' progress comes back on a queue
                self._channel = context.Queue()
                self._listener = _Listener(lambda t: self._channel.get(timeout=t),
                                           self._deliver)
            self.pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=context, initializer=_init_worker,
                initargs=(self.ctx.threads, os.getpid(), self._channel))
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
                for _ in range(self.workers):
                    pool.submit(warm_up, self.ctx)
            except Exception as exc:  # noqa: BLE001 - tasks submitted later report it
                log.debug("starting the workers failed: %s", exc)
            finally:
                ready.set()

        self._starter = threading.Thread(target=submit_warm_ups, name="ami3-start-workers",
                                         daemon=True)
        self._starter.start()

    def close(self, abort: bool = False) -> None:
        """Shut the worker pool down (``abort``: stop the workers first) and restore the
        environment and caches as they were before :meth:`start`."""
        if self._starter is not None:
            self._starter.join()
        if self.pool is not None:
            if abort:
                self._stop_workers()
            try:
                self.pool.shutdown(wait=True, cancel_futures=True)
            except BaseException:  # interrupted while waiting: do not wait for the tasks
                self._stop_workers()
                raise
            finally:
                self.pool = None
        if self._listener is not None:
            self._listener.stop()
            self._listener = None
        if self._channel is not None:
            self._channel.close()
            self._channel = None
        self._starter = None
        clear_product_cache()
        set_env(self._saved_env)
        self._saved_env = {}

    def _stop_workers(self) -> None:
        """Terminate the worker processes (SIGTERM, then SIGKILL) and wait for them."""
        processes = list((getattr(self.pool, "_processes", None) or {}).values())
        for process in processes:
            process.terminate()
        deadline = time.monotonic() + STOP_GRACE
        for process in processes:
            process.join(max(deadline - time.monotonic(), 0.0))
            if process.exitcode is None:
                process.kill()
                process.join(STOP_GRACE)

    def run(self, tasks: Sequence, progress: Progress | None = None) -> list[TaskResult]:
        """Run ``tasks`` on the workers and in this process; results in task order (a task
        lost with its worker fails alone, the rest run here)."""
        if not tasks:
            return []
        self.start()
        pool = self.pool
        todo = list(range(len(tasks)))[::-1]  # popped from the end: task order
        futures: dict = {}
        results: dict[int, TaskResult] = {}
        broken = False

        def supply() -> None:
            nonlocal broken
            while (not broken and todo and self._ready.is_set()
                   and len(futures) < self.AHEAD * self.workers):
                try:
                    futures[pool.submit(execute, tasks[todo[-1]], self.ctx)] = todo[-1]
                except BrokenProcessPool:
                    broken = True  # this process runs the rest
                else:
                    todo.pop()

        def collect(future) -> None:
            nonlocal broken
            i = futures.pop(future)
            try:
                results[i] = future.result()
            except BrokenProcessPool:
                broken = True
                results[i] = _failed(tasks[i], "a worker process died (killed or out of memory)")
            except Exception as exc:  # noqa: BLE001 - a lost task is reported, not fatal
                results[i] = _failed(tasks[i], f"worker error {type(exc).__name__}: {exc}")
            if progress:
                progress(results[i])

        while todo or futures:
            supply()
            if todo:  # this process takes the next task (the workers have theirs queued)
                i = todo.pop()
                results[i] = self.run_here(tasks[i], progress)
            elif futures:
                wait(list(futures), return_when=FIRST_COMPLETED)
            for future in [f for f in futures if f.done()]:
                collect(future)
        if broken:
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

    def close(self, abort: bool = False) -> None:
        """Close the client and any LocalCluster this engine started (``abort`` changes nothing)."""
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None

    def run(self, tasks: Sequence, progress: Progress | None = None) -> list[TaskResult]:
        """Submit ``tasks`` to the cluster; results in task order (a lost task fails alone)."""
        if not tasks:
            return []
        from distributed import as_completed as dask_completed

        client = self._client()
        self._remember_threads()  # an in-process cluster runs tasks in this process
        channel, listener = self._progress_channel(client)
        futures = {client.submit(dask_execute, task, self.ctx, channel, pure=False,
                                 key=f"ami3-{task.kind}-{i}-{task.name}"): i
                   for i, task in enumerate(tasks)}
        results: dict[int, TaskResult] = {}
        try:
            for future in dask_completed(list(futures), loop=client.loop):
                i = futures[future]
                try:
                    results[i] = future.result()
                except Exception as exc:  # noqa: BLE001
                    results[i] = _failed(tasks[i],
                                         f"dask task error {type(exc).__name__}: {exc}")
                if progress:
                    progress(results[i])
        except BaseException:  # stopped (a signal): the cluster drops what is left
            client.cancel([f for f in futures if not f.done()])
            raise
        finally:
            if listener is not None:
                listener.stop()
        return [results[i] for i in range(len(tasks))]

    def _progress_channel(self, client) -> tuple[str | None, _Listener | None]:
        """A ``distributed.Queue`` for the workers' progress and its listener (none when
        nobody listens, or when the queue cannot be made: the run goes on without)."""
        if self.on_progress is None:
            return None, None
        try:
            from distributed import Queue

            name = f"ami3-progress-{uuid.uuid4().hex}"
            channel = Queue(name, client=client)
        except Exception as exc:  # noqa: BLE001
            log.debug("no progress channel: %s", exc)
            return None, None
        def poll(wait: float) -> list:
            """What the workers sent since the last poll (a blocking get with a timeout
            makes the scheduler log an error per timeout)."""
            events = channel.get(batch=True)
            if not events:
                time.sleep(wait)
                raise queue.Empty
            return events

        return name, _Listener(poll, self._deliver)


def open_engine(spec: EngineSpec, ctx: WorkerContext,
                on_progress: OnProgress | None = None) -> Engine:
    """The engine ``spec`` names (use it as a context manager); ``on_progress`` gets the
    progress of the tasks within them, wherever they run."""
    if spec.backend not in BACKENDS:
        raise ConfigError(f"execution.backend: {spec.backend!r} is not one of {list(BACKENDS)}")
    if spec.backend == "dask":
        return DaskEngine(spec, ctx, on_progress)
    cls = ProcessEngine if spec.jobs > 1 else Engine
    return cls(spec, ctx, on_progress)
