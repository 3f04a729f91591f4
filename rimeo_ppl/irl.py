"""Maximum (causal) entropy IRL: the noise-free building block of robust IRL.

Ziebart et al. (2008), causal form: among all policies, the one of maximum causal entropy
whose discounted feature expectations match the target ``phi_hat`` (the constraint of
Eq. 1 of the paper) is the soft-optimal policy for ``r = phi @ theta``, where ``theta``
maximizes the concave dual

    g(theta) = theta . phi_hat - log Z(theta) - (l2 / 2) |theta|^2,
    log Z(theta) = sum_s p0(s) V_0^soft(s; theta),

whose gradient is ``phi_hat - mu(theta) - l2 theta`` (``mu`` = feature expectations of the
soft policy, :func:`rimeo_ppl.feature_expectations`).  We minimize ``-g`` with
``torch.optim.LBFGS`` (strong Wolfe line search), supplying the analytic gradient; if it
stalls above ``tol`` (its line search compares objective values, whose rounding noise hides
the decrease near the optimum), a few Newton steps that use gradients only finish the job.

Which targets have a solution (docs/DESIGN.md, "MaxEnt IRL targets"): with ``l2 = 0`` the
dual has a finite maximizer only for targets in the relative interior of the set of
attainable feature expectations.  Noise-free demonstrations of a deterministic expert, a
feature never visited, or finitely many demonstrations whose start states do not follow
``p0`` put the target on (or just outside) its boundary, where ``theta`` runs off to
infinity (often it still converges, to a near-deterministic policy).  The default
(``l2=None``) therefore matches exactly and, only where that fails, uses the smallest
ridge that converges (a ridge always has a unique finite maximizer: it solves the MaxEnt
problem with the constraint relaxed to a quadratic penalty on the mismatch), and refuses
targets far from anything attainable
(:class:`~rimeo_ppl.errors.UnattainableTargetError`), measured exactly by a linear
program over occupancy measures (:func:`attainable_distance`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from .data import Trajectory, observed_batch, trajectory_list
from .errors import (
    ConvergenceError,
    ConvergenceWarning,
    DemonstrationHorizonWarning,
    RegularizedFitWarning,
    UnattainableTargetError,
)
from .mdp import (
    MDPValidationError,
    TabularMDP,
    _positive_int,
    _real_scalar,
    as_tensor,
    mdp_type_error,
)
from .planning import _feature_expectations, discounted_feature_counts, soft_bellman

__all__ = [
    "DEFAULT_L2",
    "RIDGE_LADDER",
    "AttainableDistance",
    "MLIRLFit",
    "MaxEntIRLResult",
    "attainable_distance",
    "empirical_feature_expectations",
    "maxent_irl",
    "mlirl_fit",
    "mlirl_log_likelihood",
]

#: The default (``l2=None``) matches exactly (``l2 = 0``) and, only if that does not
#: converge, tries these ridges, smallest first, each times ``(max |phi|)^2`` (the
#: features' units), keeping the first that converges (a RegularizedFitWarning names it).
RIDGE_LADDER = tuple(10.0 ** k for k in range(-8, 1))
#: A ridge of about this size (relative, as above) always converges, also on the
#: boundary of the attainable set (``|theta|`` stays near ``log(1 / l2)``).
DEFAULT_L2 = 1e-3
#: With ``l2=None`` a target farther than ``UNATTAINABLE_RTOL * scale`` (sup norm) from
#: every attainable feature expectation is refused; ``scale = max(max |phi_hat|,
#: mass * max |phi|)`` with ``mass`` the total occupancy (``H`` or ``1 / (1 - gamma)``).
#: Finitely many demonstrations are often a little outside the attainable set (their
#: start states do not follow ``p0`` exactly: a few percent of the scale, up to ~20% for
#: two demonstrations from a start state of probability 1/2); those get the ridge's
#: closest compromise.  A target of the wrong scale (a multiple of an attainable target,
#: counts where occupancies are expected) is farther out and is refused.
UNATTAINABLE_RTOL = 0.25
#: With ``l2=0`` (exact matching) any target farther than this (relative, as above) is
#: refused: exact matching is impossible there.  The linear program's own tolerance.
EXACT_ATTAINABLE_RTOL = 1e-6
#: A demonstration set covering less than this share of the discounted mass of an
#: infinite-horizon MDP (``1 - gamma^L``) gets a DemonstrationHorizonWarning.
DEMONSTRATION_COVERAGE = 0.9
#: The linear program of :func:`attainable_distance` is skipped above this many variables.
MAX_LP_VARIABLES = 2_000_000


@dataclass(frozen=True)
class MaxEntIRLResult:
    """Result of :func:`maxent_irl`.

    Attributes:
        theta: the reward weights ``[K]``.
        policy: the soft-optimal policy for ``theta``.
        feature_expectations: ``mu(theta)`` ``[K]``.
        target: the target ``phi_hat`` ``[K]``.
        error: ``max_k |mu_k - phi_hat_k|`` (the feature-matching error).
        grad_norm: sup norm of the dual's gradient (includes the l2 term).
        objective: the minimized ``-g(theta)``.
        iterations: L-BFGS iterations plus Newton steps; ``function_evals``: soft-Bellman
            solves (both capped by ``max_iter``).
        converged: ``grad_norm <= 10 * tol`` (else a ConvergenceWarning was issued).
        l2: the ridge actually used.
        attainable_distance: the sup-norm distance from the target to the attainable set
            when it was computed (the fit missed the target by more than the tolerance),
            else ``None``.
    """

    theta: torch.Tensor
    policy: torch.Tensor
    feature_expectations: torch.Tensor
    target: torch.Tensor
    error: float
    grad_norm: float
    objective: float
    iterations: int
    function_evals: int
    converged: bool
    l2: float = 0.0
    attainable_distance: float | None = None


def empirical_feature_expectations(mdp: TabularMDP,
                                   trajectories: Sequence[Trajectory]) -> torch.Tensor:
    """``phi_hat = (1/N) sum_xi f(xi)`` on the model's scale (Section 3).

    For the infinite horizon each trajectory's discounted count is rescaled by
    :func:`rimeo_ppl.planning.trajectory_feature_scale`, so that short demonstrations are
    comparable with the infinite-horizon expectations.
    """
    if not isinstance(mdp, TabularMDP):
        raise mdp_type_error(mdp)
    batch = observed_batch(mdp, trajectory_list(trajectories))
    return discounted_feature_counts(mdp, batch.pairs, batch.mask).mean(0)


# ---------------------------------------------------------------------- attainability
@dataclass(frozen=True)
class AttainableDistance:
    """The attainable feature expectation nearest a target (sup norm), from an LP.

    Attributes:
        distance: ``min over policies of max_k |mu_k - target_k|``.
        nearest: that ``mu`` ``[K]``.
    """

    distance: float
    nearest: torch.Tensor


def attainable_distance(mdp: TabularMDP, target) -> AttainableDistance | None:
    """The sup-norm distance from ``target`` ``[K]`` to the set of feature expectations
    that some policy of ``mdp`` attains (on the scale of :func:`feature_expectations`).

    A linear program over occupancy measures (non-negative ``rho`` satisfying the flow
    equations from ``mdp.initial``; time-indexed for a finite horizon), solved by HiGHS to
    about 1e-7.  Returns ``None`` if the program has more than ``MAX_LP_VARIABLES``
    variables or the solver fails.
    """
    import scipy.sparse as sp
    from scipy.optimize import linprog

    if not isinstance(mdp, TabularMDP):
        raise mdp_type_error(mdp)
    tgt = _target_vector(mdp, target)
    S, P = mdp.num_states, mdp.num_pairs
    ps, pa = mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]
    H = mdp.horizon or 1
    n = H * P
    if n > MAX_LP_VARIABLES:
        return None
    rows = (ps * mdp.num_actions + pa).numpy()
    if mdp.is_sparse:
        flat = mdp._T_flat.coalesce()
        idx, vals = flat.indices().numpy(), flat.values().numpy()
        T_flat = sp.csr_matrix((vals, (idx[0], idx[1])), shape=(S * mdp.num_actions, S))
    else:
        T_flat = sp.csr_matrix(mdp._T_flat.numpy())
    Tp = T_flat[rows]  # [P, S]
    E = sp.csr_matrix((np.ones(P), (ps.numpy(), np.arange(P))), shape=(S, P))
    phi = mdp.reward_features[ps, pa].numpy()  # [P, K]
    g = mdp.discount
    if mdp.horizon is None:
        A_eq = (E - g * Tp.T).tocsr()
        b_eq = mdp.initial.numpy()
        F = phi
    else:
        sub = sp.eye(H, k=-1, format="csr")
        A_eq = (sp.kron(sp.eye(H), E) - sp.kron(sub, Tp.T)).tocsr()
        b_eq = np.concatenate([mdp.initial.numpy(), np.zeros((H - 1) * S)])
        F = np.concatenate([(g ** t) * phi for t in range(H)])
    K = F.shape[1]
    t_col = sp.csr_matrix(-np.ones((K, 1)))
    Ft = sp.csr_matrix(F.T)
    A_ub = sp.vstack([sp.hstack([Ft, t_col]), sp.hstack([-Ft, t_col])]).tocsr()
    b_ub = np.concatenate([tgt.numpy(), -tgt.numpy()])
    A_eq = sp.hstack([A_eq, sp.csr_matrix((A_eq.shape[0], 1))]).tocsr()
    c = np.zeros(n + 1)
    c[-1] = 1.0
    try:
        res = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq,
                      bounds=(0, None), method="highs")
    except Exception:  # pragma: no cover - solver failure
        return None
    if res.status != 0 or res.x is None:
        return None
    rho = res.x[:n]
    nearest = torch.as_tensor(F.T @ rho, dtype=mdp.dtype)
    return AttainableDistance(float((nearest - tgt).abs().max()), nearest)


def _target_vector(mdp: TabularMDP, target) -> torch.Tensor:
    t = as_tensor(target, "target_features", mdp.dtype)
    if t.is_sparse:
        t = t.to_dense()
    t = t.detach()
    if t.shape != (mdp.num_reward_features,):
        raise MDPValidationError("target_features", f"expected shape "
                                 f"[{mdp.num_reward_features}]", value=tuple(t.shape))
    if not torch.isfinite(t).all():
        raise MDPValidationError("target_features", "must be finite")
    return t


def _occupancy_mass(mdp: TabularMDP) -> float:
    g = mdp.discount
    if mdp.horizon is None:
        return 1.0 / (1.0 - g)
    return float(mdp.horizon) if g == 1.0 else (1.0 - g ** mdp.horizon) / (1.0 - g)


def _feature_box(mdp: TabularMDP) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature bounds every attainable expectation satisfies: mass * [min, max] of
    ``phi_k`` over the valid pairs."""
    phi = mdp.reward_features[mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]]
    m = _occupancy_mass(mdp)
    return m * phi.min(0).values, m * phi.max(0).values


