"""Where work runs: one picklable function mapped over items, on local processes or a Ray cluster.

    from slipviz.engine import Engine, run_tasks
    squares = run_tasks(square, range(100), Engine(workers=2))             # local processes
    squares = run_tasks(square, range(100), Engine("ray", address="auto"))  # a Ray cluster

Results come back in input order whatever order they finish in, so a parallel
run returns what a serial one returns. The RecordingWarnings a task raises are
re-emitted in the caller as the same one-line warnings; an error a task raises
(a SlipvizError, say) is raised in the caller as it is. `setup`, when given,
runs once per worker process (a model loaded once, not once per item) and its
value is the task's first argument. Every task runs on one thread in torch
and in BLAS (numpy's matrix products): features, scores and trained models
then do not depend on how many workers there are or how many cores a node
has, and two workers do not fight over two cores.

Ctrl-C stops cleanly: queued work is cancelled, running workers are stopped
(their atomic writes leave nothing half-written) and KeyboardInterrupt reaches
the caller. Ray is used through its own API only: tasks with `max_retries` (a
worker that dies is retried, the result stays complete), actors for `setup`.
This module belongs to no layer: it imports only slipviz.errors.
"""

from __future__ import annotations

import os
import pickle
import sys
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

from slipviz.errors import RecordingWarning, SlipvizError

ENGINES = ("local", "ray")
#: a Ray task whose worker process dies (killed, out of memory, a node lost) runs again up to this often
RAY_MAX_RETRIES = 3
RAY_INSTALL = "pip install 'slipviz[ray]'"


class EngineError(SlipvizError):
    """The engine cannot run the work (Ray missing, a cluster that cannot be reached, a worker lost)."""


class TaskError(Exception):
    """A task's exception that could not travel back as itself (not picklable): its type and message."""


