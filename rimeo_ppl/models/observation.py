"""Observation models ``P(<s,a>_o | <s,a>_g)`` over the valid state-action pairs (Eq. 2).

Every model answers the question inference asks, one observed step at a time:

* ``log_prob(mdp, observed, confidence=None)`` -> ``[..., P]``: ``log P(o | g)`` of each
  observed pair index ``o`` (shape ``[...]``) under every ground truth ``g`` (``-inf``
  where impossible).  This is what the forward-backward multiplies in, and it costs
  ``O(P M)`` per step for :class:`FeatureNoise`: no ``[P, P]`` object is built.
* ``sample(mdp, ground_truth, seed)`` -> observed pair indices (generative models).
* ``log_matrix(mdp)`` -> the dense ``[P, P]`` matrix (rows ``g``, columns ``o``), for small
  MDPs only: Pyro's ``DiscreteHMM`` and the enumerated program need it.

:class:`FeatureNoise` is the paper's feature-factored model (Eq. 6), normalized over the
valid observations (default, generative) or the raw kernel; :class:`ConfidenceEvidence`
adds the confidence score as a noisy reading of the kernel (``docs/DESIGN.md``, departure
4).  How the parameters are fitted lives in :mod:`rimeo_ppl.inference`.
"""

from __future__ import annotations

import math
import time
import weakref
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import MDPValidationError
from ..mdp import TabularMDP
from ..seeding import Seed, as_generator, inverse_cdf
from ..validate import (
    DTYPE,
    RENORMALIZE_ABOVE,
    as_tensor,
    dense,
    positive_number,
    prob_tol,
    probabilities,
    stochastic_rows,
)

__all__ = [
    "ConfidenceEvidence",
    "FeatureNoise",
    "KnownObservation",
    "ObservationModel",
    "Perfect",
    "kernel_log_rows",
    "NormalizerPlan",
    "log_normalizer",
    "normalizer_plan",
    "pair_obs_features",
]

#: A finite stand-in for ``log 0`` inside the normalizer's sums (``exp`` of it is exactly 0,
#: and unlike ``-inf`` it keeps gradients finite).
_LOG_ZERO = -1e30
#: Work budget (multiply-adds) of one block of the direct normalizer sum.
_BLOCK = 2**24


class ObservationModel(ABC):
    """Interface: ``log P(o | g)`` over valid pairs, per observed step."""

    @abstractmethod
    def log_prob(self, mdp: TabularMDP, observed: torch.Tensor,
                 confidence: torch.Tensor | None = None) -> torch.Tensor:
        """``[..., P]`` ``log P(o | g)`` for observed pair indices ``[...]``, every ``g``."""

    def log_matrix(self, mdp: TabularMDP) -> torch.Tensor:
        """Dense ``[P, P]`` ``log P(o | g)``, rows ``g`` (``O(P^2)``: small MDPs only)."""
        pairs = torch.arange(mdp.num_pairs, device=mdp.valid_pairs.device)
        return self.log_prob(mdp, pairs).transpose(-1, -2)

    def sample(self, mdp: TabularMDP, ground_truth: torch.Tensor, seed: Seed = None
               ) -> torch.Tensor:
        """Observed pair indices drawn from ``P(o | g)`` for ground-truth indices ``[n]``."""
        if not self.generative:
            raise MDPValidationError("obs_model", "an unnormalized kernel cannot generate "
                                     "observations")
        return _draw(self.log_matrix(mdp)[_check_observed(mdp, ground_truth)], seed)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {}

    @property
    def generative(self) -> bool:
        """Whether ``P(. | g)`` sums to one over the valid observations."""
        return True


#: Rows of log-probabilities held at once when drawing observations (memory, not results:
#: the uniforms are drawn for every row first).
_DRAW_CELLS = 2**22


