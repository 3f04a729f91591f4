"""Estimating the observation model: MaxEnt (Eqs. 7-8), frequentist (RIFOM), conjugate.

Everything here is a small pure function (or an immutable running statistic) over plain
tensors, so that it does not depend on how the ground-truth posterior was computed:

* :class:`ConfidenceStats` -- the running average ``O-hat(o)`` of confidence scores per
  observed pair (Eq. 7).  Immutable: ``update`` returns a new object, which a learner
  keeps as part of its sufficient statistic.
* :func:`estimate_ground_truth` -- the estimated ground truth ``g-hat`` from the smoothing
  marginals ``P(g_t = g | xi_o)`` (per-step MAP).
* :func:`observation_constraints` -- the constraint set of the MaxEnt program: one
  agreement pattern ``psi^{o, g-hat}`` and target ``O-hat(o)`` per observed step, identical
  ``(pattern, target)`` rows merged with a count weight; optionally soft constraints
  (every ``g`` weighted by its posterior marginal).
* :func:`maxent_observation_step` -- the MaxEnt observation step (Eq. 8), solved with the
  paper's modified Lagrangian objective ``L'`` or the authors' penalty method (or an
  augmented Lagrangian), all with ``torch.optim.LBFGS`` (strong Wolfe).
* :class:`FeatureFrequencyStats` -- the RIFOM baseline's frequentist estimate (Sec. 6).
* :func:`expected_agreement_counts` and :class:`BetaReliability` -- conjugate posterior
  summaries for a Bayesian learner.
* :func:`kl_bernoulli` -- the divergence used in Figs. 3 (left) and 4 (middle).

Notation: ``P`` valid pairs (``mdp.valid_pairs``), ``M`` observation features, ``psi_pairs``
``[P, M]`` binary (:func:`rimeo_ppl.models.observation.pair_obs_features`), ``p_j = P(psi_j)``
the reliability of feature ``j`` (probability that it is perceived correctly), ``pbar_j =
P(psi-bar_j)``.  The Eq. 6 kernel is ``k(o, g) = prod_{agree} p_j prod_{disagree} (1 - p_j)``
(:func:`rimeo_ppl.models.observation.feature_kernel_log`).

The MaxEnt program (Eq. 8)
--------------------------
maximize ``sum_j H(p_j, pbar_j)`` (``H = -p log p - pbar log pbar``) subject to

* ``k_c(p, pbar) = prod_j p_j^{a_cj} pbar_j^{1 - a_cj} = O_c`` for every constraint ``c``
  (agreement pattern ``a_c``, target ``O_c``), and
* ``p_j + pbar_j = 1`` for every feature ``j``.

The kernel in the constraints is the *raw* Eq. 6 product (not the likelihood normalized
over the valid observations), compared with the confidence average ``O-hat`` as Eq. 8
does.  ``space="log"`` (default) writes the first constraint as ``log k_c - log O_c = 0``: the same
feasible set, but residuals are relative errors, so a constraint with a small target is
not drowned by those with large ones, and the log-kernel is linear in ``(log p, log
pbar)``.  ``space="linear"`` uses ``k_c - O_c`` as the paper (and the authors' code) do.

How it is solved, for every ``objective``:

1. *Feasibility (least squares).*  ``p_LS = argmin_p sum_c w_c h_c(p)^2`` with ``pbar = 1 - p``
   (``h_c`` the residual in the chosen space, ``w_c`` the constraint weights), by
   Levenberg-Marquardt in ``z = logit p`` from the start point (Marquardt's scaling lets a
   logit run off to a boundary in unit steps, where L-BFGS crawls).  The constraints are
   *consistent* when ``max_c |h_c(p_LS)| <= constraint_tol``.  If they are not, no ``p``
   satisfies them all (e.g. the same observation with two different ``g-hat``, or more
   constraints than features with noisy confidences): the targets are then replaced by
   the least-squares fits ``k_c(p_LS)`` -- the closest achievable kernels -- and the
   program below picks the maximum-entropy ``p`` among those that reproduce them.  This is
   what the penalty method converges to as its penalties grow (least-squares fit, entropy
   as the tie-break), made independent of the penalty schedule; the result says
   ``consistent=False`` and its ``residuals`` are the least-squares residuals against the
   original targets.
2. *Boundary.*  A feature the fit puts within ``SNAP_TOL`` of 1 while agreeing in every
   constraint (or of 0 while disagreeing in every one) is set exactly there when the
   constraints force it (moving it inward lowers every ``log k_c`` alike, and the other
   features cannot make up for it: ``1_C`` is outside the range of their Jacobian).  The
   entropy has infinite slope at 0 and 1, so there is no critical point of ``L`` at such a
   solution and no Lagrangian method could converge to it; with a noiseless feature
   (``p_j = 1``) in the data this is the usual case.
3. *Maximum entropy*, from ``p_LS``, with ``torch.optim.LBFGS`` (strong Wolfe):

   - ``"lagrangian-gradient"`` (the paper): variables ``p`` (``sigmoid`` of a free logit, in
     ``(0, 1)`` by construction), ``pbar = (1 - p) e^d`` (positive; ``d = 0`` on ``p + pbar =
     1``: a second sigmoid would saturate at ``pbar -> 1``), ``v`` (one per constraint) and
     ``lambda`` (one per feature).  With ``L = H + sum_c v_c h_c + sum_j lambda_j (p_j +
     pbar_j - 1)`` (Eq. 8), minimize ``L'^2 / 2 = ||grad_{p, pbar, v, lambda} L||^2 / 2``
     (the ``v`` components weighted by ``w_c``, which makes a merged constraint count as
     its duplicates): the critical points of ``L`` (saddle points) become minima.  By
     default (``multipliers="projected"``) ``v, lambda`` are the exact least-squares
     minimizers at every ``(p, pbar)`` and L-BFGS runs over ``(p, pbar)`` only (variable
     projection: the same minimizers, far better conditioned); ``multipliers="joint"``
     runs L-BFGS over all four, starting the multipliers at their first-order estimate.
     Minimizing ``||grad L||`` finds *any* critical point, saddles and entropy minima
     included, and can stall at a local minimum of ``||grad L||`` that is no critical
     point: a stalled solve is restarted with the augmented Lagrangian and polished with
     ``L'``, and a saddle (second-order test) is escaped the same way.
   - ``"penalty"`` (the authors' code): minimize ``-H + sum_c w_c v/2 h_c^2 + sum_j l/2 (p_j +
     pbar_j - 1)^2`` in rounds, doubling ``v`` and ``l`` (start ``penalty_init = (0.01,
     1e-4)``) until the constraints hold to ``constraint_tol`` or ``max_rounds`` (30)
     rounds.  Its first rounds are entropy-dominated and pull ``p`` towards ``1/e``
     whatever the start, so a warm start saves little; the residual after the last round
     is of order ``1 / v`` (often above ``constraint_tol`` after 30 rounds: then
     ``converged=False``).  ``space="linear", init="random"`` is the authors' setup.
   - ``"augmented-lagrangian"``: with ``pbar = 1 - p`` by construction, minimize ``-H +
     sum_c w_c (mu_c h_c + rho/2 h_c^2)``, then ``mu += rho h``; ``rho`` (start 10) grows
     tenfold when the violation does not shrink by 4; rounds go on while they halve the
     violation.  Better conditioned than the pure penalty (``rho`` stays moderate), a
     descent method on ``-H`` (it does not stop at saddles) and warm-startable (``mu``
     starts at the first-order estimate at the start point).  The most robust choice.

   The reported reliability is ``p / (p + pbar)`` (renormalized so ``p + pbar = 1`` exactly,
   as the authors do between sessions); residuals, entropy and consistency are evaluated
   at it.  The program is not convex (the constraints are nonlinear in ``p``): a solve
   finds a local maximum near its start; ``restarts`` adds random starts and keeps the
   best, and ``local_maximum`` in the result reports the second-order test.

Features without information (decision)
---------------------------------------
Eq. 6 multiplies over *all* ``M`` features, so every feature enters every constraint
(either as ``p_j`` or as ``1 - p_j``): with at least one constraint no feature is absent
from the program, and an empty constraint set is an error.  A feature that never
disagrees in any constraint (e.g. in a session where ``g-hat = o`` everywhere, the only
pattern is all-agree) is determined only through the products: by the symmetry of the
entropy such features typically share the deficit ``prod p = O-hat`` equally.  That is
the paper's program and the default.  A learner that prefers to keep the previous estimate for them
passes ``fixed=constraints.never_disagreeing, init=previous``: fixed features keep their
warm-start value (0.5, the maximum-entropy value, without ``init``) and enter the
products as constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import pyro.distributions as dist
import torch
import torch.nn.functional as F

from ..data import DataValidationError
from ..mdp import DTYPE, MDPValidationError, as_tensor
from ..models.observation import feature_kernel_log

__all__ = [
    "OBJECTIVES",
    "AgreementCounts",
    "BetaReliability",
    "ConfidenceStats",
    "FeatureFrequencyStats",
    "ObservationConstraints",
    "ObservationStepResult",
    "bernoulli_entropy",
    "estimate_ground_truth",
    "expected_agreement_counts",
    "kl_bernoulli",
    "maxent_observation_step",
    "observation_constraints",
]

#: The solvers of :func:`maxent_observation_step`.
OBJECTIVES = ("lagrangian-gradient", "penalty", "augmented-lagrangian")
#: Tolerance on the sum of a posterior marginal over the pairs.
MARGINAL_TOL = 1e-6
#: Free features start from ``init`` clipped to ``[START_CLIP, 1 - START_CLIP]``.
START_CLIP = 1e-4
#: The least-squares phase keeps its logits in ``[-LS_LOGIT_CAP, LS_LOGIT_CAP]``.
LS_LOGIT_CAP = 40.0
#: A feature the least-squares fit puts within ``SNAP_TOL`` of 0 or 1 is a boundary candidate.
SNAP_TOL = 1e-6
#: ``pbar = (1 - p) e^d`` with ``|d| <= D_CAP`` (no overflow far from feasibility).
D_CAP = 30.0
#: Objective value standing in for a non-finite one during a line search.
NON_FINITE_VALUE = 1e100
#: Step (in ``p``) off a saddle point along its direction of positive curvature.
ESCAPE_STEP = 0.05


# --------------------------------------------------------------------------- validation
def _first(bad: torch.Tensor) -> tuple[int, ...]:
    return tuple(int(i) for i in bad.nonzero()[0])


def _float_tensor(x, field: str, dim: int | None = None) -> torch.Tensor:
    t = as_tensor(x, field)
    if dim is not None and t.dim() != dim:
        raise DataValidationError(field, f"expected {dim} dimension(s)", value=tuple(t.shape))
    return t


def _index_tensor(x, field: str, dim: int) -> torch.Tensor:
    t = x if torch.is_tensor(x) else torch.as_tensor(x)
    if t.dim() != dim:
        raise DataValidationError(field, f"expected {dim} dimensions", value=tuple(t.shape))
    if t.is_floating_point():
        if not torch.isfinite(t).all() or not torch.equal(t, t.round()):
            raise DataValidationError(field, "expected integer pair indices")
    elif t.dtype == torch.bool:
        raise DataValidationError(field, "expected integer pair indices, got booleans")
    return t.to(torch.long)


def _mask_tensor(mask, shape: tuple, field: str = "mask") -> torch.Tensor:
    m = mask if torch.is_tensor(mask) else torch.as_tensor(mask)
    if tuple(m.shape) != tuple(shape):
        raise DataValidationError(field, f"expected shape {list(shape)}", value=tuple(m.shape))
    if m.dtype != torch.bool:
        if not torch.all((m == 0) | (m == 1)):
            raise DataValidationError(field, "must be boolean (0/1)")
        m = m.to(torch.bool)
    return m


def _check_pairs(pairs, mask, num_pairs: int, field: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``[N, T]`` pair indices in ``[0, num_pairs)`` on the real steps, and the mask."""
    idx = _index_tensor(pairs, field, 2)
    m = _mask_tensor(mask, tuple(idx.shape))
    bad = m & ((idx < 0) | (idx >= num_pairs))
    if bad.any():
        n, t = _first(bad)
        raise DataValidationError(f"{field}[{n}]", f"pair index out of range [0, {num_pairs})",
                                  t, int(idx[n, t]))
    return idx.masked_fill(~m, 0), m


