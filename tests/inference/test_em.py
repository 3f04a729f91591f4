"""EM statistics, the P* objective and its M-step against brute-force enumeration.

The reference enumerates every ground-truth sequence of each observed trajectory with the
MDP's own ``p0``, policy and dense dynamics, and Eq. 6 / the confidence evidence written
as loops over pairs and features: it shares no code with the pair-HMM, the forward-
backward, the counting statistics or the observation model.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from conftest import make_random_mdp, random_theta
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rimeo_ppl.inference.em as em_module
from rimeo_ppl.data import NoisyTrajectory, observed_batch
from rimeo_ppl.inference.em import (
    EMStatistics,
    confidence_scale_m_step,
    e_step,
    expected_reliability_log_likelihood,
    reliability_m_step,
)
from rimeo_ppl.models.observation import (
    ConfidenceEvidence,
    FeatureNoise,
    _distinct_vectors,
    pair_obs_features,
)
from rimeo_ppl.models.pair_hmm import pair_hmm
from rimeo_ppl.planning import soft_policy

D = torch.float64
TOL = 1e-10
CLIP = 1e-4


# ---------------------------------------------------------------- the reference
def loop_log_kernel(psi: np.ndarray, rel: torch.Tensor) -> torch.Tensor:
    """``log k(o, g)`` ``[P (o), P (g)]`` by loops over pairs and features."""
    P, M = psi.shape
    rows = []
    for o in range(P):
        row = []
        for g in range(P):
            terms = [torch.log(rel[j]) if psi[o, j] == psi[g, j] else torch.log(1 - rel[j])
                     for j in range(M)]
            row.append(torch.stack(terms).sum())
        rows.append(torch.stack(row))
    return torch.stack(rows)


def loop_indicators(psi: np.ndarray, o: int, g: int) -> np.ndarray:
    """``A = (agree_1..M, disagree_1..M)`` of the pair ``(o, g)``."""
    a = (psi[o] == psi[g]).astype(float)
    return np.concatenate([a, 1 - a])


def enumerate_trajectory(mdp, policy, o_seq, c_seq, rel, *, normalized, scale):
    """Every ground-truth sequence of one observed trajectory and its log joint
    ``log P(g_{0:L-1}) + sum_t log P(o_t (, c_t) | g_t)`` (torch, differentiable in
    ``policy`` and ``rel``): ``(sequences [G, L], log_joint [G])``."""
    vp = mdp.valid_pairs.tolist()
    P = len(vp)
    psi = pair_obs_features(mdp).numpy()
    T = mdp.dense_transitions()
    p0 = mdp.initial
    pol = policy if policy.dim() == 3 else policy.unsqueeze(0)
    logk = loop_log_kernel(psi, rel)  # [o, g]
    logz = torch.logsumexp(logk, 0)  # [g]: sum over every valid observation
    L = len(o_seq)
    emit = []
    for t in range(L):
        o = int(o_seq[t])
        row = logk[o] - logz if normalized else logk[o]
        c = float(c_seq[t])
        if scale is not None and not math.isnan(c):
            d = logk[o] - math.log(c)
            row = row - d * d / (2 * scale**2) - math.log(scale * math.sqrt(2 * math.pi))
        emit.append(row)
    seqs = list(itertools.product(range(P), repeat=L))
    out = []
    for seq in seqs:
        s0, a0 = vp[seq[0]]
        lj = torch.log(p0[s0]) + torch.log(pol[0, s0, a0]) + emit[0][seq[0]]
        for t in range(1, L):
            s, a = vp[seq[t - 1]]
            s2, a2 = vp[seq[t]]
            tr = float(T[s, a, s2])
            if tr == 0.0:
                lj = lj + float("-inf")
                continue
            lj = lj + math.log(tr) + torch.log(pol[min(t, pol.shape[0] - 1), s2, a2]) \
                + emit[t][seq[t]]
        out.append(lj)
    return torch.tensor(seqs, dtype=torch.long).reshape(len(seqs), L), torch.stack(out)


def brute_statistics(mdp, policy, trajs, rel, *, normalized, scale, num_steps):
    """Per-trajectory averages of the EM statistics, by enumeration."""
    S, A = mdp.num_states, mdp.num_actions
    vp = mdp.valid_pairs.tolist()
    psi = pair_obs_features(mdp).numpy()
    M = psi.shape[1]
    N = len(trajs)
    counts = np.zeros((num_steps, S, A))
    agree = np.zeros(M)
    Q = np.zeros((2 * M, 2 * M))
    b = np.zeros(2 * M)
    square, scored = 0.0, 0
    ll = 0.0
    weights = []
    for tr in trajs:
        o_seq = [vp.index([int(s), int(a)]) for s, a in zip(tr.states, tr.actions)]
        c_seq = tr.confidence.tolist()
        for c in c_seq:
            if not math.isnan(c):
                square += math.log(c) ** 2
                scored += 1
        seqs, lj = enumerate_trajectory(mdp, policy, o_seq, c_seq, rel,
                                        normalized=normalized, scale=scale)
        lz = torch.logsumexp(lj, 0)
        w = torch.exp(lj - lz).detach().numpy()
        weights.append((seqs, w, o_seq, c_seq))
        ll += float(lz)
        for seq, wk in zip(seqs.tolist(), w):
            for t, g in enumerate(seq):
                s, a = vp[g]
                counts[0 if num_steps == 1 else t, s, a] += wk
                ind = loop_indicators(psi, o_seq[t], g)
                agree += wk * ind[:M]
                if not math.isnan(c_seq[t]):
                    Q += wk * np.outer(ind, ind)
                    b += wk * ind * math.log(c_seq[t])
    steps = sum(len(t) for t in trajs)
    return {"counts": counts / N, "agree": agree / N, "disagree": (steps - agree) / N,
            "Q": Q / N, "b": b / N, "square": square / N, "scored": scored / N, "ll": ll / N,
            "weights": weights}


def brute_expected_complete(mdp, weights, rel, *, normalized, scale, prior):
    """``sum_n sum_{g seq} w_n(g) [sum_t log P(o_t (, c_t) | g_t; rel)] + log Beta(rel)``
    (up to a constant), for posterior weights fixed by an earlier ``rel``."""
    psi = pair_obs_features(mdp).numpy()
    logk = loop_log_kernel(psi, rel)
    logz = torch.logsumexp(logk, 0)
    total = torch.zeros((), dtype=D)
    for seqs, w, o_seq, c_seq in weights:
        for seq, wk in zip(seqs.tolist(), w):
            for t, g in enumerate(seq):
                o = o_seq[t]
                term = logk[o, g] - (logz[g] if normalized else 0.0)
                if scale is not None and not math.isnan(c_seq[t]):
                    d = logk[o, g] - math.log(c_seq[t])
                    term = term - d * d / (2 * scale**2)
                total = total + float(wk) * term
    if prior is not None:
        a, bb = prior
        for j in range(len(rel)):
            total = total + (float(a[j]) - 1) * torch.log(rel[j]) \
                + (float(bb[j]) - 1) * torch.log1p(-rel[j])
    return total


# ---------------------------------------------------------------- cases
def tiny_mdp(seed=2, S=3, A=2, K=2, M=3, horizon=None):
    return make_random_mdp(S, A, K, horizon=horizon, discount=0.9, seed=seed, M=M,
                           disallow=0.25)


def random_trajectories(mdp, lengths, seed, *, nan_at=None):
    rng = np.random.default_rng(seed)
    vp = mdp.valid_pairs.numpy()
    out = []
    for n, L in enumerate(lengths):
        idx = rng.integers(len(vp), size=L)
        c = rng.uniform(0.05, 1.0, size=L)
        if nan_at is not None and nan_at[0] == n:
            c[nan_at[1]] = np.nan
        out.append(NoisyTrajectory(vp[idx, 0], vp[idx, 1], c))
    return out


def obs_model(psi, rel, normalized, scale):
    base = FeatureNoise(psi, rel, normalized=normalized)
    return base if scale is None else ConfidenceEvidence(base, scale)


REL = torch.tensor([0.8, 0.65, 0.9], dtype=D)
LENGTHS = (3, 1, 2, 3)


def tensor_prior(a, b):
    return torch.tensor(a, dtype=D), torch.tensor(b, dtype=D)


#: Beta priors ``(alpha [M], beta [M])``: none, the program's Beta(2, 1), per-feature ones.
PRIORS = {"none": None, "beta21": tensor_prior([2.0] * 3, [1.0] * 3),
          "per-feature": tensor_prior([3.0, 1.5, 11.0], [1.5, 4.0, 2.0])}


def setup_case(horizon_kind, normalized, scale, seed=4):
    """``(planning mdp, policy, trajectories, batch, hmm, num_steps)``: a finite horizon
    3 (time-indexed policy, ``num_steps = 3``) or an infinite one (stationary, pooled)."""
    base = tiny_mdp(seed=seed)
    mdp = base.with_horizon(3) if horizon_kind == "finite" else base
    theta = random_theta(mdp.num_reward_features, seed=seed, scale=1.5)
    policy = soft_policy(mdp, theta)
    trajs = random_trajectories(mdp, LENGTHS, seed, nan_at=(0, 1))
    batch = observed_batch(mdp, trajs)
    psi = pair_obs_features(mdp)
    hmm = pair_hmm(mdp, policy, obs_model(psi, REL, normalized, scale))
    return mdp, policy, trajs, batch, hmm, (3 if horizon_kind == "finite" else 1)


# ---------------------------------------------------------------- e_step
@pytest.mark.parametrize("horizon_kind", ["finite", "infinite"])
@pytest.mark.parametrize("normalized", [True, False])
@pytest.mark.parametrize("scale", [None, 0.5])
def test_e_step_matches_enumeration(horizon_kind, normalized, scale):
    mdp, policy, trajs, batch, hmm, H = setup_case(horizon_kind, normalized, scale)
    psi = pair_obs_features(mdp)
    M = psi.shape[1]
    ref = brute_statistics(mdp, policy, trajs, REL, normalized=normalized, scale=scale,
                           num_steps=H)
    stats = e_step(hmm, batch, psi, H, confidences=scale is not None)
    assert stats.counts.shape == (H, mdp.num_states, mdp.num_actions)
    np.testing.assert_allclose(stats.counts.numpy(), ref["counts"], rtol=0, atol=TOL)
    np.testing.assert_allclose(stats.agree.numpy(), ref["agree"], rtol=0, atol=TOL)
    np.testing.assert_allclose(stats.disagree.numpy(), ref["disagree"], rtol=0, atol=TOL)
    assert abs(float(stats.log_likelihood) - ref["ll"]) < TOL
    # data statistics of the scores, whatever the model
    assert float(stats.conf_square) == pytest.approx(ref["square"], rel=1e-13)
    assert float(stats.conf_steps) == pytest.approx(ref["scored"], rel=1e-13)
    assert ref["scored"] == (sum(LENGTHS) - 1) / len(LENGTHS)  # one missing score
    if scale is None:
        assert torch.equal(stats.conf_quadratic, torch.zeros(2 * M, 2 * M, dtype=D))
        assert torch.equal(stats.conf_linear, torch.zeros(2 * M, dtype=D))
    else:
        np.testing.assert_allclose(stats.conf_quadratic.numpy(), ref["Q"], rtol=0, atol=TOL)
        np.testing.assert_allclose(stats.conf_linear.numpy(), ref["b"], rtol=0, atol=TOL)
    # the confidence moments can also be asked for under a posterior without evidence
    if scale is None:
        with_q = e_step(hmm, batch, psi, H, confidences=True)
        np.testing.assert_allclose(with_q.conf_quadratic.numpy(), ref["Q"], rtol=0, atol=TOL)
        np.testing.assert_allclose(with_q.conf_linear.numpy(), ref["b"], rtol=0, atol=TOL)
        torch.testing.assert_close(with_q.counts, stats.counts, rtol=0, atol=0)


def test_e_step_counts_beyond_the_batch_length_are_zero():
    """A batch shorter than the planning horizon: rows past its length stay 0, and the
    pooled counts are the time-indexed ones summed."""
    base = tiny_mdp(seed=6)
    mdp = base.with_horizon(4)
    policy = soft_policy(mdp, random_theta(mdp.num_reward_features, seed=1))
    trajs = random_trajectories(mdp, (2, 1, 2), seed=8)
    batch = observed_batch(mdp, trajs)
    psi = pair_obs_features(mdp)
    hmm = pair_hmm(mdp, policy, obs_model(psi, REL, True, 0.5))
    ref = brute_statistics(mdp, policy, trajs, REL, normalized=True, scale=0.5, num_steps=4)
    stats = e_step(hmm, batch, psi, 4, confidences=True)
    np.testing.assert_allclose(stats.counts.numpy(), ref["counts"], rtol=0, atol=TOL)
    assert torch.equal(stats.counts[2:], torch.zeros_like(stats.counts[2:]))
    pooled = e_step(hmm, batch, psi, 1, confidences=True)
    torch.testing.assert_close(pooled.counts[0], stats.counts.sum(0), rtol=0, atol=1e-14)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(S=st.integers(2, 3), M=st.integers(1, 3), seed=st.integers(0, 10_000),
       lengths=st.lists(st.integers(1, 4), min_size=1, max_size=4),
       p=st.floats(0.55, 0.99), scale=st.sampled_from([None, 0.3, 1.0]),
       normalized=st.booleans())
def test_e_step_count_identities(S, M, seed, lengths, p, scale, normalized):
    """On random tiny MDPs: the counts of each step sum to the fraction of trajectories
    that reach it (the counts to the mean length), agreements plus disagreements of
    every feature are the mean length, invalid pairs get nothing, and with every step
    scored the diagonal of Q is (agree, disagree) with a zero agree_j x disagree_j block
    diagonal; log-likelihood finite."""
    H = max(lengths)
    mdp = make_random_mdp(S, 2, 2, horizon=H, discount=0.9, seed=seed, M=M)
    policy = soft_policy(mdp, random_theta(2, seed=seed))
    rng = np.random.default_rng(seed)
    vp = mdp.valid_pairs.numpy()
    trajs = []
    for L in lengths:
        idx = rng.integers(len(vp), size=L)
        trajs.append(NoisyTrajectory(vp[idx, 0], vp[idx, 1], rng.uniform(0.05, 1.0, L)))
    batch = observed_batch(mdp, trajs)
    psi = pair_obs_features(mdp)
    rel = torch.full((M,), p, dtype=D)
    hmm = pair_hmm(mdp, policy, obs_model(psi, rel, normalized, scale))
    stats = e_step(hmm, batch, psi, H, confidences=True)
    lens = torch.tensor(lengths, dtype=D)
    reach = torch.stack([(lens > t).to(D).mean() for t in range(H)])
    torch.testing.assert_close(stats.counts.sum((1, 2)), reach, rtol=0, atol=1e-12)
    assert torch.all(stats.counts >= -1e-15)
    assert torch.all(stats.counts[:, ~mdp.allowed] == 0)
    torch.testing.assert_close(stats.agree + stats.disagree,
                               torch.full((M,), float(lens.mean()), dtype=D),
                               rtol=0, atol=1e-12)
    torch.testing.assert_close(stats.pair_visits(mdp.valid_pairs).sum(), lens.mean(),
                               rtol=0, atol=1e-12)
    Q = stats.conf_quadratic
    torch.testing.assert_close(Q.diagonal(), torch.cat([stats.agree, stats.disagree]),
                               rtol=0, atol=1e-12)
    torch.testing.assert_close(Q[range(M), range(M, 2 * M)], torch.zeros(M, dtype=D),
                               rtol=0, atol=1e-12)
    torch.testing.assert_close(Q, Q.t(), rtol=0, atol=1e-14)
    assert torch.isfinite(stats.log_likelihood)


# ---------------------------------------------------------------- blend, pair_visits
def test_blend_equals_the_pooled_average_of_two_batches():
    base = tiny_mdp(seed=3)
    mdp = base.with_horizon(3)
    policy = soft_policy(mdp, random_theta(mdp.num_reward_features, seed=3))
    psi = pair_obs_features(mdp)
    hmm = pair_hmm(mdp, policy, obs_model(psi, REL, True, 0.5))
    t1 = random_trajectories(mdp, (3, 2), seed=10)
    t2 = random_trajectories(mdp, (1, 3, 2), seed=11, nan_at=(2, 0))
    s1 = e_step(hmm, observed_batch(mdp, t1), psi, 3, confidences=True)
    s2 = e_step(hmm, observed_batch(mdp, t2), psi, 3, confidences=True)
    pooled = e_step(hmm, observed_batch(mdp, t1 + t2), psi, 3, confidences=True)
    blended = s1.blend(s2, len(t2) / (len(t1) + len(t2)))
    for name in ("counts", "agree", "disagree", "conf_quadratic", "conf_linear",
                 "conf_square", "conf_steps", "log_likelihood"):
        torch.testing.assert_close(getattr(blended, name), getattr(pooled, name), rtol=0,
                                   atol=1e-12, msg=name)
    # the end points, and immutability
    for name in ("counts", "agree", "conf_quadratic"):
        assert torch.equal(getattr(s1.blend(s2, 0.0), name), getattr(s1, name))
        assert torch.equal(getattr(s1.blend(s2, 1.0), name), getattr(s2, name))
    again = e_step(hmm, observed_batch(mdp, t1), psi, 3, confidences=True)
    assert torch.equal(s1.counts, again.counts)
    # pair_visits: sum over time of each valid pair's expected count
    vp = mdp.valid_pairs
    visits = pooled.pair_visits(vp)
    want = torch.stack([pooled.counts[:, int(s), int(a)].sum() for s, a in vp.tolist()])
    torch.testing.assert_close(visits, want, rtol=0, atol=0)


# ---------------------------------------------------------------- the P* objective
@pytest.mark.parametrize("normalized", [True, False])
@pytest.mark.parametrize("scale", [None, 0.5])
@pytest.mark.parametrize("prior_name", list(PRIORS))
def test_expected_reliability_log_likelihood_is_the_expected_complete_data_one(
        normalized, scale, prior_name):
    """Differences between two values of P* (the objective is defined up to a constant)
    and the gradient equal those of the brute-force expected complete-data
    log-likelihood with the posterior fixed by the E-step's P*."""
    prior = PRIORS[prior_name]
    mdp, policy, trajs, batch, hmm, H = setup_case("finite", normalized, scale, seed=5)
    psi = pair_obs_features(mdp)
    stats = e_step(hmm, batch, psi, H, confidences=scale is not None)
    ref = brute_statistics(mdp, policy, trajs, REL, normalized=normalized, scale=scale,
                           num_steps=H)
    N = len(trajs)
    kw = dict(normalized=normalized, scale=scale, prior=prior)

    def ours(p):
        return expected_reliability_log_likelihood(
            stats, psi, mdp.valid_pairs, p, num_trajectories=N, normalized=normalized,
            confidence_scale=scale, prior=prior)

    def brute(p):
        return brute_expected_complete(mdp, ref["weights"], p, **kw)

    points = [REL, torch.tensor([0.3, 0.95, 0.55], dtype=D),
              torch.tensor([0.99, 0.2, 0.7], dtype=D), torch.tensor([0.6, 0.6, 0.6], dtype=D)]
    o0, b0 = float(ours(points[0])), float(brute(points[0]))
    for p in points[1:]:
        d_ours, d_brute = float(ours(p)) - o0, float(brute(p)) - b0
        assert abs(d_ours - d_brute) < 1e-9 * max(1.0, abs(d_brute)), (p, d_ours, d_brute)
        x = p.clone().requires_grad_(True)
        (g_ours,) = torch.autograd.grad(ours(x), x)
        y = p.clone().requires_grad_(True)
        (g_brute,) = torch.autograd.grad(brute(y), y)
        torch.testing.assert_close(g_ours, g_brute, rtol=1e-9, atol=1e-9)
    # num_trajectories scales the data part, not the prior
    p = points[1]
    data_only = expected_reliability_log_likelihood(
        stats, psi, mdp.valid_pairs, p, num_trajectories=1.0, normalized=normalized,
        confidence_scale=scale, prior=None)
    twice = expected_reliability_log_likelihood(
        stats, psi, mdp.valid_pairs, p, num_trajectories=2 * N, normalized=normalized,
        confidence_scale=scale, prior=prior)
    pri = 0.0 if prior is None else sum(
        (float(prior[0][j]) - 1) * math.log(float(p[j]))
        + (float(prior[1][j]) - 1) * math.log1p(-float(p[j])) for j in range(3))
    assert float(twice) == pytest.approx(2 * N * float(data_only) + pri, rel=1e-12, abs=1e-12)


