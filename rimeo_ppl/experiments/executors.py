"""Executors: where the runner's tasks run (``--executor local|ray``).

An :class:`Executor` runs picklable tasks ``fn(*args)`` and hands back each one's
:class:`Outcome` as it finishes, in any order: ``slots``, ``submit(key, fn, args)``,
``next_outcome()`` and ``close(cancel=False)`` are the whole interface
(``docs/experiments.md``; :mod:`.schedule` does the shards, the retries and the progress).
"""

from __future__ import annotations

import pickle
import signal
import time
import traceback
from collections import deque
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any

from ..errors import RimeoError
from .spec import ExperimentError

__all__ = [
    "EXECUTORS",
    "Executor",
    "ExecutorError",
    "InlineExecutor",
    "Outcome",
    "ProcessExecutor",
    "RayExecutor",
    "guarded",
    "make_executor",
]


class ExecutorError(RimeoError, RuntimeError):
    """An executor could not start (e.g. no Ray cluster at the given address)."""


@dataclass
class Outcome:
    """A finished task: ``value`` or ``error`` (``"Type: message"``) with its traceback
    text and, when it pickles, the ``exception`` itself; ``fatal``: an error that every
    task would meet (an ``ImportError``, e.g. a missing extra), so retrying or going on
    is pointless; ``seconds`` is the task's own time (0 if unknown)."""

    key: Hashable
    value: Any = None
    error: str | None = None
    traceback: str = ""
    seconds: float = 0.0
    exception: BaseException | None = None
    fatal: bool = False

    @property
    def ok(self) -> bool:
        return self.error is None


def _portable(exc: BaseException) -> BaseException | None:
    """``exc`` if it survives pickling (to come back from a worker), else ``None``."""
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:  # an exception holding a lock, a generator, ...
        return None
    return exc


def guarded(fn: Callable, args: tuple) -> tuple:
    """Run ``fn(*args)``: ``("ok", value, "", seconds)`` or ``("error", "Type: message",
    traceback, seconds, exception or None, fatal)``.  ``KeyboardInterrupt`` and
    ``SystemExit`` are not caught."""
    t0 = time.perf_counter()
    try:
        value = fn(*args)
    except Exception as exc:  # reported to the caller, who retries or reports it
        return ("error", f"{type(exc).__name__}: {exc}", traceback.format_exc(),
                time.perf_counter() - t0, _portable(exc), isinstance(exc, ImportError))
    return "ok", value, "", time.perf_counter() - t0


def _outcome(key: Hashable, packed: tuple) -> Outcome:
    status, value, tb, seconds = packed[:4]
    if status == "ok":
        return Outcome(key, value=value, seconds=seconds)
    return Outcome(key, error=value, traceback=tb, seconds=seconds, exception=packed[4],
                   fatal=packed[5])


def _crash(key: Hashable, exc: BaseException) -> Outcome:
    """An outcome for a task whose worker failed (not the task's own exception)."""
    return Outcome(key, error=f"{type(exc).__name__}: {exc}",
                   traceback="".join(traceback.format_exception(exc)))


class Executor:
    """The interface (module docstring)."""

    name = "executor"
    slots = 1

    def submit(self, key: Hashable, fn: Callable, args: tuple) -> None:
        raise NotImplementedError

    def next_outcome(self) -> Outcome:
        raise NotImplementedError

    def close(self, cancel: bool = False) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(cancel=exc_type is not None)
        return False


class InlineExecutor(Executor):
    """Each task in the caller's process, when its outcome is asked for."""

    name = "local"
    slots = 1

    def __init__(self):
        self._queue: deque = deque()

    def submit(self, key, fn, args):
        self._queue.append((key, fn, args))

    def next_outcome(self):
        if not self._queue:
            raise ExecutorError("no task submitted")
        key, fn, args = self._queue.popleft()
        return _outcome(key, guarded(fn, args))

    def close(self, cancel=False):
        self._queue.clear()


