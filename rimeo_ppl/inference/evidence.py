"""Evidence for choosing an observation model: the held-out marginal log-likelihood
``log P(xi_o | theta, O)`` per observed step (issue 19), by the exact forward recursion
(Eq. 3 summed over the ground truth)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..data import ObservedBatch, Trajectory, observed_batch
from ..mdp import TabularMDP, mdp_type_error
from ..models.observation import ObservationModel
from ..models.pair_hmm import pair_hmm
from .posterior import log_likelihood

__all__ = ["log_evidence"]


def log_evidence(mdp: TabularMDP, policy: torch.Tensor, obs_model: ObservationModel,
                 trajectories: Sequence[Trajectory] | ObservedBatch) -> torch.Tensor:
    """``sum_n log P(xi_o^n) / sum_n |xi_o^n|``: the marginal log-likelihood of
    ``trajectories`` per observed step under ``policy`` (``[S, A]`` or ``[H, S, A]``) and
    ``obs_model`` (any model, scores used as it reads them), a 0-dim tensor; ``-inf`` when
    a trajectory is impossible under the model.  ``O(N T (P M + nnz(T)))``, in chunks."""
    if not isinstance(mdp, TabularMDP):
        raise mdp_type_error(mdp)
    batch = trajectories if isinstance(trajectories, ObservedBatch) \
        else observed_batch(mdp, trajectories)
    ll = log_likelihood(pair_hmm(mdp, policy, obs_model), batch, strict=False)
    return ll.sum() / batch.mask.sum().to(ll.dtype)
