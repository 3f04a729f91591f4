"""The scaled forward-backward and FFBS against brute-force enumeration and Pyro.

The reference enumerates every ground-truth trajectory from the MDP's own ``p0``, policy and
dense dynamics, with emissions from the loop form of Eq. 6 (``eq6_reference``) or a given
confusion matrix: it shares no code with the pair-HMM or the recursions.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pyro.distributions as pdist
import pytest
import torch
from eq6_reference import brute_obs_matrix
from hypothesis import event, given, settings
from hypothesis import strategies as st

from rimeo_ppl.data import DataValidationError, NoisyTrajectory, Trajectory, observed_batch
from rimeo_ppl.inference.forward_backward import backward_smoother, ffbs_sample, forward_filter
from rimeo_ppl.mdp import TabularMDP
from rimeo_ppl.models.observation import (
    ConfidenceEvidence,
    FeatureNoise,
    KnownObservation,
    Perfect,
)
from rimeo_ppl.models.pair_hmm import pair_hmm
from rimeo_ppl.planning import soft_policy

TOL = 1e-10
#: FFBS checks: 20000 draws; a per-step marginal over <= 8 pairs has an expected total
#: variation of about 0.4 sqrt(8 / 20000) ~ 0.008, so 0.03 fails only for a real bug.
NUM_DRAWS = 20000
TV_BOUND = 0.03


def random_mdp(S=4, A=3, K=3, M=3, seed=0, horizon=None, discount=0.9):
    """A small random MDP with disallowed actions, zero transitions and a zero in p0."""
    rng = np.random.default_rng(seed)
    allowed = rng.random((S, A)) < 0.7
    allowed[np.arange(S), rng.integers(A, size=S)] = True
    allowed[0, A - 1] = False
    allowed[0, 0] = True
    T = rng.random((S, A, S)) * (rng.random((S, A, S)) < 0.6)
    T[np.arange(S)[:, None], np.arange(A)[None, :], rng.integers(S, size=(S, A))] += 0.5
    T /= T.sum(-1, keepdims=True)
    p0 = rng.random(S) + 0.1
    p0[S - 1] = 0.0
    p0 /= p0.sum()
    psi = (rng.random((S, A, M)) < 0.5).astype(float)
    return TabularMDP(T, rng.random((S, A, K)), p0, discount, horizon, obs_features=psi,
                      allowed=allowed)


def random_policy(mdp, seed=0, scale=2.0):
    g = torch.Generator().manual_seed(seed)
    return soft_policy(mdp, torch.randn(mdp.num_reward_features, generator=g,
                                        dtype=torch.float64) * scale)


def emission_matrix(kind, mdp, rel, seed=0):
    """(observation model, its dense matrix [g, o] by loops)."""
    if kind == "known":
        rng = np.random.default_rng(seed)
        P = mdp.num_pairs
        Mx = rng.random((P, P)) * (rng.random((P, P)) < 0.5) + np.eye(P)
        Mx /= Mx.sum(1, keepdims=True)
        return KnownObservation(Mx), Mx
    normalized = kind == "feature_noise"
    return (FeatureNoise(reliability=rel, normalized=normalized),
            brute_obs_matrix(mdp, rel, normalized=normalized))


def brute_force(mdp, policy, O, traj, evidence=None):
    """Enumerate every ground truth: (log-lik, marginals [L, P])."""
    P, L = mdp.num_pairs, len(traj)
    vp = mdp.valid_pairs
    seqs = torch.tensor(list(itertools.product(range(P), repeat=L)), dtype=torch.long)
    s, a = vp[seqs, 0], vp[seqs, 1]
    pol = torch.as_tensor(policy)
    pi = (lambda t: pol[t]) if pol.dim() == 3 else (lambda t: pol)
    T = torch.as_tensor(mdp.transitions.to_dense() if mdp.transitions.is_sparse
                        else mdp.transitions)
    logO = torch.as_tensor(O).log()
    o = mdp.pair_index[traj.states, traj.actions]
    lp = torch.log(mdp.initial[s[:, 0]]) + torch.log(pi(0)[s[:, 0], a[:, 0]])
    for t in range(1, L):
        lp = lp + torch.log(T[s[:, t - 1], a[:, t - 1], s[:, t]])
        lp = lp + torch.log(pi(t)[s[:, t], a[:, t]])
    for t in range(L):
        lp = lp + logO[seqs[:, t], o[t]]
        if evidence is not None:
            lp = lp + evidence[t][seqs[:, t]]
    ll = torch.logsumexp(lp, 0)
    w = torch.exp(lp - ll)
    marg = torch.zeros(L, P, dtype=torch.float64)
    for t in range(L):
        marg[t].index_add_(0, seqs[:, t], w)
    return ll, marg


def observe(mdp, policy, O, lengths, seed=0, scores=False):
    """Ground-truth rollouts and observations drawn from the rows of ``O``."""
    g = torch.Generator().manual_seed(seed)
    truth = mdp.rollout(policy, len(lengths), max(lengths), seed=g)
    O = torch.as_tensor(O)
    out = []
    for tr, L in zip(truth, lengths):
        gp = mdp.pair_index[tr.states[:L], tr.actions[:L]]
        o = torch.multinomial(O[gp], 1, generator=g).squeeze(1)
        pr = mdp.valid_pairs[o]
        if scores:
            c = torch.rand(L, generator=g, dtype=torch.float64) * 0.9 + 0.05
            out.append(NoisyTrajectory(pr[:, 0], pr[:, 1], c))
        else:
            out.append(Trajectory(pr[:, 0], pr[:, 1]))
    return out


def run(mdp, policy, model, trajs, missing=()):
    """Pair-HMM, batch (scores at the steps ``missing`` removed), filter, smoother."""
    hmm = pair_hmm(mdp, policy, model)
    batch = observed_batch(mdp, trajs)
    for n, t in missing:
        batch.confidence[n, t] = float("nan")
    f = forward_filter(hmm, batch)
    return hmm, batch, f, backward_smoother(hmm, batch, f)


CASES = [  # (observation model, horizon, time-indexed policy)
    ("known", None, False),
    ("feature_noise", None, False),
    ("feature_noise_raw", None, False),
    ("known", 4, True),
    ("feature_noise", 4, True),
]


@pytest.mark.parametrize("kind,horizon,timed", CASES)
def test_loglik_and_marginals_match_brute_force(kind, horizon, timed):
    mdp = random_mdp(seed=3, horizon=horizon)
    policy = random_policy(mdp, 3)
    model, O = emission_matrix(kind, mdp, [1.0, 0.7, 0.85], seed=3)
    trajs = observe(mdp, policy, O, [4, 2, 3, 1], seed=3)
    hmm, batch, f, sm = run(mdp, policy, model, trajs)
    assert hmm.time_indexed == timed
    for n, tr in enumerate(trajs):
        L = len(tr)
        ll, marg = brute_force(mdp, policy, O, tr)
        assert abs(float(f.log_likelihood[n] - ll)) < TOL
        torch.testing.assert_close(sm.pair_marginals[n, :L], marg, rtol=0, atol=TOL)
        assert torch.all(sm.pair_marginals[n, L:] == 0)
    for x in (f.log_alpha, f.log_scale, sm.log_beta, sm.pair_marginals):
        assert not torch.isnan(x).any()
    # the filter is the normalized alpha
    torch.testing.assert_close(f.filtered.sum(-1), torch.ones(4, 4, dtype=torch.float64))


@settings(max_examples=25, deadline=None)
@given(S=st.integers(2, 4), A=st.integers(1, 3), seed=st.integers(0, 10**6),
       horizon=st.sampled_from([None, 3]), lengths=st.lists(st.integers(1, 3), min_size=1,
                                                           max_size=3))
def test_random_mdps_match_brute_force(S, A, seed, horizon, lengths):
    """Property: on random MDPs (masks, zeros), any ragged batch matches enumeration."""
    mdp = random_mdp(S=S, A=A, seed=seed, horizon=horizon)
    policy = random_policy(mdp, seed)
    rel = np.random.default_rng(seed).uniform(0.55, 0.95, size=3)
    model, O = emission_matrix("feature_noise", mdp, rel)
    trajs = observe(mdp, policy, O, lengths, seed=seed)
    _, _, f, sm = run(mdp, policy, model, trajs)
    for n, tr in enumerate(trajs):
        ll, marg = brute_force(mdp, policy, O, tr)
        assert abs(float(f.log_likelihood[n] - ll)) < TOL
        torch.testing.assert_close(sm.pair_marginals[n, :len(tr)], marg, rtol=0, atol=TOL)


def test_confidence_evidence_matches_brute_force_and_missing_scores():
    mdp = random_mdp(seed=5, horizon=4)
    policy = random_policy(mdp, 5)
    rel = [0.8, 0.7, 0.9]
    base = FeatureNoise(reliability=rel)
    O = brute_obs_matrix(mdp, rel)
    K = brute_obs_matrix(mdp, rel, normalized=False)
    trajs = observe(mdp, policy, O, [4, 3, 2], seed=5, scores=True)
    missing = [(0, 0), (2, 1)]  # steps without a score
    _, _, f, sm = run(mdp, policy, ConfidenceEvidence(base, 0.5), trajs, missing)
    _, _, f0, _ = run(mdp, policy, base, trajs)
    for n, tr in enumerate(trajs):
        o = mdp.pair_index[tr.states, tr.actions]
        ev = []
        for t in range(len(tr)):
            c = float(tr.confidence[t])
            if (n, t) in missing:
                ev.append(torch.zeros(mdp.num_pairs, dtype=torch.float64))
                continue
            z = (math.log(c) - torch.as_tensor(np.log(K[:, int(o[t])]))) / 0.5
            ev.append(-0.5 * z**2 - math.log(0.5 * math.sqrt(2 * math.pi)))
        ll, marg = brute_force(mdp, policy, O, tr, ev)
        assert abs(float(f.log_likelihood[n] - ll)) < TOL
        torch.testing.assert_close(sm.pair_marginals[n, :len(tr)], marg, rtol=0, atol=TOL)
        assert abs(float(f.log_likelihood[n] - f0.log_likelihood[n])) > 1e-6


def test_loglik_and_gradient_match_pyro_discrete_hmm():
    """Pyro's DiscreteHMM puts its initial state before the first observation: a first
    transition whose every row is our initial distribution gives exactly our model."""
    mdp = random_mdp(seed=11, horizon=4)
    policy = random_policy(mdp, 11)
    trajs = observe(mdp, policy, brute_obs_matrix(mdp, [0.9, 0.7, 0.85]), [4, 3], seed=11)
    rel = torch.tensor([0.9, 0.7, 0.85], dtype=torch.float64, requires_grad=True)
    model = FeatureNoise(reliability=rel)
    hmm, batch, f, _ = run(mdp, policy, model, trajs)
    (g_ours,) = torch.autograd.grad(f.log_likelihood.sum(), rel)
    P = hmm.num_pairs
    log_init, log_trans = hmm.dense(4)
    total = 0
    for tr in trajs:
        L = len(tr)
        steps = torch.cat([log_init.expand(1, P, P), log_trans[:L - 1]])
        d = pdist.DiscreteHMM(torch.zeros(P, dtype=torch.float64), steps,
                              pdist.Categorical(logits=model.log_matrix(mdp)))
        total = total + d.log_prob(mdp.pair_index[tr.states, tr.actions])
    assert abs(float((total - f.log_likelihood.sum()).detach())) < 1e-9
    (g_pyro,) = torch.autograd.grad(total, rel)
    torch.testing.assert_close(g_ours, g_pyro, rtol=0, atol=1e-9)


def test_perfect_observation_is_a_point_mass():
    mdp = random_mdp(seed=7)
    policy = random_policy(mdp, 7)
    truth = mdp.rollout(policy, 3, 4, seed=torch.Generator().manual_seed(7))
    trajs = [truth[0], Trajectory(truth[1].states[:2], truth[1].actions[:2]), truth[2]]
    hmm, batch, f, sm = run(mdp, policy, Perfect(), trajs)
    T = mdp.dense_transitions()
    for n, tr in enumerate(trajs):
        L = len(tr)
        o = mdp.pair_index[tr.states, tr.actions]
        onehot = torch.nn.functional.one_hot(o, mdp.num_pairs).to(torch.float64)
        assert torch.equal(sm.pair_marginals[n, :L], onehot)
        s, a = tr.states, tr.actions
        ll = (torch.log(mdp.initial[s[0]]) + torch.log(policy[s, a]).sum()
              + torch.log(T[s[:-1], a[:-1], s[1:]]).sum())
        assert abs(float(f.log_likelihood[n] - ll)) < TOL
    draws = ffbs_sample(hmm, batch, f, 50, seed=0)
    for n, tr in enumerate(trajs):
        L = len(tr)
        assert torch.all(draws.states[:, n, :L] == tr.states)
        assert torch.all(draws.pairs[:, n, L:] == -1)


def test_large_rewards_and_tiny_emissions_do_not_underflow():
    """A policy factor of e^-800 and emissions of 1e-200: exact against log-space numpy."""
    S = 3
    T = np.zeros((S, 2, S))
    T[:, 0, :] = np.eye(S)  # stay
    T[:, 1, :] = np.roll(np.eye(S), 1, 1)  # move on
    phi = np.zeros((S, 2, 1))
    phi[:, 0, 0] = 800.0  # staying is e^800 times more likely than moving
    mdp = TabularMDP(T, phi, [1.0, 0.0, 0.0], 0.9, 6, obs_features=np.eye(6).reshape(S, 2, 6))
    policy = soft_policy(mdp, torch.ones(1, dtype=torch.float64))
    P = mdp.num_pairs
    Mx = np.full((P, P), 1e-200) + np.eye(P)
    Mx /= Mx.sum(1, keepdims=True)
    # the observations say "move" at every step: only the e^-800 path explains them well
    trajs = [Trajectory([0, 1, 2, 0, 1, 2], [1, 1, 1, 1, 1, 1])]
    _, _, f, sm = run(mdp, policy, KnownObservation(Mx), trajs)
    ll, marg = brute_force(mdp, policy, Mx, trajs[0])
    assert np.isfinite(float(ll))
    assert abs(float(f.log_likelihood[0] - ll)) < 1e-9 * abs(float(ll))
    torch.testing.assert_close(sm.pair_marginals[0], marg, rtol=0, atol=1e-10)
    assert not torch.isnan(sm.pair_marginals).any()


def test_long_trajectories_are_exact_without_a_fallback():
    """400 steps: the log-likelihood (~ -600) accumulates in the scale, never underflows."""
    mdp = random_mdp(seed=9, horizon=None)
    policy = random_policy(mdp, 9)
    rel = [0.8, 0.7, 0.9]
    O = brute_obs_matrix(mdp, rel)
    trajs = observe(mdp, policy, O, [400, 250], seed=9)
    _, _, f, sm = run(mdp, policy, FeatureNoise(reliability=rel), trajs)
    # reference: the same recursion in log space with numpy (logaddexp.reduce)
    vp = mdp.valid_pairs.numpy()
    T = mdp.dense_transitions().numpy()[vp[:, 0], vp[:, 1]][:, vp[:, 0]]
    pi = policy.numpy()[vp[:, 0], vp[:, 1]]
    with np.errstate(divide="ignore"):
        lT = np.log(T) + np.log(pi)[None, :]
        lO = np.log(O)
        l0 = np.log(mdp.initial.numpy()[vp[:, 0]]) + np.log(pi)
    for n, tr in enumerate(trajs):
        o = mdp.pair_index[tr.states, tr.actions].numpy()
        la = l0 + lO[:, o[0]]
        for t in range(1, len(tr)):
            la = np.logaddexp.reduce(la[:, None] + lT, axis=0) + lO[:, o[t]]
        ll = np.logaddexp.reduce(la)
        assert ll < -300
        assert abs(float(f.log_likelihood[n]) - ll) < 1e-9 * abs(ll)
    torch.testing.assert_close(sm.pair_marginals.sum(-1)[0],
                               torch.ones(400, dtype=torch.float64), rtol=0, atol=1e-12)


def test_ffbs_frequencies_match_marginals_and_the_joint():
    mdp = random_mdp(S=3, A=2, seed=13)
    policy = random_policy(mdp, 13)
    model, O = emission_matrix("known", mdp, None, 13)
    trajs = observe(mdp, policy, O, [4, 3, 2], seed=13)
    hmm, batch, f, sm = run(mdp, policy, model, trajs)
    P = mdp.num_pairs
    draws = ffbs_sample(hmm, batch, f, NUM_DRAWS, seed=1)
    assert draws.pairs.shape == (NUM_DRAWS, 3, 4)
    for n, tr in enumerate(trajs):
        L = len(tr)
        for t in range(L):
            freq = torch.bincount(draws.pairs[:, n, t], minlength=P).double() / NUM_DRAWS
            assert 0.5 * (freq - sm.pair_marginals[n, t]).abs().sum() < TV_BOUND
        assert torch.all(draws.pairs[:, n, L:] == -1)
    # the whole-trajectory joint of the length-3 observation (P^3 cells) vs enumeration
    n, L = 1, 3
    seqs = torch.tensor(list(itertools.product(range(P), repeat=L)))
    vp = mdp.valid_pairs
    Td = mdp.dense_transitions()
    o = mdp.pair_index[trajs[n].states, trajs[n].actions]
    s, a = vp[seqs, 0], vp[seqs, 1]
    lp = torch.log(mdp.initial[s[:, 0]] * policy[s[:, 0], a[:, 0]])
    logO = torch.as_tensor(O).log()
    for t in range(L):
        lp = lp + logO[seqs[:, t], o[t]]
        if t:
            lp = lp + torch.log(Td[s[:, t - 1], a[:, t - 1], s[:, t]] * policy[s[:, t], a[:, t]])
    exact = torch.softmax(lp, 0)
    code = (draws.pairs[:, n, :L] * torch.tensor([P * P, P, 1])).sum(1)
    freq = torch.bincount(code, minlength=P**3).double() / NUM_DRAWS
    assert 0.5 * (freq - exact).abs().sum() < 0.05
    assert torch.all(exact[code] > 0)  # every draw is a possible ground truth
    # conversions and determinism
    tr0 = draws.trajectories(0)
    assert [len(t) for t in tr0] == [4, 3, 2]
    assert torch.equal(ffbs_sample(hmm, batch, f, 30, seed=4).pairs,
                       ffbs_sample(hmm, batch, f, 30, seed=4).pairs)


def test_impossible_observations_raise_and_never_nan():
    mdp = random_mdp(seed=3)
    policy = random_policy(mdp, 3)
    T = mdp.dense_transitions()
    vp = mdp.valid_pairs
    P = mdp.num_pairs
    p, q = next((p, q) for p in range(P) for q in range(P)
                if T[vp[p, 0], vp[p, 1], vp[q, 0]] == 0 and mdp.initial[vp[p, 0]] > 0)
    good = mdp.rollout(policy, 1, 3, seed=torch.Generator().manual_seed(0))[0]
    imp = Trajectory([int(vp[p, 0]), int(vp[q, 0]), int(vp[q, 0])],
                     [int(vp[p, 1]), int(vp[q, 1]), int(vp[q, 1])])
    hmm = pair_hmm(mdp, policy, Perfect())
    batch = observed_batch(mdp, [good, imp])
    with pytest.raises(DataValidationError) as e:
        forward_filter(hmm, batch)
    assert "trajectories[1]" in str(e.value) and e.value.index == 1
    assert "impossible" in str(e.value)
    f = forward_filter(hmm, batch, strict=False)
    assert torch.isneginf(f.log_likelihood[1]) and torch.isfinite(f.log_likelihood[0])
    sm = backward_smoother(hmm, batch, f)
    for x in (f.log_alpha, f.log_scale, sm.log_beta, sm.pair_marginals):
        assert not torch.isnan(x).any()
    assert torch.all(sm.pair_marginals[1] == 0)
    with pytest.raises(DataValidationError, match="impossible"):
        ffbs_sample(hmm, batch, f, 3)
    # a state with p0 = 0 observed first
    s0 = int((mdp.initial == 0).nonzero()[0, 0])
    a0 = int(mdp.allowed[s0].nonzero()[0, 0])
    with pytest.raises(DataValidationError) as e:
        forward_filter(hmm, observed_batch(mdp, [Trajectory([s0], [a0])]))
    assert e.value.index == 0
    with pytest.raises(DataValidationError, match="num_samples"):
        ffbs_sample(pair_hmm(mdp, policy, FeatureNoise(reliability=[0.9] * 3)),
                    observed_batch(mdp, [good]), forward_filter(
                        pair_hmm(mdp, policy, FeatureNoise(reliability=[0.9] * 3)),
                        observed_batch(mdp, [good])), 0)


def test_near_underflow_steps_are_recomputed_in_log_space():
    """Emissions of 1e-290 that flip at every step: the step normalizers fall near the
    underflow limit, so both trajectories are recomputed with log-space messages; the
    answer is the exact one (brute force) and no NaN appears."""
    T = np.zeros((2, 1, 2))
    T[:, 0, :] = np.eye(2)
    mdp = TabularMDP(T, np.zeros((2, 1, 1)), [0.5, 0.5], 0.9, 5)
    eps = 1e-290
    O = np.array([[1 - eps, eps], [eps, 1 - eps]])
    policy = torch.ones(5, 2, 1, dtype=torch.float64)
    trajs = [Trajectory([0, 1, 0, 1, 0], [0] * 5), Trajectory([1, 1, 0], [0] * 3)]
    _, _, f, sm = run(mdp, policy, KnownObservation(O), trajs)
    assert 0 in f.log_columns.tolist(), "the log-space path was not exercised"
    for n, tr in enumerate(trajs):
        ll, marg = brute_force(mdp, policy, O, tr)
        assert abs(float(f.log_likelihood[n] - ll)) < 1e-10 * abs(float(ll))
        torch.testing.assert_close(sm.pair_marginals[n, :len(tr)], marg, rtol=0, atol=1e-12)
    assert not torch.isnan(sm.pair_marginals).any()


# ------------------------------------------------------- exact under any evidence (issue 17)
def _enumerate(hmm, log_w_n):
    """Brute force over every ground-truth path of one trajectory, in log space, from the
    library's own per-step factors ``log_w [L, P]`` (only the recursion is under test):
    ``(log-lik, marginals [L, P], paths [P^L, L], path log-weights)``."""
    L, P = log_w_n.shape
    paths = torch.tensor(list(itertools.product(range(P), repeat=L)), dtype=torch.long)
    log_T = hmm.transitions.dense_log()
    lp = log_w_n[0][paths[:, 0]]
    for t in range(1, L):
        lp = lp + log_T[paths[:, t - 1], paths[:, t]] + log_w_n[t][paths[:, t]]
    ll = torch.logsumexp(lp, 0)
    w = torch.exp(lp - ll)
    marg = torch.zeros(L, P, dtype=torch.float64)
    for t in range(L):
        marg[t].index_add_(0, paths[:, t], w)
    return ll, marg


def _span(x):
    """Per row: max - min over the finite entries (NaN or -inf elsewhere)."""
    x = torch.where(torch.isfinite(x), x, float("nan"))
    return torch.nan_to_num(x.nan_to_num(float("-inf")).amax(-1) -
                            x.nan_to_num(float("inf")).amin(-1), nan=0.0, neginf=0.0)


@st.composite
def extreme_cases(draw):
    """3 states, 2 actions, 3-5 features, 1-5 steps; reliabilities up to 1 - 1e-9 (and down
    to 1e-9), confidence scales 0.01-0.05 (and 0.5), confidences anywhere in (0, 1] (some
    missing), policies with exact zeros, stationary and time-indexed."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    M = draw(st.integers(3, 5))
    lengths = draw(st.lists(st.integers(1, 5), min_size=1, max_size=3))
    timed = draw(st.booleans())
    mdp = random_mdp(S=3, A=2, K=2, M=M, seed=seed, horizon=max(lengths) if timed else None)
    kind = draw(st.sampled_from(["near1", "near0", "mixed"]))
    ex = 10.0 ** -rng.uniform(3, 9, size=M)
    rel = {"near1": 1 - ex, "near0": ex,
           "mixed": np.where(rng.random(M) < 0.5, 1 - ex, rng.uniform(0.5, 0.99, M))}[kind]
    scale = draw(st.sampled_from([0.01, 0.02, 0.05, 0.5]))
    pol = random_policy(mdp, seed, scale=draw(st.sampled_from([1.0, 30.0])))
    zero = torch.as_tensor(rng.random(tuple(pol.shape)) < 0.3) & mdp.allowed.expand_as(pol)
    keep = pol.masked_fill(zero, 0.0)
    ok = keep.sum(-1, keepdim=True) > 0  # each state keeps an action with mass
    pol = torch.where(ok, keep, pol)
    pol = pol / pol.sum(-1, keepdim=True).clamp_min(1e-300)
    P = mdp.num_pairs
    trajs = []
    for L in lengths:
        o = rng.integers(P, size=L)  # any valid pairs: evidence far from every kernel
        c = np.where(rng.random(L) < 0.5, rng.uniform(1e-9, 1.0, L),
                     10.0 ** -rng.uniform(0, 300, L))
        c[rng.random(L) < 0.15] = np.nan
        vp = mdp.valid_pairs[torch.as_tensor(o)]
        trajs.append(NoisyTrajectory(vp[:, 0], vp[:, 1], c))
    return mdp, pol, ConfidenceEvidence(FeatureNoise(reliability=rel), scale), trajs


