"""rimeo-ml and its oracle: EM converges to a stationary point of the penalized marginal
likelihood of the Pyro program, climbs it monotonically, resumes exactly, checks its
options, and reduces to MLIRL on clean data.

The objective the EM is checked against (one first session of ``N`` trajectories)::

    f(theta, p, s) = sum_n log P(xi_o^n, c^n | theta, p, s)      (Pyro's DiscreteHMM)
                     + sum_j (alpha_j - 1) log p_j + (beta_j - 1) log(1 - p_j)
                     - (l2 / 2) |theta|^2

with ``s`` the confidence evidence's scale (learned unless ``learn_scale=False``), the
Beta prior ``alpha = 1 + c p0``, ``beta = 1 + c (1 - p0)`` (``c = prior_strength``,
``p0 = init_reliability``), and the ridge on the total (the theta M-step is ``mlirl_fit``
on per-trajectory expected counts with ridge ``l2 / n``).  ``log P`` is computed twice,
independently: by Pyro (``rimeo_marginal_model`` traced) and by enumerating every
ground-truth sequence in loops (the latter also differentiable in ``s``).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pyro
import pytest
import torch
from conftest import make_random_mdp, random_theta

from rimeo_ppl import NoisyTrajectory, Trajectory
from rimeo_ppl.errors import LearnerOptionError, UnknownOptionError
from rimeo_ppl.inference.em import (
    e_step,
    expected_reliability_log_likelihood,
)
from rimeo_ppl.irl import mlirl_log_likelihood
from rimeo_ppl.learners import (
    METHODS,
    MLIRL,
    IncrementalLearner,
    OracleMLIRL,
    RobustMLIRL,
    make_learner,
)
from rimeo_ppl.models.observation import (
    ConfidenceEvidence,
    FeatureNoise,
    KnownObservation,
    pair_obs_features,
)
from rimeo_ppl.models.program import prior_predictive, rimeo_marginal_model
from rimeo_ppl.planning import soft_policy

D = torch.float64
CLIP = RobustMLIRL.CLIP
L2 = 0.05
TRUTH = torch.tensor([0.85, 0.75, 0.9], dtype=D)
N = 24
LENGTHS = [3, 2, 3, 1] * 6
#: The scores are the Eq. 6 kernel of the truth times exp(SCORE_NOISE * normal) (capped at
#: 1), so that the maximum-likelihood scale of the evidence is interior.
SCORE_NOISE = 0.3


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def mdp():
    """3 states x 2 actions, every pair allowed, dense random dynamics, 2 reward
    features; 3 observation features giving the 6 pairs 6 distinct codes (seed 9)."""
    m = make_random_mdp(3, 2, 2, horizon=None, discount=0.9, seed=9, M=3)
    codes = pair_obs_features(m)
    assert m.num_pairs == 6 and torch.unique(codes, dim=0).shape[0] == 6
    return m


def _simulate(mdp, lengths, seed):
    pp = prior_predictive(mdp.with_horizon(3), len(lengths), lengths,
                          theta=random_theta(2, seed=1, scale=1.5), reliability=TRUTH,
                          seed=seed)
    rng = np.random.default_rng(seed)
    obs = []
    for t in pp.observed:
        noise = torch.as_tensor(np.exp(SCORE_NOISE * rng.normal(size=len(t))), dtype=D)
        obs.append(NoisyTrajectory(t.states, t.actions, (t.confidence * noise).clamp(max=1.0)))
    return obs, pp.ground_truth


@pytest.fixture(scope="module")
def simulated(mdp):
    """One session simulated from the program (theta, P* = TRUTH), ragged lengths, noisy
    scores, two of them missing; and its ground truth."""
    obs, truth = _simulate(mdp, LENGTHS, 3)
    for n in (1, 6):
        c = obs[n].confidence.clone()
        c[0] = float("nan")
        obs[n] = NoisyTrajectory(obs[n].states, obs[n].actions, c)
    return obs, truth


@pytest.fixture(scope="module")
def data(simulated):
    return simulated[0]


@pytest.fixture(scope="module")
def stream(mdp):
    """Three more sessions (lengths <= 3) for the multi-session tests."""
    return [_simulate(mdp, lengths, 20 + i)[0]
            for i, lengths in enumerate(([3, 2, 3, 1], [2, 3, 3], [1, 3, 2, 3, 2]))]


# ---------------------------------------------------------------- the objective
def factory(normalized: bool, scale: float | None, psi: torch.Tensor):
    """The learner's observation model for a reliability: clipped Eq. 6 (+ evidence)."""

    def make(p):
        base = FeatureNoise(psi, p.clamp(CLIP, 1 - CLIP), normalized=normalized)
        return base if scale is None else ConfidenceEvidence(base, scale)

    return make


