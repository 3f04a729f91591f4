"""Section 6 baselines (MLIRL, AIRL, I2RL, the robust oracle): learning from noise-free data,
MLIRL's gradient, AIRL's discriminator steps, exact resume, the oracle's use of the model."""

import numpy as np
import pytest
import torch

import rimeo_ppl.domains.onion_sorting as onion
from rimeo_ppl import Trajectory
from rimeo_ppl.domains.common import sample_observations
from rimeo_ppl.irl import empirical_feature_expectations, mlirl_log_likelihood
from rimeo_ppl.learners import (
    AIRL,
    I2RL,
    METHODS,
    MLIRL,
    IncrementalLearner,
    RobustI2RL,
    make_learner,
)
from rimeo_ppl.learners.baselines import airl_discriminator_loss
from rimeo_ppl.mdp import MDPValidationError, TabularMDP
from rimeo_ppl.metrics import learned_behavior_accuracy
from rimeo_ppl.models.observation import FeatureNoise, KnownObservation
from rimeo_ppl.planning import occupancy, soft_policy

D = torch.float64
BASELINES = ("mlirl", "airl", "i2rl", "robust-oracle")


@pytest.fixture(scope="module")
def mdp():
    return onion.mdp()


@pytest.fixture(scope="module")
def noisy_stream():
    g = torch.Generator().manual_seed(3)
    return [onion.simulate(2, 3, 0.3, g)[0] for _ in range(4)]


def _make(method, mdp, noise=0.3, **kw):
    if method == "robust-oracle":
        kw.setdefault("reliability", onion.true_reliability(noise))
    return make_learner(method, mdp, **kw)


def test_registry():
    assert {m: METHODS[m] for m in BASELINES} == {
        "mlirl": MLIRL, "airl": AIRL, "i2rl": I2RL, "robust-oracle": RobustI2RL}


@pytest.mark.parametrize("method", BASELINES)
def test_noise_free_learning_recovers_expert(mdp, method):
    """Perfect perception (noise 0): 10 sessions of 4 trajectories of length 3 (the data
    of test_robust's noise-free test) must give the expert's behaviour."""
    g = torch.Generator().manual_seed(0)
    sessions = [onion.simulate(4, 3, 0.0, g)[0] for _ in range(10)]
    learner = _make(method, mdp, noise=0.0)
    for s in sessions:
        res = learner.session(s)
    assert learned_behavior_accuracy(res.policy, onion.expert_policy(), mdp) >= 0.95


@pytest.mark.parametrize("method", BASELINES)
def test_session_result_shapes_and_plain_input(mdp, noisy_stream, method):
    learner = _make(method, mdp, seed=1)
    for i, data in enumerate(noisy_stream):
        res = learner.session(data)
        if i == 0:
            shapes = {k: tuple(v.shape) for k, v in learner.state.to_arrays().items()}
        else:  # fixed-size state after the first session
            assert {k: tuple(v.shape) for k, v in learner.state.to_arrays().items()} == shapes
    S, A, K = mdp.num_states, mdp.num_actions, mdp.num_reward_features
    assert res.theta.shape == (K,) and res.policy.shape == (S, A)
    assert torch.allclose(res.policy.sum(-1), torch.ones(S, dtype=D))
    assert (res.policy[~mdp.allowed] == 0).all()
    assert np.isfinite(res.log_likelihood) and res.log_likelihood < 0
    assert int(learner.state.num_trajectories) == 2 * len(noisy_stream)
    if method == "robust-oracle":
        assert torch.equal(res.reliability, onion.true_reliability(0.3))
    else:
        assert res.reliability is None
    # confidences are not needed: plain ground-truth trajectories are accepted too
    plain = [Trajectory(t.states, t.actions) for t in noisy_stream[0]]
    assert learner.session(plain).session == len(noisy_stream) + 1


@pytest.mark.parametrize("method", BASELINES)
def test_save_resume_is_exact(tmp_path, mdp, noisy_stream, method):
    full = _make(method, mdp, seed=7)
    ref = [full.session(s) for s in noisy_stream]
    part = _make(method, mdp, seed=7)
    for s in noisy_stream[:2]:
        part.session(s)
    path = tmp_path / "state.npz"
    part.save(path)
    resumed = IncrementalLearner.load(path, mdp)
    assert type(resumed) is METHODS[method]
    got, want = resumed.state.to_arrays(), part.state.to_arrays()
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    for s, want in zip(noisy_stream[2:], ref[2:]):
        got = resumed.session(s)
        assert torch.equal(got.theta, want.theta)
        assert torch.equal(got.policy, want.policy)
        assert (got.reliability is None) == (want.reliability is None)
        if got.reliability is not None:
            assert torch.equal(got.reliability, want.reliability)
        assert got.log_likelihood == want.log_likelihood