# ---------------------------------------------------------------------- the solve
class _SolveFailed(Exception):
    """A soft-Bellman solve inside the optimizer failed (overflow, no convergence)."""

    def __init__(self, theta: torch.Tensor, cause: Exception):
        super().__init__(str(cause))
        self.theta, self.cause = theta, cause


def maxent_irl(
    mdp: TabularMDP,
    target_features,
    init=None,
    *,
    l2: float | None = None,
    tol: float = 1e-8,
    max_iter: int = 500,
    history_size: int = 20,
) -> MaxEntIRLResult:
    """Find ``theta`` whose soft policy's feature expectations match ``target_features``.

    Args:
        mdp: the MDP (its ``reward_features`` define ``phi``).
        target_features: ``phi_hat`` ``[K]`` on the scale of
            :func:`rimeo_ppl.feature_expectations`, or a list of ground-truth
            :class:`~rimeo_ppl.Trajectory` (converted by
            :func:`empirical_feature_expectations`).
        init: warm start for ``theta`` (default zeros).
        l2: the ridge.  ``None`` (default): exact matching; only if that does not
            converge (a target on or just outside the boundary of the attainable set),
            the smallest ridge of ``RIDGE_LADDER * (max |phi|)^2`` that converges, with a
            RegularizedFitWarning naming it; targets farther than ``UNATTAINABLE_RTOL``
            from the attainable set are refused (module docs).  ``0``: exact matching
            only; a target off the attainable set is refused, one on its boundary may end
            with ``converged=False`` and a warning.
            A positive number: that ridge, for any target (the relaxed problem; the
            learners' ``irl_l2``).
        tol: convergence threshold on the sup norm of the dual's gradient.
        max_iter: cap on each solve (the default's ridges are solves of their own):
            L-BFGS iterations plus Newton steps, with at
            most ``2 * max_iter`` soft-Bellman solves in the line searches and ``2K + 1``
            per Newton step.

    Warns:
        ConvergenceWarning: whenever the result has ``converged=False``.
        RegularizedFitWarning: the default fell back from exact matching to a ridge.
        DemonstrationHorizonWarning: trajectories given on an infinite-horizon MDP cover
            less than ``DEMONSTRATION_COVERAGE`` of its discounted mass (fit in
            ``mdp.with_horizon(L)`` to match them as finite-horizon demonstrations).

    Raises:
        MDPValidationError / DataValidationError: bad arguments.
        UnattainableTargetError: (``l2`` None or 0) no policy attains the target.
        ConvergenceError: a soft-Bellman solve failed inside the optimizer (with a
            positive ``l2`` and an attainable target this does not happen in practice).
    """
    p = _setup(mdp, target_features, init, l2, tol, max_iter, history_size)
    if p.hint:
        warnings.warn(DemonstrationHorizonWarning(p.hint), stacklevel=2)
    if p.strict or p.exact:
        _check_feature_box(p)
    stage = _fit(mdp, p.target, p.theta0, p.l2, p.tol, p.max_iter, p.history_size)
    distance, ridge_note = None, ""
    if p.strict and not stage.converged:  # exact matching failed: the continuation
        distance = _check_attainable(mdp, p.target, p.attain_tol, p.hint, True, stage.failure)
        stage, ridge_note = _ridge_continuation(p, stage, distance)
    failure, run = stage.failure, stage.run
    if distance is None and (failure is not None or (p.exact and not stage.converged)):
        distance = _check_attainable(mdp, p.target, p.attain_tol, p.hint, p.strict, failure)
    if failure is not None:
        raise ConvergenceError(
            f"maxent_irl: a soft-Bellman solve failed at |theta| = "
            f"{float(failure.theta.abs().max()):.3g} ({failure.cause}); "
            + ("the target is attainable (distance "
               f"{distance:.3g}): " if distance is not None else "")
            + "try a larger l2") from failure.cause
    if ridge_note:
        warnings.warn(RegularizedFitWarning(ridge_note), stacklevel=2)
    if not stage.converged:
        warnings.warn(ConvergenceWarning(_not_converged(p, stage, distance)), stacklevel=2)
    theta, sol = stage.theta, stage.sol
    objective = float(sol.log_partition - theta @ p.target
                      + 0.5 * stage.l2 * (theta @ theta))
    return MaxEntIRLResult(
        theta=theta, policy=sol.policy, feature_expectations=stage.mu, target=p.target,
        error=stage.error, grad_norm=stage.gnorm, objective=objective,
        iterations=run.iterations, function_evals=run.evals, converged=stage.converged,
        l2=stage.l2, attainable_distance=distance)


