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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .data import Trajectory, observed_batch
from .mdp import MDPValidationError, TabularMDP
from .planning import discounted_feature_counts, feature_expectations, soft_bellman

__all__ = ["MaxEntIRLResult", "empirical_feature_expectations", "maxent_irl"]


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
        iterations: L-BFGS iterations; ``function_evals``: soft-Bellman solves.
        converged: ``grad_norm <= 10 * tol`` (L-BFGS may also stop on a stalled
            objective; then this says whether the gradient test is met).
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


def empirical_feature_expectations(mdp: TabularMDP,
                                   trajectories: Sequence[Trajectory]) -> torch.Tensor:
    """``phi_hat = (1/N) sum_xi f(xi)`` on the model's scale (Section 3).

    For the infinite horizon each trajectory's discounted count is rescaled by
    :func:`rimeo_ppl.planning.trajectory_feature_scale`, so that short demonstrations are
    comparable with the infinite-horizon expectations.
    """
    batch = observed_batch(mdp, trajectories)
    return discounted_feature_counts(mdp, batch.pairs, batch.mask).mean(0)


def maxent_irl(
    mdp: TabularMDP,
    target_features,
    init=None,
    *,
    l2: float = 0.0,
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
        l2: optional ridge term; use a small value when ``phi_hat`` lies on the boundary
            of the feasible set (e.g. a feature never seen), where the unregularized dual
            has no finite maximizer.
        tol: convergence threshold on the sup norm of the dual's gradient.
        max_iter: L-BFGS iteration cap.
    """
    if isinstance(target_features, (list, tuple)) and target_features and isinstance(
            target_features[0], Trajectory):
        target = empirical_feature_expectations(mdp, target_features)
    else:
        target = torch.as_tensor(target_features, dtype=mdp.dtype)
        if target.shape != (mdp.num_reward_features,):
            raise MDPValidationError("target_features",
                                     f"expected shape [{mdp.num_reward_features}]",
                                     value=tuple(target.shape))
        if not torch.isfinite(target).all():
            raise MDPValidationError("target_features", "must be finite")
    theta0 = (torch.zeros(mdp.num_reward_features, dtype=mdp.dtype) if init is None
              else mdp.check_theta(init).detach().clone())
    if theta0.dim() != 1:
        raise MDPValidationError("init", f"expected shape [{mdp.num_reward_features}]",
                                 value=tuple(theta0.shape))
    param = torch.nn.Parameter(theta0)
    opt = torch.optim.LBFGS([param], lr=1.0, max_iter=max_iter, max_eval=max_iter * 2,
                            tolerance_grad=tol, tolerance_change=0.0,
                            history_size=history_size, line_search_fn="strong_wolfe")
    cache: dict = {"policy": None, "evals": 0}

    def closure():
        th = param.detach()
        sol = soft_bellman(mdp, th, init_policy=cache["policy"])
        mu = feature_expectations(mdp, sol.policy)
        cache.update(policy=sol.policy, evals=cache["evals"] + 1)
        loss = sol.log_partition - th @ target + 0.5 * l2 * (th @ th)
        param.grad = (mu - target + l2 * th).detach()
        return loss

    opt.step(closure)
    theta = param.detach().clone()
    sol = soft_bellman(mdp, theta, init_policy=cache["policy"])
    mu = feature_expectations(mdp, sol.policy)
    grad = mu - target + l2 * theta
    if float(grad.abs().max()) > tol:
        # L-BFGS's line search compares objective values, whose rounding noise (~1e-13
        # relative) hides the decrease once the gradient is ~1e-7: it stalls there.
        # Polish with Newton steps that use gradients only.
        theta, sol, mu, grad = _newton_polish(mdp, target, l2, tol, theta, sol, mu, grad,
                                              cache)
    objective = float(sol.log_partition - theta @ target + 0.5 * l2 * (theta @ theta))
    state = opt.state[opt._params[0]]
    gnorm = float(grad.abs().max())
    return MaxEntIRLResult(
        theta=theta,
        policy=sol.policy,
        feature_expectations=mu,
        target=target,
        error=float((mu - target).abs().max()),
        grad_norm=gnorm,
        objective=objective,
        iterations=int(state.get("n_iter", 0)),
        function_evals=int(cache["evals"]),
        converged=gnorm <= 10 * tol,
    )


def _newton_polish(mdp, target, l2, tol, theta, sol, mu, grad, cache, max_steps: int = 5):
    """Newton steps on ``grad(theta) = mu(theta) - phi_hat + l2 theta = 0``.

    The Jacobian ``d grad / d theta`` (the Hessian of the dual) is taken by central
    differences of the gradient, which, unlike the objective, stays accurate near the
    optimum; least squares handles linearly dependent features.  A step is kept only if
    it lowers the sup norm of the gradient.
    """

    def evaluate(th):
        s = soft_bellman(mdp, th, init_policy=cache["policy"])
        m = feature_expectations(mdp, s.policy)
        cache.update(policy=s.policy, evals=cache["evals"] + 1)
        return s, m, m - target + l2 * th

    K = theta.shape[0]
    for _ in range(max_steps):
        gnorm = float(grad.abs().max())
        if gnorm <= tol:
            break
        h = 1e-5 * (1.0 + float(theta.abs().max()))
        J = torch.empty(K, K, dtype=theta.dtype)
        for k in range(K):
            e = torch.zeros_like(theta)
            e[k] = h
            J[:, k] = (evaluate(theta + e)[2] - evaluate(theta - e)[2]) / (2 * h)
        J = 0.5 * (J + J.T)
        step = torch.linalg.lstsq(J, grad.unsqueeze(-1), rcond=1e-10).solution.squeeze(-1)
        new = theta - step
        s_new, m_new, g_new = evaluate(new)
        if not torch.isfinite(g_new).all() or float(g_new.abs().max()) >= gnorm:
            break
        theta, sol, mu, grad = new, s_new, m_new, g_new
    return theta, sol, mu, grad
