"""Batch tasks and the function every engine runs: one exposure, or one science group.

Tasks are small picklable dataclasses holding paths, so they travel to local worker
processes and Dask workers alike. Each worker builds the pipeline once per thread from the
same configuration. Every product a task writes is stamped with the task's
:class:`~ami3.batch.provenance.Provenance` (and a reproducible DATE) just before the
framework saves it. Group tasks always work on the exposure products as read back from
disk, so their results do not depend on which engine or worker made those products: the
exposure task that wrote a calibrator's product reads it back once and returns it with
its result (``TaskResult.product``, some tens of kB), and the runner hands it to the
group tasks that need it, so no worker parses the same calibrator again; a science
product (read by one group) and a product made by an earlier run are read by the group
task itself (once per worker, see :func:`load_product`).
"""

from __future__ import annotations

import copy
import importlib
import json
import logging
import os
import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ami3.batch.provenance import Provenance
from ami3.errors import Ami3Error, os_error
from ami3.stpipe.progress import StepProgress, progress_hook
from ami3.threads import cpu_threads, set_torch_threads

log = logging.getLogger(__name__)

DEFAULT_ADAPTER = "ami3.batch.adapter"

#: Environment variables the products depend on (SOURCE_DATE_EPOCH: their DATE cards).
DETERMINISM_VARS = ("SOURCE_DATE_EPOCH",)
#: Thread settings of BLAS/OpenMP libraries a task may load (set to the task's threads).
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def determinism_env() -> tuple[tuple[str, str | None], ...]:
    """This process's values of DETERMINISM_VARS (None: unset), for the tasks it sends."""
    return tuple((var, os.environ.get(var)) for var in DETERMINISM_VARS)


@dataclass(frozen=True)
class WorkerContext:
    """What a worker needs to build the pipeline: adapter module, configuration, threads,
    and the environment of the run's own process that products depend on (captured where
    the context is made, applied around every task on whichever worker runs it)."""

    adapter: str
    pipeline_config: dict[str, Any]
    threads: int = 1
    env: tuple[tuple[str, str | None], ...] = field(default_factory=determinism_env)

    @property
    def key(self) -> str:
        """The identity of the pipeline this context builds (adapter and configuration, as JSON)."""
        return json.dumps([self.adapter, self.pipeline_config], sort_keys=True, default=str)


@dataclass(frozen=True)
class ExposureTask:
    """Process one calints file; ``product`` is the exposure product it must write."""

    path: str
    role: str
    product: str
    provenance: Provenance
    #: every product the exposure steps save (the key ``product`` included)
    products: tuple[str, ...] = ()

    kind = "exposure"

    @property
    def name(self) -> str:
        """The calints file name (the task's name in logs and the report)."""
        return Path(self.path).name


@dataclass(frozen=True)
class GroupTask:
    """Calibrate one science exposure: ``inputs`` are (calints, exposure product) pairs,
    science first."""

    inputs: tuple[tuple[str, str], ...]
    product: str
    provenance: Provenance
    dropped: tuple[str, ...] = ()
    #: why the science is not calibrated, when ``inputs`` holds no calibrator (the
    #: product is then the uncalibrated one, with this as its CALREASN)
    reason: str = ""
    #: the exposure products of ``inputs`` as read back from disk, where this run made
    #: them (None where not: the task reads that one itself); see TaskResult.product
    loaded: tuple[Any, ...] = field(default=(), compare=False, repr=False)

    kind = "group"

    @property
    def name(self) -> str:
        """The science calints file name (the task's name in logs and the report)."""
        return Path(self.inputs[0][0]).name


@dataclass
class TaskResult:
    """What came of one task (``error`` is None on success)."""

    kind: str
    name: str
    products: list[str] = field(default_factory=list)
    error: str | None = None
    seconds: float = 0.0
    summary: Any = None
    notes: list[str] = field(default_factory=list)
    #: a calibrator exposure's key product as read back from disk (else None)
    product: Any = field(default=None, repr=False)


@dataclass(frozen=True)
class TaskProgress:
    """How far one task is: its step ``step`` has done ``done`` of ``total`` integrations
    (0 when the step does not count them); ``fraction`` (0 to 1) of the task's steps."""

    kind: str
    name: str
    step: str
    done: int
    total: int
    fraction: float


ProgressSink = Callable[[TaskProgress], None]

#: Where this process sends the progress of the tasks it runs (None: nowhere).
_sink: ProgressSink | None = None


