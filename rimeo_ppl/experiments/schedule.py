"""Resumable execution of experiments: shards, executors, retries, one progress bar
(the steps, the shard format and the failure rules: ``docs/experiments.md``)."""

from __future__ import annotations

import json
import logging
import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..data import atomic_write, read_npz
from ..errors import RimeoError
from .executors import Executor, make_executor
from .runner import RunResult, merge, run_one, write_results
from .spec import Cell, ExperimentError, ExperimentSpec, config_key

__all__ = ["SHARD_FORMAT", "Cell", "ExecuteOptions", "Failure", "Interrupted",
           "OutputFolderError", "RunsFailedError", "ShardError", "ShardMismatchError",
           "execute", "finished_shards", "load_shard", "prepare_output", "run_experiment",
           "save_shard", "shard_path"]

log = logging.getLogger("rimeo_ppl.experiments")

SHARD_FORMAT = 1
SHARDS = "runs"


class OutputFolderError(RimeoError, OSError):
    """The output folder cannot be created or written (names the folder)."""


class ShardMismatchError(RimeoError, ValueError):
    """The output folder holds shards of another configuration (names what differs)."""


class ShardError(RimeoError, ValueError):
    """A shard that cannot be read (it is then run again)."""


@dataclass
class Failure:
    """A run that failed every try: its cell's label, the run, the last error."""

    label: str
    run: int
    error: str
    traceback: str = ""
    tries: int = 1


class RunsFailedError(RimeoError, RuntimeError):
    """Some runs failed every try (``failures``); the others finished and are kept."""

    def __init__(self, failures: list[Failure], finished: int, total: int):
        self.failures = failures
        lines = [f"{len(failures)} of {total} run(s) failed after "
                 f"{failures[0].tries} tries each ({finished} finished and kept):"]
        lines += [f"  {f.label} run {f.run}: {f.error}" for f in failures]
        lines.append("rerun the same command to try the failed runs again")
        super().__init__("\n".join(lines))


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`execute`: ``finished`` of ``total`` runs are kept as shards
    in ``folders``; the same command resumes."""

    def __init__(self, finished: int, total: int, folders: list[Path]):
        self.finished, self.total, self.folders = finished, total, folders
        where = ", ".join(str(Path(f) / SHARDS) for f in folders) or "memory (no --out)"
        super().__init__(f"interrupted: {finished} of {total} runs finished and kept in "
                         f"{where}; run the same command again to resume")


# ---------------------------------------------------------------------- shards
def shard_path(out: str | os.PathLike, run: int) -> Path:
    """``OUT/runs/run-NNNNN.npz``."""
    return Path(out) / SHARDS / f"run-{run:05d}.npz"


def prepare_output(out: str | os.PathLike, *, shards: bool = True) -> Path:
    """Create ``out`` (and ``out/runs`` for ``shards``) and check that files can be
    written there (a probe file written atomically, then removed);
    :class:`OutputFolderError` otherwise."""
    out = Path(out)
    where = out / SHARDS if shards else out
    probe = where / f".write-check-{os.getpid()}"
    try:
        if out.exists() and not out.is_dir():
            raise OutputFolderError(f"{out} is a file")
        where.mkdir(parents=True, exist_ok=True)
        atomic_write(probe, lambda fh: fh.write(b"ok"))
        probe.unlink()
    except (OSError, ValueError) as exc:
        raise OutputFolderError(f"output folder {out}: cannot write results there "
                                f"({type(exc).__name__}: {exc}); choose another --out"
                                ) from exc
    return out


def save_shard(out: str | os.PathLike, result: RunResult) -> Path:
    """Write one run's shard atomically; returns its path."""
    config = result.config or {}
    meta = {"format": SHARD_FORMAT, "run": result.run, "config_key": config_key(config),
            "config": config, "metrics": result.metrics, "evaluations": result.evaluations,
            "seconds": result.seconds}
    members = {f"a/{k}": np.asarray(v) for k, v in result.arrays.items()}
    members["meta"] = np.array(json.dumps(meta))
    path = shard_path(out, result.run)
    atomic_write(path, lambda fh: np.savez(fh, **members))
    return path


