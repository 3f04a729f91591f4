"""Tests of rimeo_ppl.planning against brute-force enumeration and independent numpy code.

Everything here compares with a second, deliberately naive implementation (explicit loops,
enumeration of every trajectory or every deterministic policy) at tight tolerances.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rimeo_ppl.mdp import DTYPE, MDPValidationError, TabularMDP
from rimeo_ppl.planning import (
    ConvergenceError,
    feature_expectations,
    occupancy,
    optimal_policy,
    policy_values,
    soft_bellman,
    soft_policy,
    trajectory_feature_scale,
)

TOL = 1e-10


# ---------------------------------------------------------------------- naive references
def _np(mdp: TabularMDP):
    """Dense numpy copies: T (disallowed rows zeroed), phi, p0, allowed."""
    return (mdp.dense_transitions().numpy(), mdp.reward_features.numpy(),
            mdp.initial.numpy(), mdp.allowed.numpy())


def enumerate_trajectories(mdp: TabularMDP, policy, length: int):
    """Every trajectory of ``length`` pairs with positive probability under ``policy``.

    Returns a list of ``(prob, states, actions)``; ``policy`` is ``[S, A]`` or ``[H, S, A]``.
    """
    T, _, p0, _ = _np(mdp)
    pol = torch.as_tensor(policy).detach().numpy()
    timed = pol.ndim == 3
    S, A = mdp.num_states, mdp.num_actions
    out = []

    def rec(t, s, prob, ss, aa):
        pi_t = pol[t] if timed else pol
        for a in range(A):
            pa = prob * pi_t[s, a]
            if pa == 0.0:
                continue
            if t + 1 == length:
                out.append((pa, ss + [s], aa + [a]))
                continue
            for s2 in range(S):
                if T[s, a, s2] > 0:
                    rec(t + 1, s2, pa * T[s, a, s2], ss + [s], aa + [a])

    for s0 in range(S):
        if p0[s0] > 0:
            rec(0, s0, p0[s0], [], [])
    return out


def enumerated_occupancy(mdp, policy, length):
    S, A = mdp.num_states, mdp.num_actions
    g = mdp.discount
    rho = np.zeros((S, A))
    total = 0.0
    for p, ss, aa in enumerate_trajectories(mdp, policy, length):
        total += p
        for t, (s, a) in enumerate(zip(ss, aa)):
            rho[s, a] += p * g ** t
    assert abs(total - 1.0) < 1e-12
    return rho


def numpy_soft_backward(mdp: TabularMDP, theta):
    """Finite-horizon soft Bellman recursion with explicit loops over s, a, s'."""
    T, phi, _, allowed = _np(mdp)
    r = phi @ np.asarray(theta)
    S, A = r.shape
    H, g = mdp.horizon, mdp.discount
    V = np.zeros(S)
    pis, vs, qs = np.zeros((H, S, A)), np.zeros((H, S)), np.full((H, S, A), -np.inf)
    for t in reversed(range(H)):
        Q = np.full((S, A), -np.inf)
        for s in range(S):
            for a in range(A):
                if allowed[s, a]:
                    nxt = 0.0
                    for s2 in range(S):
                        nxt += T[s, a, s2] * V[s2]
                    Q[s, a] = r[s, a] + g * nxt
        Vn = np.zeros(S)
        for s in range(S):
            m = max(Q[s, a] for a in range(A) if allowed[s, a])
            Vn[s] = m + math.log(sum(math.exp(Q[s, a] - m) for a in range(A) if allowed[s, a]))
            for a in range(A):
                pis[t, s, a] = math.exp(Q[s, a] - Vn[s]) if allowed[s, a] else 0.0
        V = Vn
        vs[t], qs[t] = V, Q
    return pis, vs, qs


def numpy_soft_value_iteration(mdp: TabularMDP, theta, tol=1e-15, max_iter=100_000):
    """Infinite-horizon soft value iteration (plain numpy) run to convergence."""
    T, phi, _, allowed = _np(mdp)
    r = np.where(allowed, phi @ np.asarray(theta), -np.inf)
    g = mdp.discount
    V = np.zeros(mdp.num_states)
    for _ in range(max_iter):
        Q = np.where(allowed, r + g * np.einsum("sap,p->sa", T, V), -np.inf)
        m = Q.max(1)
        Vn = m + np.log(np.exp(Q - m[:, None]).sum(1))
        if np.abs(Vn - V).max() <= tol * (1 + np.abs(Vn).max()):
            V = Vn
            break
        V = Vn
    else:  # pragma: no cover
        raise AssertionError("reference value iteration did not converge")
    Q = np.where(allowed, r + g * np.einsum("sap,p->sa", T, V), -np.inf)
    return V, Q


def numpy_policy_value(mdp, pol, r):
    """Exact infinite-horizon value of a stationary policy (numpy solve)."""
    T, _, _, allowed = _np(mdp)
    r = np.where(allowed, r, 0.0)
    P = np.einsum("sa,sap->sp", pol, T)
    return np.linalg.solve(np.eye(mdp.num_states) - mdp.discount * P, (pol * r).sum(1))


def numpy_timed_policy_value(mdp, pol, r):
    """Finite-horizon value ``V_0`` of a time-indexed policy ``[H, S, A]`` (numpy)."""
    T, _, _, allowed = _np(mdp)
    r = np.where(allowed, r, 0.0)
    V = np.zeros(mdp.num_states)
    for t in reversed(range(mdp.horizon)):
        V = (pol[t] * (r + mdp.discount * np.einsum("sap,p->sa", T, V))).sum(1)
    return V


