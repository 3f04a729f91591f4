"""The Pyro program against brute-force enumeration over ground-truth trajectories.

References here are written from the paper's formulas (Eqs. 2, 3, 6 and the MDP), not
from rimeo_ppl's pair-HMM or observation module: every ground-truth sequence is listed.
"""

import itertools
import math

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import torch
from eq6_reference import brute_obs_matrix
from pyro.infer import TraceEnum_ELBO
from pyro.infer.mcmc.util import initialize_model
from scipy import stats

from rimeo_ppl.data import DataValidationError, NoisyTrajectory, Trajectory, observed_batch
from rimeo_ppl.mdp import MDPValidationError, TabularMDP
from rimeo_ppl.models.observation import ConfidenceEvidence, FeatureNoise, KnownObservation
from rimeo_ppl.models.pair_hmm import pair_hmm
from rimeo_ppl.models.program import (
    default_reliability_prior,
    default_theta_prior,
    dense_chain,
    discrete_hmm,
    prior_predictive,
    rimeo_marginal_model,
    rimeo_model,
)
from rimeo_ppl.planning import soft_policy

D = torch.float64


# ---------------------------------------------------------------------- fixtures
def tiny_mdp(horizon=None, seed=0, M=2):
    """S=4, A=3 with three disallowed actions (9 valid pairs)."""
    g = torch.Generator().manual_seed(seed)
    S, A = 4, 3
    T = torch.rand(S, A, S, generator=g, dtype=D) + 0.1
    T /= T.sum(-1, keepdim=True)
    allowed = torch.ones(S, A, dtype=torch.bool)
    allowed[0, 2] = allowed[2, 1] = allowed[3, 0] = False
    phi = torch.rand(S, A, 2, generator=g, dtype=D)
    psi = torch.tensor([[[0, 0, 1], [1, 0, 0], [0, 0, 0]],
                        [[0, 1, 1], [1, 1, 0], [0, 1, 0]],
                        [[0, 0, 1], [0, 0, 0], [1, 0, 1]],
                        [[0, 0, 0], [1, 1, 1], [0, 1, 1]]], dtype=D)[..., :M]
    return TabularMDP(T, phi, torch.tensor([0.4, 0.3, 0.2, 0.1], dtype=D),
                      0.9 if horizon is None else 0.95, horizon, obs_features=psi,
                      allowed=allowed)


THETA = torch.tensor([1.0, -0.5], dtype=D)
REL = torch.tensor([0.8, 0.6], dtype=D)


def noisy(mdp, pairs, seed=0):
    """NoisyTrajectory list from lists of valid-pair indices (confidence arbitrary)."""
    vp = mdp.valid_pairs
    g = torch.Generator().manual_seed(seed)
    return [NoisyTrajectory(vp[p, 0], vp[p, 1], 0.5 + 0.5 * torch.rand(len(p), generator=g,
                                                                        dtype=D))
            for p in (torch.tensor(x) for x in pairs)]


#: ragged observed pair indices (lengths 4, 2, 3, 1) over the 9 valid pairs
OBS_PAIRS = [[8, 8, 4, 0], [4, 6], [6, 7, 1], [2]]


# ---------------------------------------------------------------------- brute force
def brute_sequences(mdp, policy, L):
    """All valid-pair sequences of length L with their prior probability P(xi_g)."""
    vp = mdp.valid_pairs.tolist()
    pol = policy.detach().numpy()
    Tm = mdp.transitions.numpy()
    p0 = mdp.initial.numpy()

    def pi(t, s, a):
        return pol[t, s, a] if pol.ndim == 3 else pol[s, a]

    seqs, probs = [], []
    for seq in itertools.product(range(len(vp)), repeat=L):
        s, a = vp[seq[0]]
        pr = p0[s] * pi(0, s, a)
        for t in range(1, L):
            s2, a2 = vp[seq[t]]
            pr *= Tm[s, a, s2] * pi(t, s2, a2)
            s, a = s2, a2
        seqs.append(seq)
        probs.append(pr)
    return np.array(seqs), np.array(probs)


