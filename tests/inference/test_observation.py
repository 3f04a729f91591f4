"""Observation-model estimation (rimeo_ppl.inference.observation): Eqs. 6-8, RIFOM, conjugate.

References used here, all independent of the code under test: direct averages over
concatenated sessions (Eq. 7), Python loops over steps and ground truths (constraints,
expected counts), scipy's SLSQP on the maximum-entropy program, scipy's
``least_squares`` on inconsistent constraints, a grid posterior (Beta conjugacy) and
the Bernoulli KL written out by hand.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pyro.distributions as pdist
import pytest
import torch
from scipy.optimize import least_squares, minimize
from scipy.stats import beta as scipy_beta

from rimeo_ppl.data import DataValidationError, NoisyTrajectory
from rimeo_ppl.inference.observation import (
    OBJECTIVES,
    AgreementCounts,
    BetaReliability,
    ConfidenceStats,
    FeatureFrequencyStats,
    ObservationConstraints,
    estimate_ground_truth,
    expected_agreement_counts,
    kl_bernoulli,
    maxent_observation_step,
    observation_constraints,
)
from rimeo_ppl.mdp import DTYPE, MDPValidationError, TabularMDP
from rimeo_ppl.models.observation import feature_agreement, feature_kernel_log, pair_obs_features
from rimeo_ppl.models.pair_hmm import ObservedBatch, observed_batch

#: The brief's recovery tolerance on reliabilities.
RECOVERY_TOL = 1e-3


# ---------------------------------------------------------------------- fixtures
def random_mdp(S=8, A=4, M=5, seed=0) -> TabularMDP:
    """A random MDP with a random valid-pair set and random binary observation features."""
    rng = np.random.default_rng(seed)
    allowed = rng.random((S, A)) < 0.75
    allowed[np.arange(S), rng.integers(A, size=S)] = True
    T = rng.random((S, A, S)) + 0.1
    T /= T.sum(-1, keepdims=True)
    psi = (rng.random((S, A, M)) < 0.5).astype(float)
    return TabularMDP(T, rng.random((S, A, 2)), np.full(S, 1.0 / S), 0.9, None,
                      obs_features=psi, allowed=allowed)


def kernel(psi: torch.Tensor, o: torch.Tensor, g: torch.Tensor, p: torch.Tensor):
    """The raw Eq. 6 kernel k(o, g) for index vectors o, g."""
    return feature_kernel_log(psi[o] == psi[g], p).exp()


def simulated_session(mdp, p_true, seed, num_traj=6, length=5, frac_correct=0.3,
                      ground_map=None):
    """Noisy trajectories whose confidence is the true kernel k(o, g) (g-hat = g known).

    Every observed pair ``o`` comes from one ground truth ``ground_map[o]`` (so ``O-hat(o)``
    equals ``k(o, g)`` exactly and the constraints are consistent); pairs with ``k = 0``
    (a noiseless feature disagreeing) are never observed.
    """
    psi = pair_obs_features(mdp)
    P = mdp.num_pairs
    if ground_map is None:
        rng = np.random.default_rng(1000 + seed)
        ground_map = torch.arange(P)
        for o in range(P):
            k = kernel(psi, torch.full((P,), o), torch.arange(P), p_true)
            cand = [g for g in range(P) if g != o and k[g] > 0]
            if cand and rng.random() >= frac_correct:
                ground_map[o] = int(rng.choice(cand))
    gen = torch.Generator().manual_seed(seed)
    o = torch.randint(0, P, (num_traj, length), generator=gen)
    g = ground_map[o]
    conf = kernel(psi, o.reshape(-1), g.reshape(-1), p_true).reshape(o.shape)
    pairs = mdp.valid_pairs
    trajs = [NoisyTrajectory(pairs[o[n], 0], pairs[o[n], 1], conf[n]) for n in range(num_traj)]
    return trajs, g, ground_map


def one_hot_marginals(g: torch.Tensor, P: int) -> torch.Tensor:
    return torch.nn.functional.one_hot(g, P).to(DTYPE)


def constraints_from(A, target, weight=None) -> ObservationConstraints:
    A = torch.as_tensor(A, dtype=torch.bool)
    t = torch.as_tensor(target, dtype=DTYPE)
    w = torch.ones_like(t) if weight is None else torch.as_tensor(weight, dtype=DTYPE)
    return ObservationConstraints(A, t, w)


def entropy_np(p):
    return float(-(p * np.log(p) + (1 - p) * np.log(1 - p)).sum())


def kl_direct(p, q):
    out = 0.0
    for pj, qj in zip(p, q):
        for a, b in ((pj, qj), (1 - pj, 1 - qj)):
            if a > 0:
                out += math.inf if b == 0 else a * math.log(a / b)
    return out


# ---------------------------------------------------------------------- Eq. 7
def test_o_hat_running_average_equals_batch_average():
    mdp = random_mdp(seed=1)
    p_true = torch.tensor([0.9, 0.8, 0.7, 0.95, 0.85], dtype=DTYPE)
    sessions = [simulated_session(mdp, p_true, seed=s, num_traj=3 + s, length=2 + s)[0]
                for s in range(3)]
    stats = ConfidenceStats.empty(mdp.num_pairs)
    for trajs in sessions:
        new = stats.update(observed_batch(mdp, trajs))
        assert new is not stats
        stats = new
    # Direct average over the concatenated sessions, by a Python loop over steps.
    sums, counts = defaultdict(float), defaultdict(int)
    for trajs in sessions:
        for tr in trajs:
            for s, a, c in zip(tr.states.tolist(), tr.actions.tolist(), tr.confidence.tolist()):
                o = int(mdp.pair_index[s, a])
                sums[o] += c
                counts[o] += 1
    o_hat = stats.o_hat()
    assert torch.isfinite(o_hat).all()
    for o in range(mdp.num_pairs):
        if counts[o]:
            assert stats.observed[o]
            assert abs(float(o_hat[o]) - sums[o] / counts[o]) < 1e-14
            assert float(stats.counts[o]) == counts[o]
        else:
            assert not stats.observed[o] and float(o_hat[o]) == 0.0
    assert not stats.observed.all()  # some pairs unobserved: the mask is exercised
    assert float(stats.o_hat(fill=-1.0)[~stats.observed][0]) == -1.0
    # One batch with all sessions at once gives the same statistic.
    once = ConfidenceStats.empty(mdp.num_pairs).update(
        observed_batch(mdp, [t for trajs in sessions for t in trajs]))
    torch.testing.assert_close(once.o_hat(), o_hat, rtol=0, atol=1e-14)
    # The empty statistic is untouched by updates (immutability).
    assert float(ConfidenceStats.empty(3).counts.sum()) == 0.0


# ---------------------------------------------------------------------- g-hat, constraints
def test_estimate_ground_truth_is_per_step_argmax():
    torch.manual_seed(0)
    m = torch.distributions.Dirichlet(torch.ones(6, dtype=DTYPE)).sample((3, 4))
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
    g = estimate_ground_truth(m, mask)
    for n in range(3):
        for t in range(4):
            want = int(np.argmax(m[n, t].numpy())) if mask[n, t] else 0
            assert int(g[n, t]) == want
    with pytest.raises(MDPValidationError, match="rule"):
        estimate_ground_truth(m, mask, rule="viterbi")


def test_constraints_hard_and_soft_against_loops():
    mdp = random_mdp(seed=2)
    psi = pair_obs_features(mdp)
    P = mdp.num_pairs
    p_true = torch.tensor([0.9, 0.8, 0.7, 0.95, 0.85], dtype=DTYPE)
    trajs, g, _ = simulated_session(mdp, p_true, seed=3, num_traj=4, length=6)
    trajs[1] = NoisyTrajectory(trajs[1].states[:3], trajs[1].actions[:3],
                               trajs[1].confidence[:3])  # ragged: padding in the batch
    batch = observed_batch(mdp, trajs)
    stats = ConfidenceStats.empty(P).update(batch)
    o_hat = stats.o_hat()
    g = g.masked_fill(~batch.mask, 0)
    cons = observation_constraints(psi, batch.pairs, batch.mask, stats, ground_truth=g)
    want = defaultdict(float)
    for n in range(batch.num_trajectories):
        for t in range(int(batch.lengths[n])):
            o, gt = int(batch.pairs[n, t]), int(g[n, t])
            key = (tuple(bool(x) for x in (psi[o] == psi[gt]).tolist()), float(o_hat[o]))
            want[key] += 1.0
    got = {(tuple(a.tolist()), float(t)): float(w)
           for a, t, w in zip(cons.agreement, cons.target, cons.weight)}
    assert got == want
    assert float(cons.weight.sum()) == int(batch.mask.sum())
    # Soft constraints: every g with its posterior weight.
    m = torch.distributions.Dirichlet(torch.full((P,), 0.3, dtype=DTYPE)).sample(
        batch.pairs.shape)
    soft = observation_constraints(psi, batch.pairs, batch.mask, o_hat, pair_marginals=m,
                                   min_weight=0.0)
    want = defaultdict(float)
    for n in range(batch.num_trajectories):
        for t in range(int(batch.lengths[n])):
            o = int(batch.pairs[n, t])
            for gt in range(P):
                key = (tuple(bool(x) for x in (psi[o] == psi[gt]).tolist()), float(o_hat[o]))
                want[key] += float(m[n, t, gt])
    got = {(tuple(a.tolist()), float(t)): float(w)
           for a, t, w in zip(soft.agreement, soft.target, soft.weight)}
    assert got.keys() == want.keys()
    for key, w in want.items():
        assert abs(got[key] - w) < 1e-12
    # Soft constraints from one-hot marginals are the hard ones.
    one_hot = observation_constraints(psi, batch.pairs, batch.mask, stats,
                                      pair_marginals=one_hot_marginals(g, P))
    assert torch.equal(one_hot.agreement, cons.agreement)
    assert torch.equal(one_hot.weight, cons.weight)
    # Hard constraints from one-hot marginals via estimate_ground_truth are the same.
    cons2 = observation_constraints(psi, batch.pairs, batch.mask, stats,
                                    ground_truth=estimate_ground_truth(
                                        one_hot_marginals(g, P), batch.mask))
    assert torch.equal(cons2.agreement, cons.agreement)
    assert torch.equal(cons2.weight, cons.weight)


# ---------------------------------------------------------------------- Eq. 8: recovery
def _recovery_problem(p_true, seed):
    """Two sessions of simulated data; constraints with g-hat = g (one-hot marginals)."""
    mdp = random_mdp(S=9, A=4, M=5, seed=seed)
    psi = pair_obs_features(mdp)
    stats = ConfidenceStats.empty(mdp.num_pairs)
    freq = FeatureFrequencyStats.empty(psi.shape[1])
    all_trajs, gts, gmap = [], [], None
    for s in range(2):
        trajs, g, gmap = simulated_session(mdp, p_true, seed=10 * seed + s, num_traj=8,
                                           length=5, ground_map=gmap)
        b = observed_batch(mdp, trajs)
        stats, freq = stats.update(b), freq.update(b, psi)
        all_trajs += trajs
        gts.append(g)
    b = observed_batch(mdp, all_trajs)
    g_hat = estimate_ground_truth(one_hot_marginals(torch.cat(gts), mdp.num_pairs), b.mask)
    cons = observation_constraints(psi, b.pairs, b.mask, stats, ground_truth=g_hat)
    return cons, freq


@pytest.mark.parametrize("objective", OBJECTIVES)
@pytest.mark.parametrize("case", ["interior", "noiseless"])
def test_maxent_recovers_true_reliabilities(objective, case):
    if case == "interior":
        p_true = torch.tensor([0.72, 0.85, 0.62, 0.91, 0.66], dtype=DTYPE)
    else:  # two noiseless features: disagreements on them have kernel exactly 0
        p_true = torch.tensor([1.0, 0.7, 0.9, 1.0, 0.8], dtype=DTYPE)
    cons, freq = _recovery_problem(p_true, seed=3)
    assert cons.num_constraints > cons.num_features
    res = maxent_observation_step(cons, objective=objective)
    assert res.consistent, res.message
    assert res.converged, res.message
    assert res.local_maximum
    assert float((res.reliability - p_true).abs().max()) < RECOVERY_TOL, res.message
    assert res.max_residual < 1e-5
    torch.testing.assert_close(res.residuals, cons.residuals(res.reliability))
    assert abs(res.entropy - float(
        -(torch.xlogy(res.reliability, res.reliability)
          + torch.xlogy(1 - res.reliability, 1 - res.reliability)).sum())) < 1e-12
    if case == "noiseless":
        assert "forced to exactly 0 or 1" in res.message
        assert torch.equal(res.reliability[[0, 3]], torch.ones(2, dtype=DTYPE))
    # The frequentist (RIFOM) estimate on the same data is much further from the truth.
    kl_maxent = float(kl_bernoulli(p_true, res.reliability))
    kl_freq = float(kl_bernoulli(p_true, freq.reliability()))
    assert kl_maxent < 1e-5 < 0.05 < kl_freq


# ---------------------------------------------------------------------- Eq. 8: MaxEnt vs SLSQP
#: Underdetermined programs (fewer constraints than features), where the maximum-entropy
#: choice matters: (agreement patterns, reliabilities that generate the targets).
UNDERDETERMINED = [
    ([[0, 1, 0, 1], [1, 1, 0, 0]], [0.55, 0.82, 0.93, 0.68]),
    ([[0, 0, 1, 1, 0, 1], [1, 0, 0, 1, 1, 1], [0, 1, 0, 1, 1, 0]],
     [0.6, 0.68, 0.56, 0.67, 0.93, 0.93]),
    ([[1, 1, 1, 1, 0, 1], [1, 0, 1, 1, 1, 1], [0, 1, 1, 1, 1, 1]],
     [0.8, 0.9, 0.75, 0.95, 0.85, 0.7]),
]


def _targets(A_list, p_gen):
    A = np.array(A_list, dtype=float)
    p = np.array(p_gen)
    return np.exp(A @ np.log(p) + (1 - A) @ np.log(1 - p))


def slsqp_maxent(A_list, target, starts=12, unique=True):
    """The global maximum of the program by SLSQP from several starts; with ``unique`` the
    instance must have a unique one (the program is not convex)."""
    A = np.array(A_list, dtype=float)
    M = A.shape[1]

    def c_eq(p):
        return A @ np.log(p) + (1 - A) @ np.log(1 - p) - np.log(target)

    rng = np.random.default_rng(0)
    sols = []
    for k in range(starts):
        x0 = np.full(M, 0.5) if k == 0 else rng.uniform(0.05, 0.95, M)
        r = minimize(lambda p: -entropy_np(p), x0, jac=lambda p: np.log(p) - np.log(1 - p),
                     constraints=[{"type": "eq", "fun": c_eq}], method="SLSQP",
                     bounds=[(1e-9, 1 - 1e-9)] * M, options={"ftol": 1e-15, "maxiter": 1000})
        if r.success and np.abs(c_eq(r.x)).max() < 1e-9:
            sols.append(r.x)
    best = max(sols, key=entropy_np)
    for x in sols:  # every start reaching the best entropy found the same point
        if unique and entropy_np(x) > entropy_np(best) - 1e-9:
            assert np.abs(x - best).max() < 1e-5
    return best


@pytest.mark.parametrize("instance", range(len(UNDERDETERMINED)))
def test_maxent_matches_slsqp(instance):
    A_list, p_gen = UNDERDETERMINED[instance]
    target = _targets(A_list, p_gen)
    cons = constraints_from(A_list, target)
    ref = slsqp_maxent(A_list, target)
    runs = [("lagrangian-gradient", "log", "projected"), ("lagrangian-gradient", "log", "joint"),
            ("augmented-lagrangian", "log", "projected"),
            ("augmented-lagrangian", "linear", "projected")]
    for objective, space, multipliers in runs:
        res = maxent_observation_step(cons, objective=objective, space=space,
                                      multipliers=multipliers)
        assert res.converged and res.consistent and res.local_maximum, res.message
        np.testing.assert_allclose(res.reliability.numpy(), ref, atol=1e-6,
                                   err_msg=f"{objective} {space} {multipliers}")
        assert res.entropy > entropy_np(ref) - 1e-7  # feasible to ~1e-9 only
        assert res.max_residual < 1e-6
    if instance == 0:  # (slow) the authors' penalty method, to its last penalty's accuracy
        res = maxent_observation_step(cons, objective="penalty")
        np.testing.assert_allclose(res.reliability.numpy(), ref, atol=1e-3)
        assert res.consistent and res.max_residual < 1e-3


@pytest.mark.parametrize("objective", ["lagrangian-gradient", "augmented-lagrangian"])
def test_saddle_point_escaped(objective):
    # p0 p1 = 0.05^2: from the symmetric start the least-squares point is p0 = p1 = 0.05,
    # a critical point of L that is an entropy *minimum* along the constraint (a saddle of
    # the program); the maxima are asymmetric.  Reference: a 1-D search along the curve.
    c = 0.05**2
    cons = constraints_from([[1, 1]], [c])
    res = maxent_observation_step(cons, objective=objective)
    assert res.local_maximum and res.consistent, res.message
    assert "escape" in res.message

    def neg_h(u):
        return -entropy_np(np.array([math.sqrt(c) * math.exp(u), math.sqrt(c) * math.exp(-u)]))

    ref = minimize(lambda u: neg_h(u[0]), [1.0], method="Nelder-Mead",
                   bounds=[(0.0, -0.5 * math.log(c) - 1e-9)],
                   options={"xatol": 1e-12, "fatol": 1e-15})
    u = ref.x[0]
    want = sorted([math.sqrt(c) * math.exp(u), math.sqrt(c) * math.exp(-u)])
    np.testing.assert_allclose(sorted(res.reliability.tolist()), want, atol=1e-6)
    assert res.entropy > entropy_np(np.full(2, 0.05)) + 0.01


def test_restarts_find_a_better_local_maximum():
    # A non-convex instance: from 0.5 the solver finds a local maximum; random restarts
    # find the global one (checked against SLSQP from several starts).  Features 0-2 are
    # exchangeable, so the global maximum is unique up to their order.
    A_list = [[1, 1, 1, 1], [0, 0, 0, 1]]
    target = _targets(A_list, [0.321, 0.075, 0.427, 0.144])
    cons = constraints_from(A_list, target)
    ref = slsqp_maxent(A_list, target, unique=False)
    one = maxent_observation_step(cons, objective="augmented-lagrangian")
    best = maxent_observation_step(cons, objective="augmented-lagrangian", restarts=3)
    assert one.local_maximum and best.local_maximum and best.consistent
    assert best.entropy > one.entropy + 0.05
    assert "best of 4 starts" in best.message
    assert abs(best.entropy - entropy_np(ref)) < 1e-7
    got = best.reliability.numpy()
    np.testing.assert_allclose(np.sort(got[:3]), np.sort(ref[:3]), atol=1e-6)
    np.testing.assert_allclose(got[3], ref[3], atol=1e-6)


# ---------------------------------------------------------------------- Eq. 8: inconsistent
@pytest.mark.parametrize("space", ["log", "linear"])
def test_inconsistent_constraints_least_squares(space):
    rng = np.random.default_rng(7)
    M, C = 4, 9
    A = rng.random((C, M)) < 0.6
    A[0] = True
    p_gen = rng.uniform(0.6, 0.95, M)
    clean = np.exp(A @ np.log(p_gen) + (~A) @ np.log(1 - p_gen))
    target = np.clip(clean * np.exp(rng.normal(0, 0.15, C)), 1e-3, 1.0)
    weight = rng.integers(1, 4, C).astype(float)
    cons = constraints_from(A, target, weight)
    Af = A.astype(float)

    def resid(z):
        lp, lq = -np.logaddexp(0, -z), -np.logaddexp(0, z)
        lk = Af @ lp + (1 - Af) @ lq
        h = lk - np.log(target) if space == "log" else np.exp(lk) - target
        return np.sqrt(weight) * h

    ref = least_squares(resid, np.zeros(M), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    p_ref = 1 / (1 + np.exp(-ref.x))
    assert np.abs(resid(ref.x)).max() > 1e-3  # really inconsistent
    k_ref = np.exp(Af @ np.log(p_ref) + (1 - Af) @ np.log(1 - p_ref))
    for objective in OBJECTIVES:
        res = maxent_observation_step(cons, objective=objective, space=space)
        assert not res.consistent
        assert "INCONSISTENT" in res.message and "least-squares" in res.message
        # The penalty method stops at a violation of constraint_tol (1e-6) of the
        # least-squares fits; the others solve them to ~1e-9.
        tol = 1e-4 if objective == "penalty" else 1e-7
        np.testing.assert_allclose(res.reliability.numpy(), p_ref, atol=tol, err_msg=objective)
        np.testing.assert_allclose(res.residuals.numpy(), k_ref - target, atol=tol)
        assert abs(res.max_residual - np.abs(k_ref - target).max()) < tol


def test_same_pattern_different_targets_is_inconsistent():
    # g-hat = o everywhere: the all-agree pattern with two targets.  Least squares in log
    # space fits the geometric mean; maximum entropy then shares it equally.
    cons = constraints_from([[1, 1, 1], [1, 1, 1]], [0.5, 0.8], [1.0, 3.0])
    res = maxent_observation_step(cons)
    assert not res.consistent
    fit = math.exp((math.log(0.5) + 3 * math.log(0.8)) / 4)
    np.testing.assert_allclose(res.reliability.numpy(), np.full(3, fit ** (1 / 3)), atol=1e-7)
    assert bool(cons.never_disagreeing.all())


# ---------------------------------------------------------------------- Eq. 8: warm start
@pytest.mark.parametrize("objective", ["lagrangian-gradient", "augmented-lagrangian"])
def test_warm_start_needs_fewer_iterations(objective):
    A_list, p_gen = UNDERDETERMINED[2]
    t1 = _targets(A_list, p_gen)
    first = maxent_observation_step(constraints_from(A_list, t1), objective=objective)
    t2 = t1 * np.array([1.01, 0.99, 1.005])  # the next session's O-hat moved a little
    cons2 = constraints_from(A_list, t2)
    cold = maxent_observation_step(cons2, objective=objective)
    warm = maxent_observation_step(cons2, init=first.reliability, objective=objective)
    assert cold.converged and warm.converged
    torch.testing.assert_close(warm.reliability, cold.reliability, rtol=0, atol=1e-6)
    assert warm.iterations < cold.iterations
    # Random initialization (the authors') is seeded; it may find another local maximum
    # (the program is not convex) but none with more entropy than the global one.
    rnd = maxent_observation_step(cons2, init="random", seed=3, objective=objective)
    again = maxent_observation_step(cons2, init="random", seed=3, objective=objective)
    assert torch.equal(rnd.reliability, again.reliability)
    assert rnd.entropy < cold.entropy + 1e-7 and rnd.max_residual < 1e-6


def test_fixed_features_keep_their_value():
    A_list, p_gen = UNDERDETERMINED[2]
    cons = constraints_from(A_list, _targets(A_list, p_gen))
    init = torch.full((6,), 0.5, dtype=DTYPE)
    init[1] = 0.9
    fixed = torch.tensor([False, True, False, False, False, False])
    res = maxent_observation_step(cons, init=init, fixed=fixed)
    assert float(res.reliability[1]) == 0.9
    assert res.consistent and res.max_residual < 1e-8


# ---------------------------------------------------------------------- RIFOM
def test_feature_frequency_stats():
    mdp = random_mdp(seed=4)
    psi = pair_obs_features(mdp)
    p_true = torch.tensor([0.9, 0.8, 0.7, 0.95, 0.85], dtype=DTYPE)
    s1 = simulated_session(mdp, p_true, seed=1, num_traj=2, length=3)[0]
    s2 = simulated_session(mdp, p_true, seed=2, num_traj=5, length=7)[0]
    st = FeatureFrequencyStats.empty(psi.shape[1])
    torch.testing.assert_close(st.reliability(), torch.full((5,), 0.5, dtype=DTYPE))
    st1 = st.update(observed_batch(mdp, s1), psi)
    st2 = st1.update(observed_batch(mdp, s2), psi)
    assert float(st.steps) == 0.0  # immutable

    def freq(trajs):
        rows = [psi[int(mdp.pair_index[s, a])] for tr in trajs
                for s, a in zip(tr.states.tolist(), tr.actions.tolist())]
        return torch.stack(rows).mean(0), len(rows)

    pooled, _ = freq(s1 + s2)  # every step counts, not only the last one of a trajectory
    torch.testing.assert_close(st2.reliability(), pooled, rtol=0, atol=1e-14)
    f1, _ = freq(s1)
    f2, _ = freq(s2)
    torch.testing.assert_close(st2.reliability("trajectories"), (2 * f1 + 5 * f2) / 7,
                               rtol=0, atol=1e-14)
    last_only = torch.stack([psi[int(mdp.pair_index[tr.states[-1], tr.actions[-1]])]
                             for tr in s1 + s2]).mean(0)
    assert not torch.allclose(st2.reliability(), last_only)
    with pytest.raises(MDPValidationError, match="weighting"):
        st2.reliability("sessions")


# ---------------------------------------------------------------------- conjugate
def test_expected_agreement_counts_against_loops():
    mdp = random_mdp(seed=5)
    psi = pair_obs_features(mdp)
    P, M = psi.shape
    torch.manual_seed(0)
    N, T = 3, 5
    m = torch.distributions.Dirichlet(torch.full((P,), 0.5, dtype=DTYPE)).sample((N, T))
    obs = torch.randint(0, P, (N, T))
    mask = torch.ones(N, T, dtype=torch.bool)
    mask[1, 3:] = False
    mask[2, 1:] = False
    m_pad = m.clone()
    m_pad[~mask] = float("nan")  # padded steps are ignored, whatever they hold
    counts = expected_agreement_counts(m_pad, obs, mask, psi)
    assert isinstance(counts, AgreementCounts)
    agree, disagree = np.zeros(M), np.zeros(M)
    for n in range(N):
        for t in range(T):
            if not mask[n, t]:
                continue
            for g in range(P):
                for j in range(M):
                    if psi[obs[n, t], j] == psi[g, j]:
                        agree[j] += float(m[n, t, g])
                    else:
                        disagree[j] += float(m[n, t, g])
    np.testing.assert_allclose(counts.agree.numpy(), agree, rtol=0, atol=1e-12)
    np.testing.assert_allclose(counts.disagree.numpy(), disagree, rtol=0, atol=1e-12)
    np.testing.assert_allclose((counts.agree + counts.disagree).numpy(),
                               np.full(M, int(mask.sum())), atol=1e-12)


def test_beta_reliability_updates_and_conjugacy():
    prior = BetaReliability.prior(3, 2.0, 3.0)
    b1 = prior.update(torch.tensor([4.0, 0.0, 1.5], dtype=DTYPE),
                      torch.tensor([1.0, 2.0, 0.5], dtype=DTYPE))
    torch.testing.assert_close(b1.alpha, torch.tensor([6.0, 2.0, 3.5], dtype=DTYPE))
    torch.testing.assert_close(b1.beta, torch.tensor([4.0, 5.0, 3.5], dtype=DTYPE))
    torch.testing.assert_close(prior.alpha, torch.full((3,), 2.0, dtype=DTYPE))  # immutable
    b2 = b1.update(torch.ones(3, dtype=DTYPE), torch.zeros(3, dtype=DTYPE), decay=0.5)
    torch.testing.assert_close(b2.alpha, 0.5 * b1.alpha + 1)
    torch.testing.assert_close(b2.beta, 0.5 * b1.beta)
    torch.testing.assert_close(b1.mean(), b1.alpha / (b1.alpha + b1.beta))
    torch.testing.assert_close(b1.mode(), (b1.alpha - 1) / (b1.alpha + b1.beta - 2))
    edge = BetaReliability(torch.tensor([1.0, 0.5, 3.0, 0.5, 0.4, 0.7, 1.0], dtype=DTYPE),
                           torch.tensor([1.0, 2.0, 0.5, 0.5, 0.6, 0.3, 3.0], dtype=DTYPE))
    torch.testing.assert_close(edge.mode(), torch.tensor([0.5, 0.0, 1.0, 0.5, 0.0, 1.0, 0.0],
                                                         dtype=DTYPE))
    d = b1.to_distribution()
    assert isinstance(d, pdist.Beta)
    x = torch.tensor([0.3, 0.5, 0.9], dtype=DTYPE)
    np.testing.assert_allclose(d.log_prob(x).numpy(),
                               scipy_beta.logpdf(x.numpy(), b1.alpha.numpy(), b1.beta.numpy()),
                               rtol=1e-10)
    # Conjugacy: with the ground truth known, the grid posterior of p_j under the raw
    # Eq. 6 kernel (prior Beta(2, 3)) is Beta(2 + #agree, 3 + #disagree).
    mdp = random_mdp(seed=6)
    psi = pair_obs_features(mdp)
    p_true = torch.tensor([0.9, 0.6, 0.75, 0.8, 0.7], dtype=DTYPE)
    trajs, g, _ = simulated_session(mdp, p_true, seed=6, num_traj=3, length=4)
    batch = observed_batch(mdp, trajs)
    counts = expected_agreement_counts(one_hot_marginals(g, mdp.num_pairs), batch.pairs,
                                       batch.mask, psi)
    post = BetaReliability.prior(5, 2.0, 3.0).update(*counts)
    grid = torch.linspace(0.0005, 0.9995, 2000, dtype=DTYPE)
    agree = feature_agreement(psi)[g.reshape(-1), batch.pairs.reshape(-1)]  # [steps, M]
    j = 1
    loglik = torch.stack([feature_kernel_log(agree, torch.full((5,), 0.5, dtype=DTYPE)
                                             .index_put((torch.tensor([j]),), v.reshape(1)))
                          .sum() for v in grid])
    logpost = loglik + torch.log(grid) * 1 + torch.log1p(-grid) * 2
    dens = torch.softmax(logpost, 0) / (grid[1] - grid[0])
    ref = scipy_beta.pdf(grid.numpy(), float(post.alpha[j]), float(post.beta[j]))
    np.testing.assert_allclose(dens.numpy(), ref, atol=2e-3 * ref.max())


# ---------------------------------------------------------------------- KL
def test_kl_bernoulli_against_direct_formula():
    rng = np.random.default_rng(0)
    p, q = rng.uniform(0.01, 0.99, 6), rng.uniform(0.01, 0.99, 6)
    got = kl_bernoulli(torch.as_tensor(p), torch.as_tensor(q))
    assert abs(float(got) - kl_direct(p, q)) < 1e-12
    per = kl_bernoulli(torch.as_tensor(p), torch.as_tensor(q), reduction="none")
    np.testing.assert_allclose(per.numpy(), [kl_direct([a], [b]) for a, b in zip(p, q)],
                               atol=1e-13)
    assert float(kl_bernoulli(torch.as_tensor(p), torch.as_tensor(p), eps=None)) == 0.0
    # p in {0, 1}: 0 log 0 = 0.
    p_edge = torch.tensor([1.0, 0.0, 0.7], dtype=DTYPE)
    q_edge = torch.tensor([0.9, 0.2, 0.7], dtype=DTYPE)
    assert abs(float(kl_bernoulli(p_edge, q_edge, eps=None))
               - kl_direct(p_edge.tolist(), q_edge.tolist())) < 1e-14
    assert float(kl_bernoulli(torch.ones(2, dtype=DTYPE), torch.ones(2, dtype=DTYPE),
                              eps=None)) == 0.0
    # q in {0, 1} mismatched: infinite without clipping, finite (default eps) with it.
    q_bad = torch.tensor([0.9, 0.2, 1.0], dtype=DTYPE)
    assert math.isinf(float(kl_bernoulli(p_edge, q_bad, eps=None)))
    clipped = float(kl_bernoulli(p_edge, q_bad))
    want = kl_direct(p_edge.tolist(), [0.9, 0.2, 1 - 1e-6])
    assert math.isfinite(clipped) and abs(clipped - want) < 1e-12
    assert abs(float(kl_bernoulli(torch.ones(1, dtype=DTYPE), torch.ones(1, dtype=DTYPE)))
               + math.log(1 - 1e-6)) < 1e-15


# ---------------------------------------------------------------------- bad input
def test_bad_input_messages():
    mdp = random_mdp(seed=8)
    psi = pair_obs_features(mdp)
    P = mdp.num_pairs
    trajs = simulated_session(mdp, torch.full((5,), 0.9, dtype=DTYPE), seed=0, num_traj=2,
                              length=3)[0]
    batch = observed_batch(mdp, trajs)
    conf = batch.confidence.clone()
    conf[1, 2] = float("nan")
    bad = ObservedBatch(batch.pairs, batch.mask, batch.lengths, conf, batch.scale)
    with pytest.raises(DataValidationError, match=r"confidence\[1\], step 2.*\(0, 1\]"):
        ConfidenceStats.empty(P).update(bad)
    bad_pairs = batch.pairs.clone()
    bad_pairs[0, 1] = P
    with pytest.raises(DataValidationError, match=r"pairs\[0\], step 1: pair index out"):
        ConfidenceStats.empty(P).update(
            ObservedBatch(bad_pairs, batch.mask, batch.lengths, batch.confidence, batch.scale))
    with pytest.raises(DataValidationError, match="ObservedBatch"):
        ConfidenceStats.empty(P).update(trajs)
    # Empty constraint set.
    empty = constraints_from(np.zeros((0, 5), dtype=bool), np.zeros(0))
    with pytest.raises(DataValidationError, match="empty"):
        maxent_observation_step(empty)
    stats = ConfidenceStats.empty(P).update(batch)
    with pytest.raises(DataValidationError, match="no observed step"):
        observation_constraints(psi, batch.pairs, torch.zeros_like(batch.mask), stats,
                                ground_truth=batch.pairs)
    # A step whose pair has no O-hat.
    with pytest.raises(DataValidationError, match=r"observed\[0\], step 0: pair .* no O-hat"):
        observation_constraints(psi, batch.pairs, batch.mask, ConfidenceStats.empty(P),
                                ground_truth=batch.pairs)
    with pytest.raises(DataValidationError, match="exactly one"):
        observation_constraints(psi, batch.pairs, batch.mask, stats)
    # Wrong shapes.
    with pytest.raises(DataValidationError, match="pair_marginals"):
        expected_agreement_counts(torch.full((2, 3, P + 1), 1.0 / (P + 1), dtype=DTYPE),
                                  batch.pairs, batch.mask, psi)
    with pytest.raises(DataValidationError, match=r"mask: expected shape"):
        estimate_ground_truth(torch.full((2, 3, P), 1.0 / P, dtype=DTYPE),
                              torch.ones(2, 4, dtype=torch.bool))
    m = torch.full((2, 3, P), 1.0 / P, dtype=DTYPE)
    m[0, 1, 0] = 0.5
    with pytest.raises(DataValidationError, match=r"pair_marginals\[0\], step 1: .*sum to 1"):
        estimate_ground_truth(m, torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(MDPValidationError, match="psi_pairs.*binary"):
        observation_constraints(psi * 0.5, batch.pairs, batch.mask, stats,
                                ground_truth=batch.pairs)
    cons = observation_constraints(psi, batch.pairs, batch.mask, stats,
                                   ground_truth=batch.pairs)
    with pytest.raises(MDPValidationError, match=r"init: expected shape \[5\]"):
        maxent_observation_step(cons, init=torch.full((4,), 0.5, dtype=DTYPE))
    with pytest.raises(MDPValidationError, match=r"init\[2\]: must lie in \[0, 1\]"):
        maxent_observation_step(cons, init=torch.tensor([0.5, 0.5, float("nan"), 0.5, 0.5]))
    with pytest.raises(MDPValidationError, match="objective"):
        maxent_observation_step(cons, objective="newton")
    with pytest.raises(DataValidationError, match=r"constraints.target, step 0: must be"):
        constraints_from([[True, False]], [float("nan")])
    with pytest.raises(MDPValidationError, match=r"p_est: expected shape \[2\]"):
        kl_bernoulli(torch.ones(2, dtype=DTYPE), torch.ones(3, dtype=DTYPE))
    with pytest.raises(MDPValidationError, match=r"agree\[0\]"):
        BetaReliability.prior(2).update(torch.tensor([-1.0, 0.0]), torch.zeros(2))
    with pytest.raises(MDPValidationError, match="decay"):
        BetaReliability.prior(2).update(torch.zeros(2), torch.zeros(2), decay=0.0)
