"""Planning: soft-optimal (maximum causal entropy) and hard-optimal policies, occupancy.

Conventions (shared by every module):

* A trajectory is ``(s_0, a_0, ..., s_{H-1}, a_{H-1})``; its discounted feature count is
  ``f(xi) = sum_t gamma^t phi(s_t, a_t)`` (Section 3 of the paper); ``r = phi @ theta``.
* Finite horizon ``H``: policies are time-indexed, ``[H, S, A]``.  Infinite horizon
  (``mdp.horizon is None``): stationary, ``[S, A]``.  A leading batch dimension ``B``
  is allowed everywhere (``theta [B, K]`` gives policies ``[B, H, S, A]`` / ``[B, S, A]``).
* Disallowed actions get probability exactly 0 (their Q-values are ``-inf``).

Everything is log-space and float64, and stays finite for ``|r|`` up to at least 1e4.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .errors import ConvergenceError, ConvergenceWarning, MDPValidationError, UnsupportedError
from .mdp import TabularMDP
from .validate import (
    as_tensor,
    check_finite,
    check_mdp,
    check_policy_values,
    positive_int,
    positive_number,
    prob_tol,
)

__all__ = [
    "ConvergenceError",
    "ConvergenceWarning",
    "SoftSolution",
    "discounted_feature_counts",
    "feature_expectations",
    "occupancy",
    "optimal_policy",
    "policy_values",
    "soft_bellman",
    "soft_policy",
    "trajectory_feature_scale",
]

#: Relative tolerance of the infinite-horizon fixed points (sup norm of the Bellman residual
#: divided by ``1 + max |V|``).
INFINITE_HORIZON_TOL = 1e-12
#: A residual below this (relative) that stops decreasing is accepted as the round-off
#: floor of the policy-evaluation solves ...
ROUNDOFF_FLOOR_TOL = 1e-8
#: ... or below this times the condition bound ``(1 + gamma) / (1 - gamma)`` of
#: ``I - gamma P_pi``, whichever is larger: the solves lose that factor of precision, so
#: for ``gamma`` near 1 (0.9999: 2e-6) the floor is higher than 1e-8.
ROUNDOFF_PER_CONDITION = 1e-10
#: Iteration cap of soft / hard policy iteration; exceeding it raises ConvergenceError.
MAX_POLICY_ITERATIONS = 500
#: Soft policy iteration stops with ConvergenceError when its residual has not reached a
#: new minimum for this many iterations (a stall: no progress is coming).
STALL_ITERATIONS = 25


def roundoff_floor(discount: float) -> float:
    """The relative residual accepted as round-off once it stops halving (see above)."""
    if discount >= 1.0:
        return float("inf")
    return max(ROUNDOFF_FLOOR_TOL, ROUNDOFF_PER_CONDITION * (1 + discount) / (1 - discount))


@dataclass(frozen=True)
class SoftSolution:
    """The soft-optimal solution for one (or a batch of) reward vector(s).

    Attributes:
        policy: ``pi = exp(Q - V)``; ``[H, S, A]`` (finite) or ``[S, A]`` (infinite).
        log_policy: ``Q - V`` (``-inf`` on disallowed actions).
        q: soft Q-values, same shape as ``policy``.
        v: soft values ``V(s) = logsumexp_a Q(s, a)``; ``[H, S]`` or ``[S]``.
        log_partition: ``sum_s p0(s) V_0(s)``, the log-partition of the causal MaxEnt
            distribution (its gradient in theta is the feature expectation).
        iterations: policy-iteration steps used (0 for the finite horizon).
    """

    policy: torch.Tensor
    log_policy: torch.Tensor
    q: torch.Tensor
    v: torch.Tensor
    log_partition: torch.Tensor
    iterations: int


def _masked(q: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    return q.masked_fill(~allowed, float("-inf"))


def _policy_matrix_dense(mdp: TabularMDP, policy: torch.Tensor) -> torch.Tensor:
    """``P_pi[s, s'] = sum_a pi(a | s) T(s' | s, a)``, batched: ``[..., S, S]``."""
    T = mdp.dense_transitions()
    return torch.einsum("...sa,sap->...sp", policy, T)


def _policy_matrix_sparse(mdp: TabularMDP, policy: torch.Tensor):
    """Scipy CSR ``P_pi`` for one stationary policy ``[S, A]`` of a sparse MDP."""
    import scipy.sparse as sp

    A = mdp.num_actions
    idx = mdp._T_flat.indices()
    vals = mdp._T_flat.values() * policy.reshape(-1)[idx[0]]
    S = mdp.num_states
    return sp.csr_matrix((vals.detach().numpy(), ((idx[0] // A).numpy(), idx[1].numpy())),
                         shape=(S, S))


def _solve_flow(mdp: TabularMDP, policy: torch.Tensor, rhs: torch.Tensor,
                transpose: bool) -> torch.Tensor:
    """Solve ``(I - gamma P_pi) x = rhs`` (or the transposed system), batched.

    Dense MDPs use ``torch.linalg.solve`` (differentiable); sparse MDPs GMRES with
    iterative refinement to a residual of ``SPARSE_SOLVE_RTOL`` per batch element (not
    differentiable), falling back to a sparse LU factorization if GMRES stalls (a direct
    LU of a large, well-connected transition graph fills in and is very slow).
    """
    S = mdp.num_states
    gamma = mdp.discount
    if not mdp.is_sparse:
        P = _policy_matrix_dense(mdp, policy)
        if transpose:
            P = P.transpose(-1, -2)
        eye = torch.eye(S, dtype=policy.dtype)
        return torch.linalg.solve(eye - gamma * P, rhs.unsqueeze(-1)).squeeze(-1)
    import scipy.sparse as sp

    if policy.requires_grad or rhs.requires_grad:
        raise UnsupportedError("autograd through the infinite-horizon solve is only "
                               "available for dense MDPs")
    batch = policy.shape[:-2]
    pol = policy.reshape(-1, S, mdp.num_actions)
    b = rhs.reshape(-1, S).expand(pol.shape[0], S)
    out = np.empty((pol.shape[0], S))
    eye = sp.identity(S, format="csr")
    for i in range(pol.shape[0]):
        P = _policy_matrix_sparse(mdp, pol[i])
        M = (eye - gamma * (P.T if transpose else P)).tocsr()
        out[i] = _sparse_solve(M, b[i].numpy().astype(np.float64))
    return torch.from_numpy(out).reshape(*batch, S).to(policy.dtype)


#: Sparse solves stop when ``max |b - M x| <= SPARSE_SOLVE_RTOL * (max |b| + max |x|)``.
SPARSE_SOLVE_RTOL = 1e-14


def _sparse_solve(M, b: np.ndarray) -> np.ndarray:
    """Solve ``M x = b`` for ``M = I - gamma P`` (scipy CSR) to near machine precision."""
    import scipy.sparse.linalg as spla

    S = b.shape[0]
    nb = float(np.abs(b).max()) if S else 0.0
    if nb == 0.0:
        return np.zeros(S)
    restart = min(S, 50)
    x = np.zeros(S)
    for _ in range(4):  # GMRES, then iterative refinement on the true residual
        r = b - M @ x
        if np.abs(r).max() <= SPARSE_SOLVE_RTOL * (nb + np.abs(x).max()):
            return x
        try:
            d, _ = spla.gmres(M, r, rtol=1e-11, atol=0.0, restart=restart, maxiter=20)
        except TypeError:  # pragma: no cover - scipy < 1.12 spells rtol "tol"
            d, _ = spla.gmres(M, r, tol=1e-11, atol=0.0, restart=restart, maxiter=20)
        if not np.all(np.isfinite(d)):
            break
        x = x + d
    r = b - M @ x
    if np.all(np.isfinite(x)) and np.abs(r).max() <= SPARSE_SOLVE_RTOL * (
            nb + np.abs(x).max()):
        return x
    try:
        x = spla.splu(M.tocsc()).solve(b)
    except RuntimeError as exc:  # "Factor is exactly singular": only for non-finite input
        raise ConvergenceError(f"sparse policy-evaluation solve failed ({exc})") from exc
    if not np.all(np.isfinite(x)):
        raise ConvergenceError("sparse policy-evaluation solve gave non-finite values")
    return x


def soft_bellman(mdp: TabularMDP, theta, *, init_policy: torch.Tensor | None = None,
                 tol: float = INFINITE_HORIZON_TOL,
                 max_iter: int = MAX_POLICY_ITERATIONS) -> SoftSolution:
    """Soft (maximum causal entropy) Bellman solution for ``r = phi @ theta``.

    Finite horizon ``H``: the backward recursion ``V_H = 0``,
    ``Q_t(s, a) = r(s, a) + gamma sum_s' T(s' | s, a) V_{t+1}(s')``,
    ``V_t(s) = logsumexp_{a allowed} Q_t(s, a)``, ``pi_t = exp(Q_t - V_t)``.

    Infinite horizon: the unique fixed point of the same equation, found by soft policy
    iteration (exact policy evaluation by a linear solve, then soft improvement), which
    converges quadratically near the solution, unlike value iteration whose rate is
    ``gamma``.  It stops when ``max |V_new - V| <= tol * (1 + max |V|)``, or when a
    residual below :func:`roundoff_floor` ``* (1 + max |V|)`` stops halving (the round-off
    floor of the solves, reached for large rewards with ``gamma`` near 1).  It raises
    :class:`ConvergenceError` after ``max_iter`` steps, or earlier when the residual has
    made no new minimum for ``STALL_ITERATIONS`` steps.  The returned tensors are
    differentiable in ``theta`` on dense MDPs: the last step is an implicit-function
    step (policy held at the fixed point), which gives the exact gradient by the
    envelope theorem, without backpropagating through the iterations.

    Args:
        init_policy: optional warm start for the infinite-horizon iteration (a policy of
            the MDP, ``[S, A]`` or batched like ``theta``; checked like any policy).
        tol: relative tolerance, a positive number.
        max_iter: iteration cap, a positive int.

    Raises:
        MDPValidationError: ``theta`` not finite, rewards ``phi @ theta`` or the soft
            values overflowing, bad ``init_policy``, ``tol`` or ``max_iter``.
        ConvergenceError: the infinite-horizon iteration did not converge.
    """
    check_mdp(mdp)
    theta = mdp.check_theta(theta)
    tol = positive_number(tol, "tol")
    max_iter = positive_int(max_iter, "max_iter")
    r = mdp.rewards(theta)  # [..., S, A], finite
    if mdp.horizon is not None:
        return _soft_backward(mdp, r, theta)
    init = None if init_policy is None else _init_policy(mdp, init_policy, r)
    return _soft_policy_iteration(mdp, r, theta, init, tol, max_iter)


def _soft_backward(mdp: TabularMDP, r: torch.Tensor, theta: torch.Tensor) -> SoftSolution:
    """The finite-horizon soft recursion of :func:`soft_bellman` (``V_H = 0``)."""
    allowed, gamma = mdp.allowed, mdp.discount
    V = torch.zeros(r.shape[:-1], dtype=r.dtype)
    qs, vs = [], []
    for t in range(mdp.horizon):
        Q = r if t == 0 else r + gamma * mdp._expected_next(V)
        Q = _masked(Q, allowed)
        V = torch.logsumexp(Q, dim=-1)
        qs.append(Q)
        vs.append(V)
    _check_values_finite(V, theta)  # an overflow at any step propagates to V_0
    q = torch.stack(qs[::-1], dim=-3)
    v = torch.stack(vs[::-1], dim=-2)
    log_pi = (q - v.unsqueeze(-1)).masked_fill(~allowed, float("-inf"))
    logZ = (v[..., 0, :] * mdp.initial).sum(-1)
    return SoftSolution(log_pi.exp(), log_pi, q, v, logZ, 0)


def _init_policy(mdp: TabularMDP, init_policy, r: torch.Tensor) -> torch.Tensor:
    """The checked warm start of soft policy iteration, expanded like ``r``."""
    init, _ = _check_policy(mdp, init_policy, "init_policy", horizon_shapes=False)
    if init.shape[-2:] != r.shape[-2:] or init.dim() > r.dim() or (
            init.dim() == r.dim() and init.shape != r.shape):
        raise MDPValidationError("init_policy", f"expected {list(r.shape)} or "
                                 f"{list(r.shape[-2:])}", value=tuple(init.shape))
    pi = init.detach().expand_as(r).clone()
    return pi / pi.sum(-1, keepdim=True)


def _soft_policy_iteration(mdp: TabularMDP, r: torch.Tensor, theta: torch.Tensor,
                           pi: torch.Tensor | None, tol: float, max_iter: int
                           ) -> SoftSolution:
    """The infinite-horizon fixed point of :func:`soft_bellman`: soft policy iteration
    from ``pi`` (uniform if None), then one implicit-function step for the gradient."""
    allowed, gamma = mdp.allowed, mdp.discount
    r_d = r.detach()
    if pi is None:
        pi = allowed.to(r.dtype).expand_as(r_d) / allowed.sum(-1, keepdim=True)
    log_pi = torch.where(allowed, pi.clamp_min(1e-300).log(), float("-inf"))
    it = 0
    prev_resid = best_resid = float("inf")
    since_best = 0
    floor = roundoff_floor(gamma)
    with torch.no_grad():
        while True:
            it += 1
            V = _evaluate_soft(mdp, r_d, pi, log_pi)
            Q = _masked(r_d + gamma * mdp._expected_next(V), allowed)
            V_new = torch.logsumexp(Q, dim=-1)
            _check_values_finite(V_new, theta)
            log_pi = Q - V_new.unsqueeze(-1)
            pi = log_pi.exp()
            resid = float((V_new - V).abs().max())
            scale = 1.0 + float(V_new.abs().max())
            if resid <= tol * scale:
                break
            # Round-off floor: near the fixed point Newton's error squares each step, so a
            # small residual that no longer halves is rounding noise of the linear solves
            # (large |r| with gamma near 1 makes I - gamma P_pi ill-conditioned).
            if resid <= floor * scale and resid >= 0.5 * prev_resid:
                break
            prev_resid = resid
            if resid < best_resid:
                best_resid, since_best = resid, 0
            else:
                since_best += 1
            if it >= max_iter or since_best >= STALL_ITERATIONS:
                why = (f"after {max_iter} iterations" if it >= max_iter else
                       f"stalled: no progress in {STALL_ITERATIONS} iterations")
                raise ConvergenceError(
                    f"soft policy iteration: residual {resid:.3g} (relative "
                    f"{resid / scale:.3g}) > tol {tol * scale:.3g} {why}; rewards up to "
                    f"|r| = {float(r_d.abs().max()):.3g} with discount {gamma}")
    # Implicit-function step: exact value and exact gradient at the fixed point.
    V = _evaluate_soft(mdp, r, pi, log_pi)
    Q = _masked(r + gamma * mdp._expected_next(V), allowed)
    V = torch.logsumexp(Q, dim=-1)
    _check_values_finite(V, theta)
    log_pi = (Q - V.unsqueeze(-1)).masked_fill(~allowed, float("-inf"))
    logZ = (V * mdp.initial).sum(-1)
    return SoftSolution(log_pi.exp(), log_pi, Q, V, logZ, it)


def _check_values_finite(V: torch.Tensor, theta: torch.Tensor) -> None:
    with torch.no_grad():
        finite = bool(torch.isfinite(V).all())
    if not finite:
        raise MDPValidationError("theta", "the soft values overflow (rewards too large for "
                                 "this horizon / discount): scale theta down",
                                 value=float(theta.detach().abs().max()))


def _evaluate_soft(mdp: TabularMDP, r: torch.Tensor, pi: torch.Tensor,
                   log_pi: torch.Tensor) -> torch.Tensor:
    """Entropy-regularized value of ``pi``: ``(I - gamma P_pi)^-1 sum_a pi (r - log pi)``."""
    term = torch.where(mdp.allowed, pi * (r - log_pi.masked_fill(~mdp.allowed, 0.0)), 0.0)
    return _solve_flow(mdp, pi.detach() if not mdp.is_sparse else pi, term.sum(-1),
                       transpose=False)


def soft_policy(mdp: TabularMDP, theta, **kwargs) -> torch.Tensor:
    """The maximum-causal-entropy soft-optimal policy (temperature 1) for ``phi @ theta``.

    Returns ``[H, S, A]`` (finite horizon) or ``[S, A]`` (infinite), batched over a leading
    dimension of ``theta``.  See :func:`soft_bellman` for the recursion and tolerances.
    """
    return soft_bellman(mdp, theta, **kwargs).policy


def optimal_policy(mdp: TabularMDP, theta, *, tie_tol: float = 1e-10) -> torch.Tensor:
    """A deterministic optimal policy (hard value iteration / policy iteration), one-hot.

    Ties: among allowed actions whose Q-value is within ``tie_tol * (1 + |max Q|)`` of the
    maximum, the lowest action index is chosen.  Finite horizon: backward induction,
    ``[H, S, A]``.  Infinite horizon: exact policy iteration (policy evaluation by linear
    solve), ``[S, A]``.
    """
    check_mdp(mdp)
    theta = mdp.check_theta(theta)
    tie_tol = positive_number(tie_tol, "tie_tol", allow_zero=True)
    r = mdp.rewards(theta).detach()
    allowed = mdp.allowed
    gamma = mdp.discount

    def greedy(Q):
        Qm = _masked(Q, allowed)
        best = Qm.max(-1, keepdim=True).values
        near = Qm >= best - tie_tol * (1 + best.abs())
        idx = near.to(torch.int8).argmax(-1)  # first True: lowest index
        return torch.nn.functional.one_hot(idx, mdp.num_actions).to(r.dtype), best.squeeze(-1)

    if mdp.horizon is not None:
        V = torch.zeros(r.shape[:-1], dtype=r.dtype)
        pols = []
        for t in range(mdp.horizon):
            Q = r if t == 0 else r + gamma * mdp._expected_next(V)
            pi, V = greedy(Q)
            pols.append(pi)
        _check_values_finite(V, theta)
        return torch.stack(pols[::-1], dim=-3)
    pi, _ = greedy(r)
    for _ in range(MAX_POLICY_ITERATIONS):
        V = _solve_flow(mdp, pi, (pi * r.masked_fill(~allowed, 0.0)).sum(-1), transpose=False)
        _check_values_finite(V, theta)
        Q = _masked(r + gamma * mdp._expected_next(V), allowed)
        # Keep the current action unless another is strictly better (no cycling on ties).
        q_cur = (Q.masked_fill(~allowed, 0.0) * pi).sum(-1)
        best = Q.max(-1).values
        improve = best > q_cur + tie_tol * (1 + best.abs())
        if not improve.any():
            pi_final, _ = greedy(Q)
            return pi_final
        new_pi, _ = greedy(Q)
        pi = torch.where(improve.unsqueeze(-1), new_pi, pi)
    raise ConvergenceError(f"policy iteration did not converge in {MAX_POLICY_ITERATIONS}")


def _check_policy(mdp: TabularMDP, policy, field: str = "policy",
                  horizon_shapes: bool = True) -> tuple[torch.Tensor, bool]:
    """``policy`` as a float64 tensor (autograd kept), checked: its shape, and its values
    (:func:`~rimeo_ppl.validate.check_policy_values`), and the shapes the horizon allows
    if ``horizon_shapes``; also returns whether it is time-indexed."""
    pol = as_tensor(policy, field, mdp.dtype)
    pol = pol.to_dense() if pol.is_sparse else pol
    S, A = mdp.num_states, mdp.num_actions
    if pol.dim() < 2 or pol.shape[-2:] != (S, A):
        raise MDPValidationError(field, f"expected trailing dimensions [{S}, {A}]",
                                 value=tuple(pol.shape))
    if mdp.horizon is None:
        timed, ok = False, pol.dim() in (2, 3)
        expected = "infinite horizon: expected [S, A] or [B, S, A]"
    else:
        timed = pol.dim() in (3, 4) and pol.shape[-3] == mdp.horizon
        ok = timed or pol.dim() == 2
        expected = f"finite horizon: expected [S, A], [H={mdp.horizon}, S, A] or [B, H, S, A]"
    if horizon_shapes and not ok:
        raise MDPValidationError(field, expected, value=tuple(pol.shape))
    check_policy_values(mdp, pol, field, prob_tol(policy))
    return pol, timed


def occupancy(mdp: TabularMDP, policy) -> torch.Tensor:
    """Discounted state-action visitation ``rho(s, a) = sum_t gamma^t P(s_t = s, a_t = a)``.

    Starts from ``mdp.initial``.  Finite horizon: the forward recursion over ``H`` steps
    (``sum rho = (1 - gamma^H) / (1 - gamma)``, or ``H`` for ``gamma = 1``).  Infinite
    horizon: the exact solution of the flow equations
    ``d = p0 + gamma P_pi^T d``, ``rho = d * pi`` (``sum rho = 1 / (1 - gamma)``).
    Returns ``[S, A]`` (or ``[B, S, A]``).  ``policy`` is checked: finite, non-negative,
    0 on disallowed actions and normalized (MDPValidationError naming the entry); any
    float dtype is accepted and computed in float64.
    """
    check_mdp(mdp)
    pol, timed = _check_policy(mdp, policy)
    return _occupancy(mdp, pol, timed)


def _occupancy(mdp: TabularMDP, pol: torch.Tensor, timed: bool) -> torch.Tensor:
    """:func:`occupancy` of an already checked policy."""
    gamma = mdp.discount
    p0 = mdp.initial
    if mdp.horizon is None:
        d = _solve_flow(mdp, pol, p0.expand(pol.shape[:-1]), transpose=True)
        return d.unsqueeze(-1) * pol
    H = mdp.horizon
    batch = pol.shape[:-3] if timed else pol.shape[:-2]
    d = p0.expand(*batch, mdp.num_states)
    rho = None
    for t in range(H):
        pi_t = pol[..., t, :, :] if timed else pol
        m = d.unsqueeze(-1) * pi_t
        rho = m if rho is None else rho + (gamma ** t) * m
        if t + 1 < H:
            d = mdp._push_forward(m)
    return rho


def feature_expectations(mdp: TabularMDP, policy) -> torch.Tensor:
    """``mu = sum_{s,a} rho(s, a) phi(s, a)``: the expected discounted feature count."""
    rho = occupancy(mdp, policy)
    return torch.einsum("...sa,sak->...k", rho, mdp.reward_features)


def _feature_expectations(mdp: TabularMDP, policy: torch.Tensor) -> torch.Tensor:
    """:func:`feature_expectations` of a policy from :func:`soft_bellman` (not checked)."""
    timed = mdp.horizon is not None and policy.dim() >= 3
    rho = _occupancy(mdp, policy, timed)
    return torch.einsum("...sa,sak->...k", rho, mdp.reward_features)


def policy_values(mdp: TabularMDP, policy, reward: torch.Tensor) -> torch.Tensor:
    """Expected discounted return ``V^pi(s)`` of a stationary policy for ``reward [S, A]``.

    Infinite horizon: exact linear solve; finite horizon: backward evaluation (for a
    stationary or time-indexed policy); returns ``V_0``, shape ``[S]``.
    """
    check_mdp(mdp)
    pol, timed = _check_policy(mdp, policy)
    r = as_tensor(reward, "reward", mdp.dtype)
    if r.is_sparse:
        r = r.to_dense()
    if tuple(r.shape) != (mdp.num_states, mdp.num_actions):
        raise MDPValidationError("reward", f"expected shape [{mdp.num_states}, "
                                 f"{mdp.num_actions}]", value=tuple(r.shape))
    r = r.masked_fill(~mdp.allowed, 0.0)
    check_finite(r, "reward")  # on allowed actions
    if mdp.horizon is None:
        return _solve_flow(mdp, pol, (pol * r).sum(-1), transpose=False)
    V = torch.zeros(pol.shape[:-3] + (mdp.num_states,) if timed else
                    pol.shape[:-2] + (mdp.num_states,), dtype=mdp.dtype)
    for t in reversed(range(mdp.horizon)):
        pi_t = pol[..., t, :, :] if timed else pol
        V = (pi_t * (r + mdp.discount * mdp._expected_next(V))).sum(-1)
    return V


def trajectory_feature_scale(mdp: TabularMDP, lengths) -> torch.Tensor:
    """Scale that puts a length-``L`` trajectory's discounted count on the model's scale.

    Finite horizon: 1 (a demonstration should cover the horizon).  Infinite horizon:
    ``(1 / (1 - gamma)) / sum_{t<L} gamma^t``, so a short demonstration's discounted
    average is compared with the infinite-horizon expectation (whose total mass is
    ``1 / (1 - gamma)``), as the normalized constraint of Lemma 2 does.
    """
    check_mdp(mdp)
    if isinstance(lengths, (bool, np.bool_)) or getattr(lengths, "dtype", None) in (
            torch.bool, np.bool_):
        raise MDPValidationError("lengths", "expected positive integer lengths, not bools")
    L = as_tensor(lengths, "lengths", mdp.dtype)
    if L.is_sparse:
        L = L.to_dense()
    with torch.no_grad():
        bad = ~torch.isfinite(L) | (L < 1) | (L != L.round())
    if bad.any():
        raise MDPValidationError("lengths", "expected positive integer lengths")
    if mdp.horizon is not None:
        return torch.ones_like(L)
    g = mdp.discount
    return (1.0 / (1.0 - g)) / ((1.0 - g ** L) / (1.0 - g))


def discounted_feature_counts(mdp: TabularMDP, steps: torch.Tensor,
                              mask: torch.Tensor) -> torch.Tensor:
    """Scaled discounted feature counts ``scale(L_n) sum_t gamma^t phi(g_t)`` per
    trajectory (Section 3), ``[..., N, K]``.

    ``steps`` holds the pair of each step: valid-pair indices ``[..., N, T]`` (observed or
    sampled trajectories), or distributions over the valid pairs ``[..., N, T, P]``
    (posterior marginals: the exact expectation of Eq. 9, by linearity).  ``mask``
    ``[N, T]`` marks real steps; ``scale`` is :func:`trajectory_feature_scale`.
    """
    phi = mdp.reward_features[mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]]  # [P, K]
    T = mask.shape[-1]
    disc = (mdp.discount ** torch.arange(T, dtype=mdp.dtype, device=phi.device)) * mask
    if steps.is_floating_point():
        if steps.dim() == 3 and steps.permute(1, 2, 0).is_contiguous():
            # posterior marginals are [N, T, P] views of [T, P, N] messages: reduce over t in
            # that layout (an einsum on the view costs ~8x more)
            occ = (steps.permute(1, 2, 0) * disc.t().unsqueeze(1)).sum(0).t()
        else:
            occ = torch.einsum("...ntp,nt->...np", steps, disc)
        counts = occ @ phi
    else:
        counts = torch.einsum("...ntk,nt->...nk", phi[steps.clamp_min(0)], disc)
    return counts * trajectory_feature_scale(mdp, mask.sum(-1)).unsqueeze(-1)
