"""The pair-HMM: the one probabilistic representation shared by every consumer.

With a policy ``pi`` and dynamics ``T`` the ground truth ``g_t = (s_t, a_t)`` is a Markov
chain over the valid pairs (``mdp.valid_pairs``, ``P`` of them):

* initial:    ``P(g_0 = (s, a)) = p0(s) pi_0(a | s)``
* transition: ``P(g_{t+1} = (s', a') | g_t = (s, a)) = T(s' | s, a) pi_{t+1}(a' | s')``
* emission:   ``P(o_t | g_t)`` from an :class:`~rimeo_ppl.models.observation.ObservationModel`
  (Eqs. 2-3: observations are independent given the ground truth).

The Pyro program samples from it, the exact posterior runs forward-backward on it,
``pyro.distributions.DiscreteHMM`` checks its likelihood and NUTS enumerates it out.
All tensors are log-probabilities over valid pairs (``-inf`` where impossible).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch

from ..data import DataValidationError, Trajectory, as_index_batch, validate_trajectories
from ..mdp import MDPValidationError, TabularMDP
from ..planning import trajectory_feature_scale
from .observation import ObservationModel

__all__ = ["ObservedBatch", "PairHMM", "observed_batch", "pair_hmm"]


@dataclass(frozen=True)
class PairHMM:
    """Initial, transition and emission log-matrices over the valid pairs.

    Attributes:
        log_initial: ``[P]``.
        log_transition: ``[P, P]`` for a stationary policy, or ``[H - 1, P, P]`` for a
            time-indexed one (``log_transition[t]`` maps step ``t`` to ``t + 1``).
        log_emission: ``[P, P]``, rows ground truth ``g``, columns observation ``o``.
        pairs: ``[P, 2]`` the (state, action) of each pair index.
        features: ``[P, K]`` reward features ``phi`` of each pair.
        discount: ``gamma`` (for discounted feature counts).
    """

    log_initial: torch.Tensor
    log_transition: torch.Tensor
    log_emission: torch.Tensor
    pairs: torch.Tensor
    features: torch.Tensor
    discount: float

    @property
    def num_pairs(self) -> int:
        return int(self.log_initial.shape[-1])

    @property
    def time_indexed(self) -> bool:
        return self.log_transition.dim() == 3

    def transition_at(self, t: int) -> torch.Tensor:
        """``log P(g_{t+1} | g_t)``, ``[P, P]``."""
        return self.log_transition[t] if self.time_indexed else self.log_transition

    def emission_log_probs(self, observed: torch.Tensor) -> torch.Tensor:
        """``log P(o_t | g_t = p)`` for observed pair indices ``[N, T]``: ``[N, T, P]``."""
        return self.log_emission.t()[observed]


def pair_hmm(mdp: TabularMDP, policy: torch.Tensor, obs_model: ObservationModel) -> PairHMM:
    """Build the pair-HMM of ``(mdp, policy, obs_model)``.

    ``policy`` is ``[S, A]`` (stationary) or ``[H, S, A]`` (finite-horizon, time-indexed).
    Differentiable in the policy and in the observation model's parameters.
    """
    S, A = mdp.num_states, mdp.num_actions
    pol = torch.as_tensor(policy, dtype=mdp.dtype) if not torch.is_tensor(policy) else policy
    if pol.shape[-2:] != (S, A) or pol.dim() not in (2, 3):
        raise MDPValidationError("policy", f"expected [{S}, {A}] or [H, {S}, {A}]",
                                 value=tuple(pol.shape))
    ps, pa = mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]
    pi_pairs = pol[..., ps, pa]  # [P] or [H, P]
    with torch.no_grad():
        neg = pi_pairs < 0
    if neg.any():
        raise MDPValidationError("policy", "must be non-negative")
    log_pi = torch.log(pi_pairs)
    log_p0 = torch.log(mdp.initial[ps])
    log_initial = log_p0 + (log_pi[0] if pol.dim() == 3 else log_pi)
    if mdp.is_sparse:
        rows = mdp._T_flat.index_select(0, ps * A + pa).to_dense()  # [P, S]
    else:
        rows = mdp._T_flat[ps * A + pa]  # [P, S]
    log_T = torch.log(rows[:, ps])  # [P, P]: T(s_q | s_p, a_p)
    if pol.dim() == 3:
        log_transition = log_T.unsqueeze(0) + log_pi[1:].unsqueeze(1)
    else:
        log_transition = log_T + log_pi.unsqueeze(0)
    log_emission = obs_model.log_matrix(mdp)
    if log_emission.shape[-2:] != (mdp.num_pairs, mdp.num_pairs):
        raise MDPValidationError("obs_model", f"log_matrix must be [{mdp.num_pairs}, "
                                 f"{mdp.num_pairs}]", value=tuple(log_emission.shape))
    features = mdp.reward_features[ps, pa]
    return PairHMM(log_initial, log_transition, log_emission, mdp.valid_pairs, features,
                   mdp.discount)


@dataclass(frozen=True)
class ObservedBatch:
    """Observed trajectories as padded pair indices, ready for pair-HMM inference.

    Attributes:
        pairs: ``[N, T]`` observed pair index (0 where padded).
        mask: ``[N, T]`` bool, True on real steps.
        lengths: ``[N]``.
        confidence: ``[N, T]`` confidence scores (1 where padded or absent).
        scale: ``[N]`` per-trajectory feature scale
            (:func:`rimeo_ppl.planning.trajectory_feature_scale`).
        log_evidence: optional ``[N, T, P]`` finite extra per-step log-likelihood of each
            ground-truth pair (e.g. of the confidence score given ``(o_t, g)``), multiplied
            into the emissions by the exact posterior; ``None``: no extra evidence.
    """

    pairs: torch.Tensor
    mask: torch.Tensor
    lengths: torch.Tensor
    confidence: torch.Tensor
    scale: torch.Tensor
    log_evidence: torch.Tensor | None = None

    def with_evidence(self, log_evidence: torch.Tensor | None) -> ObservedBatch:
        """A copy with per-step evidence ``[N, T, P]`` (finite; ignored on padded steps)."""
        if log_evidence is not None:
            ev = torch.as_tensor(log_evidence, dtype=self.confidence.dtype)
            if ev.shape[:2] != self.pairs.shape or ev.dim() != 3:
                raise MDPValidationError("log_evidence", f"expected [{self.num_trajectories},"
                                         f" {self.max_length}, P]", value=tuple(ev.shape))
            if not torch.isfinite(ev[self.mask]).all():
                raise MDPValidationError("log_evidence", "must be finite on real steps")
            log_evidence = ev.masked_fill(~self.mask.unsqueeze(-1), 0.0)
        return replace(self, log_evidence=log_evidence)

    @property
    def num_trajectories(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def max_length(self) -> int:
        return int(self.pairs.shape[1])


def observed_batch(mdp: TabularMDP, trajectories: Sequence[Trajectory],
                   field: str = "trajectories") -> ObservedBatch:
    """Validate observed trajectories and map their pairs to valid-pair indices.

    Raises a :class:`~rimeo_ppl.data.DataValidationError` naming the trajectory and step
    for an index out of range or an observed pair that is not a valid pair of the MDP.
    For a finite-horizon MDP, trajectories must not be longer than the horizon.
    """
    validate_trajectories(mdp, trajectories, field=field, allow_disallowed=True)
    b = as_index_batch(trajectories)
    idx = mdp.pair_index[b.states, b.actions]
    bad = (idx < 0) & b.mask
    if bad.any():
        n, t = (int(i) for i in bad.nonzero()[0])
        raise DataValidationError(
            f"{field}[{n}]", "observed pair is not a valid state-action pair of the MDP", t,
            (mdp.state_names[int(b.states[n, t])], mdp.action_names[int(b.actions[n, t])]))
    if mdp.horizon is not None and int(b.lengths.max()) > mdp.horizon:
        n = int(b.lengths.argmax())
        raise DataValidationError(f"{field}[{n}]", f"longer than the horizon {mdp.horizon}",
                                  value=int(b.lengths[n]))
    idx = idx.masked_fill(~b.mask, 0)
    return ObservedBatch(idx, b.mask, b.lengths, b.confidence,
                         trajectory_feature_scale(mdp, b.lengths))