def pyro_log_likelihood(pm, trajs, theta, p, *, normalized=True, scale=0.5):
    """``sum_n log P(xi_o^n (, c^n) | theta, p, s)`` from Pyro's DiscreteHMM program."""
    fac = factory(normalized, None if scale is None else float(scale), pair_obs_features(pm))
    tr = pyro.poutine.trace(rimeo_marginal_model).get_trace(
        pm, trajs, theta=theta, reliability=p, obs_model_factory=fac)
    return tr.log_prob_sum()


def brute_log_likelihood(pm, trajs, theta, p, *, normalized=True, scale=0.5):
    """The same by enumerating every ground-truth sequence, with Eq. 6, the evidence and
    the chain's log-factors written as loops over pairs and features (differentiable in
    theta, p and a tensor scale)."""
    vp = pm.valid_pairs.tolist()
    P = len(vp)
    psi = pair_obs_features(pm).numpy()
    M = psi.shape[1]
    q = p.clamp(CLIP, 1 - CLIP)
    logk = torch.stack([torch.stack([
        torch.stack([torch.log(q[j]) if psi[o, j] == psi[g, j] else torch.log1p(-q[j])
                     for j in range(M)]).sum() for g in range(P)]) for o in range(P)])
    logz = torch.logsumexp(logk, 0)
    pol = soft_policy(pm, theta)
    pol = pol if pol.dim() == 3 else pol.unsqueeze(0)
    T = pm.dense_transitions()
    initial = torch.stack([torch.log(pm.initial[s]) + torch.log(pol[0, s, a]) for s, a in vp])
    Lmax = max(len(t) for t in trajs)
    # step t - 1 -> t: log T(s_t | s, a) + log pi_t(a_t | s_t), [P, P]
    trans = [torch.stack([torch.stack([
        math.log(float(T[s, a, s2])) + torch.log(pol[min(t, pol.shape[0] - 1), s2, a2])
        for s2, a2 in vp]) for s, a in vp]) for t in range(1, Lmax)]
    s = None if scale is None else torch.as_tensor(scale, dtype=D)
    seqs = {L: torch.tensor(list(itertools.product(range(P), repeat=L))).reshape(-1, L)
            for L in range(1, Lmax + 1)}
    total = torch.zeros((), dtype=D)
    for tr in trajs:
        o_seq = [vp.index([int(a), int(b)]) for a, b in zip(tr.states, tr.actions)]
        c_seq = (tr.confidence.tolist() if getattr(tr, "confidence", None) is not None
                 else [float("nan")] * len(tr))
        g = seqs[len(o_seq)]
        lj = initial[g[:, 0]]
        for t, o in enumerate(o_seq):
            row = logk[o] - logz if normalized else logk[o]
            if s is not None and not math.isnan(c_seq[t]):
                d = logk[o] - math.log(c_seq[t])
                row = row - d * d / (2 * s**2) - torch.log(s * math.sqrt(2 * math.pi))
            lj = lj + row[g[:, t]]
            if t > 0:
                lj = lj + trans[t - 1][g[:, t - 1], g[:, t]]
        total = total + torch.logsumexp(lj, 0)
    return total


def beta_prior(options: dict, M: int):
    """``(alpha, beta)`` ``[M]`` of the P* prior: ``init_reliability`` as ``prior_strength``
    pseudo-steps on a uniform prior."""
    c = options.get("prior_strength")
    c = 10.0 if c is None else float(c)  # None: the default 10 (Eq. 6 keeps it with labels)
    p0 = torch.as_tensor(options.get("init_reliability", 0.9), dtype=D).expand(M)
    return 1.0 + c * p0, 1.0 + c * (1.0 - p0)