@dataclass(frozen=True)
class _Problem:
    """The checked arguments of :func:`maxent_irl` and what follows from them."""

    mdp: TabularMDP
    target: torch.Tensor
    theta0: torch.Tensor
    l2: float
    tol: float
    max_iter: int
    history_size: int
    strict: bool  # l2=None: exact, then the ridge ladder
    exact: bool  # l2=0: exact only
    feature_scale: float
    scale: float
    attain_tol: float
    hint: str


def _setup(mdp, target_features, init, l2, tol, max_iter, history_size) -> _Problem:
    """Validate the arguments of :func:`maxent_irl` (raises for bad ones)."""
    if not isinstance(mdp, TabularMDP):
        raise mdp_type_error(mdp)
    trajectories = None
    if isinstance(target_features, Trajectory) or (
            isinstance(target_features, (list, tuple)) and target_features
            and any(isinstance(t, Trajectory) for t in target_features)):
        trajectories = trajectory_list(target_features)
        target = empirical_feature_expectations(mdp, trajectories)
    else:
        target = _target_vector(mdp, target_features)
    K = mdp.num_reward_features
    if init is None:
        theta0 = torch.zeros(K, dtype=mdp.dtype)
    else:
        theta0 = mdp.check_theta(init).detach().clone()
        if theta0.dim() != 1:
            raise MDPValidationError("init", f"expected shape [{K}]", value=tuple(theta0.shape))
    tol = _real_scalar(tol, "tol")
    if not (tol > 0 and math.isfinite(tol)):
        raise MDPValidationError("tol", "must be a positive finite number", value=tol)
    max_iter = _positive_int(max_iter, "max_iter")
    history_size = _positive_int(history_size, "history_size")
    strict = l2 is None
    l2v = 0.0 if strict else _real_scalar(l2, "l2")  # exact first; the ladder if that fails
    if not (l2v >= 0 and math.isfinite(l2v)):
        raise MDPValidationError("l2", "must be a non-negative finite number", value=l2)
    feature_scale = float(mdp.reward_features.abs().max())
    scale = max(float(target.abs().max()), _occupancy_mass(mdp) * feature_scale, 1e-300)
    attain_tol = (UNATTAINABLE_RTOL if strict else EXACT_ATTAINABLE_RTOL) * scale
    return _Problem(mdp, target, theta0, l2v, tol, max_iter, history_size, strict,
                    l2v == 0.0 and not strict, feature_scale, scale, attain_tol,
                    _horizon_hint(mdp, trajectories))


