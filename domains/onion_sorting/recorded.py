"""Recorded PyBullet demonstrations for the experiment runner (``data="recorded"``).

:func:`recorded_sessions` is the domain hook that :mod:`rimeo_ppl.experiments.runner`
calls for ``data="recorded"``: it records ``sessions * trajectories`` demonstrations of
``length`` steps in the PyBullet work cell (:func:`.sim.record_demonstrations`: the Panda
follows the expert, the camera perception produces the noisy pairs and confidences) and
cuts them, in order, into ``sessions`` sessions of ``trajectories`` each.
:func:`recorded_reliability` is the recording's reference ``P(psi)``
(:func:`~rimeo_ppl.domains.recording.empirical_reliability`) and :func:`recorded_labelled`
a labelled calibration recording (``TabularProblem.labelled(..., data="recorded")`` gives
it a seed disjoint from the runs').

Recordings go through the on-disk cache of :mod:`rimeo_ppl.domains.recording`, keyed by
(domain, number of trajectories, length, seed, recording version); the version combines
:data:`.perception.PERCEPTION_VERSION` with a digest of the simulator's, the perception's
and the MDP's source files.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from rimeo_ppl.data import NoisyTrajectory, Trajectory

from ..recording import (
    EntryShape,
    cached_recording,
    check_sizes,
    chunk_sessions,
    empirical_reliability,
    source_digest,
)

__all__ = ["recorded_demonstrations", "recorded_labelled", "recorded_reliability",
           "recorded_sessions", "recording_version"]

_HERE = Path(__file__).resolve().parent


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


def recorded_demonstrations(num_trajectories: int, length: int, seed: int = 0, *,
                            cache: bool | str | os.PathLike = True
                            ) -> tuple[list[NoisyTrajectory], list[Trajectory]]:
    """:func:`.sim.record_demonstrations` (expert policy, default perception) through the
    on-disk cache: ``(noisy, truth)``, ``num_trajectories`` of ``length`` steps each."""
    check_sizes(num_trajectories=num_trajectories, length=length, seed=seed)
    key = (f"onion_sorting-n{num_trajectories}-len{length}-seed{seed}"
           f"-{recording_version()}")

    def record():
        from .sim import record_demonstrations

        return record_demonstrations(num_trajectories, length, seed=seed)

    return cached_recording(key, record, cache=cache,
                            shape=EntryShape(count=num_trajectories, length=length))


def recorded_reliability(sessions: int, trajectories: int, length: int, seed: int = 0, *,
                         cache: bool | str | os.PathLike = True) -> torch.Tensor:
    """:func:`empirical_reliability` of the recording behind :func:`recorded_sessions`
    (the same cache entry; module docstring)."""
    from .mdp import mdp

    check_sizes(sessions=sessions, trajectories=trajectories, length=length, seed=seed)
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
    check_sizes(sessions=sessions, trajectories=trajectories, length=length, seed=seed)
    noisy, _ = recorded_demonstrations(sessions * trajectories, length, seed, cache=cache)
    return chunk_sessions(noisy, sessions, trajectories)


def recorded_labelled(count: int, seed: int, length: int = 3, *,
                      cache: bool | str | os.PathLike = True
                      ) -> tuple[list[NoisyTrajectory], list[Trajectory]]:
    """A labelled calibration recording ``(noisy, truth)``: ``count`` demonstrations of
    ``length`` steps under ``seed`` (the ``"recorded_labelled"`` hook of the domain's
    problem, which passes a labelled seed), matching step by step."""
    return recorded_demonstrations(count, length, seed, cache=cache)
