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
step, the backward messages to a maximum of one, and the initial and transition
log-matrices and each observation's emission column are shifted by their maxima before
exponentiation, so nothing overflows and the log-likelihood is accumulated from the logs
of the normalizers and shifts.  This turns each step into one matrix product (a sparse
CSR product when the pair chain is sparse, as it is for real MDPs) instead of a
``logsumexp`` over ``[N, P, P]``: one to three orders of magnitude faster
(``benchmarks/posterior.py``).  The recursions keep one column per trajectory
(``[P, N]`` per step, time-major buffers written in place); when gradients are needed
(a policy or observation-model parameter with ``requires_grad``) the same recursion runs
out of place, so the log-likelihood and marginals are differentiable.

The rescaled path is exact as long as no normalizer becomes tiny: every trajectory for
which a forward normalizer, a backward normalizer or a smoothing normalizer falls below
``RESCALE_FLOOR`` (1e-100; probability could then have been lost to underflow) is
recomputed entirely in log space (``logsumexp``), which is also what ``method="log"``
does for every trajectory.  On the rescaled path, entries smaller than about 1e-308
relative to their step's total are exact zeros (``-inf`` in ``log_alpha``/``log_beta``).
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
#: recomputation of that trajectory (probability lost to underflow, entries below ~1e-308
#: of a step total >= 1e-100, is then a relative ~P * 1e-208 at most).
RESCALE_FLOOR = 1e-100
#: Use a sparse (CSR) transition operator when at most this fraction of the ``[P, P]``
#: entries is non-zero and ``P >= SPARSE_MIN_PAIRS``.
SPARSE_MAX_DENSITY = 0.1
SPARSE_MIN_PAIRS = 128
_METHODS = ("auto", "log")
_NEG_INF = float("-inf")


# ---------------------------------------------------------------------- samples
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
    if bool((t < float("inf")).all()):  # one pass: False for NaN and +inf
        return
    bad = torch.isnan(t) | (t == float("inf"))
    if bad.any():
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise MDPValidationError(name, "must be log-probabilities (finite or -inf)", idx,
                                 float(t[idx]))


def _check_inputs(hmm: PairHMM, batch: ObservedBatch, method: str) -> None:
    if method not in _METHODS:
        raise MDPValidationError("method", f"expected one of {_METHODS}", value=method)
    P = hmm.num_pairs
    shapes = {"log_initial": ((P,),), "log_emission": ((P, P),),
              "log_transition": ((P, P), (None, P, P))}
    for name, allowed in shapes.items():
        x = getattr(hmm, name)
        if not any(x.dim() == len(a) and all(d is None or d == e for d, e in zip(a, x.shape))
                   for a in allowed):
            want = " or ".join(str(a).replace("None", "H - 1") for a in allowed)
            raise MDPValidationError(f"hmm.{name}", f"expected shape {want} (no batch "
                                     "dimensions)", value=tuple(x.shape))
        _check_log_tensor(x.detach(), f"hmm.{name}")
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
    """Per-step emissions of a batch, rescaled: ``P(o_t^n | g_t = p) / shift``.

    The shift of an observation ``o`` is the column maximum ``max_g P(o | g)`` of the
    emission matrix, so the rescaled emissions have maximum 1 at every real step; padded
    steps are all ones (no observation).  ``cols`` is stored time-major and transposed,
    ``[T, P, N]`` (the layout of the recursions); ``scaled`` is its ``[N, T, P]`` view.
    ``log_shift`` is ``[N, T]`` (0 on padded steps and where no pair can emit the
    observation: ``dead``).
    """

    cols: torch.Tensor
    log_shift: torch.Tensor
    dead: torch.Tensor
    log_emission: torch.Tensor
    pairs: torch.Tensor
    mask: torch.Tensor
    log_evidence: torch.Tensor | None = None

    @property
    def scaled(self) -> torch.Tensor:
        return self.cols.permute(2, 0, 1)

    def log_rows(self, rows: torch.Tensor | None = None) -> torch.Tensor:
        """``log P(o_t | g_t = p)`` (plus the batch's per-step evidence) ``[n, T, P]`` for
        the given rows (0 on padded steps)."""
        pairs = self.pairs if rows is None else self.pairs[rows]
        mask = self.mask if rows is None else self.mask[rows]
        out = self.log_emission.t()[pairs]
        if self.log_evidence is not None:
            out = out + (self.log_evidence if rows is None else self.log_evidence[rows])
        return out.masked_fill(~mask[..., None], 0.0)


