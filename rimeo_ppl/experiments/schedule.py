"""Resumable execution of experiments: shards, executors, retries, one progress bar.

:func:`execute` runs the runs of one or more experiments (*cells*: a plain experiment is
one cell, a sweep has one per grid point) on an :class:`.executors.Executor`:

1. every cell's output folder is created and checked for writability, and its finished
   shards are read, *before* any run starts (a folder that cannot be written fails at
   once, not after the first two-minute run; shards of another configuration in it are
   refused, naming the difference);
2. the missing runs (:func:`.runner.run_one`, one task each) go to the executor; as each
   finishes, the caller's process writes its shard ``OUT/runs/run-NNNNN.npz`` atomically
   (so workers need no shared file system);
3. a failed run is tried again ``retries`` times (default once), then reported while the
   other runs go on; :class:`RunsFailedError` lists the failures at the end (an
   ``ImportError``, such as a missing extra, would fail every run alike: it stops the
   execution at once and is raised as it is);
4. Ctrl-C (or any exception) cancels what is running; the finished shards stay, and the
   same command resumes from them (:class:`Interrupted`).

A shard is one ``.npz`` (no pickle): the run's arrays under ``a/NAME`` and a JSON
``meta`` member (format, run, config and its :func:`.runner.config_key`, the per-session
metrics, the evaluations, the run's seconds).  JSON round-trips Python floats exactly, so
a merge of shards equals the merge of the in-memory results bit for bit; only the measured
times (``seconds`` per session, ``wall_seconds``) differ from one execution to another.
"""

from __future__ import annotations

import json
import logging
import os
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..data import atomic_write, read_npz
from ..errors import RimeoError
from .executors import Executor, make_executor
from .runner import ExperimentSpec, RunResult, config_key, run_one

__all__ = [
    "SHARD_FORMAT",
    "Cell",
    "Failure",
    "Interrupted",
    "OutputFolderError",
    "RunsFailedError",
    "ShardError",
    "ShardMismatchError",
    "execute",
    "finished_shards",
    "load_shard",
    "prepare_output",
    "save_shard",
    "shard_path",
]

log = logging.getLogger("rimeo_ppl.experiments")

SHARD_FORMAT = 1
SHARDS = "runs"


class OutputFolderError(RimeoError, OSError):
    """The output folder cannot be created or written (names the folder)."""


class ShardMismatchError(RimeoError, ValueError):
    """The output folder holds shards of another configuration (names what differs)."""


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


@dataclass
class Cell:
    """One experiment of an execution: its spec, its output folder (``None``: results in
    memory only, no shards) and a label for messages."""

    spec: ExperimentSpec
    out: Path | None = None
    label: str = ""
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        self.label = self.label or self.spec.name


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
            raise NotADirectoryError(f"{out} is a file")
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


class ShardError(RimeoError, ValueError):
    """A shard that cannot be read (it is then run again)."""


def load_shard(path: str | os.PathLike) -> RunResult:
    """The :class:`RunResult` of a shard (:class:`ShardError` if unreadable)."""
    path = Path(path)
    try:
        members = read_npz(path)  # pickle-free, every member checked
        meta = json.loads(str(members.pop("meta")))
        if meta.get("format") != SHARD_FORMAT:
            raise ValueError(f"shard format {meta.get('format')!r}, expected {SHARD_FORMAT}")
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
    folder = Path(out) / SHARDS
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
                f"{folder} holds runs of another configuration than this {spec.name} "
                f"({_differences(res.config or {}, config)}): choose another --out, or "
                f"pass --fresh to discard them")
        done[run] = res
    return done


