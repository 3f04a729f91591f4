"""The recording cache of the paper's recorded domains (``data="recorded"``), shared by them.

A domain's recorder (PyBullet: physics, rendering and perception) is slow, so
:func:`cached_recording` keeps each recording on disk: one folder per key (the domain
names it: domain, sizes, seed, recording version) under :func:`cache_dir` (env
``RIMEO_CACHE``, default ``~/.cache/rimeo_ppl/recorded``) holding ``noisy.jsonl`` and
``truth.jsonl`` (:func:`rimeo_ppl.data.save_trajectories`; each file's footer says
whether it holds noisy or plain trajectories).  A read entry is checked against its key
(:func:`entry_problem`: which file is the noisy one, the count, the lengths); one that is
unreadable or does not match is recorded again.  A domain's recording version digests its
simulator's sources (:func:`source_digest`), so a changed simulator never replays stale
data.  A cache entry is the same data as a fresh recording (JSON keeps float64
confidences exactly).

The cache is shared by concurrent workers (the experiment runner's processes, Ray tasks
on one node, several commands): an entry is written into a temporary folder and published
by one ``rename`` of the folder, so a reader sees a complete entry or none, never the noisy
file of one writer beside the truth of another; when two writers race, the first published
entry wins and the other returns it.  A per-key lock file (``fcntl.flock``, where the file
system has it) makes a second process wait for the first one's recording instead of
recording the same key again.

:func:`empirical_reliability` is a recording's reference ``P(psi)`` (the runner's, instead
of ``true_reliability(noise)``, for ``data="recorded"``): the fraction of recorded steps
whose observed pair agrees with the true pair on each observation feature.  Camera
perception is not exactly the Eq. 6 feature-factored model, so this is its best
feature-wise summary, not a ground truth.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from rimeo_ppl.data import (
    NoisyTrajectory,
    Trajectory,
    load_trajectories,
    save_trajectories,
)
from rimeo_ppl.errors import CacheError
from rimeo_ppl.mdp import MDPValidationError, TabularMDP

__all__ = [
    "EntryShape",
    "cache_dir",
    "cached_recording",
    "check_sizes",
    "chunk_sessions",
    "empirical_reliability",
    "entry_problem",
    "source_digest",
]

log = logging.getLogger("rimeo_ppl.domains")


def cache_dir(path: str | os.PathLike | None = None) -> Path:
    """The recording cache: ``path``, else env ``RIMEO_CACHE``, else
    ``~/.cache/rimeo_ppl/recorded`` (MDPValidationError for a path that is not one)."""
    if path is not None:
        return _as_dir(path, "cache")
    env = os.environ.get("RIMEO_CACHE")
    if env:
        return _as_dir(env, "RIMEO_CACHE")
    return Path.home() / ".cache" / "rimeo_ppl" / "recorded"


def _as_dir(path, field: str) -> Path:
    if isinstance(path, bool) or not isinstance(path, (str, os.PathLike)) or not str(
            os.fspath(path)):
        raise MDPValidationError(field, "expected a directory path (or cache=True / False)",
                                 value=path)
    return Path(path)


def _cache_root(cache) -> Path | None:
    """The validated cache folder for ``cache`` (``None``: no cache), checked up front: the
    folder, or its nearest existing parent, must be a directory."""
    if cache is False:
        return None
    if cache is not True and (isinstance(cache, bool) or not isinstance(
            cache, (str, os.PathLike))):
        raise MDPValidationError("cache", "expected True (the default folder), False (no "
                                 "cache) or a directory path", value=cache)
    field = "cache" if cache is not True else (
        "RIMEO_CACHE" if os.environ.get("RIMEO_CACHE") else "cache")
    root = cache_dir(None if cache is True else cache)
    for p in (root, *root.parents):
        if p.exists():
            if not p.is_dir():
                raise MDPValidationError(field, f"the recording cache must be a folder, but "
                                         f"{p} is a file", value=str(root))
            break
    return root


def _make_root(root: Path, cache) -> None:
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        field = "RIMEO_CACHE" if cache is True and os.environ.get("RIMEO_CACHE") else "cache"
        raise MDPValidationError(field, f"cannot create the recording cache folder "
                                 f"({type(exc).__name__}: {exc})", value=str(root)) from exc


def source_digest(files: Sequence[Path]) -> str:
    """First 10 hex digits of the SHA-256 of the files' bytes (in order)."""
    h = hashlib.sha256()
    for f in files:
        h.update(Path(f).read_bytes())
    return h.hexdigest()[:10]