# ---------------------------------------------------------------- the P* M-step
#: The M-step run to convergence (its defaults cap it: one warm-started ascent step of
#: the EM, see test_default_m_step_is_an_ascent_step_that_converges_when_repeated).
EXACT = dict(max_iter=500, tol=1e-11)


def _objective(stats, psi, pairs, p, **kw):
    return expected_reliability_log_likelihood(stats, psi, pairs, p, **kw)


@pytest.mark.parametrize("normalized", [True, False])
@pytest.mark.parametrize("scale", [None, 0.5])
@pytest.mark.parametrize("prior_name", ["none", "per-feature"])
def test_reliability_m_step_is_the_constrained_maximizer(normalized, scale, prior_name):
    prior = PRIORS[prior_name]
    mdp, policy, trajs, batch, hmm, H = setup_case("finite", normalized, scale, seed=7)
    psi = pair_obs_features(mdp)
    pairs = mdp.valid_pairs
    stats = e_step(hmm, batch, psi, H, confidences=scale is not None)
    N = len(trajs)
    kw = dict(num_trajectories=N, normalized=normalized, confidence_scale=scale,
              prior=prior)
    init = torch.tensor([0.9, 0.5, 0.3], dtype=D)
    p = reliability_m_step(stats, psi, pairs, init, clip=CLIP, **kw, **EXACT)
    assert p.shape == init.shape and p.dtype == D
    assert torch.all(p >= CLIP) and torch.all(p <= 1 - CLIP)
    assert torch.equal(init, torch.tensor([0.9, 0.5, 0.3], dtype=D))  # not modified
    width = 1 - 2 * CLIP
    interior = (p > 10 * CLIP) & (p < 1 - 10 * CLIP)
    assert bool(interior.all()), p  # these data have an interior optimum
    # stationary in the logit parameterization
    z = torch.logit((p - CLIP) / width).requires_grad_(True)
    (gz,) = torch.autograd.grad(_objective(stats, psi, pairs, CLIP + width * torch.sigmoid(z),
                                           **kw), z)
    z0 = torch.logit((init - CLIP) / width).requires_grad_(True)
    (g0,) = torch.autograd.grad(_objective(stats, psi, pairs,
                                           CLIP + width * torch.sigmoid(z0), **kw), z0)
    assert float(gz.abs().max()) < 1e-7 * max(1.0, float(g0.abs().max())), (gz, g0)
    # it beats random perturbations, near and far
    best = float(_objective(stats, psi, pairs, p, **kw))
    g = torch.Generator().manual_seed(0)
    for radius in (1e-3, 3e-2, 0.3):
        for _ in range(40):
            q = (p + radius * torch.randn(p.shape, generator=g, dtype=D)).clamp(CLIP,
                                                                                  1 - CLIP)
            assert float(_objective(stats, psi, pairs, q, **kw)) <= best + 1e-10 * abs(best)
    # a different warm start reaches the same maximum (concave in u for these data)
    p2 = reliability_m_step(stats, psi, pairs, torch.full((3,), 0.6, dtype=D), clip=CLIP,
                            **kw, **EXACT)
    torch.testing.assert_close(p2, p, rtol=0, atol=1e-6)