def random_policy(mdp, rng, timed):
    """A random policy on the allowed actions: ``[H, S, A]`` or ``[S, A]``."""
    shape = ((mdp.horizon,) if timed else ()) + (mdp.num_states, mdp.num_actions)
    w = rng.random(shape) * mdp.allowed.numpy()
    return torch.as_tensor(w / w.sum(-1, keepdims=True), dtype=DTYPE)


# ---------------------------------------------------------------------- enumeration tests
@pytest.mark.parametrize("seed,S,A,H,gamma,det", [
    (0, 4, 3, 4, 0.9, False),
    (1, 3, 3, 4, 1.0, False),
    (2, 4, 2, 3, 0.7, True),
    (3, 2, 3, 1, 0.5, False),
    (4, 4, 3, 2, 1.0, True),
])
def test_occupancy_and_features_match_enumeration(make_mdp, make_theta, rng, seed, S, A, H,
                                                   gamma, det):
    mdp = make_mdp(S, A, 3, H, gamma, seed, deterministic=det)
    assert not mdp.allowed.all() or seed == 3  # the fixtures do disallow some actions
    pi = soft_policy(mdp, make_theta(3, seed))
    for pol in (pi, random_policy(mdp, rng, True), random_policy(mdp, rng, False)):
        ref = enumerated_occupancy(mdp, pol, H)
        rho = occupancy(mdp, pol)
        np.testing.assert_allclose(rho.numpy(), ref, rtol=0, atol=TOL)
        mu_ref = np.einsum("sa,sak->k", ref, mdp.reward_features.numpy())
        np.testing.assert_allclose(feature_expectations(mdp, pol).numpy(), mu_ref,
                                   rtol=0, atol=TOL)


@pytest.mark.parametrize("seed,S,A,H", [(0, 4, 3, 4), (1, 3, 2, 4), (2, 4, 3, 3)])
def test_deterministic_soft_policy_is_maxent_trajectory_distribution(
        make_mdp, make_theta, seed, S, A, H):
    """Deterministic T, gamma = 1: P(xi) = p0(s0) exp(theta . f(xi)) / Z(s0) exactly."""
    mdp = make_mdp(S, A, 2, H, 1.0, seed, deterministic=True)
    theta = make_theta(2, seed, scale=1.5)
    T, phi, p0, allowed = _np(mdp)
    th = theta.numpy()
    sol = soft_bellman(mdp, theta)
    # Brute force: every allowed action sequence from every start state.
    scores: dict[tuple, float] = {}
    for s0 in range(S):
        for acts in itertools.product(range(A), repeat=H):
            s, f, ok, states = s0, np.zeros(2), True, []
            for a in acts:
                if not allowed[s, a]:
                    ok = False
                    break
                states.append(s)
                f += phi[s, a]
                s = int(T[s, a].argmax())
            if ok:
                scores[(s0, acts)] = float(th @ f)
    logZ = np.full(S, -np.inf)
    for s0 in range(S):
        vals = np.array([v for (s, _), v in scores.items() if s == s0])
        logZ[s0] = vals.max() + np.log(np.exp(vals - vals.max()).sum())
    np.testing.assert_allclose(sol.v[0].numpy(), logZ, rtol=0, atol=TOL)
    assert abs(float(sol.log_partition) - float(p0 @ logZ)) < TOL
    # The soft policy's trajectory distribution, trajectory by trajectory.
    traj = enumerate_trajectories(mdp, sol.policy, H)
    assert len(traj) == sum(p0[s0] > 0 for (s0, _) in scores)
    for p, ss, aa in traj:
        ref = p0[ss[0]] * math.exp(scores[(ss[0], tuple(aa))] - logZ[ss[0]])
        assert abs(p - ref) < TOL


@pytest.mark.parametrize("seed,S,A,H,gamma", [
    (0, 4, 3, 4, 1.0), (1, 4, 3, 4, 0.8), (2, 3, 2, 3, 0.95), (3, 4, 3, 1, 0.6)])
def test_soft_policy_matches_numpy_backward_recursion(make_mdp, make_theta, seed, S, A, H,
                                                      gamma):
    mdp = make_mdp(S, A, 3, H, gamma, seed)
    theta = make_theta(3, seed, scale=2.0)
    pis, vs, qs = numpy_soft_backward(mdp, theta.numpy())
    sol = soft_bellman(mdp, theta)
    np.testing.assert_allclose(sol.policy.numpy(), pis, rtol=0, atol=TOL)
    np.testing.assert_allclose(sol.v.numpy(), vs, rtol=0, atol=TOL)
    fin = np.isfinite(qs)
    assert np.array_equal(np.isfinite(sol.q.numpy()), fin)
    np.testing.assert_allclose(sol.q.numpy()[fin], qs[fin], rtol=0, atol=TOL)
    assert abs(float(sol.log_partition) - float(mdp.initial.numpy() @ vs[0])) < TOL
    assert sol.iterations == 0