def _check_psi(psi_pairs) -> torch.Tensor:
    psi = as_tensor(psi_pairs, "psi_pairs")
    if psi.dim() != 2 or psi.shape[0] == 0 or psi.shape[1] == 0:
        raise MDPValidationError("psi_pairs", "expected [P, M] observation features with "
                                 "P, M > 0", value=tuple(psi.shape))
    nonbin = (psi != 0) & (psi != 1)
    if nonbin.any():
        idx = _first(nonbin)
        raise MDPValidationError("psi_pairs", "must be binary (0 or 1)", idx, float(psi[idx]))
    return psi


def _check_marginals(pair_marginals, mask, field: str = "pair_marginals"):
    m = _float_tensor(pair_marginals, field, 3)
    if m.shape[-1] == 0:
        raise DataValidationError(field, "expected [N, T, P] with P > 0", value=tuple(m.shape))
    msk = _mask_tensor(mask, tuple(m.shape[:2]))
    real = msk[..., None].expand_as(m)
    bad = real & (~torch.isfinite(m) | (m < 0))
    if bad.any():
        n, t, g = _first(bad)
        raise DataValidationError(f"{field}[{n}]", f"marginal of pair {g} must be finite and "
                                  "non-negative", t, float(m[n, t, g]))
    sums = m.sum(-1)
    off = msk & ((sums - 1).abs() > MARGINAL_TOL)
    if off.any():
        n, t = _first(off)
        raise DataValidationError(f"{field}[{n}]", "marginals over the pairs must sum to 1",
                                  t, float(sums[n, t]))
    return m.masked_fill(~real, 0.0), msk


def _check_probabilities(x, field: str, M: int | None = None, open_interval=False):
    p = as_tensor(x, field)
    if p.dim() != 1 or (M is not None and p.shape[0] != M):
        want = "[M]" if M is None else f"[{M}]"
        raise MDPValidationError(field, f"expected shape {want}", value=tuple(p.shape))
    bad = ~torch.isfinite(p) | (p < 0) | (p > 1)
    if open_interval:
        bad = bad | (p <= 0) | (p >= 1)
    if bad.any():
        j = int(bad.nonzero()[0, 0])
        rng = "(0, 1)" if open_interval else "[0, 1]"
        raise MDPValidationError(field, f"must lie in {rng}", j, float(p[j]))
    return p


def _batch_fields(batch, field: str = "batch"):
    for name in ("pairs", "mask", "confidence"):
        if not hasattr(batch, name):
            raise DataValidationError(field, f"expected an ObservedBatch (no '{name}')",
                                      value=type(batch).__name__)
    return batch.pairs, batch.mask, batch.confidence


# ------------------------------------------------------------------------------ Eq. 7
@dataclass(frozen=True, eq=False)
class ConfidenceStats:
    """Running sums for ``O-hat`` (Eq. 7): per observed pair ``o``, the sum and the count of
    the confidence scores ``c`` of the steps at which ``o`` was observed.

    ``O-hat(o) = sums[o] / counts[o]``: the running average of the confidence of ``o`` over
    all the demonstrations seen so far (all sessions), which is what Eq. 7 sums over.
    Immutable: :meth:`update` returns a new object.

    Attributes:
        sums: ``[P]`` summed confidence per pair.
        counts: ``[P]`` number of observed steps per pair (float64).
    """

    sums: torch.Tensor
    counts: torch.Tensor

    @classmethod
    def empty(cls, num_pairs: int) -> ConfidenceStats:
        """No data yet, over ``num_pairs`` valid pairs."""
        if int(num_pairs) <= 0:
            raise MDPValidationError("num_pairs", "must be positive", value=num_pairs)
        z = torch.zeros(int(num_pairs), dtype=DTYPE)
        return cls(z, z.clone())

    @property
    def num_pairs(self) -> int:
        return int(self.sums.shape[0])

    @property
    def observed(self) -> torch.Tensor:
        """``[P]`` bool: pairs observed at least once (where ``O-hat`` is defined)."""
        return self.counts > 0

    def update(self, batch) -> ConfidenceStats:
        """Add a batch of observed trajectories (an
        :class:`~rimeo_ppl.models.pair_hmm.ObservedBatch`: ``pairs``, ``mask``,
        ``confidence``); returns a new statistic."""
        pairs, mask, conf = _batch_fields(batch)
        idx, msk = _check_pairs(pairs, mask, self.num_pairs, "batch.pairs")
        c = _float_tensor(conf, "batch.confidence", 2)
        if tuple(c.shape) != tuple(idx.shape):
            raise DataValidationError("batch.confidence", f"expected shape {list(idx.shape)}",
                                      value=tuple(c.shape))
        bad = msk & (~torch.isfinite(c) | (c <= 0) | (c > 1))
        if bad.any():
            n, t = _first(bad)
            raise DataValidationError(f"batch.confidence[{n}]", "must be finite and in (0, 1]",
                                      t, float(c[n, t]))
        o, cv = idx[msk], c[msk]
        sums = self.sums.index_add(0, o, cv)
        counts = self.counts.index_add(0, o, torch.ones_like(cv))
        return ConfidenceStats(sums, counts)

    def o_hat(self, fill: float = 0.0) -> torch.Tensor:
        """``O-hat(o)`` (Eq. 7), ``[P]``; ``fill`` where ``o`` was never observed
        (see :attr:`observed`), so the result has no NaN."""
        safe = torch.where(self.observed, self.counts, torch.ones_like(self.counts))
        return torch.where(self.observed, self.sums / safe,
                           torch.full_like(self.sums, float(fill)))


