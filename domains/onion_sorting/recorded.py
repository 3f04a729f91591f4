"""Recorded PyBullet demonstrations for the experiment runner (``data="recorded"``).

:func:`recorded_sessions` is the domain hook that :mod:`rimeo_ppl.experiments.runner`
calls for ``data="recorded"``: it records ``sessions * trajectories`` demonstrations of
``length`` steps in the PyBullet work cell (:func:`.sim.record_demonstrations`: the Panda
follows the expert, the camera perception produces the noisy pairs and confidences) and
cuts them, in order, into ``sessions`` sessions of ``trajectories`` each.

Recordings are cached on disk so that replays skip the physics and rendering: JSON Lines
files (:func:`rimeo_ppl.data.save_trajectories`) under :func:`cache_dir` (env
``RIMEO_CACHE``, default ``~/.cache/rimeo_ppl/recorded``), named by the key (domain,
number of trajectories, length, seed, recording version).  The version combines
:data:`.perception.PERCEPTION_VERSION` with a digest of the simulator's, the perception's
and the MDP's source files, so that a changed simulator never replays stale data.  Each
file is written atomically (temporary file + rename); the noisy file, written last, marks
a complete entry.  A cache entry is the same data as a fresh recording (JSON keeps float64
confidences exactly).

:func:`recorded_reliability` is the reference ``P(psi)`` of a recording (the runner uses it
instead of ``true_reliability(noise)`` for ``data="recorded"``: the KL column and the
robust oracle's known observation model): the fraction of recorded steps whose observed
pair agrees with the true pair on each observation feature
(:func:`empirical_reliability`).  The camera perception is not exactly the Eq. 6
feature-factored model, so this is its best feature-wise summary, not a ground truth.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from rimeo_ppl.data import (
    NoisyTrajectory,
    Trajectory,
    load_trajectories,
    save_trajectories,
)
from rimeo_ppl.mdp import MDPValidationError, TabularMDP

__all__ = [
    "cache_dir",
    "cached_recording",
    "chunk_sessions",
    "empirical_reliability",
    "recorded_reliability",
    "recorded_demonstrations",
    "recorded_sessions",
    "recording_version",
    "source_digest",
]

_HERE = Path(__file__).resolve().parent


def cache_dir(path: str | os.PathLike | None = None) -> Path:
    """The recording cache: ``path``, else env ``RIMEO_CACHE``, else
    ``~/.cache/rimeo_ppl/recorded``."""
    if path is not None:
        return Path(path)
    env = os.environ.get("RIMEO_CACHE")
    if env:
        return Path(env)
    return Path.home() / ".cache" / "rimeo_ppl" / "recorded"


def source_digest(files: Sequence[Path]) -> str:
    """First 10 hex digits of the SHA-256 of the files' bytes (in order)."""
    h = hashlib.sha256()
    for f in files:
        h.update(Path(f).read_bytes())
    return h.hexdigest()[:10]


#: The files a recording depends on (the simulator, the perception and its classifier, the MDP).
SOURCE_FILES = ("mdp.py", "geometry.py", "textures.py", "arm.py", "scene.py", "primitives.py",
                "perception.py", "sim.py", "assets/blemish_classifier.json")


def recording_version() -> str:
    """``p<PERCEPTION_VERSION>-<digest of SOURCE_FILES>``."""
    text = (_HERE / "perception.py").read_text()
    version = "0"
    for line in text.splitlines():  # read the constant without importing pybullet
        if line.startswith("PERCEPTION_VERSION"):
            version = line.split("=", 1)[1].split("#", 1)[0].strip()
            break
    return f"p{version}-{source_digest([_HERE / f for f in SOURCE_FILES])}"


def _check_sizes(**sizes: int) -> None:
    for name, v in sizes.items():
        if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "seed" else 1):
            raise MDPValidationError(name, "must be a positive integer"
                                     if name != "seed" else "must be a non-negative integer",
                                     value=v)