def test_i2rl_matches_empirical_feature_expectations(mdp, noisy_stream):
    """I2RL's Eq. 10 statistic is the empirical mean over all observed trajectories, and
    its theta solves MaxEnt IRL for it."""
    learner = I2RL(mdp)
    for s in noisy_stream:
        res = learner.session(s)
    every = [t for s in noisy_stream for t in s]
    want = empirical_feature_expectations(learner.planning_mdp(), every)
    assert torch.allclose(learner.state.feature_expectations, want, atol=1e-12)
    assert res.diagnostics["irl_converged"]


@pytest.mark.parametrize("horizon", [None, "mdp"])
def test_mlirl_objective_and_gradient(mdp, noisy_stream, horizon):
    """The objective is the observed actions' log-likelihood (brute force); its autograd
    gradient (through the finite recursion, or the implicit step of the infinite-horizon
    fixed point) equals central finite differences; the session's theta is stationary."""
    learner = MLIRL(mdp, horizon=horizon)
    for s in noisy_stream[:2]:
        res = learner.session(s)
    pm = learner.planning_mdp()
    counts = learner.state.counts
    H = 3 if horizon is None else 1
    assert counts.shape == (H, mdp.num_states, mdp.num_actions)
    assert float(counts.sum()) == 2 * 2 * 3
    theta = torch.randn(mdp.num_reward_features, dtype=D,
                        generator=torch.Generator().manual_seed(5))
    log_pi = soft_policy(pm, theta).log()
    if horizon == "mdp":
        log_pi = log_pi.expand(3, *log_pi.shape)
    brute = sum(float(log_pi[t, s, a]) for data in noisy_stream[:2] for traj in data
                for t, (s, a) in enumerate(zip(traj.states.tolist(), traj.actions.tolist())))
    assert float(mlirl_log_likelihood(pm, theta, counts)) == pytest.approx(brute, rel=1e-12)
    th = theta.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(learner.objective(th), th)
    # the infinite-horizon fixed point is solved to ~1e-12 relative (|V| ~ 100): a larger
    # step keeps that solver noise out of the differences
    h, tol = (1e-6, 1e-8) if horizon is None else (1e-4, 1e-5)
    fd = torch.empty_like(theta)
    for k in range(theta.shape[0]):
        e = torch.zeros_like(theta)
        e[k] = h
        fd[k] = (learner.objective(theta + e) - learner.objective(theta - e)) / (2 * h)
    assert torch.allclose(grad, fd, rtol=tol, atol=tol), (grad - fd).abs().max()
    assert res.diagnostics["converged"]
    t2 = res.theta.clone().requires_grad_(True)
    (g2,) = torch.autograd.grad(learner.objective(t2), t2)
    assert float(g2.abs().max()) < 1e-5


@pytest.mark.parametrize("disc_steps", [1, 4])
def test_airl_discriminator_loss_decreases(mdp, noisy_stream, disc_steps):
    learner = AIRL(mdp, disc_steps=disc_steps)
    for s in noisy_stream[:3]:
        res = learner.session(s)
        loss = res.diagnostics["disc_loss"]  # [rounds, (start, end)]
        assert loss.shape == (learner.options["rounds"], 2)
        assert (loss[:, 1] < loss[:, 0]).all()
        assert torch.isfinite(loss).all()


def test_airl_loss_against_brute_force(mdp, noisy_stream):
    """The exact-expectation loss equals an explicit sum over the observed transitions and
    over the generator's (t, s, a, s'); the generator weights are its occupancy."""
    learner = AIRL(mdp)
    learner.session(noisy_stream[0])
    pm = learner.planning_mdp()
    gen = torch.Generator().manual_seed(2)
    theta = torch.randn(mdp.num_reward_features, dtype=D, generator=gen)
    h = torch.randn(mdp.num_states, dtype=D, generator=gen)
    data = noisy_stream[1]
    E = learner.expert_weights(learner.validate(data))
    T = pm.dense_transitions()
    pol = soft_policy(pm, theta)
    time_w = E.sum((1, 2, 3))
    assert torch.allclose(time_w, torch.full((3,), 1 / 3, dtype=D))
    W = learner.generator_weights(pm, pol, time_w)
    assert float(W.sum()) == pytest.approx(1.0, abs=1e-12)
    # W's (s, a) marginal, undone of the time weights and discounted, is the occupancy
    marg = W.sum(-1) * 3  # d_t(s) pi_t(a | s)
    rho = sum(pm.discount ** t * marg[t] for t in range(3))
    assert torch.allclose(rho, occupancy(pm, pol), atol=1e-12)
    got = airl_discriminator_loss(pm, theta, h, pol.log(), E, W)
    r = pm.rewards(theta)
    n = sum(len(tr) for tr in data)

    def log_d(t, s, a, sn):  # log D and log(1 - D) of one transition
        f = r[s, a] + pm.discount * h[sn] - h[s]
        z = torch.logaddexp(f, pol[t, s, a].log())
        return f - z, pol[t, s, a].log() - z

    want = 0.0
    for tr in data:
        st, ac = tr.states.tolist(), tr.actions.tolist()
        for t in range(len(st)):
            if t + 1 < len(st):
                want -= float(log_d(t, st[t], ac[t], st[t + 1])[0]) / n
            else:  # no observed successor: s' ~ T(. | s, a)
                for sn in T[st[t], ac[t]].nonzero().flatten().tolist():
                    want -= float(T[st[t], ac[t], sn] * log_d(t, st[t], ac[t], sn)[0]) / n
    for t in range(3):
        for s, a in mdp.valid_pairs.tolist():
            for sn in T[s, a].nonzero().flatten().tolist():
                want -= float(W[t, s, a, sn] * log_d(t, s, a, sn)[1])
    assert float(got) == pytest.approx(want, rel=1e-10)