def default_workers() -> int:
    """All the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class Engine:
    """How to run many tasks: `kind` local (processes on this machine) or ray; `workers` 0 = all cores.

    `address` (Ray only): None starts a Ray instance on this machine, "auto"
    joins the cluster this machine belongs to, "HOST:PORT" the cluster whose head is there.
    With Ray, `workers` caps the actors of a `setup` (0: one per CPU of the cluster).
    """

    kind: str = "local"
    workers: int = 0
    address: str | None = None

    def __post_init__(self):
        if self.kind not in ENGINES:
            raise EngineError(f"unknown engine {self.kind!r}; use one of {', '.join(ENGINES)}")
        if not isinstance(self.workers, int) or self.workers < 0:
            raise EngineError(f"--workers {self.workers!r} must be 0 (all cores) or more")
        if self.address is not None and self.kind != "ray":
            raise EngineError(f"--address {self.address} needs --engine ray")

    def check(self) -> "Engine":
        """self, or EngineError when the engine cannot be used here (Ray not installed, nothing listening at
        --address). Call before any work."""
        if self.kind == "ray":
            _ray()
            if self.address not in (None, "auto"):
                _check_reachable(self.address)
        return self

    def local_workers(self, n_items: int, min_items_per_worker: int = 1) -> int:
        """Processes a local run of n_items uses (1: in this process)."""
        workers = default_workers() if self.workers == 0 else self.workers
        return max(1, min(workers, n_items // max(1, min_items_per_worker)))

    def describe(self) -> str:
        if self.kind == "ray":
            return f"ray ({self.address or 'local instance'})"
        return f"local ({self.workers or default_workers()} workers)"


SERIAL = Engine(workers=1)


def _identity(value):
    return value


def shared(value) -> Callable[[], Any]:
    """A `setup` that hands `value` (a table, a model) to every worker, sent once to each."""
    from functools import partial

    return partial(_identity, value)


def run_tasks(
    fn: Callable,
    items: Iterable,
    engine: Engine | None = None,
    *,
    setup: Callable[[], Any] | None = None,
    on_result: Callable[[int, Any], None] | None = None,
    min_items_per_worker: int = 1,
) -> list:
    """[fn(item) for item in items] (fn(state, item) with `setup`), run by `engine`, in input order.

    `on_result(index, result)` runs in the caller as each result arrives (a
    progress bar). Locally, fewer than `min_items_per_worker` items per worker
    use fewer workers (a pool's start-up costs more than it saves); one worker
    runs in this process.
    """
    engine = engine or Engine()
    items = list(items)
    if not items:
        return []
    results: list = [None] * len(items)

    def arrive(index: int, outcome) -> None:
        value = _unwrap(outcome)
        results[index] = value
        if on_result is not None:
            on_result(index, value)

    if engine.kind == "ray":
        _run_ray(fn, items, engine, setup, arrive)
    elif engine.local_workers(len(items), min_items_per_worker) == 1:
        state = setup() if setup is not None else None
        for i, item in enumerate(items):
            arrive(i, _call(fn, state, setup is not None, item))
    else:
        _run_local(fn, items, engine.local_workers(len(items), min_items_per_worker), setup, arrive)
    return results


# ---------------------------------------------------------------- the task wrapper (runs in the worker)


@contextmanager
def one_thread():
    """The block on one thread in torch (when loaded) and in the BLAS libraries: a matrix product's rounding
    depends on how many threads share it, so a result must not depend on the worker count or the node's cores."""
    from threadpoolctl import threadpool_limits  # scikit-learn's dependency, so always there

    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    if torch is not None:
        torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        if torch is not None:
            torch.set_num_threads(before)


def _call(fn: Callable, state, with_state: bool, item) -> tuple:
    """("ok", value, warnings) or ("error", exception, warnings): errors travel as values, never as a worker's crash."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RecordingWarning)
        try:
            with one_thread():
                value = fn(state, item) if with_state else fn(item)
            outcome: tuple = ("ok", value)
        except Exception as exc:  # noqa: BLE001 - re-raised in the caller
            outcome = ("error", _portable(exc))
    return (*outcome, [str(w.message) for w in caught if issubclass(w.category, RecordingWarning)])


def _portable(exc: Exception) -> Exception:
    """The exception itself when it survives pickling, else one of the same kind with its message."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        kind = SlipvizError if isinstance(exc, SlipvizError) else TaskError
        return kind(f"{exc}" if kind is SlipvizError else f"{type(exc).__name__}: {exc}")


def _unwrap(outcome: tuple):
    status, value, warned = outcome
    for text in warned:  # the same one-line warnings a serial run prints
        warnings.warn(text, RecordingWarning, stacklevel=3)
    if status == "error":
        raise value
    return value


# ---------------------------------------------------------------- local processes

_STATE: Any = None  # a worker's setup() value
#: libraries that run threads of their own once loaded: a process holding them is not forked
THREADED_MODULES = ("torch", "rerun_bindings")


def _init_worker(setup) -> None:
    import signal

    global _STATE
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's: it cancels and stops the workers
    # stopped by the caller: exit through Python, so atomic writes remove their temp files
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    _STATE = setup() if setup is not None else None


def _local_call(job: tuple) -> tuple:
    fn, with_state, item = job
    return _call(fn, _STATE, with_state, item)


def _run_local(fn, items: Sequence, workers: int, setup, arrive) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    # fork starts in milliseconds; a forked child of a process already running torch's OpenMP threads or
    # Rerun's (Rust) threads can deadlock, so such a caller gets spawn, which re-imports
    threaded = any(name in sys.modules for name in THREADED_MODULES)
    method = "spawn" if threaded or sys.platform != "linux" else "fork"
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method),
                               initializer=_init_worker, initargs=(setup,))
    try:
        futures = {pool.submit(_local_call, (fn, setup is not None, item)): i for i, item in enumerate(items)}
        for future in as_completed(futures):
            arrive(futures[future], future.result())
    except BrokenProcessPool:
        _stop(pool)
        raise EngineError("a worker process died (killed, or out of memory); run again, or with --workers 1") from None
    except BaseException:  # Ctrl-C or an error: cancel the queued work, stop the running workers, keep nothing half-done
        _stop(pool)
        raise
    pool.shutdown()


#: how long stopped workers get to finish their atomic writes before they are killed
STOP_GRACE_S = 3.0