def check_sizes(**sizes: int) -> None:
    for name, v in sizes.items():
        if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "seed" else 1):
            raise MDPValidationError(name, "must be a positive integer"
                                     if name != "seed" else "must be a non-negative integer",
                                     value=v)


@dataclass(frozen=True)
class EntryShape:
    """What a cache key promises about its entry: ``count`` trajectories, each of exactly
    ``length`` steps (or at most ``max_length``); any field may be ``None``."""

    count: int | None = None
    length: int | None = None
    max_length: int | None = None


def entry_problem(noisy: Sequence, truth: Sequence, shape: EntryShape | None = None
                  ) -> str | None:
    """What is wrong with a recording ``(noisy, truth)`` for its key (``None``: nothing):
    the noisy file must hold NoisyTrajectory objects and the truth file plain Trajectory
    objects (the files' footers say which kind they hold), pairwise of equal length, with
    the count and lengths of ``shape``."""
    shape = shape or EntryShape()
    if not noisy:
        return "no trajectories"
    if not all(isinstance(t, NoisyTrajectory) for t in noisy):
        return "noisy.jsonl holds ground-truth trajectories (no perception)"
    if not all(type(t) is Trajectory for t in truth):
        return "truth.jsonl holds observed (noisy) trajectories"
    if len(noisy) != len(truth):
        return f"{len(noisy)} noisy but {len(truth)} true trajectories"
    if shape.count is not None and len(noisy) != shape.count:
        return f"{len(noisy)} trajectories, the key says {shape.count}"
    for i, (a, b) in enumerate(zip(noisy, truth)):
        if len(a) != len(b):
            return f"trajectory {i}: {len(a)} noisy but {len(b)} true steps"
        if shape.length is not None and len(a) != shape.length:
            return f"trajectory {i}: {len(a)} steps, the key says {shape.length}"
        if shape.max_length is not None and len(a) > shape.max_length:
            return f"trajectory {i}: {len(a)} steps, the key says at most {shape.max_length}"
    return None


def _read_entry(entry: Path, shape: EntryShape | None = None) -> tuple[list, list] | None:
    """A published entry's ``(noisy, truth)``, or ``None`` if absent, unreadable or not
    what its key promises (:func:`entry_problem`)."""
    noisy_path, truth_path = entry / "noisy.jsonl", entry / "truth.jsonl"
    if not (noisy_path.exists() and truth_path.exists()):
        return None
    try:
        got = load_trajectories(noisy_path), load_trajectories(truth_path)
    except (MDPValidationError, OSError) as exc:
        log.warning("recording cache entry %s is unreadable (%s); recording it again",
                    entry, exc)
        return None
    problem = entry_problem(*got, shape)
    if problem is not None:
        log.warning("recording cache entry %s does not match its key (%s); recording it "
                    "again", entry, problem)
        return None
    return got


