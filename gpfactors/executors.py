"""One interface for the package's independent tasks, on three backends.

The package's parallel work (simulated cloth trajectories, humanoid trials, the expert
fits of a MoCGPDM training loop, benchmark grids) is a list of *tasks*: plain data
(numbers, arrays, strings, dataclasses of them: parameters, seeds, GP hyperparameters),
each handed to a module-level function ``fn(task) -> result``. Nothing else crosses a
process boundary: no gtsam factor (``CustomFactor`` does not pickle), no PyBullet client,
no torch module. A worker rebuilds what it needs from the task, and keeps what is costly
to build (a PyBullet client, the settled cloth, a humanoid world) in its own process,
keyed by plain data (:func:`worker_cache`), for the next task it gets::

    from gpfactors.executors import ExecutorOptions, make_executor

    with make_executor(ExecutorOptions(backend="process", workers=2)) as ex:
        results = ex.map(simulate_one, tasks, names=[f"trajectory {k}" for k in ks])

Backends (``ExecutorOptions.backend``; the command line's ``--backend``):

- ``"serial"``: every task in this process, in order;
- ``"process"`` (the default): ``workers`` persistent local worker processes (default: the
  usable cores), each fed through its own pipe (one task running, a second small one
  waiting); they live until the executor is closed, so a worker's caches serve every task
  it runs;
- ``"ray"``: tasks on a Ray cluster (optional extra: ``pip install "gpfactors[ray]"``):
  the one at ``ray_address`` (``--ray-address``), else at ``$RAY_ADDRESS``, else a Ray
  that this process already joined, else a local Ray started here (and stopped at
  ``close``). ``workers`` caps the tasks in flight (default: no cap, Ray schedules one per
  CPU). Every node needs gpfactors installed (the same version).

Determinism: a task carries its own seed (from its identity: a dataset seed and an index,
a trial index), and :meth:`Executor.map` returns results in the order of the tasks, so
the results are the same for every backend and worker count.

Failures: a task whose worker dies (a killed process, a lost Ray node) runs again once
(``retries``) on another worker; a second loss raises :class:`WorkerLostError` naming
the task. An exception raised by a task itself is not retried: it propagates unchanged
(with the process backend, after the tasks in flight have finished).
"""

from __future__ import annotations

import dataclasses
import importlib
import multiprocessing
import os
import pickle
import sys
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import wait as _wait
from multiprocessing.reduction import ForkingPickler
from typing import Any, Callable, Iterable, Sequence

__all__ = ["BACKENDS", "RAY_INSTALL_HINT", "ExecutorOptions", "Executor", "WorkerLostError", "BackendUnavailableError",
           "make_executor", "run_tasks", "worker_cache", "default_workers", "check_backend"]

BACKENDS = ("serial", "process", "ray")
RAY_INSTALL_HINT = 'pip install "gpfactors[ray]"'


class WorkerLostError(RuntimeError):
    """A task whose worker died (killed, out of memory, a lost Ray node) on every attempt.

    ``task``: the task's name; ``attempts``: how many workers it was given.
    """

    def __init__(self, task: str, attempts: int, detail: str = ""):
        self.task = str(task)
        self.attempts = int(attempts)
        self.detail = str(detail)
        super().__init__(f"{self.task}: its worker died on all {self.attempts} attempts"
                         + (f" ({self.detail})" if self.detail else ""))

    def __reduce__(self):
        return type(self), (self.task, self.attempts, self.detail)


class BackendUnavailableError(ValueError):
    """The backend asked for needs a package that is not installed (a ``ValueError``: the
    command line reports it as bad input, on one line)."""


def default_workers() -> int:
    """The usable cores (the process backend's default worker count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def check_backend(backend: str) -> str:
    """``backend`` if it is one of :data:`BACKENDS`; ValueError naming ``backend`` otherwise."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    return backend


