"""RIFOM frequencies and the Beta statistics against loops over steps and ground truths."""

from __future__ import annotations

import numpy as np
import pyro.distributions as pdist
import pytest
import torch
from scipy.stats import beta as scipy_beta

from rimeo_ppl.data import DataValidationError, NoisyTrajectory, observed_batch
from rimeo_ppl.inference.counts import (
    AgreementCounts,
    BetaReliability,
    FeatureFrequencyStats,
    confidence_moments,
    expected_agreement_counts,
)
from rimeo_ppl.mdp import DTYPE, MDPValidationError, TabularMDP
from rimeo_ppl.models.observation import pair_obs_features


def setup(seed=5, N=3, T=5, M=4):
    rng = np.random.default_rng(seed)
    S, A = 6, 3
    mdp = TabularMDP(rng.dirichlet(np.ones(S), size=(S, A)), rng.random((S, A, 2)),
                     np.ones(S) / S, 0.9, obs_features=(rng.random((S, A, M)) < 0.5) * 1.0)
    P = mdp.num_pairs
    trajs = []
    for L in (T, 3, 1)[:N]:
        o = rng.integers(P, size=L)
        trajs.append(NoisyTrajectory(mdp.valid_pairs[o, 0], mdp.valid_pairs[o, 1],
                                     rng.uniform(0.1, 1.0, L)))
    batch = observed_batch(mdp, trajs)
    m = torch.distributions.Dirichlet(torch.full((P,), 0.5, dtype=DTYPE)).sample(
        tuple(batch.pairs.shape))
    return mdp, batch, m.masked_fill(~batch.mask[..., None], 0.0)


def loop_indicators(psi, o, g):
    agree = (psi[o] == psi[g]).to(DTYPE)
    return torch.cat([agree, 1 - agree])


def test_expected_agreement_counts_against_loops():
    mdp, batch, m = setup()
    psi = pair_obs_features(mdp)
    P, M = psi.shape
    counts = expected_agreement_counts(m, batch, psi)
    assert isinstance(counts, AgreementCounts)
    ref = torch.zeros(2 * M, dtype=DTYPE)
    for n in range(batch.num_trajectories):
        for t in range(int(batch.lengths[n])):
            for g in range(P):
                ref += m[n, t, g] * loop_indicators(psi, batch.pairs[n, t], g)
    torch.testing.assert_close(torch.cat(counts), ref, rtol=0, atol=1e-12)


def test_confidence_moments_against_loops():
    mdp, batch, m = setup(seed=6)
    psi = pair_obs_features(mdp)
    P, M = psi.shape
    batch.confidence[0, 2] = float("nan")  # no score: not in the statistic
    Q, b = confidence_moments(m, batch, psi)
    Qr, br = torch.zeros(2 * M, 2 * M, dtype=DTYPE), torch.zeros(2 * M, dtype=DTYPE)
    for n in range(batch.num_trajectories):
        for t in range(int(batch.lengths[n])):
            if (n, t) == (0, 2):
                continue
            for g in range(P):
                a = loop_indicators(psi, batch.pairs[n, t], g)
                Qr += m[n, t, g] * torch.outer(a, a)
                br += m[n, t, g] * a * batch.confidence[n, t].log()
    torch.testing.assert_close(Q, Qr, rtol=0, atol=1e-12)
    torch.testing.assert_close(b, br, rtol=0, atol=1e-12)


def test_feature_frequency_stats_pool_every_step():
    mdp, batch, _ = setup(seed=4)
    psi = pair_obs_features(mdp)
    st = FeatureFrequencyStats.empty(psi.shape[1])
    torch.testing.assert_close(st.reliability(), torch.full((psi.shape[1],), 0.5,
                                                            dtype=DTYPE))
    st2 = st.update(batch, psi).update(batch, psi)
    assert float(st.steps) == 0.0  # immutable
    ref = psi[batch.pairs[batch.mask]].mean(0)
    torch.testing.assert_close(st2.reliability(), ref, rtol=0, atol=1e-14)
    empty = observed_batch(mdp, [NoisyTrajectory([0], [0], [0.5])])
    empty.mask[:] = False
    with pytest.raises(DataValidationError):
        st.update(empty, psi)


def test_beta_reliability_updates_and_conjugacy():
    prior = BetaReliability.prior(3, 2.0, 3.0)
    b1 = prior.update(AgreementCounts(torch.tensor([4.0, 0.0, 1.5], dtype=DTYPE),
                                      torch.tensor([1.0, 2.0, 0.5], dtype=DTYPE)))
    torch.testing.assert_close(b1.alpha, torch.tensor([6.0, 2.0, 3.5], dtype=DTYPE))
    torch.testing.assert_close(b1.beta, torch.tensor([4.0, 5.0, 3.5], dtype=DTYPE))
    torch.testing.assert_close(prior.alpha, torch.full((3,), 2.0, dtype=DTYPE))
    torch.testing.assert_close(b1.mean(), b1.alpha / (b1.alpha + b1.beta))
    d = b1.to_distribution()
    assert isinstance(d, pdist.Beta)
    x = torch.tensor([0.3, 0.5, 0.9], dtype=DTYPE)
    np.testing.assert_allclose(d.log_prob(x).numpy(),
                               scipy_beta.logpdf(x.numpy(), b1.alpha.numpy(), b1.beta.numpy()),
                               rtol=1e-10)
    # Conjugacy: with the ground truth known (one-hot marginals), the grid posterior of
    # p_j under the raw Eq. 6 kernel with prior Beta(2, 3) is Beta(2 + #agree, 3 + #disagree).
    mdp, batch, _ = setup(seed=7)
    psi = pair_obs_features(mdp)
    P, M = psi.shape
    g = torch.as_tensor(np.random.default_rng(0).integers(P, size=tuple(batch.pairs.shape)))
    onehot = torch.nn.functional.one_hot(g, P).to(DTYPE) * batch.mask[..., None]
    post = BetaReliability.prior(M, 2.0, 3.0).update(expected_agreement_counts(onehot, batch,
                                                                               psi))
    j = 1
    agree = (psi[batch.pairs[batch.mask], j] == psi[g[batch.mask], j]).to(DTYPE)
    grid = torch.linspace(0.0005, 0.9995, 2000, dtype=DTYPE)
    loglik = agree.sum() * grid.log() + (1 - agree).sum() * torch.log1p(-grid)
    logpost = loglik + grid.log() + 2 * torch.log1p(-grid)
    dens = torch.softmax(logpost, 0) / (grid[1] - grid[0])
    ref = scipy_beta.pdf(grid.numpy(), float(post.alpha[j]), float(post.beta[j]))
    np.testing.assert_allclose(dens.numpy(), ref, atol=2e-3 * ref.max())
    with pytest.raises(MDPValidationError, match="alpha"):
        BetaReliability(torch.tensor([0.0, 1.0]), torch.ones(2))
    with pytest.raises(MDPValidationError, match="beta"):
        BetaReliability(torch.ones(2), torch.ones(3))