def _emissions(hmm: PairHMM, batch: ObservedBatch) -> _Emissions:
    LE = hmm.log_emission  # [P_g, P_o]
    P = LE.shape[0]
    col = LE.amax(0)  # [P_o]
    dead_col = torch.isneginf(col)
    shift_col = torch.where(dead_col, torch.zeros_like(col), col)
    table = torch.exp(LE - shift_col.unsqueeze(0)).t()  # [P_o, P_g], max 1 per row
    mask = batch.mask
    idx = batch.pairs
    if not bool(mask.all()):  # padded steps read an extra all-ones row
        table = torch.cat([table, torch.ones(1, P, dtype=table.dtype)], 0)
        shift_col = torch.cat([shift_col, shift_col.new_zeros(1)])
        dead_col = torch.cat([dead_col, dead_col.new_zeros(1)])
        idx = torch.where(mask, idx, P)
    N, T = idx.shape
    rows = table.contiguous().index_select(0, idx.t().reshape(-1))  # [T * N, P]
    log_shift = shift_col[idx]
    ev = batch.log_evidence
    if ev is not None:  # extra per-step evidence, rescaled to a maximum of 1 per step
        ev_max = ev.amax(-1)  # [N, T], finite
        rows = rows * torch.exp(ev - ev_max.unsqueeze(-1)).transpose(0, 1).reshape(-1, P)
        log_shift = log_shift + torch.where(mask, ev_max, torch.zeros_like(ev_max))
    cols = rows.reshape(T, N, P).transpose(1, 2).contiguous()  # [T, P, N]
    return _Emissions(cols, log_shift, dead_col[idx], LE, batch.pairs, mask, ev)


# ---------------------------------------------------------------------- transitions
class _TransitionOps:
    """Rescaled transition operators ``A_t = exp(log_transition_t - shift_t)``, lazily.

    Column form (the recursions keep one column per trajectory): ``fwd(t, X) = A_t^T X``
    and ``bwd(t, Y) = A_t Y`` for ``X, Y [P, N]``; row form ``forward(t, x) = x @ A_t``.
    ``A_t`` maps step ``t`` to ``t + 1`` and ``shift_t`` is its largest log-entry.  Sparse
    CSR products when ``A_t`` is sparse (and nothing needs gradients), dense matmuls
    otherwise.  A stationary chain builds its operator once.
    """

    def __init__(self, hmm: PairHMM):
        self.hmm = hmm
        self._cache: dict[int, tuple] = {}
        self._log_t: dict[int, torch.Tensor] = {}

    def _get(self, t: int):
        key = t if self.hmm.time_indexed else 0
        if key not in self._cache:
            LT = self.hmm.transition_at(t)
            shift = LT.detach().max()
            if not torch.isfinite(shift):
                shift = torch.zeros((), dtype=LT.dtype)
            P = LT.shape[-1]
            A = sparse = None
            if P >= SPARSE_MIN_PAIRS and not LT.requires_grad:
                sparse = _sparse_pair(LT, shift)
            if sparse is None:
                A = torch.exp(LT - shift)
            self._cache[key] = (A, shift, sparse)
        return self._cache[key]

    def matrix(self, t: int) -> torch.Tensor:
        """The dense ``A_t``."""
        A, shift, sparse = self._get(t)
        if A is None:
            key = t if self.hmm.time_indexed else 0
            A = torch.exp(self.hmm.transition_at(t) - shift)
            self._cache[key] = (A, shift, sparse)
        return A

    def shift(self, t: int) -> torch.Tensor:
        return self._get(t)[1]

    def shifts(self, n: int) -> torch.Tensor:
        """``[n]`` the shifts of ``A_0, ..., A_{n-1}``."""
        if n == 0:
            return torch.zeros(0, dtype=self.hmm.log_initial.dtype)
        if not self.hmm.time_indexed:
            return self.shift(0).expand(n)
        return torch.stack([self.shift(t) for t in range(n)])

    def log_columns(self, t: int) -> torch.Tensor:
        """``log_transition_t^T`` as a contiguous ``[P, P]`` (rows: the next pair)."""
        key = t if self.hmm.time_indexed else 0
        if key not in self._log_t:
            self._log_t[key] = self.hmm.transition_at(t).detach().t().contiguous()
        return self._log_t[key]

    def fwd(self, t: int, X: torch.Tensor) -> torch.Tensor:
        A, _, sparse = self._get(t)
        return A.t() @ X if sparse is None else sparse[0] @ X

    def bwd(self, t: int, Y: torch.Tensor) -> torch.Tensor:
        A, _, sparse = self._get(t)
        return A @ Y if sparse is None else sparse[1] @ Y

    def forward(self, t: int, x: torch.Tensor) -> torch.Tensor:
        return self.fwd(t, x.t()).t()


