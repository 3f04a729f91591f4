"""Counting statistics of the observation model: RIFOM's feature frequencies and the
conjugate (Beta) statistics of the Bayesian learner.

All are fixed-size (``[M]`` or ``[2M, 2M]``) and computed from the observed pairs and the
posterior marginals without any ``[P, P]`` or ``[P, P, M]`` object: with ``E_t =
marginals_t @ psi`` (the posterior probability that each feature of the ground truth is
on), the expected agreement of feature ``j`` at a step is ``psi_j(o) E_j + (1 - psi_j(o))
(1 - E_j)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import torch

from ..data import DataValidationError, ObservedBatch
from ..mdp import DTYPE, MDPValidationError, TabularMDP, as_tensor
from .statistic import check_array

if TYPE_CHECKING:  # Pyro is imported on first use (it costs `import rimeo_ppl` 0.2-0.4 s)
    import pyro.distributions as dist

__all__ = [
    "AgreementCounts",
    "BetaReliability",
    "FeatureFrequencyStats",
    "confidence_moments",
    "expected_agreement_counts",
]


@dataclass(frozen=True, eq=False)
class FeatureFrequencyStats:
    """The RIFOM baseline's frequentist observation model (Section 6).

    "RIFOM assumes that the ground truth is the same as the observation and learns ``P*_i``
    as the running average of normalized frequencies of observation features activated in
    the demonstration": ``P*_j = sum_t psi_j(o_t) / #steps`` over all steps of all sessions
    (the reading and the rejected ones are in ``docs/DESIGN.md``).

    Attributes:
        activations: ``[M]`` summed ``psi_j(o_t)`` over real steps.
        steps: ``[]`` number of real steps.
    """

    activations: torch.Tensor
    steps: torch.Tensor

    @classmethod
    def empty(cls, num_features: int) -> FeatureFrequencyStats:
        if int(num_features) <= 0:
            raise MDPValidationError("num_features", "must be positive", value=num_features)
        return cls(torch.zeros(int(num_features), dtype=DTYPE), torch.zeros((), dtype=DTYPE))

    def update(self, batch: ObservedBatch, psi: torch.Tensor) -> FeatureFrequencyStats:
        """Add one session's observed steps; ``psi`` ``[P, M]``."""
        o = batch.pairs[batch.mask]
        if o.numel() == 0:
            raise DataValidationError("trajectories", "no observed step in the session")
        return FeatureFrequencyStats(self.activations + psi[o].sum(0),
                                     self.steps + float(o.numel()))

    def check(self, mdp: TabularMDP, prefix: str = "") -> None:
        """Raise :class:`~rimeo_ppl.errors.LearnerStateError` unless it fits ``mdp``."""
        check_array(prefix + "activations", self.activations, (mdp.num_obs_features,),
                    "nonneg")
        check_array(prefix + "steps", self.steps, (), "nonneg")

    def reliability(self) -> torch.Tensor:
        """``P*`` ``[M]`` in ``[0, 1]``; 0.5 everywhere before any data."""
        if float(self.steps) <= 0:
            return torch.full_like(self.activations, 0.5)
        return (self.activations / self.steps).clamp(0.0, 1.0)


class AgreementCounts(NamedTuple):
    """Expected agreement / disagreement counts per feature, ``[M]`` each."""

    agree: torch.Tensor
    disagree: torch.Tensor


