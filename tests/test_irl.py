"""Tests of rimeo_ppl.irl: MaxEnt IRL recovers feature expectations and (when identifiable)
the reward weights."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
import torch

from rimeo_ppl.data import DataValidationError, Trajectory, rollout
from rimeo_ppl.errors import (
    ConvergenceError,
    ConvergenceWarning,
    DemonstrationHorizonWarning,
    RegularizedFitWarning,
    RimeoWarning,
    UnattainableTargetError,
)
from rimeo_ppl.irl import (
    _ridge_ladder,
    attainable_distance,
    empirical_feature_expectations,
    maxent_irl,
)
from rimeo_ppl.mdp import DTYPE, MDPValidationError, TabularMDP
from rimeo_ppl.planning import (
    feature_expectations,
    optimal_policy,
    soft_bellman,
    soft_policy,
    trajectory_feature_scale,
)


@pytest.mark.parametrize("horizon,gamma,seed", [(5, 1.0, 0), (4, 0.9, 1), (None, 0.9, 2),
                                                (None, 0.6, 3)])
def test_recovers_feature_expectations_of_known_theta(make_mdp, make_theta, horizon, gamma,
                                                      seed):
    mdp = make_mdp(6, 3, 3, horizon, gamma, seed)
    theta_true = make_theta(3, seed)
    target = feature_expectations(mdp, soft_policy(mdp, theta_true))
    res = maxent_irl(mdp, target, l2=0)  # exact matching
    assert res.converged and res.grad_norm <= 1e-8  # the default tol
    assert res.error <= 1e-6
    torch.testing.assert_close(res.feature_expectations, target, rtol=0, atol=1e-6)
    torch.testing.assert_close(feature_expectations(mdp, res.policy), target, rtol=0,
                               atol=1e-6)
    torch.testing.assert_close(res.target, target, rtol=0, atol=0)
    # Random Gaussian features: the dual is strictly concave, theta is identified.
    torch.testing.assert_close(res.theta, theta_true, rtol=0, atol=1e-4)
    sol = soft_bellman(mdp, res.theta)
    assert res.objective == pytest.approx(float(sol.log_partition - res.theta @ target),
                                          abs=1e-12)
    assert res.objective <= float(soft_bellman(mdp, torch.zeros(3, dtype=DTYPE))
                                  .log_partition) + 1e-12
    assert res.iterations >= 1 and res.function_evals >= res.iterations
    assert res.theta.shape == (3,) and res.policy.shape == sol.policy.shape


@pytest.mark.parametrize("horizon,gamma", [(6, 0.95), (None, 0.8)])
def test_recovers_empirical_features_from_trajectories(make_mdp, make_theta, horizon, gamma):
    mdp = make_mdp(6, 3, 3, horizon, gamma, seed=5)
    theta_true = make_theta(3, 5)
    pol = soft_policy(mdp, theta_true)
    trajs = rollout(mdp, pol, 300, 6, torch.Generator().manual_seed(0))
    phi_hat = empirical_feature_expectations(mdp, trajs)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        res = maxent_irl(mdp, trajs, l2=0)
    # 6-step demonstrations cover 74% of the discounted mass at gamma 0.8: flagged
    assert [w.category for w in record] == ([DemonstrationHorizonWarning] if horizon is None
                                            else [])
    assert res.converged and res.error <= 1e-6
    torch.testing.assert_close(res.target, phi_hat, rtol=0, atol=0)
    torch.testing.assert_close(feature_expectations(mdp, res.policy), phi_hat, rtol=0,
                               atol=1e-6)
    # the same from a tuple of trajectories
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DemonstrationHorizonWarning)
        res2 = maxent_irl(mdp, tuple(trajs), l2=0)
    torch.testing.assert_close(res2.theta, res.theta, rtol=0, atol=1e-8)


def test_empirical_feature_expectations(make_mdp):
    fin = make_mdp(4, 2, 2, 3, 0.5, seed=6, disallow=0.0)
    inf = make_mdp(4, 2, 2, None, 0.5, seed=6, disallow=0.0)
    trajs = [Trajectory([0, 1, 2], [1, 0, 1]), Trajectory([3], [0])]
    for mdp in (fin, inf):
        phi = mdp.reward_features
        f0 = phi[0, 1] + 0.5 * phi[1, 0] + 0.25 * phi[2, 1]
        f1 = phi[3, 0]
        scale = trajectory_feature_scale(mdp, [3, 1])
        expected = (scale[0] * f0 + scale[1] * f1) / 2
        torch.testing.assert_close(empirical_feature_expectations(mdp, trajs), expected,
                                   rtol=0, atol=1e-15)
    # infinite horizon: a length-L prefix is rescaled to the 1/(1-gamma) mass
    torch.testing.assert_close(trajectory_feature_scale(inf, [3, 1]),
                               torch.tensor([2 / 1.75, 2.0], dtype=DTYPE), rtol=0, atol=1e-15)
    with pytest.raises(DataValidationError, match="out of range"):
        empirical_feature_expectations(fin, [Trajectory([4], [0])])


@pytest.mark.parametrize("horizon", [4, None])
def test_warm_start(make_mdp, make_theta, horizon):
    mdp = make_mdp(5, 3, 3, horizon, 0.9, seed=7)
    target = feature_expectations(mdp, soft_policy(mdp, make_theta(3, 7)))
    cold = maxent_irl(mdp, target, l2=0)
    warm = maxent_irl(mdp, target, init=cold.theta, l2=0)
    assert warm.converged and warm.error <= 1e-6
    assert warm.iterations <= 1 < cold.iterations
    assert warm.function_evals < cold.function_evals
    torch.testing.assert_close(warm.theta, cold.theta, rtol=0, atol=1e-7)
    # an init as a list, from a nearby point: the same solution (fewer iterations is not
    # guaranteed from a perturbed start: on some machines' rounding L-BFGS takes as many)
    near = maxent_irl(mdp, target, init=(cold.theta + 0.05).tolist(), l2=0)
    assert near.converged
    torch.testing.assert_close(near.theta, cold.theta, rtol=0, atol=1e-6)


def test_l2_regularized_stationarity(make_mdp, make_theta):
    mdp = make_mdp(5, 3, 3, None, 0.9, seed=8)
    target = feature_expectations(mdp, soft_policy(mdp, make_theta(3, 8, scale=2.0)))
    res = maxent_irl(mdp, target, l2=0.5)
    assert res.converged
    # gradient of the ridge dual: mu - phi_hat + l2 theta = 0
    torch.testing.assert_close(res.feature_expectations - target + 0.5 * res.theta,
                               torch.zeros(3, dtype=DTYPE), rtol=0, atol=1e-7)
    assert res.error > 1e-3  # the ridge term keeps it away from exact matching
    # a stronger ridge shrinks theta
    assert res.theta.norm() < maxent_irl(mdp, target, l2=0.01).theta.norm()


def test_irl_errors(make_mdp):
    mdp = make_mdp(4, 2, 3, 3, 0.9, seed=9)
    with pytest.raises(MDPValidationError, match="expected shape \\[3\\]") as e:
        maxent_irl(mdp, torch.zeros(2))
    assert e.value.field == "target_features" and e.value.value == (2,)
    with pytest.raises(MDPValidationError, match="must be finite") as e:
        maxent_irl(mdp, [0.0, float("nan"), 1.0])
    assert e.value.field == "target_features"
    with pytest.raises(MDPValidationError, match="init: expected shape \\[3\\]") as e:
        maxent_irl(mdp, torch.zeros(3), init=torch.zeros(2, 3))
    assert e.value.value == (2, 3)
    with pytest.raises(MDPValidationError) as e:
        maxent_irl(mdp, torch.zeros(3), init=torch.zeros(4))
    assert e.value.field == "theta"
    with pytest.raises(DataValidationError) as e:
        maxent_irl(mdp, [Trajectory([0, 5], [0, 0])])
    assert e.value.field == "trajectories[0].states" and e.value.index == 1
    assert e.value.value == 5


# ---------------------------------------------------------------------- issue 13
def _world32(horizon, seed=0):
    """32 states, 4 deterministic actions, 5 Gaussian features (the issue's new domain)."""
    rng = np.random.default_rng(seed)
    T = np.zeros((32, 4, 32))
    T[np.arange(32)[:, None], np.arange(4)[None, :], rng.integers(32, size=(32, 4))] = 1.0
    return TabularMDP(T, rng.normal(size=(32, 4, 5)), rng.dirichlet(np.ones(32)), 0.95,
                      horizon)


def _grid(n, seed=0):
    """An n x n gridworld (4 moves); feature 0 marks the goal corner, 1-3 random regions."""
    rng = np.random.default_rng(seed)
    S = n * n
    T = np.zeros((S, 4, S))
    for s in range(S):
        r, c = divmod(s, n)
        for a, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
            T[s, a, min(max(r + dr, 0), n - 1) * n + min(max(c + dc, 0), n - 1)] = 1.0
    phi = np.zeros((S, 4, 4))
    phi[S - 1, :, 0] = 1.0
    for k in range(1, 4):
        phi[rng.random(S) < 0.3, :, k] = 1.0
    p0 = np.zeros(S)
    p0[:n] = 1.0 / n
    return TabularMDP(T, phi, p0, 0.95, None)


def _no_library_warnings(record):
    return [w for w in record if issubclass(w.category, RimeoWarning)] == []


@pytest.mark.parametrize("N", [2, 20])
def test_default_converges_on_noise_free_deterministic_demonstrations(N):
    mdp = _world32(6)
    expert = optimal_policy(mdp, torch.as_tensor(np.random.default_rng(1).normal(size=5)))
    trajs = rollout(mdp, expert, N, 6, 0)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        res = maxent_irl(mdp, trajs)
    assert res.converged and _no_library_warnings(record)
    # exact matching converges here (the default tries it first): no ridge, no bias
    assert res.l2 == 0.0 and res.error < 1e-6 and res.iterations < 100
    # the fit explains the expert's actions far better than the uniform policy
    pi, uniform = res.policy, 1.0 / mdp.allowed.sum(-1)
    ll = sum(float(pi[t, s, a].log()) for tr in trajs for t, (s, a) in enumerate(tr.pairs()))
    ll0 = sum(float(uniform[s].log()) for tr in trajs for s, _ in tr.pairs())
    assert ll > ll0 + 0.5 * abs(ll0)


def test_default_converges_when_a_feature_is_never_visited():
    mdp = _grid(10)
    expert = optimal_policy(mdp, torch.tensor([-5.0, -1.0, 0.5, 0.2], dtype=DTYPE))
    trajs = rollout(mdp, expert, 20, 20, 0)
    assert all(float(mdp.reward_features[t.states, t.actions, 0].sum()) == 0 for t in trajs)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("ignore", DemonstrationHorizonWarning)
        res = maxent_irl(mdp, trajs)
    assert res.converged and torch.isfinite(res.theta).all()
    assert float(res.target[0]) == 0 and float(res.feature_expectations[0]) < 1e-3


def test_unattainable_targets_are_refused():
    mdp = _world32(6)
    mu = feature_expectations(mdp, soft_policy(mdp, torch.ones(5, dtype=DTYPE)))
    for l2 in (None, 0):  # the 10 mu: outside every feature's range (no LP)
        with pytest.raises(UnattainableTargetError, match="outside") as e:
            maxent_irl(mdp, 10 * mu, l2=l2)
        assert e.value.field == "target_features" and e.value.distance > 1
    # inside every feature's range but not jointly attainable: two copies of one feature
    phi = torch.cat([mdp.reward_features, mdp.reward_features[..., :1]], -1)
    dup = TabularMDP(mdp.transitions, phi, mdp.initial, mdp.discount, mdp.horizon)
    lo, hi = 6 * phi[..., 0].min(), 6 * phi[..., 0].max()  # the range of feature 0
    target = torch.cat([mu, mu[:1]])
    target[0], target[5] = lo + 0.1, hi - 0.1
    with pytest.raises(UnattainableTargetError, match="sup-distance") as e:
        maxent_irl(dup, target)
    half = float(hi - lo - 0.2) / 2  # halfway between the copies
    assert e.value.distance == pytest.approx(half, abs=1e-6)
    assert abs(float(e.value.nearest[0] - e.value.nearest[5])) < 1e-6
    # an explicit ridge solves the relaxed problem instead, whatever the target
    res = maxent_irl(mdp, 10 * mu, l2=0.05)
    assert res.converged and res.error > 1 and torch.isfinite(res.theta).all()


def _start_only(horizon):
    """State 0 is only a start state (p0 = 1/2), feature 0 its indicator: every policy has
    mu_0 = 1/2, whatever it does."""
    T = np.zeros((3, 2, 3))
    T[:, 0, 1] = T[:, 1, 2] = 1.0
    phi = np.zeros((3, 2, 2))
    phi[0, :, 0] = 1.0
    phi[2, :, 1] = 1.0
    return TabularMDP(T, phi, [0.5, 0.5, 0.0], 0.9, horizon)


def test_demonstrations_off_p0_exact_matching_vs_the_default():
    mdp = _start_only(3)
    trajs = [Trajectory([0, 1, 2], [0, 1, 1]), Trajectory([0, 2, 2], [1, 1, 0])]
    with pytest.raises(UnattainableTargetError, match="l2 > 0") as e:
        maxent_irl(mdp, trajs, l2=0)  # exact matching is impossible: mu_0 is 1/2, not 1
    assert e.value.distance == pytest.approx(0.5, abs=1e-7)
    with pytest.warns(RegularizedFitWarning, match=r"outside .* 0\.5.*l2 = 1e-0"):
        res = maxent_irl(mdp, trajs)  # the default: exact fails, the smallest ridge that works
    assert res.converged and res.error >= 0.5 - 1e-9  # no policy does better
    assert float(res.feature_expectations[0]) == pytest.approx(0.5)
    assert res.attainable_distance == pytest.approx(0.5, abs=1e-7)
    assert 0 < res.l2 <= 1e-3 and res.l2 in _ridge_ladder(1.0)


def test_extreme_targets_never_crash_inside_the_line_search():
    mdp = _world32(None)
    mu = feature_expectations(mdp, soft_policy(mdp, torch.ones(5, dtype=DTYPE)))
    for target, l2 in ((1e6 * mu, 0), (1e6 * mu, None), (3 * mu, 0), (3 * mu, 1e-12)):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                res = maxent_irl(mdp, target, l2=l2, max_iter=60)
        except (UnattainableTargetError, ConvergenceError):
            continue
        assert torch.isfinite(res.theta).all()


def test_short_demonstrations_on_an_infinite_horizon_are_flagged():
    mdp = _world32(None)
    expert = optimal_policy(mdp, torch.as_tensor(np.random.default_rng(1).normal(size=5)))
    trajs = rollout(mdp, expert, 20, 6, 0)
    with pytest.warns(DemonstrationHorizonWarning, match=r"mdp.with_horizon\(6\)"):
        maxent_irl(mdp, trajs)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        res = maxent_irl(mdp.with_horizon(6), trajs)
    assert res.converged and _no_library_warnings(record)
    # the hint is part of the refusal too
    with pytest.raises(UnattainableTargetError, match=r"with_horizon\(3\)"), \
            pytest.warns(DemonstrationHorizonWarning):
        maxent_irl(_start_only(None), [Trajectory([0, 1, 2], [0, 1, 1])] * 2, l2=0)


@pytest.mark.parametrize("max_iter", [1, 2, 5, 12])
def test_max_iter_caps_the_whole_solve(make_mdp, make_theta, max_iter):
    mdp = make_mdp(6, 3, 3, None, 0.9, seed=1)
    target = feature_expectations(mdp, soft_policy(mdp, make_theta(3, 1, scale=3.0)))
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        res = maxent_irl(mdp, target, l2=0, max_iter=max_iter)
    assert res.iterations <= max_iter
    assert res.function_evals <= 2 * max_iter + (2 * 3 + 1) * max_iter
    if not res.converged:
        assert any(issubclass(w.category, ConvergenceWarning) for w in record)
    full = maxent_irl(mdp, target, l2=0)
    assert full.converged and full.iterations > 5  # the small caps do bind


def test_convergence_warning_whenever_not_converged(make_mdp, make_theta):
    mdp = make_mdp(6, 3, 3, 4, 0.9, seed=2)
    target = feature_expectations(mdp, soft_policy(mdp, make_theta(3, 2, scale=3.0)))
    with pytest.warns(ConvergenceWarning, match="raise max_iter") as record:
        res = maxent_irl(mdp, target, l2=0, max_iter=2)
    assert not res.converged and len(record) == 1
    assert res.iterations == 2 and res.function_evals <= 4  # no Newton polish past the cap


def _brute_force_distance(mdp, target):
    """Distance to the convex hull of the feature expectations of every deterministic
    time-indexed policy (the vertices of the attainable set), by an LP over mixtures."""
    from scipy.optimize import linprog

    S, A, H = mdp.num_states, mdp.num_actions, mdp.horizon
    vertices = []
    for choice in itertools.product(range(A), repeat=S * H):
        pol = torch.zeros(H, S, A, dtype=DTYPE)
        pol.view(H * S, A)[torch.arange(H * S), torch.tensor(choice)] = 1.0
        vertices.append(feature_expectations(mdp, pol).numpy())
    V = np.array(vertices)  # [n, K]
    n, K = V.shape
    c = np.zeros(n + 1)
    c[-1] = 1.0
    A_ub = np.block([[V.T, -np.ones((K, 1))], [-V.T, -np.ones((K, 1))]])
    b_ub = np.concatenate([target, -target])
    A_eq = np.concatenate([np.ones(n), [0.0]])[None]
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=[1.0], bounds=(0, None))
    return res.x[-1]