def _draw_rows(rows, n: int, seed: Seed) -> torch.Tensor:
    """:func:`_draw` over ``n`` rows made by ``rows(start, stop)`` in blocks of about
    ``_DRAW_CELLS`` entries: the same draws as one block, in bounded memory."""
    first = rows(0, min(n, 1))
    block = max(1, _DRAW_CELLS // max(int(first.shape[-1]), 1))
    u = torch.rand(n, 1, generator=as_generator(seed), dtype=first.dtype)
    out = [_draw(rows(i, min(i + block, n)), None, u[i:i + block], offset=i)
           for i in range(0, n, block)]
    return torch.cat(out) if out else u.new_zeros(0).long()


def _draw(log_rows: torch.Tensor, seed: Seed, u: torch.Tensor | None = None, offset: int = 0
          ) -> torch.Tensor:
    """One inverse-CDF draw per row of log-probabilities ``[n, P]``; zero entries never
    (``u`` ``[n, 1]``: the uniforms, else drawn from ``seed``; ``offset``: of the first row,
    in errors)."""
    top = log_rows.amax(-1, keepdim=True)
    if torch.isneginf(top).any():
        g = offset + int(torch.isneginf(top).nonzero()[0, 0])
        raise MDPValidationError("reliability", "no valid observation has positive "
                                 "probability for this ground truth", g)
    if u is None:
        u = torch.rand(log_rows.shape[0], 1, generator=as_generator(seed),
                       dtype=log_rows.dtype)
    return inverse_cdf(torch.exp(log_rows - top), u).squeeze(-1)


def _needs_graph(*tensors: torch.Tensor) -> bool:
    """Whether autograd records operations on ``tensors`` (else in-place ops are fine)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def pair_obs_features(mdp: TabularMDP, obs_features=None) -> torch.Tensor:
    """Observation features over the valid pairs, ``[P, M]`` (``obs_features`` ``[S, A, M]``
    or ``[P, M]``; default ``mdp.obs_features``)."""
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


def _log_factors(reliability: torch.Tensor):
    """``(log p, log(1 - p))`` with ``0 log 0 = 0``, and masks of ``p = 1``, ``p = 0``."""
    p = reliability
    one, zero = p >= 1.0, p <= 0.0
    log_p = torch.where(zero, torch.zeros_like(p), torch.log(torch.where(zero, 0.5, p)))
    log_q = torch.where(one, torch.zeros_like(p), torch.log1p(-torch.where(one, 0.5, p)))
    return log_p, log_q, one.to(p.dtype), zero.to(p.dtype)


def _agreement_sum(psi: torch.Tensor, psi_o: torch.Tensor, on_agree: torch.Tensor,
                   on_disagree: torch.Tensor, psi_t: torch.Tensor | None = None
                   ) -> torch.Tensor:
    """``sum_j [a_j] x_j + [not a_j] y_j`` for every row of ``psi [P, M]`` against each
    ``psi_o [..., M]``: ``[B..., ..., P]`` (``x, y`` ``[B..., M]``; ``psi_t``: ``psi.t()``
    contiguous, for many calls).

    With ``a_j = 1 - psi_j(o) - psi_j(g) + 2 psi_j(o) psi_j(g)`` the sum is affine in
    ``psi(g)``: one ``[P, M] @ [M, n]`` product, ``O(P M)`` per observed step.
    """
    e = on_agree - on_disagree  # [B.., M]
    batch = e.shape[:-1]
    lead = psi_o.shape[:-1]
    ones = (1,) * len(lead)
    e_ = e.reshape(tuple(batch) + ones + (e.shape[-1],))
    const = on_disagree.sum(-1).reshape(tuple(batch) + ones) + (e_ * (1 - psi_o)).sum(-1)
    slope = e_ * (2 * psi_o - 1)  # [B.., ..., M]
    return const.unsqueeze(-1) + slope @ (psi.t() if psi_t is None else psi_t)


def kernel_log_rows(psi: torch.Tensor, psi_o: torch.Tensor, reliability: torch.Tensor
                    ) -> torch.Tensor:
    """The raw Eq. 6 kernel ``log k(o, g) = sum_j [a_j] log p_j + [not a_j] log(1 - p_j)``
    of each observation row ``psi_o [..., M]`` against every ``g`` (``psi [P, M]``):
    ``[B..., ..., P]`` for ``reliability [B..., M]``.  ``O(P M)`` per row; exact ``-inf``
    where a feature with ``p_j = 1`` disagrees or one with ``p_j = 0`` agrees, with finite
    gradients elsewhere.  The kernel is symmetric in ``(o, g)``."""
    log_p, log_q, one, zero = _log_factors(reliability)
    out = _agreement_sum(psi, psi_o, log_p, log_q)
    if bool(one.any()) or bool(zero.any()):
        impossible = _agreement_sum(psi, psi_o, zero, one)
        out = out.masked_fill(impossible > 0.5, float("-inf"))
    return out


_GROUPS: dict[int, tuple] = {}


def _distinct_vectors(psi: torch.Tensor):
    """``(unique rows [U, M], inverse [P], counts [U])`` of ``psi``, cached per tensor (the
    same ``psi`` serves every session of a learner)."""
    return _cached(psi, "rows", lambda: _unique_rows(psi))


def _row_keys(x: torch.Tensor) -> torch.Tensor | None:
    """Rows of 0/1 values as int64 keys, column 0 the most significant bit (the order of
    ``torch.unique(x, dim=0)``); ``None`` for other values or more than 62 columns."""
    M = x.shape[-1]
    if M > 62 or (x.dtype != torch.bool and not bool(((x == 0) | (x == 1)).all())):
        return None
    if M <= 52:  # a float64 product is exact below 2^53, and fast
        return (x.to(torch.float64) @ (2.0 ** torch.arange(M - 1, -1, -1, dtype=torch.float64,
                                                          device=x.device))).long()
    bits = 2 ** torch.arange(M - 1, -1, -1, device=x.device)
    return (x.long() * bits).sum(-1)


def _unique_rows(x: torch.Tensor):
    keys = _row_keys(x)
    if keys is None:
        return torch.unique(x, dim=0, return_inverse=True, return_counts=True)
    uk, inverse, counts = torch.unique(keys, return_inverse=True, return_counts=True)
    first = torch.empty_like(uk).scatter_(0, inverse, torch.arange(x.shape[0]))
    return x[first], inverse, counts


def _cached(psi: torch.Tensor, key: str, make):
    hit = _GROUPS.get(id(psi))
    if hit is None or hit[0]() is not psi or hit[1] != psi._version:
        if len(_GROUPS) > 64:
            _GROUPS.clear()
        hit = (weakref.ref(psi), psi._version, {})
        _GROUPS[id(psi)] = hit
    if key not in hit[2]:
        hit[2][key] = make()
    return hit[2][key]


#: What one exact normalizer may cost, estimated before it starts: seconds on one core and
#: bytes of working memory.  Beyond either limit :func:`log_normalizer` raises, unless the
#: approximation is allowed.
NORMALIZER_SECONDS = 60.0
NORMALIZER_BYTES = 2**31
#: Measured seconds (one core, 2 shared cores) per unit of work: a cell of one axis step
#: of the cube (``axes_big`` beyond 2^24 cells: 2.3e-8 measured at 2^26), a state of one
#: step of the sparse transform (and a (row, axis) of its index maps), a (pair, feature)
#: of the direct sum's product and a pair of its logsumexp, and a (row, feature, step) of
#: choosing the sparse transform's axis order.
_UNIT = {"axes": 1e-8, "axes_big": 2.5e-8, "sparse": 4e-8, "sparse_index": 1e-7,
         "direct_mm": 2e-10, "direct_exp": 6e-9, "greedy": 2e-8}
#: Below this estimate (seconds) the cube or the direct sum is taken without planning the
#: sparse transform (whose feature order costs O(U M^2) to choose).
_PLAN_SPARSE_ABOVE = 0.5
#: A method every exact plan takes where it can (tests).
_FORCE: str | None = None


@dataclass(frozen=True)
class NormalizerPlan:
    """How :func:`log_normalizer` computes ``Z`` for a problem, decided before it starts.

    Attributes:
        method: ``"axes"``, ``"sparse"`` or ``"direct"`` (exact), on the reduced features.
        seconds, bytes: its estimated time (one core) and peak working memory.
        fits: whether both are within ``NORMALIZER_SECONDS`` and ``NORMALIZER_BYTES``.
        dropped: features treated as uninformative (the approximation only).
        error_bound: a bound on ``|log Z_approx(g) - log Z(g)|`` for every ``g`` (0: exact).
        order: the sparse transform's axis order.
    """

    method: str
    seconds: float
    bytes: int
    fits: bool
    dropped: tuple[int, ...] = ()
    error_bound: float = 0.0
    order: tuple[int, ...] | None = None


def _reduce(uniq: torch.Tensor):
    """Constant features (one value over every valid pair: a constant factor ``p_j``) and
    duplicated or complementary ones (the same agreement: one axis with the product
    kernel) of the distinct vectors: ``(axes, const)``, the features behind each axis."""
    U, M = uniq.shape
    if M == 0:
        return (), ()
    const = (uniq == uniq[:1]).all(0)
    b = uniq if uniq.dtype == torch.bool else uniq > 0.5
    canon = (b ^ b[:1]).t()  # [M, U], first entry 0: complements coincide
    # equal columns by a random projection, checked exactly (else unique over columns)
    weights = torch.rand(U, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    _, group = torch.unique(canon.to(torch.float64) @ weights, return_inverse=True)
    first = torch.empty_like(group).scatter_(0, group, torch.arange(M))
    if not torch.equal(canon, canon[first[group]]):
        _, group = torch.unique(canon, dim=0, return_inverse=True)
    axes: dict[int, list[int]] = {}
    for j in range(M):
        if not bool(const[j]):
            axes.setdefault(int(group[j]), []).append(j)
    return (tuple(tuple(v) for v in sorted(axes.values())),
            tuple(int(j) for j in const.nonzero().flatten()))


def _structure(psi: torch.Tensor):
    """``(uniq, inverse, counts, reduced [U, M'], axes, const)``, cached per tensor."""
    def make():
        uniq, inverse, counts = _distinct_vectors(psi)
        axes, const = _reduce(uniq)
        reduced = uniq[:, [g[0] for g in axes]] if axes else uniq[:, :0]
        return uniq, inverse, counts, reduced, axes, const
    return _cached(psi, "structure", make)


def _axis_kernels(p: torch.Tensor, axes, const):
    """Per reduced axis: the kernel in probability space ``(a, b)`` (agree, disagree) and in
    log space ``(la, lb)`` with masks ``(za, zb)`` of exact zeros, ``[B.., M']``; and the
    constant features' ``log prod p_j`` ``[B..]`` (``_LOG_ZERO`` at 0)."""
    log_p, log_q, one, zero = _log_factors(p)
    batch = p.shape[:-1]

    single = all(len(g) == 1 for g in axes)
    idx = torch.tensor([g[0] for g in axes], dtype=torch.long) if single else None

    def per_axis(x, op):
        if not axes:
            return p.new_zeros(*batch, 0)
        if single:  # (the common case: one gather)
            return x.index_select(-1, idx)
        return torch.stack([op(x[..., list(g)], -1) for g in axes], -1)

    a, b = per_axis(p, torch.prod), per_axis(1.0 - p, torch.prod)
    la, lb = per_axis(log_p, torch.sum), per_axis(log_q, torch.sum)
    za, zb = per_axis(zero, torch.amax) > 0, per_axis(one, torch.amax) > 0
    if const:
        c = list(const)
        log_const = torch.where(zero[..., c].amax(-1) > 0, _LOG_ZERO, log_p[..., c].sum(-1))
    else:
        log_const = p.new_zeros(batch)
    return (a, b), (la, lb, za, zb), log_const


def _prefix_counts(x: torch.Tensor) -> torch.Tensor:
    """``n[t]`` = the number of distinct prefixes of length ``t`` of the rows of ``x``
    ``[U, M]`` (0/1, distinct rows), ``t = 0..M``: a lexicographic sort and the first
    column where neighbours differ."""
    U, M = x.shape
    keys = _row_keys(x)
    xs = torch.unique(x, dim=0) if keys is None else x[torch.argsort(keys)]
    first = torch.full((U - 1,), M, dtype=torch.long)
    if U > 1:
        diff = xs[1:] != xs[:-1]
        first = diff.to(torch.uint8).argmax(-1)
    hist = torch.bincount(first, minlength=M + 1)
    return 1 + torch.cat([hist.new_zeros(1), hist.cumsum(0)[:M]])


def _sparse_states(x: torch.Tensor, order) -> list[int]:
    """States of each step of the sparse transform in ``order``: ``n_pre(t) n_suf(t)``."""
    y = x[:, list(order)]
    pre = _prefix_counts(y)
    suf = _prefix_counts(y.flip(1)).flip(0)
    return [int(pre[t + 1]) * int(suf[t + 1]) for t in range(y.shape[1])]


def _greedy_order(x: torch.Tensor) -> tuple[int, ...]:
    """An axis order that keeps the distinct prefixes few: each step takes the feature
    that splits the fewest current prefix groups (a function of the features already
    taken splits none)."""
    U, M = x.shape
    xf = x.to(torch.float32 if U < 2**24 else torch.float64)
    group = torch.zeros(U, dtype=torch.long)
    left, order = list(range(M)), []
    while left:
        n = int(group.max()) + 1
        if n == U:  # every row its own prefix: the rest splits nothing
            return tuple(order + left)
        size = torch.bincount(group, minlength=n).to(xf.dtype)[:, None]
        cols = xf.index_select(1, torch.tensor(left))
        ones = xf.new_zeros(n, len(left)).index_add_(0, group, cols)
        j = left[int(((ones > 0) & (ones < size)).sum(0).argmin())]
        order.append(j)
        left.remove(j)
        _, group = torch.unique(group * 2 + x[:, j].long(), return_inverse=True)
    return tuple(order)


def _plan_exact(reduced: torch.Tensor, batch: int, grad: bool, search: bool = True
                ) -> NormalizerPlan:
    U, M = reduced.shape
    f8 = 8 * batch
    keep = 3 * M if grad else 3  # tensors alive: autograd keeps every step's
    plans = []
    if M < 63:
        cells = 2**M
        unit = _UNIT["axes"] if cells * batch <= 2**24 else _UNIT["axes_big"]
        plans.append(NormalizerPlan("axes", M * cells * batch * unit,
                                    keep * cells * f8 + 16 * U, True))
    direct_s = U * U * batch * (M * _UNIT["direct_mm"] + _UNIT["direct_exp"])
    plans.append(NormalizerPlan("direct", direct_s, (U * U if grad else 3 * min(
        U * U, _BLOCK)) * f8 + 8 * U * M, True))
    cheap = [q for q in plans if q.bytes <= NORMALIZER_BYTES
             and q.seconds <= _PLAN_SPARSE_ABOVE]
    if (not cheap or _FORCE == "sparse") and M > 0:
        xb = reduced > 0.5
        t0 = time.perf_counter()
        others = min([q.seconds for q in plans if q.bytes <= NORMALIZER_BYTES] or [math.inf])

        def sparse(order):
            states = _sparse_states(xb, order)
            total, peak = sum(states), max(states)
            # (autograd runs it in torch, whose gathers are ~4x slower than numpy's)
            return NormalizerPlan("sparse", total * batch * _UNIT["sparse"] * (4 if grad else 1)
                                  + 2 * U * M * _UNIT["sparse_index"],
                                  ((3 * total) if grad else 4 * peak) * f8 + 16 * U * M,
                                  True, order=order)

        best = sparse(tuple(range(M)))
        # a better axis order (functions of a few features next to them) where it pays
        if search and min(best.seconds, others) > 2 * U * M * M * _UNIT["greedy"]:
            greedy = _greedy_order(xb)
            best = min([best, sparse(greedy), sparse(greedy[::-1])], key=lambda q: q.seconds)
        spent = time.perf_counter() - t0
        plans.append(NormalizerPlan(best.method, best.seconds + spent, best.bytes, True,
                                    order=best.order))
    if _FORCE is not None:  # (tests)
        plans = [q for q in plans if q.method == _FORCE] or plans
    fitting = [q for q in plans if q.bytes <= NORMALIZER_BYTES]
    pick = min(fitting or plans, key=lambda q: q.seconds)
    ok = pick.bytes <= NORMALIZER_BYTES and pick.seconds <= NORMALIZER_SECONDS
    return NormalizerPlan(pick.method, pick.seconds, pick.bytes, ok, order=pick.order)


def normalizer_plan(psi: torch.Tensor, reliability: torch.Tensor, *, grad: bool = False,
                    approx: bool = False) -> NormalizerPlan:
    """The method :func:`log_normalizer` takes for ``psi [P, M]`` and ``reliability
    [B.., M]``, with its estimated cost: the cheapest exact method within the memory limit
    (``grad``: with autograd's saved tensors); with ``approx`` and no exact method within
    the limits, the approximation (:func:`log_normalizer`) that fits."""
    uniq, _, counts, reduced, axes, const = _structure(psi)
    batch = max(1, math.prod(reliability.shape[:-1]))
    key = ("plan", batch, grad, NORMALIZER_SECONDS, NORMALIZER_BYTES, _FORCE)
    plan = _cached(psi, key, lambda: _plan_exact(reduced, batch, grad))
    if plan.fits or not approx:
        return plan
    return _plan_approx(psi, reliability, grad)[0]


def _plan_approx(psi, reliability, grad):
    """Drop the features nearest reliability 1/2 until an exact method on the rest fits:
    ``(plan, structure of the kept features)`` (cached per tensor and reliabilities)."""
    p = reliability.detach().reshape(-1, reliability.shape[-1])
    key = ("approx", grad, tuple(p.reshape(-1).tolist()), NORMALIZER_SECONDS,
           NORMALIZER_BYTES)
    return _cached(psi, key, lambda: _make_plan_approx(psi, p, grad))


def _make_plan_approx(psi, p, grad):
    uniq, _, counts, _, _, _ = _structure(psi)
    batch = p.shape[0]
    bits = uniq > 0.5
    logit = (torch.log(p) - torch.log1p(-p)).abs().amax(0)  # inf at p in {0, 1}
    rank = [int(j) for j in torch.argsort(logit, stable=True)]
    droppable = sum(math.isfinite(float(logit[j])) for j in rank)

    def attempt(k):  # drop the k features nearest 1/2
        kept = sorted(rank[k:])
        if kept:
            sub, inv, _ = _unique_rows(bits[:, kept])
        else:
            sub, inv = bits[:1, :0], torch.zeros(uniq.shape[0], dtype=torch.long)
        axes, const = _reduce(sub)
        red = (sub[:, [g[0] for g in axes]] if axes else sub[:, :0]).to(uniq.dtype)
        return _plan_exact(red, batch, grad, search=False), (sub, inv, red, axes, const)

    # the cost only falls as features are dropped: the fewest that fit, by bisection
    lo, hi, found = 1, droppable, None
    while lo <= hi:
        k = (lo + hi) // 2
        plan, parts = attempt(k)
        if plan.fits:
            found, hi = (k, plan, parts), k - 1
        else:
            lo = k + 1
    if found is None:
        raise MDPValidationError("normalizer", "no approximation fits the limits either")
    k, plan, (sub, inv, red, axes, const) = found
    dropped = tuple(sorted(rank[:k]))
    bound = float(0.5 * logit[list(dropped)].sum())
    full = NormalizerPlan("approx-" + plan.method, plan.seconds, plan.bytes, True, dropped,
                          bound, plan.order)
    c = counts.new_zeros(sub.shape[0]).index_add_(0, inv, counts)
    return full, (sub.to(uniq.dtype), inv, c, red, axes, const)


def log_normalizer(psi: torch.Tensor, reliability: torch.Tensor, *,
                   approx: bool = False) -> torch.Tensor:
    """``log Z(g) = log sum_{o valid} k(o, g)`` of the normalized Eq. 6 model, ``[B..., P]``.

    Exact, without enumerating pairs x pairs.  ``Z`` depends on ``g`` only through its
    feature vector: over the ``U`` distinct vectors with counts ``c(u)``, constant features
    factor out and duplicated (or complementary) ones merge into one axis, and ``Z(u) =
    sum_{u'} c(u') k(u', u)`` on the ``M'`` axes left is computed by the method of least
    estimated cost within the memory limit (:func:`normalizer_plan`, ``docs/DESIGN.md``):

    * ``axes``: ``c`` on the cube ``{0, 1}^M'``, each axis's 2x2 kernel in turn,
      ``O(M' 2^M')``;
    * ``sparse``: the same steps over occupied (target prefix, source suffix) pairs only,
      ``O(sum_t n_pre(t) n_suf(t))``, near-linear in ``U`` for features that are functions
      of a few others (one-hot blocks, flags of a code);
    * ``direct``: over pairs of distinct vectors, in blocks, ``O(U^2 M')``.

    If none fits ``NORMALIZER_SECONDS`` and ``NORMALIZER_BYTES``, raises
    :class:`MDPValidationError` naming the approximation, unless ``approx``: the features
    nearest reliability 1/2 are then dropped, each a factor ``sqrt(p_j (1 - p_j))``, until
    an exact method fits; ``|log Z_approx - log Z| <= sum_dropped |logit p_j| / 2``.
    """
    uniq, inverse, counts, reduced, axes, const = _structure(psi)
    grad = _needs_graph(reliability)
    plan = normalizer_plan(psi, reliability, grad=grad, approx=approx)
    if not plan.fits and not plan.dropped:
        alt = None
        try:
            alt = _plan_approx(psi, reliability, grad)[0]
        except MDPValidationError:
            pass
        hint = ("" if alt is None else
                f"; FeatureNoise(..., normalizer='approx') would treat features "
                f"{list(alt.dropped)} as uninformative, with |log Z error| <= "
                f"{alt.error_bound:.3g} nats for every pair (~{alt.seconds:.1f} s)")
        raise MDPValidationError(
            "normalizer", f"the exact normalizer of {psi.shape[-1]} observation features "
            f"over {uniq.shape[0]} distinct vectors would take about {plan.seconds:.3g} s "
            f"and {plan.bytes / 2**30:.3g} GiB by its cheapest method ({plan.method}), over "
            f"the limits NORMALIZER_SECONDS = {NORMALIZER_SECONDS:g} and NORMALIZER_BYTES = "
            f"{NORMALIZER_BYTES / 2**30:g} GiB{hint}")
    log_extra = 0.0
    if plan.dropped:
        _, (_, inv_k, counts_k, reduced, axes, const) = _plan_approx(psi, reliability, grad)
        keep = [j for j in range(psi.shape[-1]) if j not in plan.dropped]
        p_all = reliability
        reliability = p_all[..., keep]
        # (axes and const index the kept features)
        dropped = list(plan.dropped)
        log_extra = 0.5 * (torch.log(p_all[..., dropped]) + torch.log1p(
            -p_all[..., dropped])).sum(-1, keepdim=True)
        inverse, counts = inv_k[inverse], counts_k
    logz = _reduced_log_normalizer(reduced, torch.log(counts.to(psi.dtype)), reliability,
                                   axes, const, plan)
    return (logz + log_extra)[..., inverse]


def _reduced_log_normalizer(reduced, log_c, p, axes, const, plan) -> torch.Tensor:
    """``log Z(u)`` ``[B.., U]`` on the reduced axes, by ``plan``'s method."""
    (a, b), logs, log_const = _axis_kernels(p, axes, const)
    if reduced.shape[1] == 0:
        logz = torch.logsumexp(log_c, -1).expand(*p.shape[:-1], reduced.shape[0])
    elif plan.method.endswith("axes"):
        logz = _axes_transform(reduced, log_c, a, b, logs)
    elif plan.method.endswith("sparse"):
        logz = _sparse_transform(reduced, log_c, a, b, logs, plan.order)
    else:
        logz = _direct_sum(reduced, log_c, logs)
    return logz + log_const[..., None]


def _normalizer_by_axes(uniq, log_c, reliability):
    """The axis-by-axis normalizer on unreduced features (tests)."""
    axes = tuple((j,) for j in range(uniq.shape[1]))
    (a, b), logs, _ = _axis_kernels(reliability, axes, ())
    return _axes_transform(uniq, log_c, a, b, logs)


def _normalizer_sparse(uniq, log_c, reliability, order=None):
    """The sparse transform on unreduced features (tests)."""
    axes = tuple((j,) for j in range(uniq.shape[1]))
    (a, b), logs, _ = _axis_kernels(reliability, axes, ())
    order = tuple(range(uniq.shape[1])) if order is None else order
    return _sparse_transform(uniq, log_c, a, b, logs, order)


def _normalizer_direct(uniq, log_c, reliability):
    """The direct sum on unreduced features (tests)."""
    axes = tuple((j,) for j in range(uniq.shape[1]))
    _, logs, _ = _axis_kernels(reliability, axes, ())
    return _direct_sum(uniq, log_c, logs)


def _axes_transform(uniq, log_c, a, b, logs):
    """Axis by axis in probability space (2x2 products: cheap, and cheap to differentiate);
    in log space if a value nears the underflow limit (reliabilities within ~1e-12 of 0
    or 1 on many features)."""
    M = uniq.shape[1]
    batch = a.shape[:-1]
    bits = 2 ** torch.arange(M - 1, -1, -1, device=uniq.device)
    cell = (uniq.long() * bits).sum(-1)  # row-major index of each vector in {0,1}^M
    x = log_c.new_zeros(2**M).index_put((cell,), log_c.exp()).expand(*batch, 2**M)
    grad = _needs_graph(a, b)
    for j in range(M):  # apply [[a, b], [b, a]] along axis j
        x = x.reshape(*batch, 2**j, 2, 2 ** (M - j - 1))
        aj, bj = a[..., j, None, None], b[..., j, None, None]
        x0, x1 = x[..., 0, :], x[..., 1, :]
        if grad or j == 0:
            x = torch.stack([aj * x0 + bj * x1, bj * x0 + aj * x1], -2)
        else:  # in place, one half-size copy
            x0_ = x0.clone()
            x0.mul_(aj).addcmul_(x1, bj)
            x1.mul_(aj).addcmul_(x0_, bj)
    z = x.reshape(*batch, 2**M)[..., cell]
    if bool((z.detach() < 1e-250).any()):
        return _log_axes_transform(cell, log_c, logs)
    return z.log()


def _log_kernel(la, lb, za, zb):
    """Finite log kernels, ``_LOG_ZERO`` at exact zeros."""
    return (torch.where(za, _LOG_ZERO, la.clamp_min(_LOG_ZERO)),
            torch.where(zb, _LOG_ZERO, lb.clamp_min(_LOG_ZERO)))


def _log_axes_transform(cell, log_c, logs):
    la, lb = _log_kernel(*logs)
    M = la.shape[-1]
    batch = la.shape[:-1]
    x = log_c.new_full((2**M,), _LOG_ZERO).index_put((cell,), log_c).expand(*batch, 2**M)
    for j in range(M):
        x = x.reshape(*batch, 2**j, 2, 2 ** (M - j - 1))
        a, b = la[..., j, None, None], lb[..., j, None, None]
        x0, x1 = x[..., 0, :], x[..., 1, :]
        x = torch.stack([torch.logaddexp(a + x0, b + x1), torch.logaddexp(b + x0, a + x1)], -2)
    return x.reshape(*batch, 2**M)[..., cell]


def _sparse_steps(x: torch.Tensor):
    """Index maps of the sparse transform for rows ``x`` ``[U, M]`` (0/1, in axis order):
    per step ``t``, the parent and bit of each target prefix of length ``t + 1``, and for
    each source suffix from ``t + 1`` the index of its extension by bit 0 and by 1 among
    the suffixes from ``t`` (``-1``: none); and the prefix id of each row at the end."""
    U, M = x.shape
    xl = x.long()
    pre = torch.zeros(U, dtype=torch.long)
    parents, pbits = [], []
    for t in range(M):
        keys, pre = torch.unique(pre * 2 + xl[:, t], return_inverse=True)
        parents.append(keys // 2)
        pbits.append(keys % 2)
    suf = torch.zeros(U, dtype=torch.long)
    n_next = 1
    ext = [None] * M
    first = None
    for t in range(M - 1, -1, -1):
        keys, suf_t = torch.unique(suf * 2 + xl[:, t], return_inverse=True)
        child, bit = keys // 2, keys % 2
        e = torch.full((2, n_next), -1, dtype=torch.long)
        e[bit, child] = torch.arange(keys.numel())
        ext[t] = e
        suf, n_next = suf_t, keys.numel()
        first = suf_t
    return parents, pbits, ext, first, pre


def _sparse_transform(uniq, log_c, a, b, logs, order):
    """The axis steps over occupied (target prefix, source suffix) pairs: ``X_t[p, s] =
    sum over sources with suffix s from axis t of c(u') prod_{i < t} K_i(p_i, u'_i)``
    (one zero column at the end stands for the absent suffixes)."""
    x = uniq[:, list(order)] > 0.5
    steps = _sparse_steps(x)
    a, b = a[..., list(order)], b[..., list(order)]
    if _needs_graph(a, b, log_c):
        z = _sparse_run(log_c.exp(), a, b, steps, 0.0,
                        lambda w0, g0, w1, g1, grad: w0 * g0 + w1 * g1)
    else:
        z = torch.from_numpy(_sparse_run_numpy(log_c.exp(), a, b, steps))
    if bool((z.detach() < 1e-250).any()):
        la, lb = _log_kernel(*logs)
        la, lb = la[..., list(order)], lb[..., list(order)]
        return _sparse_run(log_c, la, lb, steps, _LOG_ZERO, lambda w0, g0, w1, g1, grad:
                           torch.logaddexp(w0 + g0, w1 + g1))
    return z.log()


def _sparse_run_numpy(c, a, b, steps):
    """:func:`_sparse_run` in probability space without autograd, in numpy (whose ``take``
    gathers along any axis ~5x faster than ``index_select`` here)."""
    parents, pbits, ext, first, last = steps
    batch = tuple(a.shape[:-1])
    a, b = a.detach().numpy(), b.detach().numpy()
    n0 = int(first.max()) + 1
    X = np.zeros(n0 + 1)
    X[first.numpy()] = c.detach().numpy()
    X = np.broadcast_to(X, batch + (1, n0 + 1))
    for t, (par, pb, e) in enumerate(zip(parents, pbits, ext)):
        n_suf = X.shape[-1] - 1
        e = e.numpy()
        e = np.concatenate([np.where(e < 0, n_suf, e), np.full((2, 1), n_suf)], 1)
        R = np.take(X, par.numpy(), axis=-2)
        g0, g1 = np.take(R, e[0], axis=-1), np.take(R, e[1], axis=-1)
        same0 = (pb == 0).numpy()[:, None]
        aj, bj = a[..., t, None, None], b[..., t, None, None]
        g0 *= np.where(same0, aj, bj)
        g1 *= np.where(same0, bj, aj)
        g0 += g1
        X = g0
    return np.take(X[..., 0], last.numpy(), axis=-1)


def _sparse_run(c, a, b, steps, zero, combine):
    """``Z`` of each row by the sparse steps, with ``combine(w0, g0, w1, g1, grad)`` the
    kernel step (``w0 g0 + w1 g1`` in probability space, a logaddexp in log space)."""
    parents, pbits, ext, first, last = steps
    batch = a.shape[:-1]
    grad = _needs_graph(a, b, c)
    n0 = int(first.max()) + 1
    X = c.new_full((n0 + 1,), zero).index_put((first,), c).expand(*batch, 1, n0 + 1)
    for t, (par, pb, e) in enumerate(zip(parents, pbits, ext)):
        n_suf = X.shape[-1] - 1
        e = torch.where(e < 0, n_suf, e)
        e = torch.cat([e, e.new_full((2, 1), n_suf)], 1)  # the zero column stays last
        R = X.index_select(-2, par)
        g0, g1 = R.index_select(-1, e[0]), R.index_select(-1, e[1])
        same0 = (pb == 0)[:, None]
        aj, bj = a[..., t, None, None], b[..., t, None, None]
        X = combine(torch.where(same0, aj, bj), g0, torch.where(same0, bj, aj), g1, grad)
    return X[..., 0][..., last]


def _direct_sum(uniq, log_c, logs):
    """``log sum_{u'} c(u') k(u', u)`` over pairs of distinct vectors, in blocks (log
    kernels, exact ``-inf`` where an axis's kernel is exactly 0; without autograd summed
    as ``exp(log k - top) @ c`` with ``top`` the largest possible kernel, logsumexp where
    that underflows)."""
    la, lb, za, zb = logs
    la, lb = la.masked_fill(za, 0.0), lb.masked_fill(zb, 0.0)
    U, M = uniq.shape
    rows = max(1, _BLOCK // max(U * M, 1))
    parts = []
    masks = bool(za.any()) or bool(zb.any())
    fast = not _needs_graph(la, lb, log_c)
    if fast:  # no kernel exceeds exp(top): shift by it, exp in place, sum by a product
        top = torch.maximum(la.masked_fill(za, -math.inf), lb.masked_fill(zb, -math.inf)
                            ).sum(-1)[..., None, None]
        fast = bool(torch.isfinite(top).all())
        c = log_c.exp()
    uniq_t = uniq.t().contiguous()
    for start in range(0, U, rows):
        x = uniq[start:start + rows]
        logk = _agreement_sum(uniq, x, la, lb, uniq_t)  # [B.., r, U]
        if masks:
            impossible = _agreement_sum(uniq, x, za.to(la.dtype), zb.to(la.dtype))
            logk = logk.masked_fill(impossible > 0.5, _LOG_ZERO)
        if fast:
            z = logk.sub_(top).exp_() @ c
            if bool((z > 1e-280).all()):
                parts.append(z.log_() + top[..., 0])
                continue
            logk = _agreement_sum(uniq, x, la, lb, uniq_t)  # (all below exp(top - 645))
            if masks:
                logk = logk.masked_fill(impossible > 0.5, _LOG_ZERO)
        parts.append(torch.logsumexp(logk.clamp_min(_LOG_ZERO) + log_c, -1))
    return torch.cat(parts, -1)


def _check_reliability(reliability, M: int) -> torch.Tensor:
    return probabilities(reliability, "reliability", (M,), trailing=True)


def _distinct_observed(mdp: TabularMDP, observed):
    """``(distinct observed pair indices [U], inverse [...])``: a model's rows are
    computed once per distinct observed pair."""
    return torch.unique(_check_observed(mdp, observed), return_inverse=True)


def _gather_rows(rows: torch.Tensor, inverse: torch.Tensor) -> torch.Tensor:
    """``rows [B.., U, P]`` read at ``inverse [...]``: ``[B.., ..., P]``."""
    out = rows.index_select(-2, inverse.reshape(-1))
    return out.reshape(*rows.shape[:-2], *inverse.shape, rows.shape[-1])


def _check_observed(mdp: TabularMDP, observed) -> torch.Tensor:
    o = torch.as_tensor(observed)
    if o.dtype not in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8):
        raise MDPValidationError("observed", "expected integer pair indices",
                                 value=str(o.dtype))
    if o.numel() and (int(o.min()) < 0 or int(o.max()) >= mdp.num_pairs):
        raise MDPValidationError("observed", f"pair indices must lie in [0, {mdp.num_pairs})")
    return o.long()


class FeatureNoise(ObservationModel):
    """The feature-factored observation model of Eq. 6.

    Args:
        obs_features: binary ``psi`` as ``[S, A, M]`` or ``[P, M]`` over valid pairs
            (``None``: the MDP's ``obs_features``).
        reliability: ``p_j = P(psi_j)``, the probability that feature ``j`` is perceived
            correctly, ``[M]`` (or batched ``[B, M]``) in ``[0, 1]``; differentiable.
        normalized: ``True`` (default): the likelihood ``k(o, g) / Z(g)``, normalized over
            the valid observations (generative; what the authors' code does).  ``False``:
            the raw kernel ``k(o, g)``, an unnormalized likelihood.
        normalizer: ``"exact"`` (default; raises where no exact method fits the limits)
            or ``"approx"`` (allows :func:`log_normalizer`'s bounded approximation there).
    """

    def __init__(self, obs_features=None, reliability=None, normalized: bool = True,
                 normalizer: str = "exact"):
        self.obs_features = None if obs_features is None else as_tensor(obs_features,
                                                                         "obs_features")
        if reliability is None:
            raise MDPValidationError("reliability", "is required")
        M = None if self.obs_features is None else self.obs_features.shape[-1]
        self.reliability = (_check_reliability(reliability, M) if M is not None
                            else as_tensor(reliability, "reliability"))
        self.normalized = bool(normalized)
        if normalizer not in ("exact", "approx"):
            raise MDPValidationError("normalizer", "expected 'exact' or 'approx'",
                                     value=normalizer)
        self.normalizer = normalizer
        self._cache: dict[str, tuple] = {}

    def _memo(self, key: str, mdp: TabularMDP, make):
        hit = self._cache.get(key)
        if hit is None or hit[0]() is not mdp:
            hit = (weakref.ref(mdp), make())
            self._cache[key] = hit
        return hit[1]

    def features(self, mdp: TabularMDP) -> torch.Tensor:
        """``psi`` over the valid pairs, ``[P, M]`` (computed once per MDP)."""
        return self._memo("psi", mdp, lambda: pair_obs_features(mdp, self.obs_features))

    def log_kernel(self, mdp: TabularMDP, observed) -> torch.Tensor:
        """Raw Eq. 6 ``log k(o, g)`` for observed indices ``[...]``: ``[B.., ..., P]``."""
        psi = self.features(mdp)
        p = _check_reliability(self.reliability, psi.shape[-1])
        return kernel_log_rows(psi, psi[_check_observed(mdp, observed)], p)

    def log_normalizer(self, mdp: TabularMDP) -> torch.Tensor:
        """``log Z(g)`` ``[B.., P]`` (:func:`log_normalizer`; once per MDP)."""
        psi = self.features(mdp)

        def make():
            return log_normalizer(psi, _check_reliability(self.reliability, psi.shape[-1]),
                                  approx=self.normalizer == "approx")

        # (not kept when it carries an autograd graph: a backward pass frees it)
        return make() if self.reliability.requires_grad else self._memo("logz", mdp, make)

    def log_prob(self, mdp, observed, confidence=None):
        uniq, inverse = _distinct_observed(mdp, observed)
        return _gather_rows(self.normalize(mdp, self.log_kernel(mdp, uniq)), inverse)

    def normalize(self, mdp: TabularMDP, logk: torch.Tensor, *, inplace: bool = False
                  ) -> torch.Tensor:
        """``log P(o | g)`` from ``log k(o, g)`` ``[B.., ..., P]`` (the raw kernel as is;
        ``inplace``: into ``logk``)."""
        if not self.normalized:
            return logk
        logz = self.log_normalizer(mdp)
        lead = logk.dim() - logz.dim()
        logz = logz.reshape(tuple(logz.shape[:-1]) + (1,) * lead + (logz.shape[-1],))
        return logk.sub_(logz) if inplace and logk.shape == torch.broadcast_shapes(
            logk.shape, logz.shape) else logk - logz

    def sample(self, mdp, ground_truth, seed=None):
        # k is symmetric, so the row P(. | g) over o is log k(g, .) - log Z(g).
        if not self.normalized:
            return super().sample(mdp, ground_truth, seed)
        g = _check_observed(mdp, ground_truth)
        if self.reliability.dim() != 1:
            raise MDPValidationError("reliability", "sampling needs one reliability vector")
        return _draw_rows(lambda i, j: self.log_kernel(mdp, g[i:j]), g.numel(), seed)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"reliability": self.reliability}

    @property
    def generative(self) -> bool:
        return self.normalized

    def __repr__(self) -> str:
        p = [round(float(x), 4) for x in self.reliability.detach().reshape(-1)[:8]]
        return f"FeatureNoise(reliability={p}, normalized={self.normalized})"


class ConfidenceEvidence(ObservationModel):
    """A :class:`FeatureNoise` model whose confidence scores are evidence too.

    The observation of a step is ``(o_t, c_t)``: ``o_t`` from the base model and, given
    ``(o_t, g)``, ``log c_t ~ Normal(log k(o_t, g; P*), scale^2)`` -- the score is a noisy
    reading of the Eq. 6 kernel (Fig. 2: scores "measure possible match with the unknown
    ground truth").  A missing score (NaN) contributes nothing.  ``docs/DESIGN.md``,
    departure 4.
    """

    def __init__(self, base: FeatureNoise, scale: float):
        if not isinstance(base, FeatureNoise):
            raise MDPValidationError("base", "expected a FeatureNoise model",
                                     value=type(base).__name__)
        self.base, self.scale = base, positive_number(scale, "scale")

    def log_prob(self, mdp, observed, confidence=None):
        # The kernel and normalizer rows once per distinct observed pair, then per step
        # log P(o | g) + log N(log c; log k, s^2) = log k + k2 (log k - log c)^2 - log Z - k0.
        uniq, inverse = _distinct_observed(mdp, observed)
        logk_u = self.base.log_kernel(mdp, uniq)
        if confidence is None:
            return _gather_rows(self.base.normalize(mdp, logk_u), inverse)
        logk = _gather_rows(logk_u, inverse)
        logc = torch.as_tensor(confidence, dtype=logk.dtype).log()
        have = ~torch.isnan(logc)
        d = logk - logc.where(have, 0.0).unsqueeze(-1)
        out = torch.addcmul(logk, d, d, value=-0.5 / self.scale**2)
        const = math.log(self.scale * math.sqrt(2 * math.pi))
        if not bool(have.all()):  # a missing score contributes nothing
            out = torch.where(have.unsqueeze(-1), out - const, logk)
        elif _needs_graph(out):
            out = out - const
        else:
            out.sub_(const)
        return self.base.normalize(mdp, out, inplace=not _needs_graph(out))

    def sample(self, mdp, ground_truth, seed=None):
        return self.base.sample(mdp, ground_truth, seed)

    def parameters(self):
        return {**self.base.parameters(), "scale": torch.tensor(self.scale)}

    @property
    def generative(self) -> bool:
        return self.base.generative


class KnownObservation(ObservationModel):
    """A fully specified confusion matrix ``[P, P]`` (rows g, columns o), as in Robust IRL
    with a known observation model (Shahryari & Doshi 2017).  Rows must sum to one
    within ``PROB_TOL`` (and are renormalized).  Dense by nature: ``O(P)`` per step,
    ``O(P^2)`` memory."""

    def __init__(self, matrix):
        M = dense(matrix, "matrix")
        if M.dim() != 2 or M.shape[0] != M.shape[1]:
            raise MDPValidationError("matrix", "expected a square [P, P] matrix",
                                     value=tuple(M.shape))
        bad = ~torch.isfinite(M) | (M < 0)
        if bad.any():
            idx = tuple(int(i) for i in bad.nonzero()[0])
            raise MDPValidationError("matrix", "entries must be finite and non-negative", idx,
                                     float(M[idx]))
        rows = stochastic_rows(M, "matrix", "rows (ground truth)", prob_tol(matrix))
        fix = (rows - 1).abs() > RENORMALIZE_ABOVE
        if fix.any():
            M = M / torch.where(fix, rows, torch.ones_like(rows))[:, None]
        self._log_columns = M.log().t().contiguous()  # [o, g]

    def _check(self, mdp: TabularMDP) -> None:
        if self._log_columns.shape[0] != mdp.num_pairs:
            raise MDPValidationError("matrix", f"expected [{mdp.num_pairs}, {mdp.num_pairs}] "
                                     "for this MDP's valid pairs",
                                     value=tuple(self._log_columns.shape))

    def log_prob(self, mdp, observed, confidence=None):
        self._check(mdp)
        return self._log_columns[_check_observed(mdp, observed)]

    def sample(self, mdp, ground_truth, seed=None):
        self._check(mdp)
        return _draw(self._log_columns.t()[_check_observed(mdp, ground_truth)], seed)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"matrix": self._log_columns.t().exp()}


class Perfect(ObservationModel):
    """Noise-free perception: the observation is the ground truth (plain IRL)."""

    def log_prob(self, mdp, observed, confidence=None):
        o = _check_observed(mdp, observed)
        out = torch.full((*o.shape, mdp.num_pairs), float("-inf"), dtype=DTYPE,
                         device=o.device)
        return out.scatter_(-1, o.unsqueeze(-1), 0.0)

    def sample(self, mdp, ground_truth, seed=None):
        return _check_observed(mdp, ground_truth).clone()