def _sparse_pair(LT: torch.Tensor, shift: torch.Tensor):
    """CSR forms of ``A^T`` and ``A`` (``A = exp(LT - shift)``) if ``A`` is sparse enough,
    built straight from the finite entries of the log-matrix (no dense CSR conversion)."""
    P = LT.shape[-1]
    finite = LT > _NEG_INF
    nnz = int(finite.sum())
    if nnz > SPARSE_MAX_DENSITY * P * P:
        return None
    rows, cols = finite.nonzero(as_tuple=True)  # row-major order
    vals = torch.exp(LT[rows, cols] - shift)
    order = torch.argsort(cols * P + rows)  # column-major order: the rows of A^T
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # sparse CSR support is "beta"
        a = torch.sparse_csr_tensor(_crow(rows, P), cols, vals, (P, P))
        at = torch.sparse_csr_tensor(_crow(cols[order], P), rows[order], vals[order], (P, P))
    return at, a


def _crow(sorted_rows: torch.Tensor, P: int) -> torch.Tensor:
    counts = torch.bincount(sorted_rows, minlength=P)
    return torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])


def _fast(*tensors: torch.Tensor) -> bool:
    """In-place buffers are fine unless autograd has to see the recursion."""
    return not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))


def _ops_for(hmm: PairHMM, filtering: FilterResult | None) -> _TransitionOps:
    if filtering is not None and filtering._ops is not None and filtering._ops.hmm is hmm:
        return filtering._ops
    return _TransitionOps(hmm)


def _emissions_for(hmm: PairHMM, batch: ObservedBatch,
                   filtering: FilterResult | None) -> _Emissions:
    em = None if filtering is None else filtering._em
    if (em is not None and em.log_emission is hmm.log_emission and em.pairs is batch.pairs
            and em.log_evidence is batch.log_evidence):
        return em
    return _emissions(hmm, batch)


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


def _filter_from_log(log_alpha: torch.Tensor, mask: torch.Tensor):
    """``filtered`` and ``log_normalizers`` from exact log-alphas (``-inf`` safe)."""
    lse = torch.logsumexp(log_alpha, -1, keepdim=True)  # [n, T, 1]
    gone = torch.isneginf(lse)
    f = torch.exp(log_alpha - lse.masked_fill(gone, 0.0))
    f = f.masked_fill(~mask[..., None] | gone, 0.0)
    prev = torch.cat([torch.zeros_like(lse[:, :1]), lse[:, :-1]], 1)
    lc = (lse - prev.masked_fill(torch.isneginf(prev), 0.0)).squeeze(-1)
    lc = torch.where(mask, lc, torch.zeros_like(lc))
    return f, lc