@pytest.mark.parametrize("horizon", [2, None])
def test_attainable_distance_matches_brute_force(make_mdp, horizon):
    rng = np.random.default_rng(7)
    mdp = make_mdp(3, 2, 2, 2, 0.8, seed=7, disallow=0.0)
    if horizon is None:  # the infinite horizon: compare with a long finite one
        inf = make_mdp(3, 2, 2, None, 0.5, seed=7, disallow=0.0)
    for _ in range(4):
        target = rng.normal(size=2) * 2
        d = attainable_distance(mdp, target).distance
        assert d == pytest.approx(_brute_force_distance(mdp, target), abs=1e-7)
    if horizon is None:
        mu = feature_expectations(inf, soft_policy(inf, torch.tensor([0.3, -0.2])))
        assert attainable_distance(inf, mu).distance < 1e-7
        assert attainable_distance(inf, mu * 5 + 10).distance > 1


def test_maxent_irl_argument_checks(make_mdp):
    mdp = make_mdp(4, 2, 3, 3, 0.9, seed=9)
    t = torch.zeros(3, dtype=DTYPE) + 0.5
    for kw, field in (({"l2": -1.0}, "l2"), ({"l2": float("nan")}, "l2"),
                      ({"l2": "0.1"}, "l2"), ({"tol": 0.0}, "tol"), ({"tol": -1}, "tol"),
                      ({"max_iter": 0}, "max_iter"), ({"max_iter": 2.5}, "max_iter"),
                      ({"history_size": 0}, "history_size"),
                      ({"init": [float("nan")] * 3}, "theta")):
        with pytest.raises(MDPValidationError) as e:
            maxent_irl(mdp, t, **kw)
        assert e.value.field == field, kw
    with pytest.raises(DataValidationError, match="got one trajectory"):
        maxent_irl(mdp, Trajectory([0], [0]))
    with pytest.raises(MDPValidationError, match="target_features"):
        maxent_irl(mdp, [])
    with pytest.raises(DataValidationError, match="expected a Trajectory"):
        maxent_irl(mdp, [Trajectory([0], [0]), 3])
    with pytest.raises(MDPValidationError, match="mdp"):
        maxent_irl(None, t)