def penalized(ll, theta, p, prior, l2=L2):
    out = ll - l2 / 2 * (theta @ theta)
    if prior is not None and p is not None:
        a, b = prior
        out = out + (a - 1) @ torch.log(p) + (b - 1) @ torch.log1p(-p)
    return out


def gradients(fn, *args):
    """Autograd gradients of ``fn(*args)`` w.r.t. every tensor argument (None: skipped)."""
    leaves = [None if a is None else torch.as_tensor(a, dtype=D).detach().clone()
              .requires_grad_(True) for a in args]
    live = [x for x in leaves if x is not None]
    grads = iter(torch.autograd.grad(fn(*leaves), live))
    return [None if x is None else next(grads) for x in leaves]


def sup(x: torch.Tensor) -> float:
    return float(x.abs().max())


# ---------------------------------------------------------------- stationarity
#: Options and EM iterations (each case is converged well before: the trace is flat).
CASES = {
    "finite": dict(options={}, iterations=70),
    "finite-raw-kernel-fixed-scale": dict(options=dict(normalized=False, learn_scale=False),
                                          iterations=60),
    "finite-no-scores": dict(options=dict(confidence_scale=None), iterations=100),
    "infinite-fixed-scale": dict(options=dict(horizon="mdp", learn_scale=False),
                                 iterations=80),
}