def brute_log_likelihood(mdp, policy, O, obs_pairs):
    """log P(xi_o) per trajectory by summing P(xi_o | xi_g) P(xi_g) over all xi_g (Eq. 3)."""
    return brute_log_likelihood_steps(mdp, policy, [O[:, o].T for o in obs_pairs])


def brute_log_likelihood_steps(mdp, policy, emissions):
    """The same from per-step emission values ``E_n[t, g] = P(o_t^n (, c_t^n) | g)``."""
    out = []
    for E in emissions:
        E = np.asarray(E)
        seqs, prior = brute_sequences(mdp, policy, len(E))
        lik = prior * np.prod(E[np.arange(len(E))[None, :], seqs], axis=1)
        out.append(math.log(lik.sum()))
    return np.array(out)


def confidence_emissions(mdp, rel, trajectories, scale):
    """Per-step ``P(o | g) N(log c; log k(o, g), scale^2)`` (ConfidenceEvidence, by loops
    over the Eq. 6 reference); a step without a score has ``P(o | g)`` only."""
    O = brute_obs_matrix(mdp, rel)
    K = brute_obs_matrix(mdp, rel, normalized=False)
    out = []
    for tr in trajectories:
        o = mdp.pair_index[tr.states, tr.actions].numpy()
        c = getattr(tr, "confidence", None)
        E = O[:, o].T.copy()  # [L, P]
        if c is not None:
            for t in range(len(o)):
                E[t] *= stats.norm.pdf(math.log(float(c[t])), loc=np.log(K[:, o[t]]),
                                       scale=scale)
        out.append(E)
    return out


def empty_guide(*args, **kwargs):
    pass


# ---------------------------------------------------------------------- log-likelihood
@pytest.mark.parametrize("horizon", [None, 4])
@pytest.mark.parametrize("normalized", [True, False])
def test_log_likelihood_matches_brute_force(horizon, normalized):
    mdp = tiny_mdp(horizon)
    obs = observed_batch(mdp, noisy(mdp, OBS_PAIRS))
    policy = soft_policy(mdp, THETA)
    expected = brute_log_likelihood(mdp, policy, brute_obs_matrix(mdp, REL, normalized),
                                    OBS_PAIRS)
    kw = dict(theta=THETA, reliability=REL, normalized=normalized)

    # Enumerated program: -loss of an empty guide is log p(o) (no continuous latents).
    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    assert -elbo.loss(rimeo_model, empty_guide, mdp, obs, **kw) == pytest.approx(
        expected.sum(), abs=1e-10)
    # The same with a list of trajectories (converted internally).
    assert -elbo.loss(rimeo_model, empty_guide, mdp, noisy(mdp, OBS_PAIRS), **kw) == \
        pytest.approx(expected.sum(), abs=1e-10)

    # DiscreteHMM, per trajectory.
    hmm = pair_hmm(mdp, policy, FeatureNoise(None, REL, normalized=normalized))
    d, value = discrete_hmm(dense_chain(hmm, obs.max_length, obs), obs.mask)
    assert d.batch_shape == (4,)
    np.testing.assert_allclose(d.log_prob(value).numpy(), expected, atol=1e-10, rtol=0)

    # The marginal (DiscreteHMM) program's joint log density.
    tr = pyro.poutine.trace(rimeo_marginal_model).get_trace(mdp, obs, **kw)
    assert float(tr.log_prob_sum()) == pytest.approx(expected.sum(), abs=1e-10)