@settings(max_examples=120, deadline=None)
@given(case=extreme_cases())
def test_extreme_evidence_is_exact_against_enumeration_pyro_and_ffbs(case):
    from rimeo_ppl.models.pair_hmm import emission_log_probs

    mdp, policy, model, trajs = case
    hmm, batch, f, sm = run(mdp, policy, model, trajs)
    log_w = f.log_factor  # [T, P, N]
    draws = ffbs_sample(hmm, batch, f, 4000, seed=0)
    log_init, log_trans = hmm.dense(batch.max_length)
    E = emission_log_probs(hmm, batch)
    for n, tr in enumerate(trajs):
        L = len(tr)
        lw = log_w[:L, :, n]
        ll, marg = _enumerate(hmm, lw)
        size = float(torch.where(torch.isfinite(lw), lw.abs(), 0.0).amax(1).sum())
        tol = 1e-9 + 64 * np.finfo(float).eps * size
        assert abs(float(f.log_likelihood[n]) - float(ll)) <= tol
        torch.testing.assert_close(sm.pair_marginals[n, :L], marg, rtol=0,
                                   atol=1e-9 + 8 * np.finfo(float).eps * size)
        assert not torch.isnan(sm.pair_marginals).any()
        # Pyro's DiscreteHMM (a first transition whose rows are p0 pi_0).  Its log-matmul
        # shifts each operand by its own row / column maximum, so it too drops terms once
        # the factors of a trajectory span more than ~700 nats (found here: -4.108e9
        # against the exact -4.091e9): compared within that range.
        steps = torch.cat([log_init.expand(1, hmm.num_pairs, -1), log_trans[:L - 1]])
        fin = torch.where(torch.isfinite(steps), steps, float("nan"))
        span = float(_span(fin.flatten(1)).sum() + _span(E[:L, :, n]).sum())
        if span < 700:
            pyro_ll = pdist.DiscreteHMM(torch.zeros(hmm.num_pairs, dtype=torch.float64),
                                        steps, pdist.Unit(E[:L, :, n])).log_prob(
                torch.empty(L, 0, dtype=torch.float64))
            assert abs(float(pyro_ll) - float(ll)) <= tol
        event("Pyro compared" if span < 700 else "beyond Pyro's range")
        # FFBS: every draw possible, per-step counts within 6 standard deviations (+5).
        d = draws.pairs[:, n, :L]
        assert bool((marg.gather(1, d.t()) > 0).all()), "FFBS drew an impossible pair"
        count = torch.stack([torch.bincount(d[:, t], minlength=hmm.num_pairs)
                             for t in range(L)]).double()
        sd = (4000 * marg * (1 - marg)).clamp_min(0).sqrt()
        assert bool(((count - 4000 * marg).abs() <= 6 * sd + 5).all())