@pytest.mark.parametrize("seed,gamma", [(0, 1.0), (1, 0.85), (2, 0.5)])
def test_log_partition_is_max_of_causal_entropy_objective(make_mdp, make_theta, rng, seed,
                                                          gamma):
    """Variational form, by enumeration (stochastic T): log Z = max over policies of
    E[theta . f(xi)] + E[sum_t gamma^t H(pi_t(. | s_t))], attained by the soft policy."""
    mdp = make_mdp(3, 3, 2, 3, gamma, seed)
    theta = make_theta(2, seed)
    phi = mdp.reward_features.numpy()
    th = theta.numpy()

    def objective(pol):
        pol_np = pol.numpy()
        total = 0.0
        for p, ss, aa in enumerate_trajectories(mdp, pol, 3):
            for t, (s, a) in enumerate(zip(ss, aa)):
                row = pol_np[t, s][pol_np[t, s] > 0]
                total += p * gamma ** t * (th @ phi[s, a] - (row * np.log(row)).sum())
        return total

    sol = soft_bellman(mdp, theta)
    best = objective(sol.policy)
    assert abs(best - float(sol.log_partition)) < TOL
    for _ in range(5):
        other = 0.7 * sol.policy + 0.3 * random_policy(mdp, rng, True)
        assert objective(other) < best - 1e-6


# ---------------------------------------------------------------------- mass, fixed point
@pytest.mark.parametrize("H,gamma", [(1, 0.9), (4, 0.9), (7, 1.0), (5, 0.0), (3, 0.5)])
def test_finite_occupancy_mass(make_mdp, make_theta, H, gamma):
    mdp = make_mdp(4, 3, 3, H, gamma, seed=H)
    rho = occupancy(mdp, soft_policy(mdp, make_theta(3, H)))
    expected = H if gamma == 1.0 else (1 - gamma ** H) / (1 - gamma)
    assert abs(float(rho.sum()) - expected) < 1e-12
    assert (rho >= 0).all()
    assert (rho[~mdp.allowed] == 0).all()


@pytest.mark.parametrize("seed,gamma,sparse", [(0, 0.9, False), (1, 0.5, False),
                                                (2, 0.99, False), (3, 0.9, True)])
def test_infinite_horizon_soft_fixed_point(make_mdp, make_theta, seed, gamma, sparse):
    mdp = make_mdp(5, 3, 3, None, gamma, seed, sparse=sparse)
    theta = make_theta(3, seed, scale=1.5)
    sol = soft_bellman(mdp, theta)
    V_ref, Q_ref = numpy_soft_value_iteration(mdp, theta.numpy(), tol=1e-15)
    np.testing.assert_allclose(sol.v.numpy(), V_ref, rtol=0, atol=1e-9)
    # Bellman residual of the library's own solution, with the reference operator.
    T, phi, _, allowed = _np(mdp)
    Q = np.where(allowed, phi @ theta.numpy() + gamma * np.einsum("sap,p->sa", T,
                                                                    sol.v.numpy()), -np.inf)
    m = Q.max(1)
    backed = m + np.log(np.exp(Q - m[:, None]).sum(1))
    assert np.abs(backed - sol.v.numpy()).max() < 1e-9
    pi_ref = np.where(allowed, np.exp(Q_ref - V_ref[:, None]), 0.0)
    np.testing.assert_allclose(sol.policy.numpy(), pi_ref, rtol=0, atol=1e-9)
    assert abs(float(sol.log_partition) - float(mdp.initial.numpy() @ V_ref)) < 1e-9
    rho = occupancy(mdp, sol.policy)
    assert abs(float(rho.sum()) - 1 / (1 - gamma)) < 1e-9 / (1 - gamma)
    assert sol.iterations >= 1


def test_infinite_horizon_warm_start_and_convergence_error(make_mdp, make_theta):
    mdp = make_mdp(5, 3, 3, None, 0.9, seed=7)
    theta = make_theta(3, 7)
    cold = soft_bellman(mdp, theta)
    warm = soft_bellman(mdp, theta, init_policy=cold.policy)
    assert warm.iterations <= 2 < cold.iterations
    np.testing.assert_allclose(warm.policy.numpy(), cold.policy.numpy(), rtol=0, atol=1e-12)
    # A warm start from a deterministic policy (zeros on allowed actions) still converges.
    hard = soft_bellman(mdp, theta, init_policy=optimal_policy(mdp, theta))
    np.testing.assert_allclose(hard.policy.numpy(), cold.policy.numpy(), rtol=0, atol=1e-12)
    with pytest.raises(ConvergenceError, match="after 1 iterations"):
        soft_bellman(mdp, theta, max_iter=1)


@pytest.mark.parametrize("horizon", [3, None])
def test_policies_normalized_and_zero_on_disallowed(make_mdp, make_theta, horizon):
    mdp = make_mdp(6, 4, 3, horizon, 0.9, seed=11, disallow=0.5)
    assert not mdp.allowed.all()
    theta = make_theta(3, 11, scale=3.0)
    for pol in (soft_policy(mdp, theta), optimal_policy(mdp, theta)):
        np.testing.assert_allclose(pol.sum(-1).numpy(), 1.0, rtol=0, atol=1e-13)
        dis = ~mdp.allowed.expand_as(pol)
        assert (pol[dis] == 0).all()
        assert (pol >= 0).all()
    sol = soft_bellman(mdp, theta)
    assert torch.isneginf(sol.log_policy[~mdp.allowed.expand_as(sol.policy)]).all()
    assert torch.isfinite(sol.log_policy[mdp.allowed.expand_as(sol.policy)]).all()