def test_dense_chain_matches_loops():
    """DenseChain (what Pyro sees) entry by entry from the MDP: time-indexed policy,
    ragged data (0 on padded steps) and the observation matrix of a forward run."""
    mdp = tiny_mdp(horizon=4)
    g = torch.Generator().manual_seed(4)
    policy = torch.rand(4, 4, 3, generator=g, dtype=D) * mdp.allowed
    policy /= policy.sum(-1, keepdim=True)
    obs = observed_batch(mdp, noisy(mdp, OBS_PAIRS))
    hmm = pair_hmm(mdp, policy, FeatureNoise(None, REL))
    chain = dense_chain(hmm, 4, obs)
    vp = mdp.valid_pairs.tolist()
    pol, Tm, p0 = policy.numpy(), mdp.transitions.numpy(), mdp.initial.numpy()
    O = brute_obs_matrix(mdp, REL)
    P = len(vp)
    init = np.array([p0[s] * pol[0, s, a] for s, a in vp])
    trans = np.array([[[Tm[s, a, s2] * pol[t + 1, s2, a2] for s2, a2 in vp] for s, a in vp]
                      for t in range(3)])
    emis = np.zeros((4, 4, P))
    for n, o in enumerate(OBS_PAIRS):
        for t, ot in enumerate(o):
            emis[n, t] = np.log(O[:, ot])
    np.testing.assert_allclose(chain.log_initial.exp().numpy(), init, rtol=1e-12)
    assert chain.log_transition.shape == (3, P, P)
    np.testing.assert_allclose(chain.log_transition.exp().numpy(), trans, rtol=1e-12,
                               atol=1e-300)
    assert chain.log_emission.shape == (4, 4, P)
    np.testing.assert_allclose(chain.log_emission.numpy(), emis, rtol=1e-12, atol=1e-14)
    assert chain.log_matrix is None
    forward = dense_chain(hmm, 2)
    assert forward.log_emission is None and forward.log_transition.shape == (1, P, P)
    np.testing.assert_allclose(forward.log_matrix.exp().numpy(), O, rtol=1e-12)
    # One step: no transition at all.
    assert dense_chain(hmm, 1, obs.select(slice(3, 4))).log_transition.shape == (0, P, P)


def test_confidence_evidence_conditions_the_program():
    """Observations condition the program through per-step factors: with the confidence
    scores as evidence (ConfidenceEvidence), every likelihood equals the brute-force sum
    over ground truths of P(o | g) N(log c; log k(o, g), s^2); a missing score (a plain
    Trajectory, NaN in the batch) adds nothing."""
    mdp = tiny_mdp()
    scale = 0.4
    data = noisy(mdp, OBS_PAIRS, seed=3)
    data[2] = Trajectory(data[2].states, data[2].actions)  # no scores
    obs = observed_batch(mdp, data)
    assert torch.isnan(obs.confidence[2, :3]).all()
    policy = soft_policy(mdp, THETA)
    expected = brute_log_likelihood_steps(mdp, policy,
                                          confidence_emissions(mdp, REL, data, scale))
    # The scores are informative here: the likelihood is not that of the observations alone.
    plain = brute_log_likelihood(mdp, policy, brute_obs_matrix(mdp, REL), OBS_PAIRS)
    assert np.abs(plain - expected)[[0, 1, 3]].min() > 0.1
    assert expected[2] == pytest.approx(plain[2], abs=1e-12)

    def factory(p):
        return ConfidenceEvidence(FeatureNoise(None, p), scale)

    kw = dict(theta=THETA, reliability=REL, obs_model_factory=factory)
    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    assert -elbo.loss(rimeo_model, empty_guide, mdp, obs, **kw) == pytest.approx(
        expected.sum(), abs=1e-10)
    tr = pyro.poutine.trace(rimeo_marginal_model).get_trace(mdp, data, **kw)
    assert float(tr.log_prob_sum()) == pytest.approx(expected.sum(), abs=1e-10)
    hmm = pair_hmm(mdp, policy, factory(REL))
    d, value = discrete_hmm(dense_chain(hmm, obs.max_length, obs), obs.mask)
    np.testing.assert_allclose(d.log_prob(value).numpy(), expected, atol=1e-10, rtol=0)


