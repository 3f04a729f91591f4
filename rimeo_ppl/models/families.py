"""Learnable observation-model families (issue 19; ``docs/DESIGN.md``, "Observation models
as a family").

A :class:`LearnableObservation` is an :class:`~rimeo_ppl.models.observation.ObservationModel`
with four more parts, all an EM learner needs:

* its parameters as one flat vector (:meth:`~LearnableObservation.parameter_vector`,
  :meth:`~LearnableObservation.with_parameter_vector`) and a prior
  (:meth:`~LearnableObservation.default_prior`);
* ``log_prob(mdp, observed, confidence) -> [..., P]`` at ``O(P M)`` per observed step;
* ``statistics(mdp, pair_marginals, batch) -> [K]``: expected sufficient statistics of a
  batch, a fixed-size vector (or, for a sparse family, an object that scales, adds with the
  union of supports and turns into arrays: :class:`PairCounts`) that sessions add up or
  blend linearly (labelled steps are the same statistics with one-hot marginals:
  :meth:`~LearnableObservation.complete_statistics`);
* ``m_step(mdp, statistics, prior) -> model``: the maximizer of the expected complete-data
  log-likelihood plus the log prior.

Families: :class:`Eq6` (the paper's model, :class:`FeatureNoise`, its M-step the one of
:mod:`rimeo_ppl.inference.em`), :class:`AsymmetricFeatureNoise` (a hit rate and a
false-alarm rate per feature), :class:`PairConfusion` (a base family's rows plus sparse
learned corrections, with a Dirichlet prior centred on the base row) and
:class:`CalibratedConfidence` (wraps a family: the
confidence score's distribution given that the observed pair is right or wrong).
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from ..data import ObservedBatch
from ..mdp import DTYPE, MDPValidationError, TabularMDP, as_tensor
from .observation import (
    _BLOCK,
    _LOG_ZERO,
    FeatureNoise,
    ObservationModel,
    _check_observed,
    _distinct_vectors,
    _draw,
    pair_obs_features,
)

#: The cube (axis-by-axis) normalizer of a 2x2 table is used when ``M 2^M`` is below this
#: and below the direct cost (the rule ``log_normalizer`` used before its planner).
_MAX_CUBE = 2**27

__all__ = [
    "FAMILIES",
    "AsymmetricFeatureNoise",
    "CalibratedConfidence",
    "Eq6",
    "LearnableObservation",
    "PairConfusion",
    "PairCounts",
    "ScoredStatistics",
    "table_log_normalizer",
    "table_log_rows",
]


class LearnableObservation(ObservationModel):
    """Interface of an observation model that EM can learn (module docs).

    Subclasses implement :meth:`log_prob`, :meth:`parameter_vector`,
    :meth:`with_parameter_vector`, :meth:`statistics_size`, :meth:`statistics` and
    :meth:`m_step`; :meth:`default_prior` and :meth:`expected_log_likelihood` are optional.
    """

    #: Short name of the family (``obs_model=`` of the learners).
    family: ClassVar[str] = "user"

    @abstractmethod
    def parameter_vector(self) -> torch.Tensor:
        """All parameters as one flat float64 vector ``[K]``."""

    @abstractmethod
    def with_parameter_vector(self, vector: torch.Tensor) -> LearnableObservation:
        """The same family with the parameters ``vector`` (the inverse of
        :meth:`parameter_vector`)."""

    @abstractmethod
    def statistics_size(self, mdp: TabularMDP) -> int:
        """Length of :meth:`statistics`."""

    @abstractmethod
    def statistics(self, mdp: TabularMDP, pair_marginals: torch.Tensor,
                   batch: ObservedBatch) -> torch.Tensor:
        """Expected sufficient statistics ``[K]`` summed over the real steps of ``batch``
        under the posterior marginals ``P(g_t = g | xi_o)`` ``[N, T, P]`` (``O(N T P M)``;
        linear in the marginals, so sums and blends of sessions are exact)."""

    @abstractmethod
    def m_step(self, mdp: TabularMDP, statistics: torch.Tensor, prior: Any = None,
               *, clip: float = 1e-4) -> LearnableObservation:
        """The model maximizing the expected complete-data log-likelihood of the summed
        ``statistics`` plus the log ``prior`` (probabilities kept in ``[clip, 1 - clip]``);
        warm-started from ``self`` where numeric."""

    def zero_statistics(self, mdp: TabularMDP) -> Any:
        """The statistics of no data (what sessions start from)."""
        return torch.zeros(self.statistics_size(mdp), dtype=DTYPE)

    def check_statistics(self, mdp: TabularMDP, statistics: Any) -> None:
        """Raise :class:`MDPValidationError` unless ``statistics`` are this family's
        (a flat finite vector of :meth:`statistics_size`; sparse families override)."""
        size = self.statistics_size(mdp)
        if not torch.is_tensor(statistics) or tuple(statistics.shape) != (size,):
            raise MDPValidationError("obs_statistics", f"expected a tensor [{size}]",
                                     value=tuple(getattr(statistics, "shape", ())))
        bad = ~torch.isfinite(statistics)
        if bad.any():
            i = int(bad.nonzero()[0, 0])
            raise MDPValidationError("obs_statistics", "must be finite", i,
                                     float(statistics[i]))

    def default_prior(self, mdp: TabularMDP, strength: float) -> Any:
        """A prior centred on the current parameters worth ``strength`` pseudo-steps
        (``None``: maximum likelihood)."""
        return None

    def expected_log_likelihood(self, mdp: TabularMDP, statistics: torch.Tensor,
                                prior: Any = None) -> torch.Tensor:
        """The objective :meth:`m_step` maximizes, at the current parameters."""
        raise NotImplementedError

    def reliability_summary(self) -> torch.Tensor | None:
        """A per-feature ``P(psi_j)`` ``[M]`` to report (``None`` if the family has none)."""
        return None

    def complete_statistics(self, mdp: TabularMDP, batch: ObservedBatch,
                            truth: torch.Tensor) -> torch.Tensor:
        """:meth:`statistics` of labelled steps: the marginals are one-hot on the true pair
        indices ``truth`` ``[N, T]`` (complete data)."""
        onehot = torch.zeros(*truth.shape, mdp.num_pairs, dtype=DTYPE)
        onehot.scatter_(-1, truth.long().unsqueeze(-1), 1.0)
        return self.statistics(mdp, onehot * batch.mask.unsqueeze(-1).to(DTYPE), batch)

    def describe(self) -> dict:
        """A JSON description (saved with a learner's options; a model instance itself is
        passed again to ``load``)."""
        cls = type(self)
        return {"class": f"{cls.__module__}.{cls.__qualname__}",
                "parameters": [float(x) for x in self.parameter_vector().detach().tolist()]}


# ------------------------------------------------------------------ per-feature 2x2 kernels
def table_log_rows(psi: torch.Tensor, psi_o: torch.Tensor, table: torch.Tensor
                   ) -> torch.Tensor:
    """``log k(o, g) = sum_j T_j[psi_j(o), psi_j(g)]`` of each observation row ``psi_o
    [..., M]`` against every ``g`` (rows of ``psi [P, M]``): ``[B..., ..., P]`` for log
    tables ``T`` ``[B..., M, 2, 2]`` (indexed ``[o_j, g_j]``, entries may be ``-inf``).

    For fixed ``o``, ``T_j[o_j, g_j] = T_j[o_j, 0] + psi_j(g) (T_j[o_j, 1] - T_j[o_j, 0])``
    is affine in ``psi(g)``: one ``[..., M] @ [M, P]`` product, ``O(P M)`` per row.
    ``-inf`` entries are exact (a second product counts them) with finite gradients."""
    impossible = torch.isneginf(table)
    finite = table.masked_fill(impossible, 0.0)
    lead = psi_o.shape[:-1]
    batch = table.shape[:-3]
    M = table.shape[-3]

    def rows(t):
        t = t.reshape(*batch, *(1,) * len(lead), M, 2, 2)
        x0 = t[..., 0, 0] + psi_o * (t[..., 1, 0] - t[..., 0, 0])  # T_j[o_j, 0]
        x1 = t[..., 0, 1] + psi_o * (t[..., 1, 1] - t[..., 0, 1])  # T_j[o_j, 1]
        return x0.sum(-1).unsqueeze(-1) + (x1 - x0) @ psi.t()

    out = rows(finite)
    if bool(impossible.any()):
        out = out.masked_fill(rows(impossible.to(table.dtype)) > 0.5, float("-inf"))
    return out


def table_log_normalizer(psi: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """``log Z(g) = log sum_{o valid} exp(sum_j T_j[psi_j(o), psi_j(g)])`` ``[B..., P]``
    for log tables ``T`` ``[B..., M, 2, 2]`` (any 2x2 kernel per feature, not only Eq. 6's
    symmetric one).

    Exact, never pairs x pairs: the valid pairs are grouped into their distinct feature
    vectors (counts ``c``), and ``Z(u) = sum_{u'} c(u') k(u', u)`` is summed either axis
    by axis on the count cube of ``{0, 1}^M`` (``x <- T_j^T x`` along axis ``j``, in log
    space: ``O(M 2^M)``) or directly over the distinct vectors in blocks (``O(U^2 M)``),
    whichever costs less (:data:`_MAX_CUBE`)."""
    uniq, inverse, counts = _distinct_vectors(psi)
    U, M = uniq.shape
    log_c = torch.log(counts.to(psi.dtype))
    if M * 2**M <= _MAX_CUBE and 8 * M * 2**M <= U * U * M:
        logz = _table_by_axes(uniq, log_c, table.clamp_min(_LOG_ZERO))
    else:  # (-inf stays exact in table_log_rows; a finite stand-in would cancel there)
        logz = _table_direct(uniq, log_c, table)
    return logz[..., inverse]


#: :func:`_table_by_axes` sums in probability space when every product of ``M`` table
#: entries stays above ``exp(-_PROB_SPACE_LOG_MIN)`` (no underflow; about 10x faster with
#: its gradient than the log-space sums).
_PROB_SPACE_LOG_MIN = 600.0


def _table_by_axes(uniq, log_c, t):
    M = uniq.shape[1]
    batch = t.shape[:-3]
    bits = 2 ** torch.arange(M - 1, -1, -1, device=uniq.device)
    cell = (uniq.long() * bits).sum(-1)
    low = t.detach().amin(-1).amin(-1).sum(-1).min() if t.numel() else t.new_zeros(())
    if bool(torch.isfinite(low)) and float(low) > -_PROB_SPACE_LOG_MIN:
        q = torch.exp(t)
        x = q.new_zeros(2**M).index_put((cell,), torch.exp(log_c)).expand(*batch, 2**M)
        for j in range(M):  # x_new[.., g_j, ..] = sum_o q_j[o, g_j] x[.., o, ..]
            x = torch.einsum("...og,...iok->...igk", q[..., j, :, :],
                             x.reshape(*batch, 2**j, 2, 2 ** (M - j - 1)))
        return torch.log(x.reshape(*batch, 2**M)[..., cell])
    x = log_c.new_full((2**M,), _LOG_ZERO).index_put((cell,), log_c).expand(*batch, 2**M)
    for j in range(M):  # x_new[.., g_j, ..] = logsumexp_o T_j[o, g_j] + x[.., o, ..]
        x = x.reshape(*batch, 2**j, 2, 2 ** (M - j - 1))
        x0, x1 = x[..., 0, :], x[..., 1, :]
        tj = t[..., j, :, :]
        a = [tj[..., o, g].reshape(*batch, 1, 1) for o in (0, 1) for g in (0, 1)]
        x = torch.stack([torch.logaddexp(a[0] + x0, a[2] + x1),
                         torch.logaddexp(a[1] + x0, a[3] + x1)], -2)
    return x.reshape(*batch, 2**M)[..., cell]


def _table_direct(uniq, log_c, t):
    U, M = uniq.shape
    rows = max(1, _BLOCK // max(U * M, 1))
    acc = None
    for start in range(0, U, rows):  # blocks of observation rows u'
        logk = table_log_rows(uniq, uniq[start:start + rows], t)  # [B.., r, U]
        part = torch.logsumexp(logk.clamp_min(_LOG_ZERO) + log_c[start:start + rows, None],
                               -2)
        acc = part if acc is None else torch.logaddexp(acc, part)
    return acc


def _eq6_table(p: torch.Tensor) -> torch.Tensor:
    """Eq. 6 as a per-feature table ``[.., M, 2, 2]``: ``log p`` on the diagonal."""
    lp, lq = _safe_log(p), _safe_log(1.0 - p)
    return torch.stack([torch.stack([lp, lq], -1), torch.stack([lq, lp], -1)], -2)


def _safe_log(x: torch.Tensor) -> torch.Tensor:
    """``log x`` with ``log 0 = -inf`` and a finite gradient (0) there."""
    zero = x <= 0
    return torch.where(zero, float("-inf"), torch.log(torch.where(zero, 1.0, x)))


def _visits(pair_marginals: torch.Tensor, batch: ObservedBatch) -> torch.Tensor:
    """``[P]`` expected visits of each pair over the real steps."""
    return (pair_marginals * batch.mask.unsqueeze(-1).to(DTYPE)).sum((0, 1))


def _check_unit(x, name: str, M: int | None) -> torch.Tensor:
    p = as_tensor(x, name)
    if p.dim() == 0:
        if M is None:
            raise MDPValidationError(name, "a single rate needs obs_features (to know M): "
                                     "give one rate per feature", value=float(p))
        p = p.expand(M).clone()
    if M is not None and p.shape[-1:] != (M,):
        raise MDPValidationError(name, f"expected a float or [{M}]", value=tuple(p.shape))
    bad = ~torch.isfinite(p.detach()) | (p.detach() < 0) | (p.detach() > 1)
    if bad.any():
        j = tuple(int(i) for i in bad.nonzero()[0])
        raise MDPValidationError(name, "must lie in [0, 1]", j, float(p[j]))
    return p


def _logit_solve(objective, init: torch.Tensor, clip: float, max_iter: int = 50
                 ) -> torch.Tensor:
    """``argmax`` of ``objective(x)`` over ``x`` in ``[clip, 1 - clip]^K`` (L-BFGS over
    logits, warm-started from ``init``)."""
    width = 1.0 - 2.0 * clip
    start = ((init.detach() - clip) / width).clamp(1e-3, 1 - 1e-3)
    z = torch.logit(start).clone().requires_grad_(True)
    opt = torch.optim.LBFGS([z], max_iter=max_iter, tolerance_grad=1e-9,
                            tolerance_change=0.0, history_size=20,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = -objective(clip + width * torch.sigmoid(z))
        loss.backward()
        return loss

    opt.step(closure)
    return (clip + width * torch.sigmoid(z.detach())).clamp(clip, 1.0 - clip)


# ------------------------------------------------------------------ Eq. 6
class Eq6(FeatureNoise, LearnableObservation):
    """The paper's Eq. 6 model (:class:`FeatureNoise`) as a learnable family.

    Statistics ``[2M + P]``: expected agreements, disagreements per feature and expected
    visits of each pair (the normalizer's weights); M-step
    :func:`~rimeo_ppl.inference.em.reliability_m_step`; prior ``(alpha, beta)`` ``[2, M]``
    Beta pseudo-counts."""

    family = "eq6"

    @classmethod
    def from_feature_noise(cls, model: FeatureNoise) -> Eq6:
        return model if isinstance(model, Eq6) else cls(
            model.obs_features, model.reliability, model.normalized,
            getattr(model, "normalizer", "exact"))

    def parameter_vector(self):
        return self.reliability.reshape(-1)

    def _same(self, reliability) -> Eq6:
        return Eq6(self.obs_features, reliability, self.normalized,
                   getattr(self, "normalizer", "exact"))

    def with_parameter_vector(self, vector):
        return self._same(vector)

    @property
    def _approx(self) -> bool:
        return getattr(self, "normalizer", "exact") == "approx"

    def statistics_size(self, mdp):
        return 2 * self.features(mdp).shape[1] + mdp.num_pairs

    def statistics(self, mdp, pair_marginals, batch):
        from ..inference.counts import expected_agreement_counts

        c = expected_agreement_counts(pair_marginals, batch, self.features(mdp))
        return torch.cat([c.agree, c.disagree, _visits(pair_marginals, batch)])

    def _em_statistics(self, mdp, statistics):
        from ..inference.em import EMStatistics

        M = self.features(mdp).shape[1]
        agree, disagree, visits = statistics.split([M, M, mdp.num_pairs])
        counts = visits.new_zeros(1, mdp.num_states, mdp.num_actions)
        counts[0, mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]] = visits
        zero = visits.new_zeros(())
        return EMStatistics(counts, agree, disagree, visits.new_zeros(2 * M, 2 * M),
                            visits.new_zeros(2 * M), zero, zero, zero)

    def default_prior(self, mdp, strength):
        p0 = self.reliability.detach()
        return torch.stack([1.0 + strength * p0, 1.0 + strength * (1.0 - p0)])

    def expected_log_likelihood(self, mdp, statistics, prior=None):
        from ..inference.em import expected_reliability_log_likelihood

        return expected_reliability_log_likelihood(
            self._em_statistics(mdp, statistics), self.features(mdp), mdp.valid_pairs,
            self.reliability, num_trajectories=1.0, normalized=self.normalized,
            confidence_scale=None, prior=None if prior is None else (prior[0], prior[1]),
            approx=self._approx)

    def m_step(self, mdp, statistics, prior=None, *, clip=1e-4):
        from ..inference.em import reliability_m_step

        rel = reliability_m_step(self._em_statistics(mdp, statistics), self.features(mdp),
                                 mdp.valid_pairs, self.reliability, num_trajectories=1.0,
                                 normalized=self.normalized, confidence_scale=None,
                                 prior=None if prior is None else (prior[0], prior[1]),
                                 clip=clip, max_iter=50, approx=self._approx)
        return self.with_parameter_vector(rel)

    def reliability_summary(self):
        return self.reliability

    def describe(self):
        return {**super().describe(), "normalized": self.normalized}


# ------------------------------------------------------------------ asymmetric features
class AsymmetricFeatureNoise(LearnableObservation):
    """Per feature a hit rate ``h_j = P(o_j = 1 | g_j = 1)`` and a false-alarm rate
    ``f_j = P(o_j = 1 | g_j = 0)``: the kernel ``k(o, g) = prod_j q_j(o_j | g_j)``,
    normalized over the valid observations (default) or raw.  Eq. 6 is the special case
    ``f_j = 1 - h_j``.

    Statistics ``[4M + P]``: expected counts of the four cells ``(o_j, g_j)`` = (1, 1),
    (0, 1), (1, 0), (0, 0) per feature, and the expected visits of each pair; M-step in
    closed form for the raw kernel, else L-BFGS over the ``2M`` logits (the normalizer
    :func:`table_log_normalizer` couples them); prior ``[4, M]`` Beta pseudo-counts
    ``(alpha_h, beta_h, alpha_f, beta_f)``.
    """

    family = "asymmetric"

    def __init__(self, obs_features=None, hit=None, false_alarm=None, normalized: bool = True):
        self.obs_features = None if obs_features is None else as_tensor(obs_features,
                                                                         "obs_features")
        M = None if self.obs_features is None else self.obs_features.shape[-1]
        if hit is None or false_alarm is None:
            raise MDPValidationError("hit" if hit is None else "false_alarm", "is required")
        self.hit = _check_unit(hit, "hit", M)
        self.false_alarm = _check_unit(false_alarm, "false_alarm", self.hit.shape[-1])
        if self.hit.shape != self.false_alarm.shape:
            raise MDPValidationError("false_alarm", f"expected shape {tuple(self.hit.shape)}",
                                     value=tuple(self.false_alarm.shape))
        self.normalized = bool(normalized)
        self._psi: tuple | None = None

    def features(self, mdp: TabularMDP) -> torch.Tensor:
        if self._psi is None or self._psi[0] is not mdp:
            psi = pair_obs_features(mdp, self.obs_features)
            if psi.shape[1] != self.hit.shape[-1]:
                raise MDPValidationError("hit", f"expected {psi.shape[1]} features",
                                         value=tuple(self.hit.shape))
            self._psi = (mdp, psi)
        return self._psi[1]

    def log_table(self) -> torch.Tensor:
        """``log q_j(o_j | g_j)`` ``[.., M, 2 (o), 2 (g)]``."""
        h, f = self.hit, self.false_alarm
        row0 = torch.stack([_safe_log(1.0 - f), _safe_log(1.0 - h)], -1)  # o_j = 0
        row1 = torch.stack([_safe_log(f), _safe_log(h)], -1)  # o_j = 1
        return torch.stack([row0, row1], -2)

    def log_kernel(self, mdp, observed):
        psi = self.features(mdp)
        return table_log_rows(psi, psi[_check_observed(mdp, observed)], self.log_table())

    def log_normalizer(self, mdp):
        return table_log_normalizer(self.features(mdp), self.log_table())

    def log_prob(self, mdp, observed, confidence=None):
        logk = self.log_kernel(mdp, observed)
        if not self.normalized:
            return logk
        logz = self.log_normalizer(mdp)
        lead = logk.dim() - logz.dim()
        return logk - logz.reshape(*logz.shape[:-1], *(1,) * lead, logz.shape[-1])

    def sample(self, mdp, ground_truth, seed=None):
        if not self.normalized:
            return super().sample(mdp, ground_truth, seed)
        psi = self.features(mdp)
        g = _check_observed(mdp, ground_truth)
        rows = table_log_rows(psi, psi[g], self.log_table().transpose(-1, -2))  # k(., g)
        return _draw(rows, seed)

    @property
    def generative(self):
        return self.normalized

    def parameters(self):
        return {"hit": self.hit, "false_alarm": self.false_alarm}

    def parameter_vector(self):
        return torch.cat([self.hit.reshape(-1), self.false_alarm.reshape(-1)])

    def with_parameter_vector(self, vector):
        h, f = torch.as_tensor(vector, dtype=DTYPE).chunk(2)
        return AsymmetricFeatureNoise(self.obs_features, h, f, self.normalized)

    def statistics_size(self, mdp):
        return 4 * self.hit.shape[-1] + mdp.num_pairs

    def statistics(self, mdp, pair_marginals, batch):
        psi = self.features(mdp)
        E = pair_marginals @ psi  # [N, T, M]: P(g_j = 1); 0 on padded steps
        po = psi[batch.pairs] * batch.mask.unsqueeze(-1).to(DTYPE)
        mass = pair_marginals.sum(-1, keepdim=True)  # 1 on real steps, 0 on padded
        cells = [po * E, (mass - po) * E, po * (mass - E), (mass - po) * (mass - E)]
        return torch.cat([c.sum((0, 1)) for c in cells] + [_visits(pair_marginals, batch)])

    def _split(self, mdp, statistics):
        M = self.hit.shape[-1]
        return statistics.split([M, M, M, M, mdp.num_pairs])

    def default_prior(self, mdp, strength):
        h, f = self.hit.detach(), self.false_alarm.detach()
        return torch.stack([1.0 + strength * h, 1.0 + strength * (1.0 - h),
                            1.0 + strength * f, 1.0 + strength * (1.0 - f)])

    def _objective(self, mdp, statistics, prior, h, f):
        n11, n01, n10, n00, visits = self._split(mdp, statistics)
        lh, l1h, lf, l1f = _safe_log(h), _safe_log(1 - h), _safe_log(f), _safe_log(1 - f)
        out = _dot0(n11, lh) + _dot0(n01, l1h) + _dot0(n10, lf) + _dot0(n00, l1f)
        if self.normalized:
            model = AsymmetricFeatureNoise(self.obs_features, h, f, True)
            out = out - visits @ model.log_normalizer(mdp)
        if prior is not None:
            a_h, b_h, a_f, b_f = prior
            out = out + _dot0(a_h - 1, lh) + _dot0(b_h - 1, l1h) + _dot0(a_f - 1, lf) \
                + _dot0(b_f - 1, l1f)
        return out

    def expected_log_likelihood(self, mdp, statistics, prior=None):
        return self._objective(mdp, statistics, prior, self.hit, self.false_alarm)

    def m_step(self, mdp, statistics, prior=None, *, clip=1e-4):
        n11, n01, n10, n00, _ = self._split(mdp, statistics)
        if prior is not None:
            a_h, b_h, a_f, b_f = prior
            n11, n01, n10, n00 = n11 + a_h - 1, n01 + b_h - 1, n10 + a_f - 1, n00 + b_f - 1
        # closed form for the raw kernel (the start for the normalized one)
        h = (n11 / (n11 + n01).clamp_min(1e-300)).where(n11 + n01 > 0, self.hit)
        f = (n10 / (n10 + n00).clamp_min(1e-300)).where(n10 + n00 > 0, self.false_alarm)
        x = torch.cat([h, f]).clamp(clip, 1 - clip)
        if self.normalized:
            M = self.hit.shape[-1]
            x = _logit_solve(lambda v: self._objective(mdp, statistics, prior, v[:M], v[M:]),
                             x, clip)
        return self.with_parameter_vector(x)

    def reliability_summary(self):
        """``(h_j + 1 - f_j) / 2``: the mean probability of perceiving feature ``j``
        correctly, over ``g_j = 1`` and ``g_j = 0`` (Eq. 6's ``p_j`` when ``f = 1 - h``)."""
        return 0.5 * (self.hit + 1.0 - self.false_alarm)

    def describe(self):
        return {**super().describe(), "normalized": self.normalized}

    def __repr__(self):
        h = [round(float(x), 4) for x in self.hit.detach().reshape(-1)[:8]]
        f = [round(float(x), 4) for x in self.false_alarm.detach().reshape(-1)[:8]]
        return f"AsymmetricFeatureNoise(hit={h}, false_alarm={f}, normalized={self.normalized})"


def _dot0(w: torch.Tensor, logx: torch.Tensor) -> torch.Tensor:
    """``sum w log x`` with ``0 * log 0 = 0``."""
    return (w * logx.masked_fill(w == 0, 0.0)).sum()


# ------------------------------------------------------------------ calibrated confidences
#: Scores are clipped to ``[SCORE_EPS, 1 - SCORE_EPS]`` before the Beta densities.
SCORE_EPS = 1e-6


class CalibratedConfidence(LearnableObservation):
    """A family whose confidence scores are evidence through their own calibration:
    ``P(o, c | g) = P(o | g) Beta(c; a_r, b_r)`` if ``o = g`` (the observation is right),
    ``P(o | g) Beta(c; a_w, b_w)`` otherwise.  A missing score (NaN) contributes nothing.
    Scores that carry no information end with the two Betas alike, so they cannot mislead
    the learner (unlike a kernel reading of a score that is not the kernel).

    Parameters: the base family's, then ``(a_r, b_r, a_w, b_w)``.  Statistics: the base
    family's, then per side (right, wrong) the weight ``sum_t w_t``, ``sum_t w_t log c_t``,
    ``sum_t w_t log(1 - c_t)``, with ``w_t = P(g_t = o_t | xi_o)`` (wrong: ``1 - w_t``).
    M-step: the base M-step and a weighted Beta maximum likelihood per side (concave).
    Prior: the base prior and ``strength`` pseudo-steps at the initial Betas' moments.
    """

    family = "calibrated"

    def __init__(self, base: LearnableObservation, right=(1.0, 1.0), wrong=(1.0, 1.0)):
        if not isinstance(base, LearnableObservation):
            raise MDPValidationError("base", "expected a LearnableObservation",
                                     value=type(base).__name__)
        if isinstance(base, CalibratedConfidence):
            raise MDPValidationError("base", "already calibrated")
        parts = [as_tensor(x, "right, wrong").reshape(-1) for x in (right, wrong)]
        ab = torch.cat(parts)  # (differentiable in tensor arguments: NUTS, autograd)
        if ab.shape != (4,) or not bool(((ab.detach() > 0) & torch.isfinite(ab.detach()))
                                        .all()):
            raise MDPValidationError("right, wrong", "expected two pairs of positive Beta "
                                     "parameters", value=ab.tolist())
        self.base, self.beta = base, ab

    def _evidence(self, observed: torch.Tensor, confidence, P: int) -> torch.Tensor:
        c = torch.as_tensor(confidence, dtype=DTYPE)
        have = ~torch.isnan(c)
        c = c.where(have, 0.5).clamp(SCORE_EPS, 1 - SCORE_EPS)
        right = _beta_log_density(c, self.beta[0], self.beta[1]).where(have, 0.0)
        wrong = _beta_log_density(c, self.beta[2], self.beta[3]).where(have, 0.0)
        ev = wrong.unsqueeze(-1).expand(*wrong.shape, P).clone()
        return ev.scatter_(-1, observed.unsqueeze(-1), right.unsqueeze(-1))

    def log_prob(self, mdp, observed, confidence=None):
        out = self.base.log_prob(mdp, observed)
        if confidence is None:
            return out
        o = _check_observed(mdp, observed)
        return out + self._evidence(o, confidence, mdp.num_pairs)

    def sample(self, mdp, ground_truth, seed=None):
        return self.base.sample(mdp, ground_truth, seed)

    @property
    def generative(self):
        return self.base.generative

    def parameters(self):
        return {**self.base.parameters(), "confidence_beta": self.beta}

    def parameter_vector(self):
        return torch.cat([self.base.parameter_vector(), self.beta])

    def with_parameter_vector(self, vector):
        v = torch.as_tensor(vector, dtype=DTYPE)
        return CalibratedConfidence(self.base.with_parameter_vector(v[:-4]), v[-4:-2], v[-2:])

    def statistics_size(self, mdp):
        return self.base.statistics_size(mdp) + 6

    def zero_statistics(self, mdp):
        return _joined(self.base.zero_statistics(mdp), torch.zeros(6, dtype=DTYPE))

    def check_statistics(self, mdp, statistics):
        base, own = _parts(statistics)
        self.base.check_statistics(mdp, base)
        if own.shape != (6,) or not bool(torch.isfinite(own).all()):
            raise MDPValidationError("obs_statistics", "expected 6 finite score moments",
                                     value=tuple(own.shape))

    def statistics(self, mdp, pair_marginals, batch):
        have = batch.has_confidence
        w = pair_marginals.gather(-1, batch.pairs.unsqueeze(-1)).squeeze(-1)[have]
        c = batch.confidence[have].clamp(SCORE_EPS, 1 - SCORE_EPS)
        lc, l1c = torch.log(c), torch.log1p(-c)
        own = [w.sum(), w @ lc, w @ l1c, (1 - w).sum(), (1 - w) @ lc, (1 - w) @ l1c]
        return _joined(self.base.statistics(mdp, pair_marginals, batch),
                       torch.stack(own).to(DTYPE))

    def default_prior(self, mdp, strength):
        a = self.beta.detach()
        moments = []
        for x, y in ((a[0], a[1]), (a[2], a[3])):
            e_lc = torch.digamma(x) - torch.digamma(x + y)
            e_l1c = torch.digamma(y) - torch.digamma(x + y)
            moments += [torch.tensor(float(strength), dtype=DTYPE), strength * e_lc,
                        strength * e_l1c]
        return (self.base.default_prior(mdp, strength), torch.stack(moments))

    def _own(self, statistics, prior):
        s = _parts(statistics)[1]
        return s if prior is None else s + prior[1]

    def expected_log_likelihood(self, mdp, statistics, prior=None):
        base = self.base.expected_log_likelihood(mdp, _parts(statistics)[0],
                                                 None if prior is None else prior[0])
        s = self._own(statistics, prior)
        return base + _beta_objective(s[:3], self.beta[:2]) + _beta_objective(s[3:],
                                                                              self.beta[2:])

    def m_step(self, mdp, statistics, prior=None, *, clip=1e-4):
        base = self.base.m_step(mdp, _parts(statistics)[0],
                                None if prior is None else prior[0], clip=clip)
        s = self._own(statistics, prior)
        right = _beta_fit(s[:3], self.beta[:2])
        wrong = _beta_fit(s[3:], self.beta[2:])
        return CalibratedConfidence(base, right, wrong)

    def reliability_summary(self):
        return self.base.reliability_summary()

    def __repr__(self):
        b = [round(float(x), 3) for x in self.beta]
        return f"CalibratedConfidence({self.base!r}, right=Beta{tuple(b[:2])}, " \
            f"wrong=Beta{tuple(b[2:])})"

    def describe(self):
        return {"class": "calibrated", "base": self.base.describe(),
                "beta": [float(x) for x in self.beta.tolist()]}


@dataclass(frozen=True, eq=False)
class ScoredStatistics:
    """:class:`CalibratedConfidence`'s statistics over a sparse base family: the base's
    (:class:`PairCounts`) and the six score moments ``own`` ``[6]``."""

    base: PairCounts
    own: torch.Tensor

    def __mul__(self, weight):
        return ScoredStatistics(self.base * weight, self.own * weight)

    __rmul__ = __mul__

    def __truediv__(self, divisor):
        return ScoredStatistics(self.base / divisor, self.own / divisor)

    def __add__(self, other):
        if isinstance(other, (int, float)) and other == 0:
            return self
        if not isinstance(other, ScoredStatistics):
            return NotImplemented
        return ScoredStatistics(self.base + other.base, self.own + other.own)

    __radd__ = __add__

    def detach(self):
        return ScoredStatistics(self.base.detach(), self.own.detach())

    def clone(self):
        return ScoredStatistics(self.base.clone(), self.own.clone())

    def to_arrays(self):
        return {**{f"base_{k}": v for k, v in self.base.to_arrays().items()}, "own": self.own}

    @classmethod
    def from_arrays(cls, arrays):
        base = {k[5:]: v for k, v in arrays.items() if k.startswith("base_")}
        return cls(PairCounts.from_arrays(base), torch.as_tensor(arrays["own"], dtype=DTYPE))


def _joined(base, own: torch.Tensor):
    """A flat vector for a fixed-size base, else :class:`ScoredStatistics`."""
    return torch.cat([base, own]) if torch.is_tensor(base) else ScoredStatistics(base, own)


def _parts(statistics):
    """``(base statistics, score moments [6])`` of :class:`CalibratedConfidence`."""
    if isinstance(statistics, ScoredStatistics):
        return statistics.base, statistics.own
    if not torch.is_tensor(statistics) or statistics.dim() != 1 or statistics.numel() < 6:
        raise MDPValidationError("obs_statistics", "expected the calibrated family's "
                                 "statistics", value=type(statistics).__name__)
    return statistics[:-6], statistics[-6:]


def _beta_log_density(c, a, b):
    return ((a - 1) * torch.log(c) + (b - 1) * torch.log1p(-c)
            - (torch.lgamma(a) + torch.lgamma(b) - torch.lgamma(a + b)))


def _beta_objective(s, ab):
    """``sum_t w_t log Beta(c_t; a, b)`` from ``s = (W, sum w log c, sum w log(1 - c))``."""
    a, b = ab[0], ab[1]
    return (a - 1) * s[1] + (b - 1) * s[2] - s[0] * (torch.lgamma(a) + torch.lgamma(b)
                                                     - torch.lgamma(a + b))


def _beta_fit(s, init, max_iter: int = 100):
    """Weighted Beta maximum likelihood (concave in ``(a, b)``), L-BFGS over ``log a,
    log b`` from ``init``; ``init`` where the weight is too small to fit."""
    if float(s[0]) < 1e-8:
        return init.clone()
    z = torch.log(init.detach()).clone().requires_grad_(True)
    opt = torch.optim.LBFGS([z], max_iter=max_iter, tolerance_grad=1e-10,
                            tolerance_change=0.0, line_search_fn="strong_wolfe")
    scale = 1.0 / float(s[0])

    def closure():
        opt.zero_grad()
        loss = -scale * _beta_objective(s, torch.exp(z.clamp(-20, 20)))
        loss.backward()
        return loss

    opt.step(closure)
    out = torch.exp(z.detach().clamp(-20, 20))
    return out if bool(torch.isfinite(out).all()) else init.clone()


# ------------------------------------------------------------------ pair confusion
@dataclass(frozen=True, eq=False, repr=False)
class PairCounts:
    """Sparse expected counts ``n(g, o)`` of (ground truth, observation) cells, the
    statistics of :class:`PairConfusion`: only cells with a count are stored.

    ``keys`` ``[nnz]``: strictly increasing ``g * P + o``; ``values`` ``[nnz]``.  Scaled
    (``w * a``) and added (``a + b``: the union of the supports) like the fixed-size
    statistics, so sessions blend them the same way."""

    keys: torch.Tensor
    values: torch.Tensor
    num_pairs: int

    @classmethod
    def empty(cls, num_pairs: int) -> PairCounts:
        return cls(torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=DTYPE),
                   int(num_pairs))

    @property
    def rows(self) -> torch.Tensor:
        """``g`` of each cell ``[nnz]``."""
        return torch.div(self.keys, self.num_pairs, rounding_mode="floor")

    @property
    def cols(self) -> torch.Tensor:
        """``o`` of each cell ``[nnz]``."""
        return self.keys % self.num_pairs

    def row_totals(self) -> torch.Tensor:
        """``n(g) = sum_o n(g, o)`` ``[P]``."""
        return self.values.new_zeros(self.num_pairs).index_add(0, self.rows, self.values)

    def __mul__(self, weight) -> PairCounts:
        if not isinstance(weight, (int, float)) and not (
                torch.is_tensor(weight) and weight.numel() == 1):
            return NotImplemented
        return PairCounts(self.keys, self.values * weight, self.num_pairs)

    __rmul__ = __mul__

    def __truediv__(self, divisor) -> PairCounts:
        return PairCounts(self.keys, self.values / divisor, self.num_pairs)

    def __add__(self, other) -> PairCounts:
        if isinstance(other, (int, float)) and other == 0:  # sum() starts at 0
            return self
        if not isinstance(other, PairCounts) or other.num_pairs != self.num_pairs:
            return NotImplemented
        keys, inverse = torch.unique(torch.cat([self.keys, other.keys]), return_inverse=True)
        values = torch.cat([self.values, other.values])
        values = values.new_zeros(keys.shape).index_add(0, inverse, values)
        keep = values != 0
        return PairCounts(keys[keep], values[keep], self.num_pairs)

    __radd__ = __add__

    def detach(self) -> PairCounts:
        return PairCounts(self.keys, self.values.detach(), self.num_pairs)

    def clone(self) -> PairCounts:
        return PairCounts(self.keys.clone(), self.values.clone(), self.num_pairs)

    def to_arrays(self) -> dict[str, torch.Tensor]:
        return {"keys": self.keys, "values": self.values,
                "num_pairs": torch.tensor(self.num_pairs)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, torch.Tensor]) -> PairCounts:
        return cls(torch.as_tensor(arrays["keys"]).long().reshape(-1),
                   torch.as_tensor(arrays["values"], dtype=DTYPE).reshape(-1),
                   int(arrays["num_pairs"]))

    def __repr__(self) -> str:
        return f"PairCounts(P={self.num_pairs}, cells={int(self.keys.numel())}, " \
            f"total={float(self.values.sum()):.4g})"

    def check(self, mdp: TabularMDP, name: str = "obs_statistics") -> None:
        """Raise :class:`MDPValidationError` unless these are counts of ``mdp``'s pairs."""
        P = mdp.num_pairs
        if self.num_pairs != P:
            raise MDPValidationError(f"{name}.num_pairs", f"expected {P}", value=self.num_pairs)
        k, v = self.keys, self.values
        if k.dim() != 1 or v.shape != k.shape or k.dtype != torch.long:
            raise MDPValidationError(name, "expected 1-D int64 keys and values of one length",
                                     value=(tuple(k.shape), tuple(v.shape)))
        if k.numel() and (int(k.min()) < 0 or int(k.max()) >= P * P
                          or bool((k[1:] <= k[:-1]).any())):
            raise MDPValidationError(f"{name}.keys", f"must be strictly increasing in "
                                     f"[0, {P * P})")
        bad = ~torch.isfinite(v) | (v < 0)
        if bad.any():
            i = int(bad.nonzero()[0, 0])
            raise MDPValidationError(f"{name}.values", "must be finite and non-negative", i,
                                     float(v[i]))


class PairConfusion(LearnableObservation):
    """``P(o | g) = lambda_g b_g(o) + c_g(o)`` over the valid pairs: a fixed, normalized
    base model's row ``b_g`` (:class:`Eq6` or :class:`AsymmetricFeatureNoise`) plus sparse
    learned corrections ``c_g(o) >= 0`` (``lambda_g + sum_o c_g(o) = 1``), stored only on
    the cells ``(g, o)`` that had expected counts.

    Prior: ``Dirichlet(1 + alpha b_g)`` on each row (centred on the base row, ``alpha``
    pseudo-counts).  Statistics: :class:`PairCounts` ``n(g, o)``.  M-step in closed form,
    the Dirichlet posterior mean blended with the base: ``P(o | g) = (alpha b_g(o) +
    n(g, o)) / (alpha + n(g))``, i.e. ``lambda_g = alpha / (alpha + n(g))`` (at least
    ``clip``, so no observation the base allows becomes impossible).  ``log_prob`` costs
    the base's ``O(P M)`` plus ``O(P + nnz)`` per distinct observed pair; nothing is
    ``P x P``.

    Args:
        base: a generative :class:`LearnableObservation` (its parameters stay fixed).
        row_weight: ``lambda`` ``[P]`` in ``(0, 1]`` (``None``: 1, the base itself).
        cells: the corrections ``c`` as :class:`PairCounts` (``None``: none).
        min_count: a batch's cells with a smaller expected count are not stored (the
            posterior's far tail; it moves ``P(o | g)`` by at most ``min_count / (alpha +
            n(g))``), so the statistics grow with the posterior's support, not ``P`` per
            observed pair.
    """

    family = "confusion"

    def __init__(self, base: LearnableObservation, row_weight=None,
                 cells: PairCounts | None = None, min_count: float = 1e-10):
        if not isinstance(base, LearnableObservation) or isinstance(
                base, (PairConfusion, CalibratedConfidence)):
            raise MDPValidationError("base", "expected an Eq6 or AsymmetricFeatureNoise "
                                     "(a LearnableObservation of o given g)",
                                     value=type(base).__name__)
        if not base.generative:
            raise MDPValidationError("base", "the Dirichlet prior is centred on the base "
                                     "row: it must be normalized (normalized=True)")
        self.base = base
        self.row_weight = None if row_weight is None else as_tensor(row_weight, "row_weight")
        if self.row_weight is not None:
            lam = self.row_weight.detach()
            if lam.dim() != 1 or not bool(((lam > 0) & (lam <= 1)).all()):
                raise MDPValidationError("row_weight", "expected [P] in (0, 1]",
                                         value=tuple(lam.shape))
            cells = PairCounts.empty(lam.shape[0]) if cells is None else cells
        elif cells is not None and cells.keys.numel():
            raise MDPValidationError("cells", "corrections need row_weight")
        self.cells = cells
        self.min_count = float(min_count)
        if not self.min_count >= 0:
            raise MDPValidationError("min_count", "must be non-negative", value=min_count)
        self._cols: tuple | None = None

    # ---------------------------------------------------------------- likelihood
    def _check(self, mdp: TabularMDP) -> None:
        if self.row_weight is not None and self.row_weight.shape[0] != mdp.num_pairs:
            raise MDPValidationError("row_weight", f"expected [{mdp.num_pairs}]",
                                     value=tuple(self.row_weight.shape))

    def _columns(self):
        """The corrections grouped by observation (CSC): ``col_ptr [P + 1]``, their rows
        ``g`` and ``log c``; built once."""
        if self._cols is None:
            c = self.cells
            o, g = c.cols, c.rows
            order = torch.argsort(o * c.num_pairs + g)
            ptr = torch.cat([o.new_zeros(1), torch.bincount(o, minlength=c.num_pairs)
                             .cumsum(0)])
            self._cols = (ptr, g[order], _safe_log(c.values[order]))
        return self._cols

    def _rows(self, mdp: TabularMDP, uniq: torch.Tensor) -> torch.Tensor:
        """``log P(o | g)`` ``[U, P]`` for distinct observed pairs ``uniq`` ``[U]``."""
        out = self.base.log_prob(mdp, uniq)
        if self.row_weight is None:
            return out
        out = out + torch.log(self.row_weight)
        ptr, g, logc = self._columns()
        count = ptr[uniq + 1] - ptr[uniq]
        row = torch.repeat_interleave(torch.arange(uniq.numel()), count)
        first = torch.repeat_interleave(ptr[uniq] - (count.cumsum(0) - count), count)
        cell = first + torch.arange(int(count.sum()))
        col = g[cell]
        return out.index_put((row, col), torch.logaddexp(out[row, col], logc[cell]))

    def log_prob(self, mdp, observed, confidence=None):
        self._check(mdp)
        uniq, inverse = torch.unique(_check_observed(mdp, observed), return_inverse=True)
        rows = self._rows(mdp, uniq)
        return rows[inverse.reshape(-1)].reshape(*inverse.shape, mdp.num_pairs)

    def sample(self, mdp, ground_truth, seed=None):
        from ..seeding import as_generator

        self._check(mdp)
        g = _check_observed(mdp, ground_truth).reshape(-1)
        gen = as_generator(seed)
        u = torch.rand(g.numel(), generator=gen, dtype=DTYPE)
        o = self.base.sample(mdp, g, gen)
        if self.row_weight is None or not self.cells.keys.numel():
            return o
        c = self.cells  # a correction where u >= lambda_g: the cell of row g by inverse CDF
        cum = c.values.cumsum(0)
        before = torch.cat([cum.new_zeros(1), cum])[torch.searchsorted(
            c.keys, g * c.num_pairs)]
        lam = self.row_weight.detach()[g]
        target = before + (u - lam).clamp_min(0.0)
        pick = torch.searchsorted(cum, target, right=True).clamp_max(cum.numel() - 1)
        corrected = (u >= lam) & (c.rows[pick] == g)
        return torch.where(corrected, c.cols[pick], o)

    @property
    def generative(self):
        return True

    # ---------------------------------------------------------------- parameters
    def parameters(self):
        out = dict(self.base.parameters())
        if self.row_weight is not None:
            out.update(row_weight=self.row_weight, cell_keys=self.cells.keys,
                       cell_values=self.cells.values)
        return out

    def parameter_vector(self):
        """The base's parameters, ``P``, then ``lambda`` ``[P]``, the cells' keys and their
        values (the length follows the support; ``P = 0``: the base alone)."""
        base = self.base.parameter_vector()
        if self.row_weight is None:
            return torch.cat([base, base.new_zeros(1)])
        c = self.cells
        return torch.cat([base, base.new_tensor([float(c.num_pairs)]), self.row_weight,
                          c.keys.to(DTYPE), c.values])

    def with_parameter_vector(self, vector):
        v = torch.as_tensor(vector, dtype=DTYPE)
        K = self.base.parameter_vector().numel()
        base, P = self.base.with_parameter_vector(v[:K]), int(v[K])
        if P == 0:
            return PairConfusion(base, min_count=self.min_count)
        rest = v[K + 1 + P:]
        nnz = rest.numel() // 2
        return PairConfusion(base, v[K + 1:K + 1 + P],
                             PairCounts(rest[:nnz].round().long(), rest[nnz:], P),
                             self.min_count)

    def reliability_summary(self):
        return None

    # ---------------------------------------------------------------- EM
    def statistics_size(self, mdp):
        """At most ``P^2`` cells (the statistics are sparse: :class:`PairCounts`)."""
        return mdp.num_pairs ** 2

    def zero_statistics(self, mdp):
        return PairCounts.empty(mdp.num_pairs)

    def check_statistics(self, mdp, statistics):
        if not isinstance(statistics, PairCounts):
            raise MDPValidationError("obs_statistics", "expected PairCounts",
                                     value=type(statistics).__name__)
        statistics.check(mdp)

    def statistics(self, mdp, pair_marginals, batch):
        """``n(g, o) = sum_t [o_t = o] P(g_t = g | xi_o)`` on the real steps, summed per
        distinct observed pair first (``O(N T P + U P)``); cells under ``min_count``
        dropped."""
        P = mdp.num_pairs
        mask = batch.mask
        uniq, inverse = torch.unique(batch.pairs[mask], return_inverse=True)
        acc = pair_marginals.new_zeros(uniq.numel(), P).index_add_(
            0, inverse, pair_marginals[mask])
        u, g = (acc > self.min_count).nonzero(as_tuple=True)
        keys = g * P + uniq[u]
        order = torch.argsort(keys)
        return PairCounts(keys[order], acc[u, g][order], P)

    def default_prior(self, mdp, strength):
        """``alpha = strength`` pseudo-counts per row, spread as the base row."""
        return torch.tensor(float(strength), dtype=DTYPE)

    def _at(self, mdp, counts: PairCounts, model) -> tuple[torch.Tensor, torch.Tensor]:
        """``log P(o | g)`` of ``model`` and ``log b_g(o)`` at the cells of ``counts``."""
        uniq, inverse = torch.unique(counts.cols, return_inverse=True)
        g = counts.rows
        return (model._rows(mdp, uniq)[inverse, g],
                self.base.log_prob(mdp, uniq)[inverse, g])

    def expected_log_likelihood(self, mdp, statistics, prior=None):
        """``sum n(g, o) log P(o | g) + alpha sum_g sum_o b_g(o) log(P(o | g) / b_g(o))``
        (the log Dirichlet prior up to a constant: ``-alpha sum_g KL(b_g || P(. | g))``),
        in ``O(P + nnz)`` besides the rows of the distinct observations."""
        self._check(mdp)
        log_p, _ = self._at(mdp, statistics, self)
        out = _dot0(statistics.values, log_p)
        if prior is None or self.row_weight is None:
            return out
        lam = self.row_weight
        c = self.cells
        log_theta, log_b = self._at(mdp, c, self)
        b = torch.exp(log_b)
        gain = torch.where(b > 0, b * (log_theta - log_b - torch.log(lam[c.rows])), 0.0)
        return out + prior * (torch.log(lam).sum() + gain.sum())

    def m_step(self, mdp, statistics, prior=None, *, clip=1e-4):
        self._check(mdp)
        a = 0.0 if prior is None else float(prior)
        n = statistics.row_totals()
        lam = torch.where(a + n > 0, a / (a + n).clamp_min(1e-300), 1.0).clamp(clip, 1.0)
        share = torch.where(n > 0, (1.0 - lam) / n.clamp_min(1e-300), 0.0)
        cells = PairCounts(statistics.keys, statistics.values * share[statistics.rows],
                           mdp.num_pairs)
        return PairConfusion(self.base, lam, cells, self.min_count)

    def describe(self):
        return {"class": "confusion", "base": self.base.describe(),
                "min_count": self.min_count}

    def __repr__(self):
        nnz = 0 if self.cells is None else int(self.cells.keys.numel())
        return f"PairConfusion({self.base!r}, cells={nnz})"


#: ``obs_model=`` names of the learners -> family class.
FAMILIES: dict[str, type[LearnableObservation]] = {
    "eq6": Eq6, "asymmetric": AsymmetricFeatureNoise, "confusion": PairConfusion}


def family_from_name(name: str, mdp: TabularMDP, init: torch.Tensor,
                     normalized: bool, normalizer: str = "exact") -> LearnableObservation:
    """The named family at its initial parameters (``init`` the initial ``P*`` ``[M]``:
    Eq. 6's reliability, or the asymmetric hit rate with false alarm ``1 - init``; the
    pair confusion family starts at its Eq. 6 base)."""
    psi = pair_obs_features(mdp)
    if name == "eq6":
        return Eq6(psi, init, normalized, normalizer)
    if name == "asymmetric":
        return AsymmetricFeatureNoise(psi, init, 1.0 - init, normalized)
    if name == "confusion":
        if not normalized:
            raise MDPValidationError("normalized", "the pair confusion family needs a "
                                     "normalized base row", value=normalized)
        return PairConfusion(Eq6(psi, init, True, normalizer))
    raise MDPValidationError("obs_model", f"unknown family; choose from {sorted(FAMILIES)}",
                             value=name)
