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

**Numerics: one scaled recursion.**  The pointwise factor of each step, policy times
emission, is taken in log space and shifted by its maximum over the pairs
(``w_t = exp(log w_t - max)``, one vectorized ``exp`` for the whole batch).  The messages
are then kept in probability space and renormalized at every step (the filter to sum 1,
the backward message to a maximum of 1 over the pairs the filter allows), with the log of
each normalizer accumulated: each step is a sparse product, a pointwise product and a
normalization, with no ``exp`` or ``log`` of messages.  Large rewards (policy factors of
e^-800) and many disagreeing features (emissions of 1e-200) are absorbed by the shift.

The shift is the maximum over *all* pairs, and the pair that attains it may be one the
recursion gives (nearly) no mass, such as an unreachable state the observations point
at: a step's product is then far below 1, and its smaller entries fall into the
subnormal range, where they lose their digits before the normalization.  So a step whose
normalizer (the filter's sum, the backward product's maximum) falls below ``TINY`` is
recomputed for that trajectory with the factor applied in log space and shifted by the
product's own maximum, on its O(P) vectors: the same recursion, keeping log-scale
factors, not a second algorithm.  Every entry down to ``2.2e-308 / TINY`` (about 1e-108)
of a step's largest thus keeps full precision.  Likewise a pair the filter rules out
(zero mass from the past) never sets the backward message's scale: its beta would
otherwise flush that of every possible pair to 0.  The one loss is that of every scaled
recursion: a path below about 1e-124 times the best one at a step (``5e-324 / TINY``, the
worst case; typically 1e-300) in the filter or the backward message contributes 0 --
which is wrong if later (or earlier) factors favour it by more than that, e.g.
confidence evidence with a tiny ``scale`` far from the kernel.  Impossible paths are
exact zeros, no NaN is produced, and an observation
sequence impossible under every ground truth raises a
:class:`~rimeo_ppl.data.DataValidationError` naming the trajectory and the step.
Everything stays on the device of the pair-HMM's tensors.

