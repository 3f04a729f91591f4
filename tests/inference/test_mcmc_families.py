"""NUTS on a family's parameters (``run_mcmc(obs_model=...)``): a smoke test on a tiny
MDP (Beta priors on Eq. 6's reliabilities and on the asymmetric hit / false-alarm rates;
the recorded log-likelihood is the family's at each draw)."""

from __future__ import annotations

import numpy as np
import pyro.distributions as dist
import pytest
import torch
from conftest import make_random_mdp

from rimeo_ppl.data import observed_batch
from rimeo_ppl.inference.evidence import log_evidence
from rimeo_ppl.inference.mcmc import run_mcmc
from rimeo_ppl.models.families import AsymmetricFeatureNoise, Eq6
from rimeo_ppl.models.observation import pair_obs_features
from rimeo_ppl.models.program import prior_predictive
from rimeo_ppl.planning import soft_policy

D = torch.float64
THETA = torch.tensor([0.7, -0.4], dtype=D)


@pytest.fixture(scope="module")
def data():
    mdp = make_random_mdp(3, 2, 2, horizon=None, seed=3, M=2, disallow=0.0)
    truth = AsymmetricFeatureNoise(pair_obs_features(mdp), [0.9, 0.75], [0.05, 0.2])
    pp = prior_predictive(mdp.with_horizon(3), 6, 3, theta=THETA, obs_model=truth, seed=1)
    return mdp, observed_batch(mdp, pp.observed), truth


@pytest.mark.parametrize("family", ["eq6", "asymmetric"])
def test_nuts_samples_a_familys_parameters(data, family):
    mdp, batch, truth = data
    model = truth if family == "asymmetric" else Eq6(pair_obs_features(mdp),
                                                      torch.tensor([0.8, 0.8], dtype=D))
    K = model.parameter_vector().numel()
    prior = dist.Beta(torch.full((K,), 2.0, dtype=D), torch.full((K,), 2.0, dtype=D)
                      ).to_event(1)
    fit = run_mcmc(mdp, batch, theta=THETA, obs_model=model, reliability=prior,
                   num_samples=30, warmup_steps=30, enumerate=False, seed=0)
    v = fit.samples["reliability"]
    assert v.shape == (30, K)
    assert bool(((v > 0) & (v < 1)).all()) and len(set(v[:, 0].tolist())) > 5
    assert bool(torch.isfinite(fit.log_likelihood).all())
    # the recorded pointwise log-likelihood is the family's at each draw
    policy = soft_policy(mdp, THETA)
    i = 7
    ev = log_evidence(mdp, policy, model.with_parameter_vector(v[i]), batch)
    assert float(fit.log_likelihood[0, i].sum()) == pytest.approx(
        float(ev) * float(batch.mask.sum()), abs=1e-9)
    assert np.isfinite(fit.summary["reliability"]["mean"].numpy()).all()