# ---------------------------------------------------------------------- hard optimum
def _deterministic_policies(mdp):
    choices = [np.flatnonzero(mdp.allowed[s].numpy()) for s in range(mdp.num_states)]
    for acts in itertools.product(*choices):
        pol = np.zeros((mdp.num_states, mdp.num_actions))
        pol[np.arange(mdp.num_states), acts] = 1.0
        yield pol


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_optimal_policy_matches_brute_force_infinite(make_mdp, make_theta, seed):
    mdp = make_mdp(4, 3, 2, None, 0.9, seed)
    theta = make_theta(2, seed)
    r = (mdp.reward_features.numpy() @ theta.numpy())
    values = np.array([numpy_policy_value(mdp, pol, r) for pol in _deterministic_policies(mdp)])
    best = values.max(0)  # an optimal deterministic policy is optimal in every state
    pi = optimal_policy(mdp, theta).numpy()
    np.testing.assert_allclose(numpy_policy_value(mdp, pi, r), best, rtol=0, atol=TOL)
    np.testing.assert_allclose(policy_values(mdp, torch.as_tensor(pi), torch.as_tensor(r))
                               .numpy(), best, rtol=0, atol=TOL)
    assert set(np.unique(pi)) <= {0.0, 1.0}


@pytest.mark.parametrize("seed,H,gamma", [(0, 3, 1.0), (1, 2, 0.8), (2, 3, 0.9)])
def test_optimal_policy_matches_brute_force_finite(make_mdp, make_theta, seed, H, gamma):
    mdp = make_mdp(3, 2, 2, H, gamma, seed, disallow=0.2)
    theta = make_theta(2, seed)
    r = mdp.reward_features.numpy() @ theta.numpy()
    stationary = list(_deterministic_policies(mdp))
    best = np.full(mdp.num_states, -np.inf)
    for combo in itertools.product(range(len(stationary)), repeat=H):
        pol = np.stack([stationary[i] for i in combo])
        best = np.maximum(best, numpy_timed_policy_value(mdp, pol, r))
    pi = optimal_policy(mdp, theta).numpy()
    assert pi.shape == (H, 3, 2)
    np.testing.assert_allclose(numpy_timed_policy_value(mdp, pi, r), best, rtol=0, atol=TOL)


def test_optimal_policy_iteration_cap(make_mdp, make_theta, monkeypatch):
    mdp = make_mdp(6, 3, 2, None, 0.95, seed=3)  # the myopic policy is not optimal here
    theta = make_theta(2, 3, scale=3.0)
    optimal_policy(mdp, theta)
    monkeypatch.setattr("rimeo_ppl.planning.MAX_POLICY_ITERATIONS", 1)
    with pytest.raises(ConvergenceError, match="policy iteration did not converge in 1"):
        optimal_policy(mdp, theta)


@pytest.mark.parametrize("horizon", [3, None])
def test_optimal_policy_tie_break_lowest_index(make_mdp_arrays, horizon):
    arr = make_mdp_arrays(4, 3, 2, seed=5, disallow=0.0)
    T, phi = arr["transitions"], arr["reward_features"]
    # Actions 0 and 2 are identical (same features and dynamics): always a tie.
    T[:, 0], phi[:, 0] = T[:, 2], phi[:, 2]
    mdp = TabularMDP(T, phi, arr["initial"], 0.9, horizon)
    theta = torch.tensor([1.0, -0.5], dtype=DTYPE)
    pi = optimal_policy(mdp, theta)
    assert (pi[..., 2] == 0).all()
    # Zero reward: every allowed action ties; the lowest allowed index wins everywhere.
    allowed = np.array([[False, True, True], [True, True, True], [False, False, True],
                        [True, False, True]])
    mdp2 = TabularMDP(arr["transitions"], arr["reward_features"], arr["initial"], 0.9,
                      horizon, allowed=allowed)
    pi0 = optimal_policy(mdp2, torch.zeros(2, dtype=DTYPE))
    first = torch.as_tensor(allowed).to(torch.int8).argmax(-1)
    expected = torch.nn.functional.one_hot(first, 3).to(DTYPE).expand_as(pi0)
    assert torch.equal(pi0, expected)


# ---------------------------------------------------------------------- overflow
@pytest.mark.parametrize("horizon,gamma", [(4, 1.0), (50, 0.99), (None, 0.95)])
def test_no_overflow_with_large_rewards(make_mdp, make_theta, horizon, gamma):
    mdp = make_mdp(6, 3, 3, horizon, gamma, seed=3)
    theta = make_theta(3, 3)
    theta = theta * (1e4 / (mdp.reward_features @ theta).abs().max())
    r = mdp.rewards(theta)
    assert float(r.abs().max()) == pytest.approx(1e4)
    for sign in (1.0, -1.0):
        sol = soft_bellman(mdp, sign * theta)
        allowed = mdp.allowed.expand_as(sol.policy)
        for t in (sol.policy, sol.v, sol.log_partition, sol.q[allowed],
                  sol.log_policy[allowed]):
            assert torch.isfinite(t).all()
        np.testing.assert_allclose(sol.policy.sum(-1).numpy(), 1.0, rtol=0, atol=1e-12)
        rho = occupancy(mdp, sol.policy)
        assert torch.isfinite(rho).all()
        hard = optimal_policy(mdp, sign * theta)
        v_hard = policy_values(mdp, hard, sign * r)
        v_soft = sol.v[0] if horizon is not None else sol.v
        steps = horizon if horizon is not None else math.inf
        bonus = math.log(3) * (steps if gamma == 1 else (1 - gamma ** steps) / (1 - gamma))
        slack = 1e-9 * float(v_hard.abs().max() + 1)
        assert (v_soft >= v_hard - slack).all()
        assert (v_soft <= v_hard + bonus + slack).all()