def _check_feature_box(p: _Problem) -> None:
    """The cheap necessary test of attainability: the per-feature bounds of ``mu``."""
    lo, hi = _feature_box(p.mdp)
    out = torch.maximum(lo - p.target, p.target - hi)
    if float(out.max()) > p.attain_tol:
        k = int(out.argmax())
        raise UnattainableTargetError(
            "target_features", f"no policy attains it: feature {k} "
            f"({p.mdp.reward_feature_names[k]}) = {float(p.target[k]):.6g} lies outside "
            f"[{float(lo[k]):.6g}, {float(hi[k]):.6g}], the range any policy can reach"
            + _advice(p.hint, p.strict), k, float(p.target[k]), distance=float(out.max()))


def _ridge_continuation(p: _Problem, exact_stage: _Stage, distance: float | None
                        ) -> tuple[_Stage, str]:
    """After exact matching failed: the smallest ridge of the ladder that converges (the
    exact fit's best point if every ridge fails) and the warning text naming it."""
    for r in _ridge_ladder(p.feature_scale):
        stage = _fit(p.mdp, p.target, p.theta0, r, p.tol, p.max_iter, p.history_size)
        if stage.converged:
            break
    if stage.failure is not None and exact_stage.failure is None:
        stage = exact_stage  # every ridge failed: the exact fit's best point
    if not stage.converged:
        return stage, ""
    where = ("on the boundary of the attainable set" if distance is None
             or distance <= EXACT_ATTAINABLE_RTOL * p.scale else
             f"outside the attainable set, at sup-distance {distance:.3g}")
    return stage, (
        f"maxent_irl: exact matching (l2=0) did not converge (the target is "
        f"{where}); fitted with the smallest ridge that converged, "
        f"l2 = {stage.l2:.3g} (feature-matching error {stage.error:.3g}); pass l2= to "
        "choose the ridge yourself")