@pytest.mark.parametrize("normalized", [True, False])
@pytest.mark.parametrize("scale", [None, 0.5])
def test_default_m_step_is_an_ascent_step_that_converges_when_repeated(normalized, scale):
    """With its default (capped) iterations the M-step never lowers its objective from
    the warm start, stays in the box, and repeated warm-started calls reach the
    maximizer."""
    mdp, policy, trajs, batch, hmm, H = setup_case("finite", normalized, scale, seed=7)
    psi = pair_obs_features(mdp)
    pairs = mdp.valid_pairs
    stats = e_step(hmm, batch, psi, H, confidences=scale is not None)
    kw = dict(num_trajectories=len(trajs), normalized=normalized, confidence_scale=scale,
              prior=PRIORS["per-feature"])
    best = reliability_m_step(stats, psi, pairs, torch.full((3,), 0.5, dtype=D), clip=CLIP,
                              **kw, **EXACT)
    p = torch.tensor([0.99, 0.3, 0.6], dtype=D)
    for _ in range(30):
        new = reliability_m_step(stats, psi, pairs, p, clip=CLIP, **kw)
        assert torch.all(new >= CLIP) and torch.all(new <= 1 - CLIP)
        before = float(_objective(stats, psi, pairs, p, **kw))
        assert float(_objective(stats, psi, pairs, new, **kw)) >= before - 1e-12 * abs(before)
        p = new
    torch.testing.assert_close(p, best, rtol=0, atol=1e-6)