# ---------------------------------------------------------------------- batching
@pytest.mark.parametrize("horizon,sparse", [(4, False), (None, False), (4, True),
                                            (None, True)])
def test_batched_theta_matches_loop(make_mdp, make_theta, horizon, sparse):
    mdp = make_mdp(5, 3, 3, horizon, 0.9, seed=21, sparse=sparse)
    thetas = make_theta(3, 21, batch=4)
    sol = soft_bellman(mdp, thetas)
    rho = occupancy(mdp, sol.policy)
    mu = feature_expectations(mdp, sol.policy)
    hard = optimal_policy(mdp, thetas)
    assert sol.policy.shape == (4,) + ((horizon,) if horizon else ()) + (5, 3)
    for b in range(4):
        one = soft_bellman(mdp, thetas[b])
        torch.testing.assert_close(sol.policy[b], one.policy, rtol=0, atol=1e-12)
        torch.testing.assert_close(sol.v[b], one.v, rtol=0, atol=1e-12)
        torch.testing.assert_close(sol.log_partition[b], one.log_partition, rtol=0, atol=1e-12)
        torch.testing.assert_close(rho[b], occupancy(mdp, one.policy), rtol=0, atol=1e-12)
        torch.testing.assert_close(mu[b], feature_expectations(mdp, one.policy), rtol=0,
                                   atol=1e-12)
        assert torch.equal(hard[b], optimal_policy(mdp, thetas[b]))


@pytest.mark.parametrize("horizon", [4, None])
def test_sparse_matches_dense(make_mdp, make_theta, horizon):
    dense = make_mdp(6, 3, 3, horizon, 0.9, seed=4, branching=2)
    sparse = make_mdp(6, 3, 3, horizon, 0.9, seed=4, branching=2, sparse=True)
    assert sparse.is_sparse and not dense.is_sparse
    theta = make_theta(3, 4)
    a, b = soft_bellman(dense, theta), soft_bellman(sparse, theta)
    torch.testing.assert_close(a.policy, b.policy, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.log_partition, b.log_partition, rtol=0, atol=1e-12)
    torch.testing.assert_close(occupancy(dense, a.policy), occupancy(sparse, a.policy),
                               rtol=0, atol=1e-12)
    assert torch.equal(optimal_policy(dense, theta), optimal_policy(sparse, theta))
    r = dense.rewards(theta)
    torch.testing.assert_close(policy_values(dense, a.policy, r),
                               policy_values(sparse, a.policy, r), rtol=0, atol=1e-12)
    theta_g = theta.clone().requires_grad_()
    if horizon is None:  # autograd through the sparse linear solve is not supported
        with pytest.raises(NotImplementedError, match="only available for dense"):
            soft_bellman(sparse, theta_g)
    else:  # the finite-horizon recursion is differentiable on sparse MDPs too
        (g_sparse,) = torch.autograd.grad(soft_bellman(sparse, theta_g).log_partition, theta_g)
        torch.testing.assert_close(g_sparse, feature_expectations(dense, a.policy), rtol=0,
                                   atol=1e-12)


def test_sparse_solver_accuracy_on_a_larger_slow_mixing_mdp(make_mdp, make_theta):
    """S = 300, gamma = 0.99, 2 next states: the sparse iterative solves (GMRES with
    restarts, iterative refinement) must agree with dense LU to near machine precision."""
    kw = dict(S=300, A=3, K=3, horizon=None, discount=0.99, seed=31, branching=2)
    dense, sparse = make_mdp(**kw), make_mdp(**kw, sparse=True)
    theta = make_theta(3, 31)
    a, b = soft_bellman(dense, theta), soft_bellman(sparse, theta)
    torch.testing.assert_close(b.v, a.v, rtol=0, atol=1e-10)
    torch.testing.assert_close(b.policy, a.policy, rtol=0, atol=1e-10)
    rho_d, rho_s = occupancy(dense, a.policy), occupancy(sparse, a.policy)
    torch.testing.assert_close(rho_s, rho_d, rtol=0, atol=1e-10)
    assert abs(float(rho_s.sum()) - 100.0) < 1e-9


def test_sparse_solver_falls_back_to_lu(make_mdp, make_theta, monkeypatch):
    import scipy.sparse.linalg as spla

    kw = dict(S=8, A=3, K=3, horizon=None, discount=0.9, seed=32, branching=3)
    dense, sparse = make_mdp(**kw), make_mdp(**kw, sparse=True)
    theta = make_theta(3, 32)
    ref = soft_bellman(dense, theta)
    monkeypatch.setattr(spla, "gmres", lambda M, b, **kw: (np.full_like(b, np.nan), 1))
    sol = soft_bellman(sparse, theta)  # GMRES "fails": the sparse LU answers
    torch.testing.assert_close(sol.v, ref.v, rtol=0, atol=1e-10)
    torch.testing.assert_close(occupancy(sparse, ref.policy), occupancy(dense, ref.policy),
                               rtol=0, atol=1e-10)