def _not_converged(p: _Problem, stage: _Stage, distance: float | None) -> str:
    """The ConvergenceWarning text for a fit that stopped above ``10 * tol``."""
    run = stage.run
    if run.iterations >= p.max_iter or run.evals >= 2 * p.max_iter:
        why = f"the budget is spent: raise max_iter (now {p.max_iter})"
    elif p.exact and distance is not None:
        why = ("the target is on the boundary of the attainable set (distance "
               f"{distance:.3g}), where the unregularized dual has no maximizer: pass "
               "l2 > 0 or leave the default l2=None")
    else:
        why = "the optimizer stalled: loosen tol or pass a larger l2"
    return (f"maxent_irl did not converge: gradient {stage.gnorm:.3g} > 10 * tol = "
            f"{10 * p.tol:.3g} after {run.iterations} iterations ({run.evals} solves), "
            f"feature-matching error {stage.error:.3g}; {why}")


def _ridge_ladder(feature_scale: float) -> list[float]:
    """The ridges the default tries after exact matching failed, smallest first:
    ``RIDGE_LADDER * (max |phi|)^2``."""
    unit = max(feature_scale, 1e-300) ** 2
    return [r * unit for r in RIDGE_LADDER]


@dataclass
class _Stage:
    """One solve of the ridge dual at ``l2``."""

    run: _Solve
    failure: _SolveFailed | None
    l2: float
    theta: torch.Tensor
    sol: object
    mu: torch.Tensor
    grad: torch.Tensor
    error: float
    gnorm: float
    converged: bool


