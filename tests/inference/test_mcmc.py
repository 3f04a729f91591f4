"""NUTS + infer_discrete against brute-force enumeration and a grid posterior; thread
safety and the caller's random state.

The references list every ground-truth sequence of a tiny MDP (S=4, A=3, 9 valid pairs)
and are written from the formulas (Eqs. 3, 6, 9), independently of rimeo_ppl's pair-HMM,
observation model and exact posterior.
"""

import itertools
import math
import random
import threading

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import torch
from eq6_reference import brute_obs_matrix
from pyro.poutine.runtime import _PYRO_STACK
from scipy import stats

from rimeo_ppl.data import DataValidationError, NoisyTrajectory, observed_batch
from rimeo_ppl.inference.mcmc import (
    draw_ground_truth,
    feature_expectations,
    run_mcmc,
)
from rimeo_ppl.mdp import MDPValidationError, TabularMDP
from rimeo_ppl.models.observation import FeatureNoise
from rimeo_ppl.models.pair_hmm import pair_hmm
from rimeo_ppl.models.program import (
    default_reliability_prior,
    default_theta_prior,
    prior_predictive,
)
from rimeo_ppl.planning import soft_policy

D = torch.float64
THETA = torch.tensor([1.0, -0.5], dtype=D)
REL = torch.tensor([0.8, 0.6], dtype=D)
#: ragged observed pair indices (lengths 4, 2, 3, 1)
OBS_PAIRS = [[8, 8, 4, 0], [4, 6], [6, 7, 1], [2]]