def load_shard(path: str | os.PathLike) -> RunResult:
    """The :class:`.runner.RunResult` of a shard (:class:`ShardError` if unreadable)."""
    path = Path(path)
    try:
        members = read_npz(path)  # pickle-free, every member checked
        meta = json.loads(str(members.pop("meta")))
        if meta.get("format") != SHARD_FORMAT:
            raise ShardError(f"shard format {meta.get('format')!r}, expected {SHARD_FORMAT}")
        arrays = {k[2:]: v for k, v in members.items() if k.startswith("a/")}
        return RunResult(int(meta["run"]), meta["metrics"], arrays, meta["evaluations"],
                         float(meta["seconds"]), meta["config"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ShardError(f"{path}: unreadable shard ({type(exc).__name__}: {exc})") from exc


def _differences(a: dict, b: dict) -> str:
    keys = sorted((set(a) | set(b)) - {"runs"})
    diff = [f"{k} {json.dumps(a.get(k), default=str)} vs {json.dumps(b.get(k), default=str)}"
            for k in keys if json.dumps(a.get(k), sort_keys=True, default=str)
            != json.dumps(b.get(k), sort_keys=True, default=str)]
    return "; ".join(diff) or "the configuration"


def finished_shards(out: str | os.PathLike, spec: ExperimentSpec, *,
                    fresh: bool = False) -> dict[int, RunResult]:
    """The finished runs ``0 .. spec.runs - 1`` of ``out/runs`` (an unreadable shard, or
    one whose own run index is not the one in its name, is left out, to be run again and
    overwritten; ``fresh``: remove the shards instead).  Raises
    :class:`ShardMismatchError` if a shard comes from another configuration."""
    config = spec.config()
    key = config_key(config)
    done: dict[int, RunResult] = {}
    for run in range(spec.runs):
        path = shard_path(out, run)
        if not path.exists():
            continue
        if fresh:
            path.unlink()
            continue
        try:
            res = load_shard(path)
        except ShardError as exc:
            log.warning("%s; running it again", exc)
            continue
        if res.run != run:  # keyed by content: a shard copied under another run's name
            log.warning("%s holds run %d, not run %d; running it again", path, res.run, run)
            continue
        if config_key(res.config or {}) != key:
            raise ShardMismatchError(
                f"{Path(out) / SHARDS} holds runs of another configuration than this "
                f"{spec.name} ({_differences(res.config or {}, config)}): choose another "
                f"--out, or pass --fresh to discard them")
        done[run] = res
    return done


# ---------------------------------------------------------------------- execution
@dataclass
class ExecuteOptions:
    """How :func:`execute` runs its tasks (its keyword arguments, less the executor's)."""

    retries: int = 1
    progress: bool = True
    fresh: bool = False
    desc: str | None = None
    on_cell_done: Callable[[int, list[RunResult]], None] | None = None
    task: Callable[[ExperimentSpec, int], RunResult] = run_one


@dataclass
class _Execution:
    """One execution's state: the cells, their finished runs, the runs to do, the tries
    and failures so far."""

    cells: Sequence[Cell]
    done: list[dict[int, RunResult]]
    options: ExecuteOptions
    todo: deque = field(default_factory=deque)
    tries: dict = field(default_factory=dict)
    failures: list[Failure] = field(default_factory=list)
    completed: set = field(default_factory=set)
    count: int = 0

    @property
    def total(self) -> int:
        return sum(c.spec.runs for c in self.cells)

    def cell_ready(self, ci: int) -> None:
        """Call ``on_cell_done`` once, as soon as cell ``ci`` is complete."""
        runs = self.cells[ci].spec.runs
        if ci not in self.completed and len(self.done[ci]) == runs:
            self.completed.add(ci)
            if self.options.on_cell_done is not None:
                self.options.on_cell_done(ci, [self.done[ci][r] for r in range(runs)])

    def kept(self) -> int:
        """Finished runs: the shards on disk (one may have landed just before an
        interrupt), or the results in memory for a cell without a folder."""
        return sum(len(d) if c.out is None else
                   sum(shard_path(c.out, r).exists() for r in range(c.spec.runs))
                   for c, d in zip(self.cells, self.done))

    def record(self, outcome, bar) -> None:
        """Keep a finished task's result, or retry it, or record its failure."""
        ci, r = outcome.key
        cell = self.cells[ci]
        if outcome.ok:
            if cell.out is not None:
                save_shard(cell.out, outcome.value)
            self.done[ci][r] = outcome.value
            self.count += 1
            bar.update(1)
            log.info("%s: run %d/%d done (%.2f s)", cell.label, self.count, self.total,
                     outcome.value.seconds)
            self.cell_ready(ci)
        elif outcome.fatal:  # every run would fail so: stop now, with the error itself
            log.error("%s run %d failed: %s\n%s", cell.label, r, outcome.error,
                      outcome.traceback)
            if outcome.exception is not None:
                raise outcome.exception  # the run's own error, re-raised
            raise RunsFailedError(
                [Failure(cell.label, r, outcome.error, outcome.traceback, self.tries[ci, r])],
                self.count, self.total)
        elif self.tries[ci, r] <= self.options.retries:
            log.warning("%s run %d failed (%s); trying again", cell.label, r, outcome.error)
            self.todo.appendleft((ci, r))
        else:
            log.error("%s run %d failed after %d tries: %s\n%s", cell.label, r,
                      self.tries[ci, r], outcome.error, outcome.traceback)
            self.failures.append(Failure(cell.label, r, outcome.error, outcome.traceback,
                                         self.tries[ci, r]))
            bar.set_postfix_str(f"{len(self.failures)} failed")

    def run(self, executor: Executor, bar) -> None:
        """Keep ``executor.slots`` tasks submitted until every run is done or failed."""
        in_flight = 0
        while self.todo or in_flight:
            while self.todo and in_flight < executor.slots:
                ci, r = self.todo.popleft()
                self.tries[ci, r] = self.tries.get((ci, r), 0) + 1
                executor.submit((ci, r), self.options.task, (self.cells[ci].spec, r))
                in_flight += 1
            outcome = executor.next_outcome()
            in_flight -= 1
            self.record(outcome, bar)


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix_str(self, s: str) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(total: int, initial: int, desc: str, progress: bool):
    if not progress:
        return _NoBar()  # (tqdm.auto is not even imported: no notebook widget warning)
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="run")


def execute(cells: Sequence[Cell], executor: str | Executor = "local", *,
            jobs: int | None = None, address: str | None = None, **options
            ) -> list[list[RunResult]]:
    """Run every missing run of every cell (``docs/experiments.md``); returns each cell's
    results in run order.

    Args:
        executor: ``"local"``, ``"ray"`` (made here, only if a run is missing, and closed
            at the end) or an object with the :class:`.executors.Executor` interface (the
            caller's: closed here only when interrupted).
        jobs, address: for an executor made here (:func:`.executors.make_executor`).
        options: the fields of :class:`ExecuteOptions`: ``retries`` (further tries of a
            failed run before it is reported), ``progress``, ``fresh`` (discard the
            shards), ``desc``, ``on_cell_done`` (called with ``(cell index, results)`` as
            soon as a cell is complete: a sweep writes the cell's folder then) and
            ``task`` (the unit of work, default :func:`.runner.run_one`).
    """
    opts = ExecuteOptions(**options)
    if opts.retries < 0:
        raise ExperimentError(f"retries must be >= 0, got {opts.retries}")
    done = []
    for cell in cells:  # every folder, before any run
        if cell.out is not None:
            prepare_output(cell.out)
        done.append({} if cell.out is None else
                    finished_shards(cell.out, cell.spec, fresh=opts.fresh))
    ex = _Execution(cells, done, opts)
    ex.todo.extend((ci, r) for ci, c in enumerate(cells) for r in range(c.spec.runs)
                   if r not in done[ci])
    ex.count = finished = sum(len(d) for d in done)
    if finished:
        log.info("resuming: %d of %d runs already finished (shards)", finished, ex.total)
    for ci in range(len(cells)):
        ex.cell_ready(ci)
    if ex.todo:
        _run(ex, executor, jobs, address)
    return [[d[r] for r in sorted(d)] for d in done]


def _run(ex: _Execution, executor: str | Executor, jobs: int | None, address: str | None
         ) -> None:
    """``ex.run`` on the executor (made here for a name), closing it as the interface
    says and turning Ctrl-C into :class:`Interrupted`."""
    owned = isinstance(executor, str)
    if owned:
        if executor == "local":
            jobs = min(jobs or 1, len(ex.todo))
        executor = make_executor(executor, jobs=jobs, address=address)
    desc = ex.options.desc or (ex.cells[0].label if len(ex.cells) == 1 else "sweep")
    bar = _progress_bar(ex.total, ex.count, desc, ex.options.progress)
    try:
        ex.run(executor, bar)
    except KeyboardInterrupt:
        executor.close(cancel=True)
        owned = False
        raise Interrupted(ex.kept(), ex.total,
                          [c.out for c in ex.cells if c.out is not None]) from None
    except BaseException:
        executor.close(cancel=True)
        owned = False
        raise
    finally:
        if owned:
            executor.close()
        bar.close()
    if ex.failures:
        raise RunsFailedError(ex.failures, ex.count, ex.total)


def run_experiment(spec: ExperimentSpec, out: str | os.PathLike | None = None, *,
                   jobs: int | None = None, progress: bool = True, plots: bool = True,
                   executor: str | Any = "local", address: str | None = None,
                   retries: int = 1, fresh: bool = False) -> dict[str, Any]:
    """Run ``spec`` and, with ``out``, write its files and figures; returns the results
    dict (``results.json``).

    With ``out``, the folder is created and checked for writability before any run
    starts; each run's shard is written to ``out/runs/`` as soon as it finishes, and a
    rerun skips the runs whose shards are there (``fresh=True`` discards them), so an
    interrupted experiment resumes where it stopped.

    Args:
        jobs: worker processes for ``executor="local"`` (default 1: in this process), or
            the cap on tasks in flight for ``"ray"``.
        executor: ``"local"``, ``"ray"`` or an :class:`.executors.Executor`.
        address: the Ray cluster (``"auto"``, ``"HOST:PORT"``; default: a local instance).
        retries: times a failed run is tried again before it is reported (the other runs
            go on; :class:`RunsFailedError` at the end).
    """
    t0 = time.perf_counter()
    log.info("%s: %d runs x %d sessions x %d trajectories of length %d, methods %s",
             spec.name, spec.runs, spec.sessions, spec.trajectories, spec.length,
             ",".join(spec.methods))
    per_run = execute([Cell(spec, None if out is None else Path(out))], executor, jobs=jobs,
                      address=address, retries=retries, progress=progress, fresh=fresh)[0]
    merged = merge(per_run, spec, wall_seconds=time.perf_counter() - t0)
    results = merged.to_dict()
    if out is not None:
        write_results(spec, merged.runs, out, results=results, plots=plots)
    return results