def _stop(pool) -> None:
    import signal

    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        try:
            os.kill(process.pid, signal.SIGTERM)
        except (ProcessLookupError, TypeError):
            pass
    deadline = time.monotonic() + STOP_GRACE_S
    for process in processes:
        process.join(timeout=max(0.0, deadline - time.monotonic()))
    # A worker blocked writing its finished result into the pool's full pipe never gets to run its SIGTERM
    # handler, and the pool's own thread waits for it at exit (a hang seen 1 in ~10 Ctrl-Cs): it is killed.
    # Its task is done, so no temp file of it is left; one killed mid-write leaves a temp file that
    # remove_dead_temps clears later.
    for process in processes:
        if process.is_alive():
            try:
                os.kill(process.pid, signal.SIGKILL)
            except (ProcessLookupError, TypeError):
                pass
            process.join(timeout=5)


# ---------------------------------------------------------------- Ray


def _ray():
    try:
        import ray
    except ImportError:
        raise EngineError(f"--engine ray needs Ray, which is not installed; {RAY_INSTALL}") from None
    return ray


def ray_connect(engine: Engine):
    """The ray module, initialised for `engine` (an instance already initialised in this process is used as it is)."""
    ray = _ray()
    if not ray.is_initialized():
        if engine.address not in (None, "auto"):
            _check_reachable(engine.address)  # Ray itself waits minutes on an address nothing listens at
        options: dict = dict(log_to_driver=False, configure_logging=True, logging_level="error")
        if engine.address is None:
            options.update(num_cpus=engine.workers or None, include_dashboard=False)
        try:
            ray.init(address=engine.address, **options)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise EngineError(f"cannot reach the Ray cluster at {engine.address} ({str(exc).splitlines()[0][:160]}); "
                              "start it with `ray start --head` or check --address") from None
    return ray


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """EngineError unless something accepts connections at HOST:PORT (a Ray head's GCS port)."""
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise EngineError(f"--address {address!r} is not HOST:PORT; give the head node's, e.g. 10.0.0.5:6379, or 'auto'")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise EngineError(f"cannot reach the Ray cluster at {address} ({exc.strerror or exc}); start its head with "
                          "`ray start --head --port=6379` or check --address") from None


class _Actor:
    """One worker holding setup()'s value (a model loaded once) for all the items it is given."""

    def __init__(self, setup):
        self.state = setup()

    def call(self, fn, index: int, item) -> tuple:
        return index, _call(fn, self.state, True, item)


#: thread-count variables read once, when a library loads: OpenBLAS loaded for one thread rounds differently from
#: one loaded for several and limited to one (tasks run limited to one thread, see one_thread)
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def thread_env() -> dict[str, str]:
    """This process's thread variables (as its libraries saw them) for Ray's workers, which Ray starts with 1."""
    return {name: os.environ.get(name) or str(default_workers()) for name in THREAD_VARIABLES}


def _ray_task(fn, index: int, item) -> tuple:
    return index, _call(fn, None, False, item)


def _run_ray(fn, items: Sequence, engine: Engine, setup, arrive) -> None:
    ray = ray_connect(engine)
    env = {"env_vars": thread_env()}  # the results then equal this process's own
    if setup is None:
        task = ray.remote(max_retries=RAY_MAX_RETRIES, runtime_env=env)(_ray_task)
        pending = [task.remote(fn, i, item) for i, item in enumerate(items)]
        actors = []
    else:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        n = max(1, min(engine.workers or cpus, cpus, len(items)))
        actor_class = ray.remote(max_restarts=RAY_MAX_RETRIES, max_task_retries=RAY_MAX_RETRIES, runtime_env=env)(_Actor)
        actors = [actor_class.remote(setup) for _ in range(n)]
        # one call queued per item, spread over the actors; an actor that dies restarts and its calls run again
        pending = [actors[i % n].call.remote(fn, i, item) for i, item in enumerate(items)]
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            try:
                index, outcome = ray.get(ready[0])
            except ray.exceptions.RayError as exc:  # a task that failed RAY_MAX_RETRIES times, a lost node
                raise EngineError(f"a Ray task failed ({str(exc).splitlines()[0][:200]}); check the cluster "
                                  "(`ray status`) and run again") from None
            arrive(index, outcome)
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=setup is None)
        raise
    finally:
        for actor in actors:
            ray.kill(actor)