def test_discrete_hmm_initial_state_is_before_first_observation():
    """The naive convention (initial_logits = P(g_0), then the pair transitions) is wrong:
    DiscreteHMM applies a transition before the first observation."""
    mdp = tiny_mdp()
    obs = observed_batch(mdp, noisy(mdp, OBS_PAIRS[:1]))
    policy = soft_policy(mdp, THETA)
    hmm = pair_hmm(mdp, policy, FeatureNoise(None, REL))
    expected = brute_log_likelihood(mdp, policy, brute_obs_matrix(mdp, REL), OBS_PAIRS[:1])
    chain = dense_chain(hmm, 4, obs)
    naive = dist.DiscreteHMM(chain.log_initial, chain.log_transition[0].expand(4, 9, 9),
                             dist.Categorical(logits=hmm.obs_model.log_matrix(mdp)))
    assert abs(float(naive.log_prob(obs.pairs)) - expected[0]) > 1e-2
    d, value = discrete_hmm(chain, obs.mask)
    assert float(d.log_prob(value)) == pytest.approx(expected[0], abs=1e-10)


@pytest.mark.parametrize("theta_latent", [False, True])
def test_nuts_potentials_enumerated_and_discrete_hmm_match_brute_force(theta_latent):
    """The potential NUTS uses (TraceEinsumEvaluator over the enumerated program, or the
    DiscreteHMM program) equals -[log lik + log prior + log |Jacobian|] on ragged data."""
    mdp = tiny_mdp()
    obs = observed_batch(mdp, noisy(mdp, OBS_PAIRS))
    theta = default_theta_prior(2) if theta_latent else THETA
    pots = []
    for model in (rimeo_model, rimeo_marginal_model):
        _, pot, transforms, _ = initialize_model(
            model, model_args=(mdp, obs), model_kwargs=dict(theta=theta),
            max_plate_nesting=1)
        pots.append(pot)
    g = torch.Generator().manual_seed(3)
    prior = default_reliability_prior(2)
    for _ in range(3):
        z = {"reliability": torch.randn(2, generator=g, dtype=D)}
        th = THETA
        if theta_latent:
            z["theta"] = torch.randn(2, generator=g, dtype=D)
            th = z["theta"]
        p = torch.sigmoid(z["reliability"])
        loglik = brute_log_likelihood(mdp, soft_policy(mdp, th), brute_obs_matrix(mdp, p),
                                      OBS_PAIRS).sum()
        log_jac = float(torch.log(p * (1 - p)).sum())
        expected = -(loglik + float(prior.log_prob(p)) + log_jac)
        if theta_latent:
            expected -= float(default_theta_prior(2).log_prob(th))
        for pot in pots:
            assert float(pot(z)) == pytest.approx(expected, abs=1e-9)


def test_custom_observation_model_factory():
    """A swapped observation model: a confusion matrix mixing identity and uniform."""
    mdp = tiny_mdp()
    P = mdp.num_pairs
    obs = observed_batch(mdp, noisy(mdp, OBS_PAIRS))

    def factory(p):
        return KnownObservation(p[0] * torch.eye(P, dtype=D) + (1 - p[0]) / P)

    p = torch.tensor([0.7], dtype=D)
    O = (0.7 * np.eye(P) + 0.3 / P)
    expected = brute_log_likelihood(mdp, soft_policy(mdp, THETA), O, OBS_PAIRS).sum()
    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    kw = dict(theta=THETA, reliability=p, obs_model_factory=factory)
    assert -elbo.loss(rimeo_model, empty_guide, mdp, obs, **kw) == pytest.approx(
        expected, abs=1e-10)
    # A prior on the factory's parameter samples a site of the right shape.
    tr = pyro.poutine.trace(rimeo_marginal_model).get_trace(
        mdp, obs, theta=THETA, reliability=dist.Uniform(0.5, 1.0).expand([1]).to_event(1),
        obs_model_factory=factory)
    assert tr.nodes["reliability"]["value"].shape == (1,)
    # Forward runs draw from the factory's matrix; a model without an Eq. 6 kernel reports
    # P(o | g) as the confidence.
    pp = prior_predictive(mdp, 500, 2, theta=THETA, reliability=p, obs_model_factory=factory,
                          seed=0)
    g, o = pp.ground_truth_pairs.numpy(), pp.observed_pairs.numpy()
    conf = np.stack([t.confidence.numpy() for t in pp.observed])
    np.testing.assert_allclose(conf, O[g, o], rtol=1e-12)
    assert 0.6 < (g == o).mean() < 0.85  # P(o = g) = 0.7 + 0.3 / 9 ~ 0.73


