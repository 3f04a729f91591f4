"""Exact ground-truth posterior on the pair-HMM: forward-backward, FFBS sampling, Eq. 9.

Given observed trajectories ``xi_o`` and the pair-HMM of ``(mdp, policy, obs_model)``
(:mod:`rimeo_ppl.models.pair_hmm`), the hidden ground truth ``xi_g = (g_0, ..., g_{L-1})``,
``g_t`` a valid state-action pair, has the posterior

    P(xi_g | xi_o; theta) = eta P(xi_o | xi_g) P(xi_g; theta)            (Eqs. 3, 4)

with ``P(xi_o | xi_g) = prod_t P(o_t | g_t)`` (Eq. 3) and ``P(xi_g; theta)`` the Markov
chain of pairs under the soft policy.  Everything the learners need from it is computed
exactly here, vectorized over trajectories (loops run over time steps only):

* :func:`forward_filter` -- ``alpha_t(p) = P(g_t = p, o_{0:t})`` and the exact marginal
  log-likelihood ``log P(xi_o) = log sum_{xi_g} P(xi_o | xi_g) P(xi_g; theta)``;
* :func:`backward_smoother` -- ``beta_t(p) = P(o_{t+1:L-1} | g_t = p)`` and the smoothing
  marginals ``P(g_t = p | xi_o)``;
* :func:`ffbs_sample` -- exact joint samples of ``xi_g ~ P(xi_g | xi_o)`` (forward-filter
  backward-sample), vectorized over samples and trajectories;
* :func:`posterior_feature_expectations` -- the posterior expected discounted feature
  counts of Eq. 4 / Eq. 9, exactly from the marginals, and
  :func:`sampled_feature_expectations`, the Monte Carlo estimate the paper uses;
* :func:`ground_truth_posterior` -- builds the pair-HMM once and bundles all of the above
  in a :class:`GroundTruthPosterior`.

Numerics ("auto" method, the default).  The recursions run in probability space with
per-step rescaling (Rabiner scaling): the filter is renormalized to sum to one at every
step, the backward messages to a maximum of one, and the emission, initial and transition
log-matrices are shifted by their maxima before exponentiation, so nothing overflows and
the log-likelihood is accumulated from the logs of the normalizers.  This turns each step
into one (dense or sparse) matrix product instead of a ``logsumexp`` over ``[N, P, P]``,
which is about two orders of magnitude faster (``benchmarks/posterior.py``).  It is exact
as long as no normalizer becomes tiny: every trajectory for which a forward normalizer,
a backward normalizer or a smoothing normalizer falls below ``RESCALE_FLOOR`` (1e-100;
probability mass could then have been lost to underflow) is recomputed entirely in log
space (``logsumexp``), which is also what ``method="log"`` does for every trajectory.
Zero probabilities are ``-inf`` logs and exact zeros; no NaN is produced.  An
observation sequence that is impossible under every ground truth raises a
:class:`~rimeo_ppl.data.DataValidationError` naming the trajectory and the first step at
which the filter's mass vanishes (``strict=False`` returns ``-inf`` instead).

Shapes: ``N`` trajectories padded to ``T`` steps (``batch.mask``), ``P`` valid pairs,
``K`` reward features, ``M`` samples.  Padded steps carry zero marginals, ``-inf``
``log_alpha`` and pair index ``-1`` in samples.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import torch

from ..data import DataValidationError, Trajectory
from ..mdp import MDPValidationError, TabularMDP
from ..models.observation import ObservationModel
from ..models.pair_hmm import ObservedBatch, PairHMM, observed_batch, pair_hmm

__all__ = [
    "FeatureExpectations",
    "FilterResult",
    "GroundTruthPosterior",
    "PosteriorSamples",
    "SmootherResult",
    "backward_smoother",
    "expected_transition_counts",
    "ffbs_sample",
    "forward_filter",
    "ground_truth_posterior",
    "pairwise_marginals",
    "posterior_feature_expectations",
    "posterior_from_hmm",
    "sample_feature_counts",
    "sampled_feature_expectations",
]

#: Below this a per-step normalizer of the scaled recursions triggers the exact log-space
#: recomputation of that trajectory (mass lost to underflow is then at most ~1e-208 of it).
RESCALE_FLOOR = 1e-100
#: Use a sparse (CSR) transition operator when at most this fraction of the ``[P, P]``
#: entries is non-zero and ``P >= SPARSE_MIN_PAIRS``.
SPARSE_MAX_DENSITY = 0.1
SPARSE_MIN_PAIRS = 128
_METHODS = ("auto", "log")
_NEG_INF = float("-inf")


# ---------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class FilterResult:
    """Forward filtering of a batch of observed trajectories.

    Attributes:
        log_alpha: ``[N, T, P]`` ``log P(g_t = p, o_{0:t})`` (``-inf`` on padded steps).
        filtered: ``[N, T, P]`` ``P(g_t = p | o_{0:t})`` (0 on padded steps).
        log_normalizers: ``[N, T]`` ``log P(o_t | o_{0:t-1})`` (0 on padded steps); they
            sum to ``log_likelihood``.
        log_likelihood: ``[N]`` the exact marginal ``log P(xi_o)`` of each observed
            trajectory: Eq. 3 summed over all ground truths, weighted by the pair chain.
        mask: ``[N, T]`` True on real steps.
        log_space: ``[N]`` True where the trajectory was computed by the log-space
            recursion (``method="log"`` or the underflow fallback).
    """

    log_alpha: torch.Tensor
    filtered: torch.Tensor
    log_normalizers: torch.Tensor
    log_likelihood: torch.Tensor
    mask: torch.Tensor
    log_space: torch.Tensor
    _ops: _TransitionOps | None = field(default=None, repr=False)


@dataclass(frozen=True, eq=False)
class SmootherResult:
    """Backward pass and smoothing marginals.

    Attributes:
        log_beta: ``[N, T, P]`` ``log P(o_{t+1:L-1} | g_t = p)`` (0 on the last real step
            and on padded steps).
        pair_marginals: ``[N, T, P]`` ``P(g_t = p | xi_o)`` (0 on padded steps).
        log_space: ``[N]`` True where the log-space recursion was used.
    """

    log_beta: torch.Tensor
    pair_marginals: torch.Tensor
    log_space: torch.Tensor
    _scaled_beta: torch.Tensor | None = field(default=None, repr=False)


@dataclass(frozen=True, eq=False)
class PosteriorSamples:
    """Exact joint samples ``xi_g ~ P(xi_g | xi_o)`` (FFBS).

    Attributes:
        pairs: ``[M, N, T]`` valid-pair indices (``-1`` on padded steps).
        states, actions: ``[M, N, T]`` the pairs' states and actions (``-1`` padded).
        lengths: ``[N]`` trajectory lengths.
    """

    pairs: torch.Tensor
    states: torch.Tensor
    actions: torch.Tensor
    lengths: torch.Tensor

    @property
    def num_samples(self) -> int:
        return int(self.pairs.shape[0])

    def trajectories(self, sample: int | None = None):
        """Ground-truth :class:`~rimeo_ppl.data.Trajectory` objects.

        ``sample=m``: the list of ``N`` trajectories of draw ``m``; ``None``: a list of
        ``M`` such lists.
        """
        draws = range(self.num_samples) if sample is None else [sample]
        out = [[Trajectory(self.states[m, n, :L], self.actions[m, n, :L])
                for n, L in enumerate(self.lengths.tolist())] for m in draws]
        return out if sample is None else out[0]


@dataclass(frozen=True, eq=False)
class FeatureExpectations:
    """Posterior expected discounted feature counts (Eq. 4 / Eq. 9).

    Attributes:
        per_trajectory: ``[N, K]`` ``scale_n sum_{xi_g} P(xi_g | xi_o^n) f(xi_g)``, with the
            per-trajectory scale of :func:`rimeo_ppl.planning.trajectory_feature_scale`.
        mean: ``[K]`` the average over the trajectories, ``phi_hat`` of Eq. 9.
        num_samples: ``None`` when exact; the number of FFBS draws for an estimate.
        standard_error: ``[K]`` Monte Carlo standard error of ``mean`` (``None`` when
            exact).
    """

    per_trajectory: torch.Tensor
    mean: torch.Tensor
    num_samples: int | None = None
    standard_error: torch.Tensor | None = None


# ---------------------------------------------------------------------- checks
def _check_log_tensor(t: torch.Tensor, name: str) -> None:
    bad = torch.isnan(t) | (t == float("inf"))
    if bad.any():
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise MDPValidationError(name, "must be log-probabilities (finite or -inf)", idx,
                                 float(t[idx]))


def _check_inputs(hmm: PairHMM, batch: ObservedBatch, method: str) -> None:
    if method not in _METHODS:
        raise MDPValidationError("method", f"expected one of {_METHODS}", value=method)
    P = hmm.num_pairs
    for name in ("log_initial", "log_transition", "log_emission"):
        _check_log_tensor(getattr(hmm, name).detach(), f"hmm.{name}")
    if hmm.log_emission.dim() != 2:
        raise MDPValidationError("hmm.log_emission", f"expected [{P}, {P}] (one observation "
                                 "model, no batch dimension)",
                                 value=tuple(hmm.log_emission.shape))
    T = batch.max_length
    if hmm.time_indexed and hmm.log_transition.shape[0] < T - 1:
        raise MDPValidationError("hmm.log_transition", f"time-indexed transitions cover "
                                 f"{hmm.log_transition.shape[0] + 1} steps, the batch needs "
                                 f"{T}", value=tuple(hmm.log_transition.shape))
    bad = ((batch.pairs < 0) | (batch.pairs >= P)) & batch.mask
    if bad.any():
        n, t = (int(i) for i in bad.nonzero()[0])
        raise DataValidationError(f"trajectories[{n}]", f"observed pair index out of range "
                                  f"[0, {P})", t, int(batch.pairs[n, t]))


def _impossible_error(hmm: PairHMM, batch: ObservedBatch, n: int, t: int):
    o = int(batch.pairs[n, t])
    s, a = (int(x) for x in hmm.pairs[o])
    return DataValidationError(
        f"trajectories[{n}]", "observation sequence is impossible under every ground truth "
        "(log-likelihood -inf): the forward filter's mass vanishes at this step; check the "
        "observation model's zero probabilities, the dynamics and the policy", t,
        {"observed_pair": o, "state": s, "action": a})


# ---------------------------------------------------------------------- emissions
@dataclass(frozen=True, eq=False)
class _Emissions:
    """Per-step emission log-likelihoods ``E[n, t, p] = log P(o_t^n | g_t = p)``.

    Padded steps are 0 (no observation).  ``shift`` is the per-step maximum (0 where every
    entry is ``-inf``) and ``scaled = exp(E - shift)`` has maximum 1.
    """

    log: torch.Tensor
    shift: torch.Tensor
    scaled: torch.Tensor
    dead: torch.Tensor  # [N, T] real steps whose observation no pair can emit


def _emissions(hmm: PairHMM, batch: ObservedBatch) -> _Emissions:
    E = hmm.emission_log_probs(batch.pairs).masked_fill(~batch.mask[..., None], 0.0)
    m = E.max(-1).values
    dead = torch.isneginf(m) & batch.mask
    m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
    return _Emissions(E, m, torch.exp(E - m[..., None]), dead)


# ---------------------------------------------------------------------- transitions
class _TransitionOps:
    """Rescaled transition operators ``exp(log_transition_t - shift_t)``, built lazily.

    ``forward(t, x) = x @ A_t`` and ``backward(t, y) = y @ A_t^T`` for ``x, y [N, P]``,
    where ``A_t`` maps step ``t`` to ``t + 1``; sparse CSR products when ``A_t`` is sparse
    (and nothing needs gradients), dense matmuls otherwise.  A stationary chain builds its
    operator once.
    """

    def __init__(self, hmm: PairHMM):
        self.hmm = hmm
        self._cache: dict[int, tuple] = {}

    def _get(self, t: int):
        key = t if self.hmm.time_indexed else 0
        if key not in self._cache:
            LT = self.hmm.transition_at(t)
            shift = LT.detach().max()
            if not torch.isfinite(shift):
                shift = torch.zeros((), dtype=LT.dtype)
            A = torch.exp(LT - shift)
            P = A.shape[-1]
            sparse = None
            if P >= SPARSE_MIN_PAIRS and not A.requires_grad:
                nnz = int((A != 0).sum())
                if nnz <= SPARSE_MAX_DENSITY * P * P:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", UserWarning)  # CSR is "beta"
                        sparse = (A.t().contiguous().to_sparse_csr(), A.to_sparse_csr())
            self._cache[key] = (A, shift, sparse)
        return self._cache[key]

    def shift(self, t: int) -> torch.Tensor:
        return self._get(t)[1]

    def forward(self, t: int, x: torch.Tensor) -> torch.Tensor:
        A, _, sparse = self._get(t)
        if sparse is None:
            return x @ A
        return (sparse[0] @ x.t()).t()

    def backward(self, t: int, y: torch.Tensor) -> torch.Tensor:
        A, _, sparse = self._get(t)
        if sparse is None:
            return y @ A.t()
        return (sparse[1] @ y.t()).t()


# ---------------------------------------------------------------------- log space
def _log_forward(hmm: PairHMM, E: torch.Tensor, mask: torch.Tensor):
    """Log-space forward recursion (the reference): ``log_alpha`` ``[n, T, P]``, log-lik
    ``[n]`` and the first real step whose filter mass is zero (``-1`` if none)."""
    n, T, P = E.shape
    la = hmm.log_initial.unsqueeze(0) + E[:, 0]
    out = [la]
    for t in range(1, T):
        nxt = torch.logsumexp(la.unsqueeze(-1) + hmm.transition_at(t - 1).unsqueeze(0),
                              dim=1) + E[:, t]
        la = torch.where(mask[:, t, None], nxt, la)
        out.append(nxt)
    log_alpha = torch.stack(out, 1).masked_fill(~mask[..., None], _NEG_INF)
    lse = torch.logsumexp(log_alpha, -1)  # [n, T]
    vanished = torch.isneginf(lse) & mask
    first = torch.where(vanished.any(1), vanished.to(torch.int8).argmax(1),
                        torch.full((n,), -1, dtype=torch.long))
    last = (mask.sum(1) - 1).clamp_min(0)
    loglik = lse.gather(1, last[:, None]).squeeze(1)
    return log_alpha, loglik, first


def _log_backward(hmm: PairHMM, E: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Log-space backward recursion: ``log_beta`` ``[n, T, P]`` (0 on the last real step
    and on padded steps)."""
    n, T, P = E.shape
    lb = torch.zeros(n, P, dtype=E.dtype)
    out = [lb]
    for t in range(T - 2, -1, -1):
        nxt = torch.logsumexp(hmm.transition_at(t).unsqueeze(0)
                              + (E[:, t + 1] + lb).unsqueeze(1), dim=2)
        lb = torch.where(mask[:, t + 1, None], nxt, torch.zeros_like(nxt))
        out.append(lb)
    return torch.stack(out[::-1], 1)


