"""The posterior bundle (Eq. 9, MAP, expected counts) and its chunked statistics."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from eq6_reference import brute_obs_matrix

from rimeo_ppl.data import DataValidationError, Trajectory, observed_batch
from rimeo_ppl.inference.posterior import (
    ground_truth_posterior,
    log_likelihood,
    posterior_statistics,
)
from rimeo_ppl.models.observation import FeatureNoise, Perfect
from rimeo_ppl.models.pair_hmm import pair_hmm
from rimeo_ppl.planning import trajectory_feature_scale

from .test_forward_backward import brute_force, observe, random_mdp, random_policy

TOL = 1e-10
REL = [0.8, 0.7, 0.9]


def case(horizon, seed=3, lengths=(4, 2, 3, 1)):
    mdp = random_mdp(seed=seed, horizon=horizon)
    policy = random_policy(mdp, seed)
    O = brute_obs_matrix(mdp, REL)
    return mdp, policy, O, observe(mdp, policy, O, list(lengths), seed=seed)


@pytest.mark.parametrize("horizon", [None, 4])
def test_feature_expectations_map_and_counts_match_brute_force(horizon):
    mdp, policy, O, trajs = case(horizon)
    post = ground_truth_posterior(mdp, policy, FeatureNoise(reliability=REL), trajs)
    fe = post.feature_expectations()
    phi = mdp.reward_features[mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]]
    counts = torch.zeros(4, mdp.num_states, mdp.num_actions, dtype=torch.float64)
    for n, tr in enumerate(trajs):
        L = len(tr)
        _, marg = brute_force(mdp, policy, O, tr)
        disc = mdp.discount ** torch.arange(L, dtype=torch.float64)
        ref = (disc[:, None] * (marg @ phi)).sum(0) * trajectory_feature_scale(mdp, [L])[0]
        torch.testing.assert_close(fe.per_trajectory[n], ref, rtol=0, atol=TOL)
        assert torch.equal(post.map_pairs()[n, :L], marg.argmax(-1))
        vp = mdp.valid_pairs
        counts[:L, vp[:, 0], vp[:, 1]] += marg
    torch.testing.assert_close(fe.mean, fe.per_trajectory.mean(0))
    torch.testing.assert_close(post.expected_counts(), counts, rtol=0, atol=TOL)
    assert post.expected_counts(6).shape == (6, mdp.num_states, mdp.num_actions)
    m = post.marginals
    assert torch.all(m[:, :, ~mdp.allowed] == 0)
    assert torch.equal(m[:, :, mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]],
                       post.pair_marginals)


def test_sampled_feature_expectations_agree_with_exact():
    mdp, policy, _, trajs = case(4, seed=17)
    post = ground_truth_posterior(mdp, policy, FeatureNoise(reliability=REL), trajs)
    exact = post.feature_expectations()
    est = post.sampled_feature_expectations(20000, seed=2)
    assert est.num_samples == 20000 and exact.num_samples is None
    z = (est.mean - exact.mean).abs() / est.standard_error
    assert torch.all(z < 4.5), z


def test_chunked_statistics_equal_the_whole_batch():
    mdp, policy, _, trajs = case(None, seed=5, lengths=(4, 2, 3, 1, 4, 2, 3))
    hmm = pair_hmm(mdp, policy, FeatureNoise(reliability=REL))
    batch = observed_batch(mdp, trajs)
    whole = ground_truth_posterior(mdp, policy, FeatureNoise(reliability=REL), trajs)
    stats = {"fe": lambda p: p.feature_expectations().per_trajectory,
             "g": lambda p: p.map_pairs(), "counts": lambda p: p.expected_counts(4)[None]}
    for chunk in (1, 2 * 4 * mdp.num_pairs, 10**9):
        out = posterior_statistics(hmm, batch, stats, chunk_elements=chunk)
        torch.testing.assert_close(out["log_likelihood"], whole.log_likelihood, rtol=0,
                                   atol=1e-12)
        torch.testing.assert_close(out["fe"], whole.feature_expectations().per_trajectory,
                                   rtol=0, atol=1e-12)
        g = whole.map_pairs()
        for n, L in enumerate(batch.lengths.tolist()):
            assert torch.equal(out["g"][n, :L], g[n, :L])
        torch.testing.assert_close(out["counts"].sum(0), whole.expected_counts(), rtol=0,
                                   atol=1e-12)
        torch.testing.assert_close(log_likelihood(hmm, batch, chunk_elements=chunk),
                                   whole.log_likelihood, rtol=0, atol=1e-12)


def test_errors_name_the_trajectory_of_the_whole_batch():
    mdp, policy, _, trajs = case(None, seed=3)
    T = mdp.dense_transitions()
    vp, P = mdp.valid_pairs, mdp.num_pairs
    p, q = next((p, q) for p in range(P) for q in range(P)
                if T[vp[p, 0], vp[p, 1], vp[q, 0]] == 0 and mdp.initial[vp[p, 0]] > 0)
    imp = Trajectory([int(vp[p, 0]), int(vp[q, 0])], [int(vp[p, 1]), int(vp[q, 1])])
    hmm = pair_hmm(mdp, policy, Perfect())
    good = [Trajectory(t.states[:1], t.actions[:1]) for t in mdp.rollout(
        policy, 3, 1, seed=torch.Generator().manual_seed(1))]
    batch = observed_batch(mdp, good + [imp])
    with pytest.raises(DataValidationError, match=r"trajectories\[3\]"):
        posterior_statistics(hmm, batch, {}, chunk_elements=1)
    s, a = (int(i) for i in (~mdp.allowed).nonzero()[0])
    with pytest.raises(DataValidationError, match=r"trajectories\[1\]") as e:
        ground_truth_posterior(mdp, policy, Perfect(), [good[0], Trajectory([0, s], [0, a])])
    assert e.value.index == 1
    with pytest.raises(DataValidationError, match="statistics"):
        posterior_statistics(hmm, batch, {"log_likelihood": lambda p: p.log_likelihood})
    fmdp = random_mdp(seed=3, horizon=4)
    with pytest.raises(DataValidationError, match="horizon"):
        ground_truth_posterior(fmdp, random_policy(fmdp), Perfect(),
                               [Trajectory([0] * 5, [0] * 5)])
    assert np.isfinite(float(ground_truth_posterior(mdp, policy, FeatureNoise(
        reliability=REL), trajs).log_likelihood.sum()))


def test_the_policy_is_validated():
    """Rows summing to 2, mass on a disallowed action, other shapes: refused, naming the
    entry (ground_truth_posterior and everything built on pair_hmm)."""
    from rimeo_ppl.mdp import MDPValidationError

    mdp, policy, O, obs = case(None)
    model = FeatureNoise(reliability=REL)
    assert not mdp.allowed.all()
    s, a = (int(i) for i in (~mdp.allowed).nonzero()[0])
    off = policy.clone()
    off[s, a] = 0.25
    off[s] /= off[s].sum()  # still sums to 1, but with mass on a disallowed action
    bad = {"rows summing to 2": (2 * policy, "sum to 1"),
           "disallowed mass": (off, "disallowed"),
           "nan": (torch.where(torch.ones_like(policy, dtype=torch.bool).triu(),
                               torch.nan, policy), "finite"),
           "negative": (policy - 2 * policy * (policy > 0.3), "non-negative"),
           "1-D": (policy[0], "expected"), "4-D": (policy[None, None], "expected"),
           "[S, A + 1]": (torch.cat([policy, policy[:, :1]], 1), "expected"),
           "strings": ([["a"]], "non-numeric")}
    for name, (pol, match) in bad.items():
        with pytest.raises(MDPValidationError, match=match) as e:
            ground_truth_posterior(mdp, pol, model, obs)
        assert e.value.field == "policy", name
    timed = policy.expand(3, -1, -1).clone()
    timed[1] *= 1.5
    with pytest.raises(MDPValidationError, match="sum to 1") as e:
        ground_truth_posterior(mdp, timed, model, obs)
    assert e.value.index[0] == 1  # names the step
    # within PROB_TOL: accepted
    ground_truth_posterior(mdp, policy * (1 + 1e-9), model, obs)