def _fit(mdp, target, theta0, l2v, tol, max_iter, history_size) -> _Stage:
    run = _Solve(mdp, target, l2v, tol, max_iter, history_size)
    failure = None
    try:
        run.lbfgs(theta0)
        run.polish()
    except _SolveFailed as exc:
        failure = exc
    theta, sol, mu, grad = run.best() if failure is not None else run.result()
    gnorm = float(grad.abs().max())
    return _Stage(run, failure, l2v, theta, sol, mu, grad, float((mu - target).abs().max()),
                  gnorm, failure is None and gnorm <= 10 * tol)


def _check_attainable(mdp, target, attain_tol, hint, strict, failure) -> float | None:
    """The LP distance of ``target`` to the attainable set (``None`` if not computed);
    :class:`UnattainableTargetError` above ``attain_tol``."""
    lp = attainable_distance(mdp, target)
    if lp is not None and lp.distance > attain_tol:
        k = int((lp.nearest - target).abs().argmax())
        raise UnattainableTargetError(
            "target_features", f"no policy attains it: the nearest attainable feature "
            f"expectations are at sup-distance {lp.distance:.6g} (feature {k} "
            f"({mdp.reward_feature_names[k]}): target {float(target[k]):.6g}, "
            f"nearest {float(lp.nearest[k]):.6g})" + _advice(hint, strict),
            distance=lp.distance, nearest=lp.nearest) from (
                failure.cause if failure is not None else None)
    return None if lp is None else lp.distance


def _horizon_hint(mdp: TabularMDP, trajectories) -> str:
    """A warning text when short demonstrations are matched to infinite-horizon
    occupancies (``""`` otherwise)."""
    if trajectories is None or mdp.horizon is not None:
        return ""
    L = max(len(t) for t in trajectories)
    covered = 1.0 - mdp.discount ** L
    if covered >= DEMONSTRATION_COVERAGE:
        return ""
    return (f"demonstrations of at most {L} steps on an infinite-horizon MDP (discount "
            f"{mdp.discount}) cover {100 * covered:.0f}% of its discounted mass; their counts "
            "are extrapolated to the infinite horizon (trajectory_feature_scale), which no "
            f"policy may match. To fit them as {L}-step demonstrations, pass "
            f"mdp.with_horizon({L}) instead")