def _log_marginals(log_alpha, log_beta, loglik, mask):
    lg = log_alpha + log_beta - loglik.masked_fill(torch.isneginf(loglik), 0.0)[:, None, None]
    return torch.exp(lg).masked_fill(~mask[..., None], 0.0)


# ---------------------------------------------------------------------- forward
def forward_filter(hmm: PairHMM, batch: ObservedBatch, *, method: str = "auto",
                   strict: bool = True) -> FilterResult:
    """Forward filtering on the pair-HMM and the exact marginal likelihood (Eq. 3).

    ``alpha_0(p) = P(g_0 = p) P(o_0 | p)``,
    ``alpha_{t+1}(q) = [sum_p alpha_t(p) P(q | p)] P(o_{t+1} | q)`` and
    ``log P(xi_o) = log sum_p alpha_{L-1}(p) = log sum_{xi_g} P(xi_o | xi_g) P(xi_g; theta)``
    (Eq. 3 summed over the ground truths, as the normalizer ``eta`` of Eq. 4 needs).

    Args:
        hmm: the pair-HMM (stationary ``[P, P]`` or time-indexed transitions, used through
            ``hmm.transition_at(t)``).
        batch: observed trajectories (:func:`rimeo_ppl.models.pair_hmm.observed_batch`);
            ragged lengths through ``batch.mask``.
        method: ``"auto"`` (rescaled probability space with an exact log-space fallback;
            module docs) or ``"log"`` (log-space ``logsumexp`` throughout).
        strict: raise a :class:`~rimeo_ppl.data.DataValidationError` (naming the
            trajectory and the first step where the filter's mass vanishes) for an
            impossible observation sequence; ``False`` returns ``-inf`` log-likelihood and
            zero filters for it instead.
    """
    _check_inputs(hmm, batch, method)
    em = _emissions(hmm, batch)
    ops = _TransitionOps(hmm)
    mask = batch.mask
    N, T = mask.shape
    if method == "log":
        redo = torch.ones(N, dtype=torch.bool)
        filtered = torch.zeros(N, T, hmm.num_pairs, dtype=em.log.dtype)
        log_c = torch.zeros(N, T, dtype=em.log.dtype)
    else:
        filtered, log_c, bad = _scaled_forward(hmm, em, mask, ops)
        redo = bad | em.dead.any(1)
    return _finish_forward(hmm, batch, em, ops, filtered, log_c, redo, strict)