@pytest.mark.parametrize("prior_name", list(PRIORS))
def test_reliability_m_step_closed_form_of_the_raw_kernel(prior_name):
    """Raw kernel, no confidences: the M-step is the Beta-binomial mode
    ``(N agree_j + a_j - 1) / (N (agree_j + disagree_j) + a_j + b_j - 2)``."""
    prior = PRIORS[prior_name]
    mdp, policy, trajs, batch, hmm, H = setup_case("finite", False, None, seed=9)
    psi = pair_obs_features(mdp)
    stats = e_step(hmm, batch, psi, H, confidences=False)
    N = len(trajs)
    a, b = (1.0, 1.0) if prior is None else prior
    want = (N * stats.agree + a - 1) / (N * (stats.agree + stats.disagree) + a + b - 2)
    got = reliability_m_step(stats, psi, mdp.valid_pairs, torch.full((3,), 0.5, dtype=D),
                             num_trajectories=N, normalized=False, confidence_scale=None,
                             prior=prior, clip=CLIP, **EXACT)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-8)


def test_reliability_m_step_clips_at_the_boundary():
    """A feature never seen to disagree has its unconstrained maximum at p = 1: the
    M-step returns (about) 1 - clip, inside the box; a feature always disagreeing gets
    (about) clip."""
    M = 3
    z = torch.zeros((), dtype=D)
    stats = EMStatistics(torch.zeros(1, 2, 2, dtype=D), torch.tensor([5.0, 0.0, 2.0], dtype=D),
                         torch.tensor([0.0, 5.0, 3.0], dtype=D),
                         torch.zeros(2 * M, 2 * M, dtype=D), torch.zeros(2 * M, dtype=D),
                         z, z, z)
    psi = torch.zeros(1, M, dtype=D)
    clip = 1e-3
    p = reliability_m_step(stats, psi, torch.zeros(1, 2, dtype=torch.long),
                           torch.full((M,), 0.5, dtype=D), num_trajectories=4.0,
                           normalized=False, confidence_scale=None, prior=None, clip=clip,
                           **EXACT)
    assert torch.all(p >= clip) and torch.all(p <= 1 - clip)
    assert float(p[0]) > 1 - clip - 1e-6
    assert float(p[1]) < clip + 1e-6
    assert float(p[2]) == pytest.approx(0.4, abs=1e-8)


