"""NUTS + infer_discrete against brute-force enumeration and a grid posterior.

The references list every ground-truth sequence of a tiny MDP (S=4, A=3, 9 valid pairs)
and are written from the formulas (Eqs. 3, 6, 9), independently of rimeo_ppl's pair-HMM,
observation model and exact posterior.
"""

import itertools
import math

import numpy as np
import pyro.distributions as dist
import pytest
import torch
from eq6_reference import brute_obs_matrix
from scipy import stats

from rimeo_ppl.data import DataValidationError, NoisyTrajectory
from rimeo_ppl.inference.mcmc import (
    draw_ground_truth,
    posterior_feature_expectations,
    run_mcmc,
)
from rimeo_ppl.mdp import MDPValidationError, TabularMDP
from rimeo_ppl.models.pair_hmm import observed_batch
from rimeo_ppl.models.program import default_theta_prior, prior_predictive
from rimeo_ppl.planning import soft_policy, trajectory_feature_scale

D = torch.float64
THETA = torch.tensor([1.0, -0.5], dtype=D)
REL = torch.tensor([0.8, 0.6], dtype=D)
#: ragged observed pair indices (lengths 4, 2, 3, 1)
OBS_PAIRS = [[8, 8, 4, 0], [4, 6], [6, 7, 1], [2]]


def tiny_mdp(horizon=None, seed=0, M=2):
    g = torch.Generator().manual_seed(seed)
    S, A = 4, 3
    T = torch.rand(S, A, S, generator=g, dtype=D) + 0.1
    T /= T.sum(-1, keepdim=True)
    allowed = torch.ones(S, A, dtype=torch.bool)
    allowed[0, 2] = allowed[2, 1] = allowed[3, 0] = False
    phi = torch.rand(S, A, 2, generator=g, dtype=D)
    psi = torch.tensor([[[0, 0], [1, 0], [0, 0]],
                        [[0, 1], [1, 1], [0, 1]],
                        [[0, 0], [0, 0], [1, 0]],
                        [[0, 0], [1, 1], [0, 1]]], dtype=D)[..., :M]
    return TabularMDP(T, phi, torch.tensor([0.4, 0.3, 0.2, 0.1], dtype=D),
                      0.9 if horizon is None else 0.95, horizon, obs_features=psi,
                      allowed=allowed)


def noisy(mdp, pairs):
    vp = mdp.valid_pairs
    return [NoisyTrajectory(vp[p, 0], vp[p, 1], torch.full((len(p),), 0.9, dtype=D))
            for p in (torch.tensor(x) for x in pairs)]


# ---------------------------------------------------------------------- brute force
def brute_posterior(mdp, theta, rel, o, normalized=True):
    """Every ground-truth sequence for observation ``o`` with P(xi_g | xi_o) (Eq. 4)."""
    vp = mdp.valid_pairs.tolist()
    pol = soft_policy(mdp, theta).numpy()
    Tm, p0 = mdp.transitions.numpy(), mdp.initial.numpy()
    O = brute_obs_matrix(mdp, rel, normalized)

    def pi(t, s, a):
        return pol[t, s, a] if pol.ndim == 3 else pol[s, a]

    seqs = np.array(list(itertools.product(range(len(vp)), repeat=len(o))))
    w = np.empty(len(seqs))
    for q, seq in enumerate(seqs):
        s, a = vp[seq[0]]
        pr = p0[s] * pi(0, s, a) * O[seq[0], o[0]]
        for t in range(1, len(o)):
            s2, a2 = vp[seq[t]]
            pr *= Tm[s, a, s2] * pi(t, s2, a2) * O[seq[t], o[t]]
            s, a = s2, a2
        w[q] = pr
    return seqs, w / w.sum()


def marginals(seqs, w, P):
    """[L, P] smoothing marginals from the enumerated posterior."""
    out = np.zeros((seqs.shape[1], P))
    for t in range(seqs.shape[1]):
        np.add.at(out[t], seqs[:, t], w)
    return out


def tv(p, q):
    return 0.5 * np.abs(p - q).sum(-1)