def _init_worker() -> None:
    """A worker process (never the caller's): one torch thread; Ctrl-C is the caller's
    to handle (it stops the workers)."""
    import torch

    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class ProcessExecutor(Executor):
    """``jobs`` spawned worker processes (:class:`concurrent.futures.ProcessPoolExecutor`).

    A worker that dies (killed, out of memory) breaks the pool: every task then in it
    gets an error outcome and the pool is started again for the next submission."""

    name = "local"

    def __init__(self, jobs: int):
        if jobs < 1:
            raise ExperimentError(f"jobs must be >= 1, got {jobs}")
        self.slots = jobs
        self._pool = None
        self._futures: dict = {}

    def _ensure_pool(self):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        if self._pool is None or getattr(self._pool, "_broken", False):
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = ProcessPoolExecutor(max_workers=self.slots,
                                             mp_context=mp.get_context("spawn"),
                                             initializer=_init_worker)
        return self._pool

    def submit(self, key, fn, args):
        fut = self._ensure_pool().submit(guarded, fn, args)
        self._futures[fut] = key

    def next_outcome(self):
        from concurrent.futures import FIRST_COMPLETED, wait

        if not self._futures:
            raise ExecutorError("no task submitted")
        done, _ = wait(list(self._futures), return_when=FIRST_COMPLETED)
        fut = next(iter(done))
        key = self._futures.pop(fut)
        try:
            return _outcome(key, fut.result())
        except Exception as exc:  # the worker died or the result did not unpickle
            return _crash(key, exc)

    def close(self, cancel=False):
        pool, self._pool = self._pool, None
        self._futures.clear()
        if pool is None:
            return
        if cancel:
            # Stop running tasks too: the workers would otherwise finish them first.
            procs = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=5)
        else:
            pool.shutdown(wait=True)


def _ray_task(fn: Callable, args: tuple) -> tuple:
    """The body of a Ray task (a Ray worker process, never the caller's): one torch
    thread, then :func:`guarded`."""
    import torch

    torch.set_num_threads(1)
    return guarded(fn, args)


class RayExecutor(Executor):
    """Ray tasks of one CPU each (:func:`ray.remote`, no Ray-level retries: the runner
    retries once).

    Args:
        address: ``None`` starts a local Ray instance (``num_cpus`` CPUs, default all);
            ``"auto"`` joins the cluster this machine belongs to (``ray start``);
            ``"HOST:PORT"`` (or ``ray://HOST:PORT``) a given one.  An already initialized
            Ray (``ray.init`` by the caller) is used as it is.
        num_cpus: CPUs of a local instance started here.
        max_in_flight: cap on tasks running at once (default: the cluster's CPUs).
    """

    name = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None,
                 max_in_flight: int | None = None):
        from ..extras import require

        ray = require("ray", "ray", "--executor ray")
        self._ray = ray
        self._owns = False
        if not ray.is_initialized():
            kwargs: dict = {"include_dashboard": False, "log_to_driver": True,
                            "configure_logging": False}
            if address is None:  # a new local instance, never someone's running cluster
                kwargs["num_cpus"] = num_cpus
                self._owns = True  # ours: shut it down in close()
            try:
                ray.init(address="local" if address is None else address, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = "a local Ray instance" if address is None else \
                    f"the Ray cluster at {address!r}"
                raise ExecutorError(
                    f"--executor ray: cannot start or join {where} ({type(exc).__name__}: "
                    f"{exc}). Is `ray start --head` running there? With Ray's token "
                    f"authentication, set RAY_AUTH_MODE=token and give this machine the "
                    f"cluster's token (~/.ray/auth_token or RAY_AUTH_TOKEN); "
                    f"docs/distributed.md") from exc
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.slots = max(1, min(cpus, max_in_flight or cpus))
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        self._refs: dict = {}

    def submit(self, key, fn, args):
        ref = self._remote.remote(fn, args)
        self._refs[ref] = key

    def next_outcome(self):
        if not self._refs:
            raise ExecutorError("no task submitted")
        ready, _ = self._ray.wait(list(self._refs), num_returns=1)
        ref = ready[0]
        key = self._refs.pop(ref)
        try:
            return _outcome(key, self._ray.get(ref))
        except Exception as exc:  # the worker died, the node went away, ...
            return _crash(key, exc)

    def close(self, cancel=False):
        refs, self._refs = list(self._refs), {}
        if cancel:
            for ref in refs:
                try:
                    self._ray.cancel(ref, force=True)
                except Exception:  # already finished, or not cancellable
                    pass
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
            self._owns = False


#: ``--executor`` names.
EXECUTORS = ("local", "ray")


def make_executor(name: str = "local", *, jobs: int | None = None,
                  address: str | None = None) -> Executor:
    """``local``: in this process for one job, else ``jobs`` worker processes; ``ray``:
    :class:`RayExecutor` (``jobs`` caps the tasks in flight and sets the CPUs of a local
    instance started here)."""
    if name == "local":
        if address is not None:
            raise ExperimentError("--address applies to --executor ray only")
        jobs = 1 if jobs is None else jobs
        return InlineExecutor() if jobs == 1 else ProcessExecutor(jobs)
    if name == "ray":
        return RayExecutor(address, num_cpus=jobs if address is None else None,
                           max_in_flight=jobs)
    raise ExperimentError(f"unknown executor {name!r}; choose from {', '.join(EXECUTORS)}")