def test_reliability_m_step_leaves_the_bound_from_a_warm_start_there():
    """Same statistics as the closed-form test, warm-started at p = 1 - clip (where a
    previous M-step leaves a feature that never disagreed)."""
    mdp, policy, trajs, batch, hmm, H = setup_case("finite", False, None, seed=9)
    psi = pair_obs_features(mdp)
    stats = e_step(hmm, batch, psi, H, confidences=False)
    N = len(trajs)
    want = (N * stats.agree + 1) / (N * (stats.agree + stats.disagree) + 1)
    assert torch.all(want < 0.99)
    got = reliability_m_step(stats, psi, mdp.valid_pairs, torch.full((3,), 1 - CLIP, dtype=D),
                             num_trajectories=N, normalized=False, confidence_scale=None,
                             prior=PRIORS["beta21"], clip=CLIP, **EXACT)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)


def test_e_step_without_any_score_has_zero_confidence_moments():
    mdp, policy, trajs, batch, hmm, H = setup_case("finite", True, 0.5, seed=4)
    plain = [NoisyTrajectory(t.states, t.actions, None) for t in trajs]
    b2 = observed_batch(mdp, plain)
    psi = pair_obs_features(mdp)
    stats = e_step(hmm, b2, psi, H, confidences=True)
    M = psi.shape[1]
    assert torch.equal(stats.conf_quadratic, torch.zeros(2 * M, 2 * M, dtype=D))
    assert torch.equal(stats.conf_linear, torch.zeros(2 * M, dtype=D))
    ref = brute_statistics(mdp, policy, plain, REL, normalized=True, scale=0.5, num_steps=H)
    np.testing.assert_allclose(stats.counts.numpy(), ref["counts"], rtol=0, atol=TOL)
    assert abs(float(stats.log_likelihood) - ref["ll"]) < TOL