# ------------------------------------------------------------------------ g-hat
def estimate_ground_truth(pair_marginals, mask, rule: str = "map") -> torch.Tensor:
    """The estimated ground truth ``g-hat`` of Eq. 8 from the smoothing marginals.

    Args:
        pair_marginals: ``[N, T, P]``, ``P(g_t = g | xi_o)`` (rows sum to 1 on real steps).
        mask: ``[N, T]`` bool, True on real steps.
        rule: ``"map"``: per step, the pair of largest marginal (the *marginal* MAP, which
            maximizes the expected number of correct steps; it need not be a feasible path
            and differs from the joint Viterbi path).  Ties go to the lowest pair index.

    Returns:
        ``[N, T]`` long pair indices (0 on padded steps, like ``ObservedBatch.pairs``).
    """
    m, msk = _check_marginals(pair_marginals, mask)
    if rule != "map":
        raise MDPValidationError("rule", "unknown ground-truth rule; expected 'map'",
                                 value=rule)
    return m.argmax(-1).masked_fill(~msk, 0)


# -------------------------------------------------------------------- constraints
@dataclass(frozen=True, eq=False)
class ObservationConstraints:
    """The constraints of the MaxEnt program (Eq. 8), merged.

    Row ``c`` reads ``prod_{agreement[c, j]} p_j prod_{~agreement[c, j]} (1 - p_j) = target[c]``
    and stands for ``weight[c]`` identical constraints (hard constraints: a count; soft:
    the summed posterior probability).

    Attributes:
        agreement: ``[C, M]`` bool, the pattern ``psi^{o, g-hat}``.
        target: ``[C]`` in ``(0, 1]``, ``O-hat(o)`` (Eq. 7).
        weight: ``[C]`` positive.
    """

    agreement: torch.Tensor
    target: torch.Tensor
    weight: torch.Tensor

    def __post_init__(self):
        a = self.agreement if torch.is_tensor(self.agreement) else torch.as_tensor(
            self.agreement)
        if a.dim() != 2 or a.shape[1] == 0:
            raise DataValidationError("constraints.agreement", "expected [C, M] with M > 0",
                                      value=tuple(a.shape))
        if a.dtype != torch.bool:
            if not torch.all((a == 0) | (a == 1)):
                raise DataValidationError("constraints.agreement", "must be boolean (0/1)")
            a = a.to(torch.bool)
        C = a.shape[0]
        t = _float_tensor(self.target, "constraints.target", 1)
        w = _float_tensor(self.weight, "constraints.weight", 1)
        for name, x in (("target", t), ("weight", w)):
            if x.shape[0] != C:
                raise DataValidationError(f"constraints.{name}", f"expected [{C}]",
                                          value=tuple(x.shape))
        bad = ~torch.isfinite(t) | (t <= 0) | (t > 1)
        if bad.any():
            c = int(bad.nonzero()[0, 0])
            raise DataValidationError("constraints.target", "must be finite and in (0, 1]",
                                      c, float(t[c]))
        bad = ~torch.isfinite(w) | (w <= 0)
        if bad.any():
            c = int(bad.nonzero()[0, 0])
            raise DataValidationError("constraints.weight", "must be finite and positive", c,
                                      float(w[c]))
        object.__setattr__(self, "agreement", a)
        object.__setattr__(self, "target", t)
        object.__setattr__(self, "weight", w)

    @property
    def num_constraints(self) -> int:
        return int(self.agreement.shape[0])

    @property
    def num_features(self) -> int:
        return int(self.agreement.shape[1])

    @property
    def never_disagreeing(self) -> torch.Tensor:
        """``[M]`` bool: features that agree in every constraint (no direct evidence of
        noise; determined only through the products -- module docs)."""
        return self.agreement.all(0)

    def log_kernel(self, reliability) -> torch.Tensor:
        """``log k_c`` (Eq. 6) at ``reliability`` ``[M]``: ``[C]``."""
        p = _check_probabilities(reliability, "reliability", self.num_features)
        return feature_kernel_log(self.agreement, p)

    def residuals(self, reliability) -> torch.Tensor:
        """``k_c - target_c`` at ``reliability``: ``[C]``."""
        return self.log_kernel(reliability).exp() - self.target


def _merge(agreement: torch.Tensor, target: torch.Tensor, weight: torch.Tensor):
    keys = torch.cat([agreement.to(DTYPE), target[:, None]], dim=1)
    uniq, inverse = torch.unique(keys, dim=0, return_inverse=True)
    w = torch.zeros(uniq.shape[0], dtype=DTYPE).index_add(0, inverse, weight)
    return ObservationConstraints(uniq[:, :-1] > 0.5, uniq[:, -1].contiguous(), w)


def observation_constraints(psi_pairs, observed, mask, targets, ground_truth=None,
                            pair_marginals=None, min_weight: float = 1e-8
                            ) -> ObservationConstraints:
    """The constraint set of the MaxEnt program (Eq. 8).

    Hard (``ground_truth`` given, e.g. from :func:`estimate_ground_truth`): one constraint
    per real step ``(n, t)``: pattern ``psi^{o, g-hat}`` with ``o = observed[n, t]``, ``g-hat =
    ground_truth[n, t]``, target ``O-hat(o)``; identical ``(pattern, target)`` rows are merged
    and weighted by their count.

    Soft (``pair_marginals`` ``[N, T, P]`` given instead): every ground truth ``g`` of every
    step gives a constraint ``(psi^{o, g}, O-hat(o))`` weighted by ``P(g_t = g | xi_o)``
    (those below ``min_weight`` dropped), merged by summing weights.  A step then
    contributes several patterns with the same target, so the soft program is nearly
    always inconsistent and :func:`maxent_observation_step` returns the
    posterior-weighted least-squares fit ``sum_t E_g[h(o_t, g)^2]`` (module docs): the
    expected squared constraint violation instead of the violation at ``g-hat``.

    Args:
        psi_pairs: ``[P, M]`` binary observation features of the valid pairs.
        observed: ``[N, T]`` observed pair indices (``ObservedBatch.pairs``).
        mask: ``[N, T]`` bool.
        targets: a :class:`ConfidenceStats` (its ``o_hat()``), or ``O-hat`` as ``[P]``.
            Every observed pair needs a target in ``(0, 1]``.
        ground_truth, pair_marginals: exactly one of them.
        min_weight: soft constraints lighter than this are dropped.
    """
    psi = _check_psi(psi_pairs)
    P = psi.shape[0]
    obs, msk = _check_pairs(observed, mask, P, "observed")
    if isinstance(targets, ConfidenceStats):
        if targets.num_pairs != P:
            raise DataValidationError("targets", f"ConfidenceStats over {targets.num_pairs} "
                                      f"pairs, but psi_pairs has {P}")
        o_hat, have = targets.o_hat(), targets.observed
    else:
        o_hat = _float_tensor(targets, "targets", 1)
        if o_hat.shape[0] != P:
            raise DataValidationError("targets", f"expected O-hat of shape [{P}]",
                                      value=tuple(o_hat.shape))
        have = torch.isfinite(o_hat) & (o_hat > 0) & (o_hat <= 1)
    if not msk.any():
        raise DataValidationError("mask", "no observed step: the constraint set would be "
                                  "empty")
    bad = msk & ~have[obs]
    if bad.any():
        n, t = _first(bad)
        o = int(obs[n, t])
        raise DataValidationError(f"observed[{n}]", f"pair {o} has no O-hat target in "
                                  "(0, 1] (never observed in the confidence statistic?)", t,
                                  float(o_hat[o]))
    if (ground_truth is None) == (pair_marginals is None):
        raise DataValidationError("ground_truth", "pass exactly one of ground_truth (hard "
                                  "constraints) and pair_marginals (soft constraints)")
    psi_b = psi > 0.5
    o_real = obs[msk]  # [S] steps
    tgt = o_hat[o_real]
    if ground_truth is not None:
        g, _ = _check_pairs(ground_truth, msk, P, "ground_truth")
        if tuple(g.shape) != tuple(obs.shape):
            raise DataValidationError("ground_truth", f"expected shape {list(obs.shape)}",
                                      value=tuple(g.shape))
        agree = psi_b[o_real] == psi_b[g[msk]]  # [S, M]
        return _merge(agree, tgt, torch.ones_like(tgt))
    shape = tuple(pair_marginals.shape) if hasattr(pair_marginals, "shape") else None
    if shape != (*obs.shape, P):
        raise DataValidationError("pair_marginals", f"expected [{obs.shape[0]}, "
                                  f"{obs.shape[1]}, {P}]", value=shape)
    m, _ = _check_marginals(pair_marginals, msk)
    w = m[msk]  # [S, P]
    keep = w > float(min_weight)
    s_idx, g_idx = keep.nonzero(as_tuple=True)
    if s_idx.numel() == 0:
        raise DataValidationError("pair_marginals", f"no ground truth heavier than "
                                  f"min_weight={min_weight}")
    agree = psi_b[o_real[s_idx]] == psi_b[g_idx]
    return _merge(agree, tgt[s_idx], w[s_idx, g_idx])