def _scaled_forward(hmm: PairHMM, em: _Emissions, mask: torch.Tensor, ops: _TransitionOps):
    N, T = mask.shape
    init_shift = hmm.log_initial.detach().max()
    if not torch.isfinite(init_shift):
        init_shift = torch.zeros((), dtype=em.log.dtype)
    a = torch.exp(hmm.log_initial - init_shift).unsqueeze(0) * em.scaled[:, 0]
    bad = torch.zeros(N, dtype=torch.bool)
    filt, logc = [], []
    prev = None
    for t in range(T):
        if t > 0:
            a = ops.forward(t - 1, prev) * em.scaled[:, t]
            shift = ops.shift(t - 1)
        else:
            shift = init_shift
        real = mask[:, t]
        c = a.sum(-1)
        ok = c.detach() > RESCALE_FLOOR
        bad = bad | (real & ~ok)
        keep = real & ok
        c_safe = torch.where(keep, c, torch.ones_like(c))
        a_hat = a / c_safe[:, None]
        filt.append(torch.where(keep[:, None], a_hat, torch.zeros_like(a_hat)))
        logc.append(torch.where(keep, torch.log(c_safe) + shift + em.shift[:, t],
                                torch.zeros_like(c)))
        prev = a_hat if prev is None else torch.where(keep[:, None], a_hat, prev)
    return torch.stack(filt, 1), torch.stack(logc, 1), bad


