"""Learners: the session pipeline (Eqs. 7-10, 5), state handling, save/load/resume."""

import warnings

import numpy as np
import pytest
import torch

import rimeo_ppl.domains.onion_sorting as onion
from rimeo_ppl import (
    DataValidationError,
    MDPValidationError,
    NoisyTrajectory,
    RimeoWarning,
    Trajectory,
)
from rimeo_ppl.inference.posterior import ground_truth_posterior
from rimeo_ppl.learners import (
    METHODS,
    RIFOM,
    RIMEO,
    BayesianRIMEO,
    IncrementalLearner,
    LearnerStateError,
    make_learner,
)
from rimeo_ppl.metrics import learned_behavior_accuracy
from rimeo_ppl.models.observation import FeatureNoise

D = torch.float64


@pytest.fixture(scope="module")
def mdp():
    return onion.mdp()


@pytest.fixture(scope="module")
def stream():
    g = torch.Generator().manual_seed(3)
    return [onion.simulate(2, 3, 0.3, g)[0] for _ in range(5)]


def _same_state(a, b) -> bool:
    """Two states (or their named arrays) hold the same arrays."""
    a, b = (x if isinstance(x, dict) else x.to_arrays() for x in (a, b))
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


ROBUST = ("rimeo", "rifom", "rimeo-bayes")


def test_robust_methods_registered():
    assert set(ROBUST) <= set(METHODS)


@pytest.mark.parametrize("method", ROBUST)
def test_session_result_and_fixed_state_size(mdp, stream, method):
    learner = make_learner(method, mdp, seed=1)
    res = None
    table = ("constraint_keys", "constraint_counts", "constraint_conf_sums")
    steps = 0
    for i, data in enumerate(stream):
        res = learner.session(data)
        steps += sum(len(t) for t in data)
        fixed = {k: tuple(v.shape) for k, v in learner.state.to_arrays().items() if k not in table}
        if i == 0:
            shapes = fixed
        else:  # the sufficient statistic does not grow with the number of sessions
            assert fixed == shapes
        # RIMEO's (o, g-hat) table is bounded by the data, never [P, P]
        for k in table:
            if k in learner.state.to_arrays():
                assert learner.state.to_arrays()[k].shape[0] <= min(steps, mdp.num_pairs ** 2)
    S, A, K, M = mdp.num_states, mdp.num_actions, mdp.num_reward_features, mdp.num_obs_features
    assert res.session == len(stream) == learner.num_sessions
    assert res.theta.shape == (K,) and res.policy.shape == (S, A)
    assert res.reliability.shape == (M,)
    assert torch.allclose(res.policy.sum(-1), torch.ones(S, dtype=D))
    assert (res.policy[~mdp.allowed] == 0).all()
    assert np.isfinite(res.log_likelihood) and res.log_likelihood < 0
    assert res.seconds > 0
    assert int(learner.state.num_trajectories) == 2 * len(stream)


@pytest.mark.parametrize("confidence_scale", [None, 0.5])
def test_eq9_eq10_composition(mdp, stream, confidence_scale):
    """State after sessions = Eq. 10 blend of Eq. 9 posterior expectations under theta^{i-1}
    (with the confidences as per-step evidence when confidence_scale is set)."""
    from rimeo_ppl import soft_policy
    from rimeo_ppl.models.observation import ConfidenceEvidence

    learner = RIMEO(mdp, seed=0, confidence_scale=confidence_scale)
    expected, n = torch.zeros(mdp.num_reward_features, dtype=D), 0
    for data in stream[:3]:
        prev = learner.state
        first = prev.num_sessions == 0
        policy_prev = None if first else learner.planning_policy(prev)
        res = learner.session(data)
        pmdp = learner.planning_mdp()
        if first:
            policy_prev = soft_policy(pmdp, prev.theta)
        obs = FeatureNoise(pmdp.obs_features, res.reliability.clamp(RIMEO.CLIP, 1 - RIMEO.CLIP))
        if confidence_scale is not None:  # evidence log N(log c; log k(o, g; P*), s^2)
            obs = ConfidenceEvidence(obs, confidence_scale)
        post = ground_truth_posterior(pmdp, policy_prev, obs, data)
        phi_i = post.feature_expectations().mean
        expected = (n * expected + len(data) * phi_i) / (n + len(data))
        n += len(data)
        assert torch.allclose(learner.state.feature_expectations, expected, atol=1e-10)