# ---------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class FilterResult:
    """Forward filtering of a batch of observed trajectories.

    Attributes:
        filtered: ``[N, T, P]`` ``P(g_t = p | o_{0:t})`` (0 on padded steps).
        log_normalizers: ``[N, T]`` ``log P(o_t | o_{0:t-1})`` (0 on padded steps); they
            sum to ``log_likelihood``.
        log_likelihood: ``[N]`` the exact marginal ``log P(xi_o)`` of each observed
            trajectory: Eq. 3 summed over all ground truths, weighted by the pair chain.
        mask: ``[N, T]`` True on real steps.
        log_space: ``[N]`` True where the trajectory was computed by the log-space
            recursion (``method="log"`` or the underflow fallback).
        log_alpha: ``[N, T, P]`` ``log P(g_t = p, o_{0:t})`` (``-inf`` on padded steps);
            a lazily computed property.
    """

    filtered: torch.Tensor
    log_normalizers: torch.Tensor
    log_likelihood: torch.Tensor
    mask: torch.Tensor
    log_space: torch.Tensor
    _log_alpha_rows: tuple | None = field(default=None, repr=False)
    _ops: _TransitionOps | None = field(default=None, repr=False)
    _em: _Emissions | None = field(default=None, repr=False)

    @cached_property
    def _log_alpha_time_major(self) -> torch.Tensor:
        """``log_alpha`` as a contiguous ``[T, N, P]`` (for sampling), detached."""
        return self.log_alpha.detach().transpose(0, 1).contiguous()

    @cached_property
    def log_alpha(self) -> torch.Tensor:
        la = torch.log(self.filtered) + torch.cumsum(self.log_normalizers, 1).unsqueeze(-1)
        la = la.masked_fill(~self.mask[..., None], _NEG_INF)
        if self._log_alpha_rows is not None:
            la = _put_rows(la, *self._log_alpha_rows)
        return la


@dataclass(frozen=True, eq=False)
class SmootherResult:
    """Backward pass and smoothing marginals.

    Attributes:
        pair_marginals: ``[N, T, P]`` ``P(g_t = p | xi_o)`` (0 on padded steps).
        log_space: ``[N]`` True where the log-space recursion was used.
        log_beta: ``[N, T, P]`` ``log P(o_{t+1:L-1} | g_t = p)`` (0 on the last real step
            and on padded steps); a lazily computed property.
    """

    pair_marginals: torch.Tensor
    log_space: torch.Tensor
    mask: torch.Tensor = field(repr=False, default=None)  # type: ignore[assignment]
    _beta: torch.Tensor | None = field(default=None, repr=False)  # max 1 per step
    _log_beta_shift: torch.Tensor | None = field(default=None, repr=False)  # [N, T]
    _log_beta_rows: tuple | None = field(default=None, repr=False)

    @cached_property
    def log_beta(self) -> torch.Tensor:
        lb = torch.log(self._beta) + self._log_beta_shift.unsqueeze(-1)
        lb = lb.masked_fill(~self.mask[..., None], 0.0)
        if self._log_beta_rows is not None:
            lb = _put_rows(lb, *self._log_beta_rows)
        return lb