def _finish_forward(hmm, batch, em, ops, filtered, log_c, redo, strict) -> FilterResult:
    mask = batch.mask
    log_alpha = torch.log(filtered) + torch.cumsum(log_c, 1)[..., None]
    log_alpha = log_alpha.masked_fill(~mask[..., None], _NEG_INF)
    loglik = log_c.sum(1)
    if redo.any():
        rows = redo.nonzero().squeeze(1)
        la, ll, first = _log_forward(hmm, em.log[rows], mask[rows])
        impossible = first >= 0
        if strict and impossible.any():
            i = int(impossible.nonzero()[0, 0])
            raise _impossible_error(hmm, batch, int(rows[i]), int(first[i]))
        lse = torch.logsumexp(la, -1, keepdim=True)
        f = torch.exp(la - lse.masked_fill(torch.isneginf(lse), 0.0))
        f = f.masked_fill(~mask[rows][..., None] | torch.isneginf(lse), 0.0)
        prev_lse = torch.cat([torch.zeros_like(lse[:, :1]), lse[:, :-1]], 1)
        lc = (lse - prev_lse).squeeze(-1)
        lc = torch.where(mask[rows], lc, torch.zeros_like(lc))
        lc = lc.masked_fill(torch.isnan(lc), _NEG_INF)  # after the mass has vanished
        log_alpha = _put_rows(log_alpha, rows, la)
        filtered = _put_rows(filtered, rows, f)
        log_c = _put_rows(log_c, rows, lc)
        loglik = _put_rows(loglik, rows, ll)
    return FilterResult(log_alpha, filtered, log_c, loglik, mask, redo.clone(), ops)


