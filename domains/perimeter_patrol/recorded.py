"""Recorded PyBullet demonstrations for the experiment runner (``data="recorded"``).

The learner's sensor sees only part of the patrol (:mod:`.sim`): a recorded trajectory
becomes zero or more *in-view segments* (out-of-view steps dropped), so the number of
demonstrations is not known in advance.  :func:`recorded_sessions` therefore records in
batches until it has ``sessions * trajectories`` segments, then cuts them, in recording
order, into ``sessions`` sessions of ``trajectories`` segments each:

* batch ``k`` (``k = 0, 1, ...``) is :func:`.sim.record_demonstrations` of
  ``batch`` patrols of ``length`` steps (expert policy, default sensor) under the seed
  ``seed + 100_003 * k``; ``batch`` defaults to ``max(8, 4 * sessions * trajectories)``
  (about one segment per three patrols of 5 steps is observed);
* segments have between 1 and ``length`` steps; surplus segments of the last batch are
  discarded.

Recordings go through the on-disk cache of :mod:`rimeo_ppl.domains.recording`, keyed by
(domain, number of segments, length, seed, batch, recording version = a digest of the
simulator's, the perception's and the MDP's source files).

:func:`recorded_reliability`: the recording's per-feature agreement rates between the
observed and the true pairs (:func:`~rimeo_ppl.domains.recording.empirical_reliability`),
the runner's reference ``P(psi)`` for ``data="recorded"``; :func:`recorded_labelled`: a
labelled calibration recording (``TabularProblem.labelled(..., data="recorded")`` gives it
a seed disjoint from the runs').
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from rimeo_ppl.data import NoisyTrajectory, Trajectory
from rimeo_ppl.mdp import MDPValidationError

from ..recording import (
    EntryShape,
    cached_recording,
    check_sizes,
    chunk_sessions,
    empirical_reliability,
    source_digest,
)

__all__ = ["BATCH_SEED_STRIDE", "recorded_demonstrations", "recorded_labelled",
           "recorded_reliability", "recorded_sessions", "recording_version"]

_HERE = Path(__file__).resolve().parent
#: Batch ``k`` is recorded under ``seed + BATCH_SEED_STRIDE * k``.
BATCH_SEED_STRIDE = 100_003
#: Give up after this many batches without enough in-view segments.
MAX_BATCHES = 200


def recording_version() -> str:
    """A digest of ``sim.py``, ``perception.py`` and ``mdp.py``."""
    return "v1-" + source_digest([_HERE / "sim.py", _HERE / "perception.py", _HERE / "mdp.py"])


def recorded_demonstrations(num_segments: int, length: int, seed: int = 0, *,
                            batch: int | None = None,
                            cache: bool | str | os.PathLike = True
                            ) -> tuple[list[NoisyTrajectory], list[Trajectory]]:
    """``(noisy, truth)``: the first ``num_segments`` in-view segments of patrols of
    ``length`` steps, recorded in batches (module docstring) through the on-disk cache."""
    batch = max(8, 4 * num_segments) if batch is None else batch
    check_sizes(num_segments=num_segments, length=length, seed=seed, batch=batch)
    key = (f"perimeter_patrol-n{num_segments}-len{length}-seed{seed}-b{batch}"
           f"-{recording_version()}")

    def record():
        from .sim import record_demonstrations

        noisy: list[NoisyTrajectory] = []
        truth: list[Trajectory] = []
        for k in range(MAX_BATCHES):
            n, t = record_demonstrations(batch, length, seed=seed + BATCH_SEED_STRIDE * k)
            noisy.extend(n)
            truth.extend(t)
            if len(noisy) >= num_segments:
                return noisy[:num_segments], truth[:num_segments]
        raise MDPValidationError("num_segments", f"fewer in-view segments than requested "
                                 f"after {MAX_BATCHES} batches of {batch}", value=len(noisy))

    return cached_recording(key, record, cache=cache,
                            shape=EntryShape(count=num_segments, max_length=length))


def recorded_sessions(sessions: int, trajectories: int, length: int, seed: int = 0, *,
                      batch: int | None = None, cache: bool | str | os.PathLike = True
                      ) -> list[list[NoisyTrajectory]]:
    """``sessions`` sessions of ``trajectories`` in-view segments each (at most ``length``
    steps) from recorded PyBullet patrols (the runner's ``data="recorded"`` hook; module
    docstring).  Deterministic under ``seed`` and cached on disk."""
    check_sizes(sessions=sessions, trajectories=trajectories, length=length, seed=seed)
    noisy, _ = recorded_demonstrations(sessions * trajectories, length, seed, batch=batch,
                                       cache=cache)
    return chunk_sessions(noisy, sessions, trajectories)


def recorded_reliability(sessions: int, trajectories: int, length: int, seed: int = 0, *,
                         batch: int | None = None, cache: bool | str | os.PathLike = True
                         ) -> torch.Tensor:
    """Per-feature agreement rates ``[M]`` of the segments behind :func:`recorded_sessions`
    (the same cache entry)."""
    from .mdp import mdp

    check_sizes(sessions=sessions, trajectories=trajectories, length=length, seed=seed)
    noisy, truth = recorded_demonstrations(sessions * trajectories, length, seed, batch=batch,
                                           cache=cache)
    return empirical_reliability(mdp(), noisy, truth)


def recorded_labelled(count: int, seed: int, length: int = 5, *, batch: int | None = None,
                      cache: bool | str | os.PathLike = True
                      ) -> tuple[list[NoisyTrajectory], list[Trajectory]]:
    """A labelled calibration recording ``(noisy, truth)``: ``count`` in-view segments of
    at most ``length`` steps under ``seed`` (the ``"recorded_labelled"`` hook of the
    domain's problem, which passes a labelled seed), matching step by step."""
    return recorded_demonstrations(count, length, seed, batch=batch, cache=cache)