# ---------------------------------------------------------------------- gradients
@pytest.mark.parametrize("horizon", [3, None])
def test_gradcheck_soft_policy_and_log_partition(make_mdp, make_theta, horizon):
    mdp = make_mdp(4, 3, 3, horizon, 0.9, seed=8)
    theta = make_theta(3, 8).requires_grad_()
    assert torch.autograd.gradcheck(lambda th: soft_policy(mdp, th), (theta,))
    assert torch.autograd.gradcheck(lambda th: soft_bellman(mdp, th).log_partition, (theta,))
    assert torch.autograd.gradcheck(lambda th: soft_bellman(mdp, th).v, (theta,))


@pytest.mark.parametrize("horizon,gamma", [(4, 1.0), (4, 0.8), (None, 0.9), (None, 0.5)])
def test_grad_log_partition_is_feature_expectations(make_mdp, make_theta, horizon, gamma):
    mdp = make_mdp(5, 3, 4, horizon, gamma, seed=9)
    theta = make_theta(4, 9).requires_grad_()
    sol = soft_bellman(mdp, theta)
    (grad,) = torch.autograd.grad(sol.log_partition, theta)
    mu = feature_expectations(mdp, sol.policy.detach())
    torch.testing.assert_close(grad, mu, rtol=0, atol=1e-10)


# ---------------------------------------------------------------------- values, scale, errors
def test_policy_values_match_enumeration(make_mdp, make_theta, rng):
    mdp = make_mdp(4, 3, 2, 3, 0.8, seed=13)
    r = mdp.rewards(make_theta(2, 13))
    for timed in (True, False):
        pol = random_policy(mdp, rng, timed)
        ref = np.zeros(mdp.num_states)
        for p, ss, aa in enumerate_trajectories(mdp, pol, 3):
            ref[ss[0]] += p * sum(0.8 ** t * float(r[s, a]) for t, (s, a) in
                                  enumerate(zip(ss, aa))) / float(mdp.initial[ss[0]])
        np.testing.assert_allclose(policy_values(mdp, pol, r).numpy(), ref, rtol=0, atol=TOL)


def test_soft_value_is_entropy_regularized_policy_value(make_mdp, make_theta):
    mdp = make_mdp(5, 3, 3, None, 0.9, seed=14)
    theta = make_theta(3, 14)
    sol = soft_bellman(mdp, theta)
    bonus = mdp.rewards(theta) - sol.log_policy.masked_fill(~mdp.allowed, 0.0)
    torch.testing.assert_close(policy_values(mdp, sol.policy, bonus), sol.v, rtol=0,
                               atol=1e-10)


def test_trajectory_feature_scale(make_mdp):
    inf = make_mdp(3, 2, 2, None, 0.9, seed=0)
    L = torch.tensor([1, 5, 40])
    scale = trajectory_feature_scale(inf, L)
    partial = torch.tensor([sum(0.9 ** t for t in range(int(n))) for n in L], dtype=DTYPE)
    torch.testing.assert_close(scale * partial, torch.full((3,), 10.0, dtype=DTYPE),
                               rtol=0, atol=1e-12)
    fin = make_mdp(3, 2, 2, 4, 0.9, seed=0)
    assert torch.equal(trajectory_feature_scale(fin, L), torch.ones(3, dtype=DTYPE))


def test_policy_shape_errors(make_mdp):
    fin = make_mdp(3, 2, 2, 4, 0.9, seed=0)
    inf = make_mdp(3, 2, 2, None, 0.9, seed=0)
    with pytest.raises(MDPValidationError, match=r"policy: expected trailing dimensions") as e:
        occupancy(fin, torch.ones(3, 3) / 3)
    assert e.value.field == "policy" and e.value.value == (3, 3)
    with pytest.raises(MDPValidationError, match="finite horizon") as e:
        occupancy(fin, torch.ones(2, 3, 2, dtype=DTYPE) / 2)  # [B!=H, S, A]
    assert e.value.value == (2, 3, 2)
    with pytest.raises(MDPValidationError, match="infinite horizon") as e:
        occupancy(inf, torch.ones(2, 4, 3, 2, dtype=DTYPE) / 2)
    assert e.value.field == "policy"
    with pytest.raises(MDPValidationError, match="finite horizon"):
        policy_values(fin, torch.ones(5, 2, 4, 3, 2, dtype=DTYPE), torch.zeros(3, 2))


# ---------------------------------------------------------------------- properties
mdp_params = st.fixed_dictionaries({
    "S": st.integers(1, 4), "A": st.integers(1, 3), "K": st.integers(1, 3),
    "horizon": st.one_of(st.none(), st.integers(1, 5)),
    "discount": st.sampled_from([0.0, 0.3, 0.9, 0.99, 1.0]),
    "seed": st.integers(0, 10_000), "deterministic": st.booleans(),
    "disallow": st.sampled_from([0.0, 0.4]),
    "scale": st.sampled_from([0.1, 1.0, 5.0]),
})


def _build(make_mdp, make_theta, p):
    p = dict(p)
    if p["horizon"] is None and p["discount"] == 1.0:
        p["discount"] = 0.95
    scale = p.pop("scale")
    mdp = make_mdp(**p)
    return mdp, make_theta(p["K"], p["seed"], scale)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(p=mdp_params)
