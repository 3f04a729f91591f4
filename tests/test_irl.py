"""Tests of rimeo_ppl.irl: MaxEnt IRL recovers feature expectations and (when identifiable)
the reward weights."""

from __future__ import annotations

import pytest
import torch

from rimeo_ppl.data import DataValidationError, Trajectory
from rimeo_ppl.irl import empirical_feature_expectations, maxent_irl
from rimeo_ppl.mdp import DTYPE, MDPValidationError, rollout
from rimeo_ppl.planning import (
    feature_expectations,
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
    res = maxent_irl(mdp, trajs, l2=0)
    assert res.converged and res.error <= 1e-6
    torch.testing.assert_close(res.target, phi_hat, rtol=0, atol=0)
    torch.testing.assert_close(feature_expectations(mdp, res.policy), phi_hat, rtol=0,
                               atol=1e-6)
    # the same from a tuple of trajectories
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
    # an init as a list and from a nearby point
    near = maxent_irl(mdp, target, init=(cold.theta + 0.05).tolist(), l2=0)
    assert near.converged and near.iterations < cold.iterations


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