@dataclass(frozen=True)
class ExecutorOptions:
    """How to run a list of tasks (see the module docstring).

    backend: "serial", "process" or "ray".
    workers: process backend: worker processes (default: the usable cores); ray: the most
        tasks in flight (default: no cap); serial: ignored.
    ray_address: the Ray cluster to join (default: ``$RAY_ADDRESS``, else a Ray this
        process joined, else a local one started here).
    start_method: process backend: "forkserver" (default where the platform has it; workers
        forked from a server that imported ``preload`` once), "fork" or "spawn".
    preload: modules the process workers import before their first task (the modules of
        the task functions).
    retries: how many times a task whose worker died runs again (default 1).
    threads: BLAS / torch threads in each process or Ray worker (default 1: the tasks run
        side by side; None leaves them alone).
    initializer: a module-level function each process worker calls once before its first
        task (e.g. one that drops what a forked child inherited from its parent).
    ray_runtime_env: Ray's ``runtime_env`` for a Ray that this executor starts or joins
        (e.g. ``{"working_dir": ...}`` to ship a script's folder to every node).
    """

    backend: str = "process"
    workers: int | None = None
    ray_address: str | None = None
    start_method: str | None = None
    preload: tuple = field(default_factory=tuple)
    retries: int = 1
    threads: int | None = 1
    initializer: Callable[[], None] | None = None
    ray_runtime_env: dict | None = None

    def __post_init__(self):
        check_backend(self.backend)
        if self.workers is not None and (int(self.workers) != self.workers or self.workers < 1):
            raise ValueError(f"workers: expected an integer >= 1, got {self.workers!r}")
        if self.start_method is not None and self.start_method not in multiprocessing.get_all_start_methods():
            raise ValueError(f"start_method: expected one of {multiprocessing.get_all_start_methods()}, "
                             f"got {self.start_method!r}")
        if int(self.retries) != self.retries or self.retries < 0:
            raise ValueError(f"retries: expected an integer >= 0, got {self.retries!r}")
        if self.threads is not None and (int(self.threads) != self.threads or self.threads < 1):
            raise ValueError(f"threads: expected an integer >= 1 or None, got {self.threads!r}")
        object.__setattr__(self, "preload", tuple(self.preload))


# ----------------------------------------------------------------------------------------
# worker side
# ----------------------------------------------------------------------------------------
_CACHE: dict = {}


def worker_cache(key, build: Callable[[], Any]):
    """This process's value for ``key`` (plain, hashable data such as a parameter
    dataclass): ``build()`` on first use, then the same object for every later task."""
    try:
        return _CACHE[key]
    except KeyError:
        value = _CACHE[key] = build()
        return value


def _limit_threads(threads: int | None) -> None:
    if threads is None:
        return
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(threads))
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(int(threads))
    except ImportError:  # pragma: no cover - a dependency of the package
        pass


def _process_worker(conn, preload: tuple, threads: int | None, initializer) -> None:
    """A process backend worker: run ``(index, fn, task)`` messages until ``None`` (or
    until this process's parent closes the pipe)."""
    if hasattr(os, "setsid"):
        # a session of its own: where Linux groups processes by session for CPU shares
        # (autogroup), the workers then count as the separate programs they are instead of
        # sharing their parent's one share; Ctrl-C reaches the parent, which stops them
        os.setsid()
    _CACHE.clear()  # a forked child holds copies of its parent's objects, not usable clients
    _limit_threads(threads)
    for name in preload:
        importlib.import_module(name)
    if initializer is not None:
        initializer()
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        index, fn, task = msg
        try:
            reply = (index, True, fn(task))
        except BaseException as exc:  # noqa: BLE001 - handed to the parent
            reply = (index, False, _portable(exc))
        try:
            conn.send(reply)
        except Exception as exc:  # noqa: BLE001 - a result that does not pickle
            conn.send((index, False, RuntimeError(f"the task's result cannot be sent back: {exc!r}")))


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling, else a RuntimeError carrying its text and traceback."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        return RuntimeError(f"{type(exc).__name__}: {exc}\n{text}")


def _ray_call(fn, task, threads):
    _limit_threads(threads)
    return fn(task)


