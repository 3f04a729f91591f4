"""Observation models ``P(<s,a>_o | <s,a>_g)`` over the valid state-action pairs (Eq. 2).

Every model exposes the same small interface, always over ``mdp.valid_pairs`` (``P``
pairs), with rows indexed by the ground truth ``g`` and columns by the observation ``o``:

* ``log_matrix(mdp)`` -> ``[P, P]`` with ``log P(o | g)`` (``-inf`` where impossible);
* ``matrix(mdp)`` -> its exponential;
* ``parameters()`` -> a dict of the model's fitted parameters (plain tensors).

How the parameters are *fitted* lives in :mod:`rimeo_ppl.inference.observation`
(MaxEnt, frequentist, conjugate); the models here only evaluate.

:class:`FeatureNoise` is the paper's feature-factored model (Eq. 6).  Two readings of Eq. 6
are offered:

* ``normalized=True`` (default): the proper likelihood
  ``P(o | g) = k(o, g) / sum_{o' valid} k(o', g)``.  Rows sum to one, so the model can
  generate data (the Pyro program and the domains' simulators use it); it is what the
  authors' code does.
* ``normalized=False``: the raw kernel ``k(o, g) = prod_j p_j^[psi_j(o) = psi_j(g)]
  (1 - p_j)^[psi_j(o) != psi_j(g)]`` of Eq. 6.  It treats each feature as flipped
  independently in a space where every feature combination exists; over the valid pairs
  only, its rows do not sum to one, so it is an unnormalized likelihood: usable for
  posteriors over ``g`` (where it weighs ground truths differently from the normalized
  model, since the normalizer depends on ``g``) but not for generating data.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch

from ..mdp import DTYPE, MDPValidationError, TabularMDP, as_tensor

__all__ = [
    "FeatureNoise",
    "KnownObservation",
    "ObservationModel",
    "Perfect",
    "feature_agreement",
    "feature_kernel_log",
    "pair_obs_features",
]


class ObservationModel(ABC):
    """Interface: ``P(o | g)`` over valid pairs, rows ``g``, columns ``o``."""

    @abstractmethod
    def log_matrix(self, mdp: TabularMDP) -> torch.Tensor:
        """``[P, P]`` log-probabilities ``log P(o | g)``."""

    def matrix(self, mdp: TabularMDP) -> torch.Tensor:
        """``[P, P]`` probabilities ``P(o | g)``."""
        return self.log_matrix(mdp).exp()

    def parameters(self) -> dict[str, torch.Tensor]:
        return {}

    @property
    def generative(self) -> bool:
        """Whether the rows are normalized (the model can generate observations)."""
        return True


def pair_obs_features(mdp: TabularMDP, obs_features=None) -> torch.Tensor:
    """Observation features over the valid pairs, ``[P, M]``.

    ``obs_features`` may be ``[S, A, M]`` (indexed by the valid pairs) or ``[P, M]``;
    default ``mdp.obs_features``.
    """
    psi = mdp.obs_features if obs_features is None else as_tensor(obs_features,
                                                                  "obs_features")
    if psi is None:
        raise MDPValidationError("obs_features", "the MDP has no observation features; pass "
                                 "obs_features to the observation model")
    if psi.dim() == 3:
        if psi.shape[:2] != (mdp.num_states, mdp.num_actions):
            raise MDPValidationError("obs_features", f"expected [{mdp.num_states}, "
                                     f"{mdp.num_actions}, M]", value=tuple(psi.shape))
        psi = psi[mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]]
    elif psi.dim() != 2 or psi.shape[0] != mdp.num_pairs:
        raise MDPValidationError("obs_features", f"expected [S, A, M] or [P={mdp.num_pairs}, M]",
                                 value=tuple(psi.shape))
    return psi.to(DTYPE)


def feature_agreement(psi_pairs: torch.Tensor) -> torch.Tensor:
    """Indicators ``psi_j^{o,g} = 1[psi_j(o) = psi_j(g)]`` (Section 4): ``[P_g, P_o, M]`` bool."""
    return psi_pairs[:, None, :] == psi_pairs[None, :, :]


def feature_kernel_log(agreement: torch.Tensor, reliability: torch.Tensor) -> torch.Tensor:
    """``log k(o, g) = sum_j [agree] log p_j + [disagree] log(1 - p_j)`` (Eq. 6).

    ``agreement`` ``[..., M]`` bool; ``reliability`` ``[M]`` or batched ``[B, M]`` (then the
    result is ``[B, ...]``).  Exact ``-inf`` where a feature with ``p_j = 1`` disagrees (or
    ``p_j = 0`` agrees), with finite gradients elsewhere (no NaN from ``0 * log 0``).
    """
    p = reliability
    agree = agreement.to(p.dtype)
    disagree = 1.0 - agree
    one, zero = p >= 1.0, p <= 0.0
    p_lo = torch.where(zero, torch.full_like(p, 0.5), p)
    p_hi = torch.where(one, torch.full_like(p, 0.5), p)
    log_p = torch.where(zero, torch.zeros_like(p), torch.log(p_lo))
    log_q = torch.where(one, torch.zeros_like(p), torch.log1p(-p_hi))
    shape = agree.shape
    a2 = agree.reshape(-1, shape[-1])
    d2 = disagree.reshape(-1, shape[-1])
    out = a2 @ log_p.unsqueeze(-1) + d2 @ log_q.unsqueeze(-1)  # [..., N, 1]
    impossible = (d2 @ one.to(p.dtype).unsqueeze(-1)) + (a2 @ zero.to(p.dtype).unsqueeze(-1))
    out = out.masked_fill(impossible > 0, float("-inf")).squeeze(-1)
    return out.reshape(*p.shape[:-1], *shape[:-1])


def _check_reliability(reliability, M: int) -> torch.Tensor:
    p = as_tensor(reliability, "reliability")
    if p.shape[-1:] != (M,):
        raise MDPValidationError("reliability", f"expected trailing dimension {M}",
                                 value=tuple(p.shape))
    bad = ~torch.isfinite(p) | (p < 0) | (p > 1)
    if bad.any():
        j = tuple(int(i) for i in bad.nonzero()[0])
        raise MDPValidationError("reliability", "must lie in [0, 1]", j, float(p[j]))
    return p


class FeatureNoise(ObservationModel):
    """The feature-factored observation model of Eq. 6.

    Args:
        obs_features: binary ``psi`` as ``[S, A, M]`` or ``[P, M]`` over valid pairs
            (``None``: the MDP's ``obs_features``, resolved when the model is used).
        reliability: ``p_j = P(psi_j)``, the probability that observation feature ``j`` is
            perceived correctly, ``[M]`` in ``[0, 1]`` (a tensor with ``requires_grad``
            or a Pyro sample is fine: everything is differentiable).
        normalized: proper likelihood (default) or the raw Eq. 6 kernel (module docs).
    """

    def __init__(self, obs_features=None, reliability=None, normalized: bool = True):
        self.obs_features = None if obs_features is None else as_tensor(obs_features,
                                                                         "obs_features")
        if reliability is None:
            raise MDPValidationError("reliability", "is required")
        if torch.is_tensor(reliability) and reliability.dtype == DTYPE:
            self.reliability = reliability
        else:
            self.reliability = as_tensor(reliability, "reliability")
        if self.obs_features is not None:
            self.reliability = _check_reliability(self.reliability, self.obs_features.shape[-1])
        self.normalized = bool(normalized)

    def with_reliability(self, reliability) -> FeatureNoise:
        return FeatureNoise(self.obs_features, reliability, self.normalized)

    def agreement(self, mdp: TabularMDP) -> torch.Tensor:
        """``[P, P, M]`` agreement indicators between valid pairs (rows g, columns o)."""
        psi = pair_obs_features(mdp, self.obs_features)
        return feature_agreement(psi)

    def log_kernel(self, mdp: TabularMDP) -> torch.Tensor:
        """The raw Eq. 6 kernel ``log k(o, g)``, ``[P, P]`` (or ``[B, P, P]``)."""
        psi = pair_obs_features(mdp, self.obs_features)
        p = _check_reliability(self.reliability, psi.shape[-1])
        return feature_kernel_log(feature_agreement(psi), p)

    def log_matrix(self, mdp: TabularMDP) -> torch.Tensor:
        logk = self.log_kernel(mdp)
        if not self.normalized:
            return logk
        return logk - torch.logsumexp(logk, dim=-1, keepdim=True)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"reliability": self.reliability}

    @property
    def generative(self) -> bool:
        return self.normalized

    def __repr__(self) -> str:
        p = [round(float(x), 4) for x in self.reliability.detach().reshape(-1)[:8]]
        return f"FeatureNoise(reliability={p}, normalized={self.normalized})"


class KnownObservation(ObservationModel):
    """A fully specified confusion matrix ``[P, P]`` (rows g, columns o), as in Robust IRL
    with a known observation model (Shahryari & Doshi 2017).  Rows must sum to one."""

    def __init__(self, matrix):
        M = as_tensor(matrix, "matrix")
        if M.dim() != 2 or M.shape[0] != M.shape[1]:
            raise MDPValidationError("matrix", "expected a square [P, P] matrix",
                                     value=tuple(M.shape))
        bad = ~torch.isfinite(M) | (M < 0)
        if bad.any():
            idx = tuple(int(i) for i in bad.nonzero()[0])
            raise MDPValidationError("matrix", "entries must be finite and non-negative", idx,
                                     float(M[idx]))
        rows = M.sum(-1)
        off = (rows - 1).abs() > 1e-8
        if off.any():
            g = int(off.nonzero()[0, 0])
            raise MDPValidationError("matrix", "rows (ground truth) must sum to 1", g,
                                     float(rows[g]))
        self._matrix = M

    def log_matrix(self, mdp: TabularMDP) -> torch.Tensor:
        if self._matrix.shape[0] != mdp.num_pairs:
            raise MDPValidationError("matrix", f"expected [{mdp.num_pairs}, {mdp.num_pairs}] "
                                     "for this MDP's valid pairs",
                                     value=tuple(self._matrix.shape))
        return self._matrix.log()

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"matrix": self._matrix}


class Perfect(ObservationModel):
    """Noise-free perception: the observation is the ground truth (plain IRL)."""

    def log_matrix(self, mdp: TabularMDP) -> torch.Tensor:
        P = mdp.num_pairs
        out = torch.full((P, P), float("-inf"), dtype=DTYPE)
        out.diagonal().zero_()
        return out