# ---------------------------------------------------------------------- forward runs
def chi2_pvalue(counts, probs):
    """Pearson chi-square goodness of fit, pooled over rows; cells with expected < 5 are
    merged into one per row so the chi-square approximation holds."""
    stat, df = 0.0, 0
    for c, p in zip(counts, probs):
        n = c.sum()
        if n == 0:
            continue
        e = n * p
        small = e < 5
        cc = np.append(c[~small], c[small].sum())
        ee = np.append(e[~small], e[small].sum())
        keep = ee > 0
        stat += (((cc - ee) ** 2)[keep] / ee[keep]).sum()
        df += keep.sum() - 1
    return stats.chi2.sf(stat, df)


def test_prior_predictive_observation_frequencies():
    """(g, o) pairs from a forward run follow P(o | g) (Eq. 6, normalized) and g_0 follows
    p0(s) pi(a | s); confidences are the raw Eq. 6 kernel k(o, g)."""
    mdp = tiny_mdp(M=3)
    rel = torch.tensor([0.85, 0.6, 0.7], dtype=D)
    N, L = 4000, 2
    pp = prior_predictive(mdp, N, L, theta=THETA, reliability=rel, seed=11)
    g, o = pp.ground_truth_pairs.numpy(), pp.observed_pairs.numpy()
    P = mdp.num_pairs
    counts = np.zeros((P, P))
    np.add.at(counts, (g.ravel(), o.ravel()), 1)
    O = brute_obs_matrix(mdp, rel)
    # 8000 draws: the test rejects a correct sampler with probability 1e-3.
    assert chi2_pvalue(counts, O) > 1e-3
    # ... and has power: the same frequencies against a slightly different reliability.
    assert chi2_pvalue(counts, brute_obs_matrix(mdp, [0.75, 0.6, 0.7])) < 1e-6
    # Total variation of each row with > 500 draws, within 4 / sqrt(n) * sqrt(P) / 2.
    for i in range(P):
        n = counts[i].sum()
        if n > 500:
            tv = 0.5 * np.abs(counts[i] / n - O[i]).sum()
            assert tv < 2 * math.sqrt(P / n)
    # g_0 ~ p0(s) pi(a | s).
    pol = soft_policy(mdp, THETA).numpy()
    vp = mdp.valid_pairs.numpy()
    p_g0 = mdp.initial.numpy()[vp[:, 0]] * pol[vp[:, 0], vp[:, 1]]
    assert chi2_pvalue(np.bincount(g[:, 0], minlength=P)[None], p_g0[None]) > 1e-3
    # Confidence = Eq. 6 kernel (unnormalized) of observed vs true pair.
    K = brute_obs_matrix(mdp, rel, normalized=False)
    conf = np.stack([t.confidence.numpy() for t in pp.observed])
    np.testing.assert_allclose(conf, K[g, o], rtol=1e-12)
    # Trajectories carry the sampled pairs.
    assert pp.observed[5].pairs() == [tuple(vp[k]) for k in o[5]]
    assert pp.ground_truth[5].pairs() == [tuple(vp[k]) for k in g[5]]