def test_bad_input_leaves_state_unchanged(mdp, stream):
    learner = RIMEO(mdp)
    learner.session(stream[0])
    before = {k: v.clone() for k, v in learner.state.to_arrays().items()}
    S = mdp.num_states
    bad_sessions = {
        "empty": [],
        "out_of_range": [NoisyTrajectory([S + 3, 0], [0, 0], [0.5, 0.5])],
        "no_confidence": [Trajectory([0, 1], [0, 0])],
        "too_long": [NoisyTrajectory([0] * 5, [0] * 5, [0.5] * 5)],
    }
    for name, data in bad_sessions.items():
        with pytest.raises((DataValidationError, MDPValidationError)) as err:
            learner.session(data)
        assert "trajectories" in str(err.value), name
        assert _same_state(learner.state.to_arrays(), before), name
    assert learner.num_sessions == 1 and len(learner.history) == 1
    # NaN is a missing score (TEAM convention), not an error; out-of-range scores are
    assert not NoisyTrajectory([0], [0], [float("nan")]).has_confidence
    with pytest.raises(DataValidationError, match="confidence"):
        NoisyTrajectory([0], [0], [1.5])


def test_options_are_checked(mdp):
    with pytest.raises(TypeError, match="unknown option"):
        RIMEO(mdp, no_such_option=1)
    with pytest.raises(MDPValidationError, match="sampler"):
        RIMEO(mdp, sampler="gibbs")
    with pytest.raises(MDPValidationError, match="init_reliability"):
        RIMEO(mdp, init_reliability=1.5)
    with pytest.raises(KeyError, match="unknown method"):
        make_learner("nope", mdp)


@pytest.mark.parametrize("cls", [RIMEO, RIFOM, BayesianRIMEO])
def test_save_resume_is_exact(tmp_path, mdp, stream, cls):
    full = cls(mdp, seed=7)
    ref = [full.session(s) for s in stream]
    part = cls(mdp, seed=7)
    for s in stream[:2]:
        part.session(s)
    path = tmp_path / "state.npz"
    part.save(path)
    resumed = IncrementalLearner.load(path, mdp)
    assert type(resumed) is cls
    assert _same_state(resumed.state.to_arrays(), part.state)
    for s, want in zip(stream[2:], ref[2:]):
        got = resumed.session(s)
        assert torch.equal(got.theta, want.theta)
        assert torch.equal(got.reliability, want.reliability)
        assert got.log_likelihood == want.log_likelihood
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write leaves no temporaries


def test_load_errors(tmp_path, mdp, stream):
    learner = RIMEO(mdp)
    learner.session(stream[0])
    path = tmp_path / "s.npz"
    learner.save(path)
    # a different MDP (same shapes, different initial distribution)
    other = onion.mdp()
    from rimeo_ppl import TabularMDP

    p0 = torch.zeros(mdp.num_states, dtype=D)
    p0[0] = 1.0
    changed = TabularMDP(other.transitions, other.reward_features, p0, other.discount,
                         obs_features=other.obs_features, allowed=other.allowed)
    with pytest.raises(LearnerStateError, match="fingerprint"):
        RIMEO.load(path, changed)
    with pytest.raises(LearnerStateError, match="holds a RIMEO"):
        RIFOM.load(path, mdp)
    with pytest.raises(LearnerStateError, match="not found"):
        RIMEO.load(tmp_path / "missing.npz", mdp)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(LearnerStateError, match="not a learner state"):
        RIMEO.load(tmp_path / "junk.npz", mdp)
    # a future format version
    import json

    with np.load(path) as z:
        arrays = dict(z)
    header = json.loads(bytes(arrays["header"]).decode())
    header["format_version"] = 99
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(tmp_path / "v99.npz", **arrays)
    with pytest.raises(LearnerStateError, match="format_version 99"):
        RIMEO.load(tmp_path / "v99.npz", mdp)