Layout: messages are ``[T, P, N]`` (one column per trajectory: the layout of the sparse
products); marginals are returned as ``[N, T, P]`` views.  Padded steps carry zero
marginals; the filter is frozen after a trajectory's last step.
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
        alpha: ``[T, P, N]`` the filter ``P(g_t = p | o_{0:t})`` (sums to 1 at each real
            step; frozen after the last; 0 for an impossible trajectory).
        log_scale: ``[T, N]``: ``log alpha_t = log alpha[t] + log_scale[t]``.
        log_likelihood: ``[N]`` the exact ``log P(xi_o)`` (Eq. 3 summed over ``xi_g``).
        log_factor: ``[T, P, N]`` the log pointwise factors ``log pi_t + log P(o_t | .)``
            (``log p0 pi_0 + log P(o_0 | .)`` at ``t = 0``); factor: their exponential
            shifted to a maximum of 1 per step and trajectory.
    """

    alpha: torch.Tensor
    log_scale: torch.Tensor
    log_likelihood: torch.Tensor
    log_factor: torch.Tensor
    factor: torch.Tensor

    @property
    def filtered(self) -> torch.Tensor:
        """``[N, T, P]`` ``P(g_t = p | o_{0:t})``."""
        return self.alpha.permute(2, 0, 1)

    @property
    def log_alpha(self) -> torch.Tensor:
        """``[T, P, N]`` ``log P(g_t = p, o_{0:t})``."""
        return _safe_log(self.alpha) + self.log_scale.unsqueeze(1)


@dataclass(frozen=True, eq=False)
class SmootherResult:
    """Backward messages and smoothing marginals.

    Attributes:
        beta: ``[T, P, N]`` ``beta_t`` up to a per-step constant on the pairs where the
            filter is positive (maximum 1 over them; 1 at and after a trajectory's last
            step), 0 where the filter is 0 (such a pair carries no posterior mass, and its
            ``beta`` must not set the scale).
        pair_marginals: ``[N, T, P]`` ``P(g_t = p | xi_o)`` (0 on padded steps and for an
            impossible trajectory).
    """

    beta: torch.Tensor
    pair_marginals: torch.Tensor

    @property
    def log_beta(self) -> torch.Tensor:
        """``[T, P, N]`` ``log beta_t`` up to a per-step constant."""
        return _safe_log(self.beta)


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


def _finite(x: torch.Tensor) -> torch.Tensor:
    return torch.where(torch.isfinite(x), x, torch.zeros_like(x))


#: A step normalizer below this is recomputed with the factor in log space (module docs):
#: then every entry down to ``2.2e-308 / TINY`` (1e-108) of the step's largest is a normal
#: float.  (1e-20 would keep 1e-288, but costs 35% on 400-step trajectories at P = 400,
#: where many steps fall below it: ``benchmarks/scaling.py --data``.)
TINY = 1e-200
#: A sum of the marginals ``alpha * beta`` below this is renormalized in log space (a
#: subnormal product then errs by at most ``5e-324 / TINY_MARGINAL`` after normalization).
TINY_MARGINAL = 1e-280


def _factors(hmm: PairHMM, E: torch.Tensor):
    """``log w_t`` ``[T, P, N]`` (initial distribution at ``t = 0``, policy after) and
    ``w_t = exp(log w_t - max_p log w_t)``, with the shifts ``[T, N]``."""
    T = E.shape[0]
    if hmm.time_indexed:
        lp = torch.cat([hmm.log_initial.unsqueeze(0), hmm.log_policy[1:T]]).unsqueeze(-1)
    else:
        lp = torch.cat([hmm.log_initial.unsqueeze(0),
                        hmm.log_policy.expand(max(T - 1, 0), -1)]).unsqueeze(-1)
    grad = torch.is_grad_enabled() and (E.requires_grad or lp.requires_grad)
    log_w = E + lp
    shift = _finite(log_w.amax(1))
    w = log_w - shift.unsqueeze(1)
    return log_w, (w.exp() if grad else w.exp_()), shift


def _in_log_space(x: torch.Tensor, log_w: torch.Tensor, cols: torch.Tensor):
    """``x * exp(log w)`` on the columns ``cols``, shifted by its own maximum in log space:
    ``(values, log shift)`` (the underflow path of a step, O(P) per column)."""
    lu = _safe_log(x[:, cols]) + log_w[:, cols]
    m = _finite(lu.amax(0))
    return torch.exp(lu - m), m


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
    log_w, w, shift = _factors(hmm, E)
    full = mask.all(1).tolist()  # steps where no trajectory has ended
    alphas, scales, dead = [], [], []
    a, scale = None, None
    for t in range(T):
        u = w[t] if t == 0 else ops.push(a) * w[t]
        c = u.sum(0)
        step = shift[t]
        tiny = c < TINY
        if bool(tiny.any()):  # entries would turn subnormal: this step in log space
            cols = tiny.nonzero().squeeze(1)
            x = torch.ones_like(u) if t == 0 else ops.push(a)
            v, m = _in_log_space(x, log_w[t], cols)
            u = u.index_copy(1, cols, v)
            step = step.index_copy(0, cols, m)
            c = u.sum(0)
        ok = c > 0
        u = u / torch.where(ok, c, torch.ones_like(c))
        step = step + _safe_log(c)
        if t == 0 or full[t]:
            a, scale = u, (step if t == 0 else scale + step)
        else:  # the filter is frozen after a trajectory's last step
            a = torch.where(mask[t], u, a)
            scale = torch.where(mask[t], scale + step, scale)
        alphas.append(a)
        scales.append(scale)
        dead.append(~ok)
    alpha, log_scale = torch.stack(alphas), torch.stack(scales)
    loglik = log_scale[-1]
    if strict:
        gone = torch.stack(dead) & mask
        if gone.any():
            n = int(gone.any(0).to(torch.int8).argmax())
            raise _impossible_error(hmm, batch, n, int(gone[:, n].to(torch.int8).argmax()))
    return FilterResult(alpha, log_scale, loglik, log_w, w)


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
    w, log_w = filtering.factor, filtering.log_factor
    T, P, N = w.shape
    last = (batch.lengths - 1).to(w.device)
    ops = hmm.transitions
    ended = (torch.arange(T, device=w.device)[:, None] >= last[None, :])  # [T, N]
    reset = ended.any(1).tolist()
    # Only pairs with a positive filter carry posterior mass, and the successors of such a
    # pair that the next factor allows have a positive filter too: beta is kept, and
    # scaled, on those pairs alone (a ruled-out pair's beta would flush the others' to 0).
    live = filtering.alpha > 0
    zero = torch.zeros((), dtype=w.dtype, device=w.device)
    b = torch.ones(P, N, dtype=w.dtype, device=w.device).where(live[T - 1], zero)
    betas = [b]
    for t in range(T - 2, -1, -1):
        v = w[t + 1] * b
        top = v.amax(0)
        tiny = top < TINY
        if bool(tiny.any()):  # entries would turn subnormal: this step in log space
            cols = tiny.nonzero().squeeze(1)
            v = v.index_copy(1, cols, _in_log_space(b, log_w[t + 1], cols)[0])
            top = v.amax(0)
        r = ops.pull(v).where(live[t], zero)
        mx = r.amax(0)
        b = r / torch.where(mx > 0, mx, torch.ones_like(mx))
        if reset[t]:  # beta = 1 at (and after) a trajectory's last step
            b = torch.where(ended[t], live[t].to(b.dtype), b)
        betas.append(b)
    beta = torch.stack(betas[::-1])
    g = filtering.alpha * beta
    z = g.sum(1, keepdim=True)
    tiny = (z < TINY_MARGINAL) & batch.mask.t().unsqueeze(1)
    if bool(tiny.any()):  # alpha and beta peak apart: normalize in log space
        lg = _safe_log(filtering.alpha) + _safe_log(beta)
        g = torch.where(tiny, torch.softmax(lg.masked_fill(torch.isneginf(lg).all(
            1, keepdim=True), 0.0), 1), g)
        z = torch.where(tiny, torch.ones_like(z), z)
    marg = g / torch.where(z > 0, z, torch.ones_like(z))
    keep = batch.mask.t().unsqueeze(1) & torch.isfinite(filtering.log_likelihood)
    if not bool(keep.all()):  # padded steps and impossible trajectories: zero marginals
        marg = marg.masked_fill(~keep, 0.0)
    return SmootherResult(beta, marg.permute(2, 0, 1))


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
    la = _safe_log(filtering.alpha.detach())  # [T, P, N] log filter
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