# ---------------------------------------------------------------- the scale M-step
@pytest.mark.parametrize("normalized", [True, False])
def test_confidence_scale_m_step_is_the_expected_squared_residual(normalized):
    """``s^2 = E[sum_t (log c_t - log k(o_t, g_t; p))^2] / #scored`` over the E-step's
    posterior (brute force), for a ``p`` other than the E-step's; floored; None without
    scores; and it maximizes the expected complete-data log-likelihood in ``s``."""
    mdp, policy, trajs, batch, hmm, H = setup_case("finite", normalized, 0.5, seed=12)
    psi = pair_obs_features(mdp)
    stats = e_step(hmm, batch, psi, H, confidences=True)
    ref = brute_statistics(mdp, policy, trajs, REL, normalized=normalized, scale=0.5,
                           num_steps=H)
    p = torch.tensor([0.7, 0.85, 0.6], dtype=D)
    logk = loop_log_kernel(psi.numpy(), p)
    sq, scored = 0.0, 0
    for seqs, w, o_seq, c_seq in ref["weights"]:
        scored += sum(not math.isnan(c) for c in c_seq)
        for seq, wk in zip(seqs.tolist(), w):
            for t, g in enumerate(seq):
                if not math.isnan(c_seq[t]):
                    sq += wk * (math.log(c_seq[t]) - float(logk[o_seq[t], g])) ** 2
    want = math.sqrt(sq / scored)
    got = confidence_scale_m_step(stats, p, floor=1e-3)
    assert got == pytest.approx(want, rel=1e-10)
    # the maximizer of sum_t E[log N(log c_t; log k, s^2)] over s
    def expected(s):
        return -scored * math.log(s) - sq / (2 * s * s)
    assert expected(got) >= max(expected(got * (1 + e)) for e in (-1e-3, 1e-3, -0.1, 0.1))
    assert confidence_scale_m_step(stats, p, floor=10 * want) == 10 * want
    plain = observed_batch(mdp, [NoisyTrajectory(t.states, t.actions, None) for t in trajs])
    none = e_step(hmm, plain, psi, H, confidences=True)
    assert float(none.conf_steps) == 0.0 and float(none.conf_square) == 0.0
    assert confidence_scale_m_step(none, p, floor=1e-3) is None