# ---------------------------------------------------------------------- exact by default
def _random15(seed, horizon):
    """A random 15-state, 4-action MDP (sparse random dynamics, 5 Gaussian features)."""
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.full(15, 0.3), size=(15, 4))
    return TabularMDP(T, rng.normal(size=(15, 4, 5)), rng.dirichlet(np.ones(15)), 0.9,
                      horizon)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("horizon", [None, 8])
def test_default_matches_an_attainable_target_exactly(seed, horizon):
    mdp = _random15(seed, horizon)
    theta = torch.as_tensor(np.random.default_rng(100 + seed).normal(size=5))
    target = feature_expectations(mdp, soft_policy(mdp, theta))  # a random soft policy
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        res = maxent_irl(mdp, target)
    assert _no_library_warnings(record) and res.converged and res.l2 == 0.0
    assert res.error <= 1e-6
    # the MaxEnt solution is the soft policy itself (identifiable: 5 generic features)
    torch.testing.assert_close(res.policy, soft_policy(mdp, theta), rtol=0, atol=1e-5)


def _reasonable_mdp(discount):
    """imitation 1.0.1's ``ReasonableMDP`` (tests/algorithms/test_mce_irl.py): 5 states,
    3 actions, horizon 20, a linear reward of the 8-dimensional state observations."""
    obs = np.array([[3, -5, -1, -1, -4, 5, 3, 0], [4, -4, 2, 2, -4, -1, -2, -2],
                    [3, -1, 5, -1, 0, 2, -5, 2], [-5, -1, 4, 1, 4, 1, 5, 3],
                    [2, -5, 1, -5, 1, 4, 4, -3]], dtype=float)
    T = np.zeros((5, 3, 5))
    T[0] = [[0, 0.9, 0.1, 0, 0], [0, 0, 0, 1, 0], [0, 0.1, 0.9, 0, 0]]
    T[1] = T[2] = [[0, 0, 0, 0.05, 0.95], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]]
    T[3, :, 4] = 1.0
    T[4, :, 0] = 1.0
    reward = np.array([1.0, 2.0, 2.0, -20.0, 3.0])
    p0 = [0.5, 0, 0, 0, 0.5]
    phi = np.repeat(obs[:, None, :], 3, axis=1)
    expert_mdp = TabularMDP(T, np.repeat(reward[:, None, None], 3, axis=1), p0, discount, 20)
    return TabularMDP(T, phi, p0, discount, 20), expert_mdp