@contextmanager
def progress_sink(sink: ProgressSink | None) -> Iterator[None]:
    """Within the block, tasks run in this process report their progress to ``sink``."""
    global _sink
    before, _sink = _sink, sink
    try:
        yield
    finally:
        _sink = before


def set_progress_sink(sink: ProgressSink | None) -> None:
    """Send the progress of every task this process runs to ``sink`` (a worker's channel
    to its parent, set once when the worker starts)."""
    global _sink
    _sink = sink


def _step_hook(task, steps: tuple[str, ...]):
    """The framework hook of one task: its steps' reports as :class:`TaskProgress`."""
    def hook(event: StepProgress) -> None:
        sink = _sink
        if sink is None or event.step not in steps:
            return
        part = 1.0 if event.state == "end" else (
            min(event.done / event.total, 1.0) if event.total else 0.0)
        sink(TaskProgress(task.kind, task.name, event.step, event.done, event.total,
                          (steps.index(event.step) + part) / len(steps)))
    return hook


_local = threading.local()

#: Exposure products a worker has read, by file identity (see :func:`load_product`).
_products: OrderedDict[tuple, Any] = OrderedDict()
_products_lock = threading.Lock()
PRODUCT_CACHE_SIZE = 256


def default_adapter() -> str:
    """The adapter ``ami3 run`` uses (a module attribute, so tests can point it at fakes)."""
    return DEFAULT_ADAPTER


def load_adapter(name: str):
    """Import the adapter module named ``name`` (see :mod:`ami3.batch.adapter`)."""
    return importlib.import_module(name)


def _pipeline(ctx: WorkerContext):
    """This thread's pipeline for ``ctx`` (built once, reused by later tasks)."""
    cache = getattr(_local, "pipelines", None)
    if cache is None:
        cache = _local.pipelines = {}
    if ctx.key not in cache:
        cache[ctx.key] = load_adapter(ctx.adapter).build_pipeline(ctx.pipeline_config)
    set_torch_threads(ctx.threads)
    return cache[ctx.key]


def load_product(adapter, path: Path) -> Any:
    """``adapter.load_exposure_product(path)``, parsed once per worker while the file is
    unchanged: every science group of a filter reads the same calibrator products, and
    parsing an OIFITS file costs far more than copying what it gave.

    The key is the file's identity (path, inode, size, modification time): products are
    written atomically (a new inode), so a rewritten product is read again. Each call gets
    its own deep copy, so nothing a step does to its inputs reaches a later task.
    """
    try:
        st = os.stat(path)
    except OSError:  # missing or unreadable: the adapter reports it in its own words
        return adapter.load_exposure_product(path)
    key = (adapter.__name__, str(Path(path).resolve()), st.st_dev, st.st_ino, st.st_size,
           st.st_mtime_ns)
    with _products_lock:
        cached = _products.get(key)
        if cached is not None:
            _products.move_to_end(key)
    if cached is None:
        cached = adapter.load_exposure_product(path)
        with _products_lock:
            _products[key] = cached
            while len(_products) > PRODUCT_CACHE_SIZE:
                _products.popitem(last=False)
    return copy.deepcopy(cached)


def clear_product_cache() -> None:
    """Forget the exposure products read so far (an engine does so when it closes)."""
    with _products_lock:
        _products.clear()


def warm_up(ctx: WorkerContext) -> int:
    """Build this worker's pipeline ahead of its first task; returns the process id."""
    _pipeline(ctx)
    return os.getpid()


def _header_of(product: Any):
    header = getattr(product, "header", None)
    if header is None:
        header = getattr(getattr(product, "meta", None), "header", None)
    return header


class ProvenanceStamp:
    """A save hook: stamps the run's provenance (and DATE) on every product a pipeline
    saves and records the resolved paths in ``written``."""

    def __init__(self, provenance: Provenance) -> None:
        self.provenance = provenance
        self.written: list[str] = []

    def before_save(self, step, product: Any) -> None:
        """Stamp the run's provenance and DATE on ``product``'s header before ``step`` saves it."""
        from ami3.datamodels.io import file_date

        header = _header_of(product)
        if header is not None:
            self.provenance.stamp(header)
            header["DATE"] = (file_date(), "UTC date this file was written")

    def after_save(self, step, path: Path) -> None:
        """Record the resolved ``path`` that ``step`` has just written."""
        self.written.append(str(Path(path).resolve()))