# ---------------------------------------------------------------- the normalizer term
@settings(max_examples=30, deadline=None)
@given(P=st.integers(1, 9), M=st.integers(1, 4), seed=st.integers(0, 10_000),
       zeros=st.booleans())
def test_normalizer_term_value_and_gradient_match_loops(P, M, seed, zeros):
    """``sum_g visits(g) log Z(g; p)`` and its gradient (closed form) against loops over
    pairs (duplicate feature vectors included), and against the autograd fallback."""
    rng = np.random.default_rng(seed)
    psi = torch.as_tensor((rng.random((P, M)) < 0.5).astype(float), dtype=D)
    visits = torch.as_tensor(rng.random(P) * 3, dtype=D)
    if zeros:
        visits[rng.random(P) < 0.5] = 0.0
    p = torch.as_tensor(rng.uniform(0.05, 0.95, M), dtype=D)
    x = p.clone().requires_grad_(True)
    ours = em_module.normalizer_term(psi, visits, x)
    (g_ours,) = torch.autograd.grad(ours, x)
    ours = ours.detach()
    y = p.clone().requires_grad_(True)
    logk = loop_log_kernel(psi.numpy(), y)  # [o, g]
    ref = (visits * torch.logsumexp(logk, 0)).sum()
    (g_ref,) = torch.autograd.grad(ref, y)
    ref = ref.detach()
    assert abs(float(ours) - float(ref)) < 1e-11 * max(1.0, abs(float(ref)))
    torch.testing.assert_close(g_ours, g_ref, rtol=1e-10, atol=1e-11)
    # the generic path (autograd through log_normalizer) gives the same
    old = em_module.DIRECT_CELLS
    try:
        em_module.DIRECT_CELLS = 0
        z = p.clone().requires_grad_(True)
        other = em_module.normalizer_term(psi, visits, z)
        (g_other,) = torch.autograd.grad(other, z)
        other = other.detach()
    finally:
        em_module.DIRECT_CELLS = old
    assert abs(float(other) - float(ref)) < 1e-11 * max(1.0, abs(float(ref)))
    torch.testing.assert_close(g_other, g_ref, rtol=1e-10, atol=1e-11)
    # and the closed-form direct sum itself (the automatic choice may take the axes)
    uniq, inverse, counts = _distinct_vectors(psi)
    w = visits.new_zeros(uniq.shape[0]).index_add_(0, inverse, visits)
    rows = (w > 0).nonzero().squeeze(-1)
    q = p.clone().requires_grad_(True)
    direct = em_module._NormalizerTerm.apply(q, uniq, counts.to(D).log(), rows, w[rows])
    (g_direct,) = torch.autograd.grad(direct, q)
    assert abs(float(direct.detach()) - float(ref)) < 1e-11 * max(1.0, abs(float(ref)))
    torch.testing.assert_close(g_direct, g_ref, rtol=1e-10, atol=1e-11)