# ----------------------------------------------------------------------------------------
# executors
# ----------------------------------------------------------------------------------------
class Executor:
    """Runs tasks; use as a context manager or :meth:`close` it.

    :meth:`map` ``(fn, tasks, names=None, on_result=None) -> list``: ``fn(task)`` for every
    task, results in the order of ``tasks``; ``names[i]`` names task i in errors (default
    "task i"); ``on_result(i, result)`` is called as each result arrives (in any order).
    """

    options: ExecutorOptions

    def map(self, fn: Callable, tasks: Sequence, names: Sequence[str] | None = None,
            on_result: Callable[[int, Any], None] | None = None) -> list:
        raise NotImplementedError

    def close(self) -> None:
        """Stop the workers (a no-op for the serial backend)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _names(tasks: Sequence, names) -> list[str]:
    if names is None:
        return [f"task {i}" for i in range(len(tasks))]
    names = [str(n) for n in names]
    if len(names) != len(tasks):
        raise ValueError(f"names: expected {len(tasks)} names (one per task), got {len(names)}")
    return names


class SerialExecutor(Executor):
    """Every task in this process, in order."""

    def __init__(self, options: ExecutorOptions):
        self.options = options

    def map(self, fn, tasks, names=None, on_result=None):
        tasks = list(tasks)
        _names(tasks, names)
        out = []
        for i, task in enumerate(tasks):
            out.append(fn(task))
            if on_result is not None:
                on_result(i, out[-1])
        return out


class _Worker:
    def __init__(self, ctx, options: ExecutorOptions):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_process_worker,
                                   args=(child, options.preload, options.threads, options.initializer), daemon=True)
        self.process.start()
        child.close()
        self.tasks: list[int] = []  # sent and not answered, in the order the worker runs them

    def stop(self, timeout: float = 5.0) -> None:
        try:
            if self.process.is_alive():
                self.conn.send(None)
        except (OSError, ValueError):
            pass
        self.process.join(timeout)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.conn.close()


#: a worker gets a second task before it answers the first only where both messages are
#: this small (so that sending one never waits on a worker that is sending its answer)
_QUEUE_BYTES = 32 * 1024


class ProcessExecutor(Executor):
    """``workers`` persistent local processes (see the module docstring); each runs one task
    at a time and holds a second, small one in its pipe, so it does not wait on this
    process between tasks."""

    def __init__(self, options: ExecutorOptions):
        self.options = options
        self.workers = int(options.workers or default_workers())
        method = options.start_method
        if method is None:
            method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
        self._ctx = multiprocessing.get_context(method)
        if method == "forkserver":
            self._ctx.set_forkserver_preload(["gpfactors.executors", *options.preload])
        self._pool = [_Worker(self._ctx, options) for _ in range(self.workers)]

    @property
    def pids(self) -> list[int]:
        """The worker processes' ids (for tests and monitoring)."""
        return [w.process.pid for w in self._pool]

    def _replace(self, w: _Worker) -> _Worker:
        w.stop(timeout=0.1)
        new = _Worker(self._ctx, self.options)
        self._pool[self._pool.index(w)] = new
        return new

    def map(self, fn, tasks, names=None, on_result=None):
        tasks = list(tasks)
        names = _names(tasks, names)
        if self._pool is None:
            raise ValueError("executor: closed")
        results: list = [None] * len(tasks)
        todo = list(range(len(tasks)))[::-1]  # a stack: pop() gives the next task
        attempts = [0] * len(tasks)
        messages: dict[int, bytes] = {}
        failure: BaseException | None = None

        def message(i: int) -> bytes:
            if i not in messages:
                messages[i] = bytes(ForkingPickler.dumps((i, fn, tasks[i])))
            return messages[i]

        try:
            while todo or any(w.tasks for w in self._pool):
                for w in list(self._pool):
                    while todo and failure is None and (
                            not w.tasks or (len(w.tasks) == 1 and len(message(todo[-1])) <= _QUEUE_BYTES
                                            and len(message(w.tasks[0])) <= _QUEUE_BYTES)):
                        if not w.tasks and not w.process.is_alive():  # died while idle: no task lost
                            w = self._replace(w)
                        i = todo.pop()
                        attempts[i] += 1
                        w.tasks.append(i)
                        w.conn.send_bytes(message(i))
                busy = [w for w in self._pool if w.tasks]
                if not busy:
                    break
                ready = set(_wait([w.conn for w in busy] + [w.process.sentinel for w in busy]))
                for w in busy:
                    if w.conn in ready or (w.process.sentinel in ready and w.conn.poll()):
                        try:
                            index, ok, value = w.conn.recv()
                        except (EOFError, OSError):
                            pass  # died mid-reply: handled as a death below
                        else:
                            w.tasks.remove(index)
                            messages.pop(index, None)
                            if ok:
                                results[index] = value
                                if on_result is not None:
                                    on_result(index, value)
                            elif failure is None:
                                failure = value
                            continue
                    if w.process.sentinel in ready or not w.process.is_alive():
                        lost, queued, code = w.tasks[0], w.tasks[1:], w.process.exitcode
                        self._replace(w)
                        for i in reversed(queued):  # not started: no attempt lost
                            attempts[i] -= 1
                            todo.append(i)
                        if attempts[lost] > self.options.retries:
                            failure = failure or WorkerLostError(names[lost], attempts[lost], f"exit code {code}")
                        elif failure is None:
                            todo.append(lost)
        except BaseException:
            self.close(kill=True)
            raise
        if failure is not None:
            raise failure
        return results

    def close(self, kill: bool = False) -> None:
        if self._pool is None:
            return
        for w in self._pool:
            if kill:
                w.process.kill()
            w.stop()
        self._pool = None