# ---------------------------------------------------------------------- infer_discrete
@pytest.mark.parametrize("horizon,normalized", [(None, True), (4, True), (None, False)])
def test_infer_discrete_draws_match_exact_smoothing_marginals(horizon, normalized):
    """6000 draws: for P = 9 categories E[TV] <= sqrt(P / (2 pi n)) / 2 * sqrt(2)
    ~ 0.016 per step; we require TV < 0.03 at every (trajectory, step), and a chi-square
    test of the joint of the two-step trajectory."""
    mdp = tiny_mdp(horizon)
    P, n = mdp.num_pairs, 6000
    torch.manual_seed(0)
    draws = draw_ground_truth(mdp, noisy(mdp, OBS_PAIRS), theta=THETA, reliability=REL,
                              num_draws=n, normalized=normalized)
    assert draws.pairs.shape == (n, 4, 4)
    assert torch.equal(draws.mask, observed_batch(mdp, noisy(mdp, OBS_PAIRS)).mask)
    assert not draws.pairs[:, ~draws.mask].any()  # padded steps are 0
    vp = mdp.valid_pairs
    m = draws.mask
    assert torch.equal(draws.states[:, m], vp[draws.pairs[:, m], 0])
    assert torch.equal(draws.actions[:, m], vp[draws.pairs[:, m], 1])
    g = draws.pairs.numpy()
    stat, df, stat_other = 0.0, 0, 0.0
    for i, o in enumerate(OBS_PAIRS):
        seqs, w = brute_posterior(mdp, THETA, REL, o, normalized)
        exact = marginals(seqs, w, P)
        other = marginals(*brute_posterior(mdp, THETA, REL, o, not normalized), P)
        for t in range(len(o)):
            counts = np.bincount(g[:, i, t], minlength=P)
            assert tv(counts / n, exact[t]) < 0.03, (i, t)
            stat += ((counts - n * exact[t]) ** 2 / (n * exact[t])).sum()
            stat_other += ((counts - n * other[t]) ** 2 / (n * other[t])).sum()
            df += P - 1
    # Pooled chi-square of the marginals (all expected counts > 5 here): accepts the
    # right posterior and rejects the other reading of Eq. 6 (marginal TV ~ 0.025 apart).
    assert stats.chi2.sf(stat, df) > 1e-3
    assert stats.chi2.sf(stat_other, df) < 1e-6
    # Joint of trajectory 1 (81 cells), chi-square with sparse cells pooled.
    seqs, w = brute_posterior(mdp, THETA, REL, OBS_PAIRS[1], normalized)
    idx = g[:, 1, 0] * P + g[:, 1, 1]
    counts = np.bincount(idx, minlength=P * P)
    probs = np.zeros(P * P)
    np.add.at(probs, seqs[:, 0] * P + seqs[:, 1], w)
    e = n * probs
    big = e >= 5
    stat = ((counts[big] - e[big]) ** 2 / e[big]).sum()
    rest_c, rest_e = counts[~big].sum(), e[~big].sum()
    stat += (rest_c - rest_e) ** 2 / rest_e
    assert stats.chi2.sf(stat, big.sum()) > 1e-3


def test_draws_are_sample_major_over_parameter_batches():
    """Two (theta, reliability) samples, 3000 draws each: draw i uses sample i // 3000."""
    mdp = tiny_mdp()
    P, n = mdp.num_pairs, 3000
    thetas = torch.stack([THETA, torch.tensor([-2.0, 2.0], dtype=D)])
    rels = torch.tensor([[0.8, 0.6], [0.95, 0.9]], dtype=D)
    torch.manual_seed(1)
    draws = draw_ground_truth(mdp, noisy(mdp, OBS_PAIRS[:2]), theta=thetas, reliability=rels,
                              num_draws=n)
    g = draws.pairs.numpy()
    far = 0.0
    for b in range(2):
        for i, o in enumerate(OBS_PAIRS[:2]):
            ex = [marginals(*brute_posterior(mdp, thetas[c], rels[c], o), P) for c in (0, 1)]
            for t in range(len(o)):
                emp = np.bincount(g[b * n:(b + 1) * n, i, t], minlength=P) / n
                assert tv(emp, ex[b][t]) < 0.04  # E[TV] <= 0.022 for n = 3000
                far = max(far, tv(ex[0][t], ex[1][t]))
    assert far > 0.2  # the two parameter samples are distinguishable