@contextlib.contextmanager
def _key_lock(path: Path):
    """An exclusive lock on ``path`` (a file) while inside; a no-op where the platform or
    the file system has no ``flock`` (correctness never depends on it: entries are
    published atomically)."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    try:
        fh = open(path, "a")
    except OSError:
        yield
        return
    with fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        except OSError:  # e.g. a network file system without locks
            pass
        yield  # closing the file releases the lock


def _publish(entry: Path, noisy: list, truth: list, shape: EntryShape | None = None
             ) -> tuple[list, list]:
    """Write the entry into a temporary folder beside it and rename that into place; if
    another writer published ``entry`` first, keep theirs (replacing only an unreadable
    one).  Returns the published ``(noisy, truth)``."""
    tmp = Path(tempfile.mkdtemp(dir=entry.parent, prefix=f".{entry.name}.{os.getpid()}.",
                                suffix=".tmp"))
    try:
        save_trajectories(tmp / "truth.jsonl", truth)
        save_trajectories(tmp / "noisy.jsonl", noisy)
        for _ in range(3):
            try:
                os.rename(tmp, entry)  # atomic; fails if entry exists and is not empty
                return noisy, truth
            except OSError:
                theirs = _read_entry(entry, shape)
                if theirs is not None:
                    return theirs  # the first published entry wins
                # an unreadable old entry (or a flat file): move it aside, then retry
                aside = Path(tempfile.mkdtemp(dir=entry.parent, prefix=f".{entry.name}.old."))
                try:
                    os.rename(entry, aside / "entry")
                except OSError:
                    pass
                shutil.rmtree(aside, ignore_errors=True)
        raise CacheError(f"could not publish the cache entry {entry}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def cached_recording(key: str, record: Callable[[], tuple[list, list]], *,
                     cache: bool | str | os.PathLike = True,
                     shape: EntryShape | None = None
                     ) -> tuple[list[NoisyTrajectory], list[Trajectory]]:
    """``(noisy, truth)`` for ``key`` from the cache, else ``record()`` and store it
    (module docstring: safe with concurrent writers of the same key).

    ``cache``: ``True`` (the default :func:`cache_dir`), a directory, or ``False`` (always
    record, store nothing); checked before anything is read or recorded.  An entry that is
    unreadable or not what ``shape`` promises (:func:`entry_problem`) is re-recorded and
    replaced; a recording that does not match ``shape`` is refused, never stored.
    """
    root = _cache_root(cache)
    if not isinstance(key, str) or not key or "/" in key or key.startswith("."):
        raise MDPValidationError("key", "expected a plain, non-empty name", value=key)

    def fresh():
        noisy, truth = record()
        problem = entry_problem(noisy, truth, shape)
        if problem is not None:
            raise MDPValidationError("record", f"the recording does not match its key "
                                     f"{key!r}: {problem}")
        return noisy, truth

    if root is None:
        return fresh()
    entry = root / key
    got = _read_entry(entry, shape)
    if got is not None:
        return got
    _make_root(root, cache)
    with _key_lock(root / f".{key}.lock"):
        got = _read_entry(entry, shape)  # recorded by another process while this one waited
        if got is not None:
            return got
        noisy, truth = fresh()
        return _publish(entry, noisy, truth, shape)


def chunk_sessions(noisy: Sequence[NoisyTrajectory], sessions: int, trajectories: int
                   ) -> list[list[NoisyTrajectory]]:
    """The first ``sessions * trajectories`` trajectories, in order, as ``sessions``
    lists of ``trajectories``."""
    need = sessions * trajectories
    if len(noisy) < need:
        raise MDPValidationError("noisy", f"need {need} trajectories for {sessions} sessions "
                                 f"of {trajectories}", value=len(noisy))
    return [list(noisy[i * trajectories:(i + 1) * trajectories]) for i in range(sessions)]


def empirical_reliability(mdp: TabularMDP, noisy: Sequence[Trajectory],
                          truth: Sequence[Trajectory]) -> torch.Tensor:
    """``[M]``: per observation feature, the fraction of steps with ``psi_j(observed pair)
    == psi_j(true pair)`` (``noisy[i]`` step ``t`` against ``truth[i]`` step ``t``)."""
    if mdp.obs_features is None:
        raise MDPValidationError("mdp", "has no observation features")
    if len(noisy) != len(truth) or any(len(a) != len(b) for a, b in zip(noisy, truth)):
        raise MDPValidationError("truth", "must match the noisy trajectories step by step")
    if not noisy:
        raise MDPValidationError("noisy", "no trajectories")
    so = torch.cat([t.states for t in noisy])
    ao = torch.cat([t.actions for t in noisy])
    sg = torch.cat([t.states for t in truth])
    ag = torch.cat([t.actions for t in truth])
    psi = mdp.obs_features
    return (psi[so, ao] == psi[sg, ag]).to(mdp.dtype).mean(0)