def _advice(hint: str, strict: bool) -> str:
    text = "; " + hint if hint else ""
    if strict:
        text += ("; to fit the closest compromise anyway, pass an explicit ridge "
                 "(e.g. l2=0.05)")
    else:
        text += "; exact matching (l2=0) is impossible: pass l2 > 0 or leave l2=None"
    return text


class _Solve:
    """L-BFGS then Newton polish on the ridge dual, with one budget.  ``current`` is the
    point the optimizer stands at (the result); ``best`` the evaluated point with the
    lowest gradient norm (the fallback when a solve fails midway)."""

    def __init__(self, mdp, target, l2, tol, max_iter, history_size):
        self.mdp, self.target, self.l2, self.tol = mdp, target, l2, tol
        self.max_iter, self.history_size = max_iter, history_size
        self.iterations = 0
        self.evals = 0
        self.policy = None  # warm start of the infinite-horizon iteration
        self._best = None  # (gnorm, theta, sol, mu, grad)
        self._recent: list = []  # the last few evaluations, to find the final point
        self.current = None  # (theta, sol, mu, grad)

    def evaluate(self, theta: torch.Tensor):
        try:
            sol = soft_bellman(self.mdp, theta, init_policy=self.policy)
            mu = _feature_expectations(self.mdp, sol.policy)
        except (MDPValidationError, ConvergenceError) as exc:
            raise _SolveFailed(theta, exc) from exc
        self.evals += 1
        self.policy = sol.policy
        grad = mu - self.target + self.l2 * theta
        gnorm = float(grad.abs().max())
        entry = (gnorm, theta.clone(), sol, mu, grad)
        self._recent = self._recent[-7:] + [entry]
        if self._best is None or gnorm < self._best[0]:
            self._best = entry
        return sol, mu, grad

    def best(self):
        if self._best is None:  # pragma: no cover - evaluate always runs once
            raise ConvergenceError("maxent_irl: no evaluation")
        _, theta, sol, mu, grad = self._best
        return theta, sol, mu, grad

    def result(self):
        return self.current if self.current is not None else self.best()

    def lbfgs(self, theta0: torch.Tensor) -> None:
        param = torch.nn.Parameter(theta0.clone())
        opt = torch.optim.LBFGS([param], lr=1.0, max_iter=self.max_iter,
                                max_eval=2 * self.max_iter, tolerance_grad=self.tol,
                                tolerance_change=0.0, history_size=self.history_size,
                                line_search_fn="strong_wolfe")
        target, l2 = self.target, self.l2

        def closure():
            th = param.detach().clone()
            sol, mu, grad = self.evaluate(th)
            loss = sol.log_partition - th @ target + 0.5 * l2 * (th @ th)
            if not torch.isfinite(loss):
                raise _SolveFailed(th, MDPValidationError("theta", "objective overflow"))
            param.grad = grad.detach().clone()
            return loss

        try:
            opt.step(closure)
        finally:
            self.iterations = int(opt.state[opt._params[0]].get("n_iter", 0))
        theta = param.detach().clone()
        for _, th, sol, mu, grad in reversed(self._recent):
            if torch.equal(th, theta):
                self.current = (th, sol, mu, grad)
                return
        sol, mu, grad = self.evaluate(theta)  # the line search ended between evaluations
        self.current = (theta, sol, mu, grad)

    def polish(self, max_steps: int = 5) -> None:
        """Newton steps on ``grad(theta) = mu(theta) - phi_hat + l2 theta = 0``.

        The Jacobian (the Hessian of the dual) is taken by central differences of the
        gradient, which, unlike the objective, stays accurate near the optimum; least
        squares handles linearly dependent features.  A step is kept only if it lowers the
        sup norm of the gradient.  Runs only within the budget of ``max_iter``.
        """
        theta, sol, mu, grad = self.current
        K = theta.shape[0]
        for _ in range(max_steps):
            gnorm = float(grad.abs().max())
            if gnorm <= self.tol or self.iterations >= self.max_iter:
                return
            self.iterations += 1
            h = 1e-5 * (1.0 + float(theta.abs().max()))
            J = torch.empty(K, K, dtype=theta.dtype)
            for k in range(K):
                e = torch.zeros_like(theta)
                e[k] = h
                J[:, k] = (self.evaluate(theta + e)[2] - self.evaluate(theta - e)[2]) / (2 * h)
            J = 0.5 * (J + J.T)
            step = torch.linalg.lstsq(J, grad.unsqueeze(-1), rcond=1e-10).solution.squeeze(-1)
            if not torch.isfinite(step).all():
                return
            new = theta - step
            s_new, m_new, g_new = self.evaluate(new)
            if float(g_new.abs().max()) >= gnorm:
                return
            theta, sol, mu, grad = new, s_new, m_new, g_new
            self.current = (theta, sol, mu, grad)