# ------------------------------------------------------------------------------ Eq. 8
@dataclass(frozen=True, eq=False)
class ObservationStepResult:
    """Result of :func:`maxent_observation_step`.

    Attributes:
        reliability: ``[M]`` the MaxEnt ``P*(psi)`` in ``[0, 1]`` (``p + pbar = 1``); exactly
            0 or 1 only for features the constraints force onto the boundary.
        residuals: ``[C]`` ``k_c(reliability) - target_c`` (Eq. 6 kernel minus ``O-hat``),
            against the original targets (least-squares residuals if inconsistent).
        max_residual: ``max_c |residuals_c|``.
        entropy: ``sum_j H(Bern(reliability_j))`` in nats.
        iterations: L-BFGS and least-squares (Levenberg-Marquardt) iterations, all phases,
            rounds, escapes and restarts together.
        converged: whether the chosen solver met its tolerance.
        consistent: whether some ``p`` satisfies every constraint (to ``constraint_tol``).
        objective: final value of the minimized objective (``L'^2 / 2``, the penalty or
            the augmented Lagrangian).
        message: what happened, in words.
        method: the objective's name.
        local_maximum: whether ``reliability`` passes the second-order test for a local
            maximum of the entropy on the constraint manifold (the reduced Hessian of the
            Lagrangian is negative semi-definite).  The program is not convex (the
            constraints are nonlinear in ``p``), and minimizing ``L'`` finds *any* critical
            point of ``L``, saddle points and entropy minima included: False flags those.
    """

    reliability: torch.Tensor
    residuals: torch.Tensor
    max_residual: float
    entropy: float
    iterations: int
    converged: bool
    consistent: bool
    objective: float
    message: str
    method: str
    local_maximum: bool


def bernoulli_entropy(p) -> torch.Tensor:
    """``H(Bern(p)) = -p log p - (1 - p) log(1 - p)`` elementwise (``0 log 0 = 0``)."""
    p = as_tensor(p, "p")
    return -(torch.xlogy(p, p) + torch.xlogy(1 - p, 1 - p))


class _Problem:
    """The Eq. 8 program over the free features; fixed ones enter the kernels as constants."""

    def __init__(self, cons: ObservationConstraints, free: torch.Tensor, values: torch.Tensor,
                 space: str):
        self.space = space
        a = cons.agreement.to(DTYPE)
        self.A, self.D = a[:, free], 1.0 - a[:, free]
        self.w = cons.weight
        self.sw = cons.weight.sqrt()
        self.free = free
        af, df = a[:, ~free], 1.0 - a[:, ~free]
        pf = values[~free]
        # Constant part of log k_c from the fixed features (0 log 0 = 0 convention).
        lp = torch.log(torch.where(pf > 0, pf, torch.ones_like(pf)))
        lq = torch.log1p(-torch.where(pf < 1, pf, torch.zeros_like(pf)))
        self.const = af @ lp + df @ lq
        impossible = (df @ (pf >= 1).to(DTYPE)) + (af @ (pf <= 0).to(DTYPE))
        if (impossible > 0).any():
            c = int((impossible > 0).nonzero()[0, 0])
            raise DataValidationError("fixed", "a fixed feature with reliability 0 or 1 makes "
                                      "the Eq. 6 kernel of this constraint exactly 0, but its "
                                      "target is positive", c)
        self.log_t = torch.log(cons.target)

    @property
    def num_free(self) -> int:
        return int(self.A.shape[1])

    def log_k(self, logp, logq):
        return self.const + self.A @ logp + self.D @ logq

    def h(self, logp, logq):
        """Constraint residuals in the chosen space, and ``dh / dlog k``."""
        lk = self.log_k(logp, logq)
        if self.space == "log":
            return lk - self.log_t, torch.ones_like(lk)
        k = lk.exp()
        return k - self.log_t.exp(), k

    def h_at(self, p):
        """Residuals at reliabilities ``p`` of the free features (``pbar = 1 - p``)."""
        return self.h(torch.log(p), torch.log1p(-p))[0]

    def residual_jac(self, z):
        """Weighted residuals ``sqrt(w) h`` at ``p = sigmoid(z)``, their Jacobian in ``z`` and
        the plain residuals ``h``."""
        p = torch.sigmoid(z)
        h, dfac = self.h(F.logsigmoid(z), F.logsigmoid(-z))
        dlogk = self.A * (1.0 - p) - self.D * p  # d log k_c / d z_j
        return self.sw * h, (self.sw * dfac)[:, None] * dlogk, h

    def parts(self, z, d):
        """``p = sigmoid(z)``, ``pbar = (1 - p) e^d`` (``d = 0``: ``p + pbar = 1``)."""
        logp, logq = F.logsigmoid(z), F.logsigmoid(-z) + d.clamp(-D_CAP, D_CAP)
        p, pbar = torch.sigmoid(z), logq.exp()
        h, dfac = self.h(logp, logq)
        ent = -(p * logp + pbar * logq).sum()
        return p, pbar, logp, logq, h, dfac, ent, p + pbar - 1.0

    def lagrangian_grad(self, z, d, v, lam):
        """``grad L`` with respect to ``p``, ``pbar``, ``v`` and ``lambda`` (Eq. 8)."""
        p, pbar, logp, logq, h, dfac, _, s = self.parts(z, d)
        vd = v * dfac
        g_p = -(logp + 1.0) + (self.A.t() @ vd) / p + lam
        g_q = -(logq + 1.0) + (self.D.t() @ vd) / pbar + lam
        return g_p, g_q, h, s

    def lprime_projected(self, z, d):
        """``L'^2 / 2`` minimized over the multipliers (variable projection).

        ``v, lambda`` are the exact least-squares minimizers of ``||grad_{p, pbar} L||`` at
        ``(z, d)`` (rank-revealing ``gelsd``), held constant for autograd: by the envelope
        theorem the gradient of ``min_{v, lambda} L'^2 / 2`` is the partial gradient at the
        minimizer, so this is exact.
        """
        v, lam = self.multiplier_estimate(z, d)
        g_p, g_q, h, s = self.lagrangian_grad(z, d, v, lam)
        return 0.5 * ((g_p * g_p).sum() + (g_q * g_q).sum() + (self.w * h * h).sum()
                      + (s * s).sum())

    def multiplier_estimate(self, z, d):
        """Least-squares ``(v, lambda)`` making ``grad_{p, pbar} L`` smallest at ``(z, d)``."""
        with torch.no_grad():
            p, pbar, logp, logq, _, dfac, _, _ = self.parts(z.detach(), d.detach())
            eye = torch.eye(p.shape[0], dtype=DTYPE)
            Jp = (self.A * dfac[:, None] / p).t()  # [Mf, C]
            Jq = (self.D * dfac[:, None] / pbar).t()
            K = torch.cat([torch.cat([Jp, eye], 1), torch.cat([Jq, eye], 1)], 0)
            rhs = torch.cat([logp + 1.0, logq + 1.0])
            sol = torch.linalg.lstsq(K, rhs[:, None], driver="gelsd").solution[:, 0]
            C = self.A.shape[0]
            return sol[:C], sol[C:]