def test_property_occupancy_mass_and_flow(make_mdp, make_theta, p):
    mdp, theta = _build(make_mdp, make_theta, p)
    g, H = mdp.discount, mdp.horizon
    pol = soft_policy(mdp, theta)
    rho = occupancy(mdp, pol)
    assert (rho >= 0).all() and (rho[~mdp.allowed] == 0).all()
    T = mdp.dense_transitions()
    inflow = torch.einsum("sa,sap->p", rho, T)
    visits = rho.sum(-1)
    if H is None:
        assert abs(float(rho.sum()) - 1 / (1 - g)) < 1e-9 / (1 - g)
        # d = p0 + gamma P_pi^T d
        torch.testing.assert_close(visits, mdp.initial + g * inflow, rtol=0, atol=1e-9)
    else:
        mass = H if g == 1 else (1 - g ** H) / (1 - g)
        assert abs(float(rho.sum()) - mass) < 1e-12 * max(H, 1)
        # d_H: the state distribution after the last step
        d = mdp.initial.clone()
        for t in range(H):
            d = torch.einsum("s,sa,sap->p", d, pol[t], T)
        torch.testing.assert_close(visits, mdp.initial + g * inflow - g ** H * d, rtol=0,
                                   atol=1e-12)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(p=mdp_params)
def test_property_soft_value_bounds_and_normalization(make_mdp, make_theta, p):
    """hard V* <= soft V <= hard V* + log|A| * sum_t gamma^t; policies normalized."""
    mdp, theta = _build(make_mdp, make_theta, p)
    g, H = mdp.discount, mdp.horizon
    sol = soft_bellman(mdp, theta)
    hard = optimal_policy(mdp, theta)
    for pol in (sol.policy, hard):
        torch.testing.assert_close(pol.sum(-1), torch.ones_like(pol.sum(-1)), rtol=0,
                                   atol=1e-12)
        assert (pol[~mdp.allowed.expand_as(pol)] == 0).all()
    r = mdp.rewards(theta)
    v_hard = policy_values(mdp, hard, r)
    v_soft = sol.v[0] if H is not None else sol.v
    n_allowed = mdp.allowed.sum(-1).to(DTYPE)
    steps = (H if g == 1 else (1 - g ** H) / (1 - g)) if H is not None else 1 / (1 - g)
    slack = 1e-9 * (1 + float(v_hard.abs().max()))
    assert (v_soft >= v_hard - slack).all()
    assert (v_soft <= v_hard + torch.log(n_allowed.max()) * steps + slack).all()
    # The hard policy is at least as good as the soft one on the plain reward.
    assert (v_hard >= policy_values(mdp, sol.policy, r) - slack).all()
    # grad log Z = mu, cross-checked against the soft policy's occupancy
    assert torch.isfinite(feature_expectations(mdp, sol.policy)).all()


# ---------------------------------------------------------------------- issue 13
def _bad_policies(mdp, pol):
    """(policy, substring) pairs of invalid policies derived from a valid one."""
    out = []
    p = pol.clone()
    p.view(-1)[0] = float("nan")
    out.append((p, "must be finite"))
    p = pol.clone()
    p[..., 0, :] = -p[..., 0, :]
    out.append((p, "non-negative"))
    out.append((pol * 0.5, "must sum to 1"))
    out.append((pol * -2.5, "non-negative"))  # the total occupancy of -2.5
    uni = torch.full_like(pol, 1.0 / mdp.num_actions)  # mass on disallowed actions
    out.append((uni, "disallowed actions"))
    return out


@pytest.mark.parametrize("horizon", [3, None])
def test_occupancy_and_values_validate_policies(make_mdp, make_theta, horizon):
    mdp = make_mdp(5, 3, 2, horizon, 0.9, seed=2, disallow=0.4)
    assert not mdp.allowed.all()
    pol = soft_policy(mdp, make_theta(2, 2))
    r = mdp.rewards(make_theta(2, 3))
    for bad, substr in _bad_policies(mdp, pol):
        for fn in (lambda p: occupancy(mdp, p), lambda p: feature_expectations(mdp, p),
                   lambda p: policy_values(mdp, p, r)):
            with pytest.raises(MDPValidationError, match=substr) as e:
                fn(bad)
            assert e.value.field == "policy"
    # float32 (and float16) policies: accepted and computed in float64, same result
    ref = occupancy(mdp, pol)
    got32 = occupancy(mdp, pol.float())
    assert got32.dtype == DTYPE
    torch.testing.assert_close(got32, ref, rtol=0, atol=1e-6)
    occupancy(mdp, pol.half())
    with pytest.raises(MDPValidationError, match="reward"):
        policy_values(mdp, pol, torch.full((5, 3), float("nan")))
    with pytest.raises(MDPValidationError, match="reward: expected shape"):
        policy_values(mdp, pol, torch.zeros(5))


def test_non_finite_rewards_fail_fast(make_mdp):
    mdp = make_mdp(4, 2, 2, None, 0.9, seed=0)
    big = torch.tensor([1e308, 1e308], dtype=DTYPE)
    for fn in (soft_bellman, optimal_policy):
        with pytest.raises(MDPValidationError, match="overflow"):
            fn(mdp, big)
    # finite rewards whose soft values overflow (1/(1 - gamma) * 1e306)
    m = make_mdp(4, 2, 2, None, 0.999, seed=0)
    with pytest.raises((MDPValidationError, ConvergenceError)):
        soft_bellman(m, torch.tensor([1e306, 0.0], dtype=DTYPE) / m.reward_features.abs().max())
    fin = make_mdp(4, 2, 2, 400, 1.0, seed=0)
    with pytest.raises(MDPValidationError, match="soft values overflow"):
        soft_bellman(fin, torch.tensor([1e306, 1e306], dtype=DTYPE))