def test_oracle_options(mdp, noisy_stream):
    with pytest.raises(MDPValidationError, match="true observation model"):
        RobustI2RL(mdp)
    with pytest.raises(MDPValidationError, match="reliability"):
        RobustI2RL(mdp, reliability=[0.5] * 3)
    # obs_model: the model's matrix is used as a KnownObservation; same result as the
    # equivalent reliability vector
    p = onion.true_reliability(0.3).clamp(RobustI2RL.CLIP, 1 - RobustI2RL.CLIP)
    # confidence_scale=None: a confusion matrix has no Eq. 6 kernel to read the confidences
    # against, so only the paper-literal posterior is the same for all three
    a = RobustI2RL(mdp, reliability=p, confidence_scale=None)
    b = RobustI2RL(mdp, obs_model=FeatureNoise(mdp.obs_features, p), confidence_scale=None)
    c = RobustI2RL(mdp, obs_model=KnownObservation(FeatureNoise(mdp.obs_features, p)
                                                   .log_matrix(mdp).exp()), confidence_scale=None)
    for s in noisy_stream[:2]:
        ra, rb, rc = a.session(s), b.session(s), c.session(s)
    assert torch.allclose(ra.theta, rb.theta, atol=1e-8)
    assert torch.allclose(ra.theta, rc.theta, atol=1e-8)
    assert torch.equal(rb.reliability, p) and rc.reliability is None


# ------------------------------------------------------------ the oracle uses the model
def _chain_mdp():
    """2 states x 2 actions: action 0 stays, action 1 switches state; one-hot (s, a)
    reward features; observation features: the state bit and the action bit."""
    T = torch.zeros(2, 2, 2, dtype=D)
    for s in range(2):
        T[s, 0, s] = 1.0
        T[s, 1, 1 - s] = 1.0
    phi = torch.eye(4, dtype=D).reshape(2, 2, 4)
    psi = torch.tensor([[[0, 0], [0, 1]], [[1, 0], [1, 1]]], dtype=D)
    return TabularMDP(T, phi, torch.full((2,), 0.5, dtype=D), 0.9, obs_features=psi)


def test_oracle_beats_noise_blind_i2rl():
    """Under noise (the action bit flipped with probability 0.3; the state is seen
    exactly, so the next state reveals the true action) the oracle's posterior feature
    expectations are much closer to the ground truth's than I2RL's empirical ones, on
    every seed.  A small MDP, not onion sorting: on onion-sim with noise 0.3 neither LBA
    nor this error separates the two reliably (I2RL is already near the expert there)."""
    m = _chain_mdp()
    expert = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=D)
    rel = torch.tensor([1.0, 0.7], dtype=D)
    err_i2rl, err_oracle = [], []
    for seed in range(3):
        g = torch.Generator().manual_seed(seed)
        truth, noisy = [], []
        for _ in range(6):
            tr = m.rollout(expert, 4, 4, seed=g)
            truth += tr
            noisy.append(sample_observations(m, tr, rel, seed=g))
        i2rl, oracle = I2RL(m), RobustI2RL(m, reliability=rel)
        for s in noisy:
            i2rl.session(s)
            ro = oracle.session(s)
        mu = empirical_feature_expectations(i2rl.planning_mdp(), truth)
        err_i2rl.append(float((i2rl.state.feature_expectations - mu).abs().sum()))
        err_oracle.append(float((oracle.state.feature_expectations - mu).abs().sum()))
        assert err_oracle[-1] < err_i2rl[-1], seed
        assert learned_behavior_accuracy(ro.policy, expert, m) == 1.0
    # (about 0.22 vs 2.0; a nearly noise-free model, reliability (1, 0.999), gets 0.95:
    # the dynamics alone fix part of the noise, the known noise level does the rest)
    assert np.mean(err_oracle) < 0.25 * np.mean(err_i2rl)