def _put_rows(x: torch.Tensor, rows: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Out-of-place ``x[rows] = values`` (keeps autograd intact)."""
    return x.index_put((rows,), values)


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
    N, T = batch.mask.shape
    if method == "log":
        filtered = torch.zeros(N, T, hmm.num_pairs, dtype=em.scaled.dtype)
        log_c = torch.zeros(N, T, dtype=em.scaled.dtype)
        redo = torch.ones(N, dtype=torch.bool)
    else:
        filtered, log_c, bad = _scaled_forward(hmm, em, batch.mask, ops)
        redo = bad | em.dead.any(1)
    return _finish_forward(hmm, batch, em, ops, filtered, log_c, redo, strict)


def _scaled_forward(hmm: PairHMM, em: _Emissions, mask: torch.Tensor, ops: _TransitionOps):
    """Rescaled forward pass: ``filtered [N, T, P]``, ``log c [N, T]``, bad rows ``[N]``.

    One column per trajectory (``[P, N]`` per step).  Padded steps (all-ones emissions)
    simply propagate the filter; columns are independent, so a trajectory whose normalizer
    vanishes (possibly NaN afterwards) is flagged and replaced by the caller without
    touching the others.
    """
    N, T = mask.shape
    E = em.cols  # [T, P, N]
    init_shift = hmm.log_initial.detach().max()
    if not torch.isfinite(init_shift):
        init_shift = torch.zeros((), dtype=E.dtype)
    init = torch.exp(hmm.log_initial - init_shift).unsqueeze(-1)  # [P, 1]
    if _fast(hmm.log_initial, hmm.log_transition, E):
        buf = torch.empty_like(E)
        c = torch.empty(T, N, dtype=E.dtype)
        for t in range(T):
            f = buf[t]
            torch.mul(init if t == 0 else ops.fwd(t - 1, buf[t - 1]), E[t], out=f)
            torch.sum(f, 0, out=c[t])
            f.div_(c[t])
    else:
        cols, norms = [], []
        for t in range(T):
            a = (init if t == 0 else ops.fwd(t - 1, cols[-1])) * E[t]
            norms.append(a.sum(0))
            cols.append(a / norms[-1])
        buf, c = torch.stack(cols), torch.stack(norms)
    c = c.t()  # [N, T]
    shifts = torch.cat([init_shift.reshape(1), ops.shifts(T - 1)])
    ok = c.detach() > RESCALE_FLOOR  # False for NaN
    bad = (mask & ~ok).any(1)
    keep = mask & ok
    log_c = torch.where(keep, torch.log(torch.where(keep, c, torch.ones_like(c)))
                        + shifts.unsqueeze(0) + em.log_shift, torch.zeros_like(c))
    filtered = buf.permute(2, 0, 1)  # [N, T, P] view of [T, P, N]
    if not bool(mask.all()):
        filtered = torch.where(mask.unsqueeze(-1), filtered, torch.zeros_like(filtered))
    return filtered, log_c, bad


def _finish_forward(hmm, batch, em, ops, filtered, log_c, redo, strict) -> FilterResult:
    """Replace the rows in ``redo`` by the log-space recursion; raise if impossible."""
    mask = batch.mask
    rows_la = None
    if redo.any():
        rows = redo.nonzero().squeeze(1)
        la, ll, first = _log_forward(hmm, em.log_rows(rows), mask[rows])
        impossible = first >= 0
        if strict and impossible.any():
            i = int(impossible.nonzero()[0, 0])
            raise _impossible_error(hmm, batch, int(rows[i]), int(first[i]))
        f, lc = _filter_from_log(la, mask[rows])
        filtered = _put_rows(filtered, rows, f)
        log_c = _put_rows(log_c, rows, lc)
        rows_la = (rows, la)
        loglik = _put_rows(log_c.sum(1), rows, ll)
    else:
        loglik = log_c.sum(1)
    return FilterResult(filtered, log_c, loglik, mask, redo.clone(), rows_la, ops, em)


# ---------------------------------------------------------------------- backward
def backward_smoother(hmm: PairHMM, batch: ObservedBatch,
                      filtering: FilterResult | None = None, *,
                      method: str = "auto") -> SmootherResult:
    """Backward messages and smoothing marginals ``P(g_t = p | xi_o)``.

    ``beta_{L-1} = 1``, ``beta_t(p) = sum_q P(q | p) P(o_{t+1} | q) beta_{t+1}(q)`` and
    ``P(g_t = p | xi_o) = alpha_t(p) beta_t(p) / P(xi_o)``: the per-step marginals of the
    posterior ``P(xi_g | xi_o; theta) = eta P(xi_o | xi_g) P(xi_g; theta)`` of Eq. 4.

    ``filtering`` is the :func:`forward_filter` result for the same ``(hmm, batch)``
    (computed when omitted).  Trajectories whose scaled backward pass could lose mass to
    underflow are recomputed in log space (module docs).
    """
    if filtering is None:
        filtering = forward_filter(hmm, batch, method=method)
    else:
        _check_inputs(hmm, batch, method)
    em = _emissions_for(hmm, batch, filtering)
    ops = _ops_for(hmm, filtering)
    mask = batch.mask
    N, T = mask.shape
    P = hmm.num_pairs
    redo = filtering.log_space.clone()
    if method == "log":
        redo[:] = True
    possible = ~torch.isneginf(filtering.log_likelihood)
    if bool(redo.all()):
        beta = torch.ones(N, T, P, dtype=filtering.filtered.dtype)
        shift = torch.zeros(N, T, dtype=beta.dtype)
        marginals = torch.zeros_like(beta)
        bad = torch.zeros(N, dtype=torch.bool)
    else:
        beta, shift, marginals, bad = _scaled_backward(em, mask, ops, filtering.filtered)
        bad = ~redo & possible & bad
        redo = redo | bad
    rows_lb = None
    if redo.any():
        rows = redo.nonzero().squeeze(1)
        E, m = em.log_rows(rows), mask[rows]
        if bad.any():  # recompute the filter of these rows in log space as well
            la, ll, _ = _log_forward(hmm, E, m)
        else:
            la, ll = filtering.log_alpha[rows], filtering.log_likelihood[rows]
        lb = _log_backward(hmm, E, m)
        lg = la + lb - ll.masked_fill(torch.isneginf(ll), 0.0)[:, None, None]
        mg = torch.exp(lg).masked_fill(~m[..., None] | torch.isneginf(ll)[:, None, None], 0.0)
        marginals = _put_rows(marginals, rows, mg)
        beta = _put_rows(beta, rows, torch.ones_like(lb))
        shift = _put_rows(shift, rows, torch.zeros_like(lb[..., 0]))
        rows_lb = (rows, lb)
    return SmootherResult(marginals, redo, mask, beta, shift, rows_lb)


def _scaled_backward(em: _Emissions, mask: torch.Tensor, ops: _TransitionOps,
                     filtered: torch.Tensor):
    """Rescaled backward pass (messages normalized to a maximum of 1) and marginals."""
    N, T = mask.shape
    E = em.cols  # [T, P, N]
    P = E.shape[1]
    ragged = not bool(mask.all())
    reset = (torch.arange(T)[:, None] >= (mask.sum(1) - 1)[None, :]) if ragged else None
    fast = _fast(ops.hmm.log_transition, E, filtered)
    if fast:
        buf = torch.empty_like(E)
        buf[T - 1] = 1.0
        r = torch.empty(max(T - 1, 0), N, dtype=E.dtype)
        for t in range(T - 2, -1, -1):
            raw = ops.bwd(t, E[t + 1] * buf[t + 1])
            torch.amax(raw, 0, out=r[t])
            torch.div(raw, r[t], out=buf[t])
            if ragged:
                buf[t].masked_fill_(reset[t], 1.0)
    else:
        ones = torch.ones(P, N, dtype=E.dtype)
        cols, norms = [ones], []
        for t in range(T - 2, -1, -1):
            raw = ops.bwd(t, E[t + 1] * cols[-1])
            norms.append(raw.amax(0))
            b = raw / norms[-1]
            cols.append(torch.where(reset[t], ones, b) if ragged else b)
        buf = torch.stack(cols[::-1])
        r = torch.stack(norms[::-1]) if T > 1 else torch.zeros(0, N, dtype=E.dtype)
    beta = buf.permute(2, 0, 1)  # [N, T, P] view, max 1 per step
    r = r.t()  # [N, T - 1]: normalizer of step t
    nxt = mask[:, 1:]
    ok = r.detach() > RESCALE_FLOOR
    bad = (nxt & ~ok).any(1)
    keep = nxt & ok
    step = torch.where(keep, torch.log(torch.where(keep, r, torch.ones_like(r)))
                       + ops.shifts(T - 1).unsqueeze(0) + em.log_shift[:, 1:],
                       torch.zeros_like(r))
    # log beta_t = log b_t + sum_{u >= t} step_u (a reverse cumulative sum)
    shift = torch.flip(torch.cumsum(torch.flip(step, [1]), 1), [1])
    shift = torch.cat([shift, torch.zeros(N, 1, dtype=shift.dtype)], 1)
    prod = filtered.permute(1, 2, 0) * buf  # [T, P, N], the layout of the buffers
    s = prod.sum(1).t()  # [N, T]
    ok = s.detach() > RESCALE_FLOOR
    bad = bad | (mask & ~ok).any(1)
    s_safe = torch.where(mask & ok, s, torch.ones_like(s)).t().unsqueeze(1)  # [T, 1, N]
    marginals = (prod.div_(s_safe) if fast else prod / s_safe).permute(2, 0, 1)
    return beta, shift, marginals, bad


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
    if t is not None and not 0 <= t < T - 1:
        raise MDPValidationError("t", f"expected 0 <= t < {T - 1}", value=t)
    E = _emissions_for(hmm, batch, filtering).log_rows()
    args = (hmm, E, filtering.log_alpha, smoothing.log_beta, filtering.log_likelihood, mask)
    if t is not None:
        return _pairwise_log(*args, t)
    if T < 2:
        P = hmm.num_pairs
        return torch.zeros(N, 0, P, P, dtype=filtering.filtered.dtype)
    return torch.stack([_pairwise_log(*args, s) for s in range(T - 1)], 1)


def _pairwise_log(hmm, E, log_alpha, log_beta, loglik, mask, t):
    ll = loglik.masked_fill(torch.isneginf(loglik), 0.0)
    lg = (log_alpha[:, t, :, None] + hmm.transition_at(t).unsqueeze(0)
          + (E[:, t + 1] + log_beta[:, t + 1]).unsqueeze(1) - ll[:, None, None])
    valid = mask[:, t + 1] & ~torch.isneginf(loglik)
    return torch.exp(lg).masked_fill(~valid[:, None, None], 0.0)


def expected_transition_counts(hmm: PairHMM, batch: ObservedBatch, filtering: FilterResult,
                               smoothing: SmootherResult,
                               weights: torch.Tensor | None = None) -> torch.Tensor:
    """``C(p, q) = sum_n w_n sum_t P(g_t = p, g_{t+1} = q | xi_o^n)``, ``[P, P]``.

    The pairwise marginals summed over trajectories (optionally weighted, ``[N]``) and time
    without materializing ``[N, T, P, P]``: on rescaled trajectories each step is
    ``A_t * ((alpha_hat_t / Z_t)^T @ (E_hat_{t+1} beta_hat_{t+1}))``, one ``[P, N] @ [N, P]``
    product; log-space trajectories use the log-space two-slice marginals.
    """
    mask = batch.mask
    N, T = mask.shape
    P = hmm.num_pairs
    dtype = filtering.filtered.dtype
    w = torch.ones(N, dtype=dtype) if weights is None else torch.as_tensor(weights, dtype=dtype)
    possible = ~torch.isneginf(filtering.log_likelihood)
    logsp = (smoothing.log_space | filtering.log_space) & possible
    scaled = ~logsp & possible
    em = _emissions_for(hmm, batch, filtering)
    ops = _ops_for(hmm, filtering)
    total = torch.zeros(P, P, dtype=dtype)
    if logsp.any():
        rows = logsp.nonzero().squeeze(1)
        E = em.log_rows(rows)
        la, lb = filtering.log_alpha[rows], smoothing.log_beta[rows]
        ll, m = filtering.log_likelihood[rows], mask[rows]
    for t in range(T - 1):
        valid = mask[:, t + 1]
        if scaled.any():
            use = scaled & valid
            a = filtering.filtered[:, t]
            v = em.scaled[:, t + 1] * smoothing._beta[:, t + 1]
            z = (ops.forward(t, a) * v).sum(-1)
            z = torch.where(use & (z > 0), z, torch.ones_like(z))
            coef = torch.where(use, w / z, torch.zeros_like(z))
            total = total + ops.matrix(t) * ((a * coef.unsqueeze(-1)).t() @ v)
        if logsp.any():
            xi = _pairwise_log(hmm, E, la, lb, ll, m, t)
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
    Each step draws all ``M x N`` categorical variables at once, by inverse-CDF search on
    weights taken relative to their maximum in log space (one uniform per draw, no
    underflow; :func:`_inverse_cdf`); deterministic for a seeded ``generator``.
    """
    if int(num_samples) <= 0:
        raise MDPValidationError("num_samples", "must be positive", value=num_samples)
    if torch.isneginf(filtering.log_likelihood).any():
        n = int(torch.isneginf(filtering.log_likelihood).nonzero()[0, 0])
        raise DataValidationError(f"trajectories[{n}]", "cannot sample the posterior of an "
                                  "impossible observation sequence (log-likelihood -inf)")
    M = int(num_samples)
    ops = _ops_for(hmm, filtering)
    mask = batch.mask
    N, T = mask.shape
    P = hmm.num_pairs
    lengths = mask.sum(1)
    la = filtering._log_alpha_time_major  # [T, N, P]
    ragged = not bool(mask.all())
    out = torch.full((M, N, T), -1, dtype=torch.long)
    nxt = None
    for t in range(T - 1, -1, -1):
        if nxt is None:
            logw = la[t].expand(M, N, P)
        else:  # + log P(g_{t+1} | g_t), except at a trajectory's own last step
            col = ops.log_columns(t)[nxt.clamp_min(0) if ragged else nxt]  # [M, N, P]
            if ragged:
                col = col.masked_fill((t >= lengths - 1)[None, :, None], 0.0)
            logw = la[t] + col
        g = _inverse_cdf(logw, torch.rand(M, N, 1, dtype=la.dtype, generator=generator))
        if ragged:
            g = g.masked_fill((t >= lengths)[None, :], -1)
        out[:, :, t] = g
        nxt = g
    pairs = hmm.pairs
    safe = out.clamp_min(0)
    states = torch.where(out >= 0, pairs[safe, 0], -1)
    actions = torch.where(out >= 0, pairs[safe, 1], -1)
    return PosteriorSamples(out, states, actions, lengths)


def _inverse_cdf(logw: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """One categorical draw per row of unnormalized log-weights ``[..., P]`` by inverse-CDF
    search with uniforms ``u [..., 1]``.

    Weights are exponentiated relative to the row maximum (entries more than ~745 below it
    have relative probability < 1e-323 and are dropped).  A zero-weight entry can never be
    returned: the search returns the first index whose cumulative sum exceeds
    ``u * total``, and a zero weight does not increase it; when rounding makes
    ``u * total`` reach ``total``, the last positive-weight index is returned.  Rows that
    are all ``-inf`` (padded steps) return an arbitrary index.
    """
    mx = logw.amax(-1, keepdim=True)
    mx = torch.where(torch.isfinite(mx), mx, torch.zeros_like(mx))
    cdf = torch.cumsum(torch.exp(logw - mx), -1)
    total = cdf[..., -1:].contiguous()
    g = torch.searchsorted(cdf, u * total, right=True)
    last = torch.searchsorted(cdf, total, right=False)  # the last positive weight
    P = logw.shape[-1]
    return torch.where(g >= P, last, g).clamp_max_(P - 1).squeeze(-1)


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
    N, T, P = pair_marginals.shape
    disc = _discounts(hmm, T)
    # sum_t gamma^t m[n, t, p] as one GEMV over the [T, P, N] storage of the recursions
    occ = (disc @ pair_marginals.permute(1, 2, 0).reshape(T, P * N)).reshape(P, N)
    per = (hmm.features.t() @ occ).t() * batch.scale[:, None]  # [N, K]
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
        filtering = _finish_forward(hmm, batch, filtering._em, filtering._ops,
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