def _least_squares(prob: _Problem, z0: torch.Tensor, max_iter: int, stop_tol: float):
    """``argmin_z sum_c w_c h_c(sigmoid(z))^2`` by Levenberg-Marquardt (Marquardt's diagonal
    scaling, so a logit running off to a boundary takes unit steps); ``(z, iterations)``."""
    z = z0.clone()
    if z.numel() == 0:
        return z, 0
    r, J, h = prob.residual_jac(z)
    cost, mu, it = 0.5 * float(r @ r), 1e-3, 0
    eye = torch.eye(z.numel(), dtype=DTYPE)
    while it < max_iter and float(h.abs().max()) > stop_tol:
        g = J.t() @ r
        JTJ = J.t() @ J
        s = JTJ.diagonal().clamp_min(1e-300).rsqrt()
        Hs, gs = s[:, None] * JTJ * s[None, :], s * g
        if float(gs.abs().max()) <= 1e-13 * math.sqrt(2 * cost):
            break  # stationary: the least-squares fit of inconsistent constraints
        it += 1
        while mu <= 1e12:
            z_new = (z - s * torch.linalg.solve(Hs + mu * eye, gs)).clamp(-LS_LOGIT_CAP,
                                                                       LS_LOGIT_CAP)
            r_new, J_new, h_new = prob.residual_jac(z_new)
            cost_new = 0.5 * float(r_new @ r_new)
            if cost_new < cost:
                break
            mu *= 4.0
        else:
            break  # no decrease at any damping
        rel = (cost - cost_new) / cost
        z, r, J, h, cost = z_new, r_new, J_new, h_new, cost_new
        mu = max(mu / 3.0, 1e-12)
        if rel <= 1e-13:
            break
    return z, it


def _forced_to_boundary(prob: _Problem, p: torch.Tensor, cand: torch.Tensor) -> bool:
    """Whether the candidates (features at 1 agreeing everywhere, or at 0 disagreeing
    everywhere) must stay there: moving them inward lowers every ``log k_c`` alike, and the
    other free features cannot compensate when ``1_C`` is outside the range of their
    Jacobian ``d log k / d p`` (weighted)."""
    rest = ~cand
    u = prob.sw
    if not rest.any():
        return True
    pr = p[rest]
    J = prob.sw[:, None] * (prob.A[:, rest] / pr - prob.D[:, rest] / (1.0 - pr))
    sol = torch.linalg.lstsq(J, u[:, None], driver="gelsd").solution
    resid = float(torch.linalg.vector_norm(J @ sol[:, 0] - u))
    return resid > 1e-6 * float(torch.linalg.vector_norm(u))


def _second_order(prob: _Problem, p: torch.Tensor, tol: float = 1e-6):
    """Second-order test at ``p`` (free features, ``pbar = 1 - p``): the Hessian of the
    Lagrangian ``H + sum_c v_c (log k_c - log O_c)`` on the tangent space of the constraints
    must be negative semi-definite (``v`` its least-squares first-order estimate).  The
    test is invariant to writing the constraints in log or linear space.  Returns ``(ok,
    direction)``, the direction (unit, in ``p``) of largest curvature when not ok."""
    if p.numel() == 0:
        return True, p
    with torch.no_grad():
        p = p.clamp(1e-12, 1 - 1e-12)
        q = 1.0 - p
        J = prob.A / p - prob.D / q  # d log k_c / d p_j   [C, Mf]
        grad_h = torch.log(q) - torch.log(p)  # dH / dp
        v = torch.linalg.lstsq(J.t(), -grad_h[:, None], driver="gelsd").solution[:, 0]
        hess = -1.0 / (p * q) - (v[:, None] * (prob.A / p**2 + prob.D / q**2)).sum(0)
        _, sv, vh = torch.linalg.svd(J, full_matrices=True)
        rank = int((sv > 1e-10 * max(float(sv.max()), 1.0)).sum()) if sv.numel() else 0
        Z = vh[rank:].t()  # null space of J: the tangent directions
        if Z.shape[1] == 0:
            return True, torch.zeros_like(p)
        red = Z.t() @ (hess[:, None] * Z)
        eig, vec = torch.linalg.eigh(0.5 * (red + red.t()))
        ok = bool(eig[-1] <= tol * max(1.0, float(hess.abs().max())))
        return ok, Z @ vec[:, -1]


def _lbfgs(fun, x0: torch.Tensor, max_iter: int, tol: float, stop=None, chunk: int = 10,
           rtol: float = 1e-12, history_size: int = 50):
    """Minimize ``fun`` with L-BFGS (strong Wolfe); returns ``(x, value, iterations, reason)``.

    Runs in chunks of ``chunk`` iterations (the L-BFGS memory is kept between chunks) and
    stops at the first of: ``stop(x)`` holds (``"stop"``, also checked at the start),
    gradient sup-norm ``<= tol`` (``"gradient"``), relative decrease over a chunk ``<= rtol``
    (``"stalled"``), ``max_iter`` iterations (``"max_iter"``).
    """
    x = torch.nn.Parameter(x0.detach().clone())
    with torch.no_grad():
        prev = float(fun(x))
    if x.numel() == 0 or (stop is not None and stop(x.detach())):
        return x.detach(), prev, 0, "stop"
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=chunk, max_eval=chunk * 2,
                            tolerance_grad=tol, tolerance_change=0.0,
                            history_size=history_size, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = fun(x)
        if not torch.isfinite(loss):  # overflow far out on a line search: reject the step
            x.grad = torch.zeros_like(x)
            return torch.tensor(NON_FINITE_VALUE, dtype=DTYPE)
        loss.backward()
        return loss

    done, reason, value = 0, "max_iter", prev
    while done < max_iter:
        before = opt.state[x].get("n_iter", 0) if x in opt.state else 0
        opt.step(closure)
        after = opt.state[x]["n_iter"]
        done += after - before
        with torch.no_grad():
            value = float(fun(x))
        if stop is not None and stop(x.detach()):
            reason = "stop"
            break
        if x.grad is not None and float(x.grad.abs().max()) <= tol:
            reason = "gradient"
            break
        if after - before < chunk or prev - value <= rtol * abs(value):
            reason = "stalled"
            break
        prev = value
    return x.detach(), value, done, reason


def _start_point(init, M: int, seed: int) -> torch.Tensor:
    if init is None:
        return torch.full((M,), 0.5, dtype=DTYPE)
    if isinstance(init, str):
        if init != "random":
            raise MDPValidationError("init", "expected a tensor, None or 'random'", value=init)
        gen = torch.Generator().manual_seed(int(seed))
        return 0.05 + 0.9 * torch.rand(M, generator=gen, dtype=DTYPE)
    return _check_probabilities(init, "init", M)