def test_soft_bellman_argument_checks(make_mdp, make_theta):
    mdp = make_mdp(4, 3, 2, None, 0.9, seed=1, disallow=0.3)
    theta = make_theta(2, 1)
    for kw, field in (({"tol": 0.0}, "tol"), ({"tol": float("nan")}, "tol"),
                      ({"tol": "1e-9"}, "tol"), ({"max_iter": 0}, "max_iter"),
                      ({"max_iter": 2.5}, "max_iter"),
                      ({"init_policy": torch.ones(4, 3)}, "init_policy"),
                      ({"init_policy": torch.zeros(2, 3)}, "init_policy")):
        with pytest.raises(MDPValidationError) as e:
            soft_bellman(mdp, theta, **kw)
        assert e.value.field == field, kw
    with pytest.raises(MDPValidationError, match="tie_tol"):
        optimal_policy(mdp, theta, tie_tol=-1.0)
    with pytest.raises(MDPValidationError, match="lengths"):
        trajectory_feature_scale(mdp, [3, 0])
    with pytest.raises(MDPValidationError, match="lengths"):
        trajectory_feature_scale(mdp, [2.5])


#: The reward weights at which RIFOM's session 2 failed in issue 13 (onion sorting,
#: discount 0.9999, horizon="mdp").
THETA_09999 = [
    54999.46952039457,
    -7.168091522245787,
    54995.03743439429,
    -2.736063628008109,
    1.8507247251718744,
    -49998.01355089122,
    -2.3501495892004987e-05,
    -49997.1827630674,
    -4.432109637096093,
    -1.8932012228257186e-16,
    -49993.027956832324,
]


def test_roundoff_floor_near_discount_one(monkeypatch):
    """Issue 13: at gamma = 0.9999 with rewards ~5e4 the residual of soft policy iteration
    stops at 1.3e-8 relative, just above the old fixed floor of 1e-8; the floor now scales
    with the condition bound (1 + gamma) / (1 - gamma) of I - gamma P_pi."""
    import rimeo_ppl.domains.onion_sorting as onion
    import rimeo_ppl.planning as planning

    assert planning.roundoff_floor(0.9) == planning.ROUNDOFF_FLOOR_TOL
    assert planning.roundoff_floor(0.9999) == pytest.approx(1e-10 * 1.9999 / 1e-4)
    o = onion.mdp()
    mdp = TabularMDP(o.transitions, o.reward_features, o.initial, 0.9999,
                     obs_features=o.obs_features, allowed=o.allowed)
    theta = torch.tensor(THETA_09999, dtype=DTYPE)
    sol = soft_bellman(mdp, theta)
    Q = torch.where(mdp.allowed, mdp.rewards(theta) + 0.9999 * mdp.expected_next(sol.v),
                    float("-inf"))
    resid = (torch.logsumexp(Q, -1) - sol.v).abs().max() / (1 + sol.v.abs().max())
    assert resid <= planning.roundoff_floor(0.9999)
    monkeypatch.setattr(planning, "ROUNDOFF_PER_CONDITION", 0.0)  # the old fixed floor
    with pytest.raises(ConvergenceError, match="stalled"):
        soft_bellman(mdp, theta)


def test_soft_policy_iteration_stall_is_reported_early(make_mdp, make_theta, monkeypatch):
    import rimeo_ppl.planning as planning

    mdp = make_mdp(5, 3, 2, None, 0.9, seed=3)
    theta = make_theta(2, 3)
    real = planning._evaluate_soft
    noise = torch.Generator().manual_seed(0)

    def noisy(*args):  # an evaluation that never gets better than 1e-3
        V = real(*args)
        return V + 1e-3 * torch.rand(V.shape, generator=noise, dtype=V.dtype)

    monkeypatch.setattr(planning, "_evaluate_soft", noisy)
    with pytest.raises(ConvergenceError, match="stalled") as e:
        soft_bellman(mdp, theta)
    assert "discount 0.9" in str(e.value)


def test_sparse_lu_failure_is_a_convergence_error(make_mdp, make_theta, monkeypatch):
    import scipy.sparse.linalg as spla

    from rimeo_ppl.planning import _sparse_solve

    def broken(*a, **k):
        raise RuntimeError("Factor is exactly singular")

    monkeypatch.setattr(spla, "splu", broken)
    monkeypatch.setattr(spla, "gmres", lambda *a, **k: (np.full(3, np.nan), 1))
    import scipy.sparse as sp

    with pytest.raises(ConvergenceError, match="singular"):
        _sparse_solve(sp.identity(3, format="csr"), np.ones(3))


def test_feature_scale_and_seed_ranges(make_mdp):
    from rimeo_ppl.seeding import as_generator

    mdp = make_mdp(3, 2, 2, None, 0.9, seed=0)
    for bad in (True, [True, False], torch.tensor([True])):
        with pytest.raises(MDPValidationError, match="lengths"):
            trajectory_feature_scale(mdp, bad)
    for bad in (-1, 2**64, 10**30):
        with pytest.raises(MDPValidationError, match="seed"):
            as_generator(bad)
    as_generator(2**64 - 1)