def test_posterior_feature_expectations_eq9():
    """Monte Carlo Eq. 9 (with the infinite-horizon scale for short demonstrations)
    against the exact posterior expectation, within 4 Monte Carlo standard errors."""
    mdp = tiny_mdp()
    n = 4000
    torch.manual_seed(2)
    draws = draw_ground_truth(mdp, noisy(mdp, OBS_PAIRS), theta=THETA, reliability=REL,
                              num_draws=n)
    scale = trajectory_feature_scale(mdp, torch.tensor([len(o) for o in OBS_PAIRS]))
    assert not torch.allclose(scale, torch.ones(4, dtype=D))
    phi_hat, per_traj = posterior_feature_expectations(mdp, draws, scale)
    vp = mdp.valid_pairs.numpy()
    phi = mdp.reward_features.numpy()[vp[:, 0], vp[:, 1]]  # [P, K]
    mean, var = np.zeros(2), np.zeros(2)
    for i, o in enumerate(OBS_PAIRS):
        seqs, w = brute_posterior(mdp, THETA, REL, o)
        f = (0.9 ** np.arange(len(o)))[None, :, None] * phi[seqs]  # [Q, L, K]
        f = f.sum(1) * float(scale[i])
        m = (w[:, None] * f).sum(0)
        v = (w[:, None] * (f - m) ** 2).sum(0)
        assert np.all(np.abs(per_traj[i].numpy() - m) < 4 * np.sqrt(v / n)), i
        mean += m / 4
        var += v / 16
    assert np.all(np.abs(phi_hat.numpy() - mean) < 4 * np.sqrt(var / n))
    # Unscaled (finite-horizon-like) counts would be off by far more than the MC error.
    assert np.all(np.abs(phi_hat.numpy() - mean / 4) > 100 * np.sqrt(var / n))


# ---------------------------------------------------------------------- NUTS
def one_feature_session():
    """40 demonstrations of 3 steps, one observation feature, true p = 0.8."""
    mdp = tiny_mdp(M=1)
    theta = 3 * THETA
    pp = prior_predictive(mdp, 40, 3, theta=theta, reliability=torch.tensor([0.8], dtype=D),
                          seed=3)
    return mdp, theta, pp.observed


def grid_posterior(mdp, theta, observed, log_prior):
    """Exact posterior of p on a grid: brute-force likelihood times the prior density."""
    G = 4000
    grid = (np.arange(G) + 0.5) / G
    vp = mdp.valid_pairs.numpy()
    psi = mdp.obs_features.numpy()[vp[:, 0], vp[:, 1], 0]
    same = psi[:, None] == psi[None, :]
    k = np.where(same[None], grid[:, None, None], 1 - grid[:, None, None])
    logO = np.log(k / k.sum(-1, keepdims=True))  # [G, P, P]  Eq. 6 normalized
    pol = soft_policy(mdp, theta).numpy()
    Tm, p0 = mdp.transitions.numpy(), mdp.initial.numpy()
    seqs = np.array(list(itertools.product(range(len(vp)), repeat=3)))
    s, a = vp[seqs, 0], vp[seqs, 1]
    log_prior_seq = (np.log(p0[s[:, 0]] * pol[s[:, 0], a[:, 0]])
                     + np.log(Tm[s[:, 0], a[:, 0], s[:, 1]] * pol[s[:, 1], a[:, 1]])
                     + np.log(Tm[s[:, 1], a[:, 1], s[:, 2]] * pol[s[:, 2], a[:, 2]]))
    ll = np.zeros(G)
    for tr in observed:
        o = mdp.pair_index[tr.states, tr.actions].numpy()
        x = log_prior_seq[None, :] + logO[:, seqs, o[None, :]].sum(-1)
        mx = x.max(1)
        ll += mx + np.log(np.exp(x - mx[:, None]).sum(1))
    lp = ll + log_prior(grid)
    w = np.exp(lp - lp.max())
    w /= w.sum()
    mean = (w * grid).sum()
    return mean, math.sqrt((w * (grid - mean) ** 2).sum())