def test_prior_predictive_finite_horizon_transitions():
    """Time-indexed policy: g_1 | g_0 follows T(s' | s, a) pi_1(a' | s')."""
    mdp = tiny_mdp(horizon=3)
    g = torch.Generator().manual_seed(2)
    policy = torch.rand(3, 4, 3, generator=g, dtype=D) ** 3 * mdp.allowed  # time-varying
    policy /= policy.sum(-1, keepdim=True)
    pp = prior_predictive(mdp, 3000, 2, theta=THETA, policy=policy, reliability=REL, seed=5)
    g = pp.ground_truth_pairs.numpy()
    P = mdp.num_pairs
    counts = np.zeros((P, P))
    np.add.at(counts, (g[:, 0], g[:, 1]), 1)
    vp = mdp.valid_pairs.numpy()
    T_pairs = mdp.transitions.numpy()[vp[:, 0], vp[:, 1]][:, vp[:, 0]]
    pol = policy.numpy()[:, vp[:, 0], vp[:, 1]]
    assert chi2_pvalue(counts, T_pairs * pol[1]) > 1e-3
    # Using the step-0 (or step-2) policy instead is detected.
    assert chi2_pvalue(counts, T_pairs * pol[0]) < 1e-6
    assert chi2_pvalue(counts, T_pairs * pol[2]) < 1e-6


def test_prior_predictive_priors_seed_and_ragged_lengths():
    mdp = tiny_mdp()
    a = prior_predictive(mdp, 3, [3, 1, 2], theta=THETA, seed=7)
    b = prior_predictive(mdp, 3, [3, 1, 2], theta=THETA, seed=7)
    c = prior_predictive(mdp, 3, [3, 1, 2], theta=THETA, seed=8)
    assert [len(t) for t in a.observed] == [3, 1, 2]
    assert [len(t) for t in a.ground_truth] == [3, 1, 2]
    assert torch.equal(a.reliability, b.reliability)
    assert all(x == y for x, y in zip(a.observed, b.observed))
    assert not torch.equal(a.reliability, c.reliability)
    assert a.reliability.shape == (2,) and bool(((a.reliability > 0) &
                                                 (a.reliability < 1)).all())
    assert not a.mask[1, 1:].any()
    # Swapped priors: Uniform reliability, latent theta.
    u = prior_predictive(mdp, 2, 2, theta=default_theta_prior(2),
                         reliability=dist.Uniform(0.2, 0.3).expand([2]).to_event(1), seed=1)
    assert bool(((u.reliability >= 0.2) & (u.reliability <= 0.3)).all())
    assert u.theta.shape == (2,) and not torch.equal(u.theta, THETA)
    # A fixed reliability has no sample site.
    tr = pyro.poutine.trace(rimeo_model).get_trace(mdp, None, theta=THETA, reliability=REL,
                                                   num_trajectories=2, length=3)
    assert "reliability" not in tr.nodes and "theta" not in tr.nodes
    assert tr.nodes["g_2"]["value"].shape == (2,) and tr.nodes["o_2"]["value"].shape == (2,)
    tr = pyro.poutine.trace(rimeo_model).get_trace(mdp, None, theta=THETA,
                                                   num_trajectories=2, length=1)
    assert tr.nodes["reliability"]["fn"].event_shape == (2,)


