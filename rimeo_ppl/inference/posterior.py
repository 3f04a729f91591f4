"""The ground-truth posterior ``P(xi_g | xi_o; theta)`` of a batch (Eqs. 3, 4, 9).

:func:`ground_truth_posterior` builds the pair-HMM once and runs the forward-backward of
:mod:`rimeo_ppl.inference.forward_backward`; the :class:`GroundTruthPosterior` it returns
holds the marginals, the exact log-likelihood, FFBS draws, the MAP ground truth
``g-hat`` and the posterior feature expectations of Eq. 9.

:func:`posterior_statistics` is the same computation in chunks of trajectories, reduced
on the fly to the statistics a learner needs: memory stays bounded by the chunk size,
whatever the number of trajectories.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import torch

from ..data import DataValidationError, ObservedBatch, Trajectory, observed_batch
from ..mdp import TabularMDP
from ..models.observation import ObservationModel
from ..models.pair_hmm import PairHMM, pair_hmm
from ..planning import discounted_feature_counts
from ..seeding import Seed
from ..validate import positive_int
from .forward_backward import (
    FilterResult,
    GroundTruthSamples,
    SmootherResult,
    backward_smoother,
    ffbs_sample,
    forward_filter,
)

__all__ = [
    "CHUNK_ELEMENTS",
    "FeatureExpectations",
    "GroundTruthPosterior",
    "ground_truth_posterior",
    "log_likelihood",
    "posterior_from_hmm",
    "posterior_statistics",
]

#: :func:`posterior_statistics` runs the recursions on chunks of at most this many
#: ``T x P`` message cells (about 32 MB per ``[T, P, N]`` float64 message).
CHUNK_ELEMENTS = 2**22


@dataclass(frozen=True, eq=False)
class FeatureExpectations:
    """Posterior expected discounted feature counts (Eq. 4 / Eq. 9).

    Attributes:
        per_trajectory: ``[N, K]``, scaled by
            :func:`rimeo_ppl.planning.trajectory_feature_scale`.
        mean: ``[K]`` the average over trajectories: ``phi_hat`` of Eq. 9.
        num_samples: ``None`` when exact; the number of draws for an estimate.
        standard_error: ``[K]`` Monte Carlo standard error of ``mean`` (``None`` if exact).
    """

    per_trajectory: torch.Tensor
    mean: torch.Tensor
    num_samples: int | None = None
    standard_error: torch.Tensor | None = None

    @classmethod
    def from_draws(cls, counts: torch.Tensor) -> FeatureExpectations:
        """From per-draw counts ``[D, N, K]`` (Monte Carlo Eq. 9)."""
        D = counts.shape[0]
        per_draw = counts.mean(1)
        se = per_draw.std(0, correction=1) / D**0.5 if D > 1 else None
        return cls(counts.mean(0), per_draw.mean(0), D, se)


@dataclass(frozen=True, eq=False)
class GroundTruthPosterior:
    """The exact posterior of a batch of observed trajectories.

    Attributes:
        hmm: the pair-HMM it was computed on.
        batch: the observed trajectories.
        filtering: :class:`~rimeo_ppl.inference.forward_backward.FilterResult`.
        smoothing: :class:`~rimeo_ppl.inference.forward_backward.SmootherResult`.
    """

    hmm: PairHMM
    batch: ObservedBatch
    filtering: FilterResult
    smoothing: SmootherResult

    @property
    def pair_marginals(self) -> torch.Tensor:
        """``[N, T, P]`` ``P(g_t = p | xi_o)`` (0 on padded steps)."""
        return self.smoothing.pair_marginals

    @cached_property
    def marginals(self) -> torch.Tensor:
        """``[N, T, S, A]`` ``P(g_t = (s, a) | xi_o)`` (0 on invalid pairs, padded steps)."""
        mdp = self.hmm.mdp
        N, T, P = self.pair_marginals.shape
        flat = self.hmm.pairs[:, 0] * mdp.num_actions + self.hmm.pairs[:, 1]
        out = self.pair_marginals.new_zeros(N, T, mdp.num_states * mdp.num_actions)
        return out.index_copy(2, flat, self.pair_marginals).reshape(
            N, T, mdp.num_states, mdp.num_actions)

    @property
    def log_likelihood(self) -> torch.Tensor:
        """``[N]`` exact ``log P(xi_o | theta, observation model)``."""
        return self.filtering.log_likelihood

    def map_pairs(self) -> torch.Tensor:
        """``g-hat``: the per-step MAP pair ``argmax_g P(g_t = g | xi_o)`` ``[N, T]`` (the
        marginal MAP, not the Viterbi path; ties to the lowest index; 0 where padded)."""
        m = self.pair_marginals
        top = m.permute(1, 2, 0).argmax(1).t() if m.permute(1, 2, 0).is_contiguous() \
            else m.argmax(-1)  # (in the messages' [T, P, N] layout: ~10x faster)
        return top.masked_fill(~self.batch.mask, 0)

    def sample(self, num_samples: int, seed: Seed = None) -> GroundTruthSamples:
        """Exact FFBS draws (:func:`~rimeo_ppl.inference.forward_backward.ffbs_sample`)."""
        return ffbs_sample(self.hmm, self.batch, self.filtering, num_samples, seed)

    def feature_expectations(self) -> FeatureExpectations:
        """Exact Eq. 9: ``phi_hat_n = scale_n sum_t gamma^t sum_p P(g_t = p | xi_o^n)
        phi(p)``, by linearity of the discounted count."""
        per = discounted_feature_counts(self.hmm.mdp, self.pair_marginals, self.batch.mask)
        return FeatureExpectations(per, per.mean(0))

    def sampled_feature_expectations(self, num_samples: int | None = None, seed: Seed = None,
                                     samples: GroundTruthSamples | None = None
                                     ) -> FeatureExpectations:
        """Eq. 9 estimated from ground-truth draws (the paper samples ``xi_g``): the given
        ``samples``, or ``num_samples`` new FFBS draws."""
        if (samples is None) == (num_samples is None):
            raise DataValidationError("num_samples", "give exactly one of num_samples and "
                                      "samples")
        draws = self.sample(num_samples, seed) if samples is None else samples
        counts = discounted_feature_counts(self.hmm.mdp, draws.pairs, self.batch.mask)
        return FeatureExpectations.from_draws(counts)

    def expected_counts(self, num_steps: int | None = None) -> torch.Tensor:
        """``E[n_t(s, a)] = sum_n P(g_t^n = (s, a) | xi_o^n)``, ``[T, S, A]`` (time-indexed
        expected state-action counts, summed over trajectories)."""
        mdp = self.hmm.mdp
        per_step = self.pair_marginals.sum(0)  # [T, P]
        T = per_step.shape[0] if num_steps is None else int(num_steps)
        out = per_step.new_zeros(T, mdp.num_states, mdp.num_actions)
        k = min(T, per_step.shape[0])
        out[:k, self.hmm.pairs[:, 0], self.hmm.pairs[:, 1]] = per_step[:k]
        return out


def posterior_from_hmm(hmm: PairHMM, batch: ObservedBatch, *, strict: bool = True
                       ) -> GroundTruthPosterior:
    """:class:`GroundTruthPosterior` from a built pair-HMM and a validated batch."""
    filtering = forward_filter(hmm, batch, strict=strict)
    return GroundTruthPosterior(hmm, batch, filtering, backward_smoother(hmm, batch, filtering))


def ground_truth_posterior(mdp: TabularMDP, policy: torch.Tensor,
                           obs_model: ObservationModel, trajectories: Sequence[Trajectory],
                           *, strict: bool = True) -> GroundTruthPosterior:
    """Exact posterior over the ground truth of observed trajectories (Eqs. 3, 4, 9).

    ``policy`` is ``[S, A]`` or time-indexed ``[H, S, A]``.  Pairs outside the MDP's valid
    pairs, and observation sequences impossible under every ground truth (with
    ``strict``), raise a :class:`~rimeo_ppl.data.DataValidationError` naming the
    trajectory and step.  Memory ``O(N T P)``: for many trajectories, prefer
    :func:`posterior_statistics`.
    """
    batch = trajectories if isinstance(trajectories, ObservedBatch) \
        else observed_batch(mdp, trajectories)
    return posterior_from_hmm(pair_hmm(mdp, policy, obs_model), batch, strict=strict)


Statistic = Callable[[GroundTruthPosterior], torch.Tensor]


def posterior_statistics(hmm: PairHMM, batch: ObservedBatch,
                         statistics: Mapping[str, Statistic], *,
                         chunk_elements: int = CHUNK_ELEMENTS) -> dict[str, torch.Tensor]:
    """Statistics of the posterior computed in chunks of trajectories.

    Each statistic maps the posterior of a chunk to a tensor whose first dimension is
    concatenated over the chunks (per-trajectory values ``[n, ...]``, or partial sums
    ``[1, ...]`` to be summed by the caller).  ``log_likelihood`` ``[N]`` is always
    included.  Memory ``O(chunk_elements)`` besides the results.
    """
    if not isinstance(statistics, Mapping) or not all(callable(f) for f in statistics.values()):
        raise DataValidationError("statistics", "expected a mapping name -> callable",
                                  value=type(statistics).__name__)
    if "log_likelihood" in statistics:
        raise DataValidationError("statistics", "'log_likelihood' is always computed")
    positive_int(chunk_elements, "chunk_elements", error=DataValidationError)
    out: dict[str, list[torch.Tensor]] = {k: [] for k in ("log_likelihood", *statistics)}
    for rows in batch.chunks(chunk_elements, hmm.num_pairs):
        post = posterior_from_hmm(hmm, batch.select(rows))
        out["log_likelihood"].append(post.log_likelihood)
        for name, fn in statistics.items():
            out[name].append(fn(post))
    return {k: torch.cat(v) for k, v in out.items()}



def log_likelihood(hmm: PairHMM, batch: ObservedBatch, *, strict: bool = True,
                   chunk_elements: int = CHUNK_ELEMENTS) -> torch.Tensor:
    """``[N]`` exact ``log P(xi_o)`` by the forward recursion alone, in chunks."""
    return torch.cat([forward_filter(hmm, batch.select(rows), strict=strict).log_likelihood
                      for rows in batch.chunks(chunk_elements, hmm.num_pairs)])