def _import_ray():
    try:
        import ray
    except ImportError:
        raise BackendUnavailableError(f"backend: 'ray' needs Ray, which is not installed; install it with: "
                                      f"{RAY_INSTALL_HINT}") from None
    return ray


class RayExecutor(Executor):
    """Tasks on a Ray cluster (see the module docstring)."""

    def __init__(self, options: ExecutorOptions):
        ray = self._ray = _import_ray()
        self.options = options
        self._owns = False
        address = options.ray_address or os.environ.get("RAY_ADDRESS") or None
        if not ray.is_initialized():
            self._owns = address is None
            ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False,
                     runtime_env=options.ray_runtime_env)
        self._remote = ray.remote(num_cpus=1, max_retries=int(options.retries))(_ray_call)

    def map(self, fn, tasks, names=None, on_result=None):
        ray = self._ray
        tasks = list(tasks)
        names = _names(tasks, names)
        cap = int(self.options.workers) if self.options.workers else len(tasks)
        results: list = [None] * len(tasks)
        pending: dict = {}
        todo = list(range(len(tasks)))[::-1]
        lost = (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError,
                ray.exceptions.OwnerDiedError)
        while todo or pending:
            while todo and len(pending) < cap:
                i = todo.pop()
                pending[self._remote.remote(fn, tasks[i], self.options.threads)] = i
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                i = pending.pop(ref)
                try:
                    value = ray.get(ref)
                except lost as exc:
                    for other in pending:
                        ray.cancel(other, force=True)
                    raise WorkerLostError(names[i], 1 + int(self.options.retries), type(exc).__name__) from None
                except ray.exceptions.RayTaskError as exc:
                    for other in pending:
                        ray.cancel(other)
                    cause = getattr(exc, "cause", None)
                    raise (cause if isinstance(cause, BaseException) else exc) from None
                results[i] = value
                if on_result is not None:
                    on_result(i, value)
        return results

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False


def make_executor(options: ExecutorOptions | None = None, **kwargs) -> Executor:
    """An executor for ``options`` (or ``ExecutorOptions(**kwargs)``); the ray backend
    raises :class:`BackendUnavailableError` with the install hint where Ray is missing."""
    if options is None:
        options = ExecutorOptions(**kwargs)
    elif kwargs:
        raise ValueError("make_executor: give options or keyword arguments, not both")
    if options.backend == "serial":
        return SerialExecutor(options)
    if options.backend == "process":
        return ProcessExecutor(options)
    return RayExecutor(options)


def run_tasks(fn: Callable, tasks: Iterable, options: ExecutorOptions | None = None, names=None,
              on_result=None) -> list:
    """``fn(task)`` for every task on a fresh executor for ``options`` (closed after);
    results in the order of ``tasks``. Fewer tasks than workers start fewer processes."""
    tasks = list(tasks)
    options = options or ExecutorOptions()
    if options.backend == "process" and tasks:
        options = dataclasses.replace(options, workers=min(int(options.workers or default_workers()), len(tasks)))
    with make_executor(options) as ex:
        return ex.map(fn, tasks, names=names, on_result=on_result)