@contextmanager
def stamping(pipeline, provenance: Provenance):
    """Within the block every step's saved product gets ``provenance``; yields the paths."""
    hook = ProvenanceStamp(provenance)
    pipeline.save_hooks.append(hook)
    try:
        yield hook.written
    finally:
        pipeline.save_hooks.remove(hook)


def _run_exposure(task: ExposureTask, ctx: WorkerContext, adapter) -> TaskResult:
    pipe = _pipeline(ctx)
    with stamping(pipe, task.provenance) as written:
        adapter.run_exposure(pipe, Path(task.path))
    result = TaskResult(task.kind, task.name, products=list(written))
    missing = [p for p in task.products or (task.product,) if p not in written]
    if missing:
        result.error = (f"{task.path}: the pipeline did not write the expected product(s) "
                        f"{', '.join(missing)} (wrote {', '.join(written) or 'nothing'})")
    elif task.role == "calibrator":  # read by every group of its filter: ship it
        result.product = load_product(adapter, Path(task.product))
    return result


def _run_group(task: GroupTask, ctx: WorkerContext, adapter) -> TaskResult:
    pipe = _pipeline(ctx)
    shipped = task.loaded or (None,) * len(task.inputs)
    loaded = [(Path(raw), load_product(adapter, Path(prod)) if product is None
               else copy.deepcopy(product))  # an in-process engine shares the object
              for (raw, prod), product in zip(task.inputs, shipped, strict=True)]
    header = _header_of(loaded[0][1])
    if task.reason and header is not None:  # the calibrate step keeps it as the reason
        from ami3.datamodels.calibrators import REASON_KEY

        header[REASON_KEY] = task.reason
    with stamping(pipe, task.provenance) as written:
        summary = adapter.calibrate(pipe, loaded[0], loaded[1:])
    result = TaskResult(task.kind, task.name, products=list(written), summary=summary,
                        notes=[f"calibrator {d} failed; calibrated without it"
                               for d in task.dropped])
    if task.product not in written:
        result.error = (f"{task.name}: the pipeline did not write the expected product "
                        f"{task.product}")
    return result


_env_lock = threading.Lock()
_env_active = 0
_env_saved: dict[str, str | None] = {}


def set_env(values: dict[str, str | None]) -> None:
    """Set environment variables (a value None removes the variable)."""
    for var, value in values.items():
        if value is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = value


@contextmanager
def task_env(ctx: WorkerContext):
    """The run's environment (``ctx.env``, THREAD_VARS = ``ctx.threads``) while tasks run;
    the worker's own comes back when the last running task is done."""
    global _env_active, _env_saved
    values = {**dict(ctx.env), **{var: str(ctx.threads) for var in THREAD_VARS}}
    with _env_lock:
        if _env_active == 0:
            _env_saved = {var: os.environ.get(var) for var in values}
        _env_active += 1
        set_env(values)
    try:
        yield
    finally:
        with _env_lock:
            _env_active -= 1
            if _env_active == 0:
                set_env(_env_saved)


def execute(task: ExposureTask | GroupTask, ctx: WorkerContext) -> TaskResult:
    """Run one task; never raises for a bad input (the error goes in the result)."""
    with task_env(ctx), cpu_threads(ctx.threads):
        return _execute(task, ctx)


def _execute(task: ExposureTask | GroupTask, ctx: WorkerContext) -> TaskResult:
    t0 = time.perf_counter()
    try:
        adapter = load_adapter(ctx.adapter)
        runner = _run_exposure if task.kind == "exposure" else _run_group
        steps = tuple(getattr(adapter, "EXPOSURE_STEPS" if task.kind == "exposure"
                              else "GROUP_STEPS", ()))
        with progress_hook(_step_hook(task, steps)):
            result = runner(task, ctx, adapter)
    except Ami3Error as exc:
        result = TaskResult(task.kind, task.name, error=str(exc).splitlines()[0])
    except OSError as exc:  # a file that could not be read or written, named
        result = TaskResult(task.kind, task.name, error=str(os_error(exc, task.name,
                                                                     "be processed")))
    except Exception as exc:  # noqa: BLE001 - one bad input must not stop the batch
        log.debug("%s", traceback.format_exc())
        result = TaskResult(task.kind, task.name,
                            error=f"{task.name}: internal error {type(exc).__name__}: {exc}")
    result.seconds = time.perf_counter() - t0
    if result.error:  # the runner reports it (once) with the run's outcome
        log.info("failed: %s", result.error)
    return result