# ---------------------------------------------------------------------- execution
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
            jobs: int | None = None, address: str | None = None, retries: int = 1,
            progress: bool = True, fresh: bool = False, desc: str | None = None,
            on_cell_done: Callable[[int, list[RunResult]], None] | None = None,
            task: Callable[[ExperimentSpec, int], RunResult] = run_one
            ) -> list[list[RunResult]]:
    """Run every missing run of every cell (module docstring); returns each cell's
    results in run order.

    Args:
        executor: ``"local"``, ``"ray"`` (made here, only if a run is missing, and closed
            at the end) or an object with the :class:`.executors.Executor` interface (the
            caller's: closed here only when interrupted).
        jobs, address: for an executor made here (:func:`.executors.make_executor`).
        retries: further tries of a failed run before it is reported.
        on_cell_done: called with ``(cell index, results)`` as soon as a cell is complete
            (a sweep writes the cell's folder then).
        task: the unit of work (default :func:`.runner.run_one`).
    """
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    # 1. every folder, before any run
    done: list[dict[int, RunResult]] = []
    for cell in cells:
        if cell.out is None:
            done.append({})
            continue
        prepare_output(cell.out)
        done.append(finished_shards(cell.out, cell.spec, fresh=fresh))
    total = sum(c.spec.runs for c in cells)
    finished = sum(len(d) for d in done)
    todo = deque((ci, r) for ci, c in enumerate(cells) for r in range(c.spec.runs)
                 if r not in done[ci])
    if finished:
        log.info("resuming: %d of %d runs already finished (shards)", finished, total)
    completed = [False] * len(cells)

    def cell_ready(ci: int) -> None:
        if not completed[ci] and len(done[ci]) == cells[ci].spec.runs:
            completed[ci] = True
            if on_cell_done is not None:
                on_cell_done(ci, [done[ci][r] for r in range(cells[ci].spec.runs)])

    for ci in range(len(cells)):
        cell_ready(ci)
    if todo:
        _run_tasks(cells, todo, done, executor, jobs=jobs, address=address,
                   retries=retries, progress=progress, total=total, finished=finished,
                   desc=desc or (cells[0].label if len(cells) == 1 else "sweep"),
                   cell_ready=cell_ready, task=task)
    return [[d[r] for r in sorted(d)] for d in done]


def _kept(cells: Sequence[Cell], done: list[dict]) -> int:
    """Finished runs: the shards on disk (one may have landed just before an interrupt),
    or the results in memory for a cell without a folder."""
    return sum(len(d) if c.out is None else
               sum(shard_path(c.out, r).exists() for r in range(c.spec.runs))
               for c, d in zip(cells, done))


def _run_tasks(cells, todo, done, executor, *, jobs, address, retries, progress, total,
               finished, desc, cell_ready, task) -> None:
    owned = isinstance(executor, str)
    if owned:
        n = len(todo)
        if executor == "local":
            jobs = min(jobs or 1, n)
        executor = make_executor(executor, jobs=jobs, address=address)
    bar = _progress_bar(total, finished, desc, progress)
    tries: dict[tuple[int, int], int] = {}
    failures: list[Failure] = []
    in_flight = 0
    count = finished
    try:
        while todo or in_flight:
            while todo and in_flight < executor.slots:
                ci, r = todo.popleft()
                tries[ci, r] = tries.get((ci, r), 0) + 1
                executor.submit((ci, r), task, (cells[ci].spec, r))
                in_flight += 1
            out = executor.next_outcome()
            in_flight -= 1
            ci, r = out.key
            cell = cells[ci]
            if out.ok:
                res = out.value
                if cell.out is not None:
                    save_shard(cell.out, res)
                done[ci][r] = res
                count += 1
                bar.update(1)
                log.info("%s: run %d/%d done (%.2f s)", cell.label, count, total,
                         res.seconds)
                cell_ready(ci)
            elif out.fatal:  # every run would fail so: stop now, with the error itself
                log.error("%s run %d failed: %s\n%s", cell.label, r, out.error,
                          out.traceback)
                raise out.exception if out.exception is not None else RuntimeError(
                    f"{cell.label} run {r}: {out.error}\n{out.traceback}")
            elif tries[ci, r] <= retries:
                log.warning("%s run %d failed (%s); trying again", cell.label, r, out.error)
                todo.appendleft((ci, r))
            else:
                log.error("%s run %d failed after %d tries: %s\n%s", cell.label, r,
                          tries[ci, r], out.error, out.traceback)
                failures.append(Failure(cell.label, r, out.error, out.traceback,
                                        tries[ci, r]))
                bar.set_postfix_str(f"{len(failures)} failed")
    except KeyboardInterrupt:
        executor.close(cancel=True)
        owned = False
        raise Interrupted(_kept(cells, done), total,
                          [c.out for c in cells if c.out is not None]) from None
    except BaseException:
        executor.close(cancel=True)
        owned = False
        raise
    finally:
        if owned:
            executor.close()
        bar.close()
    if failures:
        raise RunsFailedError(failures, count, total)