def test_same_seed_same_results(mdp, stream):
    a = RIMEO(mdp, seed=4, sampler="ffbs", num_samples=50)
    b = RIMEO(mdp, seed=4, sampler="ffbs", num_samples=50)
    for s in stream[:2]:
        ra, rb = a.session(s), b.session(s)
        assert torch.equal(ra.theta, rb.theta)


def test_noise_free_learning_recovers_expert(mdp):
    """With perfect perception every learner is plain incremental MaxEnt IRL: it must
    imitate the expert (so low scores under noise are the noise's, not a bug's)."""
    g = torch.Generator().manual_seed(0)
    sessions = [onion.simulate(4, 3, 0.0, g)[0] for _ in range(10)]
    expert = onion.expert_policy()
    learner = RIMEO(mdp)
    for s in sessions:
        res = learner.session(s)
    assert learned_behavior_accuracy(res.policy, expert, mdp) >= 0.9


@pytest.mark.parametrize("method", ROBUST)
def test_sessions_without_scores(mdp, stream, method):
    """A missing score (NaN) is evidence only through the observation model: it adds
    nothing to O-hat or the constraints; a session with no score at all keeps RIMEO's P*."""
    def unscored(session, keep):
        return [NoisyTrajectory(t.states, t.actions, torch.where(
            torch.arange(len(t)) < keep, t.confidence, float("nan"))) for t in session]

    learner = make_learner(method, mdp, seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RimeoWarning)
        res = learner.session(unscored(stream[0], 0))
    said = [w for w in caught if "no confidence scores" in str(w.message)]
    assert len(said) == (method == "rimeo")   # RIMEO's P* learns only from the scores
    assert torch.isfinite(res.theta).all() and np.isfinite(res.log_likelihood)
    if method == "rimeo":
        torch.testing.assert_close(res.reliability, torch.full_like(res.reliability, 0.9))
        assert learner.state.constraint.keys.numel() == 0
    assert float(learner.state.conf.counts.sum()) == 0
    res = learner.session(unscored(stream[1], 1))  # one score per trajectory
    assert float(learner.state.conf.counts.sum()) == len(stream[1])
    assert torch.isfinite(res.reliability).all()


def test_rimeo_reuses_the_g_hat_posterior_when_p_star_is_unchanged(monkeypatch):
    """A session without confidence scores keeps P*: its Eq. 9 posterior is the g-hat
    pass's (one forward-backward, plus the session likelihood's filter), and the result
    equals a fresh computation."""
    import rimeo_ppl.inference.posterior as posterior_module
    from rimeo_ppl.learners.robust import RobustIncrementalLearner

    noisy, _ = onion.simulate(3, 3, noise=0.2, seed=1)
    bare = [NoisyTrajectory(t.states, t.actions) for t in noisy]
    calls = []
    real = posterior_module.posterior_from_hmm
    monkeypatch.setattr(posterior_module, "posterior_from_hmm",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    learner = RIMEO(onion.mdp(), seed=0)
    with pytest.warns(UserWarning, match="no confidence scores"):
        r = learner.session(bare)
    assert len(calls) == 1
    fresh = RobustIncrementalLearner._feature_expectations
    expected = RIMEO(onion.mdp(), seed=0)
    monkeypatch.setattr(RIMEO, "_feature_expectations", fresh)
    with pytest.warns(UserWarning, match="no confidence scores"):
        r2 = expected.session(bare)
    assert len(calls) == 3
    torch.testing.assert_close(r.theta, r2.theta, rtol=0, atol=0)


@pytest.mark.parametrize("method", ["rimeo", "rimeo-ml"])
def test_normalizer_option_reaches_the_approximation(method, monkeypatch):
    """Where no exact normalizer fits the limits (here: a time budget of 0.1 us), the default
    stops with the message naming the option; ``normalizer="approx"`` runs."""
    import rimeo_ppl.models.observation as obs

    monkeypatch.setattr(obs, "NORMALIZER_SECONDS", 1e-7)
    noisy, _ = onion.simulate(2, 3, noise=0.2, seed=0)
    with pytest.raises(MDPValidationError, match="normalizer='approx'"):
        make_learner(method, onion.mdp(), seed=0).session(noisy)
    r = make_learner(method, onion.mdp(), seed=0, normalizer="approx").session(noisy)
    assert torch.isfinite(r.theta).all()