@pytest.mark.parametrize("prior,enumerate,num_samples,warmup", [
    (None, False, 500, 300),  # default Beta(2, 1), DiscreteHMM likelihood
    # Uniform prior, enumerated program (slower per gradient: a shorter chain).
    (dist.Uniform(torch.zeros(1, dtype=D), torch.ones(1, dtype=D)).to_event(1), True, 300,
     200),
])
def test_nuts_posterior_matches_grid(prior, enumerate, num_samples, warmup):
    """NUTS posterior mean within 4 posterior sd / sqrt(n_eff) of the grid mean (the
    Monte Carlo error of a chain with n_eff effective samples; n_eff is about 180 for
    500 samples, 100 for 300); sd within 25%."""
    mdp, theta, observed = one_feature_session()
    if prior is None:
        log_prior = lambda p: np.log(2 * p)  # noqa: E731  Beta(2, 1)
    else:
        log_prior = lambda p: np.zeros_like(p)  # noqa: E731
    mean, sd = grid_posterior(mdp, theta, observed, log_prior)
    assert sd < 0.5 * 0.236  # informative: well below the Beta(2, 1) prior sd
    res = run_mcmc(mdp, observed, theta=theta, reliability=prior, num_samples=num_samples,
                   warmup_steps=warmup, seed=0, enumerate=enumerate)
    n_eff = float(res.diagnostics["reliability"]["n_eff"][0])
    assert n_eff > 60
    assert abs(float(res.summary["reliability"]["r_hat"][0]) - 1) < 0.05
    assert abs(float(res.summary["reliability"]["mean"][0]) - mean) < 4 * sd / math.sqrt(n_eff)
    assert abs(float(res.summary["reliability"]["std"][0]) - sd) < 0.25 * sd
    assert res.ground_truth.pairs.shape == (num_samples, 40, 3)


def test_run_mcmc_structure_chains_and_determinism():
    mdp = tiny_mdp()
    obs = noisy(mdp, OBS_PAIRS)
    kw = dict(theta=THETA, num_samples=8, warmup_steps=8, num_chains=2, draws_per_sample=2,
              max_tree_depth=3)
    a = run_mcmc(mdp, obs, seed=4, **kw)
    b = run_mcmc(mdp, obs, seed=4, **kw)
    c = run_mcmc(mdp, obs, seed=5, **kw)
    assert a.latent_sites == ("reliability",)
    assert a.samples["reliability"].shape == (16, 2)
    assert a.chain_samples["reliability"].shape == (2, 8, 2)
    assert torch.equal(a.samples["reliability"], a.chain_samples["reliability"].reshape(16, 2))
    assert torch.equal(a.reliability, a.samples["reliability"])
    assert torch.equal(a.theta, THETA.expand(16, 2))
    assert a.ground_truth.pairs.shape == (32, 4, 4)
    assert set(a.diagnostics["reliability"]) == {"n_eff", "r_hat"}
    assert a.diagnostics["reliability"]["r_hat"].shape == (2,)
    assert set(a.summary["reliability"]) == {"mean", "std", "5%", "50%", "95%", "n_eff",
                                             "r_hat"}
    assert len(a.divergences) == 2 and len(a.acceptance_rate) == 2
    assert a.seconds >= a.mcmc_seconds > 0
    phi_hat, per_traj = posterior_feature_expectations(
        mdp, a.ground_truth, observed_batch(mdp, obs).scale)
    assert torch.equal(a.feature_expectations, phi_hat)
    assert torch.equal(a.trajectory_feature_expectations, per_traj)
    # Deterministic under a seed, different for another seed.
    assert torch.equal(a.samples["reliability"], b.samples["reliability"])
    assert torch.equal(a.ground_truth.pairs, b.ground_truth.pairs)
    assert not torch.equal(a.samples["reliability"], c.samples["reliability"])
    # The DiscreteHMM program and a list-free input (ObservedBatch) work too.
    d = run_mcmc(mdp, observed_batch(mdp, obs), theta=THETA, num_samples=5, warmup_steps=5,
                 enumerate=False, max_tree_depth=3)
    assert d.samples["reliability"].shape == (5, 2)


@pytest.mark.filterwarnings("ignore:`torch.jit.trace` is deprecated:DeprecationWarning")
@pytest.mark.parametrize("enumerate", [False, True])
def test_jit_compile_gives_the_same_samples(enumerate):
    mdp = tiny_mdp()
    kw = dict(theta=THETA, num_samples=6, warmup_steps=6, seed=2, enumerate=enumerate,
              max_tree_depth=3)
    a = run_mcmc(mdp, noisy(mdp, OBS_PAIRS), **kw)
    b = run_mcmc(mdp, noisy(mdp, OBS_PAIRS), jit_compile=True, **kw)
    torch.testing.assert_close(a.samples["reliability"], b.samples["reliability"],
                               rtol=1e-10, atol=1e-12)


