"""Exact inference on the pair-HMM: one scaled forward-backward, and FFBS sampling.

Observed trajectories ``xi_o`` and the pair-HMM of ``(mdp, policy, obs_model)``
(:mod:`rimeo_ppl.models.pair_hmm`) define the posterior over the ground truth
``P(xi_g | xi_o; theta) = eta P(xi_o | xi_g) P(xi_g; theta)`` (Eqs. 3, 4).  Small pure
functions, each returning a named result:

* :func:`forward_filter` -- ``alpha_t(p) = P(g_t = p, o_{0:t})`` and the exact marginal
  log-likelihood ``log P(xi_o)``;
* :func:`backward_smoother` -- ``beta_t(p) = P(o_{t+1:} | g_t = p)`` and the smoothing
  marginals ``P(g_t = p | xi_o)``;
* :func:`ffbs_sample` -- exact joint draws ``xi_g ~ P(xi_g | xi_o)``.

**Cost.**  A step is one sparse product with ``T`` restricted to the valid pairs
(``nnz(T)`` per trajectory) and pointwise factors over the ``P`` pairs (policy, emission):
``O(T N (nnz(T) + P))`` for ``N`` trajectories of ``T`` steps, plus the emissions
(``O(T N P M)`` for Eq. 6).  Memory: ``[T, P, N]`` per message.

**Numerics: one scaled recursion.**  Messages are kept as logs normalized to a maximum of
0 at every step, with the scale accumulated separately (``log alpha_t = log_alpha[t] +
log_scale[t]``).  The sparse product runs on ``exp(log_alpha[t])`` (entries in [0, 1],
maximum 1), and the pointwise factors are added in log space before the next
normalization, so neither large rewards (tiny policy factors) nor many disagreeing
features (tiny emissions) underflow.  The one approximation is the usual one of scaled
recursions: a path whose probability at some step is below ``1e-308`` times that of the
most probable pair at that step contributes 0.  Impossible paths are exact zeros (``-inf``
logs), no NaN is produced, and an observation sequence impossible under every ground truth
raises a :class:`~rimeo_ppl.data.DataValidationError` naming the trajectory and the step.
Everything stays on the device of the pair-HMM's tensors.

Layout: messages are ``[T, P, N]`` (one column per trajectory: the layout of the sparse
products); marginals are returned as ``[N, T, P]`` views.  Padded steps carry zero
marginals; messages are frozen after a trajectory's last step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..data import DataValidationError, ObservedBatch, Trajectory
from ..models.pair_hmm import PairHMM, _safe_log, emission_log_probs
from ..seeding import Seed, as_generator

__all__ = [
    "FilterResult",
    "GroundTruthSamples",
    "SmootherResult",
    "backward_smoother",
    "ffbs_sample",
    "forward_filter",
]


@dataclass(frozen=True, eq=False)
class FilterResult:
    """Forward filtering of a batch.

    Attributes:
        log_alpha: ``[T, P, N]`` ``log alpha_t`` minus ``log_scale[t]`` (maximum 0 over the
            pairs at each real step; frozen after the last).
        log_scale: ``[T, N]``.
        log_likelihood: ``[N]`` the exact ``log P(xi_o)`` (Eq. 3 summed over ``xi_g``).
        log_emission: ``[T, P, N]`` the emissions used (0 on padded steps).
    """

    log_alpha: torch.Tensor
    log_scale: torch.Tensor
    log_likelihood: torch.Tensor
    log_emission: torch.Tensor

    @property
    def filtered(self) -> torch.Tensor:
        """``[N, T, P]`` ``P(g_t = p | o_{0:t})``."""
        return torch.softmax(self.log_alpha, 1).permute(2, 0, 1)


@dataclass(frozen=True, eq=False)
class SmootherResult:
    """Backward messages and smoothing marginals.

    Attributes:
        log_beta: ``[T, P, N]`` ``log beta_t`` up to a per-step constant (0 after the end).
        pair_marginals: ``[N, T, P]`` ``P(g_t = p | xi_o)`` (0 on padded steps and for an
            impossible trajectory).
    """

    log_beta: torch.Tensor
    pair_marginals: torch.Tensor


@dataclass(frozen=True, eq=False)
class GroundTruthSamples:
    """Draws of the ground truth, ``D`` of them for ``N`` trajectories.

    Attributes:
        pairs: ``[D, N, T]`` valid-pair indices (``-1`` on padded steps).
        states, actions: ``[D, N, T]`` (``-1`` on padded steps).
        lengths: ``[N]``.
    """

    pairs: torch.Tensor
    states: torch.Tensor
    actions: torch.Tensor
    lengths: torch.Tensor

    @classmethod
    def from_pairs(cls, pairs: torch.Tensor, valid_pairs: torch.Tensor, lengths: torch.Tensor
                   ) -> GroundTruthSamples:
        T = pairs.shape[-1]
        real = torch.arange(T, device=pairs.device) < lengths[:, None]
        pairs = pairs.masked_fill(~real, -1)
        sa = valid_pairs[pairs.clamp_min(0)]
        states = sa[..., 0].masked_fill(~real, -1)
        actions = sa[..., 1].masked_fill(~real, -1)
        return cls(pairs, states, actions, lengths)

    @property
    def num_samples(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def mask(self) -> torch.Tensor:
        return self.pairs[0] >= 0

    def trajectories(self, sample: int | None = None):
        """``sample=d``: the ``N`` ground-truth :class:`~rimeo_ppl.data.Trajectory` of draw
        ``d``; ``None``: a list of such lists, one per draw."""
        draws = range(self.num_samples) if sample is None else [sample]
        out = [[Trajectory(self.states[d, n, :L], self.actions[d, n, :L])
                for n, L in enumerate(self.lengths.tolist())] for d in draws]
        return out if sample is None else out[0]


def _log_for(hmm: PairHMM, E: torch.Tensor):
    """``torch.log``, or the NaN-free-gradient log when autograd sees the recursion."""
    grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (E, hmm.log_initial, hmm.log_policy))
    return _safe_log if grad else torch.log


def _finite(x: torch.Tensor) -> torch.Tensor:
    return torch.where(torch.isfinite(x), x, torch.zeros_like(x))


def forward_filter(hmm: PairHMM, batch: ObservedBatch, *, strict: bool = True,
                   log_emission: torch.Tensor | None = None) -> FilterResult:
    """Forward filtering and the exact marginal likelihood (Eq. 3).

    ``alpha_0(p) = P(g_0 = p) P(o_0 | p)``, ``alpha_{t+1}(q) = P(o_{t+1} | q)
    pi_{t+1}(q) sum_p alpha_t(p) T(s_q | p)``, ``log P(xi_o) = log sum_p alpha_{L-1}(p)``.
    ``strict``: raise for an observation sequence impossible under every ground truth
    (else its log-likelihood is ``-inf``).  ``log_emission`` ``[T, P, N]``: precomputed
    emissions (default :func:`~rimeo_ppl.models.pair_hmm.emission_log_probs`).
    """
    E = emission_log_probs(hmm, batch) if log_emission is None else log_emission
    mask = batch.mask.t()  # [T, N]
    T = mask.shape[0]
    ops = hmm.transitions
    log = _log_for(hmm, E)
    full = mask.all(1).tolist()  # steps where no trajectory has ended
    la = hmm.log_initial.unsqueeze(-1) + E[0]
    m = la.amax(0)
    la, scale = la - _finite(m), m
    alphas, scales, maxima = [la], [scale], [m]
    for t in range(1, T):
        lu = log(ops.push(la.exp())) + hmm.log_policy_at(t).unsqueeze(-1) + E[t]
        m = lu.amax(0)
        if full[t]:
            la, scale = lu - _finite(m), scale + m
        else:  # messages are frozen after a trajectory's last step
            la = torch.where(mask[t], lu - _finite(m), la)
            scale = torch.where(mask[t], scale + m, scale)
        alphas.append(la)
        scales.append(scale)
        maxima.append(m)
    log_alpha = torch.stack(alphas)
    log_scale = torch.stack(scales)
    loglik = log_scale[-1] + torch.logsumexp(log_alpha[-1], 0)
    if strict:
        dead = torch.isneginf(torch.stack(maxima)) & mask
        if dead.any():
            t, n = (int(i) for i in dead.nonzero()[0])
            raise _impossible_error(hmm, batch, n, int(dead[:, n].to(torch.int8).argmax()))
    return FilterResult(log_alpha, log_scale, loglik, E)


def _impossible_error(hmm: PairHMM, batch: ObservedBatch, n: int, t: int):
    o = int(batch.pairs[n, t])
    s, a = (int(x) for x in hmm.pairs[o])
    return DataValidationError(
        f"trajectories[{n + batch.offset}]", "observation sequence is impossible under every "
        "ground truth (log-likelihood -inf): the forward filter's mass vanishes at this step; "
        "check the observation model's zero probabilities, the dynamics and the policy", t,
        {"observed_pair": o, "state": s, "action": a})


def backward_smoother(hmm: PairHMM, batch: ObservedBatch, filtering: FilterResult
                      ) -> SmootherResult:
    """Backward messages and smoothing marginals ``P(g_t = p | xi_o)`` (Eq. 4).

    ``beta_{L-1} = 1``, ``beta_t(p) = sum_q T(s_q | p) pi_{t+1}(q) P(o_{t+1} | q)
    beta_{t+1}(q)``, ``P(g_t = p | xi_o) = alpha_t(p) beta_t(p) / P(xi_o)``.
    """
    E = filtering.log_emission
    T, P, N = E.shape
    last = (batch.lengths - 1).to(E.device)
    ops = hmm.transitions
    log = _log_for(hmm, E)
    ended = (torch.arange(T, device=E.device)[:, None] >= last[None, :])  # [T, N]
    reset = ended.any(1).tolist()
    lb = torch.zeros(P, N, dtype=E.dtype, device=E.device)
    betas = [lb]
    for t in range(T - 2, -1, -1):
        lv = hmm.log_policy_at(t + 1).unsqueeze(-1) + E[t + 1] + lb
        w = log(ops.pull((lv - _finite(lv.amax(0))).exp()))
        lb = w - _finite(w.amax(0))
        if reset[t]:  # beta = 1 at (and after) a trajectory's last step
            lb = torch.where(ended[t], torch.zeros_like(lb), lb)
        betas.append(lb)
    log_beta = torch.stack(betas[::-1])
    lg = filtering.log_alpha + log_beta
    possible = torch.isfinite(filtering.log_likelihood)
    if not bool(possible.all()):  # impossible trajectories (strict=False): all -inf columns
        lg = lg.masked_fill(~possible, 0.0)
    marg = torch.softmax(lg, 1)
    keep = batch.mask.t().unsqueeze(1) & possible
    if not bool(keep.all()):  # padded steps and impossible trajectories: zero marginals
        marg = marg.masked_fill(~keep, 0.0)
    return SmootherResult(log_beta, marg.permute(2, 0, 1))


def ffbs_sample(hmm: PairHMM, batch: ObservedBatch, filtering: FilterResult,
                num_samples: int, seed: Seed = None) -> GroundTruthSamples:
    """Exact posterior draws by forward-filter backward-sample.

    ``g_{L-1} ~ alpha_{L-1}``, then ``g_t ~ alpha_t(p) T(s_{g_{t+1}} | p)`` over the
    predecessors ``p`` of the next state only (the policy and emission of ``g_{t+1}`` do
    not depend on ``p``): ``O(D N indegree)`` per step for ``D`` draws, with exact
    Gumbel-max draws in log space (an impossible predecessor is never drawn).
    """
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples <= 0:
        raise DataValidationError("num_samples", "must be a positive int", value=num_samples)
    if torch.isneginf(filtering.log_likelihood).any():
        n = int(torch.isneginf(filtering.log_likelihood).nonzero()[0, 0])
        raise DataValidationError(f"trajectories[{n + batch.offset}]", "cannot sample the "
                                  "posterior of an impossible observation sequence "
                                  "(log-likelihood -inf)")
    gen = as_generator(seed)
    la = filtering.log_alpha.detach()  # [T, P, N]
    T, P, N = la.shape
    D = num_samples
    dev = la.device
    lengths = batch.lengths.to(dev)
    crow, col, val = hmm.transitions.predecessors()
    log_val = torch.log(val)
    state = hmm.transitions.pair_state
    out = torch.full((D, N, T), -1, dtype=torch.long, device=dev)
    for t in range(T - 1, -1, -1):
        ends = (lengths - 1 == t).nonzero().squeeze(1)
        if ends.numel():  # the last step of these trajectories: g ~ alpha_t
            w = torch.exp(la[t][:, ends] - la[t][:, ends].amax(0)).t()  # [n, P]
            cdf = w.cumsum(-1)
            total = cdf[:, -1:].contiguous()
            u = torch.rand(ends.numel(), D, generator=gen, dtype=la.dtype).to(dev)
            g = torch.searchsorted(cdf, u * total, right=True)
            g = torch.minimum(g, torch.searchsorted(cdf, total, right=False))
            out[:, ends, t] = g.t()
        cont = (lengths - 1 > t).nonzero().squeeze(1)
        if cont.numel():  # g_t | g_{t+1}: a predecessor of the next state
            nxt = state[out[:, cont, t + 1]].reshape(-1)  # [D * n]
            traj = cont.repeat(D)
            start, count = crow[nxt], crow[nxt + 1] - crow[nxt]
            draw = torch.repeat_interleave(torch.arange(nxt.numel(), device=dev), count)
            first = torch.cumsum(count, 0) - count
            cand = start[draw] + torch.arange(draw.numel(), device=dev) - first[draw]
            p = col[cand]
            u = torch.rand(draw.numel(), generator=gen, dtype=la.dtype).to(dev)
            key = la[t][p, traj[draw]] + log_val[cand] - torch.log(-torch.log(u))
            best = torch.full((nxt.numel(),), float("-inf"), dtype=key.dtype, device=dev)
            best = best.scatter_reduce(0, draw, key, "amax")
            pick = torch.full((nxt.numel(),), -1, dtype=torch.long, device=dev)
            pick = pick.scatter_reduce(0, draw, torch.where(key == best[draw], p, -1), "amax")
            out[:, cont, t] = pick.reshape(D, cont.numel())
    return GroundTruthSamples.from_pairs(out, hmm.pairs, lengths)