def _put_rows(x: torch.Tensor, rows: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Out-of-place ``x[rows] = values`` (keeps autograd intact)."""
    return x.index_put((rows,), values)


# ---------------------------------------------------------------------- backward
def backward_smoother(hmm: PairHMM, batch: ObservedBatch,
                      filtering: FilterResult | None = None, *,
                      method: str = "auto") -> SmootherResult:
    """Backward messages and smoothing marginals ``P(g_t = p | xi_o)``.

    ``beta_{L-1} = 1``, ``beta_t(p) = sum_q P(q | p) P(o_{t+1} | q) beta_{t+1}(q)`` and
    ``P(g_t = p | xi_o) = alpha_t(p) beta_t(p) / P(xi_o)``: the per-step marginals of the
    posterior ``P(xi_g | xi_o; theta) = eta P(xi_o | xi_g) P(xi_g; theta)`` of Eq. 4.

    ``filtering`` is the :func:`forward_filter` result for the same ``(hmm, batch)``
    (computed when omitted).  Trajectories whose scaled backward pass would lose mass to
    underflow are recomputed in log space (module docs).
    """
    if filtering is None:
        filtering = forward_filter(hmm, batch, method=method)
    else:
        _check_inputs(hmm, batch, method)
    em = _emissions(hmm, batch)
    ops = filtering._ops if filtering._ops is not None and filtering._ops.hmm is hmm \
        else _TransitionOps(hmm)
    mask = batch.mask
    N, T = mask.shape
    P = hmm.num_pairs
    redo = filtering.log_space.clone()
    if method == "log":
        redo[:] = True
    possible = ~torch.isneginf(filtering.log_likelihood)
    if redo.all():
        beta_s = torch.zeros(N, T, P, dtype=filtering.filtered.dtype)
        log_beta = torch.zeros_like(beta_s)
        marginals = torch.zeros_like(beta_s)
        bad = torch.zeros(N, dtype=torch.bool)
    else:
        beta_s, log_beta, marginals, bad = _scaled_backward(em, mask, ops, filtering.filtered)
        bad = ~redo & possible & bad
        redo = redo | bad
    if redo.any():
        rows = redo.nonzero().squeeze(1)
        E, m = em.log[rows], mask[rows]
        if bad.any():  # recompute the filter of these rows in log space as well
            la, ll, _ = _log_forward(hmm, E, m)
        else:
            la, ll = filtering.log_alpha[rows], filtering.log_likelihood[rows]
        lb = _log_backward(hmm, E, m)
        mg = _log_marginals(la, lb, ll, m)
        mg = mg.masked_fill(torch.isneginf(ll)[:, None, None], 0.0)
        log_beta = _put_rows(log_beta, rows, lb)
        marginals = _put_rows(marginals, rows, mg)
        beta_s = _put_rows(beta_s, rows, torch.zeros_like(beta_s[rows]))
    marginals = marginals.masked_fill(~possible[:, None, None], 0.0)
    return SmootherResult(log_beta, marginals, redo, beta_s)


def _scaled_backward(em: _Emissions, mask: torch.Tensor, ops: _TransitionOps,
                     filtered: torch.Tensor):
    N, T = mask.shape
    P = filtered.shape[-1]
    ones = torch.ones(N, P, dtype=filtered.dtype)
    b = ones
    log_d = torch.zeros(N, dtype=filtered.dtype)
    betas, log_ds = [b], [log_d]
    bad = torch.zeros(N, dtype=torch.bool)
    for t in range(T - 2, -1, -1):
        real_next = mask[:, t + 1]
        raw = ops.backward(t, em.scaled[:, t + 1] * b)
        r = raw.max(-1).values
        ok = r.detach() > RESCALE_FLOOR
        bad = bad | (real_next & ~ok)
        keep = real_next & ok
        r_safe = torch.where(keep, r, torch.ones_like(r))
        b = torch.where(keep[:, None], raw / r_safe[:, None], ones)
        log_d = torch.where(keep, log_d + torch.log(r_safe) + ops.shift(t) + em.shift[:, t + 1],
                            torch.zeros_like(log_d))
        betas.append(b)
        log_ds.append(log_d)
    beta_s = torch.stack(betas[::-1], 1)  # [N, T, P], max 1 per step
    log_beta = torch.log(beta_s) + torch.stack(log_ds[::-1], 1)[..., None]
    log_beta = log_beta.masked_fill(~mask[..., None], 0.0)
    prod = filtered * beta_s
    s = prod.sum(-1)
    ok = s.detach() > RESCALE_FLOOR
    bad = bad | (mask & ~ok).any(1)
    s_safe = torch.where(ok, s, torch.ones_like(s))
    marginals = (prod / s_safe[..., None]).masked_fill(~(mask & ok)[..., None], 0.0)
    return beta_s, log_beta, marginals, bad


# ---------------------------------------------------------------------- two-slice
def pairwise_marginals(hmm: PairHMM, batch: ObservedBatch, filtering: FilterResult,
                       smoothing: SmootherResult, t: int | None = None) -> torch.Tensor:
    """Two-slice marginals ``xi_t(p, q) = P(g_t = p, g_{t+1} = q | xi_o)``.

    ``xi_t(p, q) = alpha_t(p) P(q | p) P(o_{t+1} | q) beta_{t+1}(q) / P(xi_o)`` (the E-step
    quantity of EM).  Returns ``[N, P, P]`` for one ``t`` or ``[N, T - 1, P, P]`` for all
    (memory ``N T P^2``: prefer one ``t`` at a time, or :func:`expected_transition_counts`).
    Zero where ``t + 1`` is beyond a trajectory's end.
    """
    mask = batch.mask
    N, T = mask.shape
    if t is None:
        P = hmm.num_pairs
        if T < 2:
            return torch.zeros(N, 0, P, P, dtype=filtering.filtered.dtype)
        return torch.stack([pairwise_marginals(hmm, batch, filtering, smoothing, s)
                            for s in range(T - 1)], 1)
    if not 0 <= t < T - 1:
        raise MDPValidationError("t", f"expected 0 <= t < {T - 1}", value=t)
    em = _emissions(hmm, batch)
    ll = filtering.log_likelihood.masked_fill(torch.isneginf(filtering.log_likelihood), 0.0)
    lg = (filtering.log_alpha[:, t, :, None] + hmm.transition_at(t).unsqueeze(0)
          + (em.log[:, t + 1] + smoothing.log_beta[:, t + 1]).unsqueeze(1)
          - ll[:, None, None])
    valid = mask[:, t + 1] & ~torch.isneginf(filtering.log_likelihood)
    return torch.exp(lg).masked_fill(~valid[:, None, None], 0.0)


def expected_transition_counts(hmm: PairHMM, batch: ObservedBatch, filtering: FilterResult,
                               smoothing: SmootherResult,
                               weights: torch.Tensor | None = None) -> torch.Tensor:
    """``C(p, q) = sum_n w_n sum_t P(g_t = p, g_{t+1} = q | xi_o^n)``, ``[P, P]``.

    The pairwise marginals summed over trajectories (optionally weighted, ``[N]``) and time
    without materializing ``[N, T, P, P]``: on rescaled trajectories it is
    ``A_t * (alpha_hat_t / Z_t)^T (E_hat_{t+1} beta_hat_{t+1})`` per step, a ``[P, N] @ [N, P]``
    product; log-space trajectories go through :func:`pairwise_marginals`.
    """
    mask = batch.mask
    N, T = mask.shape
    P = hmm.num_pairs
    w = torch.ones(N, dtype=filtering.filtered.dtype) if weights is None else weights
    possible = ~torch.isneginf(filtering.log_likelihood)
    logsp = smoothing.log_space | filtering.log_space
    em = _emissions(hmm, batch)
    ops = filtering._ops if filtering._ops is not None and filtering._ops.hmm is hmm \
        else _TransitionOps(hmm)
    total = torch.zeros(P, P, dtype=filtering.filtered.dtype)
    scaled_rows = ~logsp & possible
    beta_s = smoothing._scaled_beta
    for t in range(T - 1):
        valid = mask[:, t + 1]
        if scaled_rows.any() and beta_s is not None:
            rows = scaled_rows & valid
            a = filtering.filtered[:, t] * (w * rows)[:, None]
            v = em.scaled[:, t + 1] * beta_s[:, t + 1]
            z = (ops.forward(t, filtering.filtered[:, t]) * v).sum(-1)
            z = torch.where(rows & (z > 0), z, torch.ones_like(z))
            A = ops._get(t)[0]
            total = total + A * ((a / z[:, None]).t() @ v)
        if (logsp & possible & valid).any():
            rows = (logsp & possible & valid).nonzero().squeeze(1)
            sub = ObservedBatch(batch.pairs[rows], mask[rows], batch.lengths[rows],
                                batch.confidence[rows], batch.scale[rows])
            f_sub = FilterResult(filtering.log_alpha[rows], filtering.filtered[rows],
                                 filtering.log_normalizers[rows],
                                 filtering.log_likelihood[rows], mask[rows],
                                 filtering.log_space[rows])
            s_sub = SmootherResult(smoothing.log_beta[rows], smoothing.pair_marginals[rows],
                                   smoothing.log_space[rows])
            xi = pairwise_marginals(hmm, sub, f_sub, s_sub, t)
            total = total + (xi * w[rows][:, None, None]).sum(0)
    return total


# ---------------------------------------------------------------------- sampling
def ffbs_sample(hmm: PairHMM, batch: ObservedBatch, filtering: FilterResult,
                num_samples: int, generator: torch.Generator | None = None
                ) -> PosteriorSamples:
    """Exact posterior samples of the ground truth by forward-filter backward-sample.

    ``g_{L-1} ~ P(g_{L-1} | xi_o) = alpha_{L-1}``, then backwards
    ``g_t ~ P(g_t | g_{t+1}, o_{0:t}) ∝ alpha_t(g_t) P(g_{t+1} | g_t)``: joint draws from
    ``P(xi_g | xi_o; theta)`` of Eq. 4 (what the paper approximates with MCMC, Section 5.1).
    Each step draws all ``M x N`` categorical variables at once by the Gumbel-max trick in
    log space (no underflow); deterministic for a seeded ``generator``.
    """
    if int(num_samples) <= 0:
        raise MDPValidationError("num_samples", "must be positive", value=num_samples)
    if torch.isneginf(filtering.log_likelihood).any():
        n = int(torch.isneginf(filtering.log_likelihood).nonzero()[0, 0])
        raise DataValidationError(f"trajectories[{n}]", "cannot sample the posterior of an "
                                  "impossible observation sequence (log-likelihood -inf)")
    M = int(num_samples)
    mask = batch.mask
    N, T = mask.shape
    P = hmm.num_pairs
    lengths = mask.sum(1)
    la = filtering.log_alpha.detach()
    tiny = torch.finfo(la.dtype).tiny
    out = torch.full((M, N, T), -1, dtype=torch.long)
    nxt = None
    for t in range(T - 1, -1, -1):
        logw = la[:, t].unsqueeze(0).expand(M, N, P)
        if nxt is not None:
            cond = (t < lengths - 1)[None, :, None]
            col = hmm.transition_at(t).detach().t()[nxt.clamp_min(0)]  # [M, N, P]
            logw = torch.where(cond, logw + col, logw)
        u = torch.rand(M, N, P, dtype=la.dtype, generator=generator).clamp_min(tiny)
        g = torch.argmax(logw - torch.log(-torch.log(u)), dim=-1)
        g = torch.where((t < lengths)[None, :], g, torch.full_like(g, -1))
        out[:, :, t] = g
        nxt = g
    pairs = hmm.pairs
    safe = out.clamp_min(0)
    states = torch.where(out >= 0, pairs[safe, 0], -1)
    actions = torch.where(out >= 0, pairs[safe, 1], -1)
    return PosteriorSamples(out, states, actions, lengths)


# ---------------------------------------------------------------------- Eq. 9
def _discounts(hmm: PairHMM, T: int) -> torch.Tensor:
    return hmm.discount ** torch.arange(T, dtype=hmm.features.dtype)


def posterior_feature_expectations(hmm: PairHMM, batch: ObservedBatch,
                                   pair_marginals: torch.Tensor) -> FeatureExpectations:
    """Exact posterior feature expectations (Eq. 4 / Eq. 9).

    ``phi_hat_n = scale_n sum_{xi_g} P(xi_g | xi_o^n; theta) f(xi_g)
    = scale_n sum_t gamma^t sum_p P(g_t = p | xi_o^n) phi(p)`` by linearity of
    ``f(xi) = sum_t gamma^t phi(s_t, a_t)``; ``scale_n`` is ``batch.scale``
    (:func:`rimeo_ppl.planning.trajectory_feature_scale`: 1 for a finite horizon, the
    infinite-horizon rescaling of a short demonstration otherwise).  ``mean`` averages
    over the observed trajectories, ``1/|Xi_d| sum_{xi_o}`` of Eq. 9.
    """
    T = pair_marginals.shape[1]
    disc = _discounts(hmm, T)
    per = torch.einsum("ntp,t,pk->nk", pair_marginals, disc, hmm.features)
    per = per * batch.scale[:, None]
    return FeatureExpectations(per, per.mean(0))


def sample_feature_counts(hmm: PairHMM, batch: ObservedBatch,
                          samples: PosteriorSamples) -> torch.Tensor:
    """Scaled discounted feature counts ``scale_n f(xi_g)`` of each draw: ``[M, N, K]``."""
    T = samples.pairs.shape[-1]
    disc = _discounts(hmm, T)
    phi = hmm.features[samples.pairs.clamp_min(0)]  # [M, N, T, K]
    phi = phi * (samples.pairs >= 0).unsqueeze(-1)
    return torch.einsum("mntk,t->mnk", phi, disc) * batch.scale[None, :, None]


def sampled_feature_expectations(hmm: PairHMM, batch: ObservedBatch,
                                 samples: PosteriorSamples) -> FeatureExpectations:
    """Monte Carlo estimate of Eq. 9 from FFBS draws (the paper samples ``xi_g``, Sec. 5.1).

    ``per_trajectory`` averages the draws; ``standard_error`` is the standard error of
    ``mean`` across the ``M`` independent draws.
    """
    counts = sample_feature_counts(hmm, batch, samples)  # [M, N, K]
    per = counts.mean(0)
    per_draw = counts.mean(1)  # [M, K]
    M = counts.shape[0]
    se = per_draw.std(0, correction=1) / M ** 0.5 if M > 1 else None
    return FeatureExpectations(per, per.mean(0), M, se)


# ---------------------------------------------------------------------- bundle
@dataclass(frozen=True, eq=False)
class GroundTruthPosterior:
    """The exact posterior ``P(xi_g | xi_o; theta)`` (Eq. 4) of a batch of trajectories.

    Attributes:
        hmm: the pair-HMM it was computed on (built once).
        batch: the observed trajectories as pair indices.
        filtering: :class:`FilterResult`.
        smoothing: :class:`SmootherResult`.
        num_states, num_actions: the MDP's sizes (for :attr:`marginals`).
    """

    hmm: PairHMM
    batch: ObservedBatch
    filtering: FilterResult
    smoothing: SmootherResult
    num_states: int
    num_actions: int

    @property
    def pair_marginals(self) -> torch.Tensor:
        """``[N, T, P]`` ``P(g_t = p | xi_o)`` (0 on padded steps)."""
        return self.smoothing.pair_marginals

    @cached_property
    def marginals(self) -> torch.Tensor:
        """``[N, T, S, A]`` ``P(g_t = (s, a) | xi_o)`` (0 on padded steps, invalid pairs)."""
        N, T, P = self.pair_marginals.shape
        S, A = self.num_states, self.num_actions
        flat = self.hmm.pairs[:, 0] * A + self.hmm.pairs[:, 1]
        out = torch.zeros(N, T, S * A, dtype=self.pair_marginals.dtype)
        out = out.index_copy(2, flat, self.pair_marginals)
        return out.reshape(N, T, S, A)

    @property
    def log_likelihood(self) -> torch.Tensor:
        """``[N]`` exact ``log P(xi_o | theta, observation model)`` (Eq. 3 summed over
        ``xi_g``)."""
        return self.filtering.log_likelihood

    def sample(self, num_samples: int, generator: torch.Generator | None = None
               ) -> PosteriorSamples:
        """Exact FFBS draws, ``pairs`` ``[num_samples, N, T]`` (:func:`ffbs_sample`)."""
        return ffbs_sample(self.hmm, self.batch, self.filtering, num_samples, generator)

    def feature_expectations(self) -> FeatureExpectations:
        """Exact Eq. 9 (:func:`posterior_feature_expectations`)."""
        return posterior_feature_expectations(self.hmm, self.batch, self.pair_marginals)

    def sampled_feature_expectations(self, num_samples: int | None = None,
                                     generator: torch.Generator | None = None,
                                     samples: PosteriorSamples | None = None
                                     ) -> FeatureExpectations:
        """Eq. 9 estimated from FFBS draws (given ``samples``, or ``num_samples`` new ones)."""
        if samples is None:
            if num_samples is None:
                raise MDPValidationError("num_samples", "give num_samples or samples")
            samples = self.sample(num_samples, generator)
        return sampled_feature_expectations(self.hmm, self.batch, samples)

    def pairwise(self, t: int | None = None) -> torch.Tensor:
        """Two-slice marginals, ``[N, P, P]`` at step ``t`` or ``[N, T - 1, P, P]``
        (computed on demand; :func:`pairwise_marginals`)."""
        return pairwise_marginals(self.hmm, self.batch, self.filtering, self.smoothing, t)

    def expected_transition_counts(self, weights: torch.Tensor | None = None) -> torch.Tensor:
        """``[P, P]`` pairwise marginals summed over trajectories and time."""
        return expected_transition_counts(self.hmm, self.batch, self.filtering,
                                          self.smoothing, weights)


def posterior_from_hmm(hmm: PairHMM, batch: ObservedBatch, num_states: int,
                       num_actions: int, *, method: str = "auto") -> GroundTruthPosterior:
    """:class:`GroundTruthPosterior` from an already built pair-HMM and batch."""
    filtering = forward_filter(hmm, batch, method=method)
    smoothing = backward_smoother(hmm, batch, filtering, method=method)
    extra = smoothing.log_space & ~filtering.log_space
    if extra.any():  # the backward pass fell back to log space: so does the filter there
        filtering = _finish_forward(hmm, batch, _emissions(hmm, batch), filtering._ops,
                                    filtering.filtered, filtering.log_normalizers,
                                    smoothing.log_space, strict=True)
    return GroundTruthPosterior(hmm, batch, filtering, smoothing, int(num_states),
                                int(num_actions))


def ground_truth_posterior(mdp: TabularMDP, policy: torch.Tensor,
                           obs_model: ObservationModel,
                           trajectories: Sequence[Trajectory], *,
                           method: str = "auto") -> GroundTruthPosterior:
    """Exact posterior over the ground truth of observed trajectories (Eqs. 3, 4, 9).

    Builds the pair-HMM of ``(mdp, policy, obs_model)`` once
    (:func:`rimeo_ppl.models.pair_hmm.pair_hmm`; ``policy`` ``[S, A]`` or time-indexed
    ``[H, S, A]``), validates the observations (:func:`~rimeo_ppl.models.pair_hmm.
    observed_batch`: a pair outside the valid pairs raises a
    :class:`~rimeo_ppl.data.DataValidationError` naming the trajectory and step) and runs
    forward-backward.  An observation sequence with zero probability under every ground
    truth raises a :class:`~rimeo_ppl.data.DataValidationError` naming the trajectory and
    the first step where the filter's mass vanishes.
    """
    batch = observed_batch(mdp, trajectories)
    hmm = pair_hmm(mdp, policy, obs_model)
    return posterior_from_hmm(hmm, batch, mdp.num_states, mdp.num_actions, method=method)

