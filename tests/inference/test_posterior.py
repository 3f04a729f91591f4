"""Exact ground-truth posterior (rimeo_ppl.inference.posterior) against brute force and Pyro.

The reference for marginals, two-slice marginals, log-likelihoods and Eq. 9 feature
expectations is brute-force enumeration of every ground-truth trajectory, built from the
MDP's own p0, policy, dynamics and the observation model's matrix (not from the
pair-HMM), so the pair-HMM construction is checked too.  Sampling is checked against the
exact marginals with documented sample sizes and total-variation bounds.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pyro.distributions as pdist
import pytest
import torch

from rimeo_ppl.data import DataValidationError, Trajectory
from rimeo_ppl.inference.posterior import (
    RESCALE_FLOOR,
    _inverse_cdf,
    _TransitionOps,
    backward_smoother,
    forward_filter,
    ground_truth_posterior,
    posterior_from_hmm,
)
from rimeo_ppl.mdp import MDPValidationError, TabularMDP
from rimeo_ppl.models.observation import FeatureNoise, KnownObservation, Perfect
from rimeo_ppl.models.pair_hmm import PairHMM, observed_batch, pair_hmm
from rimeo_ppl.planning import soft_policy, trajectory_feature_scale

TOL = 1e-10
#: FFBS checks: 20000 draws; a per-step marginal over <= 6 pairs has an expected total
#: variation of about 0.4 sqrt(6 / 20000) ~ 0.007, so 0.03 fails only for a real bug.
NUM_DRAWS = 20000
TV_BOUND = 0.03


# ---------------------------------------------------------------------- fixtures
def random_mdp(S=4, A=3, K=3, M=3, seed=0, horizon=None, discount=0.9, zero_p0=True):
    """A small random MDP with disallowed actions, zero transitions and a zero in p0."""
    rng = np.random.default_rng(seed)
    allowed = rng.random((S, A)) < 0.7
    allowed[np.arange(S), rng.integers(A, size=S)] = True
    if allowed.all():
        allowed[0, A - 1] = False
        allowed[0, 0] = True
    T = rng.random((S, A, S)) * (rng.random((S, A, S)) < 0.6)
    T[np.arange(S)[:, None], np.arange(A)[None, :], rng.integers(S, size=(S, A))] += 0.5
    T /= T.sum(-1, keepdims=True)
    phi = rng.random((S, A, K))
    p0 = rng.random(S) + 0.1
    if zero_p0:
        p0[S - 1] = 0.0
    p0 /= p0.sum()
    psi = (rng.random((S, A, M)) < 0.5).astype(float)
    return TabularMDP(T, phi, p0, discount, horizon, obs_features=psi, allowed=allowed)


def random_policy(mdp, seed=0):
    g = torch.Generator().manual_seed(seed)
    theta = torch.randn(mdp.num_reward_features, generator=g, dtype=torch.float64) * 2
    return soft_policy(mdp, theta)


def random_confusion(P, seed=0):
    rng = np.random.default_rng(seed)
    M = rng.random((P, P)) * (rng.random((P, P)) < 0.5)
    M[np.arange(P), np.arange(P)] += 1.0
    return M / M.sum(1, keepdims=True)


def obs_model_of(kind, mdp, seed=0):
    if kind == "known":
        return KnownObservation(random_confusion(mdp.num_pairs, seed))
    if kind == "feature_noise":  # reliability exactly 1 on feature 0: hard zeros
        return FeatureNoise(reliability=[1.0, 0.7, 0.85])
    if kind == "feature_noise_raw":
        return FeatureNoise(reliability=[1.0, 0.7, 0.85], normalized=False)
    raise ValueError(kind)


def simulate(mdp, policy, obs_model, lengths, seed=0):
    """Ground-truth rollouts and observations drawn from the (normalized) model rows."""
    g = torch.Generator().manual_seed(seed)
    truth = mdp.rollout(policy, len(lengths), max(lengths), generator=g)
    O = obs_model.matrix(mdp)
    O = O / O.sum(-1, keepdim=True)
    out = []
    for tr, L in zip(truth, lengths):
        gp = mdp.pair_index[tr.states[:L], tr.actions[:L]]
        o = torch.multinomial(O[gp], 1, generator=g).squeeze(1)
        pr = mdp.valid_pairs[o]
        out.append(Trajectory(pr[:, 0], pr[:, 1]))
    return out


def brute_force(mdp, policy, obs_model, traj):
    """Enumerate every ground truth: (log-lik, marginals [L, P], pairwise [L-1, P, P],
    feature expectation [K] on the trajectory-feature scale)."""
    P, L = mdp.num_pairs, len(traj)
    pairs = mdp.valid_pairs
    seqs = torch.tensor(list(itertools.product(range(P), repeat=L)), dtype=torch.long)
    s, a = pairs[seqs, 0], pairs[seqs, 1]  # [Q, L]
    pol = torch.as_tensor(policy)
    pi = (lambda t: pol[t]) if pol.dim() == 3 else (lambda t: pol)
    T = mdp.dense_transitions()
    logO = obs_model.log_matrix(mdp)
    o = mdp.pair_index[traj.states, traj.actions]
    lp = torch.log(mdp.initial[s[:, 0]]) + torch.log(pi(0)[s[:, 0], a[:, 0]])
    for t in range(1, L):
        lp = lp + torch.log(T[s[:, t - 1], a[:, t - 1], s[:, t]])
        lp = lp + torch.log(pi(t)[s[:, t], a[:, t]])
    for t in range(L):
        lp = lp + logO[seqs[:, t], o[t]]
    ll = torch.logsumexp(lp, 0)
    w = torch.exp(lp - ll)
    marg = torch.zeros(L, P, dtype=torch.float64)
    for t in range(L):
        marg[t].index_add_(0, seqs[:, t], w)
    pw = torch.zeros(max(L - 1, 0), P * P, dtype=torch.float64)
    for t in range(L - 1):
        pw[t].index_add_(0, seqs[:, t] * P + seqs[:, t + 1], w)
    disc = mdp.discount ** torch.arange(L, dtype=torch.float64)
    f = (mdp.reward_features[s, a] * disc[None, :, None]).sum(1)  # [Q, K]
    scale = trajectory_feature_scale(mdp, [L])[0]
    return ll, marg, pw.reshape(-1, P, P), (w[:, None] * f).sum(0) * scale


CASES = [  # (obs model, horizon, time-indexed policy)
    ("known", None, False),
    ("feature_noise", None, False),
    ("feature_noise_raw", None, False),
    ("known", 4, True),
    ("feature_noise", 4, True),
    ("feature_noise", 4, False),
]


def make_case(kind, horizon, timed, seed, lengths=(4, 2, 3, 1)):
    mdp = random_mdp(seed=seed, horizon=horizon)
    policy = random_policy(mdp, seed)
    if horizon is not None and not timed:
        policy = policy[0]  # a stationary policy on a finite-horizon MDP
    obs = obs_model_of(kind, mdp, seed)
    trajs = simulate(mdp, policy, obs, list(lengths), seed)
    return mdp, policy, obs, trajs


# ---------------------------------------------------------------------- exactness
@pytest.mark.parametrize("method", ["auto", "log"])
@pytest.mark.parametrize("kind,horizon,timed", CASES)
def test_marginals_loglik_features_match_brute_force(kind, horizon, timed, method):
    mdp, policy, obs, trajs = make_case(kind, horizon, timed, seed=3)
    post = ground_truth_posterior(mdp, policy, obs, trajs, method=method)
    assert post.hmm.time_indexed == timed
    fe = post.feature_expectations()
    refs = [brute_force(mdp, policy, obs, tr) for tr in trajs]
    T = max(len(t) for t in trajs)
    for n, (tr, (ll, marg, _, f)) in enumerate(zip(trajs, refs)):
        L = len(tr)
        assert abs(float(post.log_likelihood[n] - ll)) < TOL
        assert torch.allclose(post.pair_marginals[n, :L], marg, atol=TOL, rtol=0)
        assert torch.all(post.pair_marginals[n, L:] == 0)
        assert torch.allclose(fe.per_trajectory[n], f, atol=TOL, rtol=0)
    assert torch.allclose(fe.mean, torch.stack([r[3] for r in refs]).mean(0), atol=TOL, rtol=0)
    # [N, T, S, A] marginals: zero on invalid pairs and padded steps, sum to 1 on real steps
    m = post.marginals
    assert m.shape == (len(trajs), T, mdp.num_states, mdp.num_actions)
    assert torch.all(m[:, :, ~mdp.allowed] == 0)
    sums = m.sum((2, 3))
    mask = post.batch.mask
    assert torch.allclose(sums[mask], torch.ones(int(mask.sum()), dtype=torch.float64),
                          atol=1e-12)
    assert torch.all(sums[~mask] == 0)
    vp = mdp.valid_pairs
    assert torch.equal(m[:, :, vp[:, 0], vp[:, 1]], post.pair_marginals)
    # log_alpha / log_beta identities: alpha_t beta_t sums to the likelihood at every step
    la, lb = post.filtering.log_alpha, post.smoothing.log_beta
    lse = torch.logsumexp(la + lb, -1)
    assert torch.allclose(lse[mask], post.log_likelihood[:, None].expand_as(lse)[mask],
                          atol=1e-9, rtol=0)
    assert torch.allclose(post.filtering.log_normalizers.sum(1), post.log_likelihood,
                          atol=1e-10, rtol=0)
    for name in ("log_alpha", "filtered", "log_normalizers"):
        assert not torch.isnan(getattr(post.filtering, name)).any()
    assert not torch.isnan(post.smoothing.log_beta).any()


@pytest.mark.parametrize("method", ["auto", "log"])
@pytest.mark.parametrize("kind,horizon,timed", [CASES[0], CASES[4]])
def test_pairwise_and_transition_counts_match_brute_force(kind, horizon, timed, method):
    mdp, policy, obs, trajs = make_case(kind, horizon, timed, seed=5)
    post = ground_truth_posterior(mdp, policy, obs, trajs, method=method)
    xi = post.pairwise()
    P = mdp.num_pairs
    T = max(len(t) for t in trajs)
    assert xi.shape == (len(trajs), T - 1, P, P)
    total = torch.zeros(P, P, dtype=torch.float64)
    weights = torch.arange(1, len(trajs) + 1, dtype=torch.float64)
    for n, tr in enumerate(trajs):
        L = len(tr)
        _, marg, pw, _ = brute_force(mdp, policy, obs, tr)
        assert torch.allclose(xi[n, :L - 1], pw, atol=TOL, rtol=0)
        assert torch.all(xi[n, L - 1:] == 0)
        # consistency with the one-slice marginals
        assert torch.allclose(xi[n, :L - 1].sum(-1), marg[:L - 1], atol=TOL, rtol=0)
        total += weights[n] * pw.sum(0)
    assert torch.allclose(post.pairwise(1), xi[:, 1], atol=0, rtol=0)
    counts = post.expected_transition_counts(weights)
    assert torch.allclose(counts, total, atol=TOL, rtol=0)


@pytest.mark.parametrize("kind,horizon,timed", [CASES[0], CASES[1], CASES[3], CASES[4]])
def test_loglik_matches_pyro_discrete_hmm(kind, horizon, timed):
    """Pyro's DiscreteHMM puts its initial state at time -1, *before* the first
    observation; a first transition whose every row is our ``log_initial`` (out of a dummy
    time -1 state) gives exactly our model."""
    mdp, policy, obs, trajs = make_case(kind, horizon, timed, seed=11)
    post = ground_truth_posterior(mdp, policy, obs, trajs)
    hmm = post.hmm
    P = hmm.num_pairs
    for n, tr in enumerate(trajs):
        L = len(tr)
        steps = [hmm.log_initial.expand(P, P)] + [hmm.transition_at(t) for t in range(L - 1)]
        d = pdist.DiscreteHMM(torch.zeros(P, dtype=torch.float64), torch.stack(steps),
                              pdist.Categorical(logits=hmm.log_emission))
        value = mdp.pair_index[tr.states, tr.actions]
        assert abs(float(d.log_prob(value) - post.log_likelihood[n])) < 1e-9


def test_loglik_gradient_matches_pyro():
    mdp, policy, _, trajs = make_case("feature_noise", None, False, seed=2, lengths=(4, 3))
    rel = torch.tensor([0.9, 0.7, 0.85], dtype=torch.float64, requires_grad=True)
    obs = FeatureNoise(reliability=rel)
    post = ground_truth_posterior(mdp, policy, obs, trajs)
    (g_ours,) = torch.autograd.grad(post.log_likelihood.sum(), rel)
    hmm = pair_hmm(mdp, policy, obs)
    P = hmm.num_pairs
    total = 0
    for tr in trajs:
        steps = [hmm.log_initial.expand(P, P)] + [hmm.log_transition] * (len(tr) - 1)
        d = pdist.DiscreteHMM(torch.zeros(P, dtype=torch.float64), torch.stack(steps),
                              pdist.Categorical(logits=hmm.log_emission))
        total = total + d.log_prob(mdp.pair_index[tr.states, tr.actions])
    (g_pyro,) = torch.autograd.grad(total, rel)
    assert torch.allclose(g_ours, g_pyro, atol=1e-9, rtol=0)


def test_perfect_observation_is_a_point_mass():
    mdp = random_mdp(seed=7)
    policy = random_policy(mdp, 7)
    g = torch.Generator().manual_seed(7)
    truth = mdp.rollout(policy, 3, 4, generator=g)
    trajs = [truth[0], Trajectory(truth[1].states[:2], truth[1].actions[:2]), truth[2]]
    post = ground_truth_posterior(mdp, policy, Perfect(), trajs)
    T = mdp.dense_transitions()
    for n, tr in enumerate(trajs):
        L = len(tr)
        o = mdp.pair_index[tr.states, tr.actions]
        onehot = torch.nn.functional.one_hot(o, mdp.num_pairs).to(torch.float64)
        assert torch.equal(post.pair_marginals[n, :L], onehot)
        s, a = tr.states, tr.actions
        ll = (torch.log(mdp.initial[s[0]]) + torch.log(policy[s, a]).sum()
              + torch.log(T[s[:-1], a[:-1], s[1:]]).sum())
        assert abs(float(post.log_likelihood[n] - ll)) < TOL
    draws = post.sample(50, torch.Generator().manual_seed(0))
    for n, tr in enumerate(trajs):
        L = len(tr)
        assert torch.all(draws.states[:, n, :L] == tr.states)
        assert torch.all(draws.actions[:, n, :L] == tr.actions)
        assert torch.all(draws.pairs[:, n, L:] == -1)
    emp = torch.stack([t.feature_counts(mdp) * trajectory_feature_scale(mdp, [len(t)])[0]
                       for t in trajs])
    assert torch.allclose(post.feature_expectations().per_trajectory, emp, atol=TOL, rtol=0)


@pytest.mark.parametrize("horizon", [None, 6])
def test_sparse_transition_operator_matches_log_space(horizon):
    """P >= 128 and a sparse pair chain: the CSR path must agree with logsumexp."""
    S, A = 80, 2
    rng = np.random.default_rng(0)
    T = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            nxt = rng.choice(S, size=2, replace=False)
            T[s, a, nxt] = [0.7, 0.3]
    psi = (rng.random((S, A, 3)) < 0.5).astype(float)
    mdp = TabularMDP(T, rng.random((S, A, 2)), np.full(S, 1 / S), 0.95, horizon,
                     obs_features=psi)
    policy = random_policy(mdp, 1)
    assert policy.dim() == (2 if horizon is None else 3)
    obs = FeatureNoise(reliability=[0.8, 0.7, 1.0])
    trajs = simulate(mdp, policy, obs, [6, 3, 5], seed=1)
    hmm = pair_hmm(mdp, policy, obs)
    assert _TransitionOps(hmm)._get(0)[2] is not None  # the sparse branch is exercised
    fast = ground_truth_posterior(mdp, policy, obs, trajs)
    ref = ground_truth_posterior(mdp, policy, obs, trajs, method="log")
    assert not fast.filtering.log_space.any() and ref.filtering.log_space.all()
    assert torch.allclose(fast.log_likelihood, ref.log_likelihood, atol=TOL, rtol=0)
    assert torch.allclose(fast.pair_marginals, ref.pair_marginals, atol=TOL, rtol=0)
    assert torch.allclose(fast.expected_transition_counts(), ref.expected_transition_counts(),
                          atol=TOL, rtol=0)
    assert torch.allclose(fast.smoothing.log_beta, ref.smoothing.log_beta, atol=1e-9, rtol=0)
    assert torch.allclose(fast.pairwise(2), ref.pairwise(2), atol=TOL, rtol=0)
    # FFBS on the sparse chain: every draw is a possible ground truth
    draws = fast.sample(200, torch.Generator().manual_seed(0))
    m = fast.batch.mask
    got = fast.pair_marginals.unsqueeze(0).expand(200, -1, -1, -1).gather(
        3, draws.pairs.clamp_min(0).unsqueeze(-1)).squeeze(-1)
    assert torch.all(got[:, m] > 0)


def test_inverse_cdf_never_returns_zero_weight():
    ninf = float("-inf")
    logw = torch.tensor([[0.0, ninf, 0.0, ninf]], dtype=torch.float64)
    u = torch.tensor([[0.0], [0.5], [0.999999], [1.0]], dtype=torch.float64)
    g = _inverse_cdf(logw.expand(4, 4), u)
    assert g.tolist() == [0, 2, 2, 2]  # u = 0.5 sits on the boundary after a zero weight
    g = _inverse_cdf(torch.tensor([[ninf, -1e3, ninf]], dtype=torch.float64),
                     torch.tensor([[0.0]], dtype=torch.float64))
    assert g.tolist() == [1]


def random_hmm(P, T_steps=None, seed=0):
    """Arbitrary log-potentials (rows not normalized, some -inf): the recursions must be
    exact for any non-negative potentials, not only for stochastic matrices."""
    g = torch.Generator().manual_seed(seed)

    def logs(*shape):
        x = torch.randn(*shape, generator=g, dtype=torch.float64) * 1.5
        return x.masked_fill(torch.rand(*shape, generator=g) < 0.3, float("-inf"))

    LT = logs(P, P) if T_steps is None else logs(T_steps - 1, P, P)
    LE = logs(P, P)
    LE.diagonal().copy_(torch.zeros(P, dtype=torch.float64))  # every pair can be seen
    LI = logs(P)
    LI[0] = 0.0
    pairs = torch.stack([torch.arange(P), torch.zeros(P, dtype=torch.long)], 1)
    feats = torch.randn(P, 2, generator=g, dtype=torch.float64)
    return PairHMM(LI, LT, LE, pairs, feats, 0.8)


def brute_force_hmm(hmm, obs):
    P, L = hmm.num_pairs, len(obs)
    seqs = torch.tensor(list(itertools.product(range(P), repeat=L)), dtype=torch.long)
    lp = hmm.log_initial[seqs[:, 0]] + hmm.log_emission[seqs[:, 0], obs[0]]
    for t in range(1, L):
        lp = (lp + hmm.transition_at(t - 1)[seqs[:, t - 1], seqs[:, t]]
              + hmm.log_emission[seqs[:, t], obs[t]])
    ll = torch.logsumexp(lp, 0)
    w = torch.exp(lp - ll)
    marg = torch.zeros(L, P, dtype=torch.float64)
    for t in range(L):
        marg[t].index_add_(0, seqs[:, t], w)
    return ll, marg


@pytest.mark.parametrize("method,grad", [("auto", False), ("log", False), ("auto", True)])
@pytest.mark.parametrize("timed", [False, True])
def test_arbitrary_potentials_ragged_match_brute_force(timed, method, grad):
    """``grad=True`` runs the autograd-friendly (no in-place buffers) recursion."""
    P, lengths = 5, [4, 1, 3, 2]
    hmm = random_hmm(P, 4 if timed else None, seed=21)
    if grad:
        hmm.log_transition.requires_grad_(True)
    g = torch.Generator().manual_seed(3)
    obs = [torch.randint(0, P, (L,), generator=g) for L in lengths]
    mdp = TabularMDP(np.ones((P, 1, P)) / P, np.zeros((P, 1, 1)), np.ones(P) / P, 0.9)
    batch = observed_batch(mdp, [Trajectory(o, torch.zeros_like(o)) for o in obs])
    f = forward_filter(hmm, batch, method=method, strict=False)
    sm = backward_smoother(hmm, batch, f, method=method)
    for n, o in enumerate(obs):
        with torch.no_grad():
            ll, marg = brute_force_hmm(hmm, o)
        if torch.isneginf(ll):
            assert torch.isneginf(f.log_likelihood[n]) and torch.all(sm.pair_marginals[n] == 0)
            continue
        assert abs(float(f.log_likelihood[n].detach() - ll)) < TOL
        assert torch.allclose(sm.pair_marginals[n, :len(o)].detach(), marg, atol=TOL, rtol=0)
    assert int(torch.isfinite(f.log_likelihood).sum()) >= 3
    if grad:  # the likelihood is differentiable in the potentials
        f.log_likelihood[torch.isfinite(f.log_likelihood)].sum().backward()
        assert torch.isfinite(hmm.log_transition.grad).all()


def _chain_hmm(log_switch, log_emission):
    """Two pairs, a self-loop chain with switching log-probability ``log_switch``."""
    stay = math.log1p(-math.exp(log_switch)) if log_switch > -700 else 0.0
    LT = torch.tensor([[stay, log_switch], [log_switch, stay]], dtype=torch.float64)
    return PairHMM(torch.tensor([0.0, float("-inf")], dtype=torch.float64), LT,
                   torch.as_tensor(log_emission, dtype=torch.float64),
                   torch.tensor([[0, 0], [1, 0]]), torch.eye(2, dtype=torch.float64), 0.9)


def _batch(mdp_like_pairs):
    mdp = TabularMDP(np.ones((2, 1, 2)) / 2, np.zeros((2, 1, 1)), [0.5, 0.5], 0.9)
    return observed_batch(mdp, [Trajectory(p, [0] * len(p)) for p in mdp_like_pairs])


def test_underflow_falls_back_to_log_space():
    """A switch of probability e^-1000 is the only explanation: exp() underflows to 0 in
    probability space, yet the answer must be the exact log-space one, not an error."""
    ninf = float("-inf")
    hmm = _chain_hmm(-1000.0, [[0.0, ninf], [ninf, 0.0]])  # perfect observations
    batch = _batch([[0, 1, 1], [0, 0, 0]])
    f = forward_filter(hmm, batch)
    assert f.log_space.tolist() == [True, False]
    assert abs(float(f.log_likelihood[0]) + 1000.0) < 1e-12
    assert abs(float(f.log_likelihood[1])) < 1e-12
    post = posterior_from_hmm(hmm, batch, 2, 1)
    assert torch.equal(post.pair_marginals[0], torch.eye(2, dtype=torch.float64)[[0, 1, 1]])
    draws = post.sample(20, torch.Generator().manual_seed(0))
    assert torch.all(draws.pairs[:, 0] == torch.tensor([0, 1, 1]))
    # A small normalizer (below the floor, still representable) also takes the exact path.
    hmm2 = _chain_hmm(math.log(1e-3), [[0.0, -300.0], [ninf, 0.0]])
    b2 = _batch([[1, 1, 1, 1]])
    f2 = forward_filter(hmm2, b2)
    assert f2.log_space.all() and math.exp(-300) < RESCALE_FLOOR
    ref = forward_filter(hmm2, b2, method="log")
    assert abs(float(f2.log_likelihood[0] - ref.log_likelihood[0])) < 1e-10


def test_backward_only_fallback_refreshes_the_filter():
    """The filter is sure of pair 0 (prior odds 1e120 : 1), the 30 observations favour
    pair 1 by 1e5 per step: no forward normalizer is tiny, but the smoothing normalizer at
    t = 0 is ~1e-115, so the backward pass (and then the filter) go to log space."""
    ninf = float("-inf")
    LT = torch.tensor([[0.0, ninf], [ninf, 0.0]], dtype=torch.float64)  # no switching
    LE = torch.tensor([[math.log1p(-1e-5), math.log(1e-5)], [ninf, 0.0]], dtype=torch.float64)
    hmm = PairHMM(torch.tensor([0.0, math.log(1e-120)], dtype=torch.float64), LT, LE,
                  torch.tensor([[0, 0], [1, 0]]), torch.eye(2, dtype=torch.float64), 0.9)
    batch = _batch([[1] * 30])
    f = forward_filter(hmm, batch)
    assert not f.log_space.any()
    post = posterior_from_hmm(hmm, batch, 2, 1)
    assert post.smoothing.log_space.all() and post.filtering.log_space.all()
    ref = posterior_from_hmm(hmm, batch, 2, 1, method="log")
    exact = float(np.logaddexp(30 * math.log(1e-5), math.log(1e-120)))
    assert abs(float(post.log_likelihood[0]) - exact) < 1e-9
    assert torch.allclose(post.pair_marginals, ref.pair_marginals, atol=TOL, rtol=0)
    assert torch.allclose(post.filtering.log_alpha, ref.filtering.log_alpha, atol=1e-9,
                          rtol=0)
    assert abs(float(post.pair_marginals[0, 0, 1]) - 1.0) < 1e-12


# ---------------------------------------------------------------------- sampling
def test_ffbs_frequencies_match_marginals_and_pairwise():
    mdp = random_mdp(S=3, A=2, seed=13)
    policy = random_policy(mdp, 13)
    obs = obs_model_of("known", mdp, 13)
    trajs = simulate(mdp, policy, obs, [4, 3, 2], seed=13)
    post = ground_truth_posterior(mdp, policy, obs, trajs)
    P = mdp.num_pairs
    assert P <= 6
    draws = post.sample(NUM_DRAWS, torch.Generator().manual_seed(1))
    assert draws.pairs.shape == (NUM_DRAWS, 3, 4)
    xi = post.pairwise()
    for n, tr in enumerate(trajs):
        L = len(tr)
        for t in range(L):
            freq = torch.bincount(draws.pairs[:, n, t], minlength=P).double() / NUM_DRAWS
            assert 0.5 * (freq - post.pair_marginals[n, t]).abs().sum() < TV_BOUND
        for t in range(L - 1):
            joint = torch.bincount(draws.pairs[:, n, t] * P + draws.pairs[:, n, t + 1],
                                   minlength=P * P).double().reshape(P, P) / NUM_DRAWS
            assert 0.5 * (joint - xi[n, t]).abs().sum() < TV_BOUND
        assert torch.all(draws.pairs[:, n, L:] == -1)
        # every draw has positive posterior probability
        _, marg, _, _ = brute_force(mdp, policy, obs, tr)
        assert torch.all(marg.gather(1, draws.pairs[:, n, :L].t()) > 0)
    # whole-trajectory joint of the length-3 observation (P^3 cells) vs enumeration
    n, L = 1, 3
    seqs = draws.pairs[:, n, :L]
    code = (seqs * torch.tensor([P * P, P, 1])).sum(1)
    freq = torch.bincount(code, minlength=P ** 3).double() / NUM_DRAWS
    exact = _joint_posterior(mdp, policy, obs, trajs[n])
    assert 0.5 * (freq - exact).abs().sum() < 0.05
    # conversions
    tr0 = draws.trajectories(0)
    assert [len(t) for t in tr0] == [4, 3, 2]
    assert torch.equal(mdp.pair_index[tr0[2].states, tr0[2].actions], draws.pairs[0, 2, :2])
    assert len(post.sample(2).trajectories()) == 2
    # determinism for a seeded generator
    again = post.sample(NUM_DRAWS, torch.Generator().manual_seed(1))
    assert torch.equal(again.pairs, draws.pairs)


def _joint_posterior(mdp, policy, obs, tr):
    P, L = mdp.num_pairs, len(tr)
    seqs = torch.tensor(list(itertools.product(range(P), repeat=L)))
    hmm = pair_hmm(mdp, policy, obs)
    o = mdp.pair_index[tr.states, tr.actions]
    lp = hmm.log_initial[seqs[:, 0]] + hmm.log_emission[seqs[:, 0], o[0]]
    for t in range(1, L):
        lp = lp + hmm.log_transition[seqs[:, t - 1], seqs[:, t]] + hmm.log_emission[seqs[:, t],
                                                                                   o[t]]
    return torch.softmax(lp, 0)


@pytest.mark.parametrize("horizon", [None, 4])
def test_sampled_feature_expectations_agree_with_exact(horizon):
    mdp, policy, obs, trajs = make_case("feature_noise", horizon, horizon is not None, seed=17)
    post = ground_truth_posterior(mdp, policy, obs, trajs)
    exact = post.feature_expectations()
    est = post.sampled_feature_expectations(NUM_DRAWS, torch.Generator().manual_seed(2))
    assert est.num_samples == NUM_DRAWS and exact.num_samples is None
    assert torch.all(est.standard_error > 0)
    z = (est.mean - exact.mean).abs() / est.standard_error
    assert torch.all(z < 4.5), z
    # the per-trajectory estimates too (loose: 20000 draws)
    assert torch.allclose(est.per_trajectory, exact.per_trajectory, atol=0.05 * (
        float(exact.per_trajectory.abs().max()) + 1), rtol=0)
    if horizon is None:  # the infinite-horizon scale is applied (short trajectories)
        assert torch.all(post.batch.scale > 1)


# ---------------------------------------------------------------------- bad input
def test_observed_pair_outside_valid_pairs_names_trajectory_and_step():
    mdp, policy, obs, trajs = make_case("known", None, False, seed=3)
    s, a = (int(i) for i in (~mdp.allowed).nonzero()[0])
    bad = Trajectory(torch.cat([trajs[0].states[:2], torch.tensor([s])]),
                     torch.cat([trajs[0].actions[:2], torch.tensor([a])]))
    with pytest.raises(DataValidationError) as e:
        ground_truth_posterior(mdp, policy, obs, [trajs[1], bad])
    assert "trajectories[1]" in str(e.value) and "step 2" in str(e.value)
    assert e.value.index == 2
    with pytest.raises(DataValidationError, match=r"trajectories\[0\]"):
        ground_truth_posterior(mdp, policy, obs, [Trajectory([0, 99], [0, 0])])


def test_impossible_observations_raise_and_never_nan():
    mdp = random_mdp(seed=3)
    policy = random_policy(mdp, 3)
    T = mdp.dense_transitions()
    vp = mdp.valid_pairs
    # a consecutive pair of valid pairs with T(s' | s, a) = 0: impossible under Perfect()
    P = mdp.num_pairs
    zero = [(p, q) for p in range(P) for q in range(P)
            if T[vp[p, 0], vp[p, 1], vp[q, 0]] == 0 and mdp.initial[vp[p, 0]] > 0]
    p, q = zero[0]
    good = mdp.rollout(policy, 1, 3, generator=torch.Generator().manual_seed(0))[0]
    # (a step after the vanishing one, too: no NaN may appear there either)
    imp = Trajectory([int(good.states[0]), int(vp[p, 0]), int(vp[q, 0]), int(vp[q, 0])],
                     [int(good.actions[0]), int(vp[p, 1]), int(vp[q, 1]), int(vp[q, 1])])
    # make step 1 reachable, so the mass vanishes exactly at step 2
    if T[good.states[0], good.actions[0], vp[p, 0]] == 0 or policy[vp[p, 0], vp[p, 1]] == 0:
        imp = Trajectory([int(vp[p, 0]), int(vp[q, 0]), int(vp[q, 0])],
                         [int(vp[p, 1]), int(vp[q, 1]), int(vp[q, 1])])
        step = 1
    else:
        step = 2
    with pytest.raises(DataValidationError) as e:
        ground_truth_posterior(mdp, policy, Perfect(), [good, imp])
    assert "trajectories[1]" in str(e.value) and f"step {step}" in str(e.value)
    assert e.value.index == step and "impossible" in str(e.value)
    # a state with p0 = 0 observed at step 0
    s0 = int((mdp.initial == 0).nonzero()[0, 0])
    a0 = int(mdp.allowed[s0].nonzero()[0, 0])
    with pytest.raises(DataValidationError) as e:
        ground_truth_posterior(mdp, policy, Perfect(), [Trajectory([s0], [a0])])
    assert e.value.index == 0 and "trajectories[0]" in str(e.value)
    # strict=False: -inf log-likelihood, zero filter, no NaN anywhere
    for method in ("auto", "log"):
        hmm = pair_hmm(mdp, policy, Perfect())
        batch = observed_batch(mdp, [good, imp])
        f = forward_filter(hmm, batch, method=method, strict=False)
        assert torch.isneginf(f.log_likelihood[1]) and torch.isfinite(f.log_likelihood[0])
        for x in (f.log_alpha, f.filtered, f.log_normalizers, f.log_likelihood):
            assert not torch.isnan(x).any()
        assert torch.all(f.filtered[1, step:] == 0)
        sm = backward_smoother(hmm, batch, f, method=method)
        assert not torch.isnan(sm.pair_marginals).any() and not torch.isnan(sm.log_beta).any()
        assert torch.all(sm.pair_marginals[1] == 0)
        assert abs(float(sm.pair_marginals[0, :3].sum()) - 3) < 1e-12


def test_feature_noise_hard_feature_makes_observation_impossible():
    """Reliability exactly 1 on feature 0: a ground truth disagreeing on psi_0 cannot emit
    the observation; if no reachable one agrees, the error names the step."""
    mdp = random_mdp(seed=3)
    policy = random_policy(mdp, 3)
    obs = FeatureNoise(reliability=[1.0, 0.7, 0.85])
    hmm = pair_hmm(mdp, policy, obs)
    # restrict the chain so only pair 0 can ever occur, then observe a pair with another
    # psi_0 value
    psi0 = mdp.obs_features[mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1], 0]
    other = int((psi0 != psi0[0]).nonzero()[0, 0])
    ninf = torch.full_like(hmm.log_initial, float("-inf"))
    only0 = PairHMM(ninf.index_fill(0, torch.tensor([0]), 0.0),
                    torch.full_like(hmm.log_transition, float("-inf")).index_fill(
                        1, torch.tensor([0]), 0.0),
                    hmm.log_emission, hmm.pairs, hmm.features, hmm.discount)
    vp = mdp.valid_pairs
    batch = observed_batch(mdp, [Trajectory(vp[[0, 0, other], 0], vp[[0, 0, other], 1])])
    with pytest.raises(DataValidationError) as e:
        forward_filter(only0, batch)
    assert e.value.index == 2 and "trajectories[0]" in str(e.value)


def test_invalid_hmm_and_arguments():
    mdp, policy, obs, trajs = make_case("known", None, False, seed=3)
    hmm = pair_hmm(mdp, policy, obs)
    batch = observed_batch(mdp, trajs)
    nan = PairHMM(hmm.log_initial.clone().index_fill(0, torch.tensor([1]), float("nan")),
                  hmm.log_transition, hmm.log_emission, hmm.pairs, hmm.features, hmm.discount)
    with pytest.raises(MDPValidationError, match="log_initial"):
        forward_filter(nan, batch)
    with pytest.raises(MDPValidationError, match="method"):
        forward_filter(hmm, batch, method="fast")
    # a batch of observation models (reliability [B, M]) is not one pair-HMM
    batched = pair_hmm(mdp, policy, FeatureNoise(reliability=[[0.9, 0.8, 0.7]] * 2))
    with pytest.raises(MDPValidationError, match="log_emission"):
        forward_filter(batched, batch)
    post = ground_truth_posterior(mdp, policy, obs, trajs)
    with pytest.raises(MDPValidationError):
        post.sample(0)
    with pytest.raises(MDPValidationError):
        post.pairwise(5)
    # a finite-horizon MDP rejects trajectories longer than the horizon
    fmdp, fpol, fobs, _ = make_case("known", 4, True, seed=3)
    long = Trajectory([0] * 5, [int(fmdp.allowed[0].nonzero()[0, 0])] * 5)
    with pytest.raises(DataValidationError, match="horizon"):
        ground_truth_posterior(fmdp, fpol, fobs, [long])


def brute_force_hmm_evidence(hmm, obs, evidence):
    """Brute force with an extra per-step log-potential ``evidence [L, P]``."""
    P, L = hmm.num_pairs, len(obs)
    seqs = torch.tensor(list(itertools.product(range(P), repeat=L)), dtype=torch.long)
    lp = hmm.log_initial[seqs[:, 0]] + hmm.log_emission[seqs[:, 0], obs[0]] + \
        evidence[0, seqs[:, 0]]
    for t in range(1, L):
        lp = (lp + hmm.transition_at(t - 1)[seqs[:, t - 1], seqs[:, t]]
              + hmm.log_emission[seqs[:, t], obs[t]] + evidence[t, seqs[:, t]])
    ll = torch.logsumexp(lp, 0)
    w = torch.exp(lp - ll)
    marg = torch.zeros(L, P, dtype=torch.float64)
    for t in range(L):
        marg[t].index_add_(0, seqs[:, t], w)
    return ll, marg


@pytest.mark.parametrize("method", ["auto", "log"])
@pytest.mark.parametrize("timed", [False, True])
def test_per_step_evidence_matches_brute_force(timed, method):
    """ObservedBatch.log_evidence multiplies extra per-step potentials into the emissions."""
    P, lengths = 5, [4, 1, 3, 2]
    hmm = random_hmm(P, 4 if timed else None, seed=5)
    g = torch.Generator().manual_seed(8)
    obs = [torch.randint(0, P, (L,), generator=g) for L in lengths]
    mdp = TabularMDP(np.ones((P, 1, P)) / P, np.zeros((P, 1, 1)), np.ones(P) / P, 0.9)
    batch = observed_batch(mdp, [Trajectory(o, torch.zeros_like(o)) for o in obs])
    ev = torch.randn(len(obs), max(lengths), P, generator=g, dtype=torch.float64) * 3
    eb = batch.with_evidence(ev)
    f = forward_filter(hmm, eb, method=method, strict=False)
    sm = backward_smoother(hmm, eb, f, method=method)
    plain = forward_filter(hmm, batch, method=method, strict=False)
    checked = 0
    for n, o in enumerate(obs):
        ll, marg = brute_force_hmm_evidence(hmm, o, ev[n, :len(o)])
        if torch.isneginf(ll):
            continue
        checked += 1
        assert abs(float(f.log_likelihood[n] - ll)) < TOL
        assert torch.allclose(sm.pair_marginals[n, :len(o)], marg, atol=TOL, rtol=0)
        assert abs(float(f.log_likelihood[n] - plain.log_likelihood[n])) > 1e-6
    assert checked >= 3
    with pytest.raises(MDPValidationError, match="log_evidence"):
        batch.with_evidence(ev[:, :1])