@pytest.mark.parametrize("discount", [0.0, 0.5, 0.9, 0.99, 1.0])
def test_imitation_mce_irl_reasonable_mdp_occupancies_match(discount):
    """imitation's check: the learned policy's state occupancy matches the demonstrator's
    (the soft-optimal policy of the true reward) to 1e-3; here with the defaults."""
    from rimeo_ppl.planning import occupancy

    mdp, expert_mdp = _reasonable_mdp(discount)
    expert = soft_policy(expert_mdp, torch.ones(1, dtype=DTYPE))
    D = occupancy(mdp, expert).sum(-1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RimeoWarning)
        res = maxent_irl(mdp, feature_expectations(mdp, expert))
    np.testing.assert_allclose(occupancy(mdp, res.policy).sum(-1), D, atol=1e-3, rtol=1e-3)
    assert res.error <= 1e-6 and torch.isfinite(res.theta).all()
    assert float(res.theta.abs().max()) < 1000  # imitation's "non-insane norm"


def _random_transition_mdp(i, discount):
    """seals' ``RandomTransitionEnv`` as imitation's tests size it (case ``i``): 4 (i + 3)
    states, i + 2 actions (at least 4 when deterministic), i + 1 successors per pair and
    as many start states, horizon 5 (i + 1); random observations (i even) or one-hot."""
    rng = np.random.default_rng(i)
    S, A, branch, H = 4 * (i + 3), i + 2, i + 1, 5 * (i + 1)
    if branch == 1:
        A = min(S, max(A, 4))
    T = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            nxt = rng.choice(S, size=branch, replace=False)
            T[s, a, nxt] = rng.dirichlet(np.ones(branch))
    obs = rng.normal(size=(S, (i * 3 + 4) ** 2 + i)) if i % 2 == 0 else np.eye(S)
    p0 = np.zeros(S)
    p0[rng.choice(S, size=branch, replace=False)] = rng.dirichlet(np.ones(branch))
    reward = rng.normal(size=S)
    phi = np.repeat(obs[:, None, :], A, axis=1)
    return (TabularMDP(T, phi, p0, discount, H),
            TabularMDP(T, np.repeat(reward[:, None, None], A, axis=1), p0, discount, H))


@pytest.mark.parametrize("i", range(3))
@pytest.mark.parametrize("discount", [0.0, 0.5, 0.9, 0.99, 1.0])
def test_imitation_random_mdps_occupancies_match(i, discount):
    from rimeo_ppl.planning import occupancy

    mdp, expert_mdp = _random_transition_mdp(i, discount)
    expert = soft_policy(expert_mdp, torch.ones(1, dtype=DTYPE))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RimeoWarning)
        res = maxent_irl(mdp, feature_expectations(mdp, expert))
    np.testing.assert_allclose(occupancy(mdp, res.policy).sum(-1),
                               occupancy(mdp, expert).sum(-1), atol=1e-3, rtol=1e-3)
    assert res.error <= 1e-6