jit_warnings = pytest.mark.filterwarnings(
    "ignore:`torch.jit.trace` is deprecated:DeprecationWarning")


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """NUTS evaluates the model thousands of times on tiny tensors; on the shared 2-core
    machine torch's intra-op threads make that about 10x slower (measured), so this module
    runs single-threaded (restored afterwards)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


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


def hmm_of(mdp, theta, rel, normalized=True):
    return pair_hmm(mdp, soft_policy(mdp, theta), FeatureNoise(None, rel, normalized))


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


def feature_scale(mdp, L):
    """Infinite horizon: (1 / (1 - gamma)) / sum_{t<L} gamma^t (Lemma 2's normalization)."""
    g = mdp.discount
    return 1.0 if mdp.horizon is not None else (1 / (1 - g)) / sum(g**t for t in range(L))


def brute_feature_counts(mdp, pairs, lengths):
    """Scaled discounted counts per draw and trajectory by loops: ``[D, N, K]``."""
    vp = mdp.valid_pairs.numpy()
    phi = mdp.reward_features.numpy()
    out = np.zeros((pairs.shape[0], pairs.shape[1], phi.shape[-1]))
    for d in range(pairs.shape[0]):
        for n, L in enumerate(lengths):
            for t in range(L):
                s, a = vp[pairs[d, n, t]]
                out[d, n] += mdp.discount**t * phi[s, a]
            out[d, n] *= feature_scale(mdp, L)
    return out


# ---------------------------------------------------------------------- infer_discrete
@pytest.mark.parametrize("horizon,normalized", [(None, True), (4, True), (None, False)])
def test_infer_discrete_draws_match_exact_smoothing_marginals(horizon, normalized):
    """6000 draws: for P = 9 categories E[TV] <= sqrt(P / (2 pi n)) / 2 * sqrt(2)
    ~ 0.016 per step; we require TV < 0.03 at every (trajectory, step), and a chi-square
    test of the joint of the two-step trajectory."""
    mdp = tiny_mdp(horizon)
    P, n = mdp.num_pairs, 6000
    obs = observed_batch(mdp, noisy(mdp, OBS_PAIRS))
    draws = draw_ground_truth(hmm_of(mdp, THETA, REL, normalized), obs, num_samples=n, seed=0)
    assert draws.pairs.shape == (n, 4, 4) and draws.num_samples == n
    assert torch.equal(draws.mask, obs.mask)
    assert torch.equal(draws.lengths, obs.lengths)
    assert (draws.pairs[:, ~obs.mask] == -1).all()  # padded steps
    assert (draws.states[:, ~obs.mask] == -1).all() and (draws.actions[:, ~obs.mask] == -1).all()
    vp = mdp.valid_pairs
    m = obs.mask
    assert torch.equal(draws.states[:, m], vp[draws.pairs[:, m], 0])
    assert torch.equal(draws.actions[:, m], vp[draws.pairs[:, m], 1])
    first = draws.trajectories(0)
    assert [len(t) for t in first] == [4, 2, 3, 1]
    assert first[2].pairs() == [tuple(vp[k].tolist()) for k in draws.pairs[0, 2, :3]]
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
    obs = observed_batch(mdp, noisy(mdp, OBS_PAIRS[:2]))
    draws = draw_ground_truth([hmm_of(mdp, thetas[c], rels[c]) for c in (0, 1)], obs,
                              num_samples=n, seed=1)
    assert draws.pairs.shape == (2 * n, 2, 4)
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


def test_draws_shared_chain_with_per_sample_reliability():
    """Samples sharing the policy (only the reliability differs: the batched emissions of
    one shared chain) against each sample's own brute-force posterior, pooled chi-square
    over 3 samples; matching the draws to the wrong samples is rejected."""
    mdp = tiny_mdp()
    P, n = mdp.num_pairs, 2000
    rels = torch.tensor([[0.55, 0.55], [0.95, 0.9], [0.7, 0.99]], dtype=D)
    base = hmm_of(mdp, THETA, rels[0])
    hmms = [pair_hmm(mdp, soft_policy(mdp, THETA), FeatureNoise(None, r)) for r in rels]
    # Same policy tensors: the draws use one chain with batched emissions.
    hmms = [type(base)(base.log_initial, base.log_policy, base.transitions, h.obs_model, mdp)
            for h in hmms]
    o = OBS_PAIRS[1]
    obs = observed_batch(mdp, noisy(mdp, [o]))
    g = draw_ground_truth(hmms, obs, num_samples=n, seed=6).pairs.numpy()
    exact = [marginals(*brute_posterior(mdp, THETA, r, o), P) for r in rels]
    stat, stat_wrong, df = 0.0, 0.0, 0
    for b in range(3):
        for t in range(len(o)):
            counts = np.bincount(g[b * n:(b + 1) * n, 0, t], minlength=P)
            for ex, acc in ((exact[b][t], "right"), (exact[(b + 1) % 3][t], "wrong")):
                e = n * ex
                x = ((counts - e) ** 2 / e).sum()
                if acc == "right":
                    stat += x
                else:
                    stat_wrong += x
            df += P - 1
    assert stats.chi2.sf(stat, df) > 1e-3
    assert stats.chi2.sf(stat_wrong, df) < 1e-6


def test_feature_expectations_eq9():
    """Monte Carlo Eq. 9 (with the infinite-horizon scale for short demonstrations)
    against the exact posterior expectation, within 4 Monte Carlo standard errors; the
    reported standard error against the exact one."""
    mdp = tiny_mdp()
    n = 4000
    obs = observed_batch(mdp, noisy(mdp, OBS_PAIRS))
    hmm = hmm_of(mdp, THETA, REL)
    draws = draw_ground_truth(hmm, obs, num_samples=n, seed=2)
    fe = feature_expectations(hmm, obs, draws)
    assert fe.num_samples == n
    phi_hat, per_traj = fe.mean.numpy(), fe.per_trajectory.numpy()
    vp = mdp.valid_pairs.numpy()
    phi = mdp.reward_features.numpy()[vp[:, 0], vp[:, 1]]  # [P, K]
    mean, var = np.zeros(2), np.zeros(2)
    for i, o in enumerate(OBS_PAIRS):
        seqs, w = brute_posterior(mdp, THETA, REL, o)
        f = (0.9 ** np.arange(len(o)))[None, :, None] * phi[seqs]  # [Q, L, K]
        f = f.sum(1) * feature_scale(mdp, len(o))
        m = (w[:, None] * f).sum(0)
        v = (w[:, None] * (f - m) ** 2).sum(0)
        assert np.all(np.abs(per_traj[i] - m) < 4 * np.sqrt(v / n)), i
        mean += m / 4
        var += v / 16
    assert np.all(np.abs(phi_hat - mean) < 4 * np.sqrt(var / n))
    # Unscaled (finite-horizon-like) counts would be off by far more than the MC error.
    assert np.all(np.abs(phi_hat - mean / 4) > 100 * np.sqrt(var / n))
    # Standard error of the mean over draws: sqrt(Var / n), the draws being independent.
    np.testing.assert_allclose(fe.standard_error.numpy(), np.sqrt(var / n), rtol=0.1)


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


@jit_warnings
@pytest.mark.parametrize("prior,enumerate,num_samples,warmup", [
    (None, False, 500, 300),  # default Beta(2, 1), DiscreteHMM likelihood
    # Uniform prior, enumerated program (slower per gradient: a shorter chain).
    (dist.Uniform(torch.zeros(1, dtype=D), torch.ones(1, dtype=D)).to_event(1), True, 300,
     200),
])
def test_nuts_posterior_matches_grid(prior, enumerate, num_samples, warmup):
    """NUTS posterior mean within 4 posterior sd / sqrt(n_eff) of the grid mean (the
    Monte Carlo error of a chain with n_eff effective samples; n_eff is about 100-190 for
    these chains); sd within 25%.  JIT-compiled for speed (test_jit_compile_gives_the_same
    _samples checks that it samples the same chain)."""
    mdp, theta, observed = one_feature_session()
    if prior is None:
        log_prior = lambda p: np.log(2 * p)  # noqa: E731  Beta(2, 1)
    else:
        log_prior = lambda p: np.zeros_like(p)  # noqa: E731
    mean, sd = grid_posterior(mdp, theta, observed, log_prior)
    assert sd < 0.5 * 0.236  # informative: well below the Beta(2, 1) prior sd
    res = run_mcmc(mdp, observed, theta=theta, reliability=prior, num_samples=num_samples,
                   warmup_steps=warmup, seed=0, enumerate=enumerate, jit_compile=True)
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
    torch.manual_seed(100)  # the global generator plays no part
    a = run_mcmc(mdp, obs, seed=4, **kw)
    torch.manual_seed(200)
    b = run_mcmc(mdp, obs, seed=4, **kw)
    c = run_mcmc(mdp, obs, seed=5, **{**kw, "num_chains": 1})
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
    flat = a.samples["reliability"]
    torch.testing.assert_close(a.summary["reliability"]["mean"], flat.mean(0))
    torch.testing.assert_close(a.summary["reliability"]["50%"], flat.quantile(0.5, dim=0))
    assert len(a.divergences) == 2 and len(a.acceptance_rate) == 2
    assert all(0 <= x <= 1 for x in a.acceptance_rate)
    assert a.seconds >= a.mcmc_seconds > 0
    assert a.num_chains == 2 and a.num_samples == 8 and a.draws_per_sample == 2
    # Eq. 9 from the draws, by loops.
    counts = brute_feature_counts(mdp, a.ground_truth.pairs.numpy(), [4, 2, 3, 1])
    np.testing.assert_allclose(a.trajectory_feature_expectations.numpy(), counts.mean(0),
                               rtol=1e-12)
    np.testing.assert_allclose(a.feature_expectations.numpy(), counts.mean((0, 1)),
                               rtol=1e-12)
    # Deterministic under a seed, different for another seed.
    assert torch.equal(a.samples["reliability"], b.samples["reliability"])
    assert torch.equal(a.ground_truth.pairs, b.ground_truth.pairs)
    assert not torch.equal(a.chain_samples["reliability"][0], c.samples["reliability"])
    # Two chains are two different chains.
    assert not torch.equal(a.chain_samples["reliability"][0], a.chain_samples["reliability"][1])
    # The DiscreteHMM program and a list-free input (ObservedBatch) work too.
    d = run_mcmc(mdp, observed_batch(mdp, obs), theta=THETA, num_samples=5, warmup_steps=5,
                 enumerate=False, max_tree_depth=3)
    assert d.samples["reliability"].shape == (5, 2)


def test_run_mcmc_draws_follow_their_own_posterior_sample():
    """Ground-truth draws of run_mcmc, sample-major: the 500 draws of sample b follow the
    brute-force posterior at that sample's reliability (pooled chi-square), not at the
    next sample's.  Prior-dominated data (one short trajectory) spreads the samples."""
    mdp = tiny_mdp()
    P, k = mdp.num_pairs, 500
    o = [8, 4]
    res = run_mcmc(mdp, noisy(mdp, [o]), theta=THETA, num_samples=6, warmup_steps=10,
                   seed=3, draws_per_sample=k, max_tree_depth=3)
    g = res.ground_truth.pairs.numpy()
    assert g.shape == (6 * k, 1, 2)
    rel = res.reliability
    assert float(rel.std(0).max()) > 0.05
    exact = [marginals(*brute_posterior(mdp, THETA, r, o), P) for r in rel]
    stat, stat_wrong, df = 0.0, 0.0, 0
    for b in range(6):
        for t in range(2):
            counts = np.bincount(g[b * k:(b + 1) * k, 0, t], minlength=P)
            stat += ((counts - k * exact[b][t]) ** 2 / (k * exact[b][t])).sum()
            w = exact[(b + 3) % 6][t]
            stat_wrong += ((counts - k * w) ** 2 / (k * w)).sum()
            df += P - 1
    assert stats.chi2.sf(stat, df) > 1e-3
    assert stats.chi2.sf(stat_wrong, df) < 1e-6


@jit_warnings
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
    assert both.theta.shape == (5, 2) and both.reliability.shape == (5, 2)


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
    with pytest.raises(MDPValidationError, match=r"seed"):
        run_mcmc(mdp, obs, theta=THETA, seed=-1, **kw)
    batch = observed_batch(mdp, obs)
    with pytest.raises(MDPValidationError, match=r"num_samples"):
        draw_ground_truth(hmm_of(mdp, THETA, REL), batch, num_samples=0)
    with pytest.raises(MDPValidationError, match=r"seed"):
        draw_ground_truth(hmm_of(mdp, THETA, REL), batch, seed="x")
    assert len(_PYRO_STACK) == 0


def test_draws_match_exact_posterior_on_onion_sorting():
    """Cross-check at domain size (29 pairs, M = 11, p_j = 1 on eight features, so
    -inf emissions) against the exact forward-backward of rimeo_ppl.inference.posterior:
    with n = 4000 draws a marginal over k likely pairs has E[TV] <= 0.5 sqrt(2 k / (pi n))
    ~ 0.009 sqrt(k); these have k <= 4 (pairs above 1%), so we require TV < 0.03."""
    import importlib

    from rimeo_ppl.inference.posterior import ground_truth_posterior

    om = importlib.import_module("rimeo_ppl.domains.onion_sorting.mdp")
    mdp = om.mdp()
    theta, rel = om.true_theta(), om.true_reliability(0.3)
    noisy_obs, _ = om.simulate(2, 3, seed=torch.Generator().manual_seed(0))
    exact = ground_truth_posterior(mdp, soft_policy(mdp, theta), FeatureNoise(None, rel),
                                   noisy_obs).pair_marginals
    n = 4000
    draws = draw_ground_truth(hmm_of(mdp, theta, rel), observed_batch(mdp, noisy_obs),
                              num_samples=n, seed=3)
    for i in range(2):
        for t in range(3):
            emp = torch.bincount(draws.pairs[:, i, t], minlength=mdp.num_pairs) / n
            assert tv(emp.numpy(), exact[i, t].numpy()) < 0.03
            # Pairs impossible under the exact posterior are never drawn.
            assert not bool((emp[exact[i, t] == 0] > 0).any())


# ---------------------------------------------------------------------- random state
def global_rng_states():
    return torch.get_rng_state(), np.random.get_state(), random.getstate()  # noqa: NPY002


def assert_same_states(before, after):
    assert torch.equal(before[0], after[0]), "torch's global generator changed"
    b, a = before[1], after[1]
    assert b[0] == a[0] and np.array_equal(b[1], a[1]) and b[2:] == a[2:], \
        "numpy's global generator changed"
    assert before[2] == after[2], "random's global generator changed"


def test_no_change_to_global_random_state_and_determinism():
    """run_mcmc, draw_ground_truth and prior_predictive (int seed, Generator or None)
    leave the global torch / numpy / random generators exactly as they were, and their
    results depend on ``seed`` only."""
    mdp = tiny_mdp()
    obs = observed_batch(mdp, noisy(mdp, OBS_PAIRS[:2]))
    hmm = hmm_of(mdp, THETA, REL)
    torch.manual_seed(123)
    np.random.seed(5)  # noqa: NPY002  the global state is what is checked
    random.seed(7)
    before = global_rng_states()
    pyro_before = pyro.util.get_rng_state()
    kw = dict(theta=THETA, num_samples=4, warmup_steps=4, max_tree_depth=2)
    runs = [run_mcmc(mdp, obs, seed=9, **kw), run_mcmc(mdp, obs, seed=9, enumerate=False, **kw),
            run_mcmc(mdp, obs, seed=None, **kw)]
    drawn = [draw_ground_truth(hmm, obs, num_samples=50, seed=s) for s in
             (9, 9, 10, torch.Generator().manual_seed(9), None)]
    gen = torch.Generator().manual_seed(9)
    drawn += [draw_ground_truth(hmm, obs, num_samples=50, seed=gen) for _ in range(2)]
    sims = [prior_predictive(mdp, 3, 2, theta=THETA, seed=s) for s in (9, 9, 10, None)]
    after = global_rng_states()
    assert_same_states(before, after)
    pyro_after = pyro.util.get_rng_state()
    assert torch.equal(pyro_before["torch"], pyro_after["torch"])
    assert pyro_before["random"] == pyro_after["random"]
    # Determinism for an int seed, and the seed matters.
    again = run_mcmc(mdp, obs, seed=9, **kw)
    assert torch.equal(runs[0].samples["reliability"], again.samples["reliability"])
    assert torch.equal(runs[0].ground_truth.pairs, again.ground_truth.pairs)
    assert not torch.equal(runs[0].samples["reliability"], runs[2].samples["reliability"])
    assert torch.equal(drawn[0].pairs, drawn[1].pairs)
    assert not torch.equal(drawn[0].pairs, drawn[2].pairs)
    assert torch.equal(drawn[3].pairs, draw_ground_truth(
        hmm, obs, num_samples=50, seed=torch.Generator().manual_seed(9)).pairs)
    assert not torch.equal(drawn[5].pairs, drawn[6].pairs)  # a Generator advances
    assert torch.equal(sims[0].observed_pairs, sims[1].observed_pairs)
    assert torch.equal(sims[0].reliability, sims[1].reliability)
    assert all(x == y for x, y in zip(sims[0].observed, sims[1].observed))
    assert not torch.equal(sims[0].reliability, sims[2].reliability)
    assert not torch.equal(sims[0].reliability, sims[3].reliability)


# ---------------------------------------------------------------------- threads
class Boom(RuntimeError):
    pass


def failing_factory(after: int):
    """An observation-model factory that raises inside the model on call ``after``."""
    calls = itertools.count()

    def factory(p):
        if next(calls) >= after:
            raise Boom("raised inside the model")
        return FeatureNoise(None, p)

    return factory


def run_concurrently(calls):
    """Start every call in its own thread at the same moment; ``(results, errors, threads)``."""
    barrier = threading.Barrier(len(calls))
    results, errors = {}, {}

    def work(name):
        barrier.wait()
        try:
            results[name] = calls[name]()
        except BaseException as exc:  # noqa: BLE001  recorded, checked by the caller
            errors[name] = exc

    threads = [threading.Thread(target=work, args=(k,)) for k in calls]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    return results, errors, threads


def test_run_mcmc_from_two_threads():
    """Concurrent run_mcmc calls (and draws, forward runs, a run that raises inside the
    model) from several threads, three times over: no crash, the results of sequential
    calls with the same seeds, and Pyro's handler stack empty afterwards."""
    mdp = tiny_mdp()
    obs = observed_batch(mdp, noisy(mdp, OBS_PAIRS[:2]))
    hmm = hmm_of(mdp, THETA, REL)
    kw = dict(theta=THETA, num_samples=5, warmup_steps=5, max_tree_depth=2)
    jobs = {
        "enumerated": lambda: run_mcmc(mdp, obs, seed=21, **kw).samples["reliability"],
        "marginal": lambda: run_mcmc(mdp, obs, seed=22, enumerate=False,
                                     **kw).samples["reliability"],
        "draws": lambda: draw_ground_truth(hmm, obs, num_samples=40, seed=23).pairs,
        "forward": lambda: prior_predictive(mdp, 3, 2, theta=THETA, seed=24).observed_pairs,
    }
    expected = {k: f() for k, f in jobs.items()}
    rel_prior = default_reliability_prior(2)

    def failing(after):
        def run():
            return run_mcmc(mdp, obs, theta=THETA, reliability=rel_prior, num_samples=5,
                            warmup_steps=5, max_tree_depth=2, seed=25,
                            obs_model_factory=failing_factory(after))
        return run

    # Raising at once (initialization) and during warmup (a run calls the factory ~40
    # times): the error comes through as is.
    for after in (0, 6):
        with pytest.raises(Boom, match="inside the model"):
            failing(after)()
        assert len(_PYRO_STACK) == 0
    for rep in range(3):
        calls = {**jobs, "failing": failing(3 + rep)}
        results, errors, threads = run_concurrently(calls)
        assert not any(th.is_alive() for th in threads)
        assert set(errors) == {"failing"}, errors
        assert isinstance(errors["failing"], Boom)
        for k in jobs:
            assert torch.equal(results[k], expected[k]), (rep, k)
        assert len(_PYRO_STACK) == 0
    # Pyro still works normally afterwards.
    assert torch.equal(jobs["enumerated"](), expected["enumerated"])
    assert len(_PYRO_STACK) == 0


def test_run_mcmc_with_fewer_samples_than_diagnostics_need():
    """num_samples < 4: split R-hat is undefined, so NaN diagnostics and a warning (Pyro's
    own split_gelman_rubin would fail an assertion)."""
    from rimeo_ppl.errors import MCMCDiagnosticsWarning

    mdp = tiny_mdp()
    with pytest.warns(MCMCDiagnosticsWarning, match="num_samples=3"):
        res = run_mcmc(mdp, noisy(mdp, OBS_PAIRS), theta=THETA, num_samples=3,
                       warmup_steps=3, max_tree_depth=3, seed=0)
    assert res.samples["reliability"].shape == (3, 2)
    assert res.diagnostics["reliability"]["r_hat"].isnan().all()
    assert res.summary["reliability"]["n_eff"].isnan().all()
    assert len(res.divergences) == 1 and 0 <= res.acceptance_rate[0] <= 1
