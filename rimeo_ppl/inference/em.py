"""EM for the marginal likelihood ``log P(xi_o | theta, P*)`` of the Pyro program.

The program's ground truth is summed out exactly (``rimeo_marginal_model``); EM climbs
that likelihood with fixed-size sufficient statistics:

* :func:`e_step`: under ``(theta, P*)``, the exact forward-backward gives
  :class:`EMStatistics` -- expected time-indexed counts ``E[n_t(s, a)]`` ``[H, S, A]``,
  expected feature agreements and disagreements ``[M]``, and (with confidences as
  evidence) the confidence moments ``Q [2M, 2M]``, ``b [2M]``.
* M-step of ``theta``: MLIRL on the expected counts
  (:func:`rimeo_ppl.irl.mlirl_fit`).
* M-step of ``P*``: :func:`reliability_m_step`, the maximizer of
  :func:`expected_reliability_log_likelihood` (exact for the normalized Eq. 6 model: its
  normalizer ``Z(g)`` enters through the expected visits of each pair).

Statistics are per trajectory (averages), so that sessions of different sizes blend by
:meth:`EMStatistics.blend`.  ``docs/DESIGN.md`` (issue 10) has the derivation.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ..data import ObservedBatch
from ..mdp import TabularMDP
from ..models import observation as _obs
from ..models.observation import (
    _distinct_vectors,
    kernel_log_rows,
    log_normalizer,
    normalizer_plan,
)
from ..models.pair_hmm import PairHMM
from .counts import confidence_moments, expected_agreement_counts
from .posterior import posterior_statistics
from .statistic import check_array

__all__ = ["EMStatistics", "confidence_scale_m_step", "e_step", "e_step_and_map_pairs",
           "expected_counts",
           "expected_reliability_log_likelihood", "reliability_m_step"]


@dataclass(frozen=True, eq=False)
class EMStatistics:
    """Expected sufficient statistics per trajectory.

    Attributes:
        counts: ``[H, S, A]`` ``E[n_t(s, a)]`` (``[1, S, A]``: pooled over time).
        agree, disagree: ``[M]`` expected Eq. 6 agreements / disagreements.
        conf_quadratic, conf_linear: ``[2M, 2M]`` and ``[2M]`` confidence moments
            (:func:`~rimeo_ppl.inference.counts.confidence_moments`; zeros without them).
        conf_square, conf_steps: ``[]`` ``sum_t (log c_t)^2`` and the number of scored
            steps (data statistics, for the M-step of the confidence scale).
        log_likelihood: ``[]`` mean ``log P(xi_o (, c) | theta, P*)`` of the E-step's batch.
    """

    counts: torch.Tensor
    agree: torch.Tensor
    disagree: torch.Tensor
    conf_quadratic: torch.Tensor
    conf_linear: torch.Tensor
    conf_square: torch.Tensor
    conf_steps: torch.Tensor
    log_likelihood: torch.Tensor

    def blend(self, new: EMStatistics, weight: float) -> EMStatistics:
        """``(1 - weight) * self + weight * new``, field by field (the online-EM update;
        ``weight = N_i / N_{1:i}`` is the exact average over all trajectories)."""
        return EMStatistics(*[(1.0 - weight) * getattr(self, f.name)
                              + weight * getattr(new, f.name) for f in fields(self)])

    def check(self, mdp: TabularMDP, prefix: str = "") -> None:
        """Raise :class:`~rimeo_ppl.errors.LearnerStateError` unless it fits ``mdp`` (any
        number of count rows: the learner knows how many)."""
        M, S, A = mdp.num_obs_features, mdp.num_states, mdp.num_actions
        shapes = {"counts": (self.counts.shape[0] if self.counts.dim() else -1, S, A),
                  "agree": (M,), "disagree": (M,), "conf_quadratic": (2 * M, 2 * M),
                  "conf_linear": (2 * M,), "conf_square": (), "conf_steps": ()}
        for name, shape in shapes.items():
            rule = "finite" if name in ("conf_quadratic", "conf_linear") else "nonneg"
            check_array(prefix + name, getattr(self, name), shape, rule)

    def to_arrays(self) -> dict[str, torch.Tensor]:
        """The stored fields by name (not the E-step's ``log_likelihood``)."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name != "log_likelihood"}

    @classmethod
    def from_arrays(cls, arrays: dict[str, torch.Tensor]) -> EMStatistics:
        """The inverse of :meth:`to_arrays` (``log_likelihood`` 0)."""
        return cls(**arrays, log_likelihood=torch.zeros((), dtype=arrays["agree"].dtype))

    def pair_visits(self, pairs: torch.Tensor) -> torch.Tensor:
        """``[P]`` expected visits of each valid pair over all steps, ``sum_t E[n_t(g)]``."""
        return self.counts.sum(0)[pairs[:, 0], pairs[:, 1]]


def e_step(hmm: PairHMM, batch: ObservedBatch, psi: torch.Tensor, num_steps: int, *,
           confidences: bool) -> EMStatistics:
    """The E-step on one batch under ``hmm`` (its policy and observation model), in chunks
    of trajectories; ``num_steps`` rows of counts (1: pooled over time).  Cost: one
    forward-backward, ``O(N T (nnz(T) + P M))``, plus ``O(steps P M^2)`` for the
    confidence moments."""
    return _e_step(hmm, batch, psi, num_steps, confidences, map_pairs=False)[0]


def e_step_and_map_pairs(hmm: PairHMM, batch: ObservedBatch, psi: torch.Tensor,
                         num_steps: int, *, confidences: bool
                         ) -> tuple[EMStatistics, torch.Tensor]:
    """:func:`e_step` and the per-step MAP pairs ``g-hat`` ``[N, T]`` of the same
    forward-backward (what Eq. 8's constraints need)."""
    return _e_step(hmm, batch, psi, num_steps, confidences, map_pairs=True)


def expected_counts(post, num_steps: int) -> torch.Tensor:
    """``E[n_t(s, a)]`` ``[num_steps, S, A]`` of a posterior (1 row: pooled over time)."""
    counts = post.expected_counts(None if num_steps == 1 else num_steps)
    return counts.sum(0, keepdim=True) if num_steps == 1 else counts


def _e_step(hmm, batch, psi, num_steps, confidences, *, map_pairs):
    mdp = hmm.mdp
    S, A, M = mdp.num_states, mdp.num_actions, psi.shape[1]
    dtype = psi.dtype

    def statistics(post):
        counts = expected_counts(post, num_steps)
        agreement = expected_agreement_counts(post.pair_marginals, post.batch, psi)
        if confidences:
            Q, b = confidence_moments(post.pair_marginals, post.batch, psi)
        else:
            Q, b = torch.zeros(2 * M, 2 * M, dtype=dtype), torch.zeros(2 * M, dtype=dtype)
        return torch.cat([counts.reshape(-1), agreement.agree, agreement.disagree,
                          Q.reshape(-1), b])[None]

    wanted = {"em": statistics}
    if map_pairs:
        wanted["g"] = lambda post: post.map_pairs()
    out = posterior_statistics(hmm, batch, wanted)
    flat = out["em"].sum(0) / batch.num_trajectories
    sizes = [num_steps * S * A, M, M, 4 * M * M, 2 * M]
    counts, agree, disagree, Q, b = flat.split(sizes)
    scored = batch.has_confidence
    logc = batch.confidence[scored].log()
    n = batch.num_trajectories
    stats = EMStatistics(counts.reshape(num_steps, S, A), agree, disagree,
                         Q.reshape(2 * M, 2 * M), b, (logc @ logc) / n,
                         torch.tensor(float(logc.numel()) / n, dtype=dtype),
                         out["log_likelihood"].mean())
    return stats, out.get("g")


def confidence_scale_m_step(stats: EMStatistics, reliability: torch.Tensor, *,
                            floor: float) -> float | None:
    """The maximum-likelihood scale ``s`` of the confidence evidence, ``s^2 =
    E[sum_t (log c_t - log k(o_t, g_t))^2] / #scored = (u^T Q u - 2 b^T u + sum_t (log
    c_t)^2) / #scored`` with ``u = (log p, log(1 - p))``, at least ``floor``; ``None``
    without scored steps."""
    if float(stats.conf_steps) <= 0:
        return None
    u = torch.cat([torch.log(reliability), torch.log1p(-reliability)])
    sq = u @ stats.conf_quadratic @ u - 2 * stats.conf_linear @ u + stats.conf_square
    return max(float(floor), float((sq / stats.conf_steps).clamp_min(0.0).sqrt()))


def expected_reliability_log_likelihood(stats: EMStatistics, psi: torch.Tensor,
                                        pairs: torch.Tensor, reliability: torch.Tensor, *,
                                        num_trajectories: float, normalized: bool,
                                        confidence_scale: float | None,
                                        prior: tuple[torch.Tensor, torch.Tensor] | None = None,
                                        approx: bool = False) -> torch.Tensor:
    """The part of the expected complete-data log-likelihood of ``num_trajectories``
    trajectories (``stats`` per trajectory) that depends on ``P*``, ``num_trajectories``
    times

    ``sum_j agree_j log p_j + disagree_j log(1 - p_j)`` (the Eq. 6 kernel)
    ``- sum_g E[visits(g)] log Z(g; p)`` (normalized model only)
    ``- (u^T Q u - 2 b^T u) / (2 s^2)`` with ``u = (log p, log(1 - p))`` (confidences),
    plus ``sum_j (alpha_j - 1) log p_j + (beta_j - 1) log(1 - p_j)`` (a Beta prior,
    ``alpha, beta`` ``[M]``).
    Differentiable in ``reliability`` (in ``(0, 1)``)."""
    lp, lq = torch.log(reliability), torch.log1p(-reliability)
    out = stats.agree @ lp + stats.disagree @ lq
    if normalized:
        out = out - normalizer_term(psi, stats.pair_visits(pairs), reliability, approx=approx)
    if confidence_scale is not None:
        u = torch.cat([lp, lq])
        out = out - (u @ stats.conf_quadratic @ u - 2 * stats.conf_linear @ u) / (
            2 * confidence_scale**2)
    out = num_trajectories * out
    if prior is not None:
        a, b = prior
        out = out + (a - 1.0) @ lp + (b - 1.0) @ lq
    return out


#: :func:`normalizer_term` sums directly over at most this many (visited, distinct) vector
#: pairs where the normalizer's plan fits; beyond, autograd through
#: :func:`~rimeo_ppl.models.observation.log_normalizer`.
DIRECT_CELLS = 2**26
#: Measured seconds per (visited, distinct) pair of the closed form, value and gradient.
CLOSED_FORM_UNIT = 6e-8


def normalizer_term(psi: torch.Tensor, visits: torch.Tensor,
                    reliability: torch.Tensor, *, approx: bool = False) -> torch.Tensor:
    """``sum_g visits(g) log Z(g; p)``, differentiable in ``p`` ``[M]`` (``approx``: the
    normalizer's bounded approximation allowed where no exact method fits).

    Directly over the distinct feature vectors ``u`` that are visited, against all ``U``:
    ``O(U_visited U M)``, when that costs less than the normalizer's own plan with
    autograd (:func:`~rimeo_ppl.models.observation.normalizer_plan`: the same cost and
    memory model), or when that plan does not fit; else autograd through
    :func:`~rimeo_ppl.models.observation.log_normalizer`.  With the
    gradient in closed form, ``d/dp_j = Abar_j / p_j -
    (W - Abar_j) / (1 - p_j)``, ``Abar_j = sum_u w(u) E_{o ~ P(. | u)}[a_j(o, u)]`` the
    expected agreements the model itself implies and ``W = sum_u w(u)``."""
    uniq, inverse, counts = _distinct_vectors(psi)
    w = visits.new_zeros(uniq.shape[0]).index_add_(0, inverse, visits.detach())
    rows = (w > 0).nonzero().squeeze(-1)
    U, M = uniq.shape
    cells = rows.numel() * U
    # the direct sum only where it is cheaper than the normalizer's plan (the same cost
    # and memory model): never O(P^2) on identity-coded features
    closed = cells * CLOSED_FORM_UNIT
    plan = normalizer_plan(psi, reliability, grad=True)
    if visits.requires_grad or closed > _obs.NORMALIZER_SECONDS or (
            plan.fits and (cells > DIRECT_CELLS or plan.seconds < closed)):
        return visits @ log_normalizer(psi, reliability, approx=approx)
    return _NormalizerTerm.apply(reliability, uniq, torch.log(counts.to(psi.dtype)),
                                 rows, w[rows])


class _NormalizerTerm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, p, uniq, log_c, rows, w):
        total, value = w.sum(), p.new_zeros(())
        agree = p.new_zeros(p.shape[-1])
        block = max(1, (1 << 22) // max(1, uniq.shape[0]))
        for start in range(0, rows.numel(), block):
            x, wr = uniq[rows[start:start + block]], w[start:start + block]
            logk = kernel_log_rows(uniq, x, p) + log_c  # [r, U]: log c(u') k(u', u)
            logz = torch.logsumexp(logk, -1)
            value = value + wr @ logz
            R = torch.exp(logk - logz[:, None]) * wr[:, None]  # w(u) P(u' | u)
            # sum over (u, u') of R a_j with a_j = 1 - x_j - y_j + 2 x_j y_j
            agree = agree + (wr.sum() - R.sum(1) @ x - R.sum(0) @ uniq
                             + 2.0 * (x * (R @ uniq)).sum(0))
        ctx.save_for_backward(p, agree, total)
        return value

    @staticmethod
    def backward(ctx, grad):
        p, agree, total = ctx.saved_tensors
        return grad * (agree / p - (total - agree) / (1.0 - p)), None, None, None, None


def reliability_m_step(stats: EMStatistics, psi: torch.Tensor, pairs: torch.Tensor,
                       init: torch.Tensor, *, num_trajectories: float, normalized: bool,
                       confidence_scale: float | None,
                       prior: tuple[torch.Tensor, torch.Tensor] | None,
                       clip: float, max_iter: int = 15, tol: float = 1e-6,
                       approx: bool = False) -> torch.Tensor:
    """``argmax_p`` of :func:`expected_reliability_log_likelihood` over ``p`` in
    ``[clip, 1 - clip]^M`` (L-BFGS over ``z``, ``p = clip + (1 - 2 clip) sigmoid(z)``),
    warm-started from ``init``."""
    width = 1.0 - 2.0 * clip
    # a start at the bound would have no gradient (dp/dz ~ 0): start inside by 1e-3
    start = ((init.detach() - clip) / width).clamp(1e-3, 1 - 1e-3)
    z = torch.logit(start).clone().requires_grad_(True)
    opt = torch.optim.LBFGS([z], max_iter=max_iter, tolerance_grad=tol,
                            tolerance_change=0.0, history_size=20,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        p = clip + width * torch.sigmoid(z)
        loss = -expected_reliability_log_likelihood(
            stats, psi, pairs, p, num_trajectories=num_trajectories, normalized=normalized,
            confidence_scale=confidence_scale, prior=prior, approx=approx)
        loss.backward()
        return loss

    opt.step(closure)
    return (clip + width * torch.sigmoid(z.detach())).clamp(clip, 1.0 - clip)