def maxent_observation_step(constraints: ObservationConstraints, init=None, *,
                            objective: str = "lagrangian-gradient", space: str = "log",
                            fixed=None, seed: int = 0, tol: float = 1e-7,
                            inner_tol: float = 1e-10,
                            constraint_tol: float = 1e-6, max_iter: int = 5000,
                            max_rounds: int | None = None,
                            penalty_init: tuple[float, float] = (0.01, 1e-4),
                            inner_max_iter: int = 200, restarts: int = 0,
                            multipliers: str = "projected",
                            max_escapes: int = 3,
                            history_size: int = 50) -> ObservationStepResult:
    """The MaxEnt observation step (Eq. 8): the maximum-entropy feature reliabilities
    whose Eq. 6 kernels match the ``O-hat`` targets (module docs for the method).

    Args:
        constraints: from :func:`observation_constraints` (at least one).
        init: start point ``[M]`` in ``[0, 1]`` (warm start: the previous session's
            ``P*``); ``None``: 0.5 (the maximum-entropy point); ``"random"``: uniform(0.05,
            0.95) from ``seed`` (the authors' initialization).  Free features start from it
            clipped to ``[1e-4, 1 - 1e-4]``.
        objective: ``"lagrangian-gradient"`` (the paper's ``L'``), ``"penalty"`` (the
            authors' code) or ``"augmented-lagrangian"``.
        space: ``"log"`` (constraints ``log k = log O``) or ``"linear"`` (``k = O``).
        fixed: optional ``[M]`` bool; fixed features keep their ``init`` value (0.5 without
            ``init``) and enter the kernels as constants.
        tol: ``"lagrangian-gradient"``: the tolerance on ``||grad L||`` for ``converged``
            (torch's strong-Wolfe line search resolves steps down to about 1e-9, which
            limits ``||grad L||`` to about 1e-9 .. 1e-8).
        inner_tol: gradient tolerance of each penalty round (``"penalty"``: times
            ``max(1, v)``, the scale of its gradient).
        constraint_tol: consistency threshold on ``max_c |h_c|`` at the least-squares fit,
            and the feasibility the penalty methods must reach.
        max_iter: iteration cap per solve (the least-squares phase, the ``L'`` solve, or
            each penalty round).
        max_rounds: rounds of the penalty methods (default 30 for ``"penalty"``, 50 for
            ``"augmented-lagrangian"``).
        penalty_init: ``(v, l)`` starting penalties of ``"penalty"``.
        inner_max_iter: L-BFGS iteration cap of each penalty round (the next round goes
            on from where it stopped).
        multipliers: ``"lagrangian-gradient"`` only: ``"projected"`` (default) minimizes
            ``L'`` over ``v, lambda`` in closed form at every ``(p, pbar)`` (variable
            projection; the same minimizers as the joint minimization, much better
            conditioned); ``"joint"`` runs L-BFGS over ``(p, pbar, v, lambda)`` together.
        restarts: extra starts (uniform(0.05, 0.95) from ``seed + 1``, projected on the
            constraints); the best local maximum (highest entropy) is kept.  The program
            is not convex, so a single start finds a local maximum near it.
        max_escapes: when a solve ends at a critical point that fails the second-order
            test (a saddle), restart it this many times from a step of ``ESCAPE_STEP``
            along the direction of positive curvature (for ``"lagrangian-gradient"``, which
            would slide back to the saddle, the restart runs the augmented Lagrangian
            first and then polishes its answer with ``L'``).
        history_size: L-BFGS memory.

    Returns:
        :class:`ObservationStepResult`.
    """
    if not isinstance(constraints, ObservationConstraints):
        raise DataValidationError("constraints", "expected ObservationConstraints",
                                  value=type(constraints).__name__)
    if constraints.num_constraints == 0:
        raise DataValidationError("constraints", "empty: the MaxEnt step needs at least one "
                                  "constraint (an observed step)")
    if objective not in OBJECTIVES:
        raise MDPValidationError("objective", f"expected one of {OBJECTIVES}",
                                 value=objective)
    if space not in ("log", "linear"):
        raise MDPValidationError("space", "expected 'log' or 'linear'", value=space)
    if multipliers not in ("projected", "joint"):
        raise MDPValidationError("multipliers", "expected 'projected' or 'joint'",
                                 value=multipliers)
    M = constraints.num_features
    p0 = _start_point(init, M, seed)
    free = (torch.ones(M, dtype=torch.bool) if fixed is None
            else ~_mask_tensor(fixed, (M,), "fixed"))
    values = p0.clone()
    prob = _Problem(constraints, free, values, space)
    z0 = _logit(p0[free].clamp(START_CLIP, 1 - START_CLIP))

    # 1. Least squares: consistent or not, and the best achievable kernels.
    z_ls, iterations = _least_squares(prob, z0, max_iter, 0.1 * constraint_tol)
    with torch.no_grad():
        lp, lq = F.logsigmoid(z_ls), F.logsigmoid(-z_ls)
        ls_max = float(prob.h(lp, lq)[0].abs().max())
    consistent = ls_max <= constraint_tol

    # 1b. Features the constraints force onto the boundary are set exactly there: the
    #     entropy has infinite slope at 0 and 1, so no Lagrangian critical point exists.
    p_ls = torch.sigmoid(z_ls)
    hi = (p_ls >= 1 - SNAP_TOL) & (prob.A > 0.5).all(0)
    lo = (p_ls <= SNAP_TOL) & (prob.D > 0.5).all(0)
    cand = hi | lo
    snapped = torch.zeros(M, dtype=torch.bool)
    if cand.any() and _forced_to_boundary(prob, p_ls, cand):
        idx = free.nonzero()[:, 0]
        snapped[idx[cand]] = True
        values[idx[hi]] = 1.0
        values[idx[lo]] = 0.0
        free = free & ~snapped
        p_ls, lp, lq = p_ls[~cand], lp[~cand], lq[~cand]
    prob = _Problem(constraints, free, values, space)
    if not consistent:
        prob.log_t = prob.log_k(lp, lq)  # the least-squares fits: consistent targets
    Mf = prob.num_free
    z_start = _logit(p_ls.clamp(START_CLIP, 1 - START_CLIP))

    opts = dict(objective=objective, multipliers=multipliers, tol=tol, inner_tol=inner_tol,
                constraint_tol=constraint_tol, max_iter=max_iter, max_rounds=max_rounds,
                penalty_init=penalty_init, inner_max_iter=inner_max_iter,
                history_size=history_size)

    # 2. Maximum entropy from the least-squares point, escaping saddle points, and from
    #    ``restarts`` random least-squares points; keep the best local maximum.
    def via_alm(z):
        """The augmented Lagrangian (a descent method on -H, so it does not stop at saddle
        points or at spurious minima of ||grad L||), then a polish with L'."""
        alm = _maxent_solve(prob, z, **{**opts, "objective": "augmented-lagrangian"})
        pol = _maxent_solve(prob, _logit(alm.p.clamp(START_CLIP, 1 - START_CLIP)), **opts)
        return pol, alm.iterations + pol.iterations

    def attempt(z_start):
        sol = _maxent_solve(prob, z_start, **opts)
        its, esc, rescued = sol.iterations, 0, False
        if objective == "lagrangian-gradient" and not sol.converged:
            # Minimizing ||grad L||^2 can stall at a local minimum that is no critical point.
            new, it = via_alm(z_start)
            its += it
            if new.converged or new.value < sol.value:
                sol, rescued = new, True
        ok, direction = _second_order(prob, sol.p)
        while not ok and esc < max_escapes:
            esc += 1
            p_new = (sol.p + ESCAPE_STEP * direction).clamp(START_CLIP, 1 - START_CLIP)
            z_new, it = _least_squares(prob, _logit(p_new), max_iter, 0.1 * constraint_tol)
            its += it
            if objective == "lagrangian-gradient":  # L' would slide back to the saddle
                new, it = via_alm(z_new)
            else:
                new = _maxent_solve(prob, z_new, **opts)
                it = new.iterations
            its += it
            ok_new, dir_new = _second_order(prob, new.p)
            if ok_new or _entropy(new.p) > _entropy(sol.p):
                sol, ok, direction = new, ok_new, dir_new
        return sol, ok, its, esc, rescued

    sol, local_max, it, escapes, rescued = attempt(z_start)
    iterations += it
    gen = torch.Generator().manual_seed(int(seed) + 1)
    for _ in range(int(restarts)):
        pr = 0.05 + 0.9 * torch.rand(Mf, generator=gen, dtype=DTYPE)
        z_r, it = _least_squares(prob, _logit(pr), max_iter, 0.1 * constraint_tol)
        cand_sol, cand_ok, it2, esc, resc = attempt(z_r)
        iterations += it + it2
        escapes += esc
        better = ((cand_ok, _entropy(cand_sol.p)) > (local_max, _entropy(sol.p))
                  and cand_sol.violation <= max(constraint_tol, 2.0 * sol.violation))
        if better:
            sol, local_max, rescued = cand_sol, cand_ok, resc

    # Report at the renormalized reliability p / (p + pbar).
    with torch.no_grad():
        rel = values.clone()
        rel[free] = sol.p
        residuals = constraints.residuals(rel)
        max_res = float(residuals.abs().max())
        entropy = float(bernoulli_entropy(rel).sum())
    status = "converged" if sol.converged else "NOT converged"
    message = f"{status} ({objective}, {space} space): {sol.detail}"
    if rescued:
        message += ("; L' first stalled away from a critical point (a spurious minimum of "
                    "||grad L||): restarted with the augmented Lagrangian, then L'")
    if escapes:
        message += f"; {escapes} saddle-point escape(s)"
    if restarts:
        message += f"; best of {1 + int(restarts)} starts"
    if snapped.any():
        message += (f"; features {snapped.nonzero()[:, 0].tolist()} forced to exactly 0 or 1 "
                    "by the constraints")
    if not local_max:
        message += ("; WARNING: a critical point that is not a local maximum of the entropy "
                    "(saddle or minimum): try another init, restarts or objective")
    if consistent:
        message += "; constraints consistent"
    else:
        message += (f"; constraints INCONSISTENT (no reliability satisfies them all): solved "
                    f"in the least-squares sense, max |h| = {ls_max:.3g} at the fit, maximum "
                    "entropy among the least-squares fits")
    return ObservationStepResult(rel, residuals, max_res, entropy, int(iterations),
                                 bool(sol.converged), bool(consistent), float(sol.value),
                                 message, objective, bool(local_max))