def _feature_means(pair_marginals: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
    """``E_t = sum_g P(g_t = g | xi_o) psi(g)``: ``[N, T, M]``, ``O(N T P M)``."""
    return pair_marginals @ psi


def expected_agreement_counts(pair_marginals: torch.Tensor, batch: ObservedBatch,
                              psi: torch.Tensor) -> AgreementCounts:
    """Posterior expected counts of the Eq. 6 indicators over the real steps:
    ``agree_j = sum_{n,t} sum_g P(g_t = g | xi_o) 1[psi_j(o_t) = psi_j(g)]``."""
    E = _feature_means(pair_marginals, psi)
    po = psi[batch.pairs]
    real = batch.mask.unsqueeze(-1).to(DTYPE)
    agree = ((po * E + (1.0 - po) * (1.0 - E)) * real).sum((0, 1))
    return AgreementCounts(agree, (real.sum((0, 1)) - agree).clamp_min(0.0))


def confidence_moments(pair_marginals: torch.Tensor, batch: ObservedBatch,
                       psi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The Bayesian learner's confidence statistic over the scored steps: with ``A_t =
    (agree_t, disagree_t)`` ``[2M]`` the Eq. 6 indicators of ``(o_t, g_t)``,
    ``Q = sum_t E[A_t A_t^T]`` ``[2M, 2M]`` and ``b = sum_t E[A_t] log c_t`` ``[2M]``.

    With ``s_t = 2 psi(o_t) - 1`` and ``agree_t = (1 - psi(o_t)) + s_t * psi(g_t)``, the
    second moments need ``E_t[psi(g) psi(g)^T]``: ``O(steps P M^2)``, no ``[P, P]``.
    """
    have = batch.has_confidence
    w = pair_marginals[have]  # [n, P]
    po = psi[batch.pairs[have]]  # [n, M]
    logc = batch.confidence[have].log()
    s, base = 2.0 * po - 1.0, 1.0 - po
    m1 = w @ psi  # [n, M]  E[psi(g)]
    m2 = _second_moments(w, psi)  # [n, M, M]  E[psi(g) psi(g)^T]
    Ea = base + s * m1  # E[agree]
    Eaa = (base[:, :, None] * base[:, None, :] + base[:, :, None] * (s * m1)[:, None, :]
           + (s * m1)[:, :, None] * base[:, None, :] + s[:, :, None] * s[:, None, :] * m2)
    Ead = Ea[:, :, None] - Eaa  # E[agree_i disagree_j]
    Edd = 1.0 - Ea[:, :, None] - Ea[:, None, :] + Eaa
    Q = torch.cat([torch.cat([Eaa, Ead], 2), torch.cat([Ead.transpose(1, 2), Edd], 2)],
                  1).sum(0)
    b = (torch.cat([Ea, 1.0 - Ea], 1) * logc[:, None]).sum(0)
    return Q, b


def _second_moments(w: torch.Tensor, psi: torch.Tensor, max_elements: int = 2**22
                    ) -> torch.Tensor:
    """``psi^T diag(w_n) psi`` for each row of ``w [n, P]``: ``[n, M, M]``, in blocks of
    rows so that no ``[n, M, P]`` temporary exceeds ``max_elements``."""
    P, M = psi.shape
    rows = max(1, max_elements // max(1, P * M))
    return torch.cat([(psi.t().unsqueeze(0) * w[i:i + rows, None, :]) @ psi
                      for i in range(0, w.shape[0], rows)]) if w.shape[0] else \
        w.new_zeros(0, M, M)


@dataclass(frozen=True, eq=False)
class BetaReliability:
    """Independent ``Beta(alpha_j, beta_j)`` posteriors over the reliabilities ``p_j``.

    Given the ground truth, the raw Eq. 6 kernel's likelihood of a step is ``prod_j
    p_j^{agree_j} (1 - p_j)^{disagree_j}``: ``Beta(alpha + #agree, beta + #disagree)`` is
    its exact conjugate posterior; with the ground truth unknown, updating with the
    expected counts is the online-EM update (``docs/DESIGN.md``).

    Attributes:
        alpha, beta: ``[M]`` positive pseudo-counts of agreements / disagreements.
    """

    alpha: torch.Tensor
    beta: torch.Tensor

    def __post_init__(self):
        a, b = as_tensor(self.alpha, "alpha"), as_tensor(self.beta, "beta")
        if a.dim() != 1 or a.shape != b.shape:
            raise MDPValidationError("beta", f"expected shape {tuple(a.shape)} like alpha",
                                     value=tuple(b.shape))
        for name, x in (("alpha", a), ("beta", b)):
            bad = ~torch.isfinite(x) | (x <= 0)
            if bad.any():
                j = int(bad.nonzero()[0, 0])
                raise MDPValidationError(name, "must be finite and positive", j, float(x[j]))
        object.__setattr__(self, "alpha", a)
        object.__setattr__(self, "beta", b)

    @classmethod
    def prior(cls, num_features: int, alpha: float = 1.0, beta: float = 1.0
              ) -> BetaReliability:
        """The same ``Beta(alpha, beta)`` prior on every feature (default uniform)."""
        return cls(torch.full((int(num_features),), float(alpha), dtype=DTYPE),
                   torch.full((int(num_features),), float(beta), dtype=DTYPE))

    def check(self, mdp: TabularMDP, prefix: str = "") -> None:
        """Raise :class:`~rimeo_ppl.errors.LearnerStateError` unless it fits ``mdp``."""
        for name in ("alpha", "beta"):
            check_array(prefix + name, getattr(self, name), (mdp.num_obs_features,),
                        "positive")

    def update(self, counts: AgreementCounts) -> BetaReliability:
        """``Beta(alpha + agree, beta + disagree)`` (a new object)."""
        return BetaReliability(self.alpha + counts.agree, self.beta + counts.disagree)

    def mean(self) -> torch.Tensor:
        """``alpha / (alpha + beta)``."""
        return self.alpha / (self.alpha + self.beta)

    def to_distribution(self) -> dist.Beta:
        """``pyro.distributions.Beta(alpha, beta)`` (batch shape ``[M]``)."""
        import pyro.distributions as dist

        return dist.Beta(self.alpha, self.beta)