# ---------------------------------------------------------------------- errors
def test_bad_inputs_raise_clear_errors():
    mdp = tiny_mdp()
    obs = noisy(mdp, OBS_PAIRS)

    def trace(**kw):
        # Called without Pyro handlers (poutine.trace re-raises errors as type(e)(message);
        # test_validation_errors_survive_pyro_trace checks that this works too).
        kw.setdefault("theta", THETA)
        observed = kw.pop("observed", obs)
        return rimeo_model(mdp, observed, **kw)

    with pytest.raises(MDPValidationError, match=r"reliability.*event_shape"):
        trace(reliability=dist.Beta(2.0, 1.0).expand([2]))  # forgot .to_event(1)
    with pytest.raises(MDPValidationError, match=r"reliability.*event_shape \[2\]"):
        trace(reliability=dist.Beta(2.0, 1.0).expand([3]).to_event(1))
    with pytest.raises(MDPValidationError, match=r"reliability.*support in \[0, 1\]"):
        trace(reliability=dist.Normal(0.0, 1.0).expand([2]).to_event(1))
    with pytest.raises(MDPValidationError, match=r"reliability.*shape \[2\]"):
        trace(reliability=torch.tensor([0.5, 0.5, 0.5]))
    with pytest.raises(MDPValidationError, match=r"reliability\[1\]: must lie in \[0, 1\]"):
        trace(reliability=torch.tensor([0.5, 1.5]))
    with pytest.raises(MDPValidationError, match=r"theta: is required"):
        trace(theta=None)
    with pytest.raises(MDPValidationError, match=r"theta"):
        trace(theta=torch.ones(3))
    with pytest.raises(MDPValidationError, match=r"theta.*event_shape \[2\]"):
        trace(theta=dist.Normal(0.0, 1.0).expand([2]))
    with pytest.raises(MDPValidationError, match=r"policy.*fixed theta"):
        trace(theta=default_theta_prior(2), policy=soft_policy(mdp, THETA))
    with pytest.raises(MDPValidationError, match=r"num_trajectories"):
        trace(observed=None)
    with pytest.raises(MDPValidationError, match=r"length"):
        trace(observed=None, num_trajectories=2)
    with pytest.raises(MDPValidationError, match=r"only for a forward run"):
        trace(num_trajectories=2)
    with pytest.raises(MDPValidationError, match=r"length\[0\]: longer than the horizon"):
        prior_predictive(tiny_mdp(horizon=2), 1, 3, theta=THETA)
    with pytest.raises(MDPValidationError, match=r"trajectories.*cannot generate"):
        trace(observed=None, num_trajectories=2, length=2, normalized=False)
    with pytest.raises(MDPValidationError, match=r"normalized.*default FeatureNoise"):
        trace(obs_model_factory=lambda p: FeatureNoise(None, p), normalized=False,
              reliability=REL)
    with pytest.raises(MDPValidationError, match=r"reliability.*custom obs_model_factory"):
        trace(obs_model_factory=lambda p: FeatureNoise(None, p))
    with pytest.raises(MDPValidationError, match=r"trajectories.*needs observations"):
        rimeo_marginal_model(mdp, None, theta=THETA)
    bad = [NoisyTrajectory([0, 0], [0, 2], [1.0, 1.0])]  # (s0, a2) is disallowed
    with pytest.raises(DataValidationError, match=r"trajectories\[0\], step 1: observed pair "
                                                  r"is not a valid"):
        trace(observed=bad)
    no_psi = TabularMDP(mdp.transitions, mdp.reward_features, mdp.initial, 0.9,
                        allowed=mdp.allowed)
    with pytest.raises(MDPValidationError, match=r"reliability.*observation features"):
        rimeo_model(no_psi, obs, theta=THETA)
    with pytest.raises(MDPValidationError, match=r"reliability.*event_shape"):
        prior_predictive(mdp, 2, 2, theta=THETA, reliability=dist.Beta(2.0, 1.0).expand([2]))


def test_validation_errors_survive_pyro_trace():
    """pyro.poutine.trace re-raises errors as type(e)(message): ours must survive that."""
    mdp = tiny_mdp()
    with pytest.raises(MDPValidationError, match=r"reliability"):
        pyro.poutine.trace(rimeo_model).get_trace(mdp, noisy(mdp, OBS_PAIRS), theta=THETA,
                                                  reliability=torch.tensor([0.5, 2.0]))