def test_full_bayesian_irl_theta_latent():
    """theta ~ Normal(0, 1) with a fixed reliability: NUTS over theta only."""
    mdp = tiny_mdp()
    res = run_mcmc(mdp, noisy(mdp, OBS_PAIRS), theta=default_theta_prior(2), reliability=REL,
                   num_samples=10, warmup_steps=10, seed=1, enumerate=False, max_tree_depth=3)
    assert res.latent_sites == ("theta",)
    assert res.theta.shape == (10, 2) and torch.equal(res.reliability, REL.expand(10, 2))
    assert res.theta.std(0).min() > 0
    assert res.ground_truth.pairs.shape == (10, 4, 4)
    # Both latent, enumerated program.
    both = run_mcmc(mdp, noisy(mdp, OBS_PAIRS[:2]), theta=default_theta_prior(2),
                    num_samples=5, warmup_steps=5, seed=1, max_tree_depth=3)
    assert both.latent_sites == ("reliability", "theta")


def test_run_mcmc_bad_inputs():
    mdp = tiny_mdp()
    obs = noisy(mdp, OBS_PAIRS)
    kw = dict(num_samples=5, warmup_steps=5)
    with pytest.raises(MDPValidationError, match=r"both are fixed"):
        run_mcmc(mdp, obs, theta=THETA, reliability=REL, **kw)
    with pytest.raises(MDPValidationError, match=r"num_samples"):
        run_mcmc(mdp, obs, theta=THETA, num_samples=0, warmup_steps=5)
    with pytest.raises(MDPValidationError, match=r"warmup_steps"):
        run_mcmc(mdp, obs, theta=THETA, num_samples=5, warmup_steps=-1)
    with pytest.raises(MDPValidationError, match=r"num_chains"):
        run_mcmc(mdp, obs, theta=THETA, num_chains=0, **kw)
    with pytest.raises(MDPValidationError, match=r"draws_per_sample"):
        run_mcmc(mdp, obs, theta=THETA, draws_per_sample=0, **kw)
    with pytest.raises(MDPValidationError, match=r"reliability.*support"):
        run_mcmc(mdp, obs, theta=THETA, reliability=dist.Normal(0.0, 1.0).expand([2])
                 .to_event(1), **kw)
    with pytest.raises(MDPValidationError, match=r"theta"):
        run_mcmc(mdp, obs, theta=torch.ones(5), **kw)
    with pytest.raises(DataValidationError, match=r"empty"):
        run_mcmc(mdp, [], theta=THETA, **kw)
    with pytest.raises(MDPValidationError, match=r"num_draws"):
        draw_ground_truth(mdp, obs, theta=THETA, reliability=REL, num_draws=0)
    with pytest.raises(MDPValidationError, match=r"not priors"):
        draw_ground_truth(mdp, obs, theta=default_theta_prior(2), reliability=REL)


def test_draws_match_exact_posterior_on_onion_sorting():
    """Cross-check at domain size (29 pairs, M = 11, p_j = 1 on eight features, so
    -inf emissions) against the exact forward-backward of rimeo_ppl.inference.posterior:
    with n = 4000 draws a marginal over k likely pairs has E[TV] <= 0.5 sqrt(2 k / (pi n))
    ~ 0.009 sqrt(k); these have k <= 4 (pairs above 1%), so we require TV < 0.03."""
    import importlib

    from rimeo_ppl.inference.posterior import ground_truth_posterior
    from rimeo_ppl.models.observation import FeatureNoise

    om = importlib.import_module("rimeo_ppl.domains.onion_sorting.mdp")
    mdp = om.mdp()
    theta, rel = om.true_theta(), om.true_reliability(0.3)
    noisy_obs, _ = om.simulate(2, 3, generator=torch.Generator().manual_seed(0))
    exact = ground_truth_posterior(mdp, soft_policy(mdp, theta), FeatureNoise(None, rel),
                                   noisy_obs).pair_marginals
    torch.manual_seed(3)
    n = 4000
    draws = draw_ground_truth(mdp, noisy_obs, theta=theta, reliability=rel, num_draws=n)
    for i in range(2):
        for t in range(3):
            emp = torch.bincount(draws.pairs[:, i, t], minlength=mdp.num_pairs) / n
            assert tv(emp.numpy(), exact[i, t].numpy()) < 0.03
            # Pairs impossible under the exact posterior are never drawn.
            assert not bool((emp[exact[i, t] == 0] > 0).any())