def test_extreme_evidence_takes_the_log_path_only_where_needed():
    """Ordinary evidence stays in probability space; confidence scale 0.01 with scores far
    from the kernel sends trajectories to the log-space re-run, exactly."""
    mdp = random_mdp(seed=3)
    policy = random_policy(mdp, 3)
    rel = [0.9, 0.7, 0.85]
    trajs = observe(mdp, policy, brute_obs_matrix(mdp, rel), [5, 4, 3], seed=3, scores=True)
    _, _, f, _ = run(mdp, policy, ConfidenceEvidence(FeatureNoise(reliability=rel), 0.5), trajs)
    assert f.log_columns.numel() == 0
    far = [NoisyTrajectory(t.states, t.actions, np.full(len(t), 1e-200)) for t in trajs]
    hmm, _, f, sm = run(mdp, policy,
                        ConfidenceEvidence(FeatureNoise(reliability=[1 - 1e-9] * 3), 0.01), far)
    assert f.log_columns.numel() > 0
    for n, tr in enumerate(far):
        lw = f.log_factor[:len(tr), :, n]
        ll, marg = _enumerate(hmm, lw)
        size = float(torch.where(torch.isfinite(lw), lw.abs(), 0.0).amax(1).sum())  # ~1e9
        assert abs(float(f.log_likelihood[n] - ll)) <= 64 * np.finfo(float).eps * size
        torch.testing.assert_close(sm.pair_marginals[n, :len(tr)], marg, rtol=0,
                                   atol=1e-9 + 8 * np.finfo(float).eps * size)
