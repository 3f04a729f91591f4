"""Maximum (causal) entropy IRL: the noise-free building block of robust IRL.

Ziebart et al. (2008), causal form: among all policies, the one of maximum causal entropy
whose discounted feature expectations match the target ``phi_hat`` (the constraint of
Eq. 1 of the paper) is the soft-optimal policy for ``r = phi @ theta``, where ``theta``
maximizes the concave dual

    g(theta) = theta . phi_hat - log Z(theta) - (l2 / 2) |theta|^2,
    log Z(theta) = sum_s p0(s) V_0^soft(s; theta),

whose gradient is ``phi_hat - mu(theta) - l2 theta`` (``mu`` = feature expectations of the
soft policy, :func:`rimeo_ppl.feature_expectations`).  We minimize ``-g`` with
``torch.optim.LBFGS`` (strong Wolfe line search), supplying the analytic gradient.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .data import Trajectory, validate_trajectories
from .mdp import MDPValidationError, TabularMDP
from .planning import feature_expectations, soft_bellman, trajectory_feature_scale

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
    validate_trajectories(mdp, trajectories)
    counts = torch.stack([t.feature_counts(mdp) for t in trajectories])
    scale = trajectory_feature_scale(mdp, [len(t) for t in trajectories])
    return (counts * scale[:, None]).mean(0)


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