def cached_recording(key: str, record: Callable[[], tuple[list, list]], *,
                     cache: bool | str | os.PathLike = True
                     ) -> tuple[list[NoisyTrajectory], list[Trajectory]]:
    """``(noisy, truth)`` for ``key`` from the cache, else ``record()`` and store it.

    ``cache``: ``True`` (the default :func:`cache_dir`), a directory, or ``False`` (always
    record, store nothing).  An unreadable entry is re-recorded and overwritten.
    """
    if cache is False:
        return record()
    root = cache_dir(None if cache is True else cache)
    noisy_path, truth_path = root / f"{key}.noisy.jsonl", root / f"{key}.truth.jsonl"
    if noisy_path.exists() and truth_path.exists():
        try:
            return load_trajectories(noisy_path), load_trajectories(truth_path)
        except MDPValidationError:
            pass  # corrupt entry: record again
    noisy, truth = record()
    root.mkdir(parents=True, exist_ok=True)
    save_trajectories(truth_path, truth)
    save_trajectories(noisy_path, noisy)  # last: its presence marks a complete entry
    return noisy, truth


def chunk_sessions(noisy: Sequence[NoisyTrajectory], sessions: int, trajectories: int
                   ) -> list[list[NoisyTrajectory]]:
    """The first ``sessions * trajectories`` trajectories, in order, as ``sessions``
    lists of ``trajectories``."""
    need = sessions * trajectories
    if len(noisy) < need:
        raise MDPValidationError("noisy", f"need {need} trajectories for {sessions} sessions "
                                 f"of {trajectories}", value=len(noisy))
    return [list(noisy[i * trajectories:(i + 1) * trajectories]) for i in range(sessions)]


def recorded_demonstrations(num_trajectories: int, length: int, seed: int = 0, *,
                            cache: bool | str | os.PathLike = True
                            ) -> tuple[list[NoisyTrajectory], list[Trajectory]]:
    """:func:`.sim.record_demonstrations` (expert policy, default perception) through the
    on-disk cache: ``(noisy, truth)``, ``num_trajectories`` of ``length`` steps each."""
    _check_sizes(num_trajectories=num_trajectories, length=length, seed=seed)
    key = (f"onion_sorting-n{num_trajectories}-len{length}-seed{seed}"
           f"-{recording_version()}")

    def record():
        from .sim import record_demonstrations

        return record_demonstrations(num_trajectories, length, seed=seed)

    return cached_recording(key, record, cache=cache)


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


def recorded_reliability(sessions: int, trajectories: int, length: int, seed: int = 0, *,
                         cache: bool | str | os.PathLike = True) -> torch.Tensor:
    """:func:`empirical_reliability` of the recording behind :func:`recorded_sessions`
    (the same cache entry; module docstring)."""
    from .mdp import mdp

    _check_sizes(sessions=sessions, trajectories=trajectories, length=length, seed=seed)
    noisy, truth = recorded_demonstrations(sessions * trajectories, length, seed, cache=cache)
    n = sessions * trajectories
    return empirical_reliability(mdp(), noisy[:n], truth[:n])


def recorded_sessions(sessions: int, trajectories: int, length: int, seed: int = 0, *,
                      cache: bool | str | os.PathLike = True
                      ) -> list[list[NoisyTrajectory]]:
    """``sessions`` sessions of ``trajectories`` recorded PyBullet demonstrations of
    ``length`` steps (the runner's ``data="recorded"`` hook; module docstring).

    One recording of ``sessions * trajectories`` trajectories under ``seed``, cut in order;
    deterministic under ``seed`` and cached on disk.
    """
    _check_sizes(sessions=sessions, trajectories=trajectories, length=length, seed=seed)
    noisy, _ = recorded_demonstrations(sessions * trajectories, length, seed, cache=cache)
    return chunk_sessions(noisy, sessions, trajectories)
