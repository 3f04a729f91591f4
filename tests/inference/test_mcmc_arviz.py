"""MCMCResult.to_arviz: groups, shapes, names, and the pointwise log-likelihood against a
brute-force sum over every ground truth (loops, no library code)."""

import itertools
import warnings

import numpy as np
import pytest
import torch
from eq6_reference import brute_obs_matrix

from rimeo_ppl.data import NoisyTrajectory
from rimeo_ppl.inference.mcmc import run_mcmc
from rimeo_ppl.mdp import TabularMDP
from rimeo_ppl.models.program import default_theta_prior
from rimeo_ppl.planning import soft_policy

D = torch.float64


def tiny():
    g = torch.Generator().manual_seed(3)
    T = torch.rand(3, 2, 3, generator=g, dtype=D) + 0.1
    T /= T.sum(-1, keepdim=True)
    psi = torch.tensor([[[0, 0], [1, 0]], [[0, 1], [1, 1]], [[1, 1], [0, 1]]], dtype=D)
    mdp = TabularMDP(T, torch.rand(3, 2, 2, generator=g, dtype=D), [0.5, 0.3, 0.2], 0.9,
                     obs_features=psi, obs_feature_names=["f0", "f1"],
                     reward_feature_names=["r0", "r1"])
    vp = mdp.valid_pairs
    obs = [NoisyTrajectory(vp[p, 0], vp[p, 1], torch.full((len(p),), 0.9, dtype=D))
           for p in (torch.tensor(x) for x in ([0, 3, 5], [2, 2], [4]))]
    return mdp, obs


def brute_loglik(mdp, theta, rel, traj):
    vp = mdp.valid_pairs.tolist()
    o = [vp.index([s, a]) for s, a in zip(traj.states.tolist(), traj.actions.tolist())]
    pol = soft_policy(mdp, theta).numpy()
    Tm, p0, O = mdp.transitions.numpy(), mdp.initial.numpy(), brute_obs_matrix(mdp, rel)
    total = 0.0
    for seq in itertools.product(range(len(vp)), repeat=len(o)):
        s, a = vp[seq[0]]
        pr = p0[s] * pol[s, a] * O[seq[0], o[0]]
        for t in range(1, len(o)):
            s2, a2 = vp[seq[t]]
            pr *= Tm[s, a, s2] * pol[s2, a2] * O[seq[t], o[t]]
            s, a = s2, a2
        total += pr
    return np.log(total)


def test_to_arviz_groups_and_pointwise_log_likelihood():
    az = pytest.importorskip("arviz")
    mdp, obs = tiny()
    theta = torch.tensor([0.5, -1.0], dtype=D)
    res = run_mcmc(mdp, obs, theta=theta, num_samples=6, warmup_steps=6, num_chains=2,
                   seed=0, max_tree_depth=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata = res.to_arviz(mdp, obs)
    assert {"posterior", "sample_stats", "log_likelihood"} <= set(idata.groups())
    rel = idata.posterior["reliability"]
    assert rel.shape == (2, 6, 2) and list(rel["reliability_dim"].values) == ["f0", "f1"]
    np.testing.assert_array_equal(rel.values, res.chain_samples["reliability"].numpy())
    ll = idata.log_likelihood["obs"].values
    assert ll.shape == (2, 6, 3)
    for c, d in [(0, 0), (1, 5)]:
        p = res.chain_samples["reliability"][c, d].numpy()
        ref = [brute_loglik(mdp, theta, p, t) for t in obs]
        np.testing.assert_allclose(ll[c, d], ref, rtol=1e-10)
    np.testing.assert_allclose(idata.sample_stats["log_likelihood"].values, ll.sum(-1))
    assert idata.posterior.attrs["divergences_per_chain"] == list(res.divergences)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # few draws: Pareto k warnings
        loo = az.loo(idata)  # the groups are what arviz's model comparison needs
    assert np.isfinite(loo.elpd_loo)


def test_to_arviz_theta_latent_and_without_data():
    pytest.importorskip("arviz")
    mdp, obs = tiny()
    res = run_mcmc(mdp, obs, theta=default_theta_prior(2), reliability=torch.tensor(
        [0.8, 0.7], dtype=D), num_samples=4, warmup_steps=4, seed=1, enumerate=False,
        max_tree_depth=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata = res.to_arviz(mdp, obs)
        bare = res.to_arviz()
    assert list(idata.posterior["theta"]["theta_dim"].values) == ["r0", "r1"]
    ref = brute_loglik(mdp, res.chain_samples["theta"][0, 2], np.array([0.8, 0.7]), obs[1])
    assert idata.log_likelihood["obs"].values[0, 2, 1] == pytest.approx(ref, rel=1e-10)
    # run_mcmc records the pointwise log-likelihood and the divergences of every draw
    np.testing.assert_allclose(bare.log_likelihood["obs"].values,
                               idata.log_likelihood["obs"].values, rtol=1e-10)
    assert bare.sample_stats["diverging"].values.shape == (1, 4)


def test_to_arviz_names_the_extra_without_arviz(monkeypatch):
    import sys

    from rimeo_ppl.extras import MissingExtraError

    mdp, obs = tiny()
    res = run_mcmc(mdp, obs, theta=torch.zeros(2, dtype=D), num_samples=4, warmup_steps=2,
                   max_tree_depth=2)
    monkeypatch.setitem(sys.modules, "arviz", None)
    with pytest.raises(MissingExtraError, match=r"rimeo_ppl\[arviz\]"):
        res.to_arviz()