# ---------------------------------------------------------------------- MLIRL
def mlirl_log_likelihood(mdp: TabularMDP, theta: torch.Tensor,
                         counts: torch.Tensor) -> torch.Tensor:
    """``sum_{t,s,a} C[t, s, a] log pi_t(a | s; theta)`` (MLIRL's objective).

    ``pi`` is the soft-optimal (Boltzmann, temperature 1) policy of ``phi @ theta`` in
    ``mdp``; ``counts`` is ``[H, S, A]`` for a finite horizon ``H`` or ``[1, S, A]`` for a
    stationary policy.  Differentiable in ``theta`` (dense MDPs for the infinite horizon).
    """
    lp = soft_bellman(mdp, theta).log_policy
    lp = lp.unsqueeze(0) if lp.dim() == 2 else lp
    counts = as_tensor(counts, "counts", mdp.dtype)
    if tuple(counts.shape) != tuple(lp.shape[-3:]) or lp.dim() != 3:
        raise MDPValidationError("counts", f"expected [{lp.shape[0]}, {mdp.num_states}, "
                                 f"{mdp.num_actions}] (theta [K] only)",
                                 value=tuple(counts.shape))
    if not torch.isfinite(counts).all() or (counts < 0).any():
        raise MDPValidationError("counts", "must be finite and non-negative")
    pos = counts > 0
    return (torch.where(pos, lp, torch.zeros_like(lp)) * counts).sum()


class MLIRLFit(NamedTuple):
    """Result of :func:`mlirl_fit`: ``theta``, the objective there, its gradient's sup
    norm, the L-BFGS iterations and whether that norm is within ``10 tol``."""

    theta: torch.Tensor
    objective: float
    grad_norm: float
    iterations: int
    converged: bool


def mlirl_fit(mdp: TabularMDP, counts: torch.Tensor, *, init: torch.Tensor, l2: float,
              tol: float, max_iter: int) -> MLIRLFit:
    """``argmax_theta sum_{t,s,a} C[t, s, a] log pi_t(a | s; theta) - (l2 / 2) |theta|^2``
    (:func:`mlirl_log_likelihood`; ``counts`` per trajectory, observed or expected) by
    L-BFGS with a strong Wolfe line search, warm-started from ``init``."""
    param = init.detach().clone().requires_grad_(True)
    opt = torch.optim.LBFGS([param], lr=1.0, max_iter=max_iter, max_eval=2 * max_iter,
                            tolerance_grad=tol, tolerance_change=0.0, history_size=20,
                            line_search_fn="strong_wolfe")

    def objective(theta):
        return mlirl_log_likelihood(mdp, theta, counts) - 0.5 * l2 * (theta @ theta)

    def closure():
        opt.zero_grad()
        loss = -objective(param)
        loss.backward()
        return loss

    opt.step(closure)
    theta = param.detach().clone()
    th = theta.clone().requires_grad_(True)
    obj = objective(th)
    (grad,) = torch.autograd.grad(obj, th)
    g = float(grad.abs().max())
    return MLIRLFit(theta, float(obj.detach()), g,
                    int(opt.state[opt._params[0]].get("n_iter", 0)), g <= 10 * tol)
