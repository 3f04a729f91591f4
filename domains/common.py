"""Domain-independent helpers shared by the paper's domains' simulators.

The simulated Eq. 6 perception is :meth:`rimeo_ppl.problem.TabularProblem.simulate` (its
sampler :func:`rimeo_ppl.models.perception.sample_observations` is re-exported here; the
choices: ``domains/README.md``, "Simulated perception"); this module adds what the PyBullet
simulators need: an identifiability check, policy checks and step records.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from rimeo_ppl.data import NoisyTrajectory, Trajectory
from rimeo_ppl.mdp import MDPValidationError, TabularMDP
from rimeo_ppl.models.observation import pair_obs_features
from rimeo_ppl.models.perception import sample_observations

__all__ = [
    "check_policy",
    "save_recording",
    "trajectories_from_steps",
    "check_identifiable",
    "sample_observations",
]


def check_identifiable(mdp: TabularMDP) -> None:
    """Raise unless ``psi`` separates every two valid pairs.

    With perfect reliability Eq. 6 can only return the true pair if no other valid pair
    has the same feature vector; otherwise noise-free perception would still be ambiguous.
    """
    psi = pair_obs_features(mdp)
    _, inverse, counts = torch.unique(psi, dim=0, return_inverse=True, return_counts=True)
    dup = counts[inverse] > 1
    if dup.any():
        first = int(dup.nonzero()[0, 0])
        twins = (inverse == inverse[first]).nonzero().squeeze(1).tolist()
        names = [(mdp.state_names[int(mdp.valid_pairs[i, 0])],
                  mdp.action_names[int(mdp.valid_pairs[i, 1])]) for i in twins]
        raise MDPValidationError("obs_features", "valid pairs share an observation feature "
                                 "vector", twins, names)


def check_policy(policy, mdp: TabularMDP, allowed_only: bool = False) -> torch.Tensor:
    """Validate a tabular policy ``[S, A]`` for a simulator and return it row-normalized.

    Rows must be finite, non-negative with positive mass, and (``allowed_only``) put no
    mass on a disallowed action (a demonstrator must be able to execute every action).
    """
    pol = torch.as_tensor(policy, dtype=mdp.dtype)
    if tuple(pol.shape) != (mdp.num_states, mdp.num_actions):
        raise MDPValidationError("policy", f"expected shape {(mdp.num_states, mdp.num_actions)}",
                                 value=tuple(pol.shape))
    bad = ~torch.isfinite(pol) | (pol < 0)
    if bad.any():
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise MDPValidationError("policy", "must be finite and non-negative", idx,
                                 float(pol[idx]))
    empty = pol.sum(-1) <= 0
    if empty.any():
        raise MDPValidationError("policy", "every row needs positive mass",
                                 int(empty.nonzero()[0, 0]))
    if allowed_only:
        bad = (pol > 0) & ~mdp.allowed
        if bad.any():
            s, a = (int(i) for i in bad.nonzero()[0])
            raise MDPValidationError("policy", "puts mass on a disallowed action", (s, a),
                                     (mdp.state_names[s], mdp.action_names[a]))
    return pol / pol.sum(-1, keepdim=True)


def trajectories_from_steps(steps) -> tuple[Trajectory, NoisyTrajectory]:
    """The ground truth and the perceived trajectory of a simulator's step records
    (``true_state``, ``true_action`` and ``perceived.{state, action, confidence}``)."""
    truth = Trajectory([r.true_state for r in steps], [r.true_action for r in steps])
    noisy = NoisyTrajectory([r.perceived.state for r in steps],
                            [r.perceived.action for r in steps],
                            [r.perceived.confidence for r in steps])
    return truth, noisy


def save_recording(save_to, noisy: Sequence[NoisyTrajectory],
                   truth: Sequence[Trajectory]) -> None:
    """Write a recording as ``noisy.jsonl`` and ``truth.jsonl`` (atomically) in ``save_to``."""
    from pathlib import Path

    from rimeo_ppl.data import save_trajectories

    d = Path(save_to)
    d.mkdir(parents=True, exist_ok=True)
    save_trajectories(d / "noisy.jsonl", noisy)
    save_trajectories(d / "truth.jsonl", truth)