@dataclass(frozen=True, eq=False)
class _Solution:
    p: torch.Tensor  # renormalized reliabilities of the free features
    value: float
    converged: bool
    violation: float
    iterations: int
    detail: str


def _entropy(p: torch.Tensor) -> float:
    return float(bernoulli_entropy(p).sum())


def _renormalized(z, d):
    """``p / (p + pbar)`` for ``p = sigmoid(z)``, ``pbar = (1 - p) e^d``."""
    return torch.sigmoid(z - d)


def _maxent_solve(prob: _Problem, z_start: torch.Tensor, *, objective: str, multipliers: str,
                  tol: float,
                  inner_tol: float, constraint_tol: float, max_iter: int,
                  max_rounds: int | None, penalty_init, inner_max_iter: int,
                  history_size: int) -> _Solution:
    """One solve of the maximum-entropy program from ``z_start`` (free-feature logits)."""
    Mf = prob.num_free
    if Mf == 0:
        return _Solution(torch.zeros(0, dtype=DTYPE), 0.0, True, 0.0, 0,
                         "no free feature left")

    def violation(p):
        with torch.no_grad():
            return float(prob.h_at(p).abs().max())

    if objective == "lagrangian-gradient":
        C = prob.A.shape[0]
        if multipliers == "projected":
            def lprime(x):
                return prob.lprime_projected(x[:Mf], x[Mf:2 * Mf])

            x0 = torch.cat([z_start, torch.zeros_like(z_start)])
        else:
            v0, lam0 = prob.multiplier_estimate(z_start, torch.zeros_like(z_start))

            def lprime(x):
                z, d, v, lam = x[:Mf], x[Mf:2 * Mf], x[2 * Mf:2 * Mf + C], x[2 * Mf + C:]
                g_p, g_q, h, s = prob.lagrangian_grad(z, d, v, lam)
                return 0.5 * ((g_p * g_p).sum() + (g_q * g_q).sum()
                              + (prob.w * h * h).sum() + (s * s).sum())

            x0 = torch.cat([z_start, torch.zeros_like(z_start), v0, lam0])
        x, value, it, why = _lbfgs(lprime, x0, max_iter, 0.0,
                                   stop=lambda x: float(lprime(x)) <= 0.5 * tol * tol,
                                   history_size=history_size)
        p = _renormalized(x[:Mf], x[Mf:2 * Mf])
        gnorm = math.sqrt(2.0 * max(value, 0.0))
        return _Solution(p, value, gnorm <= tol, violation(p), it,
                         f"||grad L|| = {gnorm:.3g} after {it} L-BFGS iterations ({why})")

    penalty = objective == "penalty"
    rounds = max_rounds if max_rounds is not None else (30 if penalty else 50)
    if penalty:
        # The authors' variables: p and pbar, the constraint p + pbar = 1 penalized.
        x = torch.cat([z_start, torch.zeros_like(z_start)])
        v_pen, l_pen = float(penalty_init[0]), float(penalty_init[1])

        def split(x):
            return x[:Mf], x[Mf:]
    else:
        # pbar = 1 - p by construction (d = 0): only the kernel constraints remain.
        x = z_start.clone()
        rho, last_viol = 10.0, math.inf
        v0, _ = prob.multiplier_estimate(z_start, torch.zeros_like(z_start))
        mu = -v0 / prob.w  # f = -H + w mu h: the sign opposite to L's

        def split(x):
            return x, torch.zeros_like(x)
    converged, value, r, viol, iterations = False, math.nan, 0, math.inf, 0
    best_viol = math.inf
    for r in range(1, rounds + 1):  # noqa: B007 - r is reported
        if penalty:
            scale = max(1.0, v_pen)

            def f(x, v_pen=v_pen, l_pen=l_pen):
                _, _, _, _, h, _, ent, s = prob.parts(*split(x))
                return (-ent + 0.5 * v_pen * (prob.w * h * h).sum()
                        + 0.5 * l_pen * (s * s).sum())
        else:
            scale = 1.0  # rho stays moderate: the gradient keeps its scale

            def f(x, mu=mu, rho=rho):
                _, _, _, _, h, _, ent, _ = prob.parts(*split(x))
                return -ent + (prob.w * (mu * h + 0.5 * rho * h * h)).sum()
        x, value, it, _ = _lbfgs(f, x, min(max_iter, inner_max_iter), inner_tol * scale,
                                 rtol=1e-15, history_size=history_size)
        iterations += it
        viol = violation(_renormalized(*split(x)))
        if viol <= constraint_tol:
            converged = True
            # The augmented Lagrangian goes on while a round still halves the violation.
            if penalty or viol <= 1e-3 * constraint_tol or viol > 0.5 * best_viol:
                break
        best_viol = min(best_viol, viol)
        if penalty:
            v_pen, l_pen = 2.0 * v_pen, 2.0 * l_pen
        else:
            with torch.no_grad():
                h = prob.parts(*split(x))[4]
            mu = mu + rho * h
            sviol = float(h.abs().max())
            if sviol > 0.25 * last_viol:
                rho *= 10.0
            last_viol = sviol
    p = _renormalized(*split(x))
    return _Solution(p, value, converged, viol, iterations,
                     f"max constraint violation {viol:.3g} after {r} round(s), "
                     f"{iterations} L-BFGS iterations")


def _logit(p: torch.Tensor) -> torch.Tensor:
    return torch.logit(p)


# ------------------------------------------------------------------------------ RIFOM
@dataclass(frozen=True, eq=False)
class FeatureFrequencyStats:
    """The RIFOM baseline's frequentist observation model (Sec. 6), as a running statistic.

    The paper: "RIFOM assumes that the ground truth is the same as the observation and
    learns ``P*_i`` as the running average of normalized frequencies of observation
    features activated in the demonstration".  Our reading: for each feature ``j``, the
    *normalized frequency* is the fraction of observed steps whose observed pair activates
    it (``psi_j(o_t) = 1``), and the *running average* pools all steps of all sessions:
    ``P*_j = sum_t psi_j(o_t) / #steps``.  ``weighting="trajectories"`` averages the
    per-session frequencies weighted by the number of trajectories instead, the way
    Eq. 10 blends feature expectations (equal to the pooled one when every trajectory has
    the same length).

    Alternatives we rejected: (a) frequencies normalized *across* features (summing to 1
    over the ``M`` features) -- a distribution over features, not ``M`` Bernoulli
    probabilities; (b) the agreement frequency ``psi_j^{o, g}`` with ``g = o`` -- identically
    1 (perfect perception), so no baseline at all; (c) the authors' code, which counts only
    the last step of each trajectory -- a bug, not copied.  Note that the estimate is a
    feature *prevalence*, not a noise rate: it ignores the confidences, and this is why
    the paper finds it fails to generalize.

    Attributes:
        activations: ``[M]`` summed ``psi_j(o_t)`` over real steps.
        steps: ``[]`` number of real steps.
        session_frequencies: ``[M]`` ``sum_i N_i f_i`` (``f_i`` session ``i``'s frequency).
        trajectories: ``[]`` ``sum_i N_i``.
    """

    activations: torch.Tensor
    steps: torch.Tensor
    session_frequencies: torch.Tensor
    trajectories: torch.Tensor

    @classmethod
    def empty(cls, num_features: int) -> FeatureFrequencyStats:
        if int(num_features) <= 0:
            raise MDPValidationError("num_features", "must be positive", value=num_features)
        z = torch.zeros(int(num_features), dtype=DTYPE)
        s = torch.zeros((), dtype=DTYPE)
        return cls(z, s, z.clone(), s.clone())

    @property
    def num_features(self) -> int:
        return int(self.activations.shape[0])

    def update(self, batch, psi_pairs) -> FeatureFrequencyStats:
        """Add one session's observed batch (``pairs``, ``mask``); ``psi_pairs`` ``[P, M]``."""
        psi = _check_psi(psi_pairs)
        if psi.shape[1] != self.num_features:
            raise MDPValidationError("psi_pairs", f"expected {self.num_features} features",
                                     value=tuple(psi.shape))
        pairs, mask, _ = _batch_fields(batch)
        idx, msk = _check_pairs(pairs, mask, psi.shape[0], "batch.pairs")
        steps = msk.sum()
        if int(steps) == 0:
            raise DataValidationError("batch.mask", "no observed step in the session")
        act = psi[idx[msk]].sum(0)
        n_traj = msk.any(1).sum().to(DTYPE)
        return FeatureFrequencyStats(self.activations + act, self.steps + steps.to(DTYPE),
                                     self.session_frequencies + n_traj * act / steps,
                                     self.trajectories + n_traj)

    def reliability(self, weighting: str = "steps") -> torch.Tensor:
        """``P*`` ``[M]`` in ``[0, 1]``; 0.5 everywhere before any data."""
        if weighting == "steps":
            num, den = self.activations, self.steps
        elif weighting == "trajectories":
            num, den = self.session_frequencies, self.trajectories
        else:
            raise MDPValidationError("weighting", "expected 'steps' or 'trajectories'",
                                     value=weighting)
        if float(den) <= 0:
            return torch.full_like(num, 0.5)
        return (num / den).clamp(0.0, 1.0)


