"""Stress tests of the forward-backward against an independent log-space reference.

The reference shares no code with the library's recursions, pair-HMM or observation
models: the dense ``[P, P]`` transition is built by hand from the MDP's ``[S, A, S]``
dynamics and the policy, the emissions of Eq. 6 (and the confidence evidence) are written
out in log space with numpy, and the forward, backward, marginals and log-likelihood are
plain ``logsumexp`` recursions.  The batches are adversarial: near-deterministic policies
(soft policies of rewards scaled by 50-500), reliabilities of 1e-12..1e-4 and
1 - 1e-12..1 - 1e-4, confidence evidence with a small scale, unreachable states the sensor
keeps reporting, long trajectories, ragged batches mixing possible and nearly impossible
observation sequences, stationary and time-indexed policies.

The core owes exactness everywhere: the marginals to 1e-9 (plus ``8 eps sum_t max |log
E_t|``: the rounding of log factors of 1e6, which no algorithm can beat) and the
log-likelihood to 1e-9 (+ 2e-14 relative, for log-likelihoods of -1e7).  (Before the
exactness bound and the log-space re-run, a scaled recursion dropped paths more than about
1e-290 below a step's best, and was off by up to 1e5 nats here.)

Regression cases (kept below as plain tests): a pair ruled out by the past (an
unreachable state) set the backward message's scale and flushed that of every possible
pair to 0, so the smoothing marginals fell back to uniform (mass on impossible pairs);
and a step whose product was scaled far below 1 by a ruled-out pair's factor kept its
small entries as subnormal floats (1e-5 errors in marginals and log-likelihood for a path
only 1e-41 below the best).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp

from rimeo_ppl.data import NoisyTrajectory, Trajectory, observed_batch
from rimeo_ppl.inference.forward_backward import backward_smoother, ffbs_sample, forward_filter
from rimeo_ppl.inference.posterior import posterior_from_hmm, posterior_statistics
from rimeo_ppl.mdp import TabularMDP
from rimeo_ppl.models.observation import ConfidenceEvidence, FeatureNoise, KnownObservation
from rimeo_ppl.models.pair_hmm import pair_hmm
from rimeo_ppl.planning import soft_policy

MARG_TOL = 1e-9


# ----------------------------------------------------------------------------- reference
def dense_model(mdp: TabularMDP, allowed: np.ndarray, policy: torch.Tensor):
    """By hand: valid pairs, ``log T(s_q | p)`` ``[P, P]``, ``log pi_t`` and ``log p0``."""
    vp = np.argwhere(allowed)  # row-major over (s, a): the MDP's valid-pair order
    assert np.array_equal(vp, mdp.valid_pairs.numpy())
    Td = mdp.dense_transitions().numpy()
    pol = policy.detach().numpy()
    with np.errstate(divide="ignore"):
        log_T = np.log(Td[vp[:, 0], vp[:, 1]][:, vp[:, 0]])
        log_pi = np.log(pol[..., vp[:, 0], vp[:, 1]])  # [P] or [H, P]
        log_p0 = np.log(mdp.initial.numpy()[vp[:, 0]])
    return vp, log_T, log_pi, log_p0


def reference(model, logE: np.ndarray):
    """Log-space forward-backward of one trajectory (``logE`` ``[L, P]``): ``(log-lik,
    marginals [L, P], possible)``, ``possible`` ``[L, P]`` where the exact marginal is
    positive (not rounded to 0)."""
    _, log_T, log_pi, log_p0 = model
    L, P = logE.shape

    def lpi(t):
        return log_pi[t] if log_pi.ndim == 2 else log_pi

    la = np.empty((L, P))
    la[0] = log_p0 + lpi(0) + logE[0]
    for t in range(1, L):
        la[t] = logsumexp(la[t - 1][:, None] + log_T, axis=0) + lpi(t) + logE[t]
    lb = np.zeros((L, P))
    for t in range(L - 2, -1, -1):
        lb[t] = logsumexp(log_T + (lpi(t + 1) + logE[t + 1] + lb[t + 1])[None, :], axis=1)
    ll = logsumexp(la[-1])
    with np.errstate(invalid="ignore"):
        marg = np.exp(la + lb - ll) if np.isfinite(ll) else np.zeros((L, P))
    return ll, np.nan_to_num(marg), np.isfinite(la + lb)


def log_kernel(psi: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """Eq. 6 in log space, ``log k[o, g]`` over the valid pairs (``psi`` ``[P, M]``)."""
    agree = psi[:, None, :] == psi[None, :, :]
    with np.errstate(divide="ignore"):
        return np.where(agree, np.log(rel), np.log1p(-rel)).sum(-1)


def evidence(logk_rows: np.ndarray, conf: np.ndarray, scale: float) -> np.ndarray:
    """``log N(log c; log k(o, g), scale^2)`` ``[L, P]``, 0 where the score is missing."""
    z = (np.log(conf)[:, None] - logk_rows) / scale
    ev = -0.5 * z**2 - math.log(scale * math.sqrt(2 * math.pi))
    return np.where(np.isnan(conf)[:, None], 0.0, ev)


# ----------------------------------------------------------------------------- cases
def random_mdp(rng, S, A, M, *, deterministic, unreachable, horizon):
    """Sparse dynamics with zeros, disallowed actions, zeros in p0 and (``unreachable``) a
    last state with p0 = 0 that no other state leads to."""
    allowed = rng.random((S, A)) < 0.65
    allowed[np.arange(S), rng.integers(A, size=S)] = True
    T = np.zeros((S, A, S))
    targets = S - 1 if unreachable else S
    for s in range(S):
        for a in range(A):
            if s == S - 1 and unreachable:  # the trap state may stay or leave
                nxt = rng.choice(S, size=min(2, S), replace=False)
            elif deterministic:
                nxt = rng.integers(targets, size=1)
            else:
                nxt = rng.choice(targets, size=rng.integers(1, targets + 1), replace=False)
            T[s, a, nxt] = rng.dirichlet(np.ones(len(nxt)))
    p0 = rng.random(S) * (rng.random(S) < 0.7)
    p0[rng.integers(targets)] += 0.3
    if unreachable:
        p0[S - 1] = 0.0
    p0 /= p0.sum()
    psi = (rng.random((S, A, M)) < 0.5).astype(float)
    mdp = TabularMDP(T, rng.normal(size=(S, A, 2)), p0, 0.9, horizon, obs_features=psi,
                     allowed=allowed)
    return mdp, allowed, psi


RELIABILITY = {
    "near1": lambda rng, M: 1 - 10.0 ** -rng.uniform(4, 12, size=M),
    "near0": lambda rng, M: 10.0 ** -rng.uniform(4, 12, size=M),
    "clip": lambda rng, M: rng.choice([1e-4, 1 - 1e-4, 1 - 1e-12, 1e-12, 0.6], size=M),
    "moderate": lambda rng, M: rng.uniform(0.55, 0.95, size=M),
    "sharp": lambda rng, M: np.full(M, 1 - 1e-12),
}


def build_case(seed, *, S=4, A=3, M=3, lengths=(10,), deterministic=False,
               unreachable=False, timed=False, sharpness=1.0, obs="feature",
               reliability="near1", scale=0.3, conf_mode="near", noise=0.1, stuck=False):
    """An MDP, a soft policy, an observation model, observed trajectories and their exact
    log emissions ``[L, P]`` (computed by hand)."""
    rng = np.random.default_rng(seed)
    horizon = max(lengths) if timed else None
    mdp, allowed, psi = random_mdp(rng, S, A, M, deterministic=deterministic,
                                   unreachable=unreachable, horizon=horizon)
    policy = soft_policy(mdp, torch.as_tensor(rng.normal(size=2) * sharpness))
    model = dense_model(mdp, allowed, policy)
    vp = model[0]
    P = len(vp)
    rel = RELIABILITY[reliability](rng, M)
    logk = log_kernel(psi[vp[:, 0], vp[:, 1]], rel)  # [o, g]
    if obs == "known":
        mat = np.eye(P) + 10.0 ** -rng.uniform(1, 300, (P, P))  # every observation possible
        mat /= mat.sum(1, keepdims=True)
        obs_model, log_obs = KnownObservation(mat), np.log(mat).T  # [o, g]
    elif obs == "feature_raw":
        obs_model, log_obs = FeatureNoise(reliability=rel, normalized=False), logk
    else:
        base = FeatureNoise(reliability=rel)
        log_obs = logk - logsumexp(logk, axis=0, keepdims=True)
        obs_model = ConfidenceEvidence(base, scale) if obs == "confidence" else base
    Td = mdp.dense_transitions().numpy()
    pol = policy.numpy()
    trap = [p for p in range(P) if vp[p, 0] == S - 1] if unreachable else []
    trajs, logEs = [], []
    for L in lengths:
        s = rng.choice(S, p=mdp.initial.numpy())
        truth, o = [], []
        for t in range(L):
            pt = pol[t] if pol.ndim == 3 else pol
            a = rng.choice(A, p=pt[s] / pt[s].sum())
            g = int(np.flatnonzero((vp[:, 0] == s) & (vp[:, 1] == a))[0])
            truth.append(g)
            o.append(int(rng.integers(P)) if rng.random() < noise else g)
            s = rng.choice(S, p=Td[s, a])
        o = np.array(o)
        if stuck and trap:  # the sensor reports the unreachable state for a while
            start = int(rng.integers(L))
            o[start:start + int(rng.integers(1, L + 1))] = rng.choice(trap)
        lE = log_obs[o]
        if obs == "confidence":
            if conf_mode == "far":
                c = rng.uniform(1e-3, 1.0, size=L)
            else:  # a noisy reading of the true pair's kernel
                c = np.exp(np.minimum(logk[o, truth] + scale * rng.normal(size=L), 0.0))
            c[rng.random(L) < 0.2] = np.nan
            c = np.maximum(c, 1e-300)
            lE = lE + evidence(logk[o], c, scale)
            trajs.append(NoisyTrajectory(vp[o, 0], vp[o, 1], c))
        else:
            trajs.append(Trajectory(vp[o, 0], vp[o, 1]))
        logEs.append(lE)
    return mdp, policy, obs_model, trajs, model, logEs


def core(mdp, policy, obs_model, trajs):
    hmm = pair_hmm(mdp, policy, obs_model)
    batch = observed_batch(mdp, trajs)
    f = forward_filter(hmm, batch)
    return hmm, batch, f, backward_smoother(hmm, batch, f)


def check_against_reference(f, sm, model, logEs):
    """Every trajectory exact; returns how many were recomputed in log space."""
    for x in (f.log_alpha, f.log_scale, sm.log_beta, sm.pair_marginals, f.log_likelihood):
        assert not torch.isnan(x).any()
    for n, lE in enumerate(logEs):
        L = len(lE)
        ll, marg, possible = reference(model, lE)
        got = sm.pair_marginals[n, :L].numpy()
        got_ll = float(f.log_likelihood[n])
        assert np.isfinite(ll) and np.isfinite(got_ll)
        assert torch.all(sm.pair_marginals[n, L:] == 0)
        np.testing.assert_allclose(got.sum(1), 1.0, rtol=0, atol=1e-12)
        assert np.all(got[~possible] == 0), "posterior mass on an impossible pair"
        assert abs(got_ll - ll) <= 1e-9 + 2e-14 * abs(ll), (n, got_ll, ll)
        # The log factors are only known to their rounding (|log E| reaches 1e6 with a small
        # confidence scale), and the marginals move by at most their summed perturbation.
        size = np.where(np.isfinite(lE), np.abs(lE), 0.0).max(1).sum()
        atol = MARG_TOL + 8 * np.finfo(float).eps * size
        np.testing.assert_allclose(got, marg, rtol=MARG_TOL, atol=atol)
    return int(f.log_columns.numel())


# ----------------------------------------------------------------------------- regressions
def test_unreachable_state_does_not_flush_the_backward_message():
    """The sensor keeps reporting an unreachable state (p0 = 0, no way in).  Its pair has
    filter 0 but the largest beta; normalizing beta by it flushed the possible pair's
    beta to 0 after 160 steps (0.01^160 < 1e-308), and the marginals fell back to
    uniform: half the mass on the impossible pair."""
    T = np.zeros((2, 1, 2))
    T[:, 0, :] = np.eye(2)
    mdp = TabularMDP(T, np.zeros((2, 1, 1)), [0.0, 1.0], 0.9)
    eps, L = 0.01, 170
    O = np.array([[1 - eps, eps], [eps, 1 - eps]])
    hmm, batch, f, sm = core(mdp, torch.ones(2, 1, dtype=torch.float64), KnownObservation(O),
                             [Trajectory([0] * L, [0] * L)])
    assert abs(float(f.log_likelihood[0]) - L * math.log(eps)) < 1e-9
    expected = torch.zeros(L, 2, dtype=torch.float64)
    expected[:, 1] = 1
    torch.testing.assert_close(sm.pair_marginals[0], expected, rtol=0, atol=1e-12)
    assert torch.equal(posterior_from_hmm(hmm, batch).map_pairs()[0], torch.ones(L).long())


def test_confidence_evidence_for_an_impossible_pair_two_steps():
    """The smallest case hypothesis found: two states that both lead to state 0, and a
    confident reading of state 1 at step 1 (scale 0.05: the evidence favours the
    impossible pair by e^145000).  beta_0 was pulled from that pair alone and came out 0
    for both states, so the step-0 marginal fell back to uniform [0.5, 0.5]."""
    T = np.zeros((2, 1, 2))
    T[:, 0, 0] = 1.0
    mdp = TabularMDP(T, np.zeros((2, 1, 1)), [0.5, 0.5], 0.9,
                     obs_features=np.array([[[0.0]], [[1.0]]]))
    p, scale, c = 1 - 1e-12, 0.05, 0.5
    model = ConfidenceEvidence(FeatureNoise(reliability=[p]), scale)
    _, _, f, sm = core(mdp, torch.ones(2, 1, dtype=torch.float64), model,
                       [NoisyTrajectory([0, 1], [0, 0], [float("nan"), c])])
    q = 1 - p  # exact (Sterbenz)
    log_q = math.log1p(-p)
    ev = evidence(np.array([[log_q]]), np.array([c]), scale)[0, 0]
    ll = math.log(0.5 * p + 0.5 * q) + log_q + ev
    assert abs(float(f.log_likelihood[0]) - ll) < 1e-9
    expected = torch.tensor([[p / (p + q), q / (p + q)], [1.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(sm.pair_marginals[0], expected, rtol=1e-12, atol=1e-15)


def test_unreachable_state_with_feature_noise_matches_the_reference():
    """The same failure with the paper's Eq. 6 model (seeded: deterministic dynamics, an
    unreachable state the sensor reports for a while, reliabilities 1 - 1e-12..1 - 1e-4,
    10% wrong observations; it put mass on impossible pairs before the fix)."""
    case = build_case(4, S=4, A=3, M=3, lengths=(60, 20, 5), deterministic=True,
                      unreachable=True, stuck=True, reliability="near1", noise=0.1)
    mdp, policy, obs_model, trajs, model, logEs = case
    _, _, f, sm = core(mdp, policy, obs_model, trajs)
    check_against_reference(f, sm, model, logEs)


@pytest.mark.parametrize("order", ["forward", "backward"])
def test_subnormal_step_products_are_recomputed(order):
    """State 2 is unreachable and its factor (1) sets the shift of the middle step, where
    the possible pairs' factors are 1e-279: the products were ~1e-279 (above the old
    threshold 1e-280), so a path 1e-41 below the best was a subnormal with 4 digits.
    ``forward``: the filter entry; ``backward``: the backward message entry."""
    T = np.zeros((3, 1, 3))
    T[:, 0, :] = np.eye(3)
    mdp = TabularMDP(T, np.zeros((3, 1, 1)), [0.5, 0.5, 0.0], 0.9)
    a, b = 1e-41, 1e-279
    O = np.array([[1 - a - b, a, b], [a, 1 - a - b, b], [1e-3, 1e-3, 1 - 2e-3]])
    obs = [0, 2, 1] if order == "forward" else [1, 2, 0]
    _, _, f, sm = core(mdp, torch.ones(3, 1, dtype=torch.float64), KnownObservation(O),
                       [Trajectory(obs, [0, 0, 0])])
    lO = np.log(O)
    ll = logsumexp([math.log(0.5) + lO[g, obs].sum() for g in (0, 1)])
    assert abs(float(f.log_likelihood[0]) - ll) < 1e-12
    half = torch.tensor([0.5, 0.5, 0.0], dtype=torch.float64).expand(3, 3)
    torch.testing.assert_close(sm.pair_marginals[0], half, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- properties
CASE = dict(
    seed=st.integers(0, 2**32 - 1),
    S=st.integers(2, 5),
    A=st.integers(1, 3),
    M=st.integers(2, 4),
    deterministic=st.booleans(),
    unreachable=st.booleans(),
    timed=st.booleans(),
    sharpness=st.sampled_from([1.0, 50.0, 200.0, 500.0]),
    obs=st.sampled_from(["feature", "feature_raw", "confidence", "known"]),
    reliability=st.sampled_from(sorted(RELIABILITY)),
    scale=st.sampled_from([0.05, 0.3, 1.0]),
    conf_mode=st.sampled_from(["near", "far"]),
    noise=st.sampled_from([0.0, 0.1, 0.5]),
    stuck=st.booleans(),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lengths=st.lists(st.integers(1, 60), min_size=1, max_size=4), **CASE)
def test_random_adversarial_batches_match_the_log_space_reference(lengths, **kw):
    mdp, policy, obs_model, trajs, model, logEs = build_case(lengths=tuple(lengths), **kw)
    _, _, f, sm = core(mdp, policy, obs_model, trajs)
    redone = check_against_reference(f, sm, model, logEs)
    event("some trajectory in log space" if redone else "all in probability space")


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), long=st.integers(200, 1000),
       timed=st.booleans(), obs=st.sampled_from(["feature", "confidence"]))
def test_long_ragged_batches_stay_exact(seed, long, timed, obs):
    """T = 200..1000 with rewards x200, reliabilities 1 - 1e-12, 10% wrong observations
    and a stuck sensor."""
    kw = dict(S=4, A=3, M=5, unreachable=True, timed=timed, sharpness=200.0, obs=obs,
              reliability="sharp", scale=0.3, noise=0.1, stuck=True)
    mdp, policy, obs_model, trajs, model, logEs = build_case(
        seed, lengths=(long, long // 3, 1, 17), **kw)
    _, _, f, sm = core(mdp, policy, obs_model, trajs)
    redone = check_against_reference(f, sm, model, logEs)
    event(f"{redone} of 4 trajectories in log space")


@pytest.mark.parametrize("obs,timed", [("feature", False), ("confidence", True)])
def test_a_long_batch_takes_the_log_space_path_and_stays_exact(obs, timed):
    mdp, policy, obs_model, trajs, model, logEs = build_case(
        2, lengths=(1000, 333, 1, 17), S=4, A=3, M=5, unreachable=True, sharpness=200.0,
        obs=obs, timed=timed, reliability="sharp", noise=0.1, stuck=True)
    _, _, f, sm = core(mdp, policy, obs_model, trajs)
    assert check_against_reference(f, sm, model, logEs) >= 1


def hard_case(seed=7, lengths=(40, 25, 3, 40)):
    """A near-deterministic policy, reliabilities near 1, confidence evidence with a small
    scale, an unreachable state the sensor reports, 10% wrong observations (seeded: the
    exact regime, checked)."""
    return build_case(seed, S=5, A=3, M=3, lengths=lengths, unreachable=True,
                      sharpness=50.0, obs="confidence", reliability="near1", scale=0.3,
                      conf_mode="near", noise=0.1, stuck=True)


def test_the_hard_case_is_exact():
    mdp, policy, obs_model, trajs, model, logEs = hard_case()
    _, _, f, sm = core(mdp, policy, obs_model, trajs)
    check_against_reference(f, sm, model, logEs)


def test_chunked_statistics_equal_the_whole_batch_on_the_hard_case():
    mdp, policy, obs_model, trajs, model, logEs = hard_case()
    hmm, batch, f, sm = core(mdp, policy, obs_model, trajs)
    whole = posterior_from_hmm(hmm, batch)
    stats = {"marg": lambda p: p.pair_marginals, "g": lambda p: p.map_pairs(),
             "counts": lambda p: p.expected_counts(batch.max_length)[None]}
    for chunk in (1, 2 * batch.max_length * hmm.num_pairs, 10**9):
        out = posterior_statistics(hmm, batch, stats, chunk_elements=chunk)
        assert torch.equal(out["log_likelihood"], whole.log_likelihood)
        torch.testing.assert_close(out["marg"], whole.pair_marginals, rtol=0, atol=1e-14)
        assert torch.equal(out["g"], whole.map_pairs())
        torch.testing.assert_close(out["counts"].sum(0), whole.expected_counts(), rtol=0,
                                   atol=1e-12)
    for n, lE in enumerate(logEs):
        ll, marg, _ = reference(model, lE)
        np.testing.assert_allclose(whole.pair_marginals[n, :len(lE)].numpy(), marg,
                                   rtol=MARG_TOL, atol=MARG_TOL)


def test_map_pairs_are_the_reference_argmax():
    mdp, policy, obs_model, trajs, model, logEs = hard_case()
    hmm, batch, _, _ = core(mdp, policy, obs_model, trajs)
    g = posterior_from_hmm(hmm, batch).map_pairs()
    for n, lE in enumerate(logEs):
        _, marg, _ = reference(model, lE)
        top2 = np.sort(marg, 1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-6  # ties are broken by index: skip near-ties
        assert clear.mean() > 0.9
        assert np.array_equal(g[n, :len(lE)].numpy()[clear], marg.argmax(1)[clear])
        assert torch.all(g[n, len(lE):] == 0)


def test_ffbs_frequencies_match_the_reference_marginals_on_the_hard_case():
    """Pearson chi-square per step (bins with expected count >= 5, the rest pooled),
    Bonferroni over steps at 1e-4; every draw is a possible ground-truth path."""
    from scipy.stats import chi2

    mdp, policy, obs_model, trajs, model, logEs = hard_case(seed=11, lengths=(30, 12))
    hmm, batch, f, _ = core(mdp, policy, obs_model, trajs)
    D = 20000
    draws = ffbs_sample(hmm, batch, f, D, seed=5)
    _, log_T, log_pi, _ = model
    P = hmm.num_pairs
    steps = 0
    worst = 1.0
    for n, lE in enumerate(logEs):
        L = len(lE)
        _, marg, possible = reference(model, lE)
        d = draws.pairs[:, n, :L].numpy()
        assert np.all(draws.pairs[:, n, L:].numpy() == -1)
        assert np.all(possible[np.arange(L)[None, :], d])  # never an impossible pair
        assert np.all(np.isfinite(log_T[d[:, :-1], d[:, 1:]]))  # nor an impossible move
        for t in range(L):
            count = np.bincount(d[:, t], minlength=P)
            exp = D * marg[t]
            big = exp >= 5
            if big.sum() < 2 and exp[~big].sum() < 5:
                # (a near point mass: all but a handful of draws on one pair)
                assert count[~big].sum() <= max(10, 10 * exp[~big].sum())
                continue
            obs_ = np.append(count[big], count[~big].sum())
            exp_ = np.append(exp[big], exp[~big].sum())
            keep = exp_ > 0
            stat = ((obs_[keep] - exp_[keep]) ** 2 / exp_[keep]).sum()
            worst = min(worst, chi2.sf(stat, keep.sum() - 1))
            steps += 1
    assert steps >= 5
    assert worst > 1e-4 / steps, worst


def test_a_recorded_onion_trajectory_at_confidence_scale_0_05():
    """Trajectory 37 of the PyBullet onion recording (100 x 3 steps, seed 0), with the
    recording's per-feature reliabilities clipped to [1e-4, 1 - 1e-4] and confidence
    scale 0.05, under the expert policy.  The scaled recursion before issue 17 returned
    -116,882 nats against the exact -10,722: all 57^3 ground truths enumerated here."""
    from rimeo_ppl.domains.onion_sorting import expert_policy
    from rimeo_ppl.domains.onion_sorting.mdp import mdp as onion_mdp
    from rimeo_ppl.models.pair_hmm import emission_log_probs

    mdp = onion_mdp()
    rel = [0.9933333333333333, 0.9966666666666667, 0.9966666666666667, 0.9999,
           0.9966666666666667, 0.9966666666666667, 0.9933333333333333, 0.96,
           0.9166666666666666, 0.9999, 0.9999]
    traj = NoisyTrajectory([2, 17, 12], [1, 2, 3],
                           [0.78722505409555, 0.9799343750829373, 0.9965880029816416])
    model = ConfidenceEvidence(FeatureNoise(reliability=rel), 0.05)
    hmm, batch, f, sm = core(mdp, expert_policy(), model, [traj])
    E = emission_log_probs(hmm, batch)[:, :, 0]  # the library's factors: the recursion alone
    P = hmm.num_pairs
    log_T = hmm.transitions.dense_log()
    lp = (hmm.log_initial + E[0]).reshape(P, 1, 1) + \
        (log_T + hmm.log_policy + E[1]).reshape(P, P, 1) + \
        (log_T + hmm.log_policy + E[2]).reshape(1, P, P)
    ll = torch.logsumexp(lp.flatten(), 0)
    assert abs(float(ll) - -10722.3) < 0.1
    assert abs(float(f.log_likelihood[0] - ll)) < 1e-9 * abs(float(ll))
    w = torch.exp(lp - ll)
    marg = torch.stack([w.sum((1, 2)), w.sum((0, 2)), w.sum((0, 1))])
    torch.testing.assert_close(sm.pair_marginals[0], marg, rtol=0, atol=1e-9)
