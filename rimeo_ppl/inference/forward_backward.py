"""Exact inference on the pair-HMM: forward filter, backward smoother, FFBS sampling.

The posterior ``P(xi_g | xi_o; theta)`` (Eqs. 3, 4) under the pair-HMM of
:mod:`rimeo_ppl.models.pair_hmm`: :func:`forward_filter` (the exact ``log P(xi_o)``),
:func:`backward_smoother` (the marginals ``P(g_t = p | xi_o)``) and :func:`ffbs_sample`
(exact draws).  Exact to rounding under any evidence: a probability-space pass, rerun in
log space where its own bound exceeds :data:`EXACT_TOL`.  The bounds, the costs and the
``[T, P, N]`` layout: docs/DESIGN.md, "Forward-backward: exactness and bounds".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import torch

from ..data import DataValidationError, ObservedBatch, Trajectory
from ..models.pair_hmm import PairHMM, PairTransitions, _safe_log, emission_log_probs
from ..seeding import Seed, as_generator, inverse_cdf
from ..validate import positive_int

__all__ = [
    "EXACT_TOL",
    "FilterResult",
    "GroundTruthSamples",
    "SmootherResult",
    "backward_smoother",
    "ffbs_sample",
    "forward_filter",
]

#: A trajectory whose bound on the likelihood a probability-space pass may have dropped
#: (relative) exceeds this is recomputed in log space.
EXACT_TOL = 1e-15
#: The smallest normal float64: factors below it are flushed to 0 (``exp`` with a subnormal
#: result is ~15x slower), so each entry of a step errs by at most this much, absolute.
_TINY_NORMAL = 2.0**-1022
_LOG_TINY_NORMAL = math.log(_TINY_NORMAL)


@dataclass(frozen=True, eq=False)
class FilterResult:
    """Forward filtering of a batch.

    Attributes:
        alpha: ``[T, P, N]`` the filter ``P(g_t = p | o_{0:t})`` in probability space
            (sums to 1 at each real step; frozen after the last; 0 for an impossible
            trajectory).
        log_scale: ``[T, N]``: ``log P(g_t = p, o_{0:t}) = log alpha[t] + log_scale[t]``.
        log_likelihood: ``[N]`` the exact ``log P(xi_o)`` (Eq. 3 summed over ``xi_g``).
        log_factor: ``[T, P, N]`` the log pointwise factors ``log pi_t + log P(o_t | .)``
            (``log p0 pi_0 + log P(o_0 | .)`` at ``t = 0``); factor: their exponential
            shifted to a maximum of 1 per step and trajectory.
        log_columns: ``[n]`` the trajectories computed in log space.
        log_alpha_columns: ``[T, P, n]`` their log filter (exact however small).
    """

    alpha: torch.Tensor
    log_scale: torch.Tensor
    log_likelihood: torch.Tensor
    log_factor: torch.Tensor
    factor: torch.Tensor
    log_columns: torch.Tensor
    log_alpha_columns: torch.Tensor

    @property
    def filtered(self) -> torch.Tensor:
        """``[N, T, P]`` ``P(g_t = p | o_{0:t})``."""
        return self.alpha.permute(2, 0, 1)

    @cached_property
    def log_filter(self) -> torch.Tensor:
        """``[T, P, N]`` ``log P(g_t = p | o_{0:t})``, exact in every column."""
        return _exact_log(self.alpha, self.log_columns, self.log_alpha_columns)

    @property
    def log_alpha(self) -> torch.Tensor:
        """``[T, P, N]`` ``log P(g_t = p, o_{0:t})``."""
        return self.log_filter + self.log_scale.unsqueeze(1)


@dataclass(frozen=True, eq=False)
class SmootherResult:
    """Smoothing marginals.

    Attributes:
        beta: ``[T, P, N]`` ``beta_t = P(o_{t+1:} | g_t = p)`` in probability space, up to
            a constant per step and trajectory (maximum 1), on the pairs where the filter
            is positive (0 elsewhere: such a pair carries no posterior mass).
        pair_marginals: ``[N, T, P]`` ``P(g_t = p | xi_o)`` (0 on padded steps and for an
            impossible trajectory).
        log_columns: ``[n]`` the trajectories computed in log space;
            log_beta_columns: ``[T, P, n]`` their ``log beta`` (exact however small).
    """

    beta: torch.Tensor
    pair_marginals: torch.Tensor
    log_columns: torch.Tensor
    log_beta_columns: torch.Tensor

    @cached_property
    def log_beta(self) -> torch.Tensor:
        """``[T, P, N]`` ``log beta_t``, exact in every column."""
        return _exact_log(self.beta, self.log_columns, self.log_beta_columns)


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


def _exact_log(prob: torch.Tensor, cols: torch.Tensor, log_cols: torch.Tensor) -> torch.Tensor:
    """``log prob`` ``[T, P, N]`` with the columns ``cols`` taken from their exact log-space
    messages ``log_cols``."""
    out = _safe_log(prob)
    return out.index_copy(2, cols, log_cols) if cols.numel() else out


def _finite(x: torch.Tensor) -> torch.Tensor:
    return torch.where(torch.isfinite(x), x, torch.zeros_like(x))


@dataclass(frozen=True)
class _Arithmetic:
    """How the recursion stores messages: probability space (renormalized per step) or
    log space.  The recursion is written once against these operations."""

    log_space: bool

    def mul(self, x, y, out=None):
        return torch.add(x, y, out=out) if self.log_space else torch.mul(x, y, out=out)

    def total(self, x, dim):
        return torch.logsumexp(x, dim) if self.log_space else x.sum(dim)

    def peak(self, x, dim):
        return x.amax(dim)

    def divide(self, x, c, out=None):
        """``x / c`` with ``c`` broadcast over ``dim 0``; a zero ``c`` leaves ``x`` as is."""
        if self.log_space:
            return torch.sub(x, _finite(c), out=out)
        return torch.div(x, torch.where(c > 0, c, torch.ones_like(c)), out=out)

    def log(self, c):
        return c if self.log_space else _safe_log(c)

    def positive(self, x):
        return x > float("-inf") if self.log_space else x > 0

    def one(self, like):
        return torch.zeros_like(like) if self.log_space else torch.ones_like(like)

    def zero(self, like):
        return torch.full_like(like, float("-inf")) if self.log_space else torch.zeros_like(like)

    def push(self, ops: PairTransitions, x):
        return ops.push_log(x) if self.log_space else ops.push(x)

    def pull(self, ops: PairTransitions, x):
        return ops.pull_log(x) if self.log_space else ops.pull(x)


_SCALED, _LOG = _Arithmetic(False), _Arithmetic(True)


def _log_factors(hmm: PairHMM, E: torch.Tensor) -> torch.Tensor:
    """``log w_t`` ``[T, P, N]``: initial distribution at ``t = 0``, policy after, plus
    the emissions."""
    T = E.shape[0]
    if hmm.time_indexed:
        lp = torch.cat([hmm.log_initial.unsqueeze(0), hmm.log_policy[1:T]]).unsqueeze(-1)
    else:
        lp = torch.cat([hmm.log_initial.unsqueeze(0),
                        hmm.log_policy.expand(max(T - 1, 0), -1)]).unsqueeze(-1)
    grad = torch.is_grad_enabled() and (E.requires_grad or lp.requires_grad)
    return E + lp if grad else E.add_(lp)


def _shifted(log_w: torch.Tensor):
    """``(exp(log w - shift), shift)`` with ``shift [T, N]`` the maximum over the pairs
    (results below the normal range flushed to 0)."""
    shift = _finite(log_w.amax(1))
    w = log_w - shift.unsqueeze(1)
    if torch.is_grad_enabled() and w.requires_grad:
        return w.masked_fill(w < _LOG_TINY_NORMAL, float("-inf")).exp(), shift
    return w.masked_fill_(w < _LOG_TINY_NORMAL, float("-inf")).exp_(), shift


def _forward(ops: PairTransitions, factor, shift, mask, ar: _Arithmetic):
    """The forward recursion: ``(filter [T, P, N], log_scale [T, N], log c [T, N])`` with
    ``c_t`` the step normalizers (relative to the factors' shift)."""
    T = factor.shape[0]
    full = mask.all(1).tolist()  # steps where no trajectory has ended
    # Without autograd every step is written in place into one preallocated tensor.
    buf = None if torch.is_grad_enabled() and factor.requires_grad else torch.empty_like(factor)
    alphas, scales, log_c = [], [], []
    a = scale = None
    for t in range(T):
        dst = None if buf is None else buf[t]
        u = factor[0] if t == 0 else ar.mul(ar.push(ops, a), factor[t], out=dst)
        c = ar.total(u, 0)
        lc = ar.log(c)
        u = ar.divide(u, c, out=dst)
        step = shift[t] + lc
        if t == 0 or full[t]:
            a, scale = u, (step if t == 0 else scale + step)
        else:  # the filter is frozen after a trajectory's last step
            a = torch.where(mask[t], u, a, out=dst)
            scale = torch.where(mask[t], scale + step, scale)
        alphas.append(a)
        scales.append(scale)
        log_c.append(lc)
    return (torch.stack(alphas) if buf is None else buf), torch.stack(scales), \
        torch.stack(log_c)


def _backward(ops: PairTransitions, factor, alpha, last, ar: _Arithmetic):
    """The backward recursion on the pairs the filter allows: ``(beta [T, P, N], log mx
    [T, N])`` with ``beta`` scaled to a maximum of 1 per step by ``mx``."""
    T = factor.shape[0]
    ended = torch.arange(T, device=factor.device)[:, None] >= last[None, :]  # [T, N]
    reset = ended.any(1).tolist()
    # A ruled-out pair (zero filter) carries no posterior mass, and its beta must not set
    # the scale: beta is kept, and scaled, on the pairs with a positive filter alone.
    live = ar.positive(alpha)
    one, zero = ar.one(alpha[0]), ar.zero(alpha[0])
    grad = torch.is_grad_enabled() and (factor.requires_grad or alpha.requires_grad)
    buf = None if grad else torch.empty_like(alpha)
    b = torch.where(live[T - 1], one, zero, out=None if buf is None else buf[T - 1])
    betas, log_mx = [b], [torch.zeros_like(alpha[0, 0])]
    for t in range(T - 2, -1, -1):
        dst = None if buf is None else buf[t]
        r = torch.where(live[t], ar.pull(ops, ar.mul(factor[t + 1], b)), zero, out=dst)
        mx = ar.peak(r, 0)
        b = ar.divide(r, mx, out=dst)
        log_mx.append(torch.where(ended[t], 0.0, ar.log(mx)))
        if reset[t]:  # beta = 1 at (and after) a trajectory's last step
            b = torch.where(ended[t], one.where(live[t], zero), b, out=dst)
        betas.append(b)
    return (torch.stack(betas[::-1]) if buf is None else buf), torch.stack(log_mx[::-1])


def _log_tol() -> float:
    return math.log(EXACT_TOL) if EXACT_TOL > 0 else float("-inf")


def _rounding(hmm: PairHMM) -> float:
    """A bound on the absolute rounding of a pass's tiny entries at one step: every factor
    and every product of the sparse step errs by at most ``_TINY_NORMAL``."""
    return (hmm.transitions.nnz * (hmm.mdp.num_actions + 1) + 3 * hmm.num_pairs + 3) * \
        _TINY_NORMAL


def _forward_bound(hmm: PairHMM, w, log_c, mask):
    """``[N]`` log of a bound on the relative likelihood the probability-space forward
    pass dropped (``docs/DESIGN.md``).  Mass dropped at step ``t`` is at most
    ``err / c_t`` of the kept mass, and grows relative to it by at most ``h_t' / c_t'`` at
    each later step, ``h_t'`` the largest total factor of one state's pairs."""
    T, P, N = w.shape
    S = hmm.mdp.num_states
    per_state = w.new_zeros(T, S, N).index_add_(1, hmm.transitions.pair_state, w)
    log_h = _safe_log(per_state.amax(1))
    log_h[0] = 0.0
    real = mask.t()
    rho = torch.where(real, log_h - log_c, 0.0)  # growth of dropped mass, per step
    later = rho.flip(0).cumsum(0).flip(0) - rho  # sum over t' > t
    term = torch.where(real, later - log_c, float("-inf"))
    return math.log(_rounding(hmm)) + torch.logsumexp(term, 0)


def forward_filter(hmm: PairHMM, batch: ObservedBatch, *, strict: bool = True) -> FilterResult:
    """Forward filtering and the exact marginal likelihood (Eq. 3).

    ``alpha_0(p) = P(g_0 = p) P(o_0 | p)``, ``alpha_{t+1}(q) = P(o_{t+1} | q)
    pi_{t+1}(q) sum_p alpha_t(p) T(s_q | p)``, ``log P(xi_o) = log sum_p alpha_{L-1}(p)``.
    ``strict``: raise for an observation sequence impossible under every ground truth
    (else its log-likelihood is ``-inf``).
    """
    mask = batch.mask.t()  # [T, N]
    ops = hmm.transitions
    log_w = _log_factors(hmm, emission_log_probs(hmm, batch))
    w, shift = _shifted(log_w)
    alpha, log_scale, log_c = _forward(ops, w, shift, mask, _SCALED)
    with torch.no_grad():
        redo = ~(_forward_bound(hmm, w, log_c, batch.mask) <= _log_tol()) | \
            torch.isneginf(log_scale[-1])
    cols = redo.nonzero().squeeze(1)
    log_alpha_cols = alpha.new_zeros(alpha.shape[0], alpha.shape[1], 0)
    if cols.numel():  # some trajectory needs log-space messages
        lw = log_w[:, :, cols]
        log_alpha_cols, ls, _ = _forward(ops, lw, torch.zeros_like(shift[:, cols]),
                                         mask[:, cols], _LOG)
        alpha = alpha.index_copy(2, cols, log_alpha_cols.exp())
        log_scale = log_scale.index_copy(1, cols, ls)
    loglik = log_scale[-1]
    if strict and bool(torch.isneginf(loglik).any()):
        n = int(torch.isneginf(loglik).nonzero()[0, 0])
        raise _impossible_error(hmm, batch, n, _first_impossible_step(
            alpha, log_alpha_cols, cols, n, int(batch.lengths[n])))
    return FilterResult(alpha, log_scale, loglik, log_w, w, cols, log_alpha_cols)


def _first_impossible_step(alpha, log_alpha_cols, cols, n: int, length: int) -> int:
    where = (cols == n).nonzero()
    if where.numel():
        dead = torch.isneginf(log_alpha_cols[:length, :, int(where[0, 0])]).all(1)
    else:
        dead = (alpha[:length, :, n] <= 0).all(1)
    return int(dead.to(torch.int8).argmax())


def _impossible_error(hmm: PairHMM, batch: ObservedBatch, n: int, t: int
                      ) -> DataValidationError:
    o = int(batch.pairs[n, t])
    s, a = (int(x) for x in hmm.pairs[o])
    return DataValidationError(
        f"trajectories[{n + batch.offset}]", "observation sequence is impossible under every "
        "ground truth (log-likelihood -inf): the forward filter's mass vanishes at this step; "
        "check the observation model's zero probabilities, the dynamics and the policy", t,
        {"observed_pair": o, "state": s, "action": a})


def _marginals(alpha, beta, ar: _Arithmetic):
    """``(P(g_t = p | xi_o) [T, P, N], log z [T, N])`` from the filter and the backward
    message, ``z`` the normalizer of each step."""
    g = ar.mul(alpha, beta)
    top = _finite(g.amax(1, keepdim=True)) if ar.log_space else 0.0
    g = (g - top).exp() if ar.log_space else g  # normalized in probability space: sums to 1
    z = g.sum(1, keepdim=True)
    d = torch.where(z > 0, z, torch.ones_like(z))
    grad = torch.is_grad_enabled() and g.requires_grad
    return (g / d if grad else g.div_(d)), (_safe_log(z) + top).squeeze(1)


def backward_smoother(hmm: PairHMM, batch: ObservedBatch, filtering: FilterResult
                      ) -> SmootherResult:
    """Backward messages and smoothing marginals ``P(g_t = p | xi_o)`` (Eq. 4).

    ``beta_{L-1} = 1``, ``beta_t(p) = sum_q T(s_q | p) pi_{t+1}(q) P(o_{t+1} | q)
    beta_{t+1}(q)``, ``P(g_t = p | xi_o) = alpha_t(p) beta_t(p) / P(xi_o)``.  Exact to
    rounding: a trajectory whose probability-space pass may have dropped more than
    :data:`EXACT_TOL` of the likelihood is recomputed in log space.
    """
    ops = hmm.transitions
    last = (batch.lengths - 1).to(filtering.alpha.device)
    N = filtering.alpha.shape[2]
    in_log = torch.zeros(N, dtype=torch.bool, device=last.device)
    in_log[filtering.log_columns] = True
    scaled = (~in_log).nonzero().squeeze(1)
    everything = scaled.numel() == N
    marg = beta = None
    if scaled.numel():
        sub = (lambda x: x) if everything else (lambda x: x.index_select(-1, scaled))
        alpha = sub(filtering.alpha)
        b, log_mx = _backward(ops, sub(filtering.factor), alpha, sub(last), _SCALED)
        m, log_z = _marginals(alpha, b, _SCALED)
        with torch.no_grad():  # dropped backward mass at t, relative to the likelihood
            term = torch.where(sub(batch.mask.t()), -log_mx - log_z, float("-inf"))
            bad = ~(math.log(_rounding(hmm)) + torch.logsumexp(term, 0) <= _log_tol())
        if everything:
            marg, beta = m, b
        else:
            marg = torch.zeros_like(filtering.alpha).index_copy(2, scaled, m)
            beta = torch.zeros_like(filtering.alpha).index_copy(2, scaled, b)
        in_log[scaled[bad]] = True
    if marg is None:
        marg, beta = torch.zeros_like(filtering.alpha), torch.zeros_like(filtering.alpha)
    cols = in_log.nonzero().squeeze(1)
    lb = filtering.alpha.new_zeros(*filtering.alpha.shape[:2], 0)
    if cols.numel():  # log-space messages for these trajectories
        la = filtering.log_filter[:, :, cols]
        lb, _ = _backward(ops, filtering.log_factor[:, :, cols], la, last[cols], _LOG)
        m, _ = _marginals(la, lb, _LOG)
        marg = marg.index_copy(2, cols, m)
        beta = beta.index_copy(2, cols, (lb - _finite(lb.amax(1, keepdim=True))).exp())
    keep = batch.mask.t().unsqueeze(1) & torch.isfinite(filtering.log_likelihood)
    if not bool(keep.all()):  # padded steps and impossible trajectories: zero marginals
        grad = torch.is_grad_enabled() and marg.requires_grad
        marg = marg.masked_fill(~keep, 0.0) if grad else marg.masked_fill_(~keep, 0.0)
    return SmootherResult(beta, marg.permute(2, 0, 1), cols, lb)


def ffbs_sample(hmm: PairHMM, batch: ObservedBatch, filtering: FilterResult,
                num_samples: int, seed: Seed = None) -> GroundTruthSamples:
    """Exact posterior draws by forward-filter backward-sample.

    ``g_{L-1} ~ alpha_{L-1}``, then ``g_t ~ alpha_t(p) T(s_{g_{t+1}} | p)`` over the
    predecessors ``p`` of the next state only (the policy and emission of ``g_{t+1}`` do
    not depend on ``p``): ``O(D N indegree)`` per step for ``D`` draws, with exact
    Gumbel-max draws in log space (an impossible predecessor is never drawn).
    """
    positive_int(num_samples, "num_samples", error=DataValidationError)
    if torch.isneginf(filtering.log_likelihood).any():
        n = int(torch.isneginf(filtering.log_likelihood).nonzero()[0, 0])
        raise DataValidationError(f"trajectories[{n + batch.offset}]", "cannot sample the "
                                  "posterior of an impossible observation sequence "
                                  "(log-likelihood -inf)")
    gen = as_generator(seed)
    la = filtering.log_filter.detach()  # [T, P, N]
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
            u = torch.rand(ends.numel(), D, generator=gen, dtype=la.dtype).to(dev)
            out[:, ends, t] = inverse_cdf(w, u).t()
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