# -------------------------------------------------------------------------- conjugate
class AgreementCounts(NamedTuple):
    """Expected agreement / disagreement counts per feature, ``[M]`` each."""

    agree: torch.Tensor
    disagree: torch.Tensor


def expected_agreement_counts(pair_marginals, observed, mask, psi_pairs) -> AgreementCounts:
    """Posterior expected counts of the Eq. 6 indicators ``psi_j^{o, g}``.

    ``agree_j = sum_{n, t real} sum_g P(g_t = g | xi_o) 1[psi_j(o_t) = psi_j(g)]`` and
    ``disagree_j`` the same with ``!=`` (so ``agree + disagree`` = the number of real steps).
    Vectorized: with ``E = marginals @ psi``, ``agree = psi(o) E + (1 - psi(o)) (1 - E)``.
    """
    psi = _check_psi(psi_pairs)
    P = psi.shape[0]
    m, msk = _check_marginals(pair_marginals, mask)
    if m.shape[2] != P:
        raise DataValidationError("pair_marginals", f"expected {P} pairs in the last "
                                  "dimension (psi_pairs rows)", value=tuple(m.shape))
    obs, _ = _check_pairs(observed, msk, P, "observed")
    if tuple(obs.shape) != tuple(m.shape[:2]):
        raise DataValidationError("observed", f"expected shape {list(m.shape[:2])}",
                                  value=tuple(obs.shape))
    E = m @ psi  # [N, T, M]: P(psi_j(g_t) = 1)
    tot = m.sum(-1, keepdim=True)
    po = psi[obs]  # [N, T, M]
    agree = po * E + (1.0 - po) * (tot - E)
    real = msk[..., None].to(DTYPE)
    agree = (agree * real).sum((0, 1))
    disagree = (tot * real).sum((0, 1)) - agree
    return AgreementCounts(agree, disagree.clamp_min(0.0))


@dataclass(frozen=True, eq=False)
class BetaReliability:
    """Independent ``Beta(alpha_j, beta_j)`` posteriors over the reliabilities ``p_j``.

    Given the ground truth, the raw Eq. 6 kernel's complete-data likelihood of a step is
    ``prod_j p_j^{agree_j} (1 - p_j)^{disagree_j}``: a Bernoulli likelihood per feature, so
    ``Beta(alpha + #agree, beta + #disagree)`` is its *exact* conjugate posterior.  With the
    ground truth unknown, updating with the posterior *expected* counts
    (:func:`expected_agreement_counts`) is the online-EM / variational (mean-field) update.
    For the *normalized* likelihood ``k(o, g) / sum_{o'} k(o', g)`` the normalizer depends on
    ``p``, the model is not conjugate, and this update is an approximation that ignores
    the normalizer.

    Attributes:
        alpha, beta: ``[M]`` positive pseudo-counts of agreements / disagreements.
    """

    alpha: torch.Tensor
    beta: torch.Tensor

    def __post_init__(self):
        a = _float_tensor(self.alpha, "alpha", 1)
        b = _float_tensor(self.beta, "beta", 1)
        if a.shape != b.shape:
            raise MDPValidationError("beta", f"expected shape {tuple(a.shape)}",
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

    @property
    def num_features(self) -> int:
        return int(self.alpha.shape[0])

    def update(self, agree, disagree, decay: float = 1.0) -> BetaReliability:
        """``Beta(decay * alpha + agree, decay * beta + disagree)`` (a new object).

        ``decay`` in ``(0, 1]`` discounts all past evidence, the prior included
        (exponential forgetting; 1 is the exact Bayesian update).
        """
        M = self.num_features
        ag = _float_tensor(agree, "agree", 1)
        dg = _float_tensor(disagree, "disagree", 1)
        for name, x in (("agree", ag), ("disagree", dg)):
            if x.shape[0] != M:
                raise MDPValidationError(name, f"expected [{M}]", value=tuple(x.shape))
            bad = ~torch.isfinite(x) | (x < 0)
            if bad.any():
                j = int(bad.nonzero()[0, 0])
                raise MDPValidationError(name, "counts must be finite and non-negative", j,
                                         float(x[j]))
        d = float(decay)
        if not (0.0 < d <= 1.0):
            raise MDPValidationError("decay", "must lie in (0, 1]", value=decay)
        return BetaReliability(d * self.alpha + ag, d * self.beta + dg)

    def mean(self) -> torch.Tensor:
        """``alpha / (alpha + beta)``."""
        return self.alpha / (self.alpha + self.beta)

    def mode(self) -> torch.Tensor:
        """The mode, ``(alpha - 1) / (alpha + beta - 2)`` for ``alpha, beta >= 1`` (not both 1).

        Elsewhere, the point of largest density: 0 if ``alpha < 1 <= beta``, 1 if ``beta < 1
        <= alpha``; for ``alpha, beta < 1`` (unbounded at both ends) the end with the
        smaller exponent (0 if ``alpha < beta``, 1 if ``alpha > beta``); 0.5 when the density
        is flat (``alpha = beta = 1``) or symmetric with ``alpha = beta < 1``.  No NaN.
        """
        a, b = self.alpha, self.beta
        interior = (a >= 1) & (b >= 1) & ((a + b) > 2)
        den = torch.where(interior, a + b - 2, torch.ones_like(a))
        out = torch.where(interior, (a - 1) / den, torch.full_like(a, 0.5))
        out = torch.where((a < 1) & (b >= 1), torch.zeros_like(a), out)
        out = torch.where((b < 1) & (a >= 1), torch.ones_like(a), out)
        both = (a < 1) & (b < 1)
        out = torch.where(both & (a < b), torch.zeros_like(a), out)
        out = torch.where(both & (a > b), torch.ones_like(a), out)
        return out

    def to_distribution(self) -> dist.Beta:
        """``pyro.distributions.Beta(alpha, beta)`` (batch shape ``[M]``)."""
        return dist.Beta(self.alpha, self.beta)


# ------------------------------------------------------------------------------ metric
def kl_bernoulli(p_true, p_est, eps: float | None = 1e-6, reduction: str = "sum"
                 ) -> torch.Tensor:
    """``sum_j KL(Bern(p_j) || Bern(q_j))`` (Figs. 3 left, 4 middle), ``p = p_true``, ``q = p_est``.

    ``KL_j = p log(p / q) + (1 - p) log((1 - p) / (1 - q))`` with ``0 log 0 = 0``, so
    ``p_j in {0, 1}`` is fine.  With ``eps`` (default ``1e-6``) ``q`` is clipped to ``[eps, 1 -
    eps]`` so the metric stays finite (it then reads about ``eps`` instead of 0 for
    ``p = q = 1``); ``eps=None`` (or 0) gives the exact value, ``+inf`` where ``q_j = 0`` with
    ``p_j > 0`` or ``q_j = 1`` with ``p_j < 1``.

    ``reduction``: ``"sum"`` (a scalar) or ``"none"`` (``[M]``).
    """
    p = _check_probabilities(p_true, "p_true")
    q = _check_probabilities(p_est, "p_est", p.shape[0])
    if eps:
        e = float(eps)
        if not (0.0 < e < 0.5):
            raise MDPValidationError("eps", "must lie in (0, 0.5)", value=eps)
        q = q.clamp(e, 1.0 - e)
    kl = (torch.xlogy(p, p) - torch.xlogy(p, q)
          + torch.xlogy(1 - p, 1 - p) - torch.xlogy(1 - p, 1 - q))
    if reduction == "none":
        return kl
    if reduction != "sum":
        raise MDPValidationError("reduction", "expected 'sum' or 'none'", value=reduction)
    return kl.sum()