@pytest.mark.parametrize("case", list(CASES))
def test_em_converges_to_a_stationary_point_of_the_marginal_likelihood(mdp, data, case):
    opts, iters = CASES[case]["options"], CASES[case]["iterations"]
    normalized = opts.get("normalized", True)
    learner = RobustMLIRL(mdp, em_iterations=iters, tol=1e-9, max_iter=200, **opts)
    res = learner.session(data)
    pm = learner.planning_mdp()
    assert pm.horizon == (None if case.startswith("infinite") else 3)
    prior = beta_prior(opts, 3)
    s0 = opts.get("confidence_scale", 0.5)
    s1 = res.diagnostics["confidence_scale"]
    learns_s = s0 is not None and opts.get("learn_scale", True)
    assert (s1 is None) == (s0 is None) and (learns_s or s1 == s0)

    def f(theta, p, s=None):
        return penalized(pyro_log_likelihood(pm, data, theta, p, normalized=normalized,
                                             scale=s), theta, p, prior)

    def f_brute(theta, p, s=None):
        return penalized(brute_log_likelihood(pm, data, theta, p, normalized=normalized,
                                              scale=s), theta, p, prior)

    theta0 = torch.zeros(mdp.num_reward_features, dtype=D)
    p0 = torch.full((3,), 0.9, dtype=D)  # init_reliability
    theta1, p1 = res.theta, res.reliability
    # Pyro's likelihood is the enumerated one, values and gradients
    for th, p, s in ((theta0, p0, s0), (theta1, p1, s1)):
        assert abs(float(f(th, p, s)) - float(f_brute(th, p, s))) < 1e-10
    g0t, g0p = gradients(lambda th, p: f(th, p, s0), theta0, p0)
    b0t, b0p = gradients(lambda th, p: f_brute(th, p, s0), theta0, p0)
    torch.testing.assert_close(g0t, b0t, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(g0p, b0p, rtol=1e-9, atol=1e-10)
    # converged: the last E-steps see the same likelihood
    trace = res.diagnostics["em_log_likelihood"]
    assert len(trace) == iters
    assert abs(trace[-1] - trace[-2]) < 1e-8 * abs(trace[-1])
    # stationary in theta, and in every reliability strictly inside the box
    g1t, g1p = gradients(lambda th, p: f(th, p, s1), theta1, p1)
    assert sup(g1t) < 1e-5 * sup(g0t), (g1t, g0t)
    interior = (p1 > 10 * CLIP) & (p1 < 1 - 10 * CLIP)
    assert bool(interior.any()), p1
    assert sup(g1p[interior]) < 1e-5 * sup(g0p), (g1p, g0p)
    # KKT at the bounds: the gradient points out of the box
    upper, lower = p1 >= 1 - 10 * CLIP, p1 <= 10 * CLIP
    assert torch.all(g1p[upper] > -1e-6) and torch.all(g1p[lower] < 1e-6), (p1, g1p)
    # and in the learned scale of the evidence (interior: above min_scale)
    if learns_s:
        assert s1 > 1.5 * RobustMLIRL._options["min_scale"], s1
        (gs0,) = gradients(lambda s: f_brute(theta0, p0, s), s0)
        (gs1,) = gradients(lambda s: f_brute(theta1, p1, s), s1)
        assert abs(float(gs1)) < 1e-5 * abs(float(gs0)), (gs1, gs0)
    # and f went up (a lot) from the start
    assert float(f(theta1, p1, s1)) > float(f(theta0, p0, s0)) + 1.0


def test_oracle_converges_to_a_stationary_point_in_theta_and_scale(mdp, data):
    learner = OracleMLIRL(mdp, reliability=TRUTH.tolist(), em_iterations=60, tol=1e-9,
                          max_iter=200)
    res = learner.session(data)
    pm = learner.planning_mdp()
    assert torch.equal(res.reliability, TRUTH)
    assert torch.equal(learner.state.reliability, TRUTH)
    s1 = res.diagnostics["confidence_scale"]

    def f(theta, s):
        return penalized(brute_log_likelihood(pm, data, theta, TRUTH, scale=s), theta, None,
                         None)

    theta0 = torch.zeros(mdp.num_reward_features, dtype=D)
    g0t, g0s = gradients(f, theta0, 0.5)
    g1t, g1s = gradients(f, res.theta, s1)
    assert sup(g1t) < 1e-5 * sup(g0t), (g1t, g0t)
    assert abs(float(g1s)) < 1e-5 * abs(float(g0s)), (g1s, g0s)
    # the trace is the oracle model's log-likelihood (with the scores as evidence)
    ll0 = pyro_log_likelihood(pm, data, theta0, TRUTH, scale=0.5)
    assert res.diagnostics["em_log_likelihood"][0] == pytest.approx(float(ll0) / N,
                                                                    rel=1e-11)


# ---------------------------------------------------------------- monotonicity
@pytest.mark.parametrize("options", [{}, {"prior_strength": 0.0, "learn_scale": False,
                                          "init_reliability": 0.8}])
def test_em_climbs_the_penalized_likelihood_monotonically(mdp, data, options):
    """theta_k, P*_k, s_k after k iterations (learners run with em_iterations = k, which
    replay the same sequence): f is non-decreasing, and the trace's k-th entry is the
    program's mean log-likelihood at (theta_k, P*_k, s_k)."""
    K = 8
    full = RobustMLIRL(mdp, em_iterations=K, **options)
    trace = full.session(data).diagnostics["em_log_likelihood"]
    pm = full.planning_mdp()
    p_init = float(options.get("init_reliability", 0.9))
    params = [(torch.zeros(2, dtype=D), torch.full((3,), p_init, dtype=D), 0.5)]
    for k in range(1, K + 1):
        res = RobustMLIRL(mdp, em_iterations=k, **options).session(data)
        assert res.diagnostics["em_log_likelihood"] == trace[:k]
        params.append((res.theta, res.reliability, res.diagnostics["confidence_scale"]))
    assert torch.equal(params[-1][0], full.theta)
    prior = beta_prior(options, 3)
    values = []
    for k, (th, p, s) in enumerate(params):
        ll = pyro_log_likelihood(pm, data, th, p, scale=s)
        if k < K:
            assert trace[k] == pytest.approx(float(ll) / N, rel=1e-11, abs=1e-11)
        values.append(float(penalized(ll, th, p, prior)))
    for k in range(K):
        assert values[k + 1] >= values[k] - 1e-9 * abs(values[k]), (k, values)
    assert values[-1] > values[0] + 1.0


# ---------------------------------------------------------------- save / load
def _equal_states(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("method,options,mid", [
    ("rimeo-ml", {"em_iterations": 2}, 0),
    ("rimeo-ml", {"em_iterations": 2}, 2),
    ("rimeo-ml", {"obs_step": "maxent", "step_exponent": 0.7, "em_iterations": 2}, 1),
    ("rimeo-ml-oracle", {"reliability": TRUTH.tolist(), "em_iterations": 2}, 1),
])
def test_save_load_mid_stream_is_exact(tmp_path, mdp, stream, method, options, mid):
    full = make_learner(method, mdp, seed=4, **options)
    want = [full.session(s) for s in stream]
    part = make_learner(method, mdp, seed=4, **options)
    for s in stream[:mid]:
        part.session(s)
    path = tmp_path / "ml.npz"
    part.save(path)
    resumed = IncrementalLearner.load(path, mdp)
    assert type(resumed) is METHODS[method]
    assert resumed.options == part.options
    assert _equal_states(resumed.state.to_arrays(), part.state.to_arrays())
    for s, w in zip(stream[mid:], want[mid:]):
        got = resumed.session(s)
        assert torch.equal(got.theta, w.theta)
        assert torch.equal(got.policy, w.policy)
        assert torch.equal(got.reliability, w.reliability)
        assert got.log_likelihood == w.log_likelihood
        assert got.diagnostics["em_log_likelihood"] == w.diagnostics["em_log_likelihood"]
        assert got.diagnostics["confidence_scale"] == w.diagnostics["confidence_scale"]
    assert _equal_states(resumed.state.to_arrays(), full.state.to_arrays())
    full.check_state(resumed.state)


# ---------------------------------------------------------------- options
@pytest.mark.parametrize("name,value", [
    ("em_iterations", 0), ("em_iterations", 1.5), ("em_iterations", True),
    ("em_iterations", 10_001), ("em_iterations", "3"),
    ("step_exponent", 0.4), ("step_exponent", 1.01), ("step_exponent", float("nan")),
    ("step_exponent", "1"), ("step_exponent", True),
    ("obs_step", "exact"), ("obs_step", None), ("obs_step", 1),
    ("prior_strength", -1.0), ("prior_strength", float("inf")), ("prior_strength", "10"),
    ("prior_strength", True),
    ("learn_scale", 1), ("learn_scale", "yes"), ("min_scale", 0.0), ("min_scale", -0.1),
    ("l2", -0.1), ("tol", 0.0), ("max_iter", 0),
    ("obs_options", {"no_such": 1}), ("obs_options", 3),
    ("init_reliability", 1.0), ("horizon", 0), ("confidence_scale", 0.0),
])
def test_bad_option_values_raise(mdp, name, value):
    with pytest.raises(LearnerOptionError) as err:
        RobustMLIRL(mdp, **{name: value})
    assert not isinstance(err.value, UnknownOptionError)
    assert err.value.field is None or err.value.field.startswith(name)


@pytest.mark.parametrize("name", ["sampler", "num_samples", "nuts_concentration", "irl_l2",
                                  "irl_tol", "irl_max_iter", "obs_objective", "constraints",
                                  "prior"])
def test_options_of_the_other_robust_learners_are_unknown(mdp, name):
    value = {"sampler": "exact", "num_samples": 10, "nuts_concentration": 5.0,
             "irl_l2": 0.1, "irl_tol": 1e-6, "irl_max_iter": 10,
             "obs_objective": "augmented-lagrangian", "constraints": "session",
             "prior": (2.0, 1.0)}[name]
    with pytest.raises(UnknownOptionError):
        RobustMLIRL(mdp, **{name: value})
    with pytest.raises(UnknownOptionError):
        OracleMLIRL(mdp, reliability=TRUTH.tolist(), **{name: value})


def test_good_option_values_are_normalized(mdp):
    ln = RobustMLIRL(mdp, em_iterations=5, step_exponent=0.5, prior_strength=3,
                     obs_step="maxent", l2=0, min_scale=1, obs_options={"max_iter": 10})
    assert ln.options["em_iterations"] == 5 and ln.options["step_exponent"] == 0.5
    assert ln.options["prior_strength"] == 3.0 and ln.options["l2"] == 0.0
    assert ln.options["min_scale"] == 1.0
    assert METHODS["rimeo-ml"] is RobustMLIRL and METHODS["rimeo-ml-oracle"] is OracleMLIRL


def test_oracle_needs_the_true_model_and_has_no_observation_step(mdp, data):
    with pytest.raises(LearnerOptionError, match="true observation model"):
        OracleMLIRL(mdp)
    with pytest.raises(LearnerOptionError, match="true observation model"):
        make_learner("rimeo-ml-oracle", mdp, em_iterations=2)
    with pytest.raises(LearnerOptionError):
        OracleMLIRL(mdp, reliability=[0.5, 0.5])
    for name, value in (("obs_step", "maxent"), ("prior_strength", 1.0),
                        ("obs_options", {"max_iter": 3})):
        with pytest.raises(UnknownOptionError):
            OracleMLIRL(mdp, reliability=TRUTH.tolist(), **{name: value})
    # plain trajectories are accepted (no scores needed); a confusion matrix gives the
    # same theta as the reliability it comes from (without the score evidence)
    a = OracleMLIRL(mdp, reliability=TRUTH.tolist(), confidence_scale=None, em_iterations=3)
    matrix = FeatureNoise(mdp.obs_features, TRUTH).log_matrix(mdp).exp()
    b = OracleMLIRL(mdp, obs_model=KnownObservation(matrix), confidence_scale=None,
                    em_iterations=3)
    plain = [Trajectory(t.states, t.actions) for t in data]
    ra, rb = a.session(plain), b.session(data)
    torch.testing.assert_close(ra.theta, rb.theta, rtol=0, atol=1e-8)
    assert torch.equal(ra.reliability, TRUTH) and rb.reliability is None


# ---------------------------------------------------------------- variants
def test_maxent_observation_step_keeps_the_constraint_table(mdp, stream):
    ln = RobustMLIRL(mdp, obs_step="maxent", em_iterations=3)
    ref = RobustMLIRL(mdp, em_iterations=3)
    scored = 0
    for s in stream[:2]:
        res, res_ref = ln.session(s), ref.session(s)
        scored += sum(int(t.scored.sum()) for t in s)
        keys, counts = ln.state.constraint.keys, ln.state.constraint.counts
        assert keys.numel() > 0 and bool((keys[1:] > keys[:-1]).all())
        assert int(keys.max()) < mdp.num_pairs ** 2
        # every scored step counted once (not once per EM iteration)
        assert float(counts.sum()) == scored
        assert torch.all(ln.state.constraint.conf_sums > 0)
        assert torch.all((res.reliability > 0) & (res.reliability < 1))
        assert torch.isfinite(res.theta).all() and np.isfinite(res.log_likelihood)
    assert not torch.allclose(res.reliability, res_ref.reliability, atol=1e-6)
    # the likelihood step leaves the (unused) table empty
    assert ref.state.constraint.keys.numel() == 0
    ln.check_state(ln.state)


@pytest.mark.parametrize("kappa", [1.0, 0.6])
def test_second_session_blends_with_weight_rho(mdp, stream, kappa):
    """One EM iteration per session: the stored statistics after session 2 are
    ``(1 - rho) s_1 + rho s_2``, ``rho = (N_2 / (N_1 + N_2))^kappa``, with ``s_2`` the
    E-step under session 1's (theta, P*, s)."""
    ln = RobustMLIRL(mdp, em_iterations=1, step_exponent=kappa)
    ln.session(stream[0])
    before = ln.state
    res = ln.session(stream[1])
    pm = ln.planning_mdp()
    hmm = ln.pair_hmm(soft_policy(pm, before.theta), before.reliability, before)
    batch = ln.validate(stream[1])
    s2 = e_step(hmm, batch, pair_obs_features(mdp), 3, confidences=True)
    n1, n2 = len(stream[0]), len(stream[1])
    rho = (n2 / (n1 + n2)) ** kappa
    for name in ("counts", "agree", "disagree", "conf_quadratic", "conf_linear",
                 "conf_square", "conf_steps"):
        want = (1 - rho) * getattr(before.em, name) + rho * getattr(s2, name)
        torch.testing.assert_close(getattr(ln.state.em, name), want, rtol=0, atol=1e-13,
                                   msg=name)
    # a valid state: counts per trajectory sum to the (weighted) mean length
    mean1 = sum(len(t) for t in stream[0]) / n1
    mean2 = sum(len(t) for t in stream[1]) / n2
    assert float(ln.state.em.counts.sum()) == pytest.approx((1 - rho) * mean1 + rho * mean2,
                                                           rel=1e-12)
    assert ln.state.num_trajectories == n1 + n2
    assert torch.all((res.reliability >= CLIP) & (res.reliability <= 1 - CLIP))
    ln.check_state(ln.state)


def test_step_exponent_below_one_gives_a_different_valid_result(mdp, stream):
    a, b = RobustMLIRL(mdp, step_exponent=1.0), RobustMLIRL(mdp, step_exponent=0.6)
    for s in stream:
        ra, rb = a.session(s), b.session(s)
    first_a = RobustMLIRL(mdp, step_exponent=1.0).session(stream[0])
    first_b = RobustMLIRL(mdp, step_exponent=0.6).session(stream[0])
    assert torch.equal(first_a.theta, first_b.theta)  # rho = 1 on the first session
    assert sup(ra.theta - rb.theta) > 1e-6
    assert sup(ra.reliability - rb.reliability) > 1e-6
    for r in (ra, rb):
        assert torch.isfinite(r.theta).all() and np.isfinite(r.log_likelihood)
        assert torch.all((r.reliability >= CLIP) & (r.reliability <= 1 - CLIP))
        torch.testing.assert_close(r.policy.sum(-1), torch.ones(mdp.num_states, dtype=D))
    b.check_state(b.state)


def test_infinite_horizon_pools_counts(mdp, stream):
    ln = RobustMLIRL(mdp, horizon="mdp")
    assert ln.state.em.counts.shape == (1, mdp.num_states, mdp.num_actions)
    for s in stream:
        res = ln.session(s)
    assert ln.planning_mdp() is mdp
    assert ln.state.em.counts.shape == (1, mdp.num_states, mdp.num_actions)
    total = sum(len(t) for s in stream for t in s) / sum(len(s) for s in stream)
    assert float(ln.state.em.counts.sum()) == pytest.approx(total, rel=1e-12)
    assert res.policy.shape == (mdp.num_states, mdp.num_actions)
    assert torch.isfinite(res.theta).all() and np.isfinite(res.log_likelihood)
    ln.check_state(ln.state)


# ---------------------------------------------------------------- M-step optimality
def m_step_residuals(ln) -> tuple[float, float]:
    """After a session, the stored (theta, P*) are the M-steps of the stored statistics
    (with a fixed scale: the P* step uses the scale before its own update):
    ``(KKT residual of P*, sup-norm gradient of the theta M-step objective)``, the first
    relative to the P* objective's gradient at p = 1/2 (its scale)."""
    st, opts = ln.state.to_arrays(), ln.options
    pm = ln.planning_mdp()
    stats = ln.state.em
    psi = pair_obs_features(ln.mdp)
    n = float(st["num_trajectories"])
    kw = dict(num_trajectories=n, normalized=opts["normalized"],
              confidence_scale=opts["confidence_scale"], prior=beta_prior(opts, 3))

    def grad_p(p):
        (g,) = gradients(lambda q: expected_reliability_log_likelihood(
            stats, psi, ln.mdp.valid_pairs, q, **kw), p)
        return g

    p = st["reliability"]
    g = grad_p(p)
    upper, lower = p >= 1 - 10 * CLIP, p <= 10 * CLIP
    viol = torch.where(upper, (-g).clamp_min(0), torch.where(lower, g.clamp_min(0), g.abs()))
    scale = sup(grad_p(torch.full_like(p, 0.5)))
    (gt,) = gradients(lambda th: mlirl_log_likelihood(pm, th, stats.counts)
                      - 0.5 * opts["l2"] / n * (th @ th), st["theta"])
    return float(viol.max()) / scale, sup(gt)


@pytest.mark.parametrize("options", [
    {"learn_scale": False}, {"learn_scale": False, "step_exponent": 0.6, "em_iterations": 3},
    {"normalized": False, "prior_strength": 0.0, "learn_scale": False},
    {"confidence_scale": None, "em_iterations": 2}])
def test_every_session_ends_with_exact_m_steps(mdp, stream, options):
    """Over a stream, after each session: P* satisfies the KKT conditions of the P*
    objective (expected_reliability_log_likelihood) on the stored statistics and
    trajectory count, and theta is stationary for MLIRL on the stored counts (ridge
    l2 / n)."""
    ln = RobustMLIRL(mdp, **options)
    for s in stream:
        ln.session(s)
        kkt, theta_grad = m_step_residuals(ln)
        assert kkt < 1e-5, (kkt, ln.state.reliability)
        assert theta_grad < 1e-6


# ---------------------------------------------------------------- clean data
@pytest.mark.parametrize("scores", ["one", "missing"])
def test_clean_data_recovers_mlirl(mdp, simulated, scores):
    """Noise-free observations (the ground truth itself; the 6 pairs are told apart by
    their codes): P* goes to 1 - clip and theta is MLIRL's on the same data with the same
    total ridge (MLIRL's l2 is per trajectory: l2 / N)."""
    truth = simulated[1]
    clean = [NoisyTrajectory(t.states, t.actions,
                             torch.ones(len(t), dtype=D) if scores == "one" else None)
             for t in truth]
    ml = RobustMLIRL(mdp, em_iterations=8, init_reliability=0.99, prior_strength=0.0, l2=L2)
    res = ml.session(clean)
    ref = MLIRL(mdp, l2=L2 / N).session(truth)
    assert torch.all(res.reliability > 1 - 2 * CLIP), res.reliability
    atol = 1e-6 if scores == "one" else 1e-3
    torch.testing.assert_close(res.theta, ref.theta, rtol=0, atol=atol)
    assert sup(ref.theta) > 0.1  # a non-trivial theta


# ---------------------------------------------------------------- the bound 1 - CLIP
# (regression: a warm start at the bound used to have no gradient in the logit)


def test_m_step_ascends_from_init_reliability_at_the_bound(mdp, data):
    """init_reliability=0.9999 (= 1 - CLIP, accepted by the option check), one EM
    iteration: the scores make the P* objective much larger below the bound (its gradient
    there points into the box), so the M-step must move it off the bound."""
    ln = RobustMLIRL(mdp, init_reliability=0.9999, prior_strength=0.0, learn_scale=False,
                     em_iterations=1)
    ln.session(data)
    st = ln.state.to_arrays()
    stats = ln.state.em
    psi = pair_obs_features(mdp)

    def q(p):
        return expected_reliability_log_likelihood(
            stats, psi, mdp.valid_pairs, p, num_trajectories=N, normalized=True,
            confidence_scale=0.5, prior=None)

    start = torch.full((3,), 0.9999, dtype=D)
    (g,) = gradients(q, start)
    assert torch.all(g < -100.0), g  # far from optimal at the start
    gain = float(q(st["reliability"])) - float(q(start))
    assert gain > 1.0, (gain, st["reliability"])


def test_maxent_obs_step_runs_one_forward_backward_per_em_iteration(monkeypatch):
    """With ``obs_step="maxent"`` the E-step's forward-backward also gives g-hat: one
    posterior pass per EM iteration, plus the session likelihood's forward filter."""
    import rimeo_ppl.inference.posterior as posterior_module

    calls = []
    real = posterior_module.posterior_from_hmm
    monkeypatch.setattr(posterior_module, "posterior_from_hmm",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    import rimeo_ppl.domains.onion_sorting as onion

    noisy, _ = onion.simulate(2, 3, noise=0.2, seed=0)
    learner = make_learner("rimeo-ml", onion.mdp(), obs_step="maxent", em_iterations=2,
                           seed=0)
    learner.session(noisy)
    assert len(calls) == 2
